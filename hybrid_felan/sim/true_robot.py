"""The "true robot": the CAD model perturbed within bounds, a payload, armature, joint friction and (optionally)
joint effects outside the rigid-body class.

Simulators produce data from a :class:`TrueRobot`; identification and learning start from its ``cad``
model and are scored against its ``robot``. A :class:`TrueRobotSpec` describes one as plain data; the
simulators store it in the data set's metadata so that :func:`true_robot_from_dataset` rebuilds the truth.
"""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np
import pinocchio as pin

from ..config import Config, is_integer, is_number
from ..conventions import friction_torque, mass_com_inertia_from_parameters, parameters_from_mass_com_inertia
from ..data.dataset import TrajectoryDataset
from ..errors import ConfigError, DatasetError, RobotModelError
from ..robots.robot_model import RobotModel
from ..robots.source import FINGERPRINT_KEY, RobotSource
from .joint_effects import BoundJointEffects, JointEffects

__all__ = ["Payload", "PerturbationBounds", "TrueRobot", "TrueRobotSpec", "make_true_robot", "add_payload",
           "as_true_robot", "true_robot_from_dataset", "truth_metadata", "check_physically_consistent",
           "MAX_MASS_BOUND", "MAX_INERTIA_BOUND", "perturb_body"]

MAX_MASS_BOUND = 1.0
"""``PerturbationBounds.mass`` must stay below this: a mass scaled by ``1 + U(-b, b)`` stays positive iff ``b < 1``."""

MAX_INERTIA_BOUND = 1.0 / 3.0
"""``PerturbationBounds.inertia`` must stay below this: every ``T = 1 + U(-b, b)^{3×3}`` is then strictly
diagonally dominant, hence invertible, and ``TΣTᵀ`` positive definite; at ``b = 1/3`` ``T = 1 − b·𝟙𝟙ᵀ`` is
singular (a body flattened to a plane or a line)."""

@dataclass(frozen=True)
class Payload(Config):
    """A rigid payload fixed to a frame.

    Attributes
    ----------
    frame : str
        Frame it is attached to (e.g. ``panda_link8``, ``gripperStator``, ``base``'s trunk frame).
    mass : float, kg
    com : (3,) m, in the frame (default: its origin)
    inertia : (3, 3) kg·m², about the payload's CoM, frame axes
    """

    frame: str
    mass: float
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inertia: tuple[tuple[float, ...], ...] = ((1e-3, 0, 0), (0, 1e-3, 0), (0, 0, 1e-3))

    def __post_init__(self):
        object.__setattr__(self, "mass", float(self.mass))
        object.__setattr__(self, "com", tuple(float(x) for x in np.ravel(self.com)))
        object.__setattr__(self, "inertia", tuple(tuple(float(x) for x in row) for row in np.asarray(self.inertia)))
        inertia = np.asarray(self.inertia, dtype=float)
        if len(self.com) != 3 or not np.all(np.isfinite(self.com)):
            raise RobotModelError(f"payload com must have 3 finite coordinates (m), got {self.com}")
        if not (np.isfinite(self.mass) and self.mass > 0):
            raise RobotModelError(f"payload mass must be positive and finite (kg), got {self.mass}")
        if not np.all(np.isfinite(inertia)):
            raise RobotModelError(f"payload inertia must be finite (kg·m²), got {self.inertia}")
        if inertia.shape != (3, 3) or not np.allclose(inertia, inertia.T):
            raise RobotModelError("payload inertia must be a symmetric (3, 3) matrix")
        eig = np.linalg.eigvalsh(inertia)
        if eig.min() <= 0 or 2 * eig.max() > eig.sum() + 1e-12:
            raise RobotModelError(f"payload inertia {eig} is not physically realisable (triangle inequality)")

    def parameters(self) -> np.ndarray:
        """(10,) parameters in the frame."""
        return parameters_from_mass_com_inertia(self.mass, np.asarray(self.com), np.asarray(self.inertia))


