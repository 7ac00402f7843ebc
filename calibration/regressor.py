"""The stacked, weighted identification regressor with friction / offset columns and parameter masks.

The full parameter vector of a robot is laid out as (see :class:`ParameterLayout`)::

    θ = [π_1 … π_nb (10 each, Pinocchio order, body frames) | π_payload (10, payload frame, optional)
         | f_c (n_act, N·m) | f_v (n_act, N·m·s/rad) | offset (n_act, N·m)]

and the generalised force applied in one sample (:func:`hybrid_felan.data.generalized_force_target`:
``Sᵀτ + push + Σ J_cᵀ f_c``) is linear in it::

    τ_gen = Y(q, ν, ν̇) π_bodies + Y_parent(q, ν, ν̇) A(X_frame) π_payload
        + Sᵀ[f_c·tanh(q̇/v_s) + f_v·q̇ + offset] + armature·q̈

with ``A(X)`` the linear map of a payload's parameters in its frame to the parent body's frame
(``J' = T J Tᵀ`` on pseudo-inertias, ``T`` the homogeneous placement). A :class:`FreeSpec` chooses which
blocks are estimated; the others are held at a prior (CAD or an earlier calibration) and enter the
right-hand side. Only the rows where the target is known are stacked: on a floating base without contact
forces, the rows that no contact reaches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hybrid_felan.conventions import (
    COULOMB_VELOCITY_SCALE, N_INERTIAL, INERTIAL_PARAMETER_NAMES, pseudo_inertia, pseudo_inertia_to_parameters,
)
from hybrid_felan.data import GeneralizedForceTarget, generalized_force_target
from hybrid_felan.errors import ConfigError, DatasetError
from hybrid_felan.robots import RobotModel

__all__ = [
    "FreeSpec", "ParameterLayout", "StackedRegressor", "parse_free", "link_bodies", "payload_map", "payload_attachment",
    "build_regressor", "full_regressor", "predict_torque",
]


def payload_attachment(robot: RobotModel, frame: str) -> tuple[int, pin.SE3]:
    """Parent body row and placement (frame in the parent joint frame) of a payload frame.

    Returns
    -------
    body_index : int
        Row of :meth:`RobotModel.inertial_parameters` that carries the frame.
    placement : pin.SE3
        Pose of ``frame`` in the parent joint frame.
    """
    fid = robot.frame_id(frame)
    f = robot.model.frames[fid]
    if f.parentJoint == 0:
        raise ConfigError(f"payload frame {frame!r} is fixed to the world, not to a moving body")
    return int(f.parentJoint) - 1, pin.SE3(f.placement)


def payload_map(placement: pin.SE3) -> np.ndarray:
    """(10, 10) linear map from payload parameters in its frame to the parent body frame.

    Column k is ``pseudo_inertia_to_parameters(T E_k Tᵀ)`` with ``E_k = J(e_k)`` and ``T`` the (4, 4)
    homogeneous placement: pseudo-inertias transform as second moments of the mass distribution.
    """
    t = placement.homogeneous
    out = np.empty((N_INERTIAL, N_INERTIAL))
    eye = np.eye(N_INERTIAL)
    for k in range(N_INERTIAL):
        out[:, k] = pseudo_inertia_to_parameters(t @ pseudo_inertia(eye[k]) @ t.T)
    return out


@dataclass(frozen=True)
class FreeSpec:
    """Which parameter blocks are identified; the rest stay at the prior.

    Attributes
    ----------
    bodies : tuple of str
        Body (joint) names whose 10 inertial parameters are free.
    payload : str or None
        Frame of a payload whose 10 parameters (in that frame) are free.
    friction : bool
        Coulomb and viscous friction of every actuated joint free.
    offsets : bool
        A constant torque offset of every actuated joint free.
    """

    bodies: tuple[str, ...] = ()
    payload: str | None = None
    friction: bool = True
    offsets: bool = True

    def __post_init__(self):
        object.__setattr__(self, "bodies", tuple(self.bodies))
        if len(set(self.bodies)) != len(self.bodies):
            raise ConfigError(f"free bodies listed twice: {self.bodies}")


def link_bodies(robot: RobotModel) -> dict[str, str]:
    """The body (its joint's name, a row of :meth:`RobotModel.inertial_parameters`) of every URDF link that
    moves; links fixed to the world are not listed.

    Pinocchio merges links joined by fixed (and locked) joints into the body of their moving parent joint, so
    several links map to one body (the Panda's ``panda_link7``, ``panda_hand`` and fingers to
    ``panda_joint7``).
    """
    model = robot.model
    return {f.name: robot.body_names[f.parentJoint - 1] for f in model.frames
            if f.type == pin.FrameType.BODY and f.parentJoint > 0}


def _body_of(robot: RobotModel, name: str, links: dict[str, str]) -> str:
    """The body named by a joint name or a link name (see :func:`link_bodies`)."""
    if name in robot.body_names:
        return name
    if name in links:
        return links[name]
    fixed = {f.name for f in robot.model.frames if f.type == pin.FrameType.BODY and f.parentJoint == 0}
    where = (f"link {name!r} is fixed to the world, not part of a moving body" if name in fixed
             else f"unknown body {name!r}")
    raise ConfigError(f"{where}; name a joint ({', '.join(robot.body_names)}) or a link "
                      f"({', '.join(sorted(links))})")


def parse_free(robot: RobotModel, specs, *, payload_frame: str | None = None, friction: bool = True,
               offsets: bool = True) -> FreeSpec:
    """Build a :class:`FreeSpec` from command-line tokens.

    Parameters
    ----------
    robot : RobotModel
    specs : str or sequence of str
        Tokens ``payload``, ``chain:NAME[,NAME…]`` (``base`` is the trunk), ``bodies:NAME[,NAME…]``, ``all``,
        ``friction`` (friction and offsets only). A body is named by its joint (``panda_joint7``) or by any URDF
        link it holds (``panda_link7``, or ``panda_hand`` fixed to it); naming one body twice frees it once.
    payload_frame : str, optional
        The frame of ``payload`` (default: the robot's end effector).

    Raises
    ------
    ConfigError
        Unknown token or chain; an unknown body or a link fixed to the world (the message lists the valid joint
        and link names).
    """
    tokens = [specs] if isinstance(specs, str) else list(specs)
    bodies: list[str] = []
    payload = None
    for token in tokens:
        kind, _, rest = token.partition(":")
        names = [n for n in rest.split(",") if n]
        if kind == "payload":
            payload = payload_frame or robot.end_effector
            if payload is None:
                raise ConfigError(f"{robot.name} has no end effector: give --payload-frame")
            robot.frame_id(payload)
        elif kind == "chain":
            if not names:
                raise ConfigError("chain: needs chain names, e.g. chain:arm")
            for n in names:
                try:
                    bodies.extend(robot.chain(n).joint_names)
                except Exception as err:
                    raise ConfigError(str(err)) from err
        elif kind == "bodies":
            if not names:
                raise ConfigError("bodies: needs joint or link names, e.g. bodies:" + robot.body_names[-1])
            links = link_bodies(robot)
            bodies.extend(_body_of(robot, n, links) for n in names)
        elif kind == "all":
            bodies.extend(robot.body_names)
        elif kind == "friction":
            pass
        else:
            raise ConfigError(f"unknown --free token {token!r}; valid: payload, chain:NAMES, bodies:NAMES, all, friction")
    ordered = tuple(n for n in robot.body_names if n in set(bodies))
    return FreeSpec(bodies=ordered, payload=payload, friction=friction, offsets=offsets)


@dataclass(frozen=True)
class ParameterLayout:
    """Column layout of the full parameter vector θ of one robot (see the module docstring).

    Attributes
    ----------
    robot : str
    body_names : tuple of str
    joint_names : tuple of str
        Actuated joints (friction / offset columns).
    payload_frame : str or None
    """

    robot: str
    body_names: tuple[str, ...]
    joint_names: tuple[str, ...]
    payload_frame: str | None = None

    @property
    def n_bodies(self) -> int:
        return len(self.body_names)

    @property
    def n_actuated(self) -> int:
        return len(self.joint_names)

    @property
    def inertial(self) -> slice:
        return slice(0, N_INERTIAL * self.n_bodies)

    @property
    def payload(self) -> slice:
        start = N_INERTIAL * self.n_bodies
        return slice(start, start + (N_INERTIAL if self.payload_frame else 0))

    @property
    def coulomb(self) -> slice:
        start = self.payload.stop
        return slice(start, start + self.n_actuated)

    @property
    def viscous(self) -> slice:
        start = self.coulomb.stop
        return slice(start, start + self.n_actuated)

    @property
    def offset(self) -> slice:
        start = self.viscous.stop
        return slice(start, start + self.n_actuated)

    @property
    def size(self) -> int:
        return self.offset.stop

    def body_slice(self, body: str) -> slice:
        k = self.body_names.index(body)
        return slice(N_INERTIAL * k, N_INERTIAL * (k + 1))

    @property
    def names(self) -> tuple[str, ...]:
        """Column names ``body.m``, ``payload.mcx``, ``coulomb.joint``, …"""
        out = [f"{b}.{p}" for b in self.body_names for p in INERTIAL_PARAMETER_NAMES]
        if self.payload_frame:
            out += [f"payload.{p}" for p in INERTIAL_PARAMETER_NAMES]
        for kind in ("coulomb", "viscous", "offset"):
            out += [f"{kind}.{j}" for j in self.joint_names]
        return tuple(out)

    def free_indices(self, free: FreeSpec) -> np.ndarray:
        """Sorted column indices freed by ``free``."""
        idx: list[int] = []
        for b in free.bodies:
            s = self.body_slice(b)
            idx.extend(range(s.start, s.stop))
        if free.payload:
            if free.payload != self.payload_frame:
                raise ConfigError(f"free payload {free.payload!r} but the layout's payload is {self.payload_frame!r}")
            idx.extend(range(self.payload.start, self.payload.stop))
        if free.friction:
            idx.extend(range(self.coulomb.start, self.viscous.stop))
        if free.offsets:
            idx.extend(range(self.offset.start, self.offset.stop))
        return np.array(sorted(idx), dtype=np.int64)

    def full_vector(self, parameters: np.ndarray, payload: np.ndarray | None = None,
                    coulomb=None, viscous=None, offset=None) -> np.ndarray:
        """Assemble θ from its parts (missing friction / offsets / payload: zeros)."""
        theta = np.zeros(self.size)
        theta[self.inertial] = np.asarray(parameters, dtype=float).reshape(-1)
        if self.payload_frame and payload is not None:
            theta[self.payload] = payload
        for s, value in ((self.coulomb, coulomb), (self.viscous, viscous), (self.offset, offset)):
            if value is not None:
                theta[s] = value
        return theta


@dataclass(frozen=True, eq=False)
class StackedRegressor:
    """The weighted regressor of a data set, split into free and frozen columns.

    ``A x ≈ b`` with ``A = W Y[rows, free]`` and ``b = W (target − Y[rows, frozen] θ_frozen − armature·q̈)``
    over the stacked generalised-force rows only, sample-major (``equation = sample·len(rows) + k``).

    Attributes
    ----------
    layout : ParameterLayout
    free : (n_free,) int
        Column indices of θ that are estimated.
    A : (N·n_rows, n_free)
    b : (N·n_rows,)
    weights : (nv,)
        Row weights ``W`` per generalised-force component (1 / N·m); zero on rows not stacked.
    rows : (n_rows,) int
        The generalised-force rows stacked: known in the target and of positive weight.
    source : str
        The target's account of what it summed and why these rows (``GeneralizedForceTarget.source``).
    n_samples : int
    nv : int
    """

    layout: ParameterLayout
    free: np.ndarray
    A: np.ndarray
    b: np.ndarray
    weights: np.ndarray
    rows: np.ndarray
    source: str
    n_samples: int
    nv: int

    @property
    def names(self) -> tuple[str, ...]:
        all_names = self.layout.names
        return tuple(all_names[i] for i in self.free)

    def residual_rms(self, x: np.ndarray) -> np.ndarray:
        """(nv,) unweighted RMS of ``A x − b`` per generalised-force row (N·m; N on base rows), NaN on rows
        not stacked."""
        res = (self.A @ x - self.b).reshape(self.n_samples, self.rows.size)
        out = np.full(self.nv, np.nan)
        out[self.rows] = np.sqrt(np.mean(res ** 2, axis=0)) / self.weights[self.rows]
        return out


def full_regressor(robot: RobotModel, layout: ParameterLayout, q, v, a, payload_placement) -> np.ndarray:
    """(N, nv, layout.size) regressor of θ at samples (N, nq), (N, nv), (N, nv).

    ``payload_placement`` is :func:`payload_attachment` of the layout's payload frame (None without one).
    """
    n = q.shape[0]
    out = np.zeros((n, robot.nv, layout.size))
    y = robot.regressor(q, v, a)
    out[:, :, layout.inertial] = y
    if layout.payload_frame:
        body, placement = payload_placement
        block = y[:, :, N_INERTIAL * body: N_INERTIAL * (body + 1)]
        out[:, :, layout.payload] = block @ payload_map(placement)
    act = robot.actuated_v_slice
    va = v[:, act]
    rows = np.arange(act.start, act.stop)
    cols = np.arange(layout.n_actuated)
    out[:, rows, layout.coulomb.start + cols] = np.tanh(va / COULOMB_VELOCITY_SCALE)
    out[:, rows, layout.viscous.start + cols] = va
    out[:, rows, layout.offset.start + cols] = 1.0
    return out


def _check_weights(robot: RobotModel, weights) -> np.ndarray:
    weights = np.ones(robot.nv) if weights is None else np.asarray(weights, dtype=float)
    if weights.shape != (robot.nv,) or np.any(weights < 0) or not np.all(np.isfinite(weights)):
        raise ConfigError(f"weights must be ({robot.nv},) finite and >= 0")
    return weights


def _stacked_free_columns(robot: RobotModel, layout: ParameterLayout, free: FreeSpec, rows: np.ndarray) -> np.ndarray:
    """The free columns, without the friction / offset columns of joints whose rows are not stacked (their
    torque is not in the equations: they stay at the prior)."""
    unseen = [k for k in range(layout.n_actuated) if robot.actuated_v_slice.start + k not in set(rows.tolist())]
    dropped = [getattr(layout, kind).start + k for kind in ("coulomb", "viscous", "offset") for k in unseen]
    return np.setdiff1d(layout.free_indices(free), np.array(dropped, dtype=np.int64))


def _check_touched(robot: RobotModel, layout: ParameterLayout, free: FreeSpec, idx: np.ndarray, A: np.ndarray,
                   source: str) -> None:
    """Raise when a freed body (or the payload) has all its columns zero on the stacked rows."""
    norms = np.linalg.norm(A, axis=0)
    position = {int(c): k for k, c in enumerate(idx)}

    def untouched(sl: slice) -> bool:
        return all(norms[position[c]] == 0 for c in range(sl.start, sl.stop))

    bodies = [b for b in free.bodies if untouched(layout.body_slice(b))]
    payload = bool(free.payload) and untouched(layout.payload)
    if not bodies and not payload:
        return
    by_chain: dict[str, list[str]] = {}
    for b in bodies:
        by_chain.setdefault(robot.chain_of_joint(b).name, []).append(b)
    named = [f"{', '.join(names)} (chain {chain!r})" for chain, names in by_chain.items()]
    if payload:
        named.append(f"the payload on {free.payload!r}")
    raise DatasetError(
        f"no generalised-force row used touches the free parameters of {'; '.join(named)}: the target is "
        f"{source}. Free only what these rows see, or give the data set its contact forces"
    )


def build_regressor(robot: RobotModel, data, free: FreeSpec, prior: np.ndarray, *,
                    weights: np.ndarray | None = None, chunk: int = 2000,
                    target: GeneralizedForceTarget | None = None) -> StackedRegressor:
    """Stack the weighted regressor of a data set for the freed columns, on the target's known rows.

    Parameters
    ----------
    robot : RobotModel
        The model whose bodies are identified (the CAD model).
    data : TrajectoryDataset
        Checked against ``robot`` (name, nq, nv).
    free : FreeSpec
        Friction / offsets are freed only for joints whose rows are stacked.
    prior : (layout.size,) θ of the frozen columns (CAD or an earlier calibration).
    weights : (nv,) array, optional
        Row weights per generalised-force component (default ones); rows of weight 0 are not stacked.
    chunk : int
        Samples per regressor batch (bounds memory to ``chunk·nv·size`` floats).
    target : GeneralizedForceTarget, optional
        ``generalized_force_target(data, robot)`` if already formed.

    Raises
    ------
    DatasetError
        Data of another robot; no known row; fewer scalar equations than free parameters; a freed body or
        payload that no stacked row touches (the message names the bodies and their chains).
    ConfigError
        Bad prior or weights, nothing free.
    """
    data.check_robot(robot)
    layout = ParameterLayout(robot.name, robot.body_names, robot.joint_names, free.payload)
    prior = np.asarray(prior, dtype=float)
    if prior.shape != (layout.size,):
        raise ConfigError(f"prior must have shape ({layout.size},), got {prior.shape}")
    weights = _check_weights(robot, weights)
    target = generalized_force_target(data, robot) if target is None else target
    rows = np.flatnonzero(target.known_rows & (weights > 0))
    if rows.size == 0:
        raise DatasetError(f"no generalised-force row to fit: the target is {target.source}")
    idx = _stacked_free_columns(robot, layout, free, rows)
    if idx.size == 0:
        raise ConfigError("nothing to identify: no free parameter")
    if len(data) * rows.size < idx.size:
        raise DatasetError(
            f"data set has {len(data)} samples ({len(data) * rows.size} equations on {rows.size} rows) for "
            f"{idx.size} free parameters: at least {int(np.ceil(idx.size / rows.size))} samples are needed"
        )
    frozen = np.setdiff1d(np.arange(layout.size), idx)
    attach = payload_attachment(robot, free.payload) if free.payload else None
    arm = np.zeros(robot.nv)
    arm[robot.actuated_v_slice] = robot.armature
    w = weights[rows]
    A_parts, b_parts = [], []
    for s in range(0, len(data), chunk):
        q, v, a = data.q[s:s + chunk], data.v[s:s + chunk], data.a[s:s + chunk]
        y = full_regressor(robot, layout, q, v, a, attach)[:, rows]
        rhs = target.values[s:s + chunk, rows] - y[:, :, frozen] @ prior[frozen] - (a * arm)[:, rows]
        A_parts.append((y[:, :, idx] * w[None, :, None]).reshape(-1, idx.size))
        b_parts.append((rhs * w[None, :]).reshape(-1))
    A = np.concatenate(A_parts)
    _check_touched(robot, layout, free, idx, A, target.source)
    used = np.zeros(robot.nv)
    used[rows] = w
    return StackedRegressor(layout, idx, A, np.concatenate(b_parts), used, rows, target.source, len(data), robot.nv)


def predict_torque(robot: RobotModel, layout: ParameterLayout, theta: np.ndarray, q, v, a) -> np.ndarray:
    """(N, nv) generalised forces predicted by θ (rigid body, friction, offsets, plus the robot's armature)."""
    q, v, a = (np.atleast_2d(np.asarray(x, dtype=float)) for x in (q, v, a))
    attach = payload_attachment(robot, layout.payload_frame) if layout.payload_frame else None
    y = full_regressor(robot, layout, q, v, a, attach)
    arm = np.zeros(robot.nv)
    arm[robot.actuated_v_slice] = robot.armature
    return y @ theta + a * arm
