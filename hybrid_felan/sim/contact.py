"""Floating base in contact: MuJoCo simulates the "true robot" standing on a floor, as an independent engine.

The robot stands in a stance (the SRDF's standing pose of the catalogue robot, base height from forward
kinematics so that the feet touch the floor) under joint PD control with a static feed-forward from the CAD
model, plus a sum-of-sinusoids excitation of every joint (legs and arms) and random pushes on the base.
Joint friction of the true robot (:meth:`TrueRobot.friction`) opposes the motion.

Scripted motions of the legs (``ContactSimConfig.motion``, see :data:`MOTIONS`), on top of which the leg and
arm excitations and the pushes still act:

- ``"excite"``: the legs' references are the stance (plus their excitation);
- ``"weight_shift"``: the base moves on a horizontal circle (radius ``shift_amplitude``, period
  ``shift_period``, radius ramped in over ``ramp``; ``ramp = 0`` starts with a step) with its orientation
  and every foot fixed in the world;
- ``"foot_lift"``: the base shifts until the whole-body centre of mass is ``support_margin`` inside the
  support polygon of the other feet, the load leaves the chosen foot, the foot rises straight up by
  ``lift_height``, holds, comes back down, takes its load again and the base shifts back (quintic
  profiles, timing in :class:`ContactSimConfig`).

Their leg references come from a damped least-squares inverse kinematics of the CAD model (base at its
commanded position, each foot's rolling point, see :class:`_LegKinematics`, on its world target), solved
every 5 ms and joined by cubic splines that also give the reference velocities. The feed-forward is the
CAD model's inverse dynamics along the reference with the base rows balanced by minimum-norm foot forces;
while the lifted foot is unloaded and loaded again it blends between the split over all feet and over the
others (a blend of two balanced splits is one), so that no foot is asked for a force it cannot give. The
leg excitation acts on top: its default amplitude (0.15 rad) makes the robot shuffle; a clean scripted
motion wants ``leg_amplitude`` of a few hundredths of a radian or 0.

What is recorded, per sample (Pinocchio conventions, see :mod:`hybrid_felan.sim.mujoco_model`):

- ``q, v, a``: state and acceleration at the sample; ``a = M⁻¹(applied + Jᵀ·contact forces − bias)`` from
  MuJoCo's quantities of that step, converted: MuJoCo's ``qacc`` up to its constraint solver's convergence
  (extras ``solver_gap`` (N,): ``max |qacc − a|`` in MuJoCo's coordinates, m/s² or rad/s², its maximum in
  ``metadata['solver_acceleration_gap']``; usually < 1e-9, now and then ~1e-4 when a line search stops early
  at a contact change);
- ``tau`` (nv,): ``Sᵀτ_motor``, the motor torques (zero on the base rows);
- ``contact_forces[frame]`` (3,): world-frame force of the floor on that foot (sum over its contacts);
- extras ``inertial``, ``coriolis``, ``gravity`` (nv,): the true robot's ``H a``, ``C ν``, ``g`` (Pinocchio,
  the split of :func:`hybrid_felan.sim.excitation.decomposition_truth`); ``friction`` (nv,): joint friction
  torque (``Sᵀ`` of ``true_robot.friction(v)``), applied as ``−friction``; ``push`` (nv,): generalised force of the
  base push; ``push_force`` (3,): the push, world frame, at the base body's centre of mass; ``contact_moment`` (n_feet, 3): world-frame moment of each
  foot's contact forces about the contact frame's origin (the force acts on the foot sphere's surface, not
  at the frame origin); ``contact_point`` (n_feet, 3): world position where it acts (NaN-free: the frame
  origin when the foot is in the air); ``contact_state`` (n_feet,) bool; ``imu_gyro`` (3,) base-frame
  angular velocity, rad/s; ``imu_acc`` (3,) base-frame specific force ``Rᵀ(p̈ − g)`` at the base origin, m/s².

With these the true robot's equation of motion holds to rounding (about 1e-15 relative)::

    rnea_true(q, v, a) = tau − friction + push + Σ_c (J_c,linᵀ f_c + J_c,angᵀ m_c)

with ``J_c`` the world-aligned frame Jacobian of contact frame ``c`` (``RobotModel.frame_jacobian``). The
point-force model ``Σ J_c,linᵀ f_c`` alone misses the moments ``m_c`` (of the order ``r·|f_tangential|``).

Flexible joints
---------------
A true robot whose joint effects have ``flexibility`` ``K > 0`` (:mod:`hybrid_felan.sim.joint_effects`) is
simulated with a rotor of inertia ``B`` behind a spring on those joints (:class:`MjcfOptions` ``flexible_joints``).
The drive acts on the rotor and, as on a series-elastic or harmonic-drive robot, its PD loop reads the motor
encoder (collocated: feedback through the spring on the link angle can destabilise the loop), with the reference
corrected for the spring's deflection under the feed-forward::

    τ_m = τ_ff + kp (θ_ref − θ) + kd (θ̇_ref − θ̇),   θ_ref = q_ref + τ_ff / K,   θ̇_ref = q̇_ref + τ̇_ff / K

with the rigid joint's gains (so ``K → ∞`` is the rigid simulation with armature ``B``). The rotors start at
the static equilibrium ``θ = q + τ_ff / K`` with zero velocity. The explicit loop needs
``h²(kp + K)/B + 2h·kd/B ≤ 2`` (``h`` the timestep) on every rotor. What is recorded changes on those joints:
``tau`` is the motor torque ``τ_m`` (what the drive applies); ``q, v, a`` and the truth terms stay the links';
extras ``motor_position``, ``motor_velocity``, ``motor_acceleration`` (N, n_actuated), rad, rad/s, rad/s², the
motors' ``θ, θ̇, θ̈`` (the links' on rigid joints), ``spring_torque`` (N, n_actuated), N·m, ``K (θ − q)``, the
torque the link receives (``τ_m`` on rigid joints), and ``motor_inertial`` (N, nv) ``B θ̈`` (zero elsewhere), all
of time ``t`` like the torques (a sensor delay shifts only ``q, v, a``);
the rotors have no friction, so ``τ_m = B θ̈ + K (θ − q)`` and::

    rnea_true(q, v, a) = Sᵀ spring_torque − friction + push + Σ_c (J_c,linᵀ f_c + J_c,angᵀ m_c)
                       = tau − motor_inertial − friction + push + Σ_c (…)
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
from scipy.interpolate import CubicSpline

from ..config import Config, is_number
from ..conventions import GRAVITY, friction_torque
from ..data.dataset import TrajectoryDataset
from ..errors import ConfigError, SimulationError, unknown_name_error
from ..robots.robot_model import RobotModel
from .joint_effects import delayed
from .true_robot import as_true_robot, truth_metadata
from .mujoco_model import MjcfOptions, MujocoRobot, build_mujoco_model, foot_geometries, quat_xyzw_to_matrix

__all__ = [
    "ContactSimConfig",
    "MOTIONS",
    "simulate_contact",
    "stance_configuration",
    "srdf_states",
    "pd_gains",
    "STANCE_PREFERENCE",
]

STANCE_PREFERENCE = ("standing_with_arm_up", "standing", "standing_with_arm_home", "default")
"""SRDF ``group_state`` names tried in this order when no stance is named."""

MOTIONS = ("excite", "weight_shift", "foot_lift")
"""Scripted leg motions of :func:`simulate_contact` (``ContactSimConfig.motion``)."""

_LIMIT_MARGIN = 0.02  # rad, references stay this far inside finite joint limits
_IK_TOLERANCE = 1e-9  # m, foot position error at which the inverse kinematics stops
_IK_ITERATIONS = 50
_IK_DAMPING = 1e-6  # squared damping λ² of the least-squares steps, m²
_KNOT_SPACING = 0.005  # s, scripted motions: inverse kinematics every 5 ms, cubic splines in between


@dataclass(frozen=True)
class ContactSimConfig(Config):
    """Settings of :func:`simulate_contact` (SI units).

    Attributes
    ----------
    duration : float, s
        Recorded time.
    settle : float, s
        Simulated before recording, without excitation or pushes (the robot lands on its feet).
    ramp : float, s
        The excitation amplitude ramps from 0 to 1 over this time at the start of the recording.
    timestep : float, s
        MuJoCo physics step (semi-implicit Euler).
    decimation : int
        Record every ``decimation``-th physics step.
    pd_frequency : float, Hz
        Closed-loop natural frequency of each joint's PD loop: ``kp = (2πf)² H_jj``, ``kd = 2ζ(2πf) H_jj`` with
        ``H_jj`` the CAD mass-matrix diagonal at the stance.
    pd_damping : float
        Damping ratio ζ of the PD loops.
    leg_amplitude, arm_amplitude : float, rad
        Bound of each joint's excitation (sum of sinusoids) around the stance, legs (chains with a contact
        frame) and arms (the other chains).
    n_sines : int
        Sinusoids per joint.
    frequency_band : (float, float), Hz
        Their frequencies are uniform in this band.
    motion : str
        Scripted leg motion, one of :data:`MOTIONS` (see the module docstring).
    shift_amplitude : float, m
        ``"weight_shift"``: radius of the base's horizontal circle (its centre of mass moves with it).
    shift_period : float, s
        ``"weight_shift"``: time of one turn of the circle.
    lift_foot : str or None
        ``"foot_lift"``: contact frame of the lifted foot; ``None``: the first contact frame.
    lift_height : float, m
        ``"foot_lift"``: how high the foot rises above its stance position.
    lift_start : float, s
        ``"foot_lift"``: recorded time at which the base starts shifting.
    lift_duration : float, s
        ``"foot_lift"``: the foot's swing, from leaving its stance position to being back: up, hold and down
        take a third each.
    lift_transition : float, s
        ``"foot_lift"``: duration of each base shift; the load leaves the foot (and comes back) in half of it.
        The sequence lasts ``3·lift_transition + lift_duration`` from ``lift_start`` and must end within
        ``duration``.
    support_margin : float, m
        ``"foot_lift"``: distance of the centre of mass (its horizontal projection, with the foot up) inside
        the support polygon of the other feet.
    hand_load : (3,) float or None, N
        A force on the robot at its end effector's frame origin (world axes: ``(0, 0, -20)`` is a 2-kg object
        held), from ``hand_load_start`` (s of recorded time), ramped in over ``hand_load_ramp`` s; recorded as
        ``extras["hand_force"]`` and in the generalised ``push``. None: no load.
    push_rate : float, 1/s
        Mean number of pushes per second (Poisson); 0 disables pushes.
    push_force_ratio : float
        Push force magnitude as a fraction of the robot's weight ``m·|g|``; horizontal, random direction.
    push_duration : float, s
    floor_friction : float
        Coulomb friction coefficient between feet and floor.
    foot_radius : float or None, m
        Contact sphere radius; ``None``: the URDF's foot sphere (see
        :func:`hybrid_felan.sim.mujoco_model.foot_geometries`).
    stance : str or None
        SRDF ``group_state`` name; ``None``: the first of :data:`STANCE_PREFERENCE` that exists.
    base_clearance : float, m
        Initial height of the lowest foot above the floor.
    torque_limits : bool
        Clip motor torques to the URDF effort limits.
    solver_tolerance : float
        MuJoCo constraint solver tolerance (tight: the recorded ``a`` is then consistent with the forces).
    seed : int
        Seeds the excitation and the pushes.
    """

    duration: float = 2.0
    settle: float = 0.3
    ramp: float = 0.5
    timestep: float = 1e-3
    decimation: int = 1
    pd_frequency: float = 10.0
    pd_damping: float = 1.0
    leg_amplitude: float = 0.15
    arm_amplitude: float = 0.4
    n_sines: int = 5
    frequency_band: tuple[float, float] = (0.2, 2.0)
    motion: str = "excite"
    shift_amplitude: float = 0.03
    shift_period: float = 2.0
    lift_foot: str | None = None
    lift_height: float = 0.08
    lift_start: float = 0.2
    lift_duration: float = 0.6
    lift_transition: float = 0.4
    support_margin: float = 0.04
    hand_load: tuple[float, float, float] | None = None
    hand_load_start: float = 0.5
    hand_load_ramp: float = 0.2
    push_rate: float = 0.5
    push_force_ratio: float = 0.1
    push_duration: float = 0.1
    floor_friction: float = 1.0
    foot_radius: float | None = None
    stance: str | None = None
    base_clearance: float = 0.0
    torque_limits: bool = True
    solver_tolerance: float = 1e-10
    seed: int = 0

    def __post_init__(self):
        band = tuple(float(x) for x in self.frequency_band)
        object.__setattr__(self, "frequency_band", band)
        if self.hand_load is not None:
            load = tuple(float(x) for x in self.hand_load) if len(self.hand_load) == 3 else None
            if load is None or not all(np.isfinite(load)):
                raise ConfigError(f"ContactSimConfig.hand_load must be three finite numbers (N), got {self.hand_load!r}")
            object.__setattr__(self, "hand_load", load)
        if not (np.isfinite(self.hand_load_start) and self.hand_load_start >= 0 and np.isfinite(self.hand_load_ramp)
                and self.hand_load_ramp >= 0):
            raise ConfigError(f"ContactSimConfig.hand_load_start / hand_load_ramp must be finite and >= 0, got "
                              f"{self.hand_load_start!r}, {self.hand_load_ramp!r}")
        checks = {
            "duration": self.duration > 0, "settle": self.settle >= 0, "ramp": self.ramp >= 0,
            "timestep": 0 < self.timestep <= 0.01,
            "decimation": isinstance(self.decimation, (int, np.integer)) and self.decimation >= 1,
            "pd_frequency": self.pd_frequency > 0, "pd_damping": self.pd_damping >= 0,
            "leg_amplitude": self.leg_amplitude >= 0, "arm_amplitude": self.arm_amplitude >= 0,
            "n_sines": isinstance(self.n_sines, (int, np.integer)) and self.n_sines >= 1,
            "frequency_band": len(band) == 2 and 0 < band[0] <= band[1],
            "push_rate": self.push_rate >= 0, "push_force_ratio": self.push_force_ratio >= 0,
            "push_duration": self.push_duration > 0, "floor_friction": self.floor_friction > 0,
            "foot_radius": self.foot_radius is None or self.foot_radius > 0,
            "base_clearance": self.base_clearance >= 0, "solver_tolerance": self.solver_tolerance > 0,
            "seed": isinstance(self.seed, (int, np.integer)) and not isinstance(self.seed, bool) and self.seed >= 0,
            "motion": isinstance(self.motion, str) and self.motion in MOTIONS,
            "shift_amplitude": is_number(self.shift_amplitude) and self.shift_amplitude >= 0,
            "shift_period": is_number(self.shift_period) and self.shift_period > 0,
            "lift_foot": self.lift_foot is None or (isinstance(self.lift_foot, str) and self.lift_foot != ""),
            "lift_height": is_number(self.lift_height) and self.lift_height > 0,
            "lift_start": is_number(self.lift_start) and self.lift_start >= 0,
            "lift_duration": is_number(self.lift_duration) and self.lift_duration > 0,
            "lift_transition": is_number(self.lift_transition) and self.lift_transition > 0,
            "support_margin": is_number(self.support_margin) and self.support_margin >= 0,
        }
        for name in ("duration", "settle", "ramp", "timestep", "pd_frequency", "pd_damping", "leg_amplitude",
                     "arm_amplitude", "push_rate", "push_force_ratio", "push_duration", "floor_friction",
                     "base_clearance", "solver_tolerance"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float, np.floating)) and np.isfinite(value)):
                raise ConfigError(f"ContactSimConfig.{name} must be a finite number, got {value!r}")
        for name, ok in checks.items():
            if not ok:
                valid = f" (valid: {', '.join(MOTIONS)})" if name == "motion" else ""
                raise ConfigError(f"ContactSimConfig.{name} has an invalid value {getattr(self, name)!r}{valid}")
        if self.pd_frequency * 2 * np.pi * self.timestep > 0.5:
            raise ConfigError(
                f"ContactSimConfig.pd_frequency {self.pd_frequency} Hz is too high for timestep {self.timestep} s "
                "(2π·f·dt must stay below 0.5 for the explicit PD loop)"
            )
        if self.motion == "foot_lift" and self.lift_end > self.duration + 1e-12:
            raise ConfigError(
                f"ContactSimConfig.duration {self.duration} s ends before the foot_lift sequence does "
                f"(lift_start + 3·lift_transition + lift_duration = {self.lift_end:g} s)"
            )

    @property
    def n_record(self) -> int:
        """Number of recorded samples."""
        return int(round(self.duration / (self.timestep * self.decimation)))

    @property
    def lift_end(self) -> float:
        """Recorded time (s) at which the ``"foot_lift"`` sequence is over (the base back in the stance)."""
        return self.lift_start + 3 * self.lift_transition + self.lift_duration


# ---------------------------------------------------------------------- stance
def _srdf_candidates(robot: RobotModel) -> list[Path]:
    if robot.urdf_path is None:
        return []
    folder = robot.urdf_path.parent.parent / "srdf"
    if not folder.is_dir():
        return []
    own = folder / f"{robot.urdf_path.stem}.srdf"
    others = sorted(p for p in folder.glob("*.srdf") if p != own)
    return ([own] if own.is_file() else []) + others


def srdf_states(robot: RobotModel) -> dict[str, dict[str, float]]:
    """Named joint configurations (SRDF ``group_state``) that cover every actuated joint of ``robot``.

    Looks in the ``srdf`` folder beside the URDF's folder (the example-robot-data layout), the SRDF named
    like the URDF first. Joints the robot does not have (locked fingers) are ignored.

    Returns
    -------
    dict state name -> {joint name: value (rad or m)}
    """
    states: dict[str, dict[str, float]] = {}
    needed = set(robot.joint_names)
    for path in _srdf_candidates(robot):
        try:
            root = ET.parse(path).getroot()
        except ET.ParseError:
            continue
        for state in root.iter("group_state"):
            values = {}
            for joint in state.iter("joint"):
                text = joint.get("value", "").split()
                if joint.get("name") in needed and len(text) == 1:
                    values[joint.get("name")] = float(text[0])
            if needed <= values.keys() and state.get("name") not in states:
                states[state.get("name")] = values
    return states


def _limits(robot: RobotModel) -> tuple[np.ndarray, np.ndarray]:
    """(n_actuated,) finite lower / upper position limits (±inf where the URDF gives none)."""
    first = robot.nq - robot.n_actuated
    lo = np.array(robot.model.lowerPositionLimit, dtype=float)[first:]
    hi = np.array(robot.model.upperPositionLimit, dtype=float)[first:]
    bad = ~(np.isfinite(lo) & np.isfinite(hi)) | (np.abs(lo) > 1e3) | (np.abs(hi) > 1e3)
    lo[bad], hi[bad] = -np.inf, np.inf
    return lo, hi


def _leg_mask(robot: RobotModel) -> np.ndarray:
    """(n_actuated,) bool: the joint belongs to a chain that carries a contact frame (a leg)."""
    model = robot.model
    leg_joints = {int(model.frames[robot.frame_id(f)].parentJoint) for f in robot.contact_frames}
    mask = np.zeros(robot.n_actuated, dtype=bool)
    offset = robot.nv - robot.n_actuated
    for chain in robot.chains:
        mask[chain.v_slice.start - offset:chain.v_slice.stop - offset] = bool(leg_joints & set(chain.joint_ids))
    return mask


def _joint_amplitudes(robot: RobotModel, leg: float, arm: float) -> np.ndarray:
    """(n_actuated,) excitation bound per joint: ``leg`` on chains that carry a contact frame, else ``arm``."""
    return np.where(_leg_mask(robot), leg, arm)


def stance_configuration(
    robot: RobotModel,
    *,
    state: str | None = None,
    foot_radius: float | None = None,
    clearance: float = 0.0,
    margin: np.ndarray | float = 0.0,
) -> np.ndarray:
    """A standing configuration: the SRDF's pose, base level, feet on the floor ``z = 0``.

    Parameters
    ----------
    robot : RobotModel
    state : str, optional
        SRDF state name (default: the first of :data:`STANCE_PREFERENCE`, else the first state found, else
        the neutral configuration).
    foot_radius : float, optional
        As in :func:`~hybrid_felan.sim.mujoco_model.foot_geometries`.
    clearance : float, m
        Height of the lowest foot sphere above the floor.
    margin : float or (n_actuated,), rad
        Joints are moved at least this far inside their finite limits (room for the excitation).

    Returns
    -------
    (nq,) configuration; for a floating base the base height is set by forward kinematics so that the lowest
    point of the lowest foot sphere is ``clearance`` above the floor, the base orientation is the identity.

    Raises
    ------
    RobotModelError
        An unknown state name (the message lists the available ones).
    """
    states = srdf_states(robot)
    q = robot.neutral()
    first = robot.nq - robot.n_actuated
    if state is not None and state not in states:
        raise unknown_name_error("stance state", state, states)
    chosen = state or next((s for s in STANCE_PREFERENCE if s in states), next(iter(states), None))
    if chosen is not None:
        values = states[chosen]
        q[first:] = [values[name] for name in robot.joint_names]
    lo, hi = _limits(robot)
    margin = np.broadcast_to(np.asarray(margin, dtype=float), lo.shape)
    room = np.minimum(margin + _LIMIT_MARGIN, 0.5 * (hi - lo))
    q[first:] = np.clip(q[first:], lo + room, hi - room)
    if robot.floating_base and robot.contact_frames:
        q[:7] = [0, 0, 0, 0, 0, 0, 1.0]
        data = robot.new_data()
        pin.forwardKinematics(robot.model, data, q)
        lowest = min(
            data.oMi[foot.joint_id].act(np.asarray(foot.center))[2] - foot.radius
            for foot in foot_geometries(robot, foot_radius=foot_radius)
        )
        q[2] = clearance - lowest
    return q


def pd_gains(robot: RobotModel, q: np.ndarray, frequency: float, damping: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint PD gains ``kp = ω² H_jj``, ``kd = 2ζω H_jj`` (ω = 2π·frequency) at configuration ``q``.

    Returns
    -------
    kp : (n_actuated,) N·m/rad
    kd : (n_actuated,) N·m·s/rad
    """
    inertia = np.diag(robot.mass_matrix(q))[robot.actuated_v_slice]
    omega = 2 * np.pi * frequency
    return omega ** 2 * inertia, 2 * damping * omega * inertia


