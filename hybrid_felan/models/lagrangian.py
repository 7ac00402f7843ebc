"""Shared torch pieces of the Lagrangian models (DeLaN, FeLaN, modular FeLaN, the hybrid residual).

The equation of motion of a Lagrangian ``K − P`` with ``K = ½ νᵀ H(q) ν``:

* fixed base (``ν = q̇``): ``τ = H q̈ + Ḣ q̇ − ½ ∂(q̇ᵀ H q̇)/∂q + ∂P/∂q``;
* floating base (``ν = [v_B, ω_B, q̇]``, base twist in the base frame, Pinocchio's convention): the joint
  rows are as above; the base rows follow the Euler-Poincaré equations
  ``d/dt(p_B) + V_B ×* p_B = f_B`` with ``p_B = (H ν)[:6]`` the spatial momentum in the base frame, so
  the base rows gain ``[ω × f, ω × n + v × f]`` (``p_B = [f, n]``) and ``H`` depends on the joints only.

``Ḣν`` is one forward-mode JVP (``torch.func.jvp`` of ``q ↦ H(q)`` along ``q̇``), ``∂(νᵀHν)/∂q`` and
``∂P/∂q`` are one reverse pass of a scalar each: the ``(N, n, n, n)`` tensor ``∂H/∂q`` is never built.
All of this was checked against Pinocchio (see ``tests/test_models_lagrangian.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import nn
from torch.func import jvp

from ..errors import ConfigError, unknown_name_error
from ..conventions import COULOMB_VELOCITY_SCALE, inv_softplus

__all__ = [
    "module_loss",
    "perturb_parameters",
    "ACTIVATIONS",
    "MLP",
    "stacked_forward",
    "seeded_generator",
    "tril_from_vector",
    "n_tril",
    "skew",
    "spatial_inertia",
    "base_bias_force",
    "LagrangianTerms",
    "lagrangian_terms",
    "matrix_products",
    "JointFriction",
    "friction_torch",
    "gravity_in_base",
    "row_scale",
    "TorchInverseDynamicsModel",
    "SettingsDofs",
]

ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {
    "softplus": nn.Softplus,
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
    "elu": nn.ELU,
    "silu": nn.SiLU,
    "sigmoid": nn.Sigmoid,
}


def seeded_generator(seed: int) -> torch.Generator:
    """A CPU generator for weight initialisation: the same seed gives the same weights."""
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
        raise ConfigError(f"seed must be an integer, got {seed!r}")
    g = torch.Generator()
    g.manual_seed(int(seed))
    return g


class MLP(nn.Module):
    """Fully connected network ``in_dim -> depth × width -> out_dim`` (linear output layer).

    Initialised from ``generator`` (Xavier-uniform weights, zero biases); the output layer is scaled by
    ``out_scale`` (small for residual networks).
    """

    def __init__(self, in_dim: int, out_dim: int, *, width: int, depth: int, activation: str,
                 generator: torch.Generator, out_scale: float = 1.0):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise unknown_name_error("activation", activation, ACTIVATIONS, ConfigError)
        if not (isinstance(width, int) and width >= 1 and isinstance(depth, int) and depth >= 0):
            raise ConfigError(f"width must be >= 1 and depth >= 0, got width={width!r}, depth={depth!r}")
        dims = [in_dim] + [width] * depth + [out_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b, dtype=torch.float64) for a, b in zip(dims[:-1], dims[1:]))
        self.act = ACTIVATIONS[activation]()
        self.activation = activation
        with torch.no_grad():
            for k, layer in enumerate(self.layers):
                bound = float(np.sqrt(6.0 / (layer.in_features + layer.out_features)))
                layer.weight.copy_(torch.rand(layer.weight.shape, generator=generator, dtype=torch.float64)
                                   * 2 * bound - bound)
                layer.bias.zero_()
                if k == len(self.layers) - 1:
                    layer.weight.mul_(out_scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers[:-1]:
            x = self.act(layer(x))
        return self.layers[-1](x)


def stacked_forward(nets, x: torch.Tensor) -> torch.Tensor:
    """Outputs (G, B, out) of G MLPs of the same shape on inputs x (G, B, in), by batched matrix products.

    Equal to ``torch.stack([net(x[g]) for g, net in enumerate(nets)])`` (one call per layer instead of G).
    """
    if len(nets) == 1:
        return nets[0](x[0])[None]
    n_layers = len(nets[0].layers)
    for k in range(n_layers):
        W = torch.stack([net.layers[k].weight for net in nets]).to(x.dtype)
        b = torch.stack([net.layers[k].bias for net in nets]).to(x.dtype)
        x = torch.baddbmm(b[:, None, :], x, W.transpose(1, 2))
        if k < n_layers - 1:
            x = nets[0].act(x)
    return x


def perturb_parameters(module: nn.Module, *, seed: int, scale: float = 0.3) -> nn.Module:
    """Add ``scale·N(0, 1)`` (seeded) to every parameter of ``module`` in place and return it: a network away
    from its initialisation, for checks that must not sit at a trivial point."""
    gen = seeded_generator(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=gen, dtype=p.dtype))
    return module


def n_tril(n: int) -> int:
    """Number of entries of an n×n lower triangle (diagonal included)."""
    return n * (n + 1) // 2


def tril_from_vector(x: torch.Tensor, n: int, *, diag: Callable | None = None, eps: float = 0.0) -> torch.Tensor:
    """(..., n(n+1)/2) entries -> (..., n, n) lower-triangular matrix.

    The first ``n`` entries are the diagonal (mapped by ``diag`` and shifted by ``eps`` when given), the
    rest fill the strict lower triangle row by row.
    """
    d = x[..., :n]
    if diag is not None:
        d = diag(d) + eps
    out = torch.diag_embed(d)
    if n > 1:
        flat = torch.zeros(x.shape[:-1] + (n * n,), dtype=x.dtype)
        flat = flat.index_copy(-1, _strict_lower_flat_index(n), x[..., n:])
        out = out + flat.reshape(x.shape[:-1] + (n, n))
    return out


_INDEX_CACHE: dict = {}


def _strict_lower_flat_index(n: int) -> torch.Tensor:
    """Flat indices ``row·n + col`` of the strict lower triangle, row by row (``np.tril_indices(n, -1)``)."""
    if n not in _INDEX_CACHE:
        rows, cols = np.tril_indices(n, -1)
        _INDEX_CACHE[n] = torch.as_tensor(rows * n + cols, dtype=torch.int64)
    return _INDEX_CACHE[n]


def skew(x: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrix ``[x]×`` with ``[x]× y = x × y``."""
    z = torch.zeros_like(x[..., 0])
    return torch.stack([
        torch.stack([z, -x[..., 2], x[..., 1]], -1),
        torch.stack([x[..., 2], z, -x[..., 0]], -1),
        torch.stack([-x[..., 1], x[..., 0], z], -1),
    ], -2)


