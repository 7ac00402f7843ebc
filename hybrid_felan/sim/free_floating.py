"""Floating base without contact: the robot flies (and falls) under its joint torques, integrated with ABA.

Nothing touches the robot: the base is unactuated (``tau`` is zero on its six rows), gravity acts, and the
joint motors apply either a PD tracking of a sum-of-sinusoids reference (:class:`MultisineTrajectory`, within
the joint limits) or a sum-of-sinusoids torque directly. Joint friction of the true robot opposes the motion.
The equation of motion integrated is::

    ν̇ = ABA(q, ν, Sᵀ(τ(t, q, ν) − f(ν)))          (f: TrueRobot.friction)

Integration (``integrator``)
----------------------------
``"rk4"`` (default): classical Runge-Kutta 4 on the state ``(q, ν)`` with the configuration updated on the
manifold, ``q_stage = pin.integrate(q, h·ν_stage)``, and the final step
``q⁺ = pin.integrate(q, dt/6·(ν₁ + 2ν₂ + 2ν₃ + ν₄))``; the torque law is evaluated at every stage.
``"semi_implicit_euler"``: ``ν⁺ = ν + dt·ν̇``, ``q⁺ = pin.integrate(q, dt·ν⁺)``. Default step 1 ms.

What is recorded at each sample (every ``record_every`` steps)
--------------------------------------------------------------
``q, v`` the state; ``tau = Sᵀτ`` the motor torques applied at that state; ``a`` the ABA output at exactly
that ``(q, v, tau)`` (so ``rnea_true(q, v, a) + Sᵀf(v) = tau`` to machine precision); extras the truth
decomposition ``inertial, coriolis, gravity, friction`` (N, nv) with ``inertial + coriolis + gravity +
friction = tau``, and ``tau_noiseless`` (equal to ``tau``: this simulator adds no noise unless
``noise_std > 0``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..config import Config, is_integer, is_number
from ..data.dataset import TrajectoryDataset
from ..errors import ConfigError, SimulationError
from ._validation import nonnegative_finite, positive_finite
from .true_robot import as_true_robot, truth_metadata
from .excitation import (
    MultisineTrajectory, decomposition_truth, draw_multisine,
    joint_limits,
)

__all__ = ["FreeFloatingConfig", "simulate_free_floating"]


@dataclass(frozen=True)
class FreeFloatingConfig(Config):
    """Settings of :func:`simulate_free_floating` (SI units).

    Attributes
    ----------
    duration : float > 0, s
        Simulated time per trajectory (at least ``record_every`` steps).
    dt : float in (0, 0.01], s
        Integration step (1 ms).
    record_every : int
        Record one sample every this many steps.
    integrator : {"rk4", "semi_implicit_euler"}
    controller : {"pd", "torque"}
        ``"pd"``: ``τ = kp (q_ref − q) + kd (q̇_ref − q̇)`` on a sum-of-sinusoids reference within the joint
        position and velocity limits (coefficients scaled after drawing, ``"per_draw"``); ``"torque"``: ``τ(t)`` itself a sum of sinusoids bounded by ``torque_amplitude``.
    kp, kd : float, N·m/rad and N·m·s/rad
        PD gains (every joint).
    torque_amplitude : float, N·m
        Bound of each joint's sinusoidal torque (``controller = "torque"``).
    n_sinusoids : int
        Sinusoids per joint (reference or torque).
    omega_f : float, rad/s
        Fundamental angular frequency of the sinusoids (harmonics ``l·ω_f``, ``l = 1..n_sinusoids``).
    limit_scale : float in (0, 1]
        Fraction of the joint position half-range and velocity limits the PD reference may use.
    base_height : float, m
        Initial base height (the robot starts at rest, joints at the reference's start).
    noise_std : float, N·m
        Gaussian noise added to the recorded actuated torques (0: none; the dynamics use the clean torque).
    seed : int >= 0
    n_trajectories : int
        Independent trajectories (fresh sinusoids each).

    Raises
    ------
    ConfigError
        Naming the first field out of range (non-finite, non-positive durations and steps, a negative seed),
        or a duration shorter than one recorded sample.
    """

    duration: float = 2.0
    dt: float = 1e-3
    record_every: int = 10
    integrator: str = "rk4"
    controller: str = "pd"
    kp: float = 100.0
    kd: float = 2.0
    torque_amplitude: float = 2.0
    n_sinusoids: int = 10
    omega_f: float = 0.5
    limit_scale: float = 0.5
    base_height: float = 1.0
    noise_std: float = 0.0
    seed: int = 0
    n_trajectories: int = 1

    def __post_init__(self):
        for name, ok, what in (
            ("duration", positive_finite(self.duration), "finite and > 0 (s)"),
            ("dt", positive_finite(self.dt) and self.dt <= 0.01, "in (0, 0.01] (s)"),
            ("record_every", is_integer(self.record_every) and self.record_every >= 1, "an integer >= 1"),
            ("integrator", self.integrator in ("rk4", "semi_implicit_euler"), "'rk4' or 'semi_implicit_euler'"),
            ("controller", self.controller in ("pd", "torque"), "'pd' or 'torque'"),
            ("kp", nonnegative_finite(self.kp), "finite and >= 0 (N·m/rad)"),
            ("kd", nonnegative_finite(self.kd), "finite and >= 0 (N·m·s/rad)"),
            ("torque_amplitude", nonnegative_finite(self.torque_amplitude), "finite and >= 0 (N·m)"),
            ("n_sinusoids", is_integer(self.n_sinusoids) and self.n_sinusoids >= 1, "an integer >= 1"),
            ("omega_f", positive_finite(self.omega_f), "finite and > 0 (rad/s)"),
            ("limit_scale", positive_finite(self.limit_scale) and self.limit_scale <= 1, "in (0, 1]"),
            ("base_height", is_number(self.base_height) and bool(np.isfinite(self.base_height)), "finite (m)"),
            ("noise_std", nonnegative_finite(self.noise_std), "finite and >= 0 (N·m)"),
            ("seed", is_integer(self.seed) and self.seed >= 0, "an integer >= 0"),
            ("n_trajectories", is_integer(self.n_trajectories) and self.n_trajectories >= 1, "an integer >= 1"),
        ):
            self.require(ok, name, what)
        if self.n_steps < self.record_every:
            raise ConfigError(
                f"FreeFloatingConfig.duration {self.duration} s holds fewer than record_every = {self.record_every} "
                f"steps of {self.dt} s: not one recorded sample"
            )


    @property
    def n_steps(self) -> int:
        """Integration steps per trajectory."""
        return int(round(self.duration / self.dt))

    @property
    def n_record(self) -> int:
        """Recorded samples per trajectory."""
        return self.n_steps // self.record_every


class _TorqueLaw:
    """Joint torque ``τ(t, q, ν)`` (n_actuated,) of one trajectory."""

    def __init__(self, config: FreeFloatingConfig, signal: MultisineTrajectory, robot):
        self.config, self.signal = config, signal
        self.qa = slice(robot.nq - robot.n_actuated, robot.nq)
        self.va = robot.actuated_v_slice

    def __call__(self, t: float, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        ref, dref, _ = self.signal.evaluate(np.array([t]))
        if self.config.controller == "torque":
            return dref[0]  # the velocity form of eq. 12, bounded by torque_amplitude
        return self.config.kp * (ref[0] - q[self.qa]) + self.config.kd * (dref[0] - v[self.va])


def simulate_free_floating(true_robot, config: FreeFloatingConfig | None = None, *,
                           progress: bool = False) -> TrajectoryDataset:
    """Simulate the true floating-base robot in free flight under joint torques.

    Parameters
    ----------
    true_robot : TrueRobot or RobotModel
        Must have a floating base. A RobotModel is its own true robot (CAD bodies, no friction).
    config : FreeFloatingConfig, optional
    progress : bool
        Show a tqdm progress bar over the integration steps.

    Returns
    -------
    TrajectoryDataset
        See the module docstring.

    Raises
    ------
    SimulationError
        A fixed-base robot, or a state that stops being finite (the integration diverged).
    """
    config = config or FreeFloatingConfig()
    true = as_true_robot(true_robot)
    if true.effects is not None and true.effects.effects.active:
        raise SimulationError("the free-floating simulation has no joint effects (springs, cable, ripple, Stribeck, "
                              "position-dependent friction, delay, flexibility): simulate them with the excitation or "
                              "the MuJoCo contact simulation")
    robot = true.robot
    if not robot.floating_base:
        raise SimulationError(f"{robot.name} has a fixed base: use the 'excitation' scenario")
    n, nv = robot.n_actuated, robot.nv
    va = robot.actuated_v_slice
    lo, hi, vel = joint_limits(robot)
    mid = np.where(np.isfinite(lo), 0.5 * (lo + hi), 0.0)
    half = np.where(np.isfinite(lo), 0.5 * (hi - lo), np.pi)
    rng = np.random.default_rng(config.seed)
    model, data = robot.model, robot.new_data()

    def accel(q, v, tau_joint):
        generalized = np.zeros(nv)
        generalized[va] = tau_joint - true.friction(v)
        return pin.aba(model, data, q, v, generalized)

    n_rec, every, dt = config.n_record, config.record_every, config.dt
    total = config.n_trajectories * config.n_steps
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=total, desc=f"free-floating {robot.name}", unit="step")
    out = {k: [] for k in ("t", "q", "v", "a", "tau", "trajectory")}
    for index in range(config.n_trajectories):
        if config.controller == "pd":
            signal, _ = draw_multisine(
                rng, mid, config.limit_scale * half, config.limit_scale * vel, np.full(n, np.inf),
                n_sinusoids=config.n_sinusoids, omega_f=config.omega_f, mode="per_draw",
            )
        else:
            signal, _ = draw_multisine(
                rng, np.zeros(n), np.full(n, np.inf), np.full(n, config.torque_amplitude), np.full(n, np.inf),
                n_sinusoids=config.n_sinusoids, omega_f=config.omega_f,
            )
        law = _TorqueLaw(config, signal, robot)
        q = robot.neutral()
        q[2] = config.base_height
        if config.controller == "pd":
            q[robot.nq - n:] = signal.evaluate(np.zeros(1))[0][0]
        v = np.zeros(nv)
        rec = {k: np.empty((n_rec, w)) for k, w in (("q", robot.nq), ("v", nv), ("a", nv), ("tau", n))}
        for step in range(n_rec * every):
            t = step * dt
            tau1 = law(t, q, v)
            a1 = accel(q, v, tau1)
            if step % every == 0:
                r = step // every
                rec["q"][r], rec["v"][r], rec["a"][r], rec["tau"][r] = q, v, a1, tau1
            if config.integrator == "semi_implicit_euler":
                v = v + dt * a1
                q = pin.integrate(model, q, dt * v)
            else:
                h = 0.5 * dt
                q2, v2 = pin.integrate(model, q, h * v), v + h * a1
                a2 = accel(q2, v2, law(t + h, q2, v2))
                q3, v3 = pin.integrate(model, q, h * v2), v + h * a2
                a3 = accel(q3, v3, law(t + h, q3, v3))
                q4, v4 = pin.integrate(model, q, dt * v3), v + dt * a3
                a4 = accel(q4, v4, law(t + dt, q4, v4))
                q = pin.integrate(model, q, dt / 6.0 * (v + 2 * v2 + 2 * v3 + v4))
                v = v + dt / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
                raise SimulationError(
                    f"free-floating simulation of {robot.name} diverged at t = {t + dt:.4f} s (trajectory {index}); "
                    "lower the gains or the step"
                )
            if bar is not None:
                bar.update(1)
        out["t"].append(np.arange(n_rec) * every * dt)
        for key in ("q", "v", "a", "tau"):
            out[key].append(rec[key])
        out["trajectory"].append(np.full(n_rec, index, dtype=np.int64))
        if bar is not None:
            bar.update(config.n_steps - n_rec * every)
    if bar is not None:
        bar.close()
    q, v, a = (np.concatenate(out[k]) for k in ("q", "v", "a"))
    tau_clean = np.zeros((q.shape[0], nv))
    tau_clean[:, va] = np.concatenate(out["tau"])
    tau = tau_clean.copy()
    if config.noise_std:
        tau[:, va] += rng.normal(0.0, config.noise_std, (tau.shape[0], n))
    truth = decomposition_truth(true, q, v, a)
    metadata = {
        "simulator": "free_floating",
        "config": config.to_dict(),
        "seed": int(config.seed),
        "robot": robot.name,
        **truth_metadata(true),
        "integrator": f"{config.integrator}, step {config.dt} s, pin.integrate on the configuration manifold",
        "conventions": "Pinocchio: q quaternion xyzw, base twist local; no contact, gravity on",
    }
    return TrajectoryDataset(
        t=np.concatenate(out["t"]), q=q, v=v, a=a, tau=tau, robot=robot.name,
        trajectory=np.concatenate(out["trajectory"]), extras={"tau_noiseless": tau_clean, **truth},
        metadata=metadata,
    )
