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

import numpy as np

from hybrid_felan.conventions import N_INERTIAL, pseudo_inertia
from hybrid_felan.robots.geometry import Box, collision_boxes

__all__ = [
    "Box", "LinearConstraint", "body_constraints", "collision_boxes", "BodyCheck", "ConsistencyReport",
    "check_parameters", "pseudo_inertia_basis",
]

_AXES = "xyz"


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


def body_constraints(label: str, box: Box | None, *, mass_min: float = 0.0,
                     mass_max: float | None = None) -> list[LinearConstraint]:
    """Linear constraints ``c·π ≤ d`` of one body (mass bounds, CoM in box, mass inside box).

    Parameters
    ----------
    label : str
        Prefix of the constraint names (the body name).
    box : Box or None
        Without a box only the mass bounds are returned.
    mass_min : float, kg
    mass_max : float, optional, kg
        Upper mass bound (row ``label:mass<=…``); none by default.
    """
    e = np.eye(N_INERTIAL)
    out = [LinearConstraint(f"{label}:mass>={mass_min:g}", -e[0], -mass_min)]
    if mass_max is not None:
        out.append(LinearConstraint(f"{label}:mass<={mass_max:g}", e[0].copy(), float(mass_max)))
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
