"""Deep Lagrangian Networks (DeLaN, Lutter et al. 2019; second seed eq. 7-10) for fixed-base robots.

``H(q) = L(q) L(q)ᵀ + ε·1`` with ``L`` lower triangular, a softplus diagonal and a linear strict lower
part; a potential ``V(q)``; both are heads of one shared network (the seed's Fig. 1). The inverse dynamics

    τ = H q̈ + Ḣ q̇ − ½ ∂(q̇ᵀ H q̇)/∂q + ∂V/∂q (+ f_c tanh(q̇/v_s) + f_v q̇)

with ``Ḣq̇`` by one forward-mode JVP and the gradients by reverse passes (see ``lagrangian``). The loss is
the torque residual (normalised per joint by the training torques' standard deviation) plus, with weight
``energy_loss``, the energy residual of eq. 10: ``Ê = q̇ᵀ H q̈ + ½ q̇ᵀ Ḣ q̇ + q̇ᵀ ∂V/∂q`` against
``Ė = q̇ᵀ(τ − friction)`` (the friction extension of the seed's section 6.2).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError, DatasetError
from .base import InverseDynamicsModel, TorqueDecomposition, as_batch
from .lagrangian import (
    MLP,
    JointFriction,
    TorchInverseDynamicsModel,
    _row_scale,
    lagrangian_terms,
    n_tril,
    seeded_generator,
    tril_from_vector,
)

__all__ = ["DeLaNNetwork", "DeLaN"]


class DeLaNNetwork(nn.Module):
    """The torch module of DeLaN: one trunk, three heads (``l_D``, ``l_O``, ``V``).

    Parameters
    ----------
    n_dof : int
        Number of joints (``q``, ``q̇``, ``τ`` all (B, n_dof)).
    width, depth : int
        Hidden layer width and number of hidden layers.
    activation : str
        One of ``lagrangian.ACTIVATIONS``.
    diag_eps : float
        ``ε`` of ``H = LLᵀ + ε·1`` (kg·m²), the lower bound on H's eigenvalues.
    friction : bool
        Learn Coulomb + viscous friction per joint.
    energy_loss : float
        Weight of the energy residual (0: torque loss only).
    seed : int
        Initialisation seed (same seed → same weights).
    """

    def __init__(self, n_dof: int, *, width: int = 64, depth: int = 2, activation: str = "softplus",
                 diag_eps: float = 1e-3, friction: bool = False, energy_loss: float = 0.0, seed: int = 0):
        super().__init__()
        if not (isinstance(n_dof, int) and n_dof >= 1):
            raise ConfigError(f"n_dof must be a positive integer, got {n_dof!r}")
        if not diag_eps >= 0 or not energy_loss >= 0:
            raise ConfigError(f"diag_eps and energy_loss must be >= 0, got {diag_eps!r}, {energy_loss!r}")
        self.n_dof = n_dof
        self.diag_eps = float(diag_eps)
        self.energy_loss = float(energy_loss)
        gen = seeded_generator(seed)
        self.net = MLP(n_dof, n_tril(n_dof) + 1, width=width, depth=depth, activation=activation, generator=gen)
        self.friction = JointFriction(n_dof) if friction else None
        self.register_buffer("tau_scale", torch.ones(n_dof, dtype=torch.float64))

    def mass_and_potential(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(H (B, n, n), V (B,))`` at joint positions ``q`` (B, n)."""
        out = self.net(q)
        L = tril_from_vector(out[..., :-1], self.n_dof, diag=nn.functional.softplus)
        H = L @ L.transpose(-1, -2) + self.diag_eps * torch.eye(self.n_dof, dtype=q.dtype)
        return H, out[..., -1]

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        return self.mass_and_potential(q)[0]

    def _products(self, q: torch.Tensor, v: torch.Tensor, a: torch.Tensor):
        """``(H v, H a, V)`` without forming ``H``: ``H x = L(Lᵀx) + εx``."""
        out = self.net(q)
        L = tril_from_vector(out[..., :-1], self.n_dof, diag=nn.functional.softplus)
        Lt = L.transpose(-1, -2)

        def prod(x):
            return torch.einsum("bij,bj->bi", L, torch.einsum("bij,bj->bi", Lt, x)) + self.diag_eps * x

        return prod(v), prod(a), out[..., -1]

    def terms(self, q, v, a, *, create_graph: bool = False, separate: bool = True) -> dict[str, torch.Tensor]:
        """Inertial, Coriolis, gravity and friction torques (B, n) and the energy rate ``Ê`` (B,).

        ``separate=False`` (training) merges ``∂V/∂q`` into ``coriolis`` (one reverse pass instead of two).
        """
        t = lagrangian_terms(lambda x: (self._products(x, v, a), {}), q, v, a, n_base=0,
                             create_graph=create_graph, separate=separate)
        friction = self.friction(v) if self.friction is not None else torch.zeros_like(v)
        return {"inertial": t.inertial, "coriolis": t.coriolis, "gravity": t.gravity, "friction": friction,
                "energy_rate": (v * (t.inertial + t.coriolis + t.gravity)).sum(-1)}

    def loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        q, v, a, tau = batch["q"], batch["v"], batch["a"], batch["tau"]
        t = self.terms(q, v, a, create_graph=torch.is_grad_enabled(), separate=False)
        pred = t["inertial"] + t["coriolis"] + t["gravity"] + t["friction"]
        scale = self.tau_scale.to(q.dtype)
        torque = (((pred - tau) / scale) ** 2).mean()
        logs = {"torque": float(torque.detach())}
        loss = torque
        if self.energy_loss > 0:
            power = (v * (tau - t["friction"])).sum(-1)
            p_scale = (scale * v.abs()).sum(-1).mean().clamp_min(1e-12)
            energy = (((t["energy_rate"] - power) / p_scale) ** 2).mean()
            loss = loss + self.energy_loss * energy
            logs["energy"] = float(energy.detach())
        return loss, logs

    @staticmethod
    def loss_fn(module: "DeLaNNetwork", batch: dict):
        """``loss_fn(module, batch)`` for :func:`hybrid_felan.models.training.train`."""
        return module.loss(batch)


