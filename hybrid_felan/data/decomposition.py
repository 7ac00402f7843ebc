"""``TorqueDecomposition``: generalised forces split by origin — what simulators record and models predict."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TorqueDecomposition", "DECOMPOSITION_TERMS"]

#: the terms of a decomposition, in the order of the equation of motion
DECOMPOSITION_TERMS = ("inertial", "coriolis", "gravity", "friction")


@dataclass(frozen=True)
class TorqueDecomposition:
    """Generalised forces split by origin, each (N, nv) (or (nv,) for one sample), N·m (N on base translations).

    ``inertial = H(q) a``, ``coriolis = C(q, ν) ν``, ``gravity = g(q)``, ``friction`` = joint friction
    (zero on the base); ``total`` is their sum, the prediction of ``Sᵀτ + Σ J_cᵀ f_c``.
    """

    inertial: np.ndarray
    coriolis: np.ndarray
    gravity: np.ndarray
    friction: np.ndarray

    def __post_init__(self):
        shapes = {np.shape(getattr(self, t)) for t in DECOMPOSITION_TERMS}
        if len(shapes) != 1:
            raise ValueError(f"decomposition terms have different shapes {sorted(shapes)}")

    @property
    def total(self) -> np.ndarray:
        return self.inertial + self.coriolis + self.gravity + self.friction

    def as_dict(self) -> dict[str, np.ndarray]:
        return {t: getattr(self, t) for t in DECOMPOSITION_TERMS}

    def sample(self, i: int) -> "TorqueDecomposition":
        """Row ``i`` of a batched decomposition."""
        return TorqueDecomposition(*(getattr(self, t)[i] for t in DECOMPOSITION_TERMS))
