"""The ``Dynamics`` protocol: what the comparison report, the metrics and the estimators ask of a model.

Met by :class:`hybrid_felan.robots.RobotModel` (the CAD prior), every fitted model of
``hybrid_felan.models``, a calibration result applied to its robot, and every exported NumPy evaluator.
Each method takes one sample (``q`` (nq,), ``v`` (nv,)) or a batch (``(N, nq)``, ``(N, nv)``) and returns
the matching shape. Generalised forces are in Pinocchio's convention: the base rows of a floating base are
the base wrench in the base frame (N, N·m), the joint rows joint torques (N·m).

The equation of motion it describes is ``H(q) ν̇ + nle(q, ν) + friction(ν) = Sᵀτ + Σ_c J_cᵀ f_c``; the
right-hand side of a data set is :func:`hybrid_felan.data.generalized_force_target`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Dynamics", "DYNAMICS_METHODS", "is_dynamics"]

DYNAMICS_METHODS = ("mass_matrix", "nonlinear_effects", "gravity", "friction", "inverse_dynamics", "chain_inertia")


@runtime_checkable
class Dynamics(Protocol):
    """Batched rigid-body-like dynamics of one robot.

    Attributes
    ----------
    nq, nv : int
        Sizes of the configuration and of the generalised velocity.
    """

    nq: int
    nv: int

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """``H(q)``, (nv, nv) or (N, nv, nv), symmetric positive definite."""
        ...

    def nonlinear_effects(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``C(q, ν)ν + g(q)``, (nv,) or (N, nv); friction excluded."""
        ...

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """``g(q)`` (every configuration-only generalised force), (nv,) or (N, nv)."""
        ...

    def friction(self, v: np.ndarray) -> np.ndarray:
        """Joint friction as a generalised force (zero on the base rows), (nv,) or (N, nv)."""
        ...

    def inverse_dynamics(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``H a + nle + friction``, (nv,) or (N, nv): the prediction of ``Sᵀτ + Σ J_cᵀ f_c``."""
        ...

    def chain_inertia(self, q: np.ndarray) -> dict:
        """Composite inertia per chain name (``"base"`` first on a floating base; ``"total"`` for models with
        no chain structure), ``hybrid_felan.robots.ChainInertia`` values in the base frame."""
        ...


def is_dynamics(obj) -> bool:
    """True when ``obj`` has every method and attribute of :class:`Dynamics`."""
    return isinstance(obj, Dynamics)
