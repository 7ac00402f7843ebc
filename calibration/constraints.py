"""Physical-consistency constraints of inertial parameters, and the check of a CAD model against them.

For one body with parameters π (Pinocchio order, body frame) and an axis-aligned box ``[lo, hi]`` (m, body
frame) that contains its mass (from the URDF collision geometry through coal, or given):

* mass: ``m ≥ m_min``;
* centre of mass in the box: ``m·lo ≤ h ≤ m·hi`` (``h = m·c``), linear in π;
* mass inside the box: ``∫ (x_i − lo_i)(hi_i − x_i) dm ≥ 0`` per axis, i.e.
  ``Σ_ii − (lo_i + hi_i)·h_i + lo_i·hi_i·m ≤ 0`` with ``Σ`` the second moment (the pseudo-inertia's upper
  block) — linear in π; a CAD inertia too large for its geometry violates it;
* pseudo-inertia ``J(π) ⪰ 0`` (handled by the solver, see ``solver``).

Every linear constraint is a row ``c·π ≤ d`` with a name, so certificates report residuals by name.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from hybrid_felan.conventions import N_INERTIAL, pseudo_inertia
from hybrid_felan.errors import RobotModelError
from hybrid_felan.robots import RobotModel

__all__ = [
    "Box", "LinearConstraint", "body_constraints", "collision_boxes", "BodyCheck", "ConsistencyReport",
    "check_parameters", "pseudo_inertia_basis",
]

_AXES = "xyz"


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


@dataclass(frozen=True)
class LinearConstraint:
    """``coefficients · π ≤ bound`` (or ``=`` when ``equality``), π the 10 parameters of one block."""

    name: str
    coefficients: np.ndarray
    bound: float
    equality: bool = False

    def residual(self, pi: np.ndarray) -> float:
        """Violation (≥ 0; 0 when satisfied)."""
        g = float(self.coefficients @ pi - self.bound)
        return abs(g) if self.equality else max(0.0, g)


def pseudo_inertia_basis() -> np.ndarray:
    """(10, 4, 4) matrices ``E_k = J(e_k)`` with ``J(π) = Σ π_k E_k``."""
    return pseudo_inertia(np.eye(N_INERTIAL))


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


def body_constraints(label: str, box: Box | None, *, mass_min: float = 0.0) -> list[LinearConstraint]:
    """Linear constraints ``c·π ≤ d`` of one body (mass, CoM in box, mass inside box).

    Parameters
    ----------
    label : str
        Prefix of the constraint names (the body name).
    box : Box or None
        Without a box only the mass bound is returned.
    mass_min : float, kg
    """
    e = np.eye(N_INERTIAL)
    out = [LinearConstraint(f"{label}:mass>={mass_min:g}", -e[0], -mass_min)]
    if box is None:
        return out
    lo, hi = np.asarray(box.lower), np.asarray(box.upper)
    basis = pseudo_inertia_basis()
    for i, ax in enumerate(_AXES):
        out.append(LinearConstraint(f"{label}:com_{ax}<=hi", e[1 + i] - hi[i] * e[0], 0.0))
        out.append(LinearConstraint(f"{label}:com_{ax}>=lo", lo[i] * e[0] - e[1 + i], 0.0))
    for i, ax in enumerate(_AXES):
        sigma_ii = basis[:, i, i]
        coeff = sigma_ii - (lo[i] + hi[i]) * e[1 + i] + lo[i] * hi[i] * e[0]
        out.append(LinearConstraint(f"{label}:mass_in_box_{ax}", coeff, 0.0))
    return out


def _residual_unit(name: str) -> str:
    """Unit of a constraint's residual: second moment in the box, first moment, or mass."""
    if ":mass_in_box_" in name:
        return "kg·m²"
    return "kg·m" if ":com_" in name else "kg"


@dataclass(frozen=True)
class BodyCheck:
    """Consistency of one body's parameters.

    Attributes
    ----------
    body : str
    min_eigenvalue : float
        Smallest eigenvalue of the pseudo-inertia ``J(π)`` (kg·m² / kg·m / kg mixed; ≥ 0 when realisable).
    violations : dict name -> residual
        Linear constraints (mass, CoM / mass in the box) that are violated, with their residual.
    has_box : bool
    """

    body: str
    min_eigenvalue: float
    violations: dict
    has_box: bool

    @property
    def consistent(self) -> bool:
        return self.min_eigenvalue >= 0.0 and not self.violations


@dataclass(frozen=True)
class ConsistencyReport:
    """Consistency of a set of inertial parameters (a CAD model or a calibration).

    Attributes
    ----------
    bodies : tuple of BodyCheck
    """

    bodies: tuple[BodyCheck, ...]

    @property
    def consistent(self) -> bool:
        return all(b.consistent for b in self.bodies)

    @property
    def inconsistent_bodies(self) -> tuple[str, ...]:
        return tuple(b.body for b in self.bodies if not b.consistent)

    def summary(self) -> str:
        if self.consistent:
            return "all bodies physically consistent and inside their geometry"
        lines = []
        for b in self.bodies:
            if not b.consistent:
                what = ", ".join(f"{k} (by {v:.3g} {_residual_unit(k)})" for k, v in b.violations.items())
                if b.min_eigenvalue < 0:
                    what = f"pseudo-inertia not PSD (min eigenvalue {b.min_eigenvalue:.3g})" + (f"; {what}" if what else "")
                lines.append(f"{b.body}: {what}")
        return "; ".join(lines)

    def to_dict(self) -> dict:
        return {
            "consistent": self.consistent,
            "inconsistent_bodies": list(self.inconsistent_bodies),
            "bodies": [
                {"body": b.body, "min_eigenvalue": b.min_eigenvalue, "violations": dict(b.violations),
                 "has_box": b.has_box, "consistent": b.consistent}
                for b in self.bodies
            ],
        }


def check_parameters(names, parameters: np.ndarray, boxes: dict[str, Box] | None, *, mass_min: float = 0.0,
                     tol: float = 1e-12) -> ConsistencyReport:
    """Check (n, 10) parameters against J ⪰ 0 and their bodies' box constraints.

    Parameters
    ----------
    names : sequence of str
        Body names, one per row.
    parameters : (n, 10)
    boxes : dict body -> Box, optional
    tol : float
        Residuals up to this are not reported as violations.
    """
    params = np.asarray(parameters, dtype=float).reshape(-1, N_INERTIAL)
    checks = []
    for name, pi in zip(names, params):
        box = (boxes or {}).get(name)
        viol = {}
        for c in body_constraints(name, box, mass_min=mass_min):
            r = c.residual(pi)
            if r > tol:
                viol[c.name] = r
        checks.append(BodyCheck(name, float(np.linalg.eigvalsh(pseudo_inertia(pi)).min()), viol, box is not None))
    return ConsistencyReport(tuple(checks))