def spatial_inertia(m: torch.Tensor, h: torch.Tensor, inertia: torch.Tensor) -> torch.Tensor:
    """Spatial inertia in Pinocchio's ``[linear; angular]`` order: ``[[m·1, −[h]×], [[h]×, I]]``.

    Parameters
    ----------
    m : (...,) kg; h : (..., 3) kg·m, first moment; inertia : (..., 3, 3) kg·m² about the frame origin.

    Returns
    -------
    (..., 6, 6)
    """
    shape = torch.broadcast_shapes(m.shape, h.shape[:-1], inertia.shape[:-2])
    eye = torch.eye(3, dtype=h.dtype)
    mm = m.expand(shape)[..., None, None] * eye
    s = skew(h).expand(shape + (3, 3))
    top = torch.cat([mm, -s], -1)
    bottom = torch.cat([s, inertia.expand(shape + (3, 3))], -1)
    return torch.cat([top, bottom], -2)


def base_bias_force(v_base: torch.Tensor, p_base: torch.Tensor) -> torch.Tensor:
    """``V ×* p`` of a base twist ``V = [v, ω]`` and spatial momentum ``p = [f, n]`` (both (..., 6)).

    Returns ``[ω × f, ω × n + v × f]``: the term of the floating-base rows of the equation of motion that
    the local-frame (quasi-)velocities add to ``d/dt (Hν)``.
    """
    v, w = v_base[..., :3], v_base[..., 3:6]
    f, n = p_base[..., :3], p_base[..., 3:6]
    return torch.cat([torch.linalg.cross(w, f), torch.linalg.cross(w, n) + torch.linalg.cross(v, f)], -1)


