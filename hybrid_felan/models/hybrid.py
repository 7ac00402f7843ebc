"""The hybrid model: Pinocchio's CAD dynamics as the prior, modular-FeLaN chain residuals, a consistency QP.

Generalised forces (floating or fixed base)::

    τ̂ = rnea_CAD(q, ν, ν̇) + Σ_k (s_k − 1) · rnea_k(q, ν, ν̇)      (mass / first-moment correction)
        + ΔH(q) ν̇ + ΔC(q, ν) ν                                    (residual inertia, Lagrangian)
        + f_c tanh(q̇/v_s) + f_v q̇                                 (friction per joint)

* ``k`` runs over the mass groups: the floating base (its trunk body) and each chain (or, with
  ``mass_grouping="body"``, every body). ``rnea_k`` is the
  rigid-body dynamics of group ``k``'s CAD bodies alone (every other body massless): rigid-body dynamics
  are linear in the inertial parameters, so scaling group ``k``'s bodies by ``s_k = m̂_k / m_k^CAD`` adds
  exactly ``(s_k − 1)·rnea_k``. The corrected chain is a physically consistent
  rigid-body chain (a scaled consistent body is consistent) with mass ``m̂_k`` and first moment
  ``s_k·h_k^CAD(q_k)``; its contribution ``s_k·H_k(q)`` to the mass matrix is PSD and branch-sparse.
  The raw corrected masses ``m_k^CAD(1 + δ_k)`` and first moments go through
  :class:`~hybrid_felan.models.consistency.ChainConsistencyProjection` (groups = base + chains,
  ``m_k ≥ m_min_k``, ``Σ_k m_k = M`` when the total mass is known, optional CoM boxes), which passes
  exact gradients to ``δ_k``.
* ``ΔH = ΔLᵀΔL`` with the factor ``ΔL`` branch-sparse like FeLaN's: chain ``k``'s rows
  ``[0 (n_k×3), ΔA_k (n_k×3), …, ΔL_k, …]`` from chain ``k``'s network on ``q_k`` only; the base rows
  ``[0, ΔL_B]`` on the angular block (a constant 3×3 lower-triangular factor). The linear columns are zero,
  so the residual never changes the total mass or first moment (those are the QP's job); it carries rotor
  armature, rotational-inertia and coupling errors. ``ΔH ⪰ 0`` keeps ``H = H_CAD + Σ(s_k−1)H_k + ΔH``
  symmetric positive definite and branch-sparse at every ``q``.
* ``ΔC ν = ΔḢν − ½∂(νᵀΔHν)/∂q (+ V ×* (ΔHν)_base)`` by one JVP and one reverse pass (``lagrangian``).

With ``residual=False`` (and ``δ = 0``, no friction) the model is Pinocchio's CAD model exactly.
One model can hold several robots (a quadruped with and without an arm): the residual networks and the
relative mass corrections ``δ_k`` are shared by chain name (modular FeLaN's reuse); the CAD prior, the
base mass correction, the projection (total mass), the base factor and the friction are per robot.
The prior terms are computed by Pinocchio in NumPy and fed to torch as data (they carry no gradient with
respect to the weights); :meth:`HybridModel.export` bakes ``s_k`` into one scaled Pinocchio model for the
NumPy evaluator (``export``).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError, DatasetError, unknown_name_error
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
    stacked_forward,
    tril_from_vector,
)

__all__ = ["HybridNetwork", "HybridModel", "MASS_GROUPS", "mass_groups", "chain_prior_robots",
           "group_prior_robots", "scaled_robot", "residual_layout"]


MASS_GROUPS = ("chain", "body")


def mass_groups(cad, kind: str) -> list[dict]:
    """The groups of bodies whose masses the hybrid corrects (one scale each).

    ``kind="chain"``: the floating base's trunk and each chain; ``kind="body"``: every body of positive
    CAD mass. Each group: ``name``, ``joint_ids`` (Pinocchio joints = bodies), ``chain`` (the chain it
    belongs to, ``"base"`` for the trunk), ``shared`` (False for the trunk: a per-robot correction).
    """
    if kind not in MASS_GROUPS:
        raise unknown_name_error("mass grouping", kind, MASS_GROUPS, ConfigError)
    model = cad.model
    out = []
    for c in cad.all_chains:
        if kind == "chain":
            out.append({"name": c.name, "joint_ids": tuple(c.joint_ids), "chain": c.name, "shared": c.name != "base"})
            continue
        for j in c.joint_ids:
            if model.inertias[j].mass > 0:
                out.append({"name": model.names[j], "joint_ids": (j,), "chain": c.name, "shared": c.name != "base"})
    return out


def _massless_except(cad, keep: set):
    """The CAD robot with every body outside ``keep`` massless and no armature.

    (Built on a copy of the Pinocchio model with ``pin.Inertia.Zero()``: ``Inertia.FromDynamicParameters``
    of a zero mass gives a NaN centre of mass.)
    """
    import pinocchio as pin

    from ..robots.robot_model import RobotModel

    model = cad.model.copy()
    for j in range(1, model.njoints):
        if j not in keep:
            model.inertias[j] = pin.Inertia.Zero()
    model.armature = np.zeros(model.nv)
    return RobotModel(model, name=cad.name, floating_base=cad.floating_base, contact_frames=cad.contact_frames,
                      end_effector=cad.end_effector, urdf_path=cad.urdf_path, locked_joints=cad.locked_joints)


def group_prior_robots(cad, groups: list[dict]) -> dict:
    """Per mass group, the CAD robot with only that group's bodies (massless elsewhere, no armature)."""
    return {g["name"]: _massless_except(cad, set(g["joint_ids"])) for g in groups}


