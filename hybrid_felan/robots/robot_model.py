"""The robot layer: one immutable Pinocchio model, its chains, and batched nominal dynamics.

Every dynamics method accepts one sample (``q`` of shape ``(nq,)``) or a batch (``(N, nq)``) and returns
the matching shape: ``(nv,)`` / ``(N, nv)`` for torques, ``(nv, nv)`` / ``(N, nv, nv)`` for matrices. Each
call uses a ``pin.Data`` of the calling thread, so a ``RobotModel`` can be shared between threads.
"""

from __future__ import annotations

import threading
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pinocchio as pin

from ..conventions import N_INERTIAL
from ..errors import RobotModelError, unknown_name_error
from .catalog import ROBOTS, example_robot_data_root, package_dirs, robot_spec
from .chains import Chain, detect_chains

__all__ = ["RobotModel", "ChainInertia", "REFERENCE_FRAMES"]

REFERENCE_FRAMES = {
    "local": pin.ReferenceFrame.LOCAL,
    "world": pin.ReferenceFrame.WORLD,
    "local_world_aligned": pin.ReferenceFrame.LOCAL_WORLD_ALIGNED,
}

_BASE_POSITION_BOUND = 1.0  # m, half-width of the box random base positions are drawn from


class ChainInertia:
    """Composite inertia of one chain (or the base) in the base frame.

    Attributes
    ----------
    mass : (...,) kg
    first_moment : (..., 3) kg·m, ``h = Σ m_i c_i`` in the base frame
    rotational_inertia : (..., 3, 3) kg·m², about the base-frame origin, in the base frame
    """

    __slots__ = ("mass", "first_moment", "rotational_inertia")

    def __init__(self, mass: np.ndarray, first_moment: np.ndarray, rotational_inertia: np.ndarray):
        self.mass = mass
        self.first_moment = first_moment
        self.rotational_inertia = rotational_inertia

    def __repr__(self) -> str:
        return f"ChainInertia(mass={self.mass!r})"



def _rounded_text(values) -> list[str]:
    """Values rounded to 1e-9 as text (``+ 0.0`` turns -0.0 into 0.0: a sign of zero never changes a hash)."""
    return [f"{x:.9f}" for x in (np.round(np.asarray(values, dtype=float).ravel(), 9) + 0.0)]


def _placement_text(se3: pin.SE3) -> list[str]:
    return _rounded_text(se3.translation) + _rounded_text(se3.rotation)


def _short_hash(content) -> str:
    """The first 16 hex digits of the SHA-256 of ``content`` as compact JSON."""
    import hashlib
    import json

    return hashlib.sha256(json.dumps(content, separators=(",", ":")).encode()).hexdigest()[:16]