def gravity_in_base(quat_xyzw: torch.Tensor, gravity: np.ndarray) -> torch.Tensor:
    """World gravity expressed in the base frame, ``Rᵀ g`` (..., 3), from base quaternions (..., 4) xyzw."""
    q = quat_xyzw / torch.linalg.norm(quat_xyzw, dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    g = torch.as_tensor(gravity, dtype=q.dtype)
    # rows of R (R maps base to world); Rᵀ g = Σ_i g_i R[i, :]
    r0 = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1)
    r1 = torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1)
    r2 = torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)
    return g[0] * r0 + g[1] * r1 + g[2] * r2


@dataclass
class LagrangianTerms:
    """Terms of the equation of motion of one batch, each (B, nv) unless stated.

    Attributes
    ----------
    inertial : ``H a``
    coriolis : ``Ḣν − ½∂(νᵀHν)/∂q`` (+ ``V ×* p`` on the base rows)
    gravity : ``∂P/∂q`` (joint rows; base rows as the model adds them)
    kinetic_power : (B,) ``νᵀ H a + ½ νᵀ Ḣ ν`` (``dK/dt``), for the energy loss
    Hv : (B, nv) generalised momentum ``H ν``
    aux : what the model's function returned besides ``(Hν, Ha, P)``
    """

    inertial: torch.Tensor
    coriolis: torch.Tensor
    gravity: torch.Tensor
    kinetic_power: torch.Tensor
    Hv: torch.Tensor
    aux: object = None


