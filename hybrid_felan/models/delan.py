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

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..config import Config, is_integer
from ..errors import ConfigError, DatasetError
from .base import InverseDynamicsModel, TorqueDecomposition
from .lagrangian import (
    ACTIVATIONS,
    MLP,
    JointFriction,
    TorchInverseDynamicsModel,
    lagrangian_terms,
    n_tril,
    row_scale,
    seeded_generator,
    tril_from_vector,
)

__all__ = ["DeLaNSettings", "DeLaNNetwork", "DeLaN"]


@dataclass(frozen=True)
class DeLaNSettings(Config):
    """Settings of :class:`DeLaN` and its :class:`DeLaNNetwork`.

    Attributes
    ----------
    n_dof : int or None
        Number of joints when the model has no robot (with a robot: None, or its ``nv``).
    width, depth : int
        Hidden layer width (>= 1) and number of hidden layers (>= 0).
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

    n_dof: int | None = None
    width: int = 64
    depth: int = 2
    activation: str = "softplus"
    diag_eps: float = 1e-3
    friction: bool = False
    energy_loss: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if self.n_dof is not None and not (is_integer(self.n_dof) and self.n_dof >= 1):
            raise ConfigError(f"DeLaNSettings.n_dof must be None or a positive integer, got {self.n_dof!r}")
        if not (is_integer(self.width) and self.width >= 1 and is_integer(self.depth) and self.depth >= 0):
            raise ConfigError(f"DeLaNSettings: width must be >= 1 and depth >= 0, got width={self.width!r}, "
                              f"depth={self.depth!r}")
        if self.activation not in ACTIVATIONS:
            raise ConfigError(f"DeLaNSettings.activation {self.activation!r} is unknown; valid activations: "
                              f"{', '.join(ACTIVATIONS)}")
        if not (isinstance(self.diag_eps, (int, float)) and self.diag_eps >= 0
                and isinstance(self.energy_loss, (int, float)) and self.energy_loss >= 0):
            raise ConfigError(f"DeLaNSettings: diag_eps and energy_loss must be numbers >= 0, got "
                              f"{self.diag_eps!r}, {self.energy_loss!r}")
        if not isinstance(self.friction, bool) or not is_integer(self.seed):
            raise ConfigError(f"DeLaNSettings: friction must be a bool and seed an integer, got "
                              f"{self.friction!r}, {self.seed!r}")


class DeLaNNetwork(nn.Module):
    """The torch module of DeLaN: one trunk, three heads (``l_D``, ``l_O``, ``V``).

    Parameters
    ----------
    n_dof : int
        Number of joints (``q``, ``q̇``, ``τ`` all (B, n_dof)).
    settings : DeLaNSettings, optional
        Network settings (default ``DeLaNSettings()``; its ``n_dof`` is ignored).
    """

    def __init__(self, n_dof: int, settings: DeLaNSettings | None = None):
        super().__init__()
        s = DeLaNSettings() if settings is None else settings
        if not isinstance(s, DeLaNSettings):
            raise ConfigError(f"DeLaNNetwork takes DeLaNSettings, got {type(s).__name__}")
        if not (is_integer(n_dof) and n_dof >= 1):
            raise ConfigError(f"n_dof must be a positive integer, got {n_dof!r}")
        self.n_dof = int(n_dof)
        self.diag_eps = float(s.diag_eps)
        self.energy_loss = float(s.energy_loss)
        gen = seeded_generator(s.seed)
        self.net = MLP(self.n_dof, n_tril(self.n_dof) + 1, width=s.width, depth=s.depth, activation=s.activation,
                       generator=gen)
        self.friction = JointFriction(self.n_dof) if s.friction else None
        self.register_buffer("tau_scale", torch.ones(self.n_dof, dtype=torch.float64))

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


class DeLaN(TorchInverseDynamicsModel, InverseDynamicsModel):
    """DeLaN inverse-dynamics model of a fixed-base robot (the contract of ``base``).

    Parameters
    ----------
    robot : RobotModel or None
        A fixed-base robot with one position coordinate per joint; None with ``settings.n_dof`` set (data
        sets are then checked only for shapes).
    settings : DeLaNSettings, optional
    training : TrainingConfig, optional
        Settings of ``fit`` (default ``TrainingConfig()``).
    warm_start : bool
        ``fit`` continues from the fitted weights instead of a fresh initialisation.

    Learned state: ``module_`` (a :class:`DeLaNNetwork`), ``history_``.
    """

    family = "delan"
    Settings = DeLaNSettings

    def __init__(self, robot=None, settings: DeLaNSettings | None = None, *, training=None,
                 warm_start: bool = False):
        super().__init__(robot, settings, training=training, warm_start=warm_start)
        n_dof = self.settings.n_dof
        if robot is not None:
            if robot.floating_base or robot.nq != robot.nv:
                raise ConfigError(f"DeLaN needs a fixed-base robot with nq == nv; {robot.name} has "
                                  f"floating_base={robot.floating_base}, nq={robot.nq}, nv={robot.nv} (use FeLaN)")
            if n_dof is not None and n_dof != robot.nv:
                raise ConfigError(f"DeLaNSettings.n_dof={n_dof} contradicts robot {robot.name} (nv={robot.nv})")
        elif n_dof is None:
            raise ConfigError("DeLaN needs a robot or DeLaNSettings.n_dof")

    @property
    def n_dof(self) -> int:
        return self.robot.nv if self.robot is not None else int(self.settings.n_dof)

    def _sizes(self) -> tuple[int, int]:
        return self.n_dof, self.n_dof

    def _build_module(self) -> DeLaNNetwork:
        return DeLaNNetwork(self.n_dof, self.settings)

    def tensors(self, data) -> dict:
        """Training tensors ``q, v, a, tau`` (float64) and ``trajectory`` of a TrajectoryDataset."""
        if data.nq != self.n_dof or data.nv != self.n_dof:
            raise DatasetError(f"data have nq={data.nq}, nv={data.nv}; this DeLaN has n_dof={self.n_dof}")
        out = {k: torch.as_tensor(np.asarray(getattr(data, k)), dtype=torch.float64) for k in ("q", "v", "a", "tau")}
        out["trajectory"] = torch.as_tensor(np.asarray(data.trajectory), dtype=torch.int64)
        return out

    def _fit(self, data, val_data) -> None:
        train_data = self.tensors(data)
        val = None if val_data is None else self.tensors(val_data)
        module = self._module_for_fit()
        module.tau_scale.copy_(row_scale(train_data["tau"]))
        self.module_ = module
        self._train_module(train_data, val)

    def _eval_batch(self, q, v, a, robot=None):
        t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
        out = self.module_.terms(t(q), t(v), t(a), create_graph=False)
        return {k: out[k] for k in ("inertial", "coriolis", "gravity", "friction")}

    def _decompose(self, q, v, a, robot=None) -> TorqueDecomposition:
        out = self._evaluate(q, v, a)
        return TorqueDecomposition(out["inertial"], out["coriolis"], out["gravity"], out["friction"])

    def _mass_matrix(self, q, robot=None) -> np.ndarray:
        with torch.no_grad():
            return self.module_.mass_matrix(torch.as_tensor(q, dtype=torch.float64)).numpy()

    def _friction(self, v, robot=None) -> np.ndarray:
        f = self.module_.friction
        if f is None:
            return np.zeros_like(v)
        with torch.no_grad():
            return f(torch.as_tensor(v, dtype=torch.float64)).numpy()

    def _chain_inertia(self, q, robot=None) -> dict:
        """Empty: DeLaN learns ``H(q)`` and a potential, no body or chain inertia to report."""
        return {}

    def export(self, robot: str | None = None):
        """The torch-free :class:`~hybrid_felan.models.export.DeLaNEvaluator` of the fitted network."""
        self._check_fitted()
        from .export import export_delan

        return export_delan(self.module_)