def _static_feedforward(cad: RobotModel, q: np.ndarray) -> np.ndarray:
    """(n_actuated,) joint torques that hold ``q`` statically, feet forces of minimum norm (CAD model)."""
    g = cad.gravity(q)
    if not cad.floating_base or not cad.contact_frames:
        return g[cad.actuated_v_slice]
    jac = cad.contact_jacobian(q)
    forces = np.linalg.lstsq(jac[:, :6].T, g[:6], rcond=None)[0]
    return (g - jac.T @ forces)[cad.actuated_v_slice]


# ---------------------------------------------------------------------- excitation and pushes
def _excitation(config: ContactSimConfig, amp: np.ndarray, rng: np.random.Generator):
    """Sum-of-sinusoids parameters, each (n_actuated, n_sines): amplitudes (rad), ω (rad/s), phases (rad)."""
    n, k = amp.shape[0], config.n_sines
    weights = rng.uniform(0.2, 1.0, (n, k))
    amplitudes = amp[:, None] * weights / weights.sum(axis=1, keepdims=True)
    omegas = 2 * np.pi * rng.uniform(*config.frequency_band, (n, k))
    phases = rng.uniform(0, 2 * np.pi, (n, k))
    return amplitudes, omegas, phases


def _references(t: np.ndarray, t0: float, ramp: float, amplitudes, omegas, phases):
    """(n_steps, n_act) position offsets (rad) and their time derivatives (rad/s) at times ``t``."""
    s = np.clip((t - t0) / ramp, 0.0, 1.0) if ramp > 0 else (t >= t0).astype(float)
    r = s * s * (3 - 2 * s)  # smoothstep ramp
    dr = np.where((s > 0) & (s < 1), 6 * s * (1 - s) / max(ramp, 1e-12), 0.0)
    arg = t[:, None, None] * omegas[None] + phases[None]
    base = np.sum(amplitudes[None] * np.sin(arg), axis=2)
    dbase = np.sum(amplitudes[None] * omegas[None] * np.cos(arg), axis=2)
    return r[:, None] * base, dr[:, None] * base + r[:, None] * dbase