def chain_prior_robots(cad) -> dict:
    """Per chain (and the floating base), the CAD robot with every other body massless and no armature."""
    return group_prior_robots(cad, mass_groups(cad, "chain"))


def scaled_robot(cad, scales: Mapping[int, float]):
    """The CAD robot with body ``j``'s inertial parameters multiplied by ``scales[j]`` (armature kept)."""
    import pinocchio as pin

    from ..robots.robot_model import RobotModel

    model = cad.model.copy()
    for j, sj in scales.items():
        inertia = model.inertias[j]
        model.inertias[j] = pin.Inertia(sj * inertia.mass, inertia.lever, sj * inertia.inertia)
    return RobotModel(model, name=cad.name, floating_base=cad.floating_base, contact_frames=cad.contact_frames,
                      end_effector=cad.end_effector, urdf_path=cad.urdf_path, locked_joints=cad.locked_joints)


def _group_neutral_moments(cad, groups: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """CAD mass (G,) kg and first moment at the neutral configuration (G, 3) kg·m (base frame) per group."""
    import pinocchio as pin

    model, data = cad.model, cad.new_data()
    pin.forwardKinematics(model, data, cad.neutral())
    m = np.zeros(len(groups))
    h = np.zeros((len(groups), 3))
    for k, g in enumerate(groups):
        for j in g["joint_ids"]:
            body = data.oMi[j].act(model.inertias[j])
            m[k] += body.mass
            h[k] += body.mass * body.lever
    return m, h


def residual_layout(cad) -> list[dict]:
    """Per chain: name, ``nv``, ``v_slice`` (in ν), ``j_slice`` (joint coordinates in q) and output size."""
    nb = 6 if cad.floating_base else 0
    nq0 = 7 if cad.floating_base else 0
    if cad.nq - nq0 != cad.nv - nb:
        raise ConfigError(f"the hybrid needs one position coordinate per joint; {cad.name} has nq={cad.nq}, "
                          f"nv={cad.nv}")
    out = []
    for c in cad.chains:
        js = slice(c.v_slice.start - nb, c.v_slice.stop - nb)
        out.append({"name": c.name, "nv": c.nv, "v_slice": c.v_slice, "j_slice": js,
                    "n_out": n_tril(c.nv) + (3 * c.nv if cad.floating_base else 0)})
    return out


class _HybridRobot(nn.Module):
    """Per-robot part of the hybrid: CAD chain masses, projection, base residual factor, friction."""

    def __init__(self, cad, *, residual: bool, residual_scale: float, friction: bool, total_mass,
                 m_min_fraction: float, com_lo, com_hi, mass_weights, grouping: str, gen: torch.Generator):
        super().__init__()
        from .consistency import ChainConsistencyProjection  # lazy: proxsuite

        self.name = cad.name
        self.floating = bool(cad.floating_base)
        self.nq, self.nv = cad.nq, cad.nv
        self.n_base = 6 if self.floating else 0
        self.layout = residual_layout(cad)
        self.chain_names = tuple(d["name"] for d in self.layout)
        # mass groups: the trunk (a per-robot correction) and the chains or bodies (shared by name)
        self.groups = mass_groups(cad, grouping)
        self.group_names = tuple(g["name"] for g in self.groups)
        m_cad, h_cad = _group_neutral_moments(cad, self.groups)
        self.register_buffer("m_cad", torch.as_tensor(m_cad, dtype=torch.float64))
        self.register_buffer("h_cad_neutral", torch.as_tensor(h_cad, dtype=torch.float64))
        self.own_names = tuple(g["name"] for g in self.groups if not g["shared"])
        self.own_delta = nn.ParameterDict({
            _key(n): nn.Parameter(torch.zeros((), dtype=torch.float64)) for n in self.own_names})
        self.projection = ChainConsistencyProjection(
            self.group_names, m_min_fraction * m_cad, total_mass=total_mass, base_mass=0.0, weights=mass_weights)
        self.com_lo = None if com_lo is None else torch.as_tensor(np.asarray(com_lo, float))
        self.com_hi = None if com_hi is None else torch.as_tensor(np.asarray(com_hi, float))
        if residual and self.floating:
            base = torch.zeros(6, dtype=torch.float64)
            base[:3] = residual_scale * 0.1 * (torch.rand(3, generator=gen, dtype=torch.float64) + 0.5)
            self.base_factor = nn.Parameter(base)
        else:
            self.base_factor = None
        self.friction = JointFriction(cad.n_actuated) if friction else None
        self.register_buffer("tau_scale", torch.ones(cad.nv, dtype=torch.float64))


def _key(name: str) -> str:
    """A ParameterDict key for a group name (no dots)."""
    return name.replace(".", "_")


def _per_robot(value, cads, what: str):
    """A setting given once (one robot) or as a dict robot name -> value."""
    names = [c.name for c in cads]
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(names))
        if unknown:
            raise ConfigError(f"{what} given for unknown robots {unknown}; robots: {names}")
        return {n: value.get(n) for n in names}
    if value is not None and len(cads) > 1:
        raise ConfigError(f"{what} must be a dict robot name -> value for a model of several robots")
    return {n: value for n in names}


