"""The hybrid model: Pinocchio's CAD dynamics as the prior, modular-FeLaN chain residuals, a consistency QP.

Generalised forces (floating or fixed base)::

    τ̂ = rnea_CAD(q, ν, ν̇) + Σ_k (s_k − 1) · rnea_k(q, ν, ν̇)      (mass / first-moment correction)
        + ΔH(q) ν̇ + ΔC(q, ν) ν                                    (residual inertia, Lagrangian)
        + f_c tanh(q̇/v_s) + f_v q̇                                 (friction per joint)

* ``rnea_k`` is the rigid-body dynamics of chain ``k``'s CAD bodies alone (every other body massless):
  rigid-body dynamics are linear in the inertial parameters, so scaling chain ``k``'s bodies by
  ``s_k = m̂_k / m_k^CAD`` adds exactly ``(s_k − 1)·rnea_k``. The corrected chain is a physically consistent
  rigid-body chain (a scaled consistent body is consistent) with mass ``m̂_k`` and first moment
  ``s_k·h_k^CAD(q_k)``; its contribution ``s_k·H_k(q)`` to the mass matrix is PSD and branch-sparse.
  The raw corrected masses ``m_k^CAD(1 + δ_k)`` and first moments go through
  :class:`~hybrid_felan.models.consistency.ChainConsistencyProjection` (``m_k ≥ m_min_k``, the known total
  mass, optional CoM boxes), which passes exact gradients to ``δ_k``.
* ``ΔH = ΔLᵀΔL`` with the factor ``ΔL`` branch-sparse like FeLaN's: chain ``k``'s rows
  ``[0 (n_k×3), ΔA_k (n_k×3), …, ΔL_k, …]`` from chain ``k``'s network on ``q_k`` only; the base rows
  ``[0, ΔL_B]`` on the angular block (a constant 3×3 lower-triangular factor). The linear columns are zero,
  so the residual never changes the total mass or first moment (those are the QP's job); it carries rotor
  armature, rotational-inertia and coupling errors. ``ΔH ⪰ 0`` keeps ``H = H_CAD + Σ(s_k−1)H_k + ΔH``
  symmetric positive definite and branch-sparse at every ``q``.
* ``ΔC ν = ΔḢν − ½∂(νᵀΔHν)/∂q (+ V ×* (ΔHν)_base)`` by one JVP and one reverse pass (``lagrangian``).

With ``residual=False`` (and ``δ = 0``, no friction) the model is Pinocchio's CAD model exactly.
The prior terms are computed by Pinocchio in NumPy and fed to torch as data (they carry no gradient with
respect to the weights); :meth:`HybridModel.export` bakes ``s_k`` into one scaled Pinocchio model for the
NumPy evaluator (``export``).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError, DatasetError
from ..robots.robot_model import ChainInertia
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

__all__ = ["HybridNetwork", "HybridModel", "chain_prior_robots", "residual_layout"]


def chain_prior_robots(cad) -> dict:
    """Per chain, the CAD robot with every body outside the chain massless and no armature.

    (Built on a copy of the Pinocchio model with ``pin.Inertia.Zero()``: ``Inertia.FromDynamicParameters``
    of a zero mass gives a NaN centre of mass.)
    """
    import pinocchio as pin

    from ..robots.robot_model import RobotModel

    out = {}
    for c in cad.chains:
        model = cad.model.copy()
        keep = set(c.joint_ids)
        for j in range(1, model.njoints):
            if j not in keep:
                model.inertias[j] = pin.Inertia.Zero()
        model.armature = np.zeros(model.nv)
        out[c.name] = RobotModel(model, name=cad.name, floating_base=cad.floating_base,
                                 contact_frames=cad.contact_frames, end_effector=cad.end_effector,
                                 urdf_path=cad.urdf_path, locked_joints=cad.locked_joints)
    return out


def residual_layout(cad) -> list[dict]:
    """Per chain: name, ``nv``, ``v_slice`` (in ν), ``j_slice`` (joint coordinates in q) and output size."""
    nb = 6 if cad.floating_base else 0
    nq0 = 7 if cad.floating_base else 0
    if cad.nq - nq0 != cad.nv - nb:
        raise ConfigError(f"the hybrid needs one position coordinate per joint; {cad.name} has nq={cad.nq}, nv={cad.nv}")
    out = []
    for c in cad.chains:
        js = slice(c.v_slice.start - nb, c.v_slice.stop - nb)
        out.append({"name": c.name, "nv": c.nv, "v_slice": c.v_slice, "j_slice": js,
                    "n_out": n_tril(c.nv) + (3 * c.nv if cad.floating_base else 0)})
    return out


class HybridNetwork(nn.Module):
    """Torch module of the hybrid model (see the module docstring).

    Parameters
    ----------
    cad : RobotModel
    width, depth, activation : residual networks' settings
    residual : bool
        Learn the residual inertia ``ΔH`` (False: only mass corrections and friction).
    residual_scale : float
        Scale of the residual networks' initial output layer.
    friction : bool
    total_mass : float or None
        Known total mass (kg), a constraint of the projection.
    m_min_fraction : float
        Lower bound of each chain mass as a fraction of its CAD mass.
    com_lo, com_hi : (K, 3) or None
        CoM boxes (m, base frame, at the neutral configuration) per chain for the projection.
    mass_weights : (K,) or None
        Projection weights of the masses.
    seed : int
    """

    def __init__(self, cad, *, width: int = 16, depth: int = 2, activation: str = "softplus",
                 residual: bool = True, residual_scale: float = 0.1, friction: bool = True,
                 total_mass: float | None = None, m_min_fraction: float = 0.2,
                 com_lo=None, com_hi=None, mass_weights=None, seed: int = 0):
        super().__init__()
        from .consistency import ChainConsistencyProjection  # lazy: proxsuite

        self.floating = bool(cad.floating_base)
        self.nv = cad.nv
        self.nq = cad.nq
        self.n_base = 6 if self.floating else 0
        self.layout = residual_layout(cad)
        self.chain_names = tuple(d["name"] for d in self.layout)
        gen = seeded_generator(seed)
        self.residual = bool(residual)
        if self.residual:
            self.nets = nn.ModuleDict({
                d["name"]: MLP(d["nv"], d["n_out"], width=width, depth=depth, activation=activation,
                               generator=gen, out_scale=residual_scale) for d in self.layout})
            base = torch.zeros(6, dtype=torch.float64)
            if self.floating:
                base[:3] = residual_scale * 0.1 * (torch.rand(3, generator=gen, dtype=torch.float64) + 0.5)
            self.base_factor = nn.Parameter(base)
        else:
            self.nets = None
            self.base_factor = None
        ci = cad.chain_inertia(cad.neutral())
        m_cad = np.array([float(ci[n].mass) for n in self.chain_names])
        h_cad = np.array([ci[n].first_moment for n in self.chain_names])
        self.register_buffer("m_cad", torch.as_tensor(m_cad, dtype=torch.float64))
        self.register_buffer("h_cad_neutral", torch.as_tensor(h_cad, dtype=torch.float64))
        self.mass_delta = nn.Parameter(torch.zeros(len(self.chain_names), dtype=torch.float64))
        base_mass = float(ci["base"].mass) if "base" in ci else 0.0
        self.base_mass = base_mass
        self.projection = ChainConsistencyProjection(
            self.chain_names, m_min_fraction * m_cad, total_mass=total_mass, base_mass=base_mass,
            weights=mass_weights)
        self.com_lo = None if com_lo is None else torch.as_tensor(np.asarray(com_lo, float))
        self.com_hi = None if com_hi is None else torch.as_tensor(np.asarray(com_hi, float))
        self.friction = JointFriction(cad.n_actuated) if friction else None
        self.register_buffer("tau_scale", torch.ones(cad.nv, dtype=torch.float64))

    # -------------------------------------------------------------------------------------- masses
    def corrected_masses(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Projected chain masses ``m̂`` (K,) kg and first moments at the neutral configuration (K, 3)."""
        m_raw = self.m_cad * (1.0 + self.mass_delta)
        h_raw = (1.0 + self.mass_delta)[:, None] * self.h_cad_neutral
        m, h = self.projection(m_raw[None], h_raw[None], lo=self.com_lo, hi=self.com_hi)
        return m[0], h[0]

    def mass_scales(self) -> torch.Tensor:
        """(K,) ``s_k = m̂_k / m_k^CAD``."""
        return self.corrected_masses()[0] / self.m_cad

    # -------------------------------------------------------------------------------------- residual
    def residual_factor(self, qj: torch.Tensor) -> torch.Tensor:
        """(B, n_rows, nv) rows of ``ΔL`` (chain rows, then 3 angular base rows on a floating base)."""
        B = qj.shape[0]
        dt = qj.dtype
        rows = []
        for d in self.layout:
            n = d["nv"]
            y = self.nets[d["name"]](qj[..., d["j_slice"]])
            Lk = tril_from_vector(y[..., :n_tril(n)], n)
            blocks = []
            if self.floating:
                blocks += [torch.zeros(B, n, 3, dtype=dt), y[..., n_tril(n):].reshape(B, n, 3)]
            for d2 in self.layout:
                blocks.append(Lk if d2 is d else torch.zeros(B, n, d2["nv"], dtype=dt))
            rows.append(torch.cat(blocks, -1))
        if self.floating:
            LB = tril_from_vector(self.base_factor.to(dt), 3).expand(B, 3, 3)
            rows.append(torch.cat([torch.zeros(B, 3, 3, dtype=dt), LB,
                                   torch.zeros(B, 3, self.nv - 6, dtype=dt)], -1))
        return torch.cat(rows, -2)

    def residual_mass_matrix(self, qj: torch.Tensor) -> torch.Tensor:
        R = self.residual_factor(qj)
        return R.transpose(-1, -2) @ R

    def residual_terms(self, q, v, a, *, create_graph: bool) -> dict:
        """Residual inertial and Coriolis forces (B, nv) and ``ΔH`` (B, nv, nv)."""
        qj = q[..., (7 if self.floating else 0):]
        if not self.residual:
            z = torch.zeros_like(v)
            return {"inertial": z, "coriolis": z, "H": torch.zeros(v.shape + (v.shape[-1],), dtype=v.dtype)}
        zero = torch.zeros(qj.shape[0], dtype=qj.dtype)
        t = lagrangian_terms(lambda x: ((self.residual_mass_matrix(x), zero), {}), qj, v, a,
                             n_base=self.n_base, create_graph=create_graph)
        return {"inertial": t.inertial, "coriolis": t.coriolis, "H": t.H}

    def joint_friction(self, v: torch.Tensor) -> torch.Tensor:
        f = torch.zeros_like(v)
        if self.friction is not None:
            f = torch.cat([torch.zeros_like(v[..., :self.n_base]), self.friction(v[..., self.n_base:])], -1)
        return f

    # -------------------------------------------------------------------------------------- dynamics
    def terms(self, batch: Mapping[str, torch.Tensor], *, create_graph: bool = False) -> dict:
        """Inertial / Coriolis / gravity / friction (B, nv) from a batch with the prior tensors.

        The batch holds ``q, v, a`` and, per prior term ``x ∈ {inertial, coriolis, gravity}``,
        ``cad_x`` (B, nv) (the CAD robot) and ``chain_x`` (B, K, nv) (each chain's bodies alone).
        """
        s = self.mass_scales().to(batch["q"].dtype)
        out = {}
        for x in ("inertial", "coriolis", "gravity"):
            out[x] = batch[f"cad_{x}"] + torch.einsum("k,bkn->bn", s - 1.0, batch[f"chain_{x}"])
        res = self.residual_terms(batch["q"], batch["v"], batch["a"], create_graph=create_graph)
        out["inertial"] = out["inertial"] + res["inertial"]
        out["coriolis"] = out["coriolis"] + res["coriolis"]
        out["friction"] = self.joint_friction(batch["v"])
        return out

    def loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        s = self.mass_scales().to(batch["q"].dtype)
        rigid = batch["cad_rnea"] + torch.einsum("k,bkn->bn", s - 1.0, batch["chain_rnea"])
        res = self.residual_terms(batch["q"], batch["v"], batch["a"], create_graph=torch.is_grad_enabled())
        pred = rigid + res["inertial"] + res["coriolis"] + self.joint_friction(batch["v"])
        scale = self.tau_scale.to(pred.dtype)
        torque = (((pred - batch["tau"]) / scale) ** 2).mean()
        return torque, {"torque": float(torque.detach())}

    @staticmethod
    def loss_fn(module: "HybridNetwork", batch: dict):
        """``loss_fn(module, batch)`` for :func:`hybrid_felan.models.training.train`."""
        return module.loss(batch)