def _push_schedule(config: ContactSimConfig, t: np.ndarray, t0: float, magnitude: float,
                   rng: np.random.Generator) -> np.ndarray:
    """(n_steps, 3) world-frame push force at each physics step (N)."""
    force = np.zeros((t.shape[0], 3))
    n_push = rng.poisson(config.push_rate * config.duration) if config.push_rate > 0 else 0
    starts = t0 + rng.uniform(0.0, config.duration, n_push)
    angles = rng.uniform(0.0, 2 * np.pi, n_push)
    for start, angle in zip(starts, angles):
        active = (t >= start) & (t < start + config.push_duration)
        force[active] += magnitude * np.array([np.cos(angle), np.sin(angle), 0.0])
    return force


# ---------------------------------------------------------------------- scripted motions
def _smooth(s: np.ndarray) -> np.ndarray:
    """Quintic smoothstep of ``s`` clipped to [0, 1]: 0 → 1 with zero velocity and acceleration at both ends."""
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10.0 + s * (6.0 * s - 15.0))


class _LegKinematics:
    """Kinematics of the legs of the CAD model for scripted motions: damped least-squares inverse kinematics of
    the feet's rolling points, and the feed-forward torques of a reference motion.

    A foot's *rolling point* is ``p = c − r·(φ × ẑ)``: ``c`` the foot sphere's centre, ``r`` its radius, ``φ``
    the rotation vector of the foot from its stance orientation (world frame). A sphere rolling on the floor
    without slipping moves its centre by ``r·(Δφ × ẑ)``, so ``p`` stays where it is: holding ``p`` fixed asks
    the foot to roll, as it does under friction, instead of spinning in place (the feet would roll anyway
    and carry the base further than commanded).
    """

    def __init__(self, cad: RobotModel, q_stance: np.ndarray, foot_radius: float | None):
        self.robot = cad
        self.model, self.data = cad.model, cad.new_data()
        self.feet = foot_geometries(cad, foot_radius=foot_radius)
        self.centers = [np.asarray(f.center) for f in self.feet]
        self.frame_ids = [cad.frame_id(f) for f in cad.contact_frames]
        legs = np.flatnonzero(_leg_mask(cad))
        self.q_cols = cad.nq - cad.n_actuated + legs
        self.v_cols = cad.nv - cad.n_actuated + legs
        pin.forwardKinematics(self.model, self.data, q_stance)
        self.rest = [self.data.oMi[f.joint_id].rotation.copy() for f in self.feet]

    def rolling_points(self, q: np.ndarray) -> np.ndarray:
        """(n_feet, 3) world positions of the feet's rolling points at ``q`` (nq,), m."""
        pin.forwardKinematics(self.model, self.data, q)
        return self._points()

    def _points(self) -> np.ndarray:
        out = np.empty((len(self.feet), 3))
        for k, (foot, rest) in enumerate(zip(self.feet, self.rest)):
            placement = self.data.oMi[foot.joint_id]
            phi = pin.log3(placement.rotation @ rest.T)
            out[k] = placement.act(self.centers[k])
            out[k, 0] -= foot.radius * phi[1]  # − r·(φ × ẑ) = −r·(φ_y, −φ_x, 0)
            out[k, 1] += foot.radius * phi[0]
        return out

    def com(self, q: np.ndarray) -> np.ndarray:
        """(3,) world position of the whole-body centre of mass at ``q``, m."""
        return np.array(pin.centerOfMass(self.model, self.data, q))

    def solve(self, q_seed: np.ndarray, base: np.ndarray, targets: np.ndarray, t: float) -> np.ndarray:
        """(nq,) configuration with the base at ``base`` (3,), m (orientation of ``q_seed``), and the rolling
        points on ``targets`` (n_feet, 3), m, from the leg joints of ``q_seed`` (arm joints kept).

        Damped least squares ``Δq = Jᵀ(J Jᵀ + λ²)⁻¹ e`` with ``J = J_c + r·[ẑ]ₓ J_ω`` (small-rotation Jacobian
        of the rolling point; the residual is exact).

        Raises
        ------
        SimulationError
            A target the legs cannot reach (named with the time ``t``, s).
        """
        model, data = self.model, self.data
        q = np.array(q_seed, dtype=float)
        q[:3] = base
        lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        z_cross = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        for _ in range(_IK_ITERATIONS):
            pin.computeJointJacobians(model, data, q)
            err = (targets - self._points()).ravel()
            if np.abs(err).max() < _IK_TOLERANCE:
                return q
            rows = []
            for foot, center in zip(self.feet, self.centers):
                jac = pin.getJointJacobian(model, data, foot.joint_id, lwa)[:, self.v_cols]
                arm = data.oMi[foot.joint_id].rotation @ center
                lin = jac[:3] - pin.skew(arm) @ jac[3:]  # the sphere centre's velocity
                rows.append(lin + foot.radius * z_cross @ jac[3:])
            jac = np.concatenate(rows)
            q[self.q_cols] += jac.T @ np.linalg.solve(jac @ jac.T + _IK_DAMPING * np.eye(err.size), err)
        worst = int(np.argmax(np.abs(err).reshape(-1, 3).max(axis=1)))
        raise SimulationError(
            f"{self.robot.name}: the scripted motion asks for a position of {self.feet[worst].frame} that the "
            f"leg cannot reach at t = {t:.3f} s (error {np.abs(err).max():.2e} m); reduce shift_amplitude, "
            "lift_height or support_margin"
        )

    def track(self, q_start: np.ndarray, base: np.ndarray, targets: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(n, nq) configurations for base positions (n, 3) and rolling-point targets (n, n_feet, 3), m, each
        solve warm-started from the previous one."""
        out = np.empty((t.shape[0], q_start.shape[0]))
        q = q_start
        for k in range(t.shape[0]):
            if k > 0 and np.array_equal(base[k], base[k - 1]) and np.array_equal(targets[k], targets[k - 1]):
                out[k] = out[k - 1]
                continue
            q = out[k] = self.solve(q, base[k], targets[k], float(t[k]))
        return out

    def feedforward(self, q: np.ndarray, v: np.ndarray, a: np.ndarray,
                    supports: list[np.ndarray]) -> list[np.ndarray]:
        """Joint torques (n, n_actuated), N·m, that make the CAD model follow the reference ``q`` (n, nq),
        ``v, a`` (n, nv) (Pinocchio's conventions): ``τ = (rnea(q, ν, ν̇) − J_cᵀ f)`` on the actuated rows, ``f``
        the minimum-norm feet forces (world frame, at the contact frames) that balance the base rows. One
        result per support set, a (n_feet,) bool mask of the feet that carry the robot.
        """
        model, data = self.model, self.data
        lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        act = self.robot.actuated_v_slice
        out = [np.empty((q.shape[0], self.robot.n_actuated)) for _ in supports]
        for k in range(q.shape[0]):
            tau_id = pin.rnea(model, data, q[k], v[k], a[k])
            pin.computeJointJacobians(model, data, q[k])
            pin.updateFramePlacements(model, data)
            jac = np.stack([pin.getFrameJacobian(model, data, f, lwa)[:3] for f in self.frame_ids])
            for mask, tau in zip(supports, out):
                jc = jac[mask].reshape(-1, model.nv)
                forces = np.linalg.lstsq(jc[:, :6].T, tau_id[:6], rcond=None)[0]
                tau[k] = (tau_id - jc.T @ forces)[act]
        return out


def _knot_indices(n_steps: int, timestep: float) -> np.ndarray:
    """Physics steps at which a scripted motion's inverse kinematics is solved (every ``_KNOT_SPACING``, and
    the last step)."""
    every = max(1, int(round(_KNOT_SPACING / timestep)))
    return np.unique(np.append(np.arange(0, n_steps, every), n_steps - 1))


def _reference_motion(legs: _LegKinematics, t: np.ndarray, knots: np.ndarray, q_stance: np.ndarray,
                      base: np.ndarray, targets: np.ndarray, supports: list[np.ndarray]):
    """Reference configurations and feed-forward torques at every step from the inverse kinematics at knots.

    Parameters
    ----------
    t : (n_steps,) s
        Step times.
    knots : (n_knots,) int
        Steps (:func:`_knot_indices`) at which ``base`` (n_knots, 3), m, and the rolling-point ``targets``
        (n_knots, n_feet, 3), m, are given.
    q_stance : (nq,)
        Start of the inverse kinematics; its base orientation is kept.
    supports : list of (n_feet,) bool
        Feet sets that carry the robot, one feed-forward each.

    Returns
    -------
    q_joints, dq_joints : (n_steps, n_actuated), rad and rad/s
        The actuated part of the cubic spline through the knots' configurations and its derivative.
    taus : list of (n_steps, n_actuated), N·m
        :meth:`_LegKinematics.feedforward` at the knots (velocities and accelerations from the spline),
        interpolated by a cubic spline.
    """
    t_knots = t[knots]
    q_knots = legs.track(q_stance, base, targets, t_knots)
    first = legs.robot.nq - legs.robot.n_actuated
    if knots.shape[0] < 2:  # a single step: nothing moves
        rest = np.zeros((1, legs.robot.nv))
        return q_knots[:, first:], np.zeros((1, legs.robot.n_actuated)), legs.feedforward(q_knots, rest, rest,
                                                                                           supports)
    spline = CubicSpline(t_knots, q_knots, axis=0)
    rot = pin.Quaternion(q_stance[6], q_stance[3], q_stance[4], q_stance[5]).toRotationMatrix()

    def derivative(order):  # the base orientation is fixed: ν_lin = Rᵀṗ, ν̇_lin = Rᵀp̈, ω = 0
        dq = spline(t_knots, order)
        out = np.zeros((t_knots.shape[0], legs.robot.nv))
        out[:, :3] = dq[:, :3] @ rot
        out[:, 6:] = dq[:, 7:]
        return out

    taus = legs.feedforward(q_knots, derivative(1), derivative(2), supports)
    return (spline(t)[:, first:], spline(t, 1)[:, first:],
            [CubicSpline(t_knots, tau, axis=0)(t) for tau in taus])


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """(n_hull, 2) vertices of the convex hull of (n, 2) points, counter-clockwise (monotone chain)."""
    pts = sorted(map(tuple, np.asarray(points, dtype=float)))

    def half(seq):
        out: list[tuple] = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out[:-1]

    return np.array(half(pts) + half(pts[::-1]))


def _inside_distances(hull: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(n_edges,) signed distances of the point ``p`` (2,) inside each edge of a counter-clockwise hull, m."""
    edges = np.roll(hull, -1, axis=0) - hull
    normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1) / np.linalg.norm(edges, axis=1, keepdims=True)
    return np.einsum("ij,ij->i", p - hull, normals)