class HybridNetwork(nn.Module):
    """Torch module of the hybrid model (see the module docstring).

    Parameters
    ----------
    cads : sequence of RobotModel
        The CAD robots (chains shared by name must have the same number of joints).
    width, depth, activation : residual networks' settings
    residual : bool
        Learn the residual inertia ``ΔH`` (False: only mass corrections and friction).
    residual_scale : float
        Scale of the residual networks' initial output layer.
    friction : bool
    total_mass : float, dict robot -> float, or None
        Known total mass (kg), a constraint of the projection.
    m_min_fraction : float
        Lower bound of each group mass (base, chains) as a fraction of its CAD mass.
    com_lo, com_hi : (G, 3) (or dict robot -> (G, 3)) or None
        CoM boxes (m, base frame, at the neutral configuration) per group (base first) for the projection.
    mass_weights : (G,) (or dict) or None
        Projection weights of the masses.
    mass_grouping : {"body", "chain"}
        One mass scale per body (default) or one per chain and the trunk (see :func:`mass_groups`). On
        b1_z1 random-state data (4096 samples, 60 epochs) ``"body"`` with ``mass_prior=1e-2`` gave the lower
        torque error and the total mass to 0.1 %; ``"chain"`` kept the leg-chain masses closer to CAD.
    mass_prior : float
        Weight of ``mean_k δ_k²`` in the loss: pulls the relative mass corrections towards the CAD masses,
        which fixes the directions the torques cannot identify (e.g. mass moved between the trunk and a
        chain's first body) and barely moves the identifiable ones.
    seed : int
    """

    def __init__(self, cads, *, width: int = 16, depth: int = 2, activation: str = "softplus",
                 residual: bool = True, residual_scale: float = 0.1, friction: bool = True,
                 total_mass=None, m_min_fraction: float = 0.2, com_lo=None, com_hi=None, mass_weights=None,
                 mass_grouping: str = "body", mass_prior: float = 1e-2, seed: int = 0):
        super().__init__()
        if not mass_prior >= 0:
            raise ConfigError(f"mass_prior must be >= 0, got {mass_prior!r}")
        self.mass_prior = float(mass_prior)
        cads = tuple(cads)
        if not cads:
            raise ConfigError("the hybrid model needs at least one CAD robot")
        if not 0 < m_min_fraction < 1:
            raise ConfigError(f"m_min_fraction must be in (0, 1), got {m_min_fraction!r}")
        self.robot_names = tuple(c.name for c in cads)
        if len(set(self.robot_names)) != len(cads):
            raise ConfigError(f"robot names must be distinct, got {self.robot_names}")
        gen = seeded_generator(seed)
        self.residual = bool(residual)
        dims: dict[str, int] = {}
        for cad in cads:
            for d in residual_layout(cad):
                if dims.setdefault(d["name"], d["nv"]) != d["nv"]:
                    raise ConfigError(f"chain {d['name']!r} has {dims[d['name']]} joints in one robot and "
                                      f"{d['nv']} in {cad.name}: chains shared by name must match")
        floating = {c.floating_base for c in cads}
        if len(floating) != 1:
            raise ConfigError("the robots of one hybrid model must all be floating-base or all fixed-base")
        self.floating = floating.pop()
        self.chain_names = tuple(dims)
        if self.residual:
            n_out = lambda n: n_tril(n) + (3 * n if self.floating else 0)  # noqa: E731
            self.nets = nn.ModuleDict({
                name: MLP(n, n_out(n), width=width, depth=depth, activation=activation, generator=gen,
                          out_scale=residual_scale) for name, n in dims.items()})
        else:
            self.nets = None
        self.mass_grouping = mass_grouping
        shared = dict.fromkeys(g["name"] for cad in cads for g in mass_groups(cad, mass_grouping) if g["shared"])
        self.mass_delta = nn.ParameterDict({
            _key(name): nn.Parameter(torch.zeros((), dtype=torch.float64)) for name in shared})
        tm = _per_robot(total_mass, cads, "total_mass")
        lo = _per_robot(com_lo, cads, "com_lo")
        hi = _per_robot(com_hi, cads, "com_hi")
        mw = _per_robot(mass_weights, cads, "mass_weights")
        self.robots = nn.ModuleDict({
            c.name: _HybridRobot(c, residual=self.residual, residual_scale=residual_scale, friction=friction,
                                 total_mass=tm[c.name], m_min_fraction=m_min_fraction, com_lo=lo[c.name],
                                 com_hi=hi[c.name], mass_weights=mw[c.name], grouping=mass_grouping, gen=gen)
            for c in cads})

    def part(self, robot: str) -> _HybridRobot:
        if robot not in self.robots:
            raise unknown_name_error("robot", robot, self.robot_names, ConfigError)
        return self.robots[robot]

    # -------------------------------------------------------------------------------------- masses
    def corrected_masses(self, robot: str) -> tuple[torch.Tensor, torch.Tensor]:
        """Projected group masses ``m̂`` (G,) kg and first moments at the neutral configuration (G, 3).

        Groups: ``part(robot).group_names`` (:func:`mass_groups`: the trunk first on a floating base).
        """
        p = self.part(robot)
        delta = torch.stack([self.mass_delta[_key(g["name"])] if g["shared"] else p.own_delta[_key(g["name"])]
                             for g in p.groups])
        m_raw = p.m_cad * (1.0 + delta)
        h_raw = (1.0 + delta)[:, None] * p.h_cad_neutral
        m, h = p.projection(m_raw[None], h_raw[None], lo=p.com_lo, hi=p.com_hi)
        return m[0], h[0]

    def mass_scales(self, robot: str) -> torch.Tensor:
        """(G,) ``s_k = m̂_k / m_k^CAD`` in the robot's group order (base first on a floating base)."""
        return self.corrected_masses(robot)[0] / self.part(robot).m_cad

    # -------------------------------------------------------------------------------------- residual
    def residual_factor(self, robot: str, qj: torch.Tensor) -> torch.Tensor:
        """(B, n_rows, nv) rows of ``ΔL`` (chain rows, then 3 angular base rows on a floating base)."""
        p = self.part(robot)
        B = qj.shape[0]
        dt = qj.dtype
        # same-size chains through one batched network pass
        outputs = {}
        groups: dict[int, list[dict]] = {}
        for d in p.layout:
            groups.setdefault(d["nv"], []).append(d)
        for group in groups.values():
            y = stacked_forward([self.nets[d["name"]] for d in group],
                                torch.stack([qj[..., d["j_slice"]] for d in group]))
            for g, d in enumerate(group):
                outputs[d["name"]] = y[g]
        rows = []
        for d in p.layout:
            n = d["nv"]
            y = outputs[d["name"]]
            Lk = tril_from_vector(y[..., :n_tril(n)], n)
            blocks = []
            if p.floating:
                blocks += [torch.zeros(B, n, 3, dtype=dt), y[..., n_tril(n):].reshape(B, n, 3)]
            for d2 in p.layout:
                blocks.append(Lk if d2 is d else torch.zeros(B, n, d2["nv"], dtype=dt))
            rows.append(torch.cat(blocks, -1))
        if p.floating:
            LB = tril_from_vector(p.base_factor.to(dt), 3).expand(B, 3, 3)
            rows.append(torch.cat([torch.zeros(B, 3, 3, dtype=dt), LB,
                                   torch.zeros(B, 3, p.nv - 6, dtype=dt)], -1))
        return torch.cat(rows, -2)

    def residual_mass_matrix(self, robot: str, qj: torch.Tensor) -> torch.Tensor:
        R = self.residual_factor(robot, qj)
        return R.transpose(-1, -2) @ R

    def residual_terms(self, robot: str, q, v, a, *, create_graph: bool) -> dict:
        """Residual inertial and Coriolis forces (B, nv) and ``ΔH`` (B, nv, nv)."""
        p = self.part(robot)
        qj = q[..., (7 if p.floating else 0):]
        if not self.residual:
            z = torch.zeros_like(v)
            return {"inertial": z, "coriolis": z}
        zero = torch.zeros(qj.shape[0], dtype=qj.dtype)

        def products(x):  # ΔH y = ΔLᵀ(ΔL y), without forming ΔH
            R = self.residual_factor(robot, x)
            prod = lambda y: torch.einsum("bri,br->bi", R, torch.einsum("bri,bi->br", R, y))  # noqa: E731
            return (prod(v), prod(a), zero), {}

        t = lagrangian_terms(products, qj, v, a, n_base=p.n_base, create_graph=create_graph)
        return {"inertial": t.inertial, "coriolis": t.coriolis}

    def joint_friction(self, robot: str, v: torch.Tensor) -> torch.Tensor:
        p = self.part(robot)
        f = torch.zeros_like(v)
        if p.friction is not None:
            f = torch.cat([torch.zeros_like(v[..., :p.n_base]), p.friction(v[..., p.n_base:])], -1)
        return f

    # -------------------------------------------------------------------------------------- dynamics
    def terms(self, robot: str, batch: Mapping[str, torch.Tensor], *, create_graph: bool = False) -> dict:
        """Inertial / Coriolis / gravity / friction (B, nv) of ``robot`` from a batch with the prior tensors.

        The batch holds ``q, v, a`` and, per prior term ``x ∈ {inertial, coriolis, gravity}``,
        ``cad_x`` (B, nv) (the CAD robot) and ``chain_x`` (B, G, nv) (each mass group's bodies alone, in
        the robot's group order: base, then chains).
        """
        s = self.mass_scales(robot).to(batch["q"].dtype)
        out = {}
        for x in ("inertial", "coriolis", "gravity"):
            out[x] = batch[f"cad_{x}"] + torch.einsum("k,bkn->bn", s - 1.0, batch[f"chain_{x}"])
        res = self.residual_terms(robot, batch["q"], batch["v"], batch["a"], create_graph=create_graph)
        out["inertial"] = out["inertial"] + res["inertial"]
        out["coriolis"] = out["coriolis"] + res["coriolis"]
        out["friction"] = self.joint_friction(robot, batch["v"])
        return out

    def loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        create = torch.is_grad_enabled()
        idx = batch.get("robot")
        sse, count = 0.0, 0
        for r, name in enumerate(self.robot_names):
            p = self.robots[name]
            rows = slice(None) if idx is None else (idx == r)
            if idx is not None and not bool(rows.any()):
                continue
            q = batch["q"][rows][..., :p.nq]
            v = batch["v"][rows][..., :p.nv]
            a = batch["a"][rows][..., :p.nv]
            tau = batch["tau"][rows][..., :p.nv]
            K = len(p.group_names)
            s = self.mass_scales(name).to(q.dtype)
            rigid = batch["cad_rnea"][rows][..., :p.nv] + torch.einsum(
                "k,bkn->bn", s - 1.0, batch["chain_rnea"][rows][:, :K, :p.nv])
            res = self.residual_terms(name, q, v, a, create_graph=create)
            pred = rigid + res["inertial"] + res["coriolis"] + self.joint_friction(name, v)
            scale = p.tau_scale.to(pred.dtype)
            sse = sse + (((pred - tau) / scale) ** 2).sum()
            count += q.shape[0] * p.nv
        torque = sse / count
        logs = {"torque": float(torque.detach())}
        if self.mass_prior > 0:
            deltas = list(self.mass_delta.values()) + [d for p in self.robots.values() for d in p.own_delta.values()]
            prior = torch.stack(deltas).pow(2).mean().to(torque.dtype)
            logs["mass_prior"] = float(prior.detach())
            return torque + self.mass_prior * prior, logs
        return torque, logs

    @staticmethod
    def loss_fn(module: "HybridNetwork", batch: dict):
        """``loss_fn(module, batch)`` for :func:`hybrid_felan.models.training.train`."""
        return module.loss(batch)


