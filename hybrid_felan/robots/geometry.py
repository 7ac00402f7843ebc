"""Link geometry: axis-aligned boxes of the URDF collision geometry (through coal), per body and per chain.

Calibration bounds each body's centre of mass and mass distribution by its box (``calibration.constraints``);
the hybrid model bounds each chain's centre of mass by the union of its bodies' boxes (:func:`group_com_boxes`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pinocchio as pin

from ..errors import RobotModelError
from .robot_model import RobotModel

__all__ = ["Box", "collision_boxes", "group_com_boxes"]


@dataclass(frozen=True)
class Box:
    """Axis-aligned box in a body frame, m.

    Attributes
    ----------
    lower, upper : (3,) tuples, ``lower < upper`` componentwise
    """

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def __post_init__(self):
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise RobotModelError(f"box needs lower < upper (3,) each, got {self.lower}, {self.upper}")
        object.__setattr__(self, "lower", tuple(float(x) for x in lo))
        object.__setattr__(self, "upper", tuple(float(x) for x in hi))

    def grown(self, margin: float) -> "Box":
        return Box(tuple(x - margin for x in self.lower), tuple(x + margin for x in self.upper))

    def union(self, other: "Box") -> "Box":
        return Box(tuple(np.minimum(self.lower, other.lower)), tuple(np.maximum(self.upper, other.upper)))


def _geometry_box(geom_object) -> Box:
    geo = geom_object.geometry
    placement = geom_object.placement
    if hasattr(geo, "num_vertices") and geo.num_vertices > 0:
        pts = np.asarray(geo.vertices(), dtype=float).reshape(-1, 3)
    else:
        geo.computeLocalAABB()
        lo, hi = np.asarray(geo.aabb_local.min_), np.asarray(geo.aabb_local.max_)
        pts = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    world = pts @ placement.rotation.T + placement.translation
    return Box(tuple(world.min(axis=0)), tuple(world.max(axis=0)))


def collision_boxes(robot: RobotModel, *, margin: float = 0.0, urdf_path=None) -> dict[str, Box]:
    """Axis-aligned bounding boxes of each body's collision geometry, in the body (joint) frame.

    Built with Pinocchio's ``buildGeomFromUrdf`` (coal shapes and meshes, ``RobotModel.package_dirs()``);
    several geometries on one body (fixed links merged into it) give the union of their boxes. Bodies without
    collision geometry are absent from the result.

    Parameters
    ----------
    robot : RobotModel
    margin : float, m
        Grown by this on every side.
    urdf_path : path, optional
        Default ``robot.urdf_path``.

    Raises
    ------
    RobotModelError
        The robot has no URDF or Pinocchio / coal cannot read its collision geometry.
    """
    path = urdf_path or robot.urdf_path
    if path is None:
        raise RobotModelError(f"{robot.name} has no URDF: give the boxes explicitly")
    key = (str(Path(path).resolve()), Path(path).stat().st_mtime_ns if Path(path).exists() else 0, float(margin),
           robot.body_names, tuple(robot.locked_joints))
    if key not in _BOX_CACHE:
        _BOX_CACHE[key] = _collision_boxes(robot, path, margin)
    return dict(_BOX_CACHE[key])


_BOX_CACHE: dict = {}  # boxes are immutable; reading meshes costs ~0.4 s per robot


def _collision_boxes(robot: RobotModel, path, margin: float) -> dict[str, Box]:
    try:
        geom = pin.buildGeomFromUrdf(robot.model, str(path), pin.GeometryType.COLLISION,
                                     package_dirs=RobotModel.package_dirs())
    except (RuntimeError, ValueError) as err:
        raise RobotModelError(f"cannot read the collision geometry of {path}: {err}") from err
    boxes: dict[str, Box] = {}
    for go in geom.geometryObjects:
        j = int(go.parentJoint)
        if j == 0:
            continue
        name = robot.body_names[j - 1]
        box = _geometry_box(go)
        boxes[name] = box if name not in boxes else boxes[name].union(box)
    return {k: v.grown(margin) if margin else v for k, v in boxes.items()}


def group_com_boxes(robot: RobotModel, groups: Sequence[Sequence[int]], *, margin: float = 0.02
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (base frame, neutral configuration) that contain the centre of mass of each group of bodies.

    A group's CoM is a mass-weighted mean of its bodies' CoMs, so it lies in the box around every body's
    collision geometry (:func:`collision_boxes`) placed at the neutral configuration; a body without
    collision geometry contributes its CAD CoM. Massless bodies are skipped.

    Parameters
    ----------
    robot : RobotModel
    groups : sequence of sequences of Pinocchio joint ids (bodies), e.g. the trunk and each chain
    margin : float, m
        Grown by this on every side (CAD geometry is rarely exact).

    Returns
    -------
    lo, hi : (G, 3) m

    Raises
    ------
    RobotModelError
        The robot has no readable collision geometry, or a group has no body of positive mass.
    """
    boxes = collision_boxes(robot)
    model, data = robot.model, robot.new_data()
    pin.forwardKinematics(model, data, robot.neutral())
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=float)
    lo, hi = np.zeros((len(groups), 3)), np.zeros((len(groups), 3))
    for g, joint_ids in enumerate(groups):
        points = []
        for j in joint_ids:
            if model.inertias[j].mass <= 0:
                continue
            box = boxes.get(model.names[j])
            if box is None:
                local = np.asarray(model.inertias[j].lever)[None]
            else:
                b_lo, b_hi = np.asarray(box.lower), np.asarray(box.upper)
                local = b_lo + corners * (b_hi - b_lo)
            placement = data.oMi[j]
            points.append(local @ placement.rotation.T + placement.translation)
        if not points:
            raise RobotModelError(f"{robot.name}: CoM box of a group without a body of positive mass "
                                  f"(joints {list(joint_ids)})")
        points = np.concatenate(points)
        lo[g], hi[g] = points.min(axis=0) - margin, points.max(axis=0) + margin
    return lo, hi