@dataclass(frozen=True)
class _MotionReferences:
    """Joint references (n_steps, n_actuated), rad, their rates, rad/s, and feed-forward torques
    (n_steps, n_actuated), N·m, of a scripted motion, and what the metadata record about it."""

    q_joints: np.ndarray
    dq_joints: np.ndarray
    tau_ff: np.ndarray
    info: dict


def _weight_shift(cad: RobotModel, config: ContactSimConfig, q_stance: np.ndarray,
                  t: np.ndarray) -> _MotionReferences:
    """The base on a horizontal circle of radius ``shift_amplitude`` (ramped in), every foot fixed."""
    legs = _LegKinematics(cad, q_stance, config.foot_radius)
    knots = _knot_indices(t.shape[0], config.timestep)
    tk = t[knots]
    radius = config.shift_amplitude * (_smooth(tk / config.ramp) if config.ramp > 0 else (tk >= 0).astype(float))
    angle = 2 * np.pi * tk / config.shift_period
    base = q_stance[:3] + radius[:, None] * np.stack([np.cos(angle), np.sin(angle), np.zeros_like(tk)], axis=1)
    targets = np.broadcast_to(legs.rolling_points(q_stance), (tk.shape[0], len(legs.feet), 3))
    q, dq, (tau_ff,) = _reference_motion(legs, t, knots, q_stance, base, targets,
                                         [np.ones(len(legs.feet), dtype=bool)])
    return _MotionReferences(q_joints=q, dq_joints=dq, tau_ff=tau_ff,
                             info={"name": "weight_shift", "radius": float(config.shift_amplitude),
                                   "period": float(config.shift_period)})


