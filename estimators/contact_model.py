"""Where a foot's contact force acts: the lowest point of its collision sphere on a flat floor.

The foot spheres come from Pinocchio's collision geometry model (``pin.buildGeomFromUrdf``, coal shapes), the
sphere attached to each contact frame. A force at the sphere's lowest point (world ``−z``) is what a simulator
with sphere-plane contacts applies; put at the frame origin it would miss the moment ``r × f``.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from ..errors import RobotModelError

__all__ = ["FootSphere", "foot_spheres", "PointContacts"]

_SKEW_ENTRIES = np.array([1, 2, 3, 5, 6, 7])
_SKEW_SOURCES = np.array([2, 1, 2, 0, 1, 0])
_SKEW_SIGNS = np.array([-1.0, 1.0, 1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class FootSphere:
    """A contact sphere: its frame, the joint it moves with, its centre in that joint's frame (m), its radius."""

    frame: str
    joint: int
    center: tuple[float, float, float]
    radius: float


def foot_spheres(robot, *, radius: float | None = None) -> tuple[FootSphere, ...]:
    """The collision sphere of each of ``robot.contact_frames``, from the URDF's collision geometry.

    ``radius`` given: a sphere of that radius at the frame origin instead (for URDFs without foot spheres).

    Raises
    ------
    RobotModelError
        A contact frame has no sphere in the collision model (and no ``radius`` was given).
    """
    model = robot.model
    if radius is not None:
        if not radius > 0:
            raise RobotModelError(f"foot sphere radius must be > 0 m, got {radius!r}")
        out = []
        for name in robot.contact_frames:
            frame = model.frames[robot.frame_id(name)]
            out.append(FootSphere(name, int(frame.parentJoint), tuple(frame.placement.translation.tolist()),
                                  float(radius)))
        return tuple(out)
    if robot.urdf_path is None:
        raise RobotModelError(f"{robot.name}: no URDF to read the foot spheres from; give radius=")
    geom = pin.buildGeomFromUrdf(model, str(robot.urdf_path), pin.GeometryType.COLLISION,
                                 package_dirs=robot.package_dirs())
    out = []
    for name in robot.contact_frames:
        fid = robot.frame_id(name)
        frame = model.frames[fid]
        found = [g for g in geom.geometryObjects
                 if isinstance(g.geometry, coal.Sphere) and (g.parentFrame == fid or g.name.startswith(name))]
        if not found:
            raise RobotModelError(f"{robot.name}: contact frame {name!r} has no collision sphere in "
                                  f"{robot.urdf_path}; give radius=")
        g = found[0]
        center = g.placement.translation if g.parentJoint == frame.parentJoint else None
        if center is None:
            raise RobotModelError(f"{robot.name}: the sphere of {name!r} is not on the frame's joint")
        out.append(FootSphere(name, int(g.parentJoint), tuple(np.asarray(center, float).tolist()),
                              float(g.geometry.radius)))
    return tuple(out)


class PointContacts:
    """World positions and world-aligned point Jacobians of the feet's lowest sphere points at one ``q``.

    Preallocated: :meth:`update` fills ``points`` (n_feet, 3) m, ``centers`` (n_feet, 3) m and ``jacobians``
    (n_feet, 3, nv) in place using its own ``pin.Data``, from one kinematics pass: with ``J`` the WORLD-frame
    Jacobian of all joints (spatial velocity at the world origin), ``J_p = (J_lin − [p]× J_ang)`` on the columns
    of the foot's kinematic chain (``support``), zero elsewhere.

    Attributes
    ----------
    support : (n_feet, nv) bool
        The velocity columns that move each foot (base and its chain's joints).
    """

    def __init__(self, robot, feet: tuple[FootSphere, ...]):
        model = robot.model
        self.model = model
        self.data = model.createData()
        self.feet = feet
        self.n = n = len(feet)
        self.points = np.zeros((n, 3))
        self.centers = np.zeros((n, 3))
        self.jacobians = np.zeros((n, 3, robot.nv))
        self._centers_local = np.array([f.center for f in feet], dtype=float).reshape(n, 3)
        self._radius = np.array([f.radius for f in feet], dtype=float)
        self._joints = [f.joint for f in feet]
        self.support = np.zeros((n, robot.nv), dtype=bool)
        for k, j in enumerate(self._joints):
            for i in model.supports[j]:
                joint = model.joints[i]
                if joint.nv > 0:
                    self.support[k, joint.idx_v:joint.idx_v + joint.nv] = True
        self._mask = self.support[:, None, :].astype(float)
        self._skew = np.zeros((n, 3, 3))
        self._work = np.zeros((n, 3, robot.nv))

    def update(self, q: np.ndarray) -> None:
        """Fill ``points``, ``centers`` and ``jacobians`` at configuration ``q`` (nq,)."""
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        centers = self.centers
        for k, j in enumerate(self._joints):
            centers[k] = data.oMi[j].act(self._centers_local[k])
        p = self.points
        np.copyto(p, centers)
        p[:, 2] -= self._radius
        J = data.J  # (6, nv), WORLD frame
        S = self._skew  # [p]× per foot: entries (0,1) (0,2) (1,0) (1,2) (2,0) (2,1) = −p_z p_y p_z −p_x −p_y p_x
        S.reshape(self.n, 9)[:, _SKEW_ENTRIES] = p[:, _SKEW_SOURCES] * _SKEW_SIGNS
        np.matmul(S, J[3:], out=self._work)
        np.subtract(J[:3], self._work, out=self.jacobians)
        self.jacobians *= self._mask
