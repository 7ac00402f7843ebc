"""Fixed-base excitation: the second seed's sum-of-sinusoids protocol (its eq. 12).

Each active joint ``i`` follows, around its rest position ``q̄_i``::

    q_i(t) = q̄_i + Σ_{l=1}^{L} a_il/(ω_f l) · sin(ω_f l t) − b_il/(ω_f l) · cos(ω_f l t)
    q̇_i(t) =        Σ_l a_il · cos(ω_f l t) + b_il · sin(ω_f l t)
    q̈_i(t) =        Σ_l ω_f l · (−a_il · sin(ω_f l t) + b_il · cos(ω_f l t))

(``L = 50``, ``ω_f = 0.02 rad/s`` in the seed), so positions, velocities and accelerations are analytic: no
numerical differentiation anywhere. Only the first ``k`` actuated joints move (the seed's Panda 3..7-DOF
study); the others stay at their rest position. Torques are the true robot's ``rnea + friction``
(:meth:`TrueRobot.generalized_forces`) plus Gaussian measurement noise (0.01 N·m in the seed).

How the coefficient bound ``c`` is chosen (the seed only says "to respect the robot limits")
-----------------------------------------------------------------------------------------------
Since ``|a sin x − b cos x| ≤ √(a² + b²)``, for every ``t``::

    |q_i − q̄_i| ≤ Σ_l √(a_il² + b_il²) / (ω_f l),   |q̇_i| ≤ Σ_l √(a_il² + b_il²),
    |q̈_i| ≤ Σ_l √(a_il² + b_il²) · ω_f l.

``coefficient_bound = "worst_case"`` (default): ``c_i`` is fixed before drawing, from the worst case
``a_il = b_il = ±c`` of these sums, ``c_i = s · min(P_i / (√2 Σ_l 1/(ω_f l)), V_i / (√2 L), A_i / (√2 Σ_l ω_f l))``
(``P_i`` the position half-range about ``q̄_i``, ``V_i``, ``A_i`` velocity and acceleration limits, ``s`` the
``limit_scale``); the coefficients are then exactly uniform in ``[−c_i, c_i]`` and the limits hold for every
draw. ``"per_draw"``: coefficients are drawn in ``[−1, 1]`` and each joint's are scaled after drawing by the
largest factor for which the three sums above meet the scaled limits (the limits still hold for all ``t``,
and the trajectory uses more of the range). Either way the bound is analytic, over all ``t``, not only at the
samples.

Floating-base robots
--------------------
Only the joint part is excited; the base is held at the identity pose by a fixture. Its wrench (the base
rows of ``rnea``, which at the identity pose are the world-frame force and moment at the root joint's origin)
is recorded as ``contact_forces[<root joint frame>]`` (N, 6), so ``rnea = Sᵀτ + Jᵀ w`` holds and ``tau`` stays
zero on the base rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import Config, is_integer
from ..data.dataset import TrajectoryDataset
from ..errors import ConfigError, SimulationError, unknown_name_error
from ..robots.robot_model import RobotModel
from ._validation import nonnegative_finite, positive_finite
from .true_robot import TrueRobot, as_true_robot, truth_metadata

__all__ = [
    "ExcitationConfig",
    "MultisineTrajectory",
    "simulate_excitation",
    "draw_multisine",
    "joint_limits",
    "decomposition_truth",
    "flexible_derivative_step",
    "ACCELERATION_LIMITS",
    "DEFAULT_VELOCITY_LIMIT",
    "DEFAULT_ACCELERATION_LIMIT",
]

ACCELERATION_LIMITS: dict[str, tuple[float, ...]] = {
    # Franka Emika's datasheet (frankaemika.github.io/docs/control_parameters.html), rad/s²
    "panda": (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0),
}
"""Joint acceleration limits of catalogue robots whose URDF has none (URDFs carry no acceleration limits)."""

DEFAULT_VELOCITY_LIMIT = 5.0
"""rad/s, used for joints whose URDF velocity limit is missing, zero or not finite."""

DEFAULT_ACCELERATION_LIMIT = 10.0
"""rad/s², used for robots absent from :data:`ACCELERATION_LIMITS`."""

_UNBOUNDED_HALF_RANGE = np.pi  # rad, position half-range of joints without finite limits


@dataclass(frozen=True)
class ExcitationConfig(Config):
    """Settings of :func:`simulate_excitation` (SI units).

    Attributes
    ----------
    n_samples : int >= 2
        Samples per trajectory (500 in the seed).
    dt : float > 0, s
        Sampling period. The seed does not give it; 0.1 s makes 500 samples span 50 s, close to the seed's
        real-robot sets (2,900 samples at 48 Hz downsampled to 500, about 0.12 s apart).
    n_sinusoids : int
        Sinusoids per joint, ``L`` (50 in the seed).
    omega_f : float, rad/s
        Fundamental angular frequency ``ω_f`` (0.02 rad/s in the seed).
    active_joints : int or None
        Only the first ``k`` actuated joints move (Pinocchio order); ``None``: all.
    rest_position : tuple of float or None, rad
        ``q̄`` of every actuated joint (the inactive ones are held there); ``None``: the middle of each
        joint's range (0 for joints without finite limits).
    limit_scale : float in (0, 1]
        Fraction of the position half-range (about ``q̄``), velocity and acceleration limits the trajectory
        may use.
    velocity_limits, acceleration_limits : tuple of float or None, rad/s and rad/s²
        Per actuated joint; ``None``: the URDF's velocity limits (or :data:`DEFAULT_VELOCITY_LIMIT`) and
        :data:`ACCELERATION_LIMITS` (or :data:`DEFAULT_ACCELERATION_LIMIT`).
    coefficient_bound : {"worst_case", "per_draw"}
        How ``c`` is chosen (see the module docstring).
    noise_std : float, N·m
        Standard deviation of the Gaussian noise added to the actuated torques (0.01 in the seed).
    seed : int >= 0
    n_trajectories : int
        Independent trajectories (fresh coefficients each), numbered 0.. in ``trajectory``.

    Raises
    ------
    ConfigError
        Naming the first field out of range (non-finite, non-positive counts and periods, a negative seed).
    """

    n_samples: int = 500
    dt: float = 0.1
    n_sinusoids: int = 50
    omega_f: float = 0.02
    active_joints: int | None = None
    rest_position: tuple[float, ...] | None = None
    limit_scale: float = 0.9
    velocity_limits: tuple[float, ...] | None = None
    acceleration_limits: tuple[float, ...] | None = None
    coefficient_bound: str = "worst_case"
    noise_std: float = 0.01
    seed: int = 0
    n_trajectories: int = 1

    def __post_init__(self):
        for name in ("rest_position", "velocity_limits", "acceleration_limits"):
            value = getattr(self, name)
            if value is not None:
                try:
                    object.__setattr__(self, name, tuple(float(x) for x in np.atleast_1d(value)))
                except (TypeError, ValueError) as err:
                    raise ConfigError(f"ExcitationConfig.{name} must be None or a list of numbers, "
                                      f"got {value!r}") from err
        for name, ok, what in (
            ("n_samples", is_integer(self.n_samples) and self.n_samples >= 2, "an integer >= 2 (samples)"),
            ("dt", positive_finite(self.dt), "finite and > 0 (s)"),
            ("n_sinusoids", is_integer(self.n_sinusoids) and self.n_sinusoids >= 1, "an integer >= 1"),
            ("omega_f", positive_finite(self.omega_f), "finite and > 0 (rad/s)"),
            ("active_joints", self.active_joints is None
             or (is_integer(self.active_joints) and self.active_joints >= 1), "None or an integer >= 1"),
            ("rest_position", self.rest_position is None or bool(np.all(np.isfinite(self.rest_position))),
             "None or a finite value per actuated joint (rad)"),
            ("limit_scale", positive_finite(self.limit_scale) and self.limit_scale <= 1, "in (0, 1]"),
            ("velocity_limits", self.velocity_limits is None or all(map(positive_finite, self.velocity_limits)),
             "None or finite and > 0 per actuated joint (rad/s)"),
            ("acceleration_limits", self.acceleration_limits is None
             or all(map(positive_finite, self.acceleration_limits)),
             "None or finite and > 0 per actuated joint (rad/s²)"),
            ("coefficient_bound", self.coefficient_bound in ("worst_case", "per_draw"),
             "'worst_case' or 'per_draw'"),
            ("noise_std", nonnegative_finite(self.noise_std), "finite and >= 0 (N·m)"),
            ("seed", is_integer(self.seed) and self.seed >= 0, "an integer >= 0"),
            ("n_trajectories", is_integer(self.n_trajectories) and self.n_trajectories >= 1, "an integer >= 1"),
        ):
            self.require(ok, name, what)



@dataclass(frozen=True)
class MultisineTrajectory:
    """Sum-of-sinusoids joint trajectories of the seed's eq. 12.

    Attributes
    ----------
    offset : (n,) rad
        ``q̄``.
    a, b : (n, L) rad/s
        Coefficients (velocity amplitudes of each harmonic).
    omega_f : float, rad/s
    """

    offset: np.ndarray
    a: np.ndarray
    b: np.ndarray
    omega_f: float

    @property
    def omegas(self) -> np.ndarray:
        """(L,) rad/s, ``ω_f · l`` for ``l = 1..L``."""
        return self.omega_f * np.arange(1, self.a.shape[1] + 1)

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions, velocities and accelerations at times ``t``.

        Parameters
        ----------
        t : (N,) s

        Returns
        -------
        q, qd, qdd : (N, n) rad, rad/s, rad/s²
        """
        w = self.omegas
        phase = np.asarray(t, dtype=float)[:, None] * w[None, :]
        s, c = np.sin(phase), np.cos(phase)
        q = self.offset + s @ (self.a / w).T - c @ (self.b / w).T
        qd = c @ self.a.T + s @ self.b.T
        qdd = -s @ (self.a * w).T + c @ (self.b * w).T
        return q, qd, qdd

    def bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Analytic bounds over all ``t`` of ``|q − q̄|``, ``|q̇|``, ``|q̈|``, each (n,)."""
        amp = np.hypot(self.a, self.b)
        w = self.omegas
        return amp @ (1.0 / w), amp.sum(axis=1), amp @ w


def draw_multisine(
    rng: np.random.Generator,
    offset: np.ndarray,
    position_bound: np.ndarray,
    velocity_bound: np.ndarray,
    acceleration_bound: np.ndarray,
    *,
    n_sinusoids: int,
    omega_f: float,
    mode: str = "worst_case",
) -> tuple[MultisineTrajectory, np.ndarray]:
    """Draw eq.-12 coefficients whose trajectory keeps ``|q − offset|``, ``|q̇|``, ``|q̈|`` within the bounds.

    Parameters
    ----------
    rng : numpy Generator
    offset, position_bound, velocity_bound, acceleration_bound : (n,)
        rad, rad, rad/s, rad/s² (``np.inf`` for no bound on that quantity).
    n_sinusoids : int
    omega_f : float, rad/s
    mode : {"worst_case", "per_draw"}
        See the module docstring.

    Returns
    -------
    trajectory : MultisineTrajectory
    c : (n,) the coefficient bound of each joint (``"per_draw"``: the scale applied to the [-1, 1] draw).
    """
    offset = np.asarray(offset, dtype=float)
    n = offset.shape[0]
    w = omega_f * np.arange(1, n_sinusoids + 1)
    limits = np.stack([position_bound, velocity_bound, acceleration_bound]).astype(float)  # (3, n)
    unit = rng.uniform(-1.0, 1.0, (2, n, n_sinusoids))
    if mode == "worst_case":
        weights = np.array([np.sum(1.0 / w), float(n_sinusoids), np.sum(w)])  # Σ ω^k, k = -1, 0, 1
        c = np.min(limits / (np.sqrt(2.0) * weights[:, None]), axis=0)
    elif mode == "per_draw":
        amp = np.hypot(unit[0], unit[1])
        sums = np.stack([amp @ (1.0 / w), amp.sum(axis=1), amp @ w])
        c = np.min(limits / sums, axis=0)
    else:
        raise unknown_name_error("coefficient bound", mode, ("worst_case", "per_draw"), cls=ConfigError)
    if not np.all(np.isfinite(c)):
        raise SimulationError("every joint needs at least one finite position, velocity or acceleration bound")
    traj = MultisineTrajectory(offset=offset, a=c[:, None] * unit[0], b=c[:, None] * unit[1], omega_f=omega_f)
    return traj, c


def joint_limits(robot: RobotModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position limits and velocity limits of the actuated joints (URDF), with defaults for missing ones.

    Returns
    -------
    lower, upper : (n_actuated,) rad (±inf where the URDF has no finite limit)
    velocity : (n_actuated,) rad/s
    """
    _require_one_dof_joints(robot)
    qs = slice(robot.nq - robot.n_actuated, robot.nq)
    lo = np.array(robot.model.lowerPositionLimit, dtype=float)[qs]
    hi = np.array(robot.model.upperPositionLimit, dtype=float)[qs]
    unbounded = ~(np.isfinite(lo) & np.isfinite(hi)) | (np.abs(lo) > 1e3) | (np.abs(hi) > 1e3) | (hi <= lo)
    lo[unbounded], hi[unbounded] = -np.inf, np.inf
    vel = np.array(robot.model.velocityLimit, dtype=float)[robot.actuated_v_slice]
    vel[~np.isfinite(vel) | (vel <= 0) | (vel > 1e3)] = DEFAULT_VELOCITY_LIMIT
    return lo, hi, vel