def _support_target(legs: _LegKinematics, q_up: np.ndarray, feet: np.ndarray, lifted: int,
                    config: ContactSimConfig) -> np.ndarray:
    """(2,) horizontal centre-of-mass target, m: from the centre of mass at ``q_up`` towards the vertex centroid
    of the support polygon of the other feet (``feet`` (n_feet, 3), m), just far enough to be
    ``support_margin`` inside every edge.

    Raises
    ------
    ConfigError
        ``support_margin`` larger than the polygon allows (the message gives the largest possible).
    """
    others = [k for k in range(feet.shape[0]) if k != lifted]
    if len(others) < 3:
        raise SimulationError(f"{legs.robot.name}: lifting a foot leaves {len(others)} feet, no support polygon")
    hull = _convex_hull(feet[others, :2])
    centroid = hull.mean(axis=0)
    room = float(_inside_distances(hull, centroid).min())
    if config.support_margin >= room:
        raise ConfigError(
            f"ContactSimConfig.support_margin {config.support_margin} m does not fit in the support polygon of "
            f"{', '.join(legs.feet[k].frame for k in others)} (its vertex centroid is {room:.3f} m inside)"
        )
    com = legs.com(q_up)[:2]
    d_com, d_centroid = _inside_distances(hull, com), _inside_distances(hull, centroid)
    short = d_com < config.support_margin
    alpha = float(np.max((config.support_margin - d_com[short]) / (d_centroid[short] - d_com[short]),
                         initial=0.0))
    return com + alpha * (centroid - com)


def _foot_lift(cad: RobotModel, config: ContactSimConfig, q_stance: np.ndarray,
               t: np.ndarray) -> _MotionReferences:
    """Shift the base over the other feet, unload the foot, lift it, put it back, load it, shift back."""
    frames = cad.contact_frames
    foot = frames[0] if config.lift_foot is None else config.lift_foot
    if foot not in frames:
        raise ConfigError(f"ContactSimConfig.lift_foot {foot!r} is not a contact frame of {cad.name}; valid: "
                          f"{', '.join(frames)}")
    lifted = frames.index(foot)
    legs = _LegKinematics(cad, q_stance, config.foot_radius)
    span, swing = config.lift_transition, config.lift_duration
    t_shifted = config.lift_start + span
    t_off = t_shifted + 0.5 * span
    t_on = t_off + swing
    t_back = t_on + 0.5 * span

    feet = legs.rolling_points(q_stance)
    up = feet.copy()
    up[lifted, 2] += config.lift_height
    q_up = legs.solve(q_stance, q_stance[:3], up, config.lift_start)
    target = _support_target(legs, q_up, feet, lifted, config)
    offset = np.zeros(3)
    for _ in range(_IK_ITERATIONS):  # the base offset that puts the centre of mass (foot up) on the target
        q_up = legs.solve(q_up, q_stance[:3] + offset, up, config.lift_start)
        miss = target - legs.com(q_up)[:2]
        if np.abs(miss).max() < _IK_TOLERANCE:
            break
        offset[:2] += miss

    knots = _knot_indices(t.shape[0], config.timestep)
    tk = t[knots]
    shift = _smooth((tk - config.lift_start) / span) - _smooth((tk - t_back) / span)
    third = swing / 3
    height = config.lift_height * (_smooth((tk - t_off) / third) - _smooth((tk - t_on + third) / third))
    base = q_stance[:3] + shift[:, None] * offset
    targets = np.repeat(feet[None], tk.shape[0], axis=0)
    targets[:, lifted, 2] += height
    supports = [np.ones(len(frames), dtype=bool), np.arange(len(frames)) != lifted]
    q, dq, (tau_all, tau_others) = _reference_motion(legs, t, knots, q_stance, base, targets, supports)
    # the load leaves the foot before it rises and comes back after it is down: blend the two splits
    unload = _smooth((t - t_shifted) / (0.5 * span)) - _smooth((t - t_on) / (0.5 * span))
    tau_ff = (1 - unload[:, None]) * tau_all + unload[:, None] * tau_others
    return _MotionReferences(q_joints=q, dq_joints=dq, tau_ff=tau_ff, info={
        "name": "foot_lift", "lift_foot": foot, "com_target": target.tolist(), "base_offset": offset.tolist(),
        "shift_start": float(config.lift_start), "unload_start": float(t_shifted), "lift_off": float(t_off),
        "touch_down": float(t_on), "loaded": float(t_back), "shift_end": float(config.lift_end),
    })