class HybridModel(TorchInverseDynamicsModel, InverseDynamicsModel):
    """Pinocchio CAD prior + modular-FeLaN chain residuals + consistency projection of chain masses.

    Parameters
    ----------
    cads : RobotModel or sequence of RobotModel
        The CAD (nominal) robot(s).
    width, depth, activation, residual, residual_scale, friction, total_mass, m_min_fraction, com_lo,
    com_hi, mass_weights, seed
        See :class:`HybridNetwork`.
    training : TrainingConfig, optional
    """

    family = "hybrid"

    def __init__(self, cads, *, width: int = 16, depth: int = 2, activation: str = "softplus",
                 residual: bool = True, residual_scale: float = 0.1, friction: bool = True,
                 total_mass=None, m_min_fraction: float = 0.2, com_lo=None, com_hi=None,
                 mass_weights=None, mass_grouping: str = "body", mass_prior: float = 1e-2, seed: int = 0,
                 training=None, freeze_chains: Sequence[str] = ()):
        self.robots = (cads,) if hasattr(cads, "floating_base") else tuple(cads)
        self.freeze_chains = tuple(freeze_chains or ())
        self.mass_grouping, self.mass_prior = mass_grouping, mass_prior
        self.width, self.depth, self.activation = width, depth, activation
        self.residual, self.residual_scale, self.friction = residual, residual_scale, friction
        self.total_mass, self.m_min_fraction = total_mass, m_min_fraction
        self.com_lo, self.com_hi, self.mass_weights = com_lo, com_hi, mass_weights
        self.seed, self.training = seed, training
        self.module_ = self._build_module()
        self._group_robots = {r.name: group_prior_robots(r, self.module_.part(r.name).groups) for r in self.robots}
        for name in self.freeze_chains:
            if name not in self.module_.chain_names:
                raise unknown_name_error("chain", name, self.module_.chain_names, ConfigError)
            if self.module_.nets is not None:
                for p in self.module_.nets[name].parameters():
                    p.requires_grad_(False)
            for key in self._shared_keys(name):
                self.module_.mass_delta[key].requires_grad_(False)

    def _shared_keys(self, chain: str) -> list[str]:
        """``mass_delta`` keys of the shared mass groups that belong to ``chain``."""
        keys = []
        for part in self.module_.robots.values():
            for g in part.groups:
                if g["shared"] and g["chain"] == chain and _key(g["name"]) not in keys:
                    keys.append(_key(g["name"]))
        return keys

    def _joint_scales(self, robot: str) -> dict[int, float]:
        """Pinocchio joint (body) id -> mass scale ``s`` of its group."""
        p = self.module_.part(robot)
        with torch.no_grad():
            s = self.module_.mass_scales(robot).detach().numpy()
        return {j: float(s[k]) for k, g in enumerate(p.groups) for j in g["joint_ids"]}

    def load_chains(self, source, chains: Sequence[str] | None = None) -> "HybridModel":
        """Copy chain residual networks and mass corrections by name from another hybrid or a saved folder.

        Parameters
        ----------
        source : HybridModel or path of a folder written by :meth:`save`
        chains : names to copy (default: every chain both models have)
        """
        if isinstance(source, HybridModel):
            state = source.module_.state_dict()
        else:
            from pathlib import Path

            state = torch.load(Path(source) / "weights.pt", weights_only=True)
        m = self.module_
        copied = []
        for name in (m.chain_names if chains is None else tuple(chains)):
            keys = self._shared_keys(name)
            if not keys or any(f"mass_delta.{k}" not in state for k in keys):
                if chains is not None:
                    raise ConfigError(f"source has no chain {name!r} (with the same mass groups)")
                continue
            with torch.no_grad():
                for k in keys:
                    m.mass_delta[k].copy_(state[f"mass_delta.{k}"])
            if m.nets is not None:
                prefix = f"nets.{name}."
                m.nets[name].load_state_dict({k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)})
            copied.append(name)
        self.loaded_chains_ = tuple(copied)
        return self

    @property
    def robot(self):
        """The CAD robot of a single-robot model (None for several)."""
        return self.robots[0] if len(self.robots) == 1 else None

    def _settings(self) -> dict:
        def clean(x):
            if x is None or isinstance(x, (int, float)):
                return x
            if isinstance(x, Mapping):
                return {k: clean(v) for k, v in x.items()}
            return np.asarray(x, float).tolist()

        return {"robots": [r.name for r in self.robots], "width": self.width, "depth": self.depth,
                "activation": self.activation, "residual": self.residual, "residual_scale": self.residual_scale,
                "friction": self.friction, "total_mass": clean(self.total_mass),
                "m_min_fraction": self.m_min_fraction, "com_lo": clean(self.com_lo), "com_hi": clean(self.com_hi),
                "mass_weights": clean(self.mass_weights), "mass_grouping": self.mass_grouping,
                "mass_prior": self.mass_prior, "seed": self.seed,
                "freeze_chains": list(self.freeze_chains)}

    def _build_module(self) -> HybridNetwork:
        return HybridNetwork(self.robots, width=self.width, depth=self.depth, activation=self.activation,
                             residual=self.residual, residual_scale=self.residual_scale, friction=self.friction,
                             total_mass=self.total_mass, m_min_fraction=self.m_min_fraction, com_lo=self.com_lo,
                             com_hi=self.com_hi, mass_weights=self.mass_weights,
                             mass_grouping=self.mass_grouping, mass_prior=self.mass_prior, seed=self.seed)

    def _cad(self, robot: str | None, nq: int | None = None):
        if robot is not None:
            for r in self.robots:
                if r.name == robot:
                    return r
            raise unknown_name_error("robot", robot, [r.name for r in self.robots], ConfigError)
        matches = [r for r in self.robots if r.nq == nq]
        if len(matches) != 1:
            raise ConfigError(f"cannot tell the robot from nq={nq} among {[r.name for r in self.robots]}: "
                              "pass robot=")
        return matches[0]

    # -------------------------------------------------------------------------------------- prior
    def prior_terms(self, robot: str, q: np.ndarray, v: np.ndarray, a: np.ndarray, *, split: bool = True) -> dict:
        """Pinocchio terms of the CAD robot and of each chain alone, as float64 tensors.

        ``split``: ``cad_{inertial,coriolis,gravity}`` (N, nv) and ``chain_…`` (N, K, nv); otherwise
        ``cad_rnea`` and ``chain_rnea`` (what training needs).
        """
        cad = self._cad(robot)
        p = self.module_.part(robot)
        robots = [cad] + [self._group_robots[robot][n] for n in p.group_names]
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
        """Training tensors (padded to the largest robot): ``q, v, a``, the generalised-force target
        ``tau``, the prior ``cad_rnea`` (N, nv) and ``chain_rnea`` (N, K, nv), ``robot`` and ``trajectory``."""
        from ..data.dataset import DatasetCollection
        from .metrics import generalized_force_target

        parts = data.parts if isinstance(data, DatasetCollection) else (data,)
        nq = max(r.nq for r in self.robots)
        nv = max(r.nv for r in self.robots)
        K = max(len(p.groups) for p in self.module_.robots.values())
        cols = {k: [] for k in ("q", "v", "a", "tau", "cad_rnea", "chain_rnea", "robot", "trajectory")}
        offset = 0
        names = [r.name for r in self.robots]
        for part in parts:
            if part.robot not in names:
                raise DatasetError(f"data of robot {part.robot!r}; this model has robots {names}")
            cad = self._cad(part.robot)
            part.check_robot(cad)
            target = generalized_force_target(part, cad)
            pad = lambda x, w: np.pad(np.asarray(x, float), ((0, 0), (0, w - np.shape(x)[1])))  # noqa: E731
            prior = self.prior_terms(part.robot, part.q, part.v, part.a, split=False)
            cols["q"].append(pad(part.q, nq))
            cols["v"].append(pad(part.v, nv))
            cols["a"].append(pad(part.a, nv))
            cols["tau"].append(pad(target, nv))
            cols["cad_rnea"].append(pad(prior["cad_rnea"].detach().numpy(), nv))
            cr = prior["chain_rnea"].detach().numpy()
            cols["chain_rnea"].append(np.pad(cr, ((0, 0), (0, K - cr.shape[1]), (0, nv - cr.shape[2]))))
            cols["robot"].append(np.full(len(part), names.index(part.robot)))
            traj = np.asarray(part.trajectory, dtype=np.int64)
            cols["trajectory"].append(traj + offset)
            offset += int(traj.max()) + 1
        out = {k: torch.as_tensor(np.concatenate(v), dtype=torch.float64) for k, v in cols.items()
               if k not in ("robot", "trajectory")}
        out["robot"] = torch.as_tensor(np.concatenate(cols["robot"]), dtype=torch.int64)
        out["trajectory"] = torch.as_tensor(np.concatenate(cols["trajectory"]), dtype=torch.int64)
        return out

    def _fit(self, data, val_data=None) -> None:
        train_data = self.tensors(data)
        val = None if val_data is None else self.tensors(val_data)
        m = self.module_
        for r, name in enumerate(m.robot_names):
            sel = train_data["robot"] == r
            if sel.any():
                nv = m.robots[name].nv
                m.robots[name].tau_scale.copy_(_row_scale(train_data["tau"][sel][:, :nv]))
        self._train_module(train_data, val)

    def fit(self, data, val_data=None) -> "HybridModel":
        """Train on a TrajectoryDataset or DatasetCollection of the CAD robot(s); return self."""
        self._fit(data, val_data)
        self.fitted_ = True
        return self

    # -------------------------------------------------------------------------------------- evaluation
    def decompose_robot(self, robot: str | None, q, v, a) -> TorqueDecomposition:
        """:meth:`decompose` for one named robot of a multi-robot model."""
        self._check_fitted()
        cad = self._cad(robot, np.shape(q)[-1])
        q, v, a = as_batch(q, cad.nq, "q"), as_batch(v, cad.nv, "v"), as_batch(a, cad.nv, "a")
        self._eval_robot = cad.name
        out = self._evaluate(q, v, a)
        return TorqueDecomposition(out["inertial"], out["coriolis"], out["gravity"], out["friction"])

    def _eval_batch(self, q, v, a):
        batch = {"q": torch.as_tensor(q), "v": torch.as_tensor(v), "a": torch.as_tensor(a)}
        batch.update(self.prior_terms(self._eval_robot, q, v, a, split=True))
        out = self.module_.terms(self._eval_robot, batch, create_graph=False)
        return {k: out[k] for k in ("inertial", "coriolis", "gravity", "friction")}

    def _decompose(self, q, v, a) -> TorqueDecomposition:
        return self.decompose_robot(None, q, v, a)

    def _mass_matrix(self, q, robot: str | None = None) -> np.ndarray:
        cad = self._cad(robot, np.shape(q)[-1])
        q = as_batch(q, cad.nq, "q")
        m = self.module_
        # rigid-body dynamics are linear in the inertial parameters: H_CAD + Σ(s−1)H_g = H of the scaled robot
        H = scaled_robot(cad, self._joint_scales(cad.name)).mass_matrix(q)
        if m.residual:
            with torch.no_grad():
                qj = torch.as_tensor(q[:, (7 if cad.floating_base else 0):])
                H = H + m.residual_mass_matrix(cad.name, qj).detach().numpy()
        return H

    def mass_matrix_robot(self, robot: str, q) -> np.ndarray:
        self._check_fitted()
        return self._mass_matrix(q, robot)

    def chain_masses(self, robot: str | None = None) -> dict[str, float]:
        """Corrected (projected) masses of the base and the chains, kg."""
        self._check_fitted()
        cad = self._cad(robot, self.robots[0].nq if robot is None and len(self.robots) == 1 else None)
        p = self.module_.part(cad.name)
        with torch.no_grad():
            m = self.module_.corrected_masses(cad.name)[0].detach().numpy()
        out = {c.name: 0.0 for c in cad.all_chains}
        for k, g in enumerate(p.groups):
            out[g["chain"]] += float(m[k])
        return out

    def group_masses(self, robot: str | None = None) -> dict[str, float]:
        """Corrected (projected) mass of every mass group (chains, or bodies with ``mass_grouping="body"``)."""
        self._check_fitted()
        cad = self._cad(robot, self.robots[0].nq if robot is None and len(self.robots) == 1 else None)
        p = self.module_.part(cad.name)
        with torch.no_grad():
            m = self.module_.corrected_masses(cad.name)[0].detach().numpy()
        return {n: float(m[k]) for k, n in enumerate(p.group_names)}

    def chain_inertia(self, q, robot: str | None = None) -> dict:
        """Per-chain composite inertia (base frame) of the corrected model.

        Chain ``k``: mass ``m̂_k``, first moment ``s_k h_k^CAD(q)``, rotational inertia
        ``s_k I_k^CAD(q) + ΔA_kᵀΔA_k`` (the residual's angular block of that chain); base: the scaled CAD
        base plus ``ΔL_BᵀΔL_B``.
        """
        self._check_fitted()
        r = self._cad(robot, np.shape(q)[-1])
        qb = as_batch(q, r.nq, "q")
        single = np.ndim(q) == 1
        cad = scaled_robot(r, self._joint_scales(r.name)).chain_inertia(qb)
        m = self.module_
        p = m.part(r.name)
        with torch.no_grad():
            extra = {}
            if m.residual and r.floating_base:
                R = m.residual_factor(r.name, torch.as_tensor(qb[:, 7:])).detach().numpy()
                for d in p.layout:
                    rows = slice(d["v_slice"].start - 6, d["v_slice"].stop - 6)
                    A = R[:, rows, 3:6]
                    extra[d["name"]] = np.einsum("bni,bnj->bij", A, A)
                B = R[:, -3:, 3:6]
                extra["base"] = np.einsum("bni,bnj->bij", B, B)
        out = {}
        for name, ci in cad.items():
            inertia = ci.rotational_inertia + extra.get(name, 0.0)
            out[name] = (ChainInertia(ci.mass[0], ci.first_moment[0], inertia[0]) if single
                         else ChainInertia(ci.mass, ci.first_moment, inertia))
        return out

    def export(self, robot: str | None = None):
        """The NumPy evaluator (``hybrid_felan.models.export.HybridEvaluator``) of one robot of this model."""
        from .export import HybridEvaluator

        self._check_fitted()
        r = self._cad(robot, self.robots[0].nq if robot is None and len(self.robots) == 1 else None)
        m = self.module_
        p = m.part(r.name)
        scales = self._joint_scales(r.name)
        with torch.no_grad():
            params = r.inertial_parameters().copy()
            for j, sj in scales.items():
                params[j - 1] *= sj
            nets = {}
            if m.residual:
                for name in p.chain_names:
                    nets[name] = [(layer.weight.detach().numpy().copy(), layer.bias.detach().numpy().copy())
                                  for layer in m.nets[name].layers]
            base_factor = None if p.base_factor is None else p.base_factor.detach().numpy().copy()
            coulomb = viscous = None
            if p.friction is not None:
                coulomb = p.friction.coulomb.detach().numpy().copy()
                viscous = p.friction.viscous.detach().numpy().copy()
        return HybridEvaluator(r, inertial_parameters=params, networks=nets, activation=self.activation,
                               base_factor=base_factor, coulomb=coulomb, viscous=viscous)
