"""A MuJoCo model of a :class:`~hybrid_felan.robots.RobotModel`: the same rigid bodies, an independent engine.

The MJCF is generated from the *Pinocchio* model tree, not from the URDF, so that both engines simulate
exactly the same bodies: one MuJoCo body per Pinocchio joint (fixed links already fused, locked joints
removed), with that joint's frame as the body frame, the Pinocchio inertia (mass, centre of mass, rotational
inertia about the CoM) as its ``inertial`` and the Pinocchio armature on its joint. A perturbed or
payload-carrying :class:`~hybrid_felan.robots.TrueRobot` is therefore simulated with its true parameters.
Visuals and meshes are not used at all. The only collision geometry is one sphere per contact frame (the
URDF's foot sphere when the foot link has one) and a floor plane; robot geoms collide with the floor only,
never with each other. Joints have no limits, damping or friction loss in MuJoCo: the joint-space balance
then holds with contact forces only (friction is applied by the caller, see :mod:`hybrid_felan.sim.contact`).

Conventions (Pinocchio ↔ MuJoCo) for a floating base, handled by :class:`MujocoRobot`:

=====================  =================================  ==================================
quantity               Pinocchio                          MuJoCo free joint
=====================  =================================  ==================================
orientation            quaternion ``xyzw`` (q[3:7])       quaternion ``wxyz`` (qpos[3:7])
linear velocity        base frame ``v_l``                 world frame ``R v_l``
angular velocity       base frame ``ω``                   base frame ``ω``
linear acceleration    ``d v_l / dt``                     ``d(R v_l)/dt = R (v̇_l + ω × v_l)``
generalised force      ``[Rᵀ f, τ]`` (dual of ``ν``)      ``[f (world), τ (base frame)]``
=====================  =================================  ==================================

Joints are matched by name (MuJoCo's order is not assumed to be Pinocchio's).

Flexible joints (``MjcfOptions.flexible_joints`` with a :class:`~hybrid_felan.sim.true_robot.TrueRobot` whose joint
effects have ``flexibility > 0``) become two bodies: the link, and a rotor body ``<joint>_rotor`` beside it in the
parent body (same placement, a joint ``<joint>_rotor`` on the same axis, rotor inertia ``B`` as that joint's
armature, which like the reduced flexible-joint model neglects the rotor's gyroscopic coupling with its carrier;
the body itself carries :data:`ROTOR_BODY_MASS` kg on the axis, as MuJoCo needs a positive mass). A fixed tendon
``<joint>_spring`` of length ``q − θ``, stiffness ``K`` and rest length 0 couples them (passive torque ``K (θ − q)``
on the link, its opposite on the rotor), and the joint's motor (named as the joint) drives the rotor.
MuJoCo scales its soft contacts' regularisation by the bodies' inverse weights at ``qpos0`` (``body_invweight0``,
from the mass matrix), which count a rigid joint's armature but not a rotor behind a spring: the model built by
:func:`build_mujoco_model` takes them (and the links' ``dof_invweight0``) from the rigid equivalent, the rotor
inertia as the joint's armature, so that the floor is as soft as for the rigid robot and ``K → ∞`` is its limit
(set on the compiled model: ``MujocoRobot.xml`` compiled again has MuJoCo's own).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import mujoco
import numpy as np
import pinocchio as pin

from ..config import Config, is_integer, is_number
from ..errors import RobotModelError, SimulationError
from ..robots.robot_model import RobotModel

__all__ = [
    "MjcfOptions",
    "FootGeometry",
    "MujocoRobot",
    "build_mujoco_model",
    "mjcf_from_robot",
    "foot_geometries",
    "DEFAULT_FOOT_RADIUS",
    "quat_xyzw_to_matrix",
    "ROTOR_BODY_MASS",
    "ROTOR_SUFFIX",
]

ROTOR_BODY_MASS = 1e-9
"""kg, the mass of a flexible joint's rotor body (on its axis; its inertia ``B`` is the rotor joint's armature)."""

ROTOR_SUFFIX = "_rotor"
"""A flexible joint's rotor body and rotor joint are ``<joint name>_rotor``; its spring tendon ``<joint>_spring``."""

_ROTOR_BODY_INERTIA = 1e-12  # kg·m², the rotor body's own (MuJoCo needs a positive one); B is its joint's armature
_INTEGRATORS = ("Euler", "implicitfast", "RK4")