_MOTION_PLANS = {"weight_shift": _weight_shift, "foot_lift": _foot_lift}


# ---------------------------------------------------------------------- the simulator
def _frame_origins(robot: RobotModel, q: np.ndarray, frames: list[str]) -> np.ndarray:
    """(N, n_frames, 3) world positions of frames, one forward-kinematics pass per sample."""
    model, data = robot.model, robot.new_data()
    ids = [robot.frame_id(f) for f in frames]
    out = np.empty((q.shape[0], len(ids), 3))
    for i in range(q.shape[0]):
        pin.framesForwardKinematics(model, data, q[i])
        for k, fid in enumerate(ids):
            out[i, k] = data.oMf[fid].translation
    return out


def _foot_contacts(m: mujoco.MjModel, d: mujoco.MjData, foot_of_geom: np.ndarray, forces: np.ndarray,
                   points: np.ndarray, in_contact: np.ndarray) -> None:
    """Accumulate, in place and per foot, the world-frame contact force on the robot (n_feet, 3), the contact
    point (n_feet, 3) and whether the foot is pushed (n_feet,), from a step's forward computations.

    ``foot_of_geom`` (ngeom,) maps a geom id to its foot index, -1 for other geoms.
    """
    ncon = d.ncon
    if ncon == 0:
        return
    contacts = d.contact
    geoms = contacts.geom
    local = np.empty((ncon, 6))
    for c in range(ncon):
        mujoco.mj_contactForce(m, d, c, local[c])
    # contact frame rows: normal (from geom1 to geom2), tangents; the force is geom1's on geom2
    world = np.einsum("nji,nj->ni", contacts.frame.reshape(ncon, 3, 3), local[:, :3])
    second = foot_of_geom[geoms[:, 1]]
    foot = np.where(second >= 0, second, foot_of_geom[geoms[:, 0]])
    world[second < 0] *= -1.0
    for c in np.flatnonzero(foot >= 0):
        forces[foot[c]] += world[c]
        points[foot[c]] = contacts.pos[c]
        in_contact[foot[c]] |= local[c, 0] > 0


@dataclass(frozen=True)
class _ControlPlan:
    """Everything the stepping loop needs, fixed before the first step (one row per MuJoCo step)."""

    q_stance: np.ndarray
    motion: dict
    kp: np.ndarray
    kd: np.ndarray
    tau_ff: np.ndarray  # (n_steps, n_actuated)
    effort: np.ndarray
    n_settle: int
    n_steps: int
    t_all: np.ndarray
    q_ref: np.ndarray
    dv_ref: np.ndarray
    push: np.ndarray
    hand: np.ndarray | None = None  # (n_steps, 3) world force at the end effector, N


@dataclass(frozen=True)
class _Recording:
    """Arrays filled at the recorded steps (MuJoCo coordinates; forces world frame)."""

    qpos: np.ndarray
    qvel: np.ndarray
    qacc: np.ndarray
    tau_motor: np.ndarray
    friction: np.ndarray
    push: np.ndarray
    hand: np.ndarray
    forces: np.ndarray
    points: np.ndarray
    in_contact: np.ndarray
    gap: np.ndarray

    @classmethod
    def empty(cls, n_record: int, m: mujoco.MjModel, n_act: int, n_feet: int) -> "_Recording":
        return cls(
            qpos=np.empty((n_record, m.nq)), qvel=np.empty((n_record, m.nv)), qacc=np.empty((n_record, m.nv)),
            tau_motor=np.empty((n_record, n_act)), friction=np.empty((n_record, n_act)),
            push=np.empty((n_record, 3)), hand=np.zeros((n_record, 3)), forces=np.zeros((n_record, n_feet, 3)),
            points=np.zeros((n_record, n_feet, 3)), in_contact=np.zeros((n_record, n_feet), dtype=bool),
            gap=np.zeros(n_record),
        )


def _check_can_stand(robot: RobotModel) -> None:
    if robot.floating_base and not robot.contact_frames:
        raise SimulationError(
            f"{robot.name}: a floating-base robot without contact frames has nothing to stand on; give "
            "contact_frames to RobotModel.from_urdf (or use the free-floating simulator)"
        )


def _control_plan(robot: RobotModel, cad: RobotModel, config: ContactSimConfig,
                  rng: np.random.Generator) -> _ControlPlan:
    """Stance, PD gains, feed-forward, torque limits, joint references (stance or scripted motion, plus the
    excitation) and base pushes of every step."""
    n_act = robot.n_actuated
    act = robot.actuated_v_slice
    amp = _joint_amplitudes(robot, config.leg_amplitude, config.arm_amplitude)
    q_stance = stance_configuration(cad, state=config.stance, foot_radius=config.foot_radius,
                                    clearance=config.base_clearance, margin=amp)
    kp, kd = pd_gains(cad, q_stance, config.pd_frequency, config.pd_damping)
    tau_ff = _static_feedforward(cad, q_stance)
    lo, hi = _limits(robot)
    effort = np.array(robot.model.effortLimit, dtype=float)[act]
    effort = np.where(np.isfinite(effort) & (effort < 1e6) & (effort > 0), effort, np.inf)
    if not config.torque_limits:
        effort = np.full(n_act, np.inf)

    n_settle = int(round(config.settle / config.timestep))
    n_steps = n_settle + config.n_record * config.decimation
    t_all = (np.arange(n_steps) - n_settle) * config.timestep
    amplitudes, omegas, phases = _excitation(config, amp, rng)
    dq_ref, dv_ref = _references(t_all, 0.0, config.ramp, amplitudes, omegas, phases)
    if config.motion == "excite":
        q_joints = q_stance[robot.nq - n_act:]
        tau_ff = np.broadcast_to(tau_ff, (n_steps, n_act))
        motion = {"name": "excite"}
    else:
        if not robot.floating_base:
            raise ConfigError(f"ContactSimConfig.motion {config.motion!r} needs a floating-base robot with "
                              f"feet; {robot.name} has a fixed base")
        scripted = _MOTION_PLANS[config.motion](cad, config, q_stance, t_all)
        q_joints, tau_ff, motion = scripted.q_joints, scripted.tau_ff, scripted.info
        dv_ref = dv_ref + scripted.dq_joints
    q_ref = np.clip(q_joints + dq_ref, lo + _LIMIT_MARGIN, hi - _LIMIT_MARGIN)
    weight = robot.total_mass * float(np.linalg.norm(GRAVITY))
    push = (_push_schedule(config, t_all, 0.0, config.push_force_ratio * weight, rng)
            if robot.floating_base else np.zeros((n_steps, 3)))
    hand = None
    if config.hand_load is not None:
        if robot.end_effector is None or not robot.floating_base:
            raise ConfigError(f"ContactSimConfig.hand_load needs a floating-base robot with an end effector; "
                              f"{robot.name} has none")
        ramp = np.clip((t_all - config.hand_load_start) / max(config.hand_load_ramp, 1e-12), 0.0, 1.0)
        hand = (ramp * ramp * (3 - 2 * ramp))[:, None] * np.asarray(config.hand_load)[None, :]
    return _ControlPlan(q_stance=q_stance, motion=motion, kp=kp, kd=kd, tau_ff=tau_ff, effort=effort, n_settle=n_settle,
                        n_steps=n_steps, t_all=t_all, q_ref=q_ref, dv_ref=dv_ref, push=push, hand=hand)


