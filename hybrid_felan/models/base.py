"""One contract for every inverse-dynamics model.

``fit(data) -> self``, ``predict(q, v, a) -> tau``, ``decompose(q, v, a)`` into inertial, Coriolis /
centripetal, gravity and friction torques, ``mass_matrix(q)``; structured models also answer
``chain_inertia(q)``. Settings are explicit keyword arguments of ``__init__``; learned state ends in ``_``;
using an unfitted model raises :class:`NotFittedError`. Subclasses fill the hooks ``_fit`` and
``_decompose`` (template methods); the public methods do the checks.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from ..errors import DatasetError, NotFittedError

__all__ = ["TorqueDecomposition", "InverseDynamicsModel", "as_batch"]


@dataclass(frozen=True)
class TorqueDecomposition:
    """Generalised forces split by origin, each (N, nv), N·m (N on base translations).

    ``inertial = H(q) a``, ``coriolis = C(q, ν) ν``, ``gravity = g(q)``, ``friction`` = joint friction
    (zero on the base); ``total`` is their sum, the model's prediction of ``Sᵀτ + Σ J_cᵀ f_c``.
    """

    inertial: np.ndarray
    coriolis: np.ndarray
    gravity: np.ndarray
    friction: np.ndarray

    def __post_init__(self):
        shapes = {a.shape for a in (self.inertial, self.coriolis, self.gravity, self.friction)}
        if len(shapes) != 1:
            raise ValueError(f"decomposition terms have different shapes {sorted(shapes)}")

    @property
    def total(self) -> np.ndarray:
        return self.inertial + self.coriolis + self.gravity + self.friction


def as_batch(x: np.ndarray, width: int, name: str) -> np.ndarray:
    """(N, width) float64 view of a (width,) or (N, width) input; raise a DatasetError otherwise."""
    arr = np.asarray(x, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != width:
        raise DatasetError(f"{name} must have shape (N, {width}), got {np.shape(x)}")
    return arr


class InverseDynamicsModel(ABC):
    """Base class of the inverse-dynamics models (nominal, DeLaN, FeLaN, modular FeLaN, hybrid, GP)."""

    #: name under which the model family is registered (``hybrid_felan.models.MODELS``)
    family: str = ""

    @property
    def is_fitted(self) -> bool:
        return getattr(self, "fitted_", False)

    def _check_fitted(self):
        if not self.is_fitted:
            raise NotFittedError(f"{type(self).__name__} is not fitted: call fit(data) first")

    def fit(self, data) -> "InverseDynamicsModel":
        """Fit on a TrajectoryDataset (or a DatasetCollection for multi-robot models); return self."""
        self._fit(data)
        self.fitted_ = True
        return self

    def decompose(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> TorqueDecomposition:
        """Split the predicted generalised forces into inertial, Coriolis, gravity and friction terms."""
        self._check_fitted()
        return self._decompose(q, v, a)

    def predict(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """(N, nv) predicted generalised forces ``H a + C ν + g + friction``."""
        return self.decompose(q, v, a).total

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """(N, nv, nv) joint-space inertia."""
        self._check_fitted()
        return self._mass_matrix(q)

    def chain_inertia(self, q: np.ndarray) -> dict:
        """Per-chain composite inertia (mass, first moment, rotational inertia) for structured models."""
        raise NotImplementedError(f"{type(self).__name__} has no per-chain inertial structure")

    @abstractmethod
    def _fit(self, data) -> None: ...

    @abstractmethod
    def _decompose(self, q, v, a) -> TorqueDecomposition: ...

    @abstractmethod
    def _mass_matrix(self, q) -> np.ndarray: ...