class DeLaN(TorchInverseDynamicsModel, InverseDynamicsModel):
    """DeLaN inverse-dynamics model of a fixed-base robot (the contract of ``base``).

    Parameters
    ----------
    robot : RobotModel, optional
        A fixed-base robot with one position coordinate per joint. Without it, give ``n_dof`` (data sets
        are then checked only for shapes).
    n_dof : int, optional
        Number of joints when no robot is given.
    width, depth, activation, diag_eps, friction, energy_loss, seed
        See :class:`DeLaNNetwork`.
    training : TrainingConfig, optional
        Settings of ``fit`` (default ``TrainingConfig()``).
    """

    family = "delan"

    def __init__(self, robot=None, *, n_dof: int | None = None, width: int = 64, depth: int = 2,
                 activation: str = "softplus", diag_eps: float = 1e-3, friction: bool = False,
                 energy_loss: float = 0.0, seed: int = 0, training=None):
        if robot is not None:
            if robot.floating_base or robot.nq != robot.nv:
                raise ConfigError(f"DeLaN needs a fixed-base robot with nq == nv; {robot.name} has "
                                  f"floating_base={robot.floating_base}, nq={robot.nq}, nv={robot.nv} (use FeLaN)")
            if n_dof is not None and n_dof != robot.nv:
                raise ConfigError(f"n_dof={n_dof} contradicts robot {robot.name} (nv={robot.nv})")
            n_dof = robot.nv
        if n_dof is None:
            raise ConfigError("DeLaN needs a robot or n_dof")
        self.robot = robot
        self.n_dof = int(n_dof)
        self.width, self.depth, self.activation = width, depth, activation
        self.diag_eps, self.friction, self.energy_loss, self.seed = diag_eps, friction, energy_loss, seed
        self.training = training
        self.module_ = self._build_module()

    def _settings(self) -> dict:
        return {"robot": None if self.robot is None else self.robot.name, "n_dof": self.n_dof,
                "width": self.width, "depth": self.depth, "activation": self.activation,
                "diag_eps": self.diag_eps, "friction": self.friction, "energy_loss": self.energy_loss,
                "seed": self.seed}

    def _build_module(self) -> DeLaNNetwork:
        return DeLaNNetwork(self.n_dof, width=self.width, depth=self.depth, activation=self.activation,
                            diag_eps=self.diag_eps, friction=self.friction, energy_loss=self.energy_loss,
                            seed=self.seed)

    def tensors(self, data) -> dict:
        """Training tensors ``q, v, a, tau`` (float64) and ``trajectory`` of a TrajectoryDataset."""
        if self.robot is not None:
            data.check_robot(self.robot)
        if data.nq != self.n_dof or data.nv != self.n_dof:
            raise DatasetError(f"data have nq={data.nq}, nv={data.nv}; this DeLaN has n_dof={self.n_dof}")
        out = {k: torch.as_tensor(np.asarray(getattr(data, k)), dtype=torch.float64) for k in ("q", "v", "a", "tau")}
        out["trajectory"] = torch.as_tensor(np.asarray(data.trajectory), dtype=torch.int64)
        return out

    def _fit(self, data, val_data=None) -> None:
        train_data = self.tensors(data)
        val = None if val_data is None else self.tensors(val_data)
        self.module_ = self._build_module()
        self.module_.tau_scale.copy_(_row_scale(train_data["tau"]))
        self._train_module(train_data, val)

    def fit(self, data, val_data=None) -> "DeLaN":
        """Train on a TrajectoryDataset (optionally with a validation set); return self."""
        self._fit(data, val_data)
        self.fitted_ = True
        return self

    def _eval_batch(self, q, v, a):
        t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
        out = self.module_.terms(t(q), t(v), t(a), create_graph=False)
        return {k: out[k] for k in ("inertial", "coriolis", "gravity", "friction")}

    def _decompose(self, q, v, a) -> TorqueDecomposition:
        n = self.n_dof
        q, v, a = as_batch(q, n, "q"), as_batch(v, n, "v"), as_batch(a, n, "a")
        out = self._evaluate(q, v, a)
        return TorqueDecomposition(out["inertial"], out["coriolis"], out["gravity"], out["friction"])

    def _mass_matrix(self, q) -> np.ndarray:
        q = as_batch(q, self.n_dof, "q")
        with torch.no_grad():
            return self.module_.mass_matrix(torch.as_tensor(q, dtype=torch.float64)).detach().numpy()