def _step_and_record(true, mjr: MujocoRobot, d: mujoco.MjData, plan: _ControlPlan, config: ContactSimConfig,
                     progress: bool) -> _Recording:
    """Run every MuJoCo step under PD control, friction and pushes; record every ``decimation``-th step."""
    robot = true.robot
    m = mjr.model
    n_feet = len(mjr.feet)
    foot_of_geom = np.full(m.ngeom, -1, dtype=np.int64)
    foot_of_geom[mjr.foot_geom_ids] = np.arange(n_feet)
    rec_arrays = _Recording.empty(config.n_record, m, robot.n_actuated, n_feet)
    jq, jv, ctrl_ids = mjr.joint_qpos, mjr.joint_qvel, mjr.actuator_ids
    base_body = mjr.base_body_id
    floating = robot.floating_base
    if plan.hand is not None:  # the end effector's MuJoCo body and the frame's origin in it
        ee = robot.model.frames[robot.frame_id(robot.end_effector)]
        hand_body, hand_local = int(mjr.body_ids[ee.parentJoint - 1]), np.array(ee.placement.translation)
    gen_force = np.zeros((1, m.nv))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=plan.n_steps, desc=f"MuJoCo {robot.name}", unit="step")
    record_every = config.decimation
    r = rec_arrays
    effects = true.effects
    mq, mv = mjr.motor_qpos, mjr.motor_qvel  # the PD reads the motors: the rotors of flexible joints
    for k in range(plan.n_steps):
        qj, vj = d.qpos[jq], d.qvel[jv]
        tau = plan.tau_ff[k] + plan.kp * (plan.q_ref[k] - d.qpos[mq]) + plan.kd * (plan.dv_ref[k] - d.qvel[mv])
        np.clip(tau, -plan.effort, plan.effort, out=tau)
        fric = friction_torque(vj, true.coulomb, true.viscous)  # = true.friction(v) on the joints
        if effects is not None:  # joint effects oppose like friction; MuJoCo's joint angles are Pinocchio's
            fric = fric + effects.torque(qj, vj)
        d.ctrl[ctrl_ids] = tau
        d.qfrc_applied[:] = 0.0
        d.qfrc_applied[jv] = -fric
        if base_body is not None:
            d.xfrc_applied[base_body, :3] = plan.push[k]
        if plan.hand is not None:  # a force at the frame's origin = that force and its moment at the body's CoM
            point = d.xpos[hand_body] + d.xmat[hand_body].reshape(3, 3) @ hand_local
            d.xfrc_applied[hand_body, :3] = plan.hand[k]
            d.xfrc_applied[hand_body, 3:] = np.cross(point - d.xipos[hand_body], plan.hand[k])
        rec = k - plan.n_settle
        record = rec >= 0 and rec % record_every == 0
        if record:
            i = rec // record_every
            r.qpos[i], r.qvel[i] = d.qpos, d.qvel
            r.tau_motor[i], r.friction[i], r.push[i] = tau, fric, plan.push[k]
            if plan.hand is not None:
                r.hand[i] = plan.hand[k]
        mujoco.mj_step(m, d)
        if record:
            # The acceleration that the recorded forces produce, M⁻¹(smooth + Jᵀ·contact forces), from the
            # step's factorised M: it equals d.qacc up to the solver's convergence, which now and then stops
            # early (a failed line search near a contact change, ~1e-4 m/s²); this keeps the recorded
            # equation of motion exact, the integrated trajectory is unchanged.
            np.add(d.qfrc_smooth, d.qfrc_constraint, out=gen_force[0])
            mujoco.mj_solveM(m, d, r.qacc[i:i + 1], gen_force)
            r.gap[i] = np.abs(r.qacc[i] - d.qacc).max()
            _foot_contacts(m, d, foot_of_geom, r.forces[i], r.points[i], r.in_contact[i])
            if not np.all(np.isfinite(d.qacc)) or (floating and d.qpos[2] < 0):
                raise SimulationError(
                    f"{robot.name}: MuJoCo simulation diverged at t = {plan.t_all[k]:.3f} s (base height "
                    f"{d.qpos[2]:.3f} m)"
                )
        if bar is not None and (k % 200 == 199 or k == plan.n_steps - 1):
            bar.update(k + 1 - bar.n)
    if bar is not None:
        bar.close()
    return rec_arrays


def _motor_side_plan(robot: RobotModel, effects, plan: _ControlPlan, config: ContactSimConfig) -> _ControlPlan:
    """The plan with the flexible joints' references on the motor side, ``θ_ref = q_ref + τ_ff / K`` and
    ``θ̇_ref = q̇_ref + τ̇_ff / K`` (``τ̇_ff`` by central differences over the steps).

    Raises
    ------
    ConfigError
        A timestep too coarse for a rotor's explicit PD loop (``h²(kp + K)/B + 2h·kd/B > 2``), naming the joint
        and the largest timestep that fits.
    """
    flex = effects.flexible
    stiffness, inertia = effects.flexibility[flex], effects.motor_inertia[flex]
    kp, kd, h = plan.kp[flex], plan.kd[flex], config.timestep
    a, b = (kp + stiffness) / inertia, 2.0 * kd / inertia  # the bound is a h² + b h ≤ 2
    bad = np.flatnonzero(a * h * h + b * h > 2.0)
    if bad.size:
        j = int(bad[0])
        largest = (np.sqrt(b[j] ** 2 + 8.0 * a[j]) - b[j]) / (2.0 * a[j])
        unit = 10.0 ** (np.floor(np.log10(largest)) - 2)
        largest = np.floor(largest / unit) * unit  # three digits, rounded down: the value shown fits
        name = np.asarray(robot.joint_names)[flex][j]
        raise ConfigError(
            f"ContactSimConfig.timestep {h} s is too coarse for the rotor of flexible joint {str(name)!r} (K = "
            f"{stiffness[j]:g} N·m/rad, B = {inertia[j]:g} kg·m², kp = {kp[j]:.4g}, kd = {kd[j]:.4g}): the explicit "
            f"motor PD needs h²(kp + K)/B + 2h·kd/B <= 2, a timestep <= {largest:.3g} s (or a lower pd_frequency)")
    compliance = np.divide(1.0, effects.flexibility, out=np.zeros(robot.n_actuated), where=flex)  # rad/(N·m)
    tau_ff = np.asarray(plan.tau_ff)
    rate = np.gradient(tau_ff, h, axis=0) if tau_ff.shape[0] > 1 else np.zeros_like(tau_ff)
    return dataclasses.replace(plan, q_ref=plan.q_ref + tau_ff * compliance, dv_ref=plan.dv_ref + rate * compliance)


def _motor_extras(robot: RobotModel, effects, mjr: MujocoRobot, q: np.ndarray, rec: _Recording) -> dict:
    """Extras ``motor_position``, ``motor_velocity``, ``motor_acceleration``, ``spring_torque`` (N, n_actuated)
    and ``motor_inertial`` (N, nv) of a simulation with flexible joints (module docstring)."""
    flex = effects.flexible
    theta = rec.qpos[:, mjr.motor_qpos]
    theta_ddot = rec.qacc[:, mjr.motor_qvel]
    spring = rec.tau_motor.copy()
    link = q[:, robot.nq - robot.n_actuated:]
    spring[:, flex] = effects.flexibility[flex] * (theta[:, flex] - link[:, flex])
    motor_inertial = np.zeros((q.shape[0], robot.nv))
    motor_inertial[:, robot.actuated_v_slice] = np.where(flex, effects.motor_inertia * theta_ddot, 0.0)
    return {"motor_position": theta, "motor_velocity": rec.qvel[:, mjr.motor_qvel],
            "motor_acceleration": theta_ddot, "spring_torque": spring, "motor_inertial": motor_inertial}