@dataclass(frozen=True)
class PerturbationBounds(Config):
    """Relative bounds of the CAD perturbation (uniform draws).

    Attributes
    ----------
    mass : float in [0, 1)
        Each body mass scaled by ``1 + U(-mass, mass)`` (below :data:`MAX_MASS_BOUND`, so it stays positive).
    com : float, m
        Each centre of mass shifted by ``U(-com, com)`` per axis.
    inertia : float in [0, 1/3)
        Second moments about the CoM transformed by ``T = 1 + U(-inertia, inertia)^{3×3}`` (``TΣTᵀ``, which
        keeps every body physically consistent while ``T`` is invertible, which a bound below
        :data:`MAX_INERTIA_BOUND` guarantees).

    Raises
    ------
    ConfigError
        A bound that is not a finite number >= 0, or at or above its largest value.
    """

    mass: float = 0.1
    com: float = 0.01
    inertia: float = 0.1

    def __post_init__(self):
        for name in ("mass", "com", "inertia"):
            value = getattr(self, name)
            if not (is_number(value) and np.isfinite(value) and value >= 0):
                raise ConfigError(f"PerturbationBounds.{name} must be a finite number >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.mass >= MAX_MASS_BOUND:
            raise ConfigError(
                f"PerturbationBounds.mass must be below {MAX_MASS_BOUND:g} (a mass scaled by 1 + U(-{self.mass:g}, "
                f"{self.mass:g}) can turn negative), got {self.mass!r}; the largest allowed is just below 1, e.g. 0.99"
            )
        if self.inertia >= MAX_INERTIA_BOUND:
            raise ConfigError(
                f"PerturbationBounds.inertia must be below 1/3 (larger bounds can flatten a body's inertia to a "
                f"non-physical one), got {self.inertia!r}; the largest allowed is just below 0.3333, e.g. 0.33"
            )


@dataclass(frozen=True)
class TrueRobot:
    """A simulated robot that differs from its CAD model, with the truth kept for comparison.

    Attributes
    ----------
    robot : RobotModel
        The true rigid-body model (perturbed bodies, payload merged into its parent body, armature).
    cad : RobotModel
        The nominal model the user has.
    coulomb, viscous : (n_actuated,) joint friction (see :func:`friction_torque`).
    payload : Payload or None
    seed : int
    bounds : PerturbationBounds
    design_seed : int or None
        Seed of the shared design error, if the error was split into design and unit parts.
    spec : TrueRobotSpec or None
        The spec it was built from (:meth:`TrueRobotSpec.build`), which simulators record.
    effects : BoundJointEffects or None
        Joint effects outside the rigid-body class (springs, cable torques, ripple, Stribeck and
        position-dependent friction, a sensor delay; :mod:`hybrid_felan.sim.joint_effects`), or None.
    """

    robot: RobotModel
    cad: RobotModel
    coulomb: np.ndarray
    viscous: np.ndarray
    payload: Payload | None = None
    seed: int = 0
    bounds: PerturbationBounds = field(default_factory=PerturbationBounds)
    design_seed: int | None = None
    spec: "TrueRobotSpec | None" = None
    effects: BoundJointEffects | None = None

    def friction(self, v: np.ndarray) -> np.ndarray:
        """(…, n_actuated) Coulomb + viscous friction torque at generalised velocities ``v`` (…, nv)."""
        v = np.asarray(v, dtype=float)
        return friction_torque(v[..., self.robot.actuated_v_slice], self.coulomb, self.viscous)

    def joint_effects(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(conservative, dissipative)`` torques of the joint effects (…, n_actuated) at generalised ``q``
        (…, nq) and ``v`` (…, nv): springs, cable and ripple (``∂V/∂q``), then Stribeck and position-dependent
        friction; zeros without effects."""
        q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
        qj, vj = q[..., self.robot.nq - self.robot.n_actuated:], v[..., self.robot.actuated_v_slice]
        if self.effects is None:
            return np.zeros_like(vj), np.zeros_like(vj)
        return self.effects.position_torque(qj), self.effects.friction(qj, vj)

    def generalized_forces(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``rnea(q, v, a)`` of the true robot plus joint friction and joint effects on the actuated part,
        (…, nv). With flexible joints this is the link-side torque ``τ_link``; the drive applies
        ``τ_link + B θ̈`` (see :class:`~hybrid_felan.sim.joint_effects.MotorSide`)."""
        tau = self.robot.rnea(q, v, a)
        tau[..., self.robot.actuated_v_slice] += self.friction(v) + sum(self.joint_effects(q, v))
        return tau

    def true_parameters(self) -> np.ndarray:
        """(n_bodies, 10) parameters of the true robot (payload merged)."""
        return self.robot.inertial_parameters()


def perturb_body(pi: np.ndarray, rng: np.random.Generator, bounds: PerturbationBounds) -> np.ndarray:
    mass, com, inertia_c = mass_com_inertia_from_parameters(pi)
    sigma = 0.5 * np.trace(inertia_c) * np.eye(3) - inertia_c
    w, u = np.linalg.eigh(sigma)
    sigma = (u * np.maximum(w, 1e-9 * max(w.max(), 1e-9))) @ u.T
    new_mass = mass * (1.0 + rng.uniform(-bounds.mass, bounds.mass))
    new_com = com + rng.uniform(-bounds.com, bounds.com, 3)
    t = np.eye(3) + rng.uniform(-bounds.inertia, bounds.inertia, (3, 3))
    new_sigma = (new_mass / mass) * t @ sigma @ t.T
    new_inertia_c = np.trace(new_sigma) * np.eye(3) - new_sigma
    return parameters_from_mass_com_inertia(new_mass, new_com, new_inertia_c)


def add_payload(robot: RobotModel, payload: Payload, *, name: str | None = None) -> RobotModel:
    """A new robot with the payload's inertia merged into the body that carries ``payload.frame``.

    A frame named ``"payload"`` is added at the payload's CoM.
    """
    fid = robot.frame_id(payload.frame)
    model = robot.model.copy()
    frame = model.frames[fid]
    joint = frame.parentJoint
    inertia_in_frame = pin.Inertia.FromDynamicParameters(payload.parameters())
    model.inertias[joint] = model.inertias[joint] + frame.placement.act(inertia_in_frame)
    at_com = frame.placement * pin.SE3(np.eye(3), np.asarray(payload.com, dtype=float))
    model.addFrame(pin.Frame("payload", joint, fid, at_com, pin.FrameType.OP_FRAME))
    return robot.with_model(model, name=name or robot.name)


def make_true_robot(
    cad: RobotModel,
    *,
    seed: int,
    bounds: PerturbationBounds | None = None,
    payload: Payload | None = None,
    armature: float | np.ndarray = 0.0,
    coulomb: float | np.ndarray = 0.0,
    viscous: float | np.ndarray = 0.0,
    perturb_bodies: tuple[str, ...] | None = None,
    design_seed: int | None = None,
    unit_bounds: PerturbationBounds | None = None,
    effects: JointEffects | None = None,
) -> TrueRobot:
    """Make a physically consistent "true robot" from a CAD model (deterministic for a seed).

    :meth:`TrueRobotSpec.build` calls this with the spec's values and records the spec.

    Two kinds of error can be modelled. By default every body gets one draw within ``bounds``, in body order
    from ``seed``. With ``design_seed``, the error is split as it is between two units of one product: a
    *design* error within ``bounds`` whose draw is keyed by ``design_seed`` and the body's joint name (so two
    robots that share bodies, e.g. ``b1`` and ``b1_z1``'s legs and trunk, get the same relative change on
    them), followed by a small *unit* error within ``unit_bounds`` drawn from ``seed``.

    Parameters
    ----------
    cad : RobotModel
    seed : int >= 0
    bounds : PerturbationBounds, optional
        Zero bounds keep the CAD bodies.
    payload : Payload, optional
    armature, coulomb, viscous : float or (n_actuated,)
        Rotor armature (kg·m²), Coulomb (N·m) and viscous (N·m·s/rad) friction per actuated joint.
    perturb_bodies : tuple of str, optional
        Joint names whose bodies are perturbed (default: all).
    design_seed : int, optional
        Seed of the design error shared by robots with the same body names (see above).
    unit_bounds : PerturbationBounds, optional
        Bounds of the unit error, used with ``design_seed`` (default 2 % mass, 2 mm CoM, 2 % inertia).
    effects : JointEffects, optional
        Joint effects outside the rigid-body class (off by default; see :mod:`hybrid_felan.sim.joint_effects`).

    Raises
    ------
    ConfigError
        A negative or non-integer seed.
    RobotModelError
        Unknown bodies, negative or non-finite armature / friction, or a true robot that fails
        :func:`check_physically_consistent`.
    """
    for what, value in (("seed", seed), ("design_seed", design_seed)):
        if value is not None and not (is_integer(value) and value >= 0):
            raise ConfigError(f"make_true_robot: {what} must be an integer >= 0, got {value!r}")
    bounds = bounds or PerturbationBounds()
    if unit_bounds is not None and design_seed is None:
        raise RobotModelError("unit_bounds needs design_seed (the unit error is drawn around a design error)")
    unit_bounds = unit_bounds or PerturbationBounds(mass=0.02, com=0.002, inertia=0.02)
    rng = np.random.default_rng(seed)
    params = cad.inertial_parameters()
    names = cad.body_names
    if perturb_bodies is not None:
        unknown = set(perturb_bodies) - set(names)
        if unknown:
            raise RobotModelError(f"unknown bodies to perturb {sorted(unknown)}; valid: {', '.join(names)}")
    for k, name in enumerate(names):
        if params[k, 0] <= 0:
            draw = params[k]
        elif design_seed is None:
            draw = perturb_body(params[k], rng, bounds)
        else:
            design_rng = np.random.default_rng([design_seed, zlib.crc32(name.encode())])
            draw = perturb_body(perturb_body(params[k], design_rng, bounds), rng, unit_bounds)
        if perturb_bodies is None or name in perturb_bodies:
            params[k] = draw
    robot = cad.with_inertial_parameters(params, name=cad.name)
    if payload is not None:
        robot = add_payload(robot, payload)
    n = cad.n_actuated

    def per_joint(value, what):
        arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
        if np.any(arr < 0) or not np.all(np.isfinite(arr)):
            raise RobotModelError(f"{what} must be finite and >= 0")
        return arr

    robot = robot.with_armature(per_joint(armature, "armature"))
    check_physically_consistent(robot, cad=cad, what=f"true robot of {cad.name!r} (seed {seed})")
    return TrueRobot(
        robot=robot, cad=cad, coulomb=per_joint(coulomb, "coulomb"), viscous=per_joint(viscous, "viscous"),
        payload=payload, seed=seed, bounds=bounds, design_seed=design_seed,
        effects=None if effects is None or not effects.active else effects.bind(n),
    )


def check_physically_consistent(robot: RobotModel, *, cad: RobotModel | None = None, what: str | None = None) -> None:
    """Raise unless every body of ``robot`` is a physical rigid body.

    Each body needs a finite mass ``m > 0`` and a rotational inertia about its CoM whose eigenvalues
    ``λ₁ ≤ λ₂ ≤ λ₃`` are ``≥ 0`` and obey the triangle inequality ``λ₃ ≤ λ₁ + λ₂`` (both up to
    ``1e-9·tr``, kg·m²). A body that is exactly massless (all ten parameters zero) in ``cad`` too is a
    dummy link of the URDF and passes.

    Parameters
    ----------
    robot : RobotModel
    cad : RobotModel, optional
        The model it derives from (whose massless dummy links are allowed).
    what : str, optional
        Names the robot in the message (default: its name).

    Raises
    ------
    RobotModelError
        Naming the first bad body (its joint), its mass or inertia eigenvalues.
    """
    what = what or f"robot {robot.name!r}"
    params = robot.inertial_parameters()
    dummy = np.zeros(len(params), dtype=bool)
    if cad is not None and cad.n_bodies == robot.n_bodies:
        dummy = ~cad.inertial_parameters().any(axis=1)
    for k, name in enumerate(robot.body_names):
        pi = params[k]
        if dummy[k] and not pi.any():
            continue
        if not (np.all(np.isfinite(pi)) and pi[0] > 0):
            raise RobotModelError(f"{what}: body {name!r} has mass {float(pi[0]):.6g} kg; every body needs a "
                                  "finite mass > 0")
        _, _, inertia_c = mass_com_inertia_from_parameters(pi)
        eig = np.linalg.eigvalsh(0.5 * (inertia_c + inertia_c.T))
        tol = 1e-9 * max(float(np.sum(np.abs(eig))), 1e-300)
        if eig[0] < -tol or eig[2] > eig[0] + eig[1] + tol:
            raise RobotModelError(
                f"{what}: body {name!r} has principal inertias {[float(f'{x:.6g}') for x in eig]} kg·m² about its "
                "centre of mass, which are not physical (each must be >= 0 and at most the sum of the other two)"
            )


def as_true_robot(robot: "TrueRobot | RobotModel") -> TrueRobot:
    """A TrueRobot as is; a RobotModel as its own exact "true robot" (CAD bodies, no friction, no armature).

    Raises
    ------
    RobotModelError
        For anything else.
    """
    if isinstance(robot, TrueRobot):
        return robot
    if isinstance(robot, RobotModel):
        return make_true_robot(robot, seed=0, bounds=PerturbationBounds(0.0, 0.0, 0.0))
    raise RobotModelError(f"expected a TrueRobot or RobotModel, got {type(robot).__name__}")


def _per_joint(value) -> float | tuple[float, ...]:
    """A scalar stays a float; a sequence becomes a tuple of floats (JSON lists included)."""
    if np.ndim(value) == 0:
        return float(value)
    return tuple(float(x) for x in np.ravel(value))


@dataclass(frozen=True)
class TrueRobotSpec(Config):
    """Everything :func:`make_true_robot` takes, as plain data that round-trips through JSON.

    Attributes
    ----------
    robot : RobotSource
        The CAD robot; a catalogue name (``"panda"``) or a :class:`~hybrid_felan.robots.source.RobotSource`
        mapping is accepted.
    seed, bounds, payload, armature, coulomb, viscous, perturb_bodies, design_seed, unit_bounds, effects
        As in :func:`make_true_robot`; per-joint values are a float (every joint) or one per actuated joint.
    """

    config_name = "true_robot"

    robot: RobotSource
    seed: int = 0
    bounds: PerturbationBounds = field(default_factory=PerturbationBounds)
    payload: Payload | None = None
    armature: float | tuple[float, ...] = 0.0
    coulomb: float | tuple[float, ...] = 0.0
    viscous: float | tuple[float, ...] = 0.0
    perturb_bodies: tuple[str, ...] | None = None
    design_seed: int | None = None
    unit_bounds: PerturbationBounds | None = None
    effects: JointEffects | None = None

    def __post_init__(self):
        if not isinstance(self.robot, (str, Mapping, RobotSource)):
            raise ConfigError(f"true_robot.robot must be a catalogue name or a robot source, got {self.robot!r}")
        object.__setattr__(self, "robot", RobotSource.parse(self.robot))
        for name in ("seed", "design_seed"):
            value = getattr(self, name)
            if value is not None and not (is_integer(value) and value >= 0):
                raise ConfigError(f"true_robot.{name} must be an integer >= 0, got {value!r}")
        if isinstance(self.payload, Mapping):
            object.__setattr__(self, "payload", Payload.from_dict(self.payload, where="true_robot.payload"))
        if isinstance(self.effects, Mapping):
            object.__setattr__(self, "effects", JointEffects.from_dict(self.effects, where="true_robot.effects"))
        for name in ("bounds", "unit_bounds"):
            if isinstance(getattr(self, name), Mapping):
                object.__setattr__(self, name, PerturbationBounds.from_dict(getattr(self, name),
                                                                            where=f"true_robot.{name}"))
        for name in ("armature", "coulomb", "viscous"):
            try:
                object.__setattr__(self, name, _per_joint(getattr(self, name)))
            except (TypeError, ValueError) as err:
                raise ConfigError(f"true_robot.{name} must be a number or a list of numbers: {err}") from err
            values = np.atleast_1d(getattr(self, name))
            if not (np.all(np.isfinite(values)) and np.all(values >= 0)):
                raise ConfigError(f"true_robot.{name} must be finite and >= 0, got {getattr(self, name)!r}")
        if self.perturb_bodies is not None:
            object.__setattr__(self, "perturb_bodies", tuple(str(b) for b in self.perturb_bodies))

    def to_dict(self) -> dict:
        """JSON-able dict (the robot in its short form: a catalogue name where it is one)."""
        return {**super().to_dict(), "robot": self.robot.to_json()}

    @property
    def robot_name(self) -> str:
        """Name of the robot it builds."""
        return self.robot.name or self.robot.catalog or Path(self.robot.urdf).stem

    def cad(self) -> RobotModel:
        """The CAD robot this spec perturbs."""
        return self.robot.build()

    def build(self, cad: RobotModel | None = None) -> TrueRobot:
        """The true robot (deterministic); ``cad`` saves reloading the CAD model when the caller has it.

        Raises
        ------
        RobotModelError
            ``cad`` is not the spec's robot, or :func:`make_true_robot` rejects a value.
        """
        if cad is None:
            cad = self.cad()
        elif cad.name != self.robot_name:
            raise RobotModelError(f"the true-robot spec is of robot {self.robot_name!r}, not of {cad.name!r}")
        true = make_true_robot(
            cad, seed=int(self.seed), bounds=self.bounds, payload=self.payload, armature=self.armature,
            coulomb=self.coulomb, viscous=self.viscous, perturb_bodies=self.perturb_bodies,
            design_seed=self.design_seed, unit_bounds=self.unit_bounds, effects=self.effects,
        )
        return dataclasses.replace(true, spec=self)


def truth_metadata(true: TrueRobot) -> dict:
    """Metadata a simulator records about its truth: the seed, when known the spec's dict, and the robot's
    kinematic fingerprint (:meth:`RobotModel.fingerprint`, key ``"robot_fingerprint"``, which
    :func:`hybrid_felan.robots.source.check_fingerprint` compares with a robot's)."""
    return {"true_robot_seed": int(true.seed),
            "true_robot_spec": None if true.spec is None else true.spec.to_dict(),
            FINGERPRINT_KEY: true.robot.fingerprint()}


def true_robot_from_dataset(dataset) -> TrueRobot:
    """Rebuild the true robot of a simulated data set from the spec in its metadata.

    Parameters
    ----------
    dataset : TrajectoryDataset, or the path of a saved one (.npz)

    Raises
    ------
    DatasetError
        The data set records no true-robot spec (not simulated from a :class:`TrueRobotSpec`).
    """
    if isinstance(dataset, (str, Path)):
        where = str(dataset)
        dataset = TrajectoryDataset.load(dataset)
    else:
        where = f"data set of robot {dataset.robot!r}"
    spec = dataset.metadata.get("true_robot_spec")
    if spec is None:
        raise DatasetError(f"{where} records no true-robot spec (metadata 'true_robot_spec'): it was not "
                           "simulated from a TrueRobotSpec")
    spec = TrueRobotSpec.from_dict(spec, where=f"true_robot_spec of {where}")
    if spec.robot_name != dataset.robot:
        raise DatasetError(f"{where} is of robot {dataset.robot!r} but its true-robot spec builds {spec.robot_name!r}")
    return spec.build()
