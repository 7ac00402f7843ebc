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

    Preallocated: :meth:`update` fills ``points`` (n_feet, 3) and ``jacobians`` (n_feet, 3, nv) in place using
    its own ``pin.Data``. ``J_p = J_lin − [p − o_j]× J_ang`` with ``J`` the joint's world-aligned Jacobian.
    """

    def __init__(self, robot, feet: tuple[FootSphere, ...]):
        self.model = robot.model
        self.data = robot.model.createData()
        self.feet = feet
        self.n = len(feet)
        self.points = np.zeros((self.n, 3))
        self.centers = np.zeros((self.n, 3))
        self.jacobians = np.zeros((self.n, 3, robot.nv))
        self._centers_local = np.array([f.center for f in feet], dtype=float).reshape(self.n, 3)
        self._radius = np.array([f.radius for f in feet], dtype=float)
        self._joints = [f.joint for f in feet]

    def update(self, q: np.ndarray) -> None:
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        for k, j in enumerate(self._joints):
            placement = data.oMi[j]
            center = placement.act(self._centers_local[k])
            self.centers[k] = center
            point = center.copy()
            point[2] -= self._radius[k]
            self.points[k] = point
            J = pin.getJointJacobian(model, data, j, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            r = point - placement.translation
            lin, ang = J[:3], J[3:]
            # ω × r = −[r]× ω
            self.jacobians[k] = lin - np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]]) @ ang