def _truth_extras(robot: RobotModel, q: np.ndarray, v: np.ndarray, a: np.ndarray, rec: _Recording) -> dict:
    """The decomposition truth, the solver gap and, on a floating base, the push and the IMU signals."""
    n_record, nv = q.shape[0], robot.nv
    friction_full = np.zeros((n_record, nv))
    friction_full[:, robot.actuated_v_slice] = rec.friction
    gravity_torque = robot.gravity(q)
    extras: dict[str, np.ndarray] = {
        # the split of decomposition_truth, by cheaper passes: H a = rnea(q, 0, a) − g, C ν = nle(q, ν) − g
        "inertial": robot.rnea(q, np.zeros_like(v), a) - gravity_torque,
        "coriolis": robot.nonlinear_effects(q, v) - gravity_torque,
        "gravity": gravity_torque,
        "friction": friction_full,
        "solver_gap": rec.gap,
    }
    if robot.floating_base:
        rot = quat_xyzw_to_matrix(q[:, 3:7])
        lin, omega = v[:, :3], v[:, 3:6]
        base_com = np.asarray(robot.model.inertias[1].lever)
        push_local = np.einsum("nji,nj->ni", rot, rec.push)
        push_gen = np.zeros((n_record, nv))
        push_gen[:, :3] = push_local
        push_gen[:, 3:6] = np.cross(base_com, push_local)
        loaded = np.flatnonzero(np.abs(rec.hand).sum(axis=1) > 0)
        if loaded.size:  # the end effector's load: J_linᵀ f (world-aligned frame Jacobian at the frame's origin)
            model, data, fid = robot.model, robot.model.createData(), robot.frame_id(robot.end_effector)
            for i in loaded:
                J = pin.computeFrameJacobian(model, data, q[i], fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
                push_gen[i] += J[:3].T @ rec.hand[i]
        gravity = np.asarray(robot.model.gravity.linear)
        extras.update({
            "push": push_gen,
            "push_force": rec.push,
            "hand_force": rec.hand.copy(),
            "imu_gyro": omega.copy(),
            "imu_acc": a[:, :3] + np.cross(omega, lin) - np.einsum("nji,j->ni", rot, gravity),
        })
    return extras


def _contact_records(robot: RobotModel, mjr: MujocoRobot, q: np.ndarray, rec: _Recording) -> tuple[dict, dict]:
    """(contact_forces by frame, extras ``contact_moment`` / ``contact_point`` / ``contact_state``)."""
    if not mjr.feet:
        return {}, {}
    # where a foot is in the air, report its frame origin as the (unused) contact point
    origins = _frame_origins(robot, q, [f.frame for f in mjr.feet])
    points = np.where(rec.in_contact[..., None], rec.points, origins)
    moments = np.cross(points - origins, rec.forces)  # about each contact frame's origin
    contact_forces = {f.frame: rec.forces[:, k] for k, f in enumerate(mjr.feet)}
    return contact_forces, {"contact_moment": moments, "contact_point": points, "contact_state": rec.in_contact}


def simulate_contact(true_robot, config: ContactSimConfig | None = None, *,
                     progress: bool = False) -> TrajectoryDataset:
    """Simulate the true robot standing (or in a scripted motion), excited and pushed, in MuJoCo; record a
    data set.

    Parameters
    ----------
    true_robot : TrueRobot or RobotModel
        A RobotModel is simulated as its own true robot (CAD bodies, no friction). Joints with joint-effect
        ``flexibility > 0`` get a rotor behind a spring (module docstring, "Flexible joints").
    config : ContactSimConfig, optional
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    TrajectoryDataset
        See the module docstring for the recorded fields; ``robot`` is the robot's name, the metadata hold
        the config, seeds, stance, gains and foot spheres (with flexible joints also ``flexible_joints``, a
        description, and ``flexible_joint_names``).

    Raises
    ------
    SimulationError
        The simulation diverged (non-finite state, or the base fell below the floor), with the time; or a
        floating-base robot has no contact frames; a scripted motion asks for an unreachable foot position.
    ConfigError
        A scripted motion on a fixed-base robot, an unknown ``lift_foot`` (the message lists the contact
        frames), a ``support_margin`` that does not fit in the support polygon, or a timestep too coarse for a
        flexible joint's rotor (the message names the joint and the largest timestep that fits).
    RobotModelError
        A flexible joint without a positive motor inertia (naming the joint).
    """
    config = config or ContactSimConfig()
    true = as_true_robot(true_robot)
    effects = true.effects
    flexible = effects is not None and bool(effects.flexible.any())
    robot = true.robot
    _check_can_stand(robot)
    mjr: MujocoRobot = build_mujoco_model(true, MjcfOptions(
        timestep=config.timestep, floor=robot.floating_base, friction=config.floor_friction,
        foot_radius=config.foot_radius, solver_tolerance=config.solver_tolerance, flexible_joints=flexible))
    plan = _control_plan(robot, true.cad, config, np.random.default_rng(config.seed))
    d = mjr.new_data()
    if flexible:  # the motor-side references; the rotors at the static equilibrium θ = q + τ_ff / K
        plan = _motor_side_plan(robot, effects, plan, config)
        motor = plan.q_stance[robot.nq - robot.n_actuated:] + np.divide(
            plan.tau_ff[0], effects.flexibility, out=np.zeros(robot.n_actuated), where=effects.flexible)
        mjr.set_state(d, plan.q_stance, motor_position=motor)
    else:
        mjr.set_state(d, plan.q_stance)
    mujoco.mj_forward(mjr.model, d)
    rec = _step_and_record(true, mjr, d, plan, config, progress)

    q = mjr.q_from_qpos(rec.qpos)
    v = mjr.v_from_qvel(q, rec.qvel)
    a = mjr.a_from_qacc(q, v, rec.qacc)
    tau_full = np.zeros((config.n_record, robot.nv))
    tau_full[:, robot.actuated_v_slice] = rec.tau_motor
    extras = _truth_extras(robot, q, v, a, rec)
    if true.effects is not None:  # the joint effects were applied with the friction: move their q-only part
        conservative, _ = true.joint_effects(q, v)
        extras["gravity"][:, robot.actuated_v_slice] += conservative
        extras["friction"][:, robot.actuated_v_slice] -= conservative
        extras["joint_effects"] = np.zeros_like(extras["friction"])
        extras["joint_effects"][:, robot.actuated_v_slice] = rec.friction - true.friction(v)
    if flexible:
        extras.update(_motor_extras(robot, effects, mjr, q, rec))
    contact_forces, contact_extras = _contact_records(robot, mjr, q, rec)
    extras.update(contact_extras)
    t = np.arange(config.n_record) * config.timestep * config.decimation
    delay = 0.0 if true.effects is None else true.effects.delay
    if delay:  # the sensors report the states of t − delay beside the torques and forces of t
        extras.update(q_true=q, v_true=v, a_true=a)
        q, v, a = (delayed(t, x, delay) for x in (q, v, a))
        if robot.floating_base:
            q[:, 3:7] /= np.linalg.norm(q[:, 3:7], axis=1, keepdims=True)
    metadata = {
        "simulator": "mujoco",
        "mujoco_version": mujoco.__version__,
        "config": config.to_dict(),
        "seed": int(config.seed),
        "robot": robot.name,
        **truth_metadata(true),
        "stance": plan.q_stance.tolist(),
        "motion": plan.motion,
        "kp": plan.kp.tolist(),
        "kd": plan.kd.tolist(),
        "feet": [dataclasses.asdict(f) for f in mjr.feet],
        "contact_frames": [f.frame for f in mjr.feet],
        "solver_acceleration_gap": float(rec.gap.max()),
        "conventions": "Pinocchio: q quaternion xyzw, base twist local; forces world frame, on the robot",
        "sensor_delay": (f"q, v, a are the states of t − {delay} s (linear interpolation, the first sample held) "
                         "beside the torques and forces of t; extras q_true, v_true, a_true the states of t"
                         if delay else None),
    }
    if flexible:  # (a rigid robot's metadata stay as they were)
        metadata["flexible_joints"] = (
            f"joints {[robot.joint_names[j] for j in np.flatnonzero(effects.flexible)]} flexible (rotor + spring in "
            "MuJoCo): q, v, a are the links' states, tau the motor torque; the PD reads the motor position theta "
            "against q_ref + tau_ff / K; extras motor_position, motor_velocity, motor_acceleration, spring_torque "
            "K (theta - q) (N, n_actuated), motor_inertial (N, nv) B theta_ddot")
        metadata["flexible_joint_names"] = [robot.joint_names[j] for j in np.flatnonzero(effects.flexible)]
    return TrajectoryDataset(
        t=t, q=q, v=v, a=a, tau=tau_full, robot=robot.name, contact_forces=contact_forces, extras=extras,
        metadata=metadata,
    )
