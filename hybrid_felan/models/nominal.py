"""The nominal rigid-body model: Pinocchio's CRBA / RNEA terms of a RobotModel (the CAD prior)."""

from __future__ import annotations

import numpy as np

from ..robots import RobotModel
from ..robots.true_robot import friction_torque
from .base import InverseDynamicsModel, TorqueDecomposition, as_batch

__all__ = ["NominalModel"]


class NominalModel(InverseDynamicsModel):
    """Rigid-body inverse dynamics of a Pinocchio model, optionally with known joint friction.

    Parameters
    ----------
    robot : RobotModel
    coulomb, viscous : (n_actuated,) array or None
        Joint friction (see ``hybrid_felan.robots.friction_torque``); None means none.
    """

    family = "nominal"

    def __init__(self, robot: RobotModel, *, coulomb: np.ndarray | None = None, viscous: np.ndarray | None = None):
        self.robot = robot
        n = robot.n_actuated
        self.coulomb = np.zeros(n) if coulomb is None else np.broadcast_to(np.asarray(coulomb, float), (n,)).copy()
        self.viscous = np.zeros(n) if viscous is None else np.broadcast_to(np.asarray(viscous, float), (n,)).copy()
        self.fitted_ = True  # nothing to learn: the CAD model is the prior

    def _fit(self, data) -> None:
        data.check_robot(self.robot)

    def _decompose(self, q, v, a) -> TorqueDecomposition:
        r = self.robot
        q, v, a = as_batch(q, r.nq, "q"), as_batch(v, r.nv, "v"), as_batch(a, r.nv, "a")
        gravity = r.gravity(q)
        coriolis = r.nonlinear_effects(q, v) - gravity
        inertial = r.rnea(q, v, a) - coriolis - gravity
        friction = np.zeros_like(inertial)
        friction[:, r.actuated_v_slice] = friction_torque(v[:, r.actuated_v_slice], self.coulomb, self.viscous)
        return TorqueDecomposition(inertial, coriolis, gravity, friction)

    def _mass_matrix(self, q) -> np.ndarray:
        return self.robot.mass_matrix(as_batch(q, self.robot.nq, "q"))

    def chain_inertia(self, q: np.ndarray) -> dict:
        return self.robot.chain_inertia(as_batch(q, self.robot.nq, "q"))