def lagrangian_terms(
    products: Callable,
    q_joints: torch.Tensor,
    v: torch.Tensor,
    a: torch.Tensor,
    *,
    n_base: int,
    create_graph: bool,
    separate: bool = True,
) -> LagrangianTerms:
    """Equation-of-motion terms of ``K = ½νᵀH(q)ν`` and a potential ``P(q)`` by one JVP and reverse passes.

    Parameters
    ----------
    products : callable ``q_joints (B, n_j) -> ((H ν (B, nv), H a (B, nv), P (B,)), aux)``
        The model's mass-matrix products at the batch's ``ν`` and ``a`` (it never needs to build ``H``);
        ``H`` depends on the joint positions only; ``P`` is the joint-dependent part of the potential
        (its base rows, if any, are added by the caller); ``aux`` is anything the caller wants back
        (returned as ``LagrangianTerms.aux``, without tangents).
    q_joints : (B, n_j) joint positions (one coordinate per joint velocity)
    v, a : (B, nv) generalised velocity / acceleration; the last ``n_j`` entries are the joints'
    n_base : int
        Number of leading base velocity coordinates (6 for a floating base, 0 for a fixed one).
    create_graph : bool
        Keep the graph of the reverse pass (training: the loss is differentiated again).
    separate : bool
        Two reverse passes so that ``coriolis`` and ``gravity`` are separate (decomposition). With False
        (training) one reverse pass of ``Σ(P − K)`` puts ``∂P/∂q − ½∂(νᵀHν)/∂q`` into ``coriolis`` and
        leaves the joint rows of ``gravity`` zero: the sum, the loss and ``kinetic_power`` are unchanged.

    Notes
    -----
    The forward-mode tangent of ``q ↦ H(q)ν`` along ``q̇`` is ``Ḣν``; ``∂(½νᵀHν)/∂q`` is the reverse pass of
    the scalar ``½ Σ ν·(Hν)``; ``∂P/∂q`` that of ``Σ P``.
    """
    nj = q_joints.shape[-1]
    if v.shape[-1] != n_base + nj:
        raise ConfigError(f"velocity has {v.shape[-1]} entries, expected {n_base} base + {nj} joints")
    with torch.enable_grad():
        qj = q_joints.detach().requires_grad_(True)
        (Hv, Ha, P), (Hdot_v, _, _), aux = jvp(products, (qj,), (v[..., n_base:].detach().to(qj.dtype),),
                                               has_aux=True)
        kinetic = 0.5 * (v * Hv).sum()
        if separate:
            dK, = torch.autograd.grad(kinetic, qj, create_graph=create_graph, retain_graph=True)
            if P.requires_grad:
                dP, = torch.autograd.grad(P.sum(), qj, create_graph=create_graph, retain_graph=create_graph)
            else:
                dP = torch.zeros_like(qj)
        else:
            neg, = torch.autograd.grad(P.sum() - kinetic, qj, create_graph=create_graph)
            dK, dP = -neg, torch.zeros_like(qj)
    zeros = torch.zeros(v.shape[:-1] + (n_base,), dtype=v.dtype)
    coriolis = Hdot_v - torch.cat([zeros, dK], -1)
    if n_base:
        coriolis = coriolis + torch.cat([base_bias_force(v[..., :6], Hv[..., :6]),
                                         torch.zeros_like(v[..., 6:])], -1)
    gravity = torch.cat([zeros, dP], -1)
    # q̇·∂(½νᵀHν)/∂q = ½νᵀḢν, so the kinetic power needs no separate ∂K/∂q
    kinetic_power = (v * Ha).sum(-1) + 0.5 * (v * Hdot_v).sum(-1)
    return LagrangianTerms(Ha, coriolis, gravity, kinetic_power, Hv, aux)


