"""Floating base in contact: MuJoCo simulates the "true robot" standing on a floor, as an independent engine.

The robot stands in a stance (the SRDF's standing pose of the catalogue robot, base height from forward
kinematics so that the feet touch the floor) under joint PD control with a static feed-forward from the CAD
model, plus a sum-of-sinusoids excitation of every joint (legs and arms) and random pushes on the base.
Joint friction of the true robot (:meth:`TrueRobot.friction`) opposes the motion.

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
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin

from ..config import Config
from ..conventions import GRAVITY, friction_torque
from ..data.dataset import TrajectoryDataset
from ..errors import ConfigError, SimulationError, unknown_name_error
from ..robots.robot_model import RobotModel
from .true_robot import as_true_robot, truth_metadata
from .mujoco_model import MjcfOptions, MujocoRobot, build_mujoco_model, foot_geometries, quat_xyzw_to_matrix

__all__ = [
    "ContactSimConfig",
    "simulate_contact",
    "stance_configuration",
    "srdf_states",
    "pd_gains",
    "STANCE_PREFERENCE",
]

STANCE_PREFERENCE = ("standing_with_arm_up", "standing", "standing_with_arm_home", "default")
"""SRDF ``group_state`` names tried in this order when no stance is named."""

_LIMIT_MARGIN = 0.02  # rad, references stay this far inside finite joint limits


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
            "seed": isinstance(self.seed, (int, np.integer)),
        }
        for name, ok in checks.items():
            if not ok:
                raise ConfigError(f"ContactSimConfig.{name} has an invalid value {getattr(self, name)!r}")
        if self.pd_frequency * 2 * np.pi * self.timestep > 0.5:
            raise ConfigError(
                f"ContactSimConfig.pd_frequency {self.pd_frequency} Hz is too high for timestep {self.timestep} s "
                "(2π·f·dt must stay below 0.5 for the explicit PD loop)"
            )

    @property
    def n_record(self) -> int:
        """Number of recorded samples."""
        return int(round(self.duration / (self.timestep * self.decimation)))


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


def _joint_amplitudes(robot: RobotModel, leg: float, arm: float) -> np.ndarray:
    """(n_actuated,) excitation bound per joint: ``leg`` on chains that carry a contact frame, else ``arm``."""
    model = robot.model
    leg_joints = {int(model.frames[robot.frame_id(f)].parentJoint) for f in robot.contact_frames}
    amp = np.empty(robot.n_actuated)
    offset = robot.nv - robot.n_actuated
    for chain in robot.chains:
        is_leg = bool(leg_joints & set(chain.joint_ids))
        amp[chain.v_slice.start - offset:chain.v_slice.stop - offset] = leg if is_leg else arm
    return amp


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
    kp: np.ndarray
    kd: np.ndarray
    tau_ff: np.ndarray
    effort: np.ndarray
    n_settle: int
    n_steps: int
    t_all: np.ndarray
    q_ref: np.ndarray
    dv_ref: np.ndarray
    push: np.ndarray


@dataclass(frozen=True)
class _Recording:
    """Arrays filled at the recorded steps (MuJoCo coordinates; forces world frame)."""

    qpos: np.ndarray
    qvel: np.ndarray
    qacc: np.ndarray
    tau_motor: np.ndarray
    friction: np.ndarray
    push: np.ndarray
    forces: np.ndarray
    points: np.ndarray
    in_contact: np.ndarray
    gap: np.ndarray

    @classmethod
    def empty(cls, n_record: int, m: mujoco.MjModel, n_act: int, n_feet: int) -> "_Recording":
        return cls(
            qpos=np.empty((n_record, m.nq)), qvel=np.empty((n_record, m.nv)), qacc=np.empty((n_record, m.nv)),
            tau_motor=np.empty((n_record, n_act)), friction=np.empty((n_record, n_act)),
            push=np.empty((n_record, 3)), forces=np.zeros((n_record, n_feet, 3)),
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
    """Stance, PD gains, feed-forward, torque limits, joint references and base pushes of every step."""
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
    q_ref = np.clip(q_stance[robot.nq - n_act:] + dq_ref, lo + _LIMIT_MARGIN, hi - _LIMIT_MARGIN)
    weight = robot.total_mass * float(np.linalg.norm(GRAVITY))
    push = (_push_schedule(config, t_all, 0.0, config.push_force_ratio * weight, rng)
            if robot.floating_base else np.zeros((n_steps, 3)))
    return _ControlPlan(q_stance=q_stance, kp=kp, kd=kd, tau_ff=tau_ff, effort=effort, n_settle=n_settle,
                        n_steps=n_steps, t_all=t_all, q_ref=q_ref, dv_ref=dv_ref, push=push)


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
    gen_force = np.zeros((1, m.nv))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=plan.n_steps, desc=f"MuJoCo {robot.name}", unit="step")
    record_every = config.decimation
    r = rec_arrays
    for k in range(plan.n_steps):
        qj, vj = d.qpos[jq], d.qvel[jv]
        tau = plan.tau_ff + plan.kp * (plan.q_ref[k] - qj) + plan.kd * (plan.dv_ref[k] - vj)
        np.clip(tau, -plan.effort, plan.effort, out=tau)
        fric = friction_torque(vj, true.coulomb, true.viscous)  # = true.friction(v) on the joints
        d.ctrl[ctrl_ids] = tau
        d.qfrc_applied[:] = 0.0
        d.qfrc_applied[jv] = -fric
        if base_body is not None:
            d.xfrc_applied[base_body, :3] = plan.push[k]
        rec = k - plan.n_settle
        record = rec >= 0 and rec % record_every == 0
        if record:
            i = rec // record_every
            r.qpos[i], r.qvel[i] = d.qpos, d.qvel
            r.tau_motor[i], r.friction[i], r.push[i] = tau, fric, plan.push[k]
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
        gravity = np.asarray(robot.model.gravity.linear)
        extras.update({
            "push": push_gen,
            "push_force": rec.push,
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
    """Simulate the true robot standing, excited and pushed, in MuJoCo; record a data set.

    Parameters
    ----------
    true_robot : TrueRobot or RobotModel
        A RobotModel is simulated as its own true robot (CAD bodies, no friction).
    config : ContactSimConfig, optional
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    TrajectoryDataset
        See the module docstring for the recorded fields; ``robot`` is the robot's name, the metadata hold
        the config, seeds, stance, gains and foot spheres.

    Raises
    ------
    SimulationError
        The simulation diverged (non-finite state, or the base fell below the floor), with the time; or a
        floating-base robot has no contact frames.
    """
    config = config or ContactSimConfig()
    true = as_true_robot(true_robot)
    robot = true.robot
    _check_can_stand(robot)
    mjr: MujocoRobot = build_mujoco_model(robot, MjcfOptions(
        timestep=config.timestep, floor=robot.floating_base, friction=config.floor_friction,
        foot_radius=config.foot_radius, solver_tolerance=config.solver_tolerance))
    plan = _control_plan(robot, true.cad, config, np.random.default_rng(config.seed))
    d = mjr.new_data()
    mjr.set_state(d, plan.q_stance)
    mujoco.mj_forward(mjr.model, d)
    rec = _step_and_record(true, mjr, d, plan, config, progress)

    q = mjr.q_from_qpos(rec.qpos)
    v = mjr.v_from_qvel(q, rec.qvel)
    a = mjr.a_from_qacc(q, v, rec.qacc)
    tau_full = np.zeros((config.n_record, robot.nv))
    tau_full[:, robot.actuated_v_slice] = rec.tau_motor
    extras = _truth_extras(robot, q, v, a, rec)
    contact_forces, contact_extras = _contact_records(robot, mjr, q, rec)
    extras.update(contact_extras)
    t = np.arange(config.n_record) * config.timestep * config.decimation
    metadata = {
        "simulator": "mujoco",
        "mujoco_version": mujoco.__version__,
        "config": config.to_dict(),
        "seed": int(config.seed),
        "robot": robot.name,
        **truth_metadata(true),
        "stance": plan.q_stance.tolist(),
        "kp": plan.kp.tolist(),
        "kd": plan.kd.tolist(),
        "feet": [dataclasses.asdict(f) for f in mjr.feet],
        "contact_frames": [f.frame for f in mjr.feet],
        "solver_acceleration_gap": float(rec.gap.max()),
        "conventions": "Pinocchio: q quaternion xyzw, base twist local; forces world frame, on the robot",
    }
    return TrajectoryDataset(
        t=t, q=q, v=v, a=a, tau=tau_full, robot=robot.name, contact_forces=contact_forces, extras=extras,
        metadata=metadata,
    )