class RobotModel:
    """A Pinocchio model with its kinematic chains and batched nominal dynamics.

    Build one with :meth:`from_urdf` or :meth:`from_name`. The wrapped ``pin.Model`` must not be modified
    in place: derive new robots with :meth:`with_inertial_parameters` (or
    :func:`hybrid_felan.sim.true_robot.make_true_robot`).

    Attributes
    ----------
    name : str
    model : pin.Model
    floating_base : bool
    base : Chain or None
    chains : tuple of Chain
    contact_frames : tuple of str
    end_effector : str or None
    urdf_path : Path or None
    locked_joints : tuple of str
    """

    def __init__(
        self,
        model: pin.Model,
        *,
        name: str,
        floating_base: bool,
        contact_frames: Sequence[str] = (),
        end_effector: str | None = None,
        urdf_path: Path | None = None,
        locked_joints: Sequence[str] = (),
    ):
        self._model = model
        self.name = name
        self.floating_base = floating_base
        self.urdf_path = None if urdf_path is None else Path(urdf_path)
        self.locked_joints = tuple(locked_joints)
        self.base, self.chains = detect_chains(model, floating_base)
        for frame in (*contact_frames, *([end_effector] if end_effector else [])):
            self.frame_id(frame)
        self.contact_frames = tuple(contact_frames)
        self.end_effector = end_effector
        self._local = threading.local()
        n_act = model.nv - (6 if floating_base else 0)
        self._selection = np.zeros((n_act, model.nv))
        self._selection[:, model.nv - n_act:] = np.eye(n_act)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_urdf(
        cls,
        path: str | Path,
        *,
        floating_base: bool,
        locked_joints: Iterable[str] = (),
        name: str | None = None,
        contact_frames: Sequence[str] = (),
        end_effector: str | None = None,
    ) -> "RobotModel":
        """Load a URDF.

        Parameters
        ----------
        path : str or Path
            The URDF file.
        floating_base : bool
            Add a free-flyer root joint (legged robots) or keep the URDF's fixed root (arms).
        locked_joints : iterable of str
            Joint names fixed at their neutral position.
        name : str, optional
            Robot name (default: the file stem).
        contact_frames, end_effector : frame names, checked to exist.

        Raises
        ------
        RobotModelError
            Missing file, malformed URDF, unknown joint or frame names.
        """
        path = Path(path)
        if not path.is_file():
            raise RobotModelError(f"URDF file not found: {path}")
        try:
            ET.parse(path)
        except ET.ParseError as err:
            raise RobotModelError(f"malformed URDF {path}: {err}") from err
        try:
            if floating_base:
                model = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer())
            else:
                model = pin.buildModelFromUrdf(str(path))
        except (RuntimeError, ValueError) as err:
            raise RobotModelError(f"Pinocchio could not build a model from {path}: {err}") from err
        locked = tuple(locked_joints)
        if locked:
            names = [model.names[j] for j in range(1, model.njoints)]
            ids = []
            for joint in locked:
                if not model.existJointName(joint):
                    raise unknown_name_error("joint", joint, names)
                ids.append(model.getJointId(joint))
            model = pin.buildReducedModel(model, ids, pin.neutral(model))
        return cls(
            model, name=name or path.stem, floating_base=floating_base, contact_frames=contact_frames,
            end_effector=end_effector, urdf_path=path, locked_joints=locked,
        )

    @classmethod
    def from_name(cls, name: str, *, locked_joints: Iterable[str] | None = None) -> "RobotModel":
        """Load a robot of the ``example-robot-data`` package by name (see ``ROBOTS``).

        Parameters
        ----------
        name : str
            One of ``panda``, ``z1``, ``b1``, ``b1_z1``, ``go2``, ``anymal``, ``anymal_kinova``, ``solo12``.
        locked_joints : iterable of str, optional
            Replaces the catalogue's default locked joints (fingers, gripper).
        """
        spec = robot_spec(name)
        return cls.from_urdf(
            example_robot_data_root() / spec.urdf,
            floating_base=spec.floating_base,
            locked_joints=spec.locked_joints if locked_joints is None else tuple(locked_joints),
            name=name,
            contact_frames=spec.contact_frames,
            end_effector=spec.end_effector,
        )

    @staticmethod
    def available() -> tuple[str, ...]:
        """Names accepted by :meth:`from_name`."""
        return tuple(ROBOTS)

    @staticmethod
    def package_dirs() -> list[str]:
        """Folders for resolving the catalogue URDFs' ``package://`` meshes."""
        return package_dirs()

    # ------------------------------------------------------------------ structure
    @property
    def model(self) -> pin.Model:
        return self._model

    @property
    def nq(self) -> int:
        return self._model.nq

    @property
    def nv(self) -> int:
        return self._model.nv

    @property
    def n_bodies(self) -> int:
        """Number of moving bodies (Pinocchio joints without the universe)."""
        return self._model.njoints - 1

    @property
    def n_actuated(self) -> int:
        return self._selection.shape[0]

    @property
    def selection(self) -> np.ndarray:
        """(n_actuated, nv) selection matrix S, ``Sᵀτ`` maps joint torques to generalised forces."""
        return self._selection.copy()

    @property
    def actuated_v_slice(self) -> slice:
        return slice(self.nv - self.n_actuated, self.nv)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Actuated joint names in Pinocchio order (the free flyer excluded)."""
        first = 2 if self.floating_base else 1
        return tuple(self._model.names[j] for j in range(first, self._model.njoints))

    @property
    def joint_kinds(self) -> tuple[str, ...]:
        """``"revolute"`` (one coordinate), ``"prismatic"`` or ``"other"`` (a continuous, spherical, planar ... joint)
        for each actuated joint, in :attr:`joint_names`' order."""
        first = 2 if self.floating_base else 1
        kinds = []
        for joint in list(self._model.joints)[first:]:
            kind = joint.shortname()
            if kind.startswith("JointModelR") and not kind.startswith("JointModelRUB") and joint.nq == 1:
                kinds.append("revolute")
            elif kind.startswith("JointModelP") and joint.nq == 1:
                kinds.append("prismatic")
            else:
                kinds.append("other")
        return tuple(kinds)

    @property
    def body_names(self) -> tuple[str, ...]:
        """Name of each moving body's joint, row order of :meth:`inertial_parameters`."""
        return tuple(self._model.names[j] for j in range(1, self._model.njoints))

    @property
    def total_mass(self) -> float:
        return float(sum(self._model.inertias[j].mass for j in range(1, self._model.njoints)))

    def chain(self, name: str) -> Chain:
        """The chain (or ``"base"``) of that name."""
        for c in self.all_chains:
            if c.name == name:
                return c
        raise unknown_name_error("chain", name, [c.name for c in self.all_chains])

    @property
    def all_chains(self) -> tuple[Chain, ...]:
        """The base (if floating) followed by the chains."""
        return ((self.base,) if self.base is not None else ()) + self.chains

    def chain_of_joint(self, joint: str) -> Chain:
        for c in self.all_chains:
            if joint in c.joint_names:
                return c
        raise unknown_name_error("joint", joint, self.body_names)

    def frame_id(self, frame: str) -> int:
        """Pinocchio frame id; an unknown name lists the valid ones."""
        matches = [k for k, f in enumerate(self._model.frames) if f.name == frame]
        if not matches:
            raise unknown_name_error("frame", frame, {f.name for f in self._model.frames})
        bodies = [k for k in matches if self._model.frames[k].type == pin.FrameType.BODY]
        return (bodies or matches)[0]

    def joint_id(self, joint: str) -> int:
        if not self._model.existJointName(joint):
            raise unknown_name_error("joint", joint, self.body_names)
        return self._model.getJointId(joint)

    def fingerprint(self) -> str:
        """Short stable hash of the kinematic tree: which robot this is, whatever its name or inertias.

        The first 16 hex digits of the SHA-256 of a canonical JSON list: per joint in Pinocchio order (the
        free flyer included, the universe not) its name, type (``shortname()``, e.g. ``JointModelRZ``; the
        axis too for unaligned joints), parent joint name and placement in the parent (translation, m, and
        rotation matrix, rounded to 1e-9); then per contact frame its name, parent joint and placement
        (rounded likewise). Inertias, armature, friction, the robot's name and added frames (a payload) do
        not enter: a perturbed, loaded or calibrated robot keeps the fingerprint of its CAD model; a URDF
        under another name, another tree or a joint origin moved by 1 mm does not.

        Returns
        -------
        str
            16 lowercase hex characters.
        """
        model = self._model
        joints = [self._joint_entry(j) for j in range(1, model.njoints)]
        contacts = []
        for name in self.contact_frames:
            frame = model.frames[self.frame_id(name)]
            contacts.append([name, model.names[frame.parentJoint], _placement_text(frame.placement)])
        return _short_hash({"joints": joints, "contact_frames": contacts})

    def joint_fingerprints(self) -> dict[str, str]:
        """Per joint, a short stable hash of its place in the kinematic tree: the entries of :meth:`fingerprint`
        of every joint from the root to it. Two robots that share a leg (``b1`` and ``b1_z1``) give its joints
        the same hashes; a joint moved by 1 mm, or one of its ancestors, does not.

        Returns
        -------
        dict
            Joint name (the free flyer included) -> 16 lowercase hex characters.
        """
        model = self._model
        entries = [None] + [self._joint_entry(j) for j in range(1, model.njoints)]
        out = {}
        for j in range(1, model.njoints):
            path, k = [], j
            while k > 0:
                path.append(entries[k])
                k = model.parents[k]
            out[model.names[j]] = _short_hash(path[::-1])
        return out

    def _joint_entry(self, j: int) -> list:
        """Joint ``j``'s entry of :meth:`fingerprint`: name, type, parent name, placement (and an unaligned axis)."""
        model = self._model
        joint = model.joints[j]
        entry = [model.names[j], joint.shortname(), model.names[model.parents[j]],
                 _placement_text(model.jointPlacements[j])]
        axis = getattr(joint.extract(), "axis", None) if "Unaligned" in joint.shortname() else None
        if axis is not None:
            entry.append(_rounded_text(axis))
        return entry

    def __repr__(self) -> str:
        chains = ", ".join(f"{c.name}:{c.nv}" for c in self.chains)
        return f"RobotModel({self.name!r}, nq={self.nq}, nv={self.nv}, chains=[{chains}])"

    # ------------------------------------------------------------------ configurations
    def neutral(self) -> np.ndarray:
        """(nq,) neutral configuration (identity base pose)."""
        return pin.neutral(self._model)

    def random_configurations(self, n: int, rng: np.random.Generator, base_bound: float = _BASE_POSITION_BOUND):
        """(n, nq) configurations uniform within joint limits, base position in a ±base_bound box.

        The base orientation is a uniformly random unit quaternion. Joints without finite limits are drawn
        in [-π, π].
        """
        lo = np.array(self._model.lowerPositionLimit, dtype=float)
        hi = np.array(self._model.upperPositionLimit, dtype=float)
        bad = ~(np.isfinite(lo) & np.isfinite(hi)) | (np.abs(lo) > 1e3) | (np.abs(hi) > 1e3)
        lo[bad], hi[bad] = -np.pi, np.pi
        q = lo + (hi - lo) * rng.random((n, self.nq))
        if self.floating_base:
            q[:, :3] = rng.uniform(-base_bound, base_bound, (n, 3))
            quat = rng.standard_normal((n, 4))
            q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
        return q

    # ------------------------------------------------------------------ batched dynamics
    def _data(self) -> pin.Data:
        data = getattr(self._local, "data", None)
        if data is None:
            data = self._local.data = self._model.createData()
        return data

    def new_data(self) -> pin.Data:
        """A fresh ``pin.Data`` for callers that drive Pinocchio directly."""
        return self._model.createData()

    def _batch(self, **arrays: np.ndarray) -> tuple[list[np.ndarray], bool]:
        sizes = {"q": self.nq, "v": self.nv, "a": self.nv, "tau": self.nv}
        out, single, n = [], None, None
        for key, value in arrays.items():
            arr = np.asarray(value, dtype=float)
            one = arr.ndim == 1
            arr2 = arr[None, :] if one else arr
            if arr2.ndim != 2 or arr2.shape[1] != sizes[key]:
                raise RobotModelError(
                    f"{self.name}: {key} must have shape ({sizes[key]},) or (N, {sizes[key]}), got {arr.shape}"
                )
            if single is None:
                single, n = one, arr2.shape[0]
            elif one != single or arr2.shape[0] != n:
                raise RobotModelError(f"{self.name}: {key} has shape {arr.shape}, inconsistent with the others")
            out.append(np.ascontiguousarray(arr2))
        return out, bool(single)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia ``H(q)`` (CRBA, symmetric), (nv, nv) or (N, nv, nv), kg / kg·m / kg·m²."""
        (q,), single = self._batch(q=q)
        model, data = self._model, self._data()
        out = np.empty((q.shape[0], self.nv, self.nv))
        for i in range(q.shape[0]):
            out[i] = pin.crba(model, data, q[i])
        return out[0] if single else out

    def nonlinear_effects(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``C(q, ν)ν + g(q)``, (nv,) or (N, nv)."""
        if q.__class__ is np.ndarray and v.__class__ is np.ndarray and q.shape == (self.nq,) \
                and v.shape == (self.nv,) and q.dtype == v.dtype == np.float64:  # one sample: the online path
            return pin.nonLinearEffects(self._model, self._data(), np.ascontiguousarray(q), np.ascontiguousarray(v))
        (q, v), single = self._batch(q=q, v=v)
        model, data = self._model, self._data()
        out = np.empty((q.shape[0], self.nv))
        for i in range(q.shape[0]):
            out[i] = pin.nonLinearEffects(model, data, q[i], v[i])
        return out[0] if single else out

    def evaluate(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(H(q), nle(q, ν))`` in one call, (nv, nv) and (nv,) (or batched): the online path's query.

        The exported evaluators' ``evaluate``; a single sample skips the batch bookkeeping of
        :meth:`mass_matrix` and :meth:`nonlinear_effects` (same values).
        """
        q = np.asarray(q, dtype=float)
        v = np.asarray(v, dtype=float)
        if q.shape != (self.nq,) or v.shape != (self.nv,):
            return self.mass_matrix(q), self.nonlinear_effects(q, v)
        model, data = self._model, self._data()
        q, v = np.ascontiguousarray(q), np.ascontiguousarray(v)
        return pin.crba(model, data, q), pin.nonLinearEffects(model, data, q, v)

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Generalised gravity ``g(q)``, (nv,) or (N, nv)."""
        (q,), single = self._batch(q=q)
        model, data = self._model, self._data()
        out = np.empty((q.shape[0], self.nv))
        for i in range(q.shape[0]):
            out[i] = pin.computeGeneralizedGravity(model, data, q[i])
        return out[0] if single else out

    def coriolis_matrix(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Coriolis matrix ``C(q, ν)`` with ``Ḣ − 2C`` skew-symmetric, (nv, nv) or (N, nv, nv)."""
        (q, v), single = self._batch(q=q, v=v)
        model, data = self._model, self._data()
        out = np.empty((q.shape[0], self.nv, self.nv))
        for i in range(q.shape[0]):
            out[i] = pin.computeCoriolisMatrix(model, data, q[i], v[i])
        return out[0] if single else out

    def rnea(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Inverse dynamics ``H(q)a + C(q, ν)ν + g(q)`` (armature included), (nv,) or (N, nv)."""
        (q, v, a), single = self._batch(q=q, v=v, a=a)
        model, data = self._model, self._data()
        out = np.empty((q.shape[0], self.nv))
        for i in range(q.shape[0]):
            out[i] = pin.rnea(model, data, q[i], v[i], a[i])
        return out[0] if single else out

    def inverse_dynamics(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``rnea(q, v, a)`` (the CAD model has no friction): the ``Dynamics`` protocol's name for it."""
        return self.rnea(q, v, a)

    def friction(self, v: np.ndarray) -> np.ndarray:
        """Zero joint friction (the CAD model knows none), (nv,) or (N, nv)."""
        (v,), single = self._batch(v=v)
        out = np.zeros_like(v)
        return out[0] if single else out

    def regressor(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Joint-torque regressor ``Y`` with ``Y π = rnea`` (armature excluded).

        Returns
        -------
        (nv, 10·n_bodies) or (N, nv, 10·n_bodies); columns in the order of
        ``inertial_parameters().ravel()``.
        """
        (q, v, a), single = self._batch(q=q, v=v, a=a)
        model, data = self._model, self._data()
        out = np.empty((q.shape[0], self.nv, N_INERTIAL * self.n_bodies))
        for i in range(q.shape[0]):
            out[i] = pin.computeJointTorqueRegressor(model, data, q[i], v[i], a[i])
        return out[0] if single else out

    def aba(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Forward dynamics: ``ν̇`` from generalised forces ``tau`` (nv,) or (N, nv)."""
        (q, v, tau), single = self._batch(q=q, v=v, tau=tau)
        model, data = self._model, self._data()
        out = np.empty((q.shape[0], self.nv))
        for i in range(q.shape[0]):
            out[i] = pin.aba(model, data, q[i], v[i], tau[i])
        return out[0] if single else out

    def frame_jacobian(self, q: np.ndarray, frame: str, reference: str = "local_world_aligned") -> np.ndarray:
        """Frame Jacobian ``[v; ω] = J ν``, (6, nv) or (N, 6, nv).

        Parameters
        ----------
        reference : {"local", "world", "local_world_aligned"}
            Pinocchio's reference frame of the twist (default: at the frame, world-aligned axes).
        """
        if reference not in REFERENCE_FRAMES:
            raise unknown_name_error("reference frame", reference, REFERENCE_FRAMES)
        ref = REFERENCE_FRAMES[reference]
        fid = self.frame_id(frame)
        (q,), single = self._batch(q=q)
        model, data = self._model, self._data()
        out = np.empty((q.shape[0], 6, self.nv))
        for i in range(q.shape[0]):
            out[i] = pin.computeFrameJacobian(model, data, q[i], fid, ref)
        return out[0] if single else out

    def frame_position(self, q: np.ndarray, frame: str) -> np.ndarray:
        """World position of a frame, (3,) or (N, 3), m."""
        fid = self.frame_id(frame)
        (q,), single = self._batch(q=q)
        model, data = self._model, self._data()
        out = np.empty((q.shape[0], 3))
        for i in range(q.shape[0]):
            pin.framesForwardKinematics(model, data, q[i])
            out[i] = data.oMf[fid].translation
        return out[0] if single else out

    def contact_jacobian(self, q: np.ndarray, frames: Sequence[str] | None = None) -> np.ndarray:
        """Stacked linear Jacobians of contact points (world-aligned), (3·nc, nv) or (N, 3·nc, nv).

        ``Σ_c J_cᵀ f_c`` with ``f_c`` (3,) world-frame forces on the robot at the frames' origins.
        """
        frames = self.contact_frames if frames is None else tuple(frames)
        jac = [self.frame_jacobian(q, f)[..., :3, :] for f in frames]
        return np.concatenate(jac, axis=-2)

    # ------------------------------------------------------------------ inertial parameters
    def inertial_parameters(self) -> np.ndarray:
        """(n_bodies, 10) parameters in Pinocchio's order, body frame (see ``conventions``)."""
        model = self._model
        return np.array([model.inertias[j].toDynamicParameters() for j in range(1, model.njoints)])

    def with_inertial_parameters(self, parameters: np.ndarray, *, name: str | None = None) -> "RobotModel":
        """A new robot with these (n_bodies, 10) parameters; everything else unchanged.

        Raises
        ------
        RobotModelError
            Wrong shape or non-finite values.
        """
        params = np.asarray(parameters, dtype=float)
        if params.shape != (self.n_bodies, N_INERTIAL):
            raise RobotModelError(f"{self.name}: parameters must be ({self.n_bodies}, 10), got {params.shape}")
        if not np.all(np.isfinite(params)):
            raise RobotModelError(f"{self.name}: parameters contain non-finite values")
        model = self._model.copy()
        for j in range(1, model.njoints):
            # a massless body (a dummy link) has no centre of mass: Pinocchio would divide by zero
            massless = params[j - 1, 0] == 0.0 and not params[j - 1].any()
            model.inertias[j] = pin.Inertia.Zero() if massless else pin.Inertia.FromDynamicParameters(params[j - 1])
        return self.with_model(model, name=name)

    def with_armature(self, armature: np.ndarray, *, name: str | None = None) -> "RobotModel":
        """A new robot with these (n_actuated,) rotor armatures, kg·m² (added to H's diagonal)."""
        arm = np.asarray(armature, dtype=float)
        if arm.shape != (self.n_actuated,) or np.any(arm < 0) or not np.all(np.isfinite(arm)):
            raise RobotModelError(f"{self.name}: armature must be ({self.n_actuated},) finite and >= 0")
        model = self._model.copy()
        full = np.zeros(self.nv)
        full[self.actuated_v_slice] = arm
        model.armature = full
        return self.with_model(model, name=name)

    def with_model(self, model: pin.Model, *, name: str | None = None) -> "RobotModel":
        """The same robot (chains, contact frames, URDF, locked joints) on a modified copy of its ``pin.Model``
        (the same joint tree: changed inertias, armature or added frames)."""
        if model.nq != self.nq or model.nv != self.nv or list(model.names) != list(self._model.names):
            raise RobotModelError(f"{self.name}: with_model needs the same joint tree (got nq={model.nq}, nv={model.nv})")
        return RobotModel(
            model, name=name or self.name, floating_base=self.floating_base, contact_frames=self.contact_frames,
            end_effector=self.end_effector, urdf_path=self.urdf_path, locked_joints=self.locked_joints,
        )

    @property
    def armature(self) -> np.ndarray:
        """(n_actuated,) rotor armature, kg·m²."""
        return np.array(self._model.armature)[self.actuated_v_slice]

    def chain_inertia(self, q: np.ndarray) -> dict[str, ChainInertia]:
        """Composite inertia of the base and of each chain, in the base frame, at ``q``.

        The composite inertia of the whole robot is their sum (first seed, eq. 7-10):
        ``m = m_b + Σ m_k``, ``h = h_b + Σ h_k(q_k)``, ``I_B = I_b + Σ I_k(q_k)``.

        Parameters
        ----------
        q : (nq,) or (N, nq)
            Only the joint part matters; the base pose is ignored (quantities are relative to the base).

        Returns
        -------
        dict chain name -> ChainInertia, arrays (N, ...) for a batch.
        """
        (q,), single = self._batch(q=q)
        model, data = self._model, self._data()
        n = q.shape[0]
        result = {}
        groups = [(c.name, c.joint_ids) for c in self.all_chains]
        acc = {name: (np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3, 3))) for name, _ in groups}
        qrel = q.copy()
        if self.floating_base:
            qrel[:, :7] = np.array([0, 0, 0, 0, 0, 0, 1.0])
        for i in range(n):
            pin.forwardKinematics(model, data, qrel[i])
            for name, ids in groups:
                m, h, inertia = acc[name]
                for j in ids:
                    body = data.oMi[j].act(model.inertias[j])
                    matrix = body.matrix()
                    m[i] += body.mass
                    h[i] += body.mass * body.lever
                    inertia[i] += matrix[3:, 3:]
        for name, (m, h, inertia) in acc.items():
            result[name] = ChainInertia(m[0], h[0], inertia[0]) if single else ChainInertia(m, h, inertia)
        return result