DEFAULT_FOOT_RADIUS = 0.025
"""m. Radius of a contact sphere when the URDF's foot link has no sphere collision."""

_ROBOT_CONTYPE, _ROBOT_CONAFFINITY = 2, 1  # robot geoms: collide with the floor, never with each other
_FLOOR_CONTYPE, _FLOOR_CONAFFINITY = 1, 2

_REVOLUTE_AXES = {"JointModelRX": (1, 0, 0), "JointModelRY": (0, 1, 0), "JointModelRZ": (0, 0, 1)}
_PRISMATIC_AXES = {"JointModelPX": (1, 0, 0), "JointModelPY": (0, 1, 0), "JointModelPZ": (0, 0, 1)}


@dataclass(frozen=True)
class FootGeometry:
    """The contact sphere of one contact frame.

    Attributes
    ----------
    frame : str
        Pinocchio contact frame name.
    joint_id : int
        Pinocchio joint (= MuJoCo body) that carries the sphere.
    center : (3,) m
        Sphere centre in that joint's frame.
    radius : float, m
    """

    frame: str
    joint_id: int
    center: tuple[float, float, float]
    radius: float


def quat_xyzw_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices from unit quaternions ``[x, y, z, w]``, (..., 4) -> (..., 3, 3)."""
    quat = np.asarray(quat, dtype=float)
    x, y, z, w = (quat[..., k] for k in range(4))
    out = np.empty(quat.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def _fmt(values) -> str:
    return " ".join(repr(float(x)) for x in np.ravel(values))


def _urdf_sphere(root: ET.Element | None, link: str) -> tuple[np.ndarray, float] | None:
    """(origin xyz, radius) of the first sphere collision of ``link`` in a parsed URDF, if any."""
    if root is None:
        return None
    for node in root.iter("link"):
        if node.get("name") != link:
            continue
        for collision in node.findall("collision"):
            sphere = collision.find("geometry/sphere")
            if sphere is None:
                continue
            origin = collision.find("origin")
            # a sphere does not change under the origin's rotation: only its xyz matters
            xyz = np.zeros(3) if origin is None else np.array(origin.get("xyz", "0 0 0").split(), dtype=float)
            return xyz, float(sphere.get("radius"))
    return None


def foot_geometries(robot: RobotModel, *, foot_radius: float | None = None) -> tuple[FootGeometry, ...]:
    """The contact sphere of each of ``robot.contact_frames``.

    Parameters
    ----------
    robot : RobotModel
    foot_radius : float, optional, m
        ``None``: the sphere collision of the URDF link named like the frame (centre and radius), or a sphere
        of :data:`DEFAULT_FOOT_RADIUS` at the frame origin when there is none. A value: a sphere of that
        radius centred at the frame origin.
    """
    model = robot.model
    urdf = robot.urdf_path
    root = ET.parse(urdf).getroot() if foot_radius is None and urdf is not None and Path(urdf).is_file() else None
    feet = []
    for name in robot.contact_frames:
        frame = model.frames[robot.frame_id(name)]
        found = _urdf_sphere(root, name)
        if found is None:
            offset, radius = np.zeros(3), DEFAULT_FOOT_RADIUS if foot_radius is None else float(foot_radius)
        else:
            offset, radius = found
        if not radius > 0:
            raise RobotModelError(f"{robot.name}: contact sphere of frame {name!r} must have a positive radius")
        center = frame.placement.act(np.asarray(offset, dtype=float))
        feet.append(FootGeometry(name, int(frame.parentJoint), tuple(float(c) for c in center), radius))
    return tuple(feet)


def _joint_xml(model: pin.Model, j: int, *, name: str | None = None, armature: float | None = None) -> str:
    """The MJCF joint of Pinocchio joint ``j`` (``name`` and ``armature`` override its own: a rotor's joint)."""
    joint = model.joints[j]
    kind = joint.shortname()
    name = model.names[j] if name is None else name
    armature = float(model.armature[joint.idx_v]) if armature is None else float(armature)
    if kind in _REVOLUTE_AXES or kind == "JointModelRevoluteUnaligned":
        axis = _REVOLUTE_AXES.get(kind) or np.asarray(joint.extract().axis)
        mj_type = "hinge"
    elif kind in _PRISMATIC_AXES or kind == "JointModelPrismaticUnaligned":
        axis = _PRISMATIC_AXES.get(kind) or np.asarray(joint.extract().axis)
        mj_type = "slide"
    else:
        raise RobotModelError(
            f"joint {name!r} has Pinocchio type {kind}: only revolute and prismatic joints (and a free-flyer "
            "root) can be converted to MuJoCo"
        )
    return (f'<joint name="{name}" type="{mj_type}" axis="{_fmt(axis)}" armature="{armature!r}" '
            'damping="0" frictionloss="0" limited="false"/>')


def _rotors(robot: RobotModel, flexibility, motor_inertia) -> dict[str, tuple[float, float]]:
    """``{joint name: (K, B)}`` of the flexible actuated joints, in Pinocchio order."""
    if flexibility is None:
        return {}
    n = robot.n_actuated
    try:
        k, b = (np.broadcast_to(np.asarray(x, dtype=float), (n,))
                for x in (flexibility, 0.0 if motor_inertia is None else motor_inertia))
    except ValueError as err:
        raise RobotModelError(f"{robot.name}: flexibility and motor_inertia need one value (or one per actuated "
                              f"joint, {n}), got {np.shape(flexibility)} and {np.shape(motor_inertia)}") from err
    rotors = {}
    for name, kj, bj in zip(robot.joint_names, k, b):
        if not (np.isfinite(kj) and kj >= 0):
            raise RobotModelError(f"{robot.name}: joint {name!r} has flexibility {float(kj)!r}; it must be finite and >= 0")
        if kj > 0 and not (np.isfinite(bj) and bj > 0):
            raise RobotModelError(f"{robot.name}: flexible joint {name!r} needs a motor inertia > 0, got {float(bj)!r}")
        if kj > 0:
            rotors[name] = (float(kj), float(bj))
    return rotors


def _inertial_xml(inertia: pin.Inertia, body: str) -> str:
    mass = float(inertia.mass)
    if not mass > 0:
        raise RobotModelError(f"body of joint {body!r} has mass {mass}: MuJoCo needs positive masses")
    c = np.asarray(inertia.inertia)
    full = [c[0, 0], c[1, 1], c[2, 2], c[0, 1], c[0, 2], c[1, 2]]
    return f'<inertial pos="{_fmt(inertia.lever)}" mass="{mass!r}" fullinertia="{_fmt(full)}"/>'


@dataclass(frozen=True)
class MjcfOptions(Config):
    """What the generated MuJoCo model adds to the robot.

    Attributes
    ----------
    timestep : float, s
        Physics time step (semi-implicit Euler integrator).
    floor : bool or None
        Add the floor plane ``z = 0`` (None: when the robot has a floating base and contact frames).
    friction : float
        Floor / foot Coulomb friction coefficient.
    foot_radius : float or None, m
        See :func:`foot_geometries`.
    solver_tolerance, solver_iterations
        MuJoCo's constraint solver (Newton) settings; a tight tolerance keeps the recorded accelerations
        consistent with the recorded contact forces.
    integrator : {"Euler", "implicitfast", "RK4"}
        MuJoCo's integrator (``"Euler"`` is semi-implicit Euler).
    flexible_joints : bool
        Model a TrueRobot's flexible joints as rotor + spring (see the module docstring); a TrueRobot with flexible
        joints is refused without it.
    """

    timestep: float = 1e-3
    floor: bool | None = None
    friction: float = 1.0
    foot_radius: float | None = None
    solver_tolerance: float = 1e-10
    solver_iterations: int = 100
    integrator: str = "Euler"
    flexible_joints: bool = False

    def __post_init__(self):
        self.require(is_number(self.timestep) and self.timestep > 0, "timestep", "a number > 0 (s)")
        self.require(is_number(self.friction) and self.friction >= 0, "friction", "a number >= 0")
        self.require(is_integer(self.solver_iterations) and self.solver_iterations >= 1, "solver_iterations",
                     "an integer >= 1")
        self.require(self.integrator in _INTEGRATORS, "integrator", "one of " + ", ".join(map(repr, _INTEGRATORS)))
        self.require(isinstance(self.flexible_joints, bool), "flexible_joints", "true or false")


def mjcf_from_robot(robot: RobotModel, options: MjcfOptions | None = None, *,
                    flexibility: np.ndarray | None = None, motor_inertia: np.ndarray | None = None) -> str:
    """The MJCF text of ``robot`` (see the module docstring for what is and is not modelled): its Pinocchio model
    (inertias, armature, joint placements) converted body by body, with ``options``.

    Parameters
    ----------
    robot : RobotModel
    options : MjcfOptions, optional
    flexibility, motor_inertia : (n_actuated,), optional, N·m/rad and kg·m²
        Joints with ``flexibility > 0`` get a rotor of inertia ``motor_inertia`` behind a spring (module docstring).

    Raises
    ------
    RobotModelError
        A joint type MuJoCo cannot take, a massless body, or flexibility / motor inertias of the wrong length or
        a flexible joint without a positive motor inertia.
    """
    o = options or MjcfOptions()
    rotors = _rotors(robot, flexibility, motor_inertia)
    floor, friction = o.floor, o.friction
    model = robot.model
    floor = bool(robot.floating_base and robot.contact_frames) if floor is None else floor
    feet = foot_geometries(robot, foot_radius=o.foot_radius) if floor else ()
    geoms: dict[int, list[str]] = {}
    for foot in feet:
        geoms.setdefault(foot.joint_id, []).append(
            f'<geom name="{foot.frame}" type="sphere" size="{foot.radius!r}" pos="{_fmt(foot.center)}" '
            f'contype="{_ROBOT_CONTYPE}" conaffinity="{_ROBOT_CONAFFINITY}" condim="3" '
            f'friction="{friction!r} 0 0"/>'
        )
    children: dict[int, list[int]] = {}
    for j in range(1, model.njoints):
        children.setdefault(int(model.parents[j]), []).append(j)

    def body(j: int, depth: int) -> list[str]:
        pad = "  " * depth
        placement = model.jointPlacements[j]
        quat = pin.Quaternion(placement.rotation).coeffs()  # xyzw
        name = model.names[j]
        lines = [f'{pad}<body name="{name}" pos="{_fmt(placement.translation)}" '
                 f'quat="{_fmt([quat[3], quat[0], quat[1], quat[2]])}">']
        if model.joints[j].shortname() == "JointModelFreeFlyer":
            if j != 1 or model.parents[j] != 0:
                raise RobotModelError(f"free-flyer joint {name!r} must be the root joint")
            lines.append(f'{pad}  <freejoint name="{name}"/>')
        else:
            lines.append(f"{pad}  " + _joint_xml(model, j))
        lines.append(f"{pad}  " + _inertial_xml(model.inertias[j], name))
        lines.extend(f"{pad}  {g}" for g in geoms.get(j, []))
        for child in children.get(j, []):
            lines.extend(body(child, depth + 1))
        lines.append(f"{pad}</body>")
        if name in rotors:  # the rotor: beside the link in the parent body, on the same axis
            rotor = name + ROTOR_SUFFIX
            lines += [
                f'{pad}<body name="{rotor}" pos="{_fmt(placement.translation)}" '
                f'quat="{_fmt([quat[3], quat[0], quat[1], quat[2]])}">',
                f"{pad}  " + _joint_xml(model, j, name=rotor, armature=rotors[name][1]),
                f'{pad}  <inertial pos="0 0 0" mass="{ROTOR_BODY_MASS!r}" '
                f'diaginertia="{_fmt([_ROTOR_BODY_INERTIA] * 3)}"/>',
                f"{pad}</body>"]
        return lines

    gravity = np.asarray(model.gravity.linear)
    world = []
    if floor:
        world.append(f'<geom name="floor" type="plane" size="0 0 1" contype="{_FLOOR_CONTYPE}" '
                     f'conaffinity="{_FLOOR_CONAFFINITY}" condim="3" friction="{friction!r} 0 0"/>')
    for root in children.get(0, []):
        world.extend(body(root, 2))
    actuated = [j for j in range(1, model.njoints) if model.joints[j].shortname() != "JointModelFreeFlyer"]
    driven = {model.names[j]: model.names[j] + (ROTOR_SUFFIX if model.names[j] in rotors else "") for j in actuated}
    motors = [f'<motor name="{name}" joint="{joint}" gear="1"/>' for name, joint in driven.items()]
    springs = [f'<fixed name="{name}_spring" stiffness="{k!r}" springlength="0 0"><joint joint="{name}" coef="1"/>'
               f'<joint joint="{name + ROTOR_SUFFIX}" coef="-1"/></fixed>' for name, (k, _) in rotors.items()]
    return "\n".join([
        f'<mujoco model="{robot.name}">',
        '  <compiler angle="radian" inertiafromgeom="false" balanceinertia="false" boundmass="0" '
        'boundinertia="0" autolimits="true"/>',
        f'  <option timestep="{o.timestep!r}" gravity="{_fmt(gravity)}" integrator="{o.integrator}" solver="Newton" '
        f'tolerance="{o.solver_tolerance!r}" iterations="{int(o.solver_iterations)}" cone="pyramidal"/>',
        "  <worldbody>",
        *("    " + line if line.startswith("<geom") else line for line in world),
        "  </worldbody>",
        *(["  <tendon>", *(f"    {x}" for x in springs), "  </tendon>"] if springs else []),
        "  <actuator>",
        *(f"    {m}" for m in motors),
        "  </actuator>",
        "</mujoco>",
    ])


class MujocoRobot:
    """A compiled MuJoCo model of a :class:`RobotModel` with index maps and state conversions.

    Build one with :func:`build_mujoco_model`. All conversion methods take one sample or a batch
    (leading dimension N) and return the matching shape.

    Attributes
    ----------
    robot : RobotModel
        The robot whose Pinocchio model was converted (for a TrueRobot: its true ``robot``).
    model : mujoco.MjModel
    xml : str
        The MJCF it was compiled from.
    feet : tuple of FootGeometry
        Contact spheres, in the order of ``robot.contact_frames`` (empty without a floor).
    foot_geom_ids : (n_feet,) int
        MuJoCo geom id of each foot sphere.
    floor_geom_id : int or None
    base_body_id : int or None
        MuJoCo body of the floating base.
    body_ids : (n_bodies,) int
        MuJoCo body id of each Pinocchio joint 1..njoints-1.
    joint_qpos : (n_actuated,) int
        ``qpos`` address of each actuated joint, in Pinocchio's order.
    joint_qvel : (n_actuated,) int
        ``qvel`` / ``qacc`` / ``qfrc_*`` address of each actuated joint, in Pinocchio's order.
    actuator_ids : (n_actuated,) int
        ``ctrl`` index of each actuated joint's motor (gear 1, torque in N·m), in Pinocchio's order; a flexible
        joint's motor drives its rotor.
    flexible : (n_actuated,) bool
        The joints modelled as rotor + spring (all False for a rigid model).
    rotor_qpos, rotor_qvel : (n_flexible,) int
        ``qpos`` and ``qvel`` addresses of the flexible joints' rotors, in Pinocchio's order.
    motor_qpos, motor_qvel : (n_actuated,) int
        ``qpos`` and ``qvel`` addresses of each actuated joint's motor, in Pinocchio's order: its rotor on a
        flexible joint, the joint itself on a rigid one (where they equal ``joint_qpos``, ``joint_qvel``).
    """

    def __init__(self, robot: RobotModel, model: mujoco.MjModel, xml: str, feet: Sequence[FootGeometry]):
        self.robot = robot
        self.model = model
        self.xml = xml
        self.feet = tuple(feet)
        pm = robot.model
        self._floating = robot.floating_base
        names = robot.joint_names
        self.joint_qpos = np.array([model.jnt_qposadr[self._jid(n)] for n in names], dtype=np.int64)
        self.joint_qvel = np.array([model.jnt_dofadr[self._jid(n)] for n in names], dtype=np.int64)
        self.flexible = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n + ROTOR_SUFFIX) >= 0
                                  for n in names], dtype=bool)
        rotors = [self._jid(n + ROTOR_SUFFIX) for n, f in zip(names, self.flexible) if f]
        self.rotor_qpos = np.array([model.jnt_qposadr[j] for j in rotors], dtype=np.int64)
        self.rotor_qvel = np.array([model.jnt_dofadr[j] for j in rotors], dtype=np.int64)
        self.motor_qpos, self.motor_qvel = self.joint_qpos.copy(), self.joint_qvel.copy()
        self.motor_qpos[self.flexible], self.motor_qvel[self.flexible] = self.rotor_qpos, self.rotor_qvel
        self.actuator_ids = np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names], dtype=np.int64
        )
        self.body_ids = np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, pm.names[j]) for j in range(1, pm.njoints)],
            dtype=np.int64,
        )
        self.foot_geom_ids = np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f.frame) for f in self.feet], dtype=np.int64
        )
        floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self.floor_geom_id = None if floor < 0 else int(floor)
        self.base_body_id = int(self.body_ids[0]) if self._floating else None
        if self._floating:
            free = self._jid(pm.names[1])
            self._free_qpos, self._free_qvel = int(model.jnt_qposadr[free]), int(model.jnt_dofadr[free])
        n_rotors = len(rotors)
        if model.nq != robot.nq + n_rotors or model.nv != robot.nv + n_rotors or model.nu != robot.n_actuated:
            raise SimulationError(
                f"{robot.name}: MuJoCo model has nq={model.nq}, nv={model.nv}, nu={model.nu}; Pinocchio has "
                f"nq={robot.nq}, nv={robot.nv}, n_actuated={robot.n_actuated}"
                + (f" (and {n_rotors} rotors)" if n_rotors else "")
            )

    def _jid(self, name: str) -> int:
        jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise SimulationError(f"{self.robot.name}: joint {name!r} is missing from the MuJoCo model")
        return int(jid)

    def new_data(self) -> mujoco.MjData:
        """A fresh ``MjData`` (each caller its own, as with ``pin.Data``)."""
        return mujoco.MjData(self.model)

    @property
    def total_mass(self) -> float:
        """kg, sum of MuJoCo's body masses."""
        return float(np.sum(self.model.body_mass))

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _rows(x: np.ndarray, width: int, what: str) -> tuple[np.ndarray, bool]:
        arr = np.asarray(x, dtype=float)
        single = arr.ndim == 1
        arr = np.atleast_2d(arr)
        if arr.ndim != 2 or arr.shape[1] != width:
            raise SimulationError(f"{what} must have shape ({width},) or (N, {width}), got {np.shape(x)}")
        return arr, single

    def _rotation(self, q: np.ndarray) -> np.ndarray:
        return quat_xyzw_to_matrix(q[:, 3:7])

    # ------------------------------------------------------------------ configuration
    def qpos_from_q(self, q: np.ndarray) -> np.ndarray:
        """MuJoCo ``qpos`` from Pinocchio ``q`` (quaternion xyzw -> wxyz, joints by name; rotors at their links'
        positions, springs relaxed)."""
        q, single = self._rows(q, self.robot.nq, "q")
        out = np.zeros((q.shape[0], self.model.nq))
        first = 7 if self._floating else 0
        if self._floating:
            a = self._free_qpos
            out[:, a:a + 3] = q[:, :3]
            out[:, a + 3] = q[:, 6]
            out[:, a + 4:a + 7] = q[:, 3:6]
        out[:, self.joint_qpos] = q[:, first:]
        out[:, self.rotor_qpos] = q[:, first:][:, self.flexible]
        return out[0] if single else out

    def q_from_qpos(self, qpos: np.ndarray) -> np.ndarray:
        """Pinocchio ``q`` from MuJoCo ``qpos``."""
        qpos, single = self._rows(qpos, self.model.nq, "qpos")
        out = np.zeros((qpos.shape[0], self.robot.nq))
        first = 7 if self._floating else 0
        if self._floating:
            a = self._free_qpos
            out[:, :3] = qpos[:, a:a + 3]
            out[:, 3:6] = qpos[:, a + 4:a + 7]
            out[:, 6] = qpos[:, a + 3]
        out[:, first:] = qpos[:, self.joint_qpos]
        return out[0] if single else out

    # ------------------------------------------------------------------ velocity, acceleration, force
    def _to_mujoco(self, q: np.ndarray, x: np.ndarray, what: str) -> np.ndarray:
        """A Pinocchio tangent vector (velocity or force, rows (…, nv)) in MuJoCo's layout: base linear part
        rotated from the base frame to the world frame, joints reordered."""
        q, single = self._rows(q, self.robot.nq, "q")
        x, _ = self._rows(x, self.robot.nv, what)
        out = np.zeros((x.shape[0], self.model.nv))
        if self._floating:
            k = self._free_qvel
            out[:, k:k + 3] = np.einsum("nij,nj->ni", self._rotation(q), x[:, :3])
            out[:, k + 3:k + 6] = x[:, 3:6]
        out[:, self.joint_qvel] = x[:, self.robot.actuated_v_slice]
        return out[0] if single else out

    def _to_pinocchio(self, q: np.ndarray, x: np.ndarray, what: str) -> np.ndarray:
        """Inverse of :meth:`_to_mujoco`: base linear part rotated from the world frame to the base frame."""
        q, single = self._rows(q, self.robot.nq, "q")
        x, _ = self._rows(x, self.model.nv, what)
        out = np.zeros((x.shape[0], self.robot.nv))
        if self._floating:
            k = self._free_qvel
            out[:, :3] = np.einsum("nji,nj->ni", self._rotation(q), x[:, k:k + 3])
            out[:, 3:6] = x[:, k + 3:k + 6]
        out[:, self.robot.actuated_v_slice] = x[:, self.joint_qvel]
        return out[0] if single else out

    def qvel_from_v(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """MuJoCo ``qvel`` from Pinocchio ``(q, ν)``: base linear velocity rotated to the world frame."""
        return self._to_mujoco(q, v, "v")

    def v_from_qvel(self, q: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Pinocchio ``ν`` from ``q`` and MuJoCo ``qvel``: base linear velocity in the base frame."""
        return self._to_pinocchio(q, qvel, "qvel")

    def qacc_from_a(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """MuJoCo ``qacc`` from Pinocchio ``(q, ν, ν̇)``: base part ``R (v̇_l + ω × v_l)``."""
        v, _ = self._rows(v, self.robot.nv, "v")
        a, single = self._rows(a, self.robot.nv, "a")
        if self._floating:
            a = a.copy()
            a[:, :3] = a[:, :3] + np.cross(v[:, 3:6], v[:, :3])
        out = self._to_mujoco(q, a, "a")
        return out[0] if single and out.ndim == 2 else out

    def a_from_qacc(self, q: np.ndarray, v: np.ndarray, qacc: np.ndarray) -> np.ndarray:
        """Pinocchio ``ν̇`` from ``(q, ν)`` and MuJoCo ``qacc``: base part ``Rᵀ p̈ − ω × v_l``."""
        v, single = self._rows(v, self.robot.nv, "v")
        out = self._to_pinocchio(q, qacc, "qacc")
        if self._floating:
            rows = out.reshape(-1, self.robot.nv)
            rows[:, :3] -= np.cross(v[:, 3:6], v[:, :3])
        return out

    def force_from_qfrc(self, q: np.ndarray, qfrc: np.ndarray) -> np.ndarray:
        """Pinocchio generalised force from a MuJoCo one (``qfrc_*``): base force rotated to the base frame.

        The map is the transpose of the velocity map, so power ``fᵀν`` is the same in both conventions.
        """
        return self._to_pinocchio(q, qfrc, "qfrc")

    def qfrc_from_force(self, q: np.ndarray, force: np.ndarray) -> np.ndarray:
        """MuJoCo generalised force from a Pinocchio one (inverse of :meth:`force_from_qfrc`)."""
        return self._to_mujoco(q, force, "force")

    def set_state(self, data: mujoco.MjData, q: np.ndarray, v: np.ndarray | None = None, *,
                  motor_position: np.ndarray | None = None, motor_velocity: np.ndarray | None = None) -> None:
        """Write one Pinocchio state ``(q, ν)`` into ``data`` (``ν`` default zero); no forward call.

        ``motor_position`` and ``motor_velocity`` (n_actuated,) rad, rad/s set the flexible joints' rotors (their
        entries on rigid joints are ignored); by default a rotor moves with its link (spring relaxed).
        """
        data.qpos[:] = self.qpos_from_q(q)
        data.qvel[:] = 0.0 if v is None else self.qvel_from_v(q, v)
        data.qvel[self.rotor_qvel] = data.qvel[self.joint_qvel[self.flexible]]
        for target, index, value, what in ((data.qpos, self.rotor_qpos, motor_position, "motor_position"),
                                           (data.qvel, self.rotor_qvel, motor_velocity, "motor_velocity")):
            if value is not None:
                rows, _ = self._rows(value, self.robot.n_actuated, what)
                target[index] = rows[0, self.flexible]

    def inverse_dynamics(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> dict[str, np.ndarray]:
        """MuJoCo's inverse dynamics (``mj_inverse``) at Pinocchio states, in Pinocchio's force convention.

        Returns
        -------
        dict with (N, nv) or (nv,) arrays
            ``"inverse"``: ``qfrc_inverse``, the applied forces that produce ``a`` given the contacts;
            ``"constraint"``: ``qfrc_constraint`` (contact forces of MuJoCo's soft contact model at ``a``);
            ``"rigid_body"``: ``qfrc_inverse + qfrc_passive + qfrc_constraint = M a + bias`` (armature
            included), the quantity Pinocchio's ``rnea`` computes.
        """
        if self.flexible.any():
            raise SimulationError(f"{self.robot.name}: MuJoCo's inverse dynamics of a model with flexible joints "
                                  "needs the rotors' states too; build the rigid model for it")
        q2, single = self._rows(q, self.robot.nq, "q")
        v2, _ = self._rows(v, self.robot.nv, "v")
        a2, _ = self._rows(a, self.robot.nv, "a")
        qpos, qvel, qacc = self.qpos_from_q(q2), self.qvel_from_v(q2, v2), self.qacc_from_a(q2, v2, a2)
        data = self.new_data()
        inv = np.empty_like(qacc)
        con = np.empty_like(qacc)
        passive = np.empty_like(qacc)
        for i in range(qpos.shape[0]):
            data.qpos[:], data.qvel[:], data.qacc[:] = qpos[i], qvel[i], qacc[i]
            mujoco.mj_inverse(self.model, data)
            inv[i], con[i], passive[i] = data.qfrc_inverse, data.qfrc_constraint, data.qfrc_passive
        out = {
            "inverse": self.force_from_qfrc(q2, inv),
            "constraint": self.force_from_qfrc(q2, con),
            "rigid_body": self.force_from_qfrc(q2, inv + passive + con),
        }
        return {k: x[0] for k, x in out.items()} if single else out


def build_mujoco_model(robot, options: MjcfOptions | None = None) -> MujocoRobot:
    """Compile the MuJoCo model of a robot.

    Parameters
    ----------
    robot : RobotModel or TrueRobot
        A TrueRobot is simulated with its true bodies and armature (``true_robot.robot``), and with
        ``options.flexible_joints`` its flexible joints as rotor + spring (module docstring).
    options : MjcfOptions, optional

    Raises
    ------
    RobotModelError
        A joint type MuJoCo cannot take or a massless body.
    SimulationError
        MuJoCo rejected the generated model (the message names MuJoCo's reason); a TrueRobot with flexible joints
        without ``options.flexible_joints``.
    """
    options = options or MjcfOptions()
    effects = getattr(robot, "effects", None)
    flexible = effects is not None and bool(effects.flexible.any())
    robot = getattr(robot, "robot", robot)
    if flexible and not options.flexible_joints:
        raise SimulationError(f"the true {robot.name} has flexible joints (joint effect 'flexibility' > 0): build its "
                              "MuJoCo model with MjcfOptions(flexible_joints=True) (rotor + spring per joint)")
    if not isinstance(robot, RobotModel):
        raise RobotModelError(f"expected a RobotModel or TrueRobot, got {type(robot).__name__}")
    xml = mjcf_from_robot(robot, options, **({"flexibility": effects.flexibility,
                                               "motor_inertia": effects.motor_inertia} if flexible else {}))
    model = _compile(xml, robot)
    floor = bool(robot.floating_base and robot.contact_frames) if options.floor is None else options.floor
    feet = foot_geometries(robot, foot_radius=options.foot_radius) if floor else ()
    mjr = MujocoRobot(robot, model, xml, feet)
    if flexible:  # the contacts' inverse weights of the rigid equivalent (module docstring)
        arm = robot.armature + np.where(effects.flexible, effects.motor_inertia, 0.0)
        rigid_xml = mjcf_from_robot(robot.with_armature(arm), options)
        rigid = MujocoRobot(robot, _compile(rigid_xml, robot), rigid_xml, ())  # ids by name: rotors shift them
        model.body_invweight0[mjr.body_ids] = rigid.model.body_invweight0[rigid.body_ids]
        model.dof_invweight0[mjr.joint_qvel] = rigid.model.dof_invweight0[rigid.joint_qvel]
        if mjr._floating:
            model.dof_invweight0[mjr._free_qvel:mjr._free_qvel + 6] = \
                rigid.model.dof_invweight0[rigid._free_qvel:rigid._free_qvel + 6]
    return mjr


def _compile(xml: str, robot: RobotModel) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as err:
        raise SimulationError(f"MuJoCo rejected the model generated for {robot.name!r}: {err}") from err
