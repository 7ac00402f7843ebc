"""The second seed's feed-forward DNN baseline: ``[q, q̇, q̈] -> τ`` (all joints), 2 × 512 sigmoid, torque MSE.

A black box: the torque decomposition is the zeroed-input one of the seed's sec. 5
(``hybrid_felan.models.export.gp.zeroed_input_decomposition``), friction zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..config import Config, is_integer
from ..errors import ConfigError, DatasetError
from .base import InverseDynamicsModel, TorqueDecomposition
from .export.gp import zeroed_input_decomposition, zeroed_input_mass_matrix
from .lagrangian import ACTIVATIONS, MLP, SettingsDofs, TorchInverseDynamicsModel, row_scale, seeded_generator

__all__ = ["DNNSettings", "DNNNetwork", "DNN", "DNN_ACTIVATIONS"]

#: activations of the DNN (the seed's is ``"sigmoid"``)
DNN_ACTIVATIONS = tuple(ACTIVATIONS)


@dataclass(frozen=True)
class DNNSettings(Config):
    """Settings of :class:`DNN`.

    Attributes
    ----------
    width, depth : int
        Hidden layer width (>= 1) and number of hidden layers (>= 0); the seed's 512 and 2.
    activation : str
        One of :data:`DNN_ACTIVATIONS` (the seed's ``"sigmoid"``).
    seed : int
        Initialisation seed (same seed → same weights).
    n_dof : int or None
        Number of joints when the model has no robot (a black box on data without a URDF, e.g. SARCOS); with a
        robot: None, or its ``nv``.
    """

    width: int = 512
    depth: int = 2
    activation: str = "sigmoid"
    seed: int = 0
    n_dof: int | None = None

    def __post_init__(self):
        self.require(is_integer(self.width) and self.width >= 1, "width", "an integer >= 1")
        self.require(is_integer(self.depth) and self.depth >= 0, "depth", "an integer >= 0")
        self.require(self.activation in DNN_ACTIVATIONS, "activation", f"one of {', '.join(DNN_ACTIVATIONS)}")
        self.require(is_integer(self.seed), "seed", "an integer")
        self.require(self.n_dof is None or (is_integer(self.n_dof) and self.n_dof >= 1), "n_dof",
                     "None or an integer >= 1")


class DNNNetwork(nn.Module):
    """The torch module: an :class:`~hybrid_felan.models.lagrangian.MLP` on the standardised ``[q, q̇, q̈]``
    (3n inputs) giving the torques (n) in units of their training standard deviation.

    Parameters
    ----------
    n_dof : int
    settings : DNNSettings
    """

    def __init__(self, n_dof: int, settings: DNNSettings):
        super().__init__()
        self.n_dof = int(n_dof)
        self.net = MLP(3 * self.n_dof, self.n_dof, width=settings.width, depth=settings.depth,
                       activation=settings.activation, generator=seeded_generator(settings.seed))
        for name in ("x_mean", "x_scale"):
            self.register_buffer(name, torch.zeros(3 * self.n_dof, dtype=torch.float64) + (name == "x_scale"))
        self.register_buffer("tau_scale", torch.ones(self.n_dof, dtype=torch.float64))

    def forward(self, q, v, a) -> torch.Tensor:
        """Torques (B, n) N·m at states (B, n) each."""
        x = (torch.cat([q, v, a], -1) - self.x_mean) / self.x_scale
        return self.net(x) * self.tau_scale

    def loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """Torque MSE in units of the training torques' standard deviation."""
        pred = self.forward(batch["q"], batch["v"], batch["a"])
        loss = (((pred - batch["tau"]) / self.tau_scale) ** 2).mean()
        return loss, {"torque": float(loss.detach())}


class DNN(SettingsDofs, TorchInverseDynamicsModel, InverseDynamicsModel):
    """The seed's DNN baseline of a fixed-base robot (the contract of ``base``), trained by
    :func:`hybrid_felan.models.training.train` on the torque MSE.

    Parameters
    ----------
    robot : RobotModel or None
        A fixed-base robot (``nq == nv``); None with ``settings.n_dof`` set (the data's ``tau`` is the target).
    settings : DNNSettings, optional
    training : TrainingConfig, optional
    warm_start : bool

    Learned state: ``module_`` (a :class:`DNNNetwork`), ``history_``.
    """

    family = "dnn"
    Settings = DNNSettings

    def __init__(self, robot, settings: DNNSettings | None = None, *, training=None, warm_start: bool = False):
        super().__init__(robot, settings, training=training, warm_start=warm_start)
        n_dof = self.settings.n_dof
        if robot is None:
            if n_dof is None:
                raise ConfigError("the DNN baseline needs a robot or DNNSettings.n_dof")
        elif robot.floating_base or robot.nq != robot.nv:
            raise ConfigError(f"the DNN baseline needs a fixed-base robot with nq == nv, got {robot.name}")
        elif n_dof is not None and n_dof != robot.nv:
            raise ConfigError(f"DNNSettings.n_dof={n_dof} contradicts robot {robot.name} (nv={robot.nv})")

    def _build_module(self) -> DNNNetwork:
        return DNNNetwork(self.n_dof, self.settings)

    def tensors(self, data) -> dict:
        """Training tensors ``q, v, a, tau`` (float64, ``tau`` the generalised force) and ``trajectory``."""
        from ..data.target import generalized_force_target

        if not hasattr(data, "q"):
            raise DatasetError("the DNN fits one robot's TrajectoryDataset")
        if data.nq != self.n_dof or data.nv != self.n_dof:
            raise DatasetError(f"data have nq={data.nq}, nv={data.nv}; this DNN has n_dof={self.n_dof}")
        out = {k: torch.as_tensor(np.asarray(getattr(data, k)), dtype=torch.float64) for k in ("q", "v", "a")}
        tau = data.tau if self.robot is None else generalized_force_target(data, self.robot).values
        out["tau"] = torch.as_tensor(np.asarray(tau), dtype=torch.float64)
        out["trajectory"] = torch.as_tensor(np.asarray(data.trajectory), dtype=torch.int64)
        return out

    def _fit(self, data, val_data) -> None:
        train_data = self.tensors(data)
        val = None if val_data is None else self.tensors(val_data)
        module = self._module_for_fit()
        if self._starts_from_scratch():
            x = torch.cat([train_data[k] for k in ("q", "v", "a")], -1)
            module.x_mean.copy_(x.mean(0))
            module.x_scale.copy_(row_scale(x))
            module.tau_scale.copy_(row_scale(train_data["tau"]))
        self.module_ = module
        self._train_module(train_data, val)

    def _eval_batch(self, q, v, a, robot=None):
        t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
        with torch.no_grad():
            return {"tau": self.module_(t(q), t(v), t(a))}

    def _f(self, q, v, a) -> np.ndarray:
        return self._evaluate(q, v, a)["tau"]

    def _decompose(self, q, v, a, robot=None) -> TorqueDecomposition:
        return zeroed_input_decomposition(self._f, q, v, a)

    def _mass_matrix(self, q, robot=None) -> np.ndarray:
        return zeroed_input_mass_matrix(self._f, q)

    def _friction(self, v, robot=None) -> np.ndarray:
        return np.zeros_like(v)

    def _chain_inertia(self, q, robot=None) -> dict:
        """Empty: the DNN learns torques, no body or chain inertia to report."""
        return {}