class HybridModel(TorchInverseDynamicsModel, InverseDynamicsModel):
    """Pinocchio CAD prior + modular-FeLaN chain residuals + consistency projection of chain masses.

    Parameters
    ----------
    cad : RobotModel
        The CAD (nominal) robot.
    width, depth, activation, residual, residual_scale, friction, total_mass, m_min_fraction, com_lo,
    com_hi, mass_weights, seed
        See :class:`HybridNetwork`.
    training : TrainingConfig, optional
    """

    family = "hybrid"

    def __init__(self, cad, *, width: int = 16, depth: int = 2, activation: str = "softplus",
                 residual: bool = True, residual_scale: float = 0.1, friction: bool = True,
                 total_mass: float | None = None, m_min_fraction: float = 0.2, com_lo=None, com_hi=None,
                 mass_weights=None, seed: int = 0, training=None):
        self.robot = cad
        self.width, self.depth, self.activation = width, depth, activation
        self.residual, self.residual_scale, self.friction = residual, residual_scale, friction
        self.total_mass, self.m_min_fraction = total_mass, m_min_fraction
        self.com_lo, self.com_hi, self.mass_weights = com_lo, com_hi, mass_weights
        self.seed, self.training = seed, training
        self._chain_robots = chain_prior_robots(cad)
        self.module_ = self._build_module()

    def _settings(self) -> dict:
        arr = lambda x: None if x is None else np.asarray(x, float).tolist()  # noqa: E731
        return {"robot": self.robot.name, "width": self.width, "depth": self.depth,
                "activation": self.activation, "residual": self.residual, "residual_scale": self.residual_scale,
                "friction": self.friction, "total_mass": self.total_mass, "m_min_fraction": self.m_min_fraction,
                "com_lo": arr(self.com_lo), "com_hi": arr(self.com_hi), "mass_weights": arr(self.mass_weights),
                "seed": self.seed}

    def _build_module(self) -> HybridNetwork:
        return HybridNetwork(self.robot, width=self.width, depth=self.depth, activation=self.activation,
                             residual=self.residual, residual_scale=self.residual_scale, friction=self.friction,
                             total_mass=self.total_mass, m_min_fraction=self.m_min_fraction, com_lo=self.com_lo,
                             com_hi=self.com_hi, mass_weights=self.mass_weights, seed=self.seed)

    # -------------------------------------------------------------------------------------- prior
    def prior_terms(self, q: np.ndarray, v: np.ndarray, a: np.ndarray, *, split: bool = True) -> dict:
        """Pinocchio terms of the CAD robot and of each chain alone, as float64 tensors.

        ``split``: ``cad_{inertial,coriolis,gravity}`` (N, nv) and ``chain_…`` (N, K, nv); otherwise
        ``cad_rnea`` and ``chain_rnea`` (what training needs).
        """
        robots = [self.robot] + [self._chain_robots[n] for n in self.module_.chain_names]
        out = {}
        if split:
            parts = {"inertial": [], "coriolis": [], "gravity": []}
            for r in robots:
                g = r.gravity(q)
                nle = r.nonlinear_effects(q, v)
                parts["gravity"].append(g)
                parts["coriolis"].append(nle - g)
                parts["inertial"].append(r.rnea(q, v, a) - nle)
            for x, arrs in parts.items():
                out[f"cad_{x}"] = torch.as_tensor(arrs[0])
                out[f"chain_{x}"] = torch.as_tensor(np.stack(arrs[1:], 1))
        else:
            arrs = [r.rnea(q, v, a) for r in robots]
            out["cad_rnea"] = torch.as_tensor(arrs[0])
            out["chain_rnea"] = torch.as_tensor(np.stack(arrs[1:], 1))
        return out

    def tensors(self, data) -> dict:
        """Training tensors: ``q, v, a``, the generalised-force target ``tau``, the prior terms, ``trajectory``."""
        from .metrics import generalized_force_target

        data.check_robot(self.robot)
        target = generalized_force_target(data, self.robot) if self.robot.floating_base else data.tau
        out = {k: torch.as_tensor(np.asarray(getattr(data, k)), dtype=torch.float64) for k in ("q", "v", "a")}
        out["tau"] = torch.as_tensor(np.asarray(target), dtype=torch.float64)
        out.update(self.prior_terms(data.q, data.v, data.a, split=False))
        out["trajectory"] = torch.as_tensor(np.asarray(data.trajectory), dtype=torch.int64)
        return out

    def _fit(self, data, val_data=None) -> None:
        from ..data.dataset import DatasetCollection

        if isinstance(data, DatasetCollection):
            data = data[self.robot.name]
        train_data = self.tensors(data)
        val = None if val_data is None else self.tensors(val_data)
        self.module_.tau_scale.copy_(_row_scale(train_data["tau"]))
        self._train_module(train_data, val)

    def fit(self, data, val_data=None) -> "HybridModel":
        """Train on a TrajectoryDataset of the CAD robot (optionally with validation data); return self."""
        self._fit(data, val_data)
        self.fitted_ = True
        return self

    # -------------------------------------------------------------------------------------- evaluation
    def _eval_batch(self, q, v, a):
        batch = {"q": torch.as_tensor(q), "v": torch.as_tensor(v), "a": torch.as_tensor(a)}
        batch.update(self.prior_terms(q, v, a, split=True))
        out = self.module_.terms(batch, create_graph=False)
        return {k: out[k] for k in ("inertial", "coriolis", "gravity", "friction")}

    def _decompose(self, q, v, a) -> TorqueDecomposition:
        r = self.robot
        q, v, a = as_batch(q, r.nq, "q"), as_batch(v, r.nv, "v"), as_batch(a, r.nv, "a")
        out = self._evaluate(q, v, a)
        return TorqueDecomposition(out["inertial"], out["coriolis"], out["gravity"], out["friction"])

    def _mass_matrix(self, q) -> np.ndarray:
        r = self.robot
        q = as_batch(q, r.nq, "q")
        with torch.no_grad():
            s = self.module_.mass_scales().numpy()
            H = r.mass_matrix(q)
            for k, name in enumerate(self.module_.chain_names):
                H = H + (s[k] - 1.0) * self._chain_robots[name].mass_matrix(q)
            if self.module_.residual:
                qj = torch.as_tensor(q[:, (7 if r.floating_base else 0):])
                H = H + self.module_.residual_mass_matrix(qj).numpy()
        return H

    def chain_masses(self) -> dict[str, float]:
        """Corrected (projected) chain masses, kg (and the CAD base mass under ``"base"``)."""
        self._check_fitted()
        with torch.no_grad():
            m = self.module_.corrected_masses()[0].numpy()
        out = {"base": self.module_.base_mass} if self.robot.floating_base else {}
        out.update({n: float(m[k]) for k, n in enumerate(self.module_.chain_names)})
        return out

    def chain_inertia(self, q) -> dict:
        """Per-chain composite inertia (base frame) of the corrected model.

        Chain ``k``: mass ``m̂_k``, first moment ``s_k h_k^CAD(q)``, rotational inertia
        ``s_k I_k^CAD(q) + ΔA_kᵀΔA_k`` (the residual's angular block of that chain); base: the CAD base
        plus ``ΔL_BᵀΔL_B``.
        """
        self._check_fitted()
        r = self.robot
        qb = as_batch(q, r.nq, "q")
        single = np.ndim(q) == 1
        cad = r.chain_inertia(qb)
        m = self.module_
        with torch.no_grad():
            s = m.mass_scales().numpy()
            extra = {}
            if m.residual and r.floating_base:
                R = m.residual_factor(torch.as_tensor(qb[:, 7:])).numpy()
                for d in m.layout:
                    rows = slice(d["v_slice"].start - 6, d["v_slice"].stop - 6)
                    A = R[:, rows, 3:6]
                    extra[d["name"]] = np.einsum("bni,bnj->bij", A, A)
                B = R[:, -3:, 3:6]
                extra["base"] = np.einsum("bni,bnj->bij", B, B)
        out = {}
        for name, ci in cad.items():
            k = m.chain_names.index(name) if name in m.chain_names else None
            sk = 1.0 if k is None else s[k]
            inertia = sk * ci.rotational_inertia + extra.get(name, 0.0)
            mass, h = sk * ci.mass, sk * ci.first_moment
            out[name] = (ChainInertia(mass[0], h[0], inertia[0]) if single
                         else ChainInertia(mass, h, inertia))
        return out

    def export(self):
        """The NumPy evaluator of this model (``hybrid_felan.models.export.HybridEvaluator``)."""
        from .export import HybridEvaluator

        self._check_fitted()
        m = self.module_
        r = self.robot
        with torch.no_grad():
            s = m.mass_scales().numpy()
            params = r.inertial_parameters().copy()
            for k, c in enumerate(r.chains):
                params[list(c.body_indices)] *= s[m.chain_names.index(c.name)]
            nets = {}
            if m.residual:
                for name, net in m.nets.items():
                    nets[name] = [(layer.weight.numpy().copy(), layer.bias.numpy().copy()) for layer in net.layers]
            base_factor = None if m.base_factor is None else m.base_factor.numpy().copy()
            coulomb = viscous = None
            if m.friction is not None:
                coulomb, viscous = m.friction.coulomb.numpy().copy(), m.friction.viscous.numpy().copy()
        return HybridEvaluator(r, inertial_parameters=params, networks=nets, activation=self.activation,
                               base_factor=base_factor, coulomb=coulomb, viscous=viscous)