def _require_one_dof_joints(robot: RobotModel) -> None:
    if robot.nq - robot.n_actuated != (7 if robot.floating_base else 0):
        raise SimulationError(
            f"{robot.name}: excitation needs one position coordinate per actuated joint "
            f"(nq={robot.nq}, n_actuated={robot.n_actuated}); continuous or multi-DOF joints are not supported"
        )


def _per_joint(value, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ConfigError(f"{name} needs {n} values (one per actuated joint), got {arr.shape[0]}")
    return arr


def decomposition_truth(true_robot: TrueRobot, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> dict[str, np.ndarray]:
    """Ground-truth split of the true robot's generalised forces, each (N, nv).

    ``inertial = H(q) a`` (armature included), ``coriolis = C(q, ν) ν``, ``gravity = g(q)`` plus the joint
    effects' conservative torque (springs, cable, ripple: what depends on ``q`` alone), ``friction`` the joint
    friction plus the effects' dissipative torque (Stribeck, position-dependent), on the actuated rows (zero on
    the base); their sum is :meth:`TrueRobot.generalized_forces`. With joint effects, ``joint_effects`` (N, nv)
    holds their whole torque (already inside ``gravity`` and ``friction``).
    """
    robot = true_robot.robot
    act = robot.actuated_v_slice
    friction = np.zeros_like(np.asarray(v, dtype=float))
    conservative, dissipative = true_robot.joint_effects(q, v)
    friction[:, act] = true_robot.friction(v) + dissipative
    gravity = robot.gravity(q)
    gravity[:, act] += conservative
    out = {
        "inertial": np.einsum("nij,nj->ni", robot.mass_matrix(q), a),
        "coriolis": np.einsum("nij,nj->ni", robot.coriolis_matrix(q, v), v),
        "gravity": gravity,
        "friction": friction,
    }
    if true_robot.effects is not None:
        effects = np.zeros_like(friction)
        effects[:, act] = conservative + dissipative
        out["joint_effects"] = effects
    return out


def _acceleration_limits(robot: RobotModel, config: ExcitationConfig) -> np.ndarray:
    n = robot.n_actuated
    if config.acceleration_limits is not None:
        return _per_joint(config.acceleration_limits, n, "ExcitationConfig.acceleration_limits")
    known = ACCELERATION_LIMITS.get(robot.name)
    if known is not None and len(known) == n:
        return np.array(known, dtype=float)
    return np.full(n, DEFAULT_ACCELERATION_LIMIT)


def flexible_derivative_step(config: ExcitationConfig) -> float:
    """s, the time step ``h`` of the central differences that give ``τ̇_link`` and ``τ̈_link`` along the excitation.

    ``h = min(1e-4 s, 0.01 / ω_max)`` with ``ω_max = ω_f L`` the multisine's highest frequency. The 5-point
    stencils' truncation errors are ``h⁴ f⁽⁵⁾ / 30`` and ``h⁴ f⁽⁶⁾ / 90``, relative ``(h / T)⁴ / 90`` for a torque
    varying on a time scale ``T``: 1e-10 at ``T = 1 / ω_max``, 1e-5 for the 0.55 ms a Coulomb friction law takes to
    reverse (``v_c / q̈`` at 18 rad/s²). Rounding adds about ``5.3 ε |τ| / h² ≈ 1.2e-7 |τ|`` s⁻² at 1e-4 s.
    """
    return min(1e-4, 0.01 / (config.omega_f * config.n_sinusoids))


def _time_derivatives(f, t: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """First and second time derivatives of ``f(t)`` (N, d) by 5-point central differences of step ``h`` s."""
    fm2, fm1, f0, fp1, fp2 = (f(t + s * h) for s in (-2.0, -1.0, 0.0, 1.0, 2.0))
    first = (fm2 - 8.0 * fm1 + 8.0 * fp1 - fp2) / (12.0 * h)
    second = (-fm2 + 16.0 * fm1 - 30.0 * f0 + 16.0 * fp1 - fp2) / (12.0 * h * h)
    return first, second


def simulate_excitation(true_robot, config: ExcitationConfig | None = None, *,
                        progress: bool = False) -> TrajectoryDataset:
    """Sample the seed's excitation protocol on the true robot.

    Parameters
    ----------
    true_robot : TrueRobot or RobotModel
        A RobotModel is its own true robot (CAD bodies, no friction).
    config : ExcitationConfig, optional
    progress : bool
        Show a tqdm progress bar over the trajectories.

    Returns
    -------
    TrajectoryDataset
        ``q, v, a`` analytic; ``tau`` the noisy actuated generalised forces (zero on a floating base's rows);
        extras ``tau_noiseless`` (N, nv) and the truth ``inertial``, ``coriolis``, ``gravity``, ``friction``
        (N, nv) (see :func:`decomposition_truth`); a floating base's fixture wrench in ``contact_forces``.
        With flexible joints (:mod:`hybrid_felan.sim.joint_effects`) ``q, v, a`` are the *links'* planned motion and
        ``tau`` the drives' torque ``τ_m = τ_link + B θ̈``; the truth terms split ``τ_link`` and extras
        ``motor_inertial`` (N, nv) holds ``B θ̈`` (zero on rigid joints), so the five sum to ``tau_noiseless``;
        ``motor_position``, ``motor_velocity``, ``motor_acceleration`` (N, n_actuated) are the motors' ``θ, θ̇, θ̈``
        (the links' on rigid joints). ``τ̇_link``, ``τ̈_link`` are central differences in time of ``τ_link`` on
        the analytic trajectory (:func:`flexible_derivative_step`).

    Raises
    ------
    ConfigError
        Per-joint settings of the wrong length, ``active_joints`` above the number of actuated joints.
    SimulationError
        Robots with continuous or multi-DOF joints.
    """
    config = config or ExcitationConfig()
    true = as_true_robot(true_robot)
    robot = true.robot
    n = robot.n_actuated
    k = n if config.active_joints is None else config.active_joints
    if k > n:
        raise ConfigError(f"ExcitationConfig.active_joints = {k} but {robot.name} has {n} actuated joints")
    lo, hi, vel_urdf = joint_limits(robot)
    if config.rest_position is None:
        rest = np.where(np.isfinite(lo), 0.5 * (lo + hi), 0.0)
    else:
        rest = _per_joint(config.rest_position, n, "ExcitationConfig.rest_position")
        outside = (rest < lo) | (rest > hi)
        if outside.any():
            j = int(np.flatnonzero(outside)[0])
            raise ConfigError(
                f"ExcitationConfig.rest_position of joint {robot.joint_names[j]!r} = {rest[j]} is outside "
                f"its limits [{lo[j]}, {hi[j]}]"
            )
    half_range = np.where(np.isfinite(lo), np.minimum(hi - rest, rest - lo), _UNBOUNDED_HALF_RANGE)
    vel = vel_urdf if config.velocity_limits is None else _per_joint(
        config.velocity_limits, n, "ExcitationConfig.velocity_limits")
    acc = _acceleration_limits(robot, config)
    scale = config.limit_scale
    bounds = (scale * half_range[:k], scale * vel[:k], scale * acc[:k])

    rng = np.random.default_rng(config.seed)
    t_one = np.arange(config.n_samples) * config.dt
    qs, vs, as_, cs, trajs = [], [], [], [], []
    delay = 0.0 if true.effects is None else true.effects.delay
    qs_meas, vs_meas, as_meas = [], [], []  # the states the sensors report, ``delay`` late (with a delay)
    iterator = range(config.n_trajectories)
    if progress:
        from tqdm.auto import tqdm
        iterator = tqdm(iterator, desc=f"excitation {robot.name}", unit="traj")
    qa, va = slice(robot.nq - n, robot.nq), robot.actuated_v_slice

    def states(traj: MultisineTrajectory, t_eval: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Generalised q (N, nq), v, a (N, nv) of the multisine at times ``t_eval`` (the rest held elsewhere)."""
        qj, vj, aj = traj.evaluate(t_eval)
        q = np.tile(robot.neutral(), (t_eval.size, 1))
        v, a = np.zeros((t_eval.size, robot.nv)), np.zeros((t_eval.size, robot.nv))
        q[:, qa] = rest
        q[:, qa.start:qa.start + k] = qj
        v[:, va.start:va.start + k] = vj
        a[:, va.start:va.start + k] = aj
        return q, v, a

    multisines = []
    for index in iterator:
        traj, c = draw_multisine(
            rng, rest[:k], *bounds, n_sinusoids=config.n_sinusoids, omega_f=config.omega_f,
            mode=config.coefficient_bound,
        )
        for out, x in zip((qs, vs, as_), states(traj, t_one)):
            out.append(x)
        if delay:
            for out, x in zip((qs_meas, vs_meas, as_meas), states(traj, t_one - delay)):
                out.append(x)
        multisines.append(traj)
        cs.append(c.tolist())
        trajs.append(np.full(config.n_samples, index, dtype=np.int64))
    q, v, a = np.concatenate(qs), np.concatenate(vs), np.concatenate(as_)
    t = np.tile(t_one, config.n_trajectories)

    truth = decomposition_truth(true, q, v, a)
    generalized = true.generalized_forces(q, v, a)
    tau_clean = np.zeros_like(generalized)
    tau_clean[:, robot.actuated_v_slice] = generalized[:, robot.actuated_v_slice]
    contact = {}
    if robot.floating_base:
        contact[robot.model.names[1]] = generalized[:, :6].copy()
    flexible = true.effects is not None and bool(true.effects.flexible.any())
    if flexible:  # the drive's torque τ_m = τ_link + B θ̈, τ_link's time derivatives by stencils along the plan
        step = flexible_derivative_step(config)
        rates = [_time_derivatives(lambda te, m=m: true.generalized_forces(*states(m, te))[:, va], t_one, step)
                 for m in multisines]
        motor = true.effects.motor_side(q[:, qa], v[:, va], a[:, va], generalized[:, va],
                                        *(np.concatenate(r) for r in zip(*rates)))
        tau_clean[:, va] = motor.torque
    tau = tau_clean.copy()
    tau[:, robot.actuated_v_slice] += rng.normal(0.0, config.noise_std, (tau.shape[0], n)) if config.noise_std else 0.0
    extras = {"tau_noiseless": tau_clean, **truth}
    if flexible:
        motor_inertial = np.zeros_like(tau_clean)
        motor_inertial[:, va] = motor.torque - generalized[:, va]
        extras.update(motor_position=motor.position, motor_velocity=motor.velocity,
                      motor_acceleration=motor.acceleration, motor_inertial=motor_inertial)
    if delay:  # the torques at t, the states the sensors give at t (those of t − delay); the truth at t
        extras.update(q_true=q, v_true=v, a_true=a)
        q, v, a = np.concatenate(qs_meas), np.concatenate(vs_meas), np.concatenate(as_meas)

    metadata = {
        "simulator": "excitation",
        "protocol": "second seed eq. 12: sum of sinusoids per joint, analytic q, v, a",
        "config": config.to_dict(),
        "seed": int(config.seed),
        "robot": robot.name,
        "active_joint_names": list(robot.joint_names[:k]),
        "rest_position": rest.tolist(),
        "position_bound": bounds[0].tolist(),
        "velocity_bound": bounds[1].tolist(),
        "acceleration_bound": bounds[2].tolist(),
        "coefficient_bound_c": cs,
        **truth_metadata(true),
        "base_fixture": (
            f"base held at the identity pose; its wrench [f, m] (world frame, at {robot.model.names[1]!r}) "
            "is contact_forces[that frame]" if robot.floating_base else None
        ),
        "noise": f"Gaussian, std {config.noise_std} N·m on the actuated rows of tau; extras['tau_noiseless'] without",
        "flexible_joints": (
            f"joints {[robot.joint_names[j] for j in np.flatnonzero(true.effects.flexible)]} flexible: q, v, a are "
            "the links' states, tau the drives' torque tau_link + B theta_ddot; extras motor_position, "
            "motor_velocity, motor_acceleration (N, n_actuated) the motors', motor_inertial (N, nv) B theta_ddot; "
            f"tau_link's time derivatives by 5-point central differences, h = {flexible_derivative_step(config)!r} s"
            if flexible else None),
        "sensor_delay": (f"q, v, a are the states of t − {delay} s beside the torques of t; extras q_true, v_true, "
                         "a_true the states of t" if delay else None),
    }
    return TrajectoryDataset(
        t=t, q=q, v=v, a=a, tau=tau, robot=robot.name, contact_forces=contact,
        trajectory=np.concatenate(trajs), extras=extras, metadata=metadata,
    )