def matrix_products(H: torch.Tensor, v: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(H v, H a)`` of a batch of matrices (B, n, n) — for models that do build ``H``."""
    return torch.einsum("bij,bj->bi", H, v), torch.einsum("bij,bj->bi", H, a)


def friction_torch(v: torch.Tensor, coulomb: torch.Tensor, viscous: torch.Tensor) -> torch.Tensor:
    """``f_c·tanh(q̇/v_s) + f_v·q̇``: the torch twin of ``hybrid_felan.conventions.friction_torque``."""
    return coulomb * torch.tanh(v / COULOMB_VELOCITY_SCALE) + viscous * v


class JointFriction(nn.Module):
    """Learned non-negative Coulomb and viscous friction per actuated joint (softplus parameters)."""

    def __init__(self, n: int, *, init_coulomb: float = 0.05, init_viscous: float = 0.05):
        super().__init__()
        self.raw_coulomb = nn.Parameter(torch.full((n,), inv_softplus(init_coulomb), dtype=torch.float64))
        self.raw_viscous = nn.Parameter(torch.full((n,), inv_softplus(init_viscous), dtype=torch.float64))

    @property
    def coulomb(self) -> torch.Tensor:
        return nn.functional.softplus(self.raw_coulomb)

    @property
    def viscous(self) -> torch.Tensor:
        return nn.functional.softplus(self.raw_viscous)

    def forward(self, v_joints: torch.Tensor) -> torch.Tensor:
        return friction_torch(v_joints, self.coulomb, self.viscous)


# ---------------------------------------------------------------------------------------------- model wrapper
def module_loss(module: nn.Module, batch: dict):
    """``(loss, logs)`` of a Lagrangian model's torch module on a batch: the ``loss_fn`` that
    :func:`hybrid_felan.models.training.train` calls."""
    return module.loss(batch)


def row_scale(target: torch.Tensor, floor: float = 1e-6) -> torch.Tensor:
    """(nv,) per-row standard deviation of a training target, floored (rows without signal get 1)."""
    std = target.std(0) if target.shape[0] > 1 else torch.ones(target.shape[-1], dtype=target.dtype)
    return torch.where(std > floor, std, torch.ones_like(std))


class SettingsDofs:
    """Mixin of the fixed-base families whose settings carry ``n_dof`` (DeLaN, DNN): the robot's ``nv``, or the
    settings' ``n_dof`` without a robot."""

    @property
    def n_dof(self) -> int:
        return self.robot.nv if self.robot is not None else int(self.settings.n_dof)

    def _sizes(self) -> tuple[int, int]:
        return self.n_dof, self.n_dof


class TorchInverseDynamicsModel:
    """Mixin of the torch families: training through ``train``, chunked numpy <-> torch evaluation, weights.

    A subclass (also an :class:`~hybrid_felan.models.base.InverseDynamicsModel`) provides
    ``_build_module() -> nn.Module`` (from ``self.settings``) and ``_eval_batch(q, v, a, robot) -> dict of
    tensors``. Its learned state is ``module_`` (the torch module) and ``history_`` (a TrainingHistory).
    """

    _chunk = 4096
    weights_file = "weights.pt"

    # -- training -------------------------------------------------------------------------------------
    def _module_for_fit(self) -> nn.Module:
        """The fitted module (warm start) or a new one from the settings (a fit from scratch)."""
        if not self._starts_from_scratch():
            return self.module_
        return self._build_module()

    def _train_module(self, train_data: dict, val_data: dict | None) -> None:
        from .training import TrainingConfig, train  # lazy: training pulls in the loop machinery

        config = self.training if self.training is not None else TrainingConfig()
        if not isinstance(config, TrainingConfig):
            raise ConfigError(f"training must be a TrainingConfig, got {type(config).__name__}")
        module = self.module_
        self.history_ = train(module, module_loss, train_data, val_data, config)
        module.to(torch.float64)

    def parameter_count(self) -> int:
        """Trainable scalar parameters of the module."""
        return int(sum(p.numel() for p in self.module_.parameters() if p.requires_grad))

    # -- evaluation -----------------------------------------------------------------------------------
    def _evaluate(self, q: np.ndarray, v: np.ndarray, a: np.ndarray, robot: str | None = None
                  ) -> dict[str, np.ndarray]:
        """``_eval_batch`` over chunks of ``_chunk`` samples, as numpy arrays (N, nv)."""
        module = self.module_
        module.eval()
        parts: dict[str, list] = {}
        for start in range(0, q.shape[0], self._chunk):
            sl = slice(start, min(q.shape[0], start + self._chunk))
            out = self._eval_batch(q[sl], v[sl], a[sl], robot)
            for k, x in out.items():
                parts.setdefault(k, []).append(x.detach().cpu().numpy())
        return {k: np.concatenate(x, 0) for k, x in parts.items()}

    # -- persistence (the format is ``hybrid_felan.models.persistence``'s) ---------------------------
    def _write_state(self, folder) -> None:
        """Write ``weights.pt`` (the module's state_dict) into ``folder``, atomically."""
        from pathlib import Path

        from .persistence import save_weights

        save_weights(self.module_.state_dict(), Path(folder) / self.weights_file)

    def _read_state(self, folder, meta: dict) -> None:
        """Build the module from the settings and load ``weights.pt`` (``weights_only=True``)."""
        from pathlib import Path

        from ..errors import ConfigError as _ConfigError
        from .persistence import load_weights

        path = Path(folder) / self.weights_file
        if not path.is_file():
            raise _ConfigError(f"no weights file {path}")
        module = self._build_module()
        state = load_weights(path)
        try:
            module.load_state_dict(state)
        except RuntimeError as err:
            raise _ConfigError(f"weights {path} do not fit the settings of its model.json: {err}") from err
        self.module_ = module
