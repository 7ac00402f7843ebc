"""The nominal rigid-body model: Pinocchio's CRBA / RNEA terms of a RobotModel (the CAD or identified prior)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..conventions import COULOMB_VELOCITY_SCALE, friction_torque
from ..errors import ConfigError, DatasetError
from .base import InverseDynamicsModel, TorqueDecomposition

__all__ = ["NominalSettings", "NominalModel"]


def _friction_tuple(x, name: str) -> tuple[float, ...] | None:
    if x is None:
        return None
    arr = np.atleast_1d(np.asarray(x, dtype=float))
    if arr.ndim != 1 or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ConfigError(f"NominalSettings.{name} must be a list of finite values >= 0 (one per actuated joint, "
                          f"or one for all), got {x!r}")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class NominalSettings(Config):
    """Settings of :class:`NominalModel`.

    Attributes
    ----------
    coulomb, viscous : tuple of float or None
        Known joint friction, one value per actuated joint or one for all (N·m, N·m·s/rad; see
        ``hybrid_felan.conventions.friction_torque``); None: no friction.
    fit_friction : bool
        ``fit`` identifies both coefficients per joint by non-negative least squares on the torques the
        rigid-body terms leave unexplained (the given values are then ignored).
    """

    coulomb: tuple[float, ...] | None = None
    viscous: tuple[float, ...] | None = None
    fit_friction: bool = False

    def __post_init__(self):
        object.__setattr__(self, "coulomb", _friction_tuple(self.coulomb, "coulomb"))
        object.__setattr__(self, "viscous", _friction_tuple(self.viscous, "viscous"))
        if not isinstance(self.fit_friction, bool):
            raise ConfigError(f"NominalSettings.fit_friction must be true or false, got {self.fit_friction!r}")


class NominalModel(InverseDynamicsModel):
    """Rigid-body inverse dynamics of a Pinocchio model (its inertial parameters are the model), plus friction.

    ``fit`` checks the data against the robot and, with ``fit_friction``, identifies the joint friction;
    otherwise nothing is learned (the prior needs no data, but the contract asks for ``fit`` all the same).
    Learned state: ``coulomb_``, ``viscous_`` ((n_actuated,) each).
    """

    family = "nominal"
    Settings = NominalSettings
    trains = False

    def __init__(self, robot, settings: NominalSettings | None = None, *, training=None, warm_start: bool = False):
        super().__init__(robot, settings, training=training, warm_start=warm_start)
        if training is not None:
            raise ConfigError("the nominal model does not train: pass training=None")
        n = robot.n_actuated
        for name in ("coulomb", "viscous"):
            value = getattr(self.settings, name)
            if value is not None and len(value) not in (1, n):
                raise ConfigError(f"NominalSettings.{name} has {len(value)} values; robot {robot.name} has {n} "
                                  "actuated joints")

    def _given_friction(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.robot.n_actuated
        return tuple(np.zeros(n) if x is None else np.broadcast_to(np.asarray(x), (n,)).copy()
                     for x in (self.settings.coulomb, self.settings.viscous))

    def _fit(self, data, val_data) -> None:
        if not self.settings.fit_friction:
            self.coulomb_, self.viscous_ = self._given_friction()
            return
        from scipy.optimize import nnls

        from ..data import generalized_force_target

        r = self.robot
        if not hasattr(data, "q"):
            raise DatasetError("the nominal model fits one robot's TrajectoryDataset")
        residual = generalized_force_target(data, r).values - r.rnea(data.q, data.v, data.a)
        vj = np.asarray(data.v)[:, r.actuated_v_slice]
        res = residual[:, r.actuated_v_slice]
        coulomb, viscous = np.zeros(r.n_actuated), np.zeros(r.n_actuated)
        for j in range(r.n_actuated):
            A = np.stack([np.tanh(vj[:, j] / COULOMB_VELOCITY_SCALE), vj[:, j]], -1)
            (coulomb[j], viscous[j]), _ = nnls(A, res[:, j])
        self.coulomb_, self.viscous_ = coulomb, viscous

    def _friction(self, v, robot=None) -> np.ndarray:
        r = self.robot
        out = np.zeros_like(v)
        out[:, r.actuated_v_slice] = friction_torque(v[:, r.actuated_v_slice], self.coulomb_, self.viscous_)
        return out

    def _decompose(self, q, v, a, robot=None) -> TorqueDecomposition:
        r = self.robot
        gravity = r.gravity(q)
        coriolis = r.nonlinear_effects(q, v) - gravity
        inertial = r.rnea(q, v, a) - coriolis - gravity
        return TorqueDecomposition(inertial, coriolis, gravity, self._friction(v))

    def _mass_matrix(self, q, robot=None) -> np.ndarray:
        return self.robot.mass_matrix(q)

    def _chain_inertia(self, q, robot=None) -> dict:
        return self.robot.chain_inertia(q)

    # -- persistence: the robot (with its parameters) is in model.json; the friction too ------------------
    def _json_state(self) -> dict:
        return {"coulomb": self.coulomb_.tolist(), "viscous": self.viscous_.tolist()}

    def _read_state(self, folder, meta: dict) -> None:
        state = meta["state"]
        n = self.robot.n_actuated
        try:
            self.coulomb_, self.viscous_ = (np.asarray(state[k], dtype=float).reshape(n) for k in ("coulomb", "viscous"))
        except (KeyError, ValueError, TypeError) as err:
            raise ConfigError(f"saved nominal model of {self.robot.name}: state needs 'coulomb' and 'viscous' with "
                              f"{n} values each ({err})") from err
