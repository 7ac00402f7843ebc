"""Floating-base Deep Lagrangian Networks: FeLaN and modular FeLaN (first seed, eq. 3-10 and 19-22).

Both estimate the reordered factor ``H = LᵀL`` (eq. 3-4) with branch-induced sparsity: chain ``k``'s rows
of ``L`` are ``[A_k (n_k×6), 0, …, L_k (n_k×n_k lower triangular, softplus diagonal), …, 0]``, produced by
one network per chain on that chain's joints ``q_k`` only, so ``H_kk = L_kᵀL_k``, ``H_kB = L_kᵀA_k`` and
``H_kl = 0`` for chains ``k ≠ l``. The base block ``H_BB`` is the composite spatial inertia
``M = [[m·1, −[h]×], [[h]×, I_B]]`` (constant total mass ``m``, first mass moment ``h``, rotational inertia
``I_B`` about the base origin); the base rows ``L_B`` of the factor are then the (reversed) Cholesky factor
of the Schur complement ``S = M − Σ_k A_kᵀA_k``, which the parametrisation keeps positive definite:

* the linear columns of ``A_k`` are ``A_kL = √m_k·Ã_kL R⁻ᵀ`` with ``R Rᵀ = 1 + Ã_kLᵀÃ_kL``, so
  ``U_k = A_kLᵀA_kL = m_k(1 − R⁻¹R⁻ᵀ) ≺ m_k·1`` (the bound of eq. 19, here exact);
* the rotational inertia is ``I = A_RᵀA_R + (XR)(XR)ᵀ/m + P`` with ``X = [h]× − A_RᵀA_L``, which makes the
  rotational Schur complement of ``S`` equal to ``P ⪰ 0``: ``P = L_PᵀL_P`` from a Cholesky factor (the
  default, ``schur_form="cholesky"``) or ``tr(Σ)·1 − Σ`` with ``Σ = L_ΣᵀL_Σ`` (``"inertia"``).

**FeLaN** (the original): ``m`` is one trainable scalar; ``h(q)`` and ``L_Σ(q)`` come from one extra
network on all joints; the ``U_k`` bound uses the total mass for all chains together.

**Modular FeLaN**: no all-joint network. ``m = m_b + Σ m_k`` (eq. 8), ``h = h_b + Σ h_k(q_k)`` (eq. 9),
``I_B = I_b + Σ I_k(q_k)`` (eq. 10); ``m_k``, ``h_k``, ``L_Σk`` per chain (``h_k``, ``L_Σk`` from chain
``k``'s network), ``m_b``, ``h_b``, ``Σ_b`` constants per robot (the base is a consistent rigid body). Each
chain's composite ``M_k − A_kᵀA_k ⪰ 0``, so ``S ⪰ M_b ≻ 0``. The auxiliary loss (eq. 20-22)
``w_m Σ_k mean softplus(λ_max(U_k) − m_k)``. One model can hold several robots (a quadruped with and
without an arm): chain networks and chain masses are shared by chain name, base constants and friction
are per robot.

Gravity follows from ``m`` and ``h``: ``P = −gᵀ(m p_B + R_B h(q))``, so the base rows are
``[−m g_B, g_B × h]`` (``g_B = R_Bᵀ g``) and the joint rows ``∂P/∂q`` (one reverse pass).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn

from ..config import Config, is_integer, is_number
from ..conventions import GRAVITY, inv_softplus
from ..errors import ConfigError, DatasetError, unknown_name_error
from ..robots.robot_model import ChainInertia
from .base import InverseDynamicsModel, TorqueDecomposition
from .lagrangian import (
    ACTIVATIONS,
    MLP,
    JointFriction,
    TorchInverseDynamicsModel,
    row_scale,
    gravity_in_base,
    lagrangian_terms,
    n_tril,
    seeded_generator,
    skew,
    spatial_inertia,
    stacked_forward,
    tril_from_vector,
)

__all__ = ["ChainLayout", "RobotLayout", "robot_layout", "FeLaNSettings", "ModularFeLaNSettings", "FeLaNNetwork",
           "FeLaN", "ModularFeLaN", "copy_chains", "reversed_cholesky", "inv_softplus", "SCHUR_FORMS", "MASS_INITS"]


@dataclass(frozen=True)
class ChainLayout:
    """One chain's place in ``ν``: ``v_slice`` in the generalised velocity, ``j_slice`` in the joints."""

    name: str
    nv: int
    v_slice: slice
    j_slice: slice


@dataclass(frozen=True)
class RobotLayout:
    """The chains of a floating-base robot with one coordinate per joint (``nq = nv + 1``)."""

    name: str
    nq: int
    nv: int
    chains: tuple[ChainLayout, ...]

    @property
    def n_joints(self) -> int:
        return self.nv - 6


def robot_layout(robot) -> RobotLayout:
    """The :class:`RobotLayout` of a RobotModel; ConfigError unless floating-base with 1-DOF joints."""
    if not robot.floating_base:
        raise ConfigError(f"FeLaN needs a floating-base robot; {robot.name} has a fixed base (use DeLaN)")
    if robot.nq != robot.nv + 1:
        raise ConfigError(f"FeLaN needs one position coordinate per joint; {robot.name} has nq={robot.nq}, "
                          f"nv={robot.nv}")
    chains = tuple(ChainLayout(c.name, c.nv, c.v_slice, slice(c.v_slice.start - 6, c.v_slice.stop - 6))
                   for c in robot.chains)
    return RobotLayout(robot.name, robot.nq, robot.nv, chains)


def reversed_cholesky(S: torch.Tensor) -> torch.Tensor:
    """Lower-triangular ``L`` with ``LᵀL = S`` (the reordered factor of a (…, n, n) SPD matrix)."""
    flip = torch.flip(S, (-2, -1))
    C = torch.linalg.cholesky(flip)  # flip(S) = C Cᵀ
    return torch.flip(C, (-2, -1)).transpose(-1, -2)


def _chain_out_dim(n: int, modular: bool) -> int:
    return n_tril(n) + 6 * n + (9 if modular else 0)


def _bounded_linear_coupling(raw: torch.Tensor, m: torch.Tensor):
    """``A_L = Ã_L R⁻ᵀ`` with ``Ã_L = √m·raw`` and ``R Rᵀ = 1 + rawᵀraw`` (so ``A_LᵀA_L ≺ m·1``).

    raw : (B, n, 3) network output; m : (B,) kg. Returns ``(A_L, R)``. Scaling by ``√m`` keeps ``R`` of
    order one whatever the mass, so the Schur complement is formed without cancellation.
    """
    G = raw.transpose(-1, -2) @ raw
    eye = torch.eye(3, dtype=raw.dtype)
    R = torch.linalg.cholesky(eye + G)
    AL_t = torch.linalg.solve_triangular(R, raw.transpose(-1, -2), upper=False)  # R⁻¹ rawᵀ
    return torch.sqrt(m)[..., None, None] * AL_t.transpose(-1, -2), R


def _trace_form(LS: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``Σ = L_ΣᵀL_Σ + eps·1`` and ``tr(Σ)·1 − Σ`` (rotational inertia of a mass distribution)."""
    sigma = LS.transpose(-1, -2) @ LS + eps * torch.eye(3, dtype=LS.dtype)
    tr = sigma.diagonal(dim1=-2, dim2=-1).sum(-1)
    return sigma, tr[..., None, None] * torch.eye(3, dtype=LS.dtype) - sigma


SCHUR_FORMS = ("cholesky", "inertia")
MASS_INITS = ("split", "cad")


def _rotational_schur(LS: torch.Tensor, eps: float, form: str) -> torch.Tensor:
    """The rotational Schur complement of ``M − Σ AᵀA`` from a 3×3 factor: ``L_SᵀL_S + eps·1`` (``"cholesky"``,
    any PSD matrix, the seed's "rotational part from a Cholesky factor") or ``tr(Σ)·1 − Σ`` (``"inertia"``,
    the inertia of a mass distribution, which also obeys the triangle inequality)."""
    if form == "cholesky":
        return LS.transpose(-1, -2) @ LS + eps * torch.eye(3, dtype=LS.dtype)
    return _trace_form(LS, eps)[1]


@dataclass(frozen=True)
class _ChainNetworkSettings(Config):
    """The settings FeLaN and modular FeLaN share (see :class:`FeLaNSettings`)."""

    width: int = 16
    depth: int = 2
    activation: str = "softplus"
    friction: bool = True
    diag_eps: float = 1e-4
    energy_loss: float = 0.0
    total_mass_guess: float | None = None
    seed: int = 0
    schur_form: str = "cholesky"
    init_scale: float = 0.1

    def __post_init__(self):
        need = self.require
        need(is_integer(self.width) and self.width >= 1, "width", "an integer >= 1")
        need(is_integer(self.depth) and self.depth >= 0, "depth", "an integer >= 0")
        need(self.activation in ACTIVATIONS, "activation", f"one of {', '.join(ACTIVATIONS)}")
        need(isinstance(self.friction, bool), "friction", "a bool")
        need(is_number(self.diag_eps) and self.diag_eps > 0, "diag_eps", "a number > 0")
        need(is_number(self.energy_loss) and self.energy_loss >= 0, "energy_loss", "a number >= 0")
        need(self.total_mass_guess is None or (is_number(self.total_mass_guess) and self.total_mass_guess > 0),
             "total_mass_guess", "a number > 0 (kg) or None (the CAD total mass)")
        need(is_integer(self.seed), "seed", "an integer")
        need(self.schur_form in SCHUR_FORMS, "schur_form", f"one of {', '.join(SCHUR_FORMS)}")
        need(is_number(self.init_scale) and self.init_scale > 0, "init_scale", "a number > 0")


@dataclass(frozen=True)
class FeLaNSettings(_ChainNetworkSettings):
    """Settings of :class:`FeLaN` (and of its :class:`FeLaNNetwork`).

    Attributes
    ----------
    width, depth, activation
        Every network's hidden width, number of hidden layers and activation (``lagrangian.ACTIVATIONS``).
    friction : bool
        Learn Coulomb + viscous friction per joint (per robot).
    diag_eps : float
        Added to the softplus diagonal of each ``L_k`` and to ``Σ``'s eigenvalues.
    energy_loss : float
        Weight of the energy residual (the DeLaN eq. 10 term; 0 by default).
    total_mass_guess : float or None
        kg; the initial total mass (modular: half to the base, half to the chains unless ``mass_init="cad"``);
        None: the CAD model's total mass (the mean over the robots of a multi-robot fit).
    seed : int
        Initialisation seed (same seed, same weights).
    schur_form : {"cholesky", "inertia"}
        Form of the rotational Schur complement of each chain's ``M_k − A_kᵀA_k`` (modular) or of the whole
        ``M − Σ A_kᵀA_k`` (FeLaN): a general PSD matrix from a Cholesky factor (default, the seed's) or the
        inertia form ``tr(Σ)·1 − Σ``. A chain's Schur complement is its articulated inertia seen from the
        base, not a rigid body's: the triangle inequality of the inertia form need not hold there and that
        form biases the base rows (``tools/benchmarks/table1.py``).
    init_scale : float
        Scale of every network's initial output layer: small, so the model starts near its biases (joint blocks
        ``diag L_k ≈ 0.3``, no coupling, a moderate composite inertia) instead of at random couplings.
    armature : bool
        Learn a rotor armature per joint and robot, added to the joint diagonal of ``H`` (still SPD and
        branch-sparse).
    """

    armature: bool = False

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.armature, bool):
            raise ConfigError(f"{type(self).__name__}.armature must be a bool, got {self.armature!r}")


@dataclass(frozen=True)
class ModularFeLaNSettings(_ChainNetworkSettings):
    """Settings of :class:`ModularFeLaN`: those of :class:`FeLaNSettings` (``armature`` defaults to True) and

    Attributes
    ----------
    w_m : float
        Weight of the auxiliary chain-mass loss (eq. 22).
    armature : bool
        Per-robot rotor armature (default True): chain networks are shared by name across robots, the motors
        are not (``b1`` and ``b1_z1`` of Table I have 0.010 and 0.015 kg·m²).
    mass_init : {"split", "cad"}
        Initial chain and base masses: half the total to the base and the rest split evenly over the chains,
        or the given (CAD) robots' own masses. Torques cannot place mass between the trunk and a chain's first
        body, so where that split starts matters.
    chains_from : str or None
        Folder of a saved modular FeLaN whose chain networks (and chain masses) ``fit`` copies by name into the
        new module before training (every chain both models have).
    freeze_chains : tuple of str
        Chains whose networks and masses do not train (typically those copied from ``chains_from``).
    """

    armature: bool = True
    w_m: float = 0.0
    mass_init: str = "split"
    chains_from: str | None = None
    freeze_chains: tuple[str, ...] = ()

    def __post_init__(self):
        super().__post_init__()
        name = type(self).__name__
        if not isinstance(self.armature, bool):
            raise ConfigError(f"{name}.armature must be a bool, got {self.armature!r}")
        if not (is_number(self.w_m) and self.w_m >= 0):
            raise ConfigError(f"{name}.w_m must be a number >= 0, got {self.w_m!r}")
        if self.mass_init not in MASS_INITS:
            raise unknown_name_error("mass_init", self.mass_init, MASS_INITS, ConfigError)
        if self.chains_from is not None and not isinstance(self.chains_from, (str, Path)):
            raise ConfigError(f"{name}.chains_from must be a folder path or None, got {self.chains_from!r}")
        if self.chains_from is not None:
            object.__setattr__(self, "chains_from", str(self.chains_from))
        if isinstance(self.freeze_chains, str) or not all(isinstance(c, str) for c in self.freeze_chains):
            raise ConfigError(f"{name}.freeze_chains must be a list of chain names, got {self.freeze_chains!r}")
        object.__setattr__(self, "freeze_chains", tuple(self.freeze_chains))


class _RobotPart(nn.Module):
    """Per-robot parameters: base constants (modular) or total mass + composite network (FeLaN), friction."""

    def __init__(self, layout: RobotLayout, *, modular: bool, width, depth, activation, friction: bool,
                 base_mass: float, total_mass: float, gen: torch.Generator, out_scale: float = 1.0,
                 armature: bool = False):
        super().__init__()
        # per-robot rotor armature (kg·m², softplus): shared chain networks carry the links, not the motors
        self.armature_raw = (nn.Parameter(torch.full((layout.n_joints,), inv_softplus(1e-3), dtype=torch.float64))
                             if armature else None)
        if modular:
            self.raw_mass = nn.Parameter(torch.tensor(inv_softplus(base_mass), dtype=torch.float64))
            self.first_moment = nn.Parameter(torch.zeros(3, dtype=torch.float64))
            scale = 0.3 * np.sqrt(base_mass)  # Σ ≈ m·(0.3 m)² per axis
            self.sigma_factor = nn.Parameter(torch.tensor([scale, scale, scale, 0, 0, 0], dtype=torch.float64))
            self.composite = None
        else:
            self.raw_mass = nn.Parameter(torch.tensor(inv_softplus(total_mass), dtype=torch.float64))
            self.composite = MLP(layout.n_joints, 9, width=width, depth=depth, activation=activation, generator=gen,
                                 out_scale=out_scale)
        self.friction = JointFriction(layout.n_joints) if friction else None
        self.register_buffer("tau_scale", torch.ones(layout.nv, dtype=torch.float64))

    @property
    def mass(self) -> torch.Tensor:
        return nn.functional.softplus(self.raw_mass)

    @property
    def armature(self) -> torch.Tensor | None:
        return None if self.armature_raw is None else nn.functional.softplus(self.armature_raw)


#: kg, the initial total mass of a network built without a guess (the models give it the CAD total mass)
NETWORK_MASS_GUESS = 10.0


class FeLaNNetwork(nn.Module):
    """Torch module of FeLaN (``FeLaNSettings``, one robot) or modular FeLaN (``ModularFeLaNSettings``, ≥ 1
    robots).

    Parameters
    ----------
    layouts : sequence of RobotLayout
        The robots (chains matched by name must have the same number of joints).
    settings : FeLaNSettings or ModularFeLaNSettings
        Which of the two models, and its settings (see those classes).
    mass_init : dict, optional
        Modular: ``{"chains": {chain: kg}, "base": {robot: kg}}`` initial masses (default: half of
        ``total_mass_guess`` to each base, the other half split evenly over the chains).
    """

    def __init__(self, layouts: Sequence[RobotLayout], settings: _ChainNetworkSettings,
                 *, mass_init: dict | None = None):
        super().__init__()
        if not isinstance(settings, (FeLaNSettings, ModularFeLaNSettings)):
            raise ConfigError(f"FeLaNNetwork takes FeLaNSettings or ModularFeLaNSettings, got "
                              f"{type(settings).__name__}")
        modular = isinstance(settings, ModularFeLaNSettings)
        s = settings
        width, depth, activation, friction = s.width, s.depth, s.activation, s.friction
        w_m = s.w_m if modular else 0.0
        diag_eps, energy_loss, total_mass_guess, seed = s.diag_eps, s.energy_loss, s.total_mass_guess, s.seed
        if total_mass_guess is None:  # the network alone knows no robot mass; FeLaN / ModularFeLaN pass the CAD's
            total_mass_guess = NETWORK_MASS_GUESS
        init_scale, armature = s.init_scale, s.armature
        self.schur_form = s.schur_form
        layouts = tuple(layouts)
        if not layouts:
            raise ConfigError("FeLaN needs at least one robot")
        if not modular and len(layouts) != 1:
            raise ConfigError("the original FeLaN has an all-joint network: one robot only (use ModularFeLaNSettings)")
        self.layouts = layouts
        self.robot_names = tuple(lay.name for lay in layouts)
        if len(set(self.robot_names)) != len(self.robot_names):
            raise ConfigError(f"robot names must be distinct, got {self.robot_names}")
        self.modular = bool(modular)
        self.w_m, self.diag_eps, self.energy_loss = float(w_m), float(diag_eps), float(energy_loss)
        gen = seeded_generator(seed)
        chain_dims: dict[str, int] = {}
        for lay in layouts:
            for c in lay.chains:
                if chain_dims.setdefault(c.name, c.nv) != c.nv:
                    raise ConfigError(f"chain {c.name!r} has {chain_dims[c.name]} joints in one robot and {c.nv} "
                                      f"in {lay.name}: chains shared by name must match")
        self.chain_names = tuple(chain_dims)
        self.chain_nets = nn.ModuleDict({
            name: MLP(n, _chain_out_dim(n, modular), width=width, depth=depth, activation=activation, generator=gen,
                      out_scale=init_scale)
            for name, n in chain_dims.items()})
        with torch.no_grad():  # start the joint-space blocks at a plausible scale: diag(L_k) ≈ 0.3 (√(kg·m²))
            for name, n in chain_dims.items():
                self.chain_nets[name].layers[-1].bias[:n] = inv_softplus(0.3)
        n_chains_max = max(len(lay.chains) for lay in layouts)
        if modular:
            m0 = 0.5 * total_mass_guess / n_chains_max
            chain_init = dict((mass_init or {}).get("chains", {}))
            unknown = set(chain_init) - set(chain_dims)
            if unknown:
                raise ConfigError(f"initial masses of unknown chains {sorted(unknown)}; chains: {list(chain_dims)}")
            self.chain_raw_mass = nn.ParameterDict({
                name: nn.Parameter(torch.tensor(inv_softplus(chain_init.get(name, m0)), dtype=torch.float64))
                for name in chain_dims})
        else:
            self.chain_raw_mass = None
        base_init = dict((mass_init or {}).get("base", {}))
        if not all(v > 0 for v in base_init.values()) or set(base_init) - set(self.robot_names):
            raise ConfigError(f"initial base masses must be > 0 kg for robots of this model, got {base_init}")
        self.robots = nn.ModuleDict({
            lay.name: _RobotPart(lay, modular=modular, width=width, depth=depth, activation=activation,
                                 friction=friction, base_mass=base_init.get(lay.name, 0.5 * total_mass_guess),
                                 total_mass=total_mass_guess, gen=gen, out_scale=init_scale, armature=armature)
            for lay in layouts})

    # -------------------------------------------------------------------------------------- structure
    def layout(self, robot: str) -> RobotLayout:
        for lay in self.layouts:
            if lay.name == robot:
                return lay
        raise unknown_name_error("robot", robot, self.robot_names, ConfigError)

    def chain_mass(self, name: str) -> torch.Tensor:
        return nn.functional.softplus(self.chain_raw_mass[name])

    def _chain_groups(self, lay: RobotLayout) -> list[tuple[ChainLayout, ...]]:
        """Chains with the same number of joints, evaluated together (one batched network pass)."""
        groups: dict[int, list[ChainLayout]] = {}
        for c in lay.chains:
            groups.setdefault(c.nv, []).append(c)
        return [tuple(g) for g in groups.values()]

    def _group_forward(self, chains: tuple[ChainLayout, ...], qj: torch.Tensor) -> torch.Tensor:
        """Outputs (G, B, n_out) of the networks of same-size chains, by batched matrix products."""
        nets = [self.chain_nets[c.name] for c in chains]
        return stacked_forward(nets, torch.stack([qj[..., c.j_slice] for c in chains]))

    def _chain_outputs(self, lay: RobotLayout, qj: torch.Tensor) -> list[dict]:
        """Per group of same-size chains: ``chains``, ``L`` (G, B, n, n), ``A_raw`` (G, B, n, 6) and, modular,
        ``h`` (G, B, 3), ``LS`` (G, B, 3, 3)."""
        out = []
        for chains in self._chain_groups(lay):
            n = chains[0].nv
            y = self._group_forward(chains, qj)
            nt = n_tril(n)
            d = {"chains": chains,
                 "L": tril_from_vector(y[..., :nt], n, diag=nn.functional.softplus, eps=self.diag_eps),
                 "A_raw": y[..., nt:nt + 6 * n].reshape(y.shape[:-1] + (n, 6))}
            if self.modular:
                d["h"] = y[..., nt + 6 * n:nt + 6 * n + 3]
                d["LS"] = tril_from_vector(y[..., nt + 6 * n + 3:], 3)
            out.append(d)
        return out

    def blocks(self, robot: str, qj: torch.Tensor) -> dict:
        """Blocks of ``H`` and the composite inertia at joint positions ``qj`` (B, n_joints).

        Returns a dict with ``M`` (B, 6, 6) (``H_BB``), ``m`` (B,), ``h`` (B, 3), ``I`` (B, 3, 3) (whole
        robot, base frame), ``chains``: per chain ``L`` (B, n, n), ``A`` (B, n, 6), ``U`` (B, 3, 3), ``m``,
        ``h``, ``I`` (modular), ``base``: ``m``, ``h``, ``I`` (modular; None for FeLaN).
        """
        lay = self.layout(robot)
        part = self.robots[robot]
        B = qj.shape[0]
        dt = qj.dtype
        outs = self._chain_outputs(lay, qj)
        chains = {}
        if self.modular:
            mb = part.mass.to(dt).expand(B)
            hb = part.first_moment.to(dt).expand(B, 3)
            _, Ib_c = _trace_form(tril_from_vector(part.sigma_factor.to(dt), 3), self.diag_eps)
            sh = skew(hb)
            Ib = sh.transpose(-1, -2) @ sh / mb[:, None, None] + Ib_c
            M = spatial_inertia(mb, hb, Ib)
            m_tot, h_tot, I_tot = mb, hb, Ib
            for d in outs:  # one group of same-size chains at a time, leading dim G
                group = d["chains"]
                mk = torch.stack([self.chain_mass(c.name) for c in group]).to(dt)[:, None].expand(len(group), B)
                AL, R = _bounded_linear_coupling(d["A_raw"][..., :3], mk)
                AR = d["A_raw"][..., 3:]
                X = skew(d["h"]) - AR.transpose(-1, -2) @ AL
                XR = X @ R.transpose(-1, -2)  # S_LL⁻¹ = RᵀR / m
                Ik_c = _rotational_schur(d["LS"], 0.0, self.schur_form)
                Ik = AR.transpose(-1, -2) @ AR + XR @ XR.transpose(-1, -2) / mk[..., None, None] + Ik_c
                A = torch.cat([AL, AR], -1)
                U = AL.transpose(-1, -2) @ AL
                for g, c in enumerate(group):
                    chains[c.name] = {"L": d["L"][g], "A": A[g], "U": U[g], "m": mk[g], "h": d["h"][g], "I": Ik[g]}
                M = M + spatial_inertia(mk, d["h"], Ik).sum(0)
                m_tot, h_tot, I_tot = m_tot + mk.sum(0), h_tot + d["h"].sum(0), I_tot + Ik.sum(0)
                d["A"] = A
            base = {"m": mb, "h": hb, "I": Ib}
        else:
            y = part.composite(qj)
            h_tot = y[..., :3]
            m_tot = part.mass.to(dt).expand(B)
            raw = {c.name: d["A_raw"][g] for d in outs for g, c in enumerate(d["chains"])}
            a_lin = torch.cat([raw[c.name][..., :3] for c in lay.chains], -2)
            AL_all, R = _bounded_linear_coupling(a_lin, m_tot)
            X = skew(h_tot)
            I_tot = torch.zeros(B, 3, 3, dtype=dt)
            start = 0
            for c in lay.chains:
                AL = AL_all[..., start:start + c.nv, :]
                start += c.nv
                AR = raw[c.name][..., 3:]
                X = X - AR.transpose(-1, -2) @ AL
                I_tot = I_tot + AR.transpose(-1, -2) @ AR
                chains[c.name] = {"L": None, "A": torch.cat([AL, AR], -1), "U": AL.transpose(-1, -2) @ AL}
            for d in outs:
                for g, c in enumerate(d["chains"]):
                    chains[c.name]["L"] = d["L"][g]
                d["A"] = torch.stack([chains[c.name]["A"] for c in d["chains"]])
            XR = X @ R.transpose(-1, -2)  # S_LL⁻¹ = RᵀR / m
            I_c = _rotational_schur(tril_from_vector(y[..., 3:], 3), self.diag_eps, self.schur_form)
            I_tot = I_tot + XR @ XR.transpose(-1, -2) / m_tot[:, None, None] + I_c
            M = spatial_inertia(m_tot, h_tot, I_tot)
            base = None
        groups = [{"chains": d["chains"], "L": d["L"], "A": d["A"]} for d in outs]
        return {"M": M, "m": m_tot, "h": h_tot, "I": I_tot, "chains": chains, "base": base, "groups": groups}

    def products(self, robot: str, blocks: dict, x: torch.Tensor) -> torch.Tensor:
        """``H x`` (B, nv) from the blocks, without forming ``H``.

        ``(Hx)_B = M x_B + Σ_k A_kᵀ(L_k x_k)``, ``(Hx)_k = L_kᵀ(A_k x_B + L_k x_k)``.
        """
        lay = self.layout(robot)
        xb = x[..., :6]
        base = torch.einsum("bij,bj->bi", blocks["M"], xb)
        rows = {}
        for grp in blocks["groups"]:
            L, A = grp["L"], grp["A"]
            xs = torch.stack([x[..., c.v_slice] for c in grp["chains"]])
            Lx = torch.einsum("gbij,gbj->gbi", L, xs)
            base = base + torch.einsum("gbji,gbj->bi", A, Lx)
            r = torch.einsum("gbji,gbj->gbi", L, torch.einsum("gbij,bj->gbi", A, xb) + Lx)
            for g, c in enumerate(grp["chains"]):
                rows[c.name] = r[g]
        arm = self.robots[robot].armature
        if arm is not None:
            for c in lay.chains:
                rows[c.name] = rows[c.name] + arm[c.j_slice].to(x.dtype) * x[..., c.v_slice]
        return torch.cat([base] + [rows[c.name] for c in lay.chains], -1)

    def composite_terms(self, robot: str, qj: torch.Tensor) -> dict:
        """:meth:`blocks` plus the dense ``H`` (B, nv, nv) and the Schur complement ``S`` (B, 6, 6)."""
        t = self.blocks(robot, qj)
        lay = self.layout(robot)
        B, dt = qj.shape[0], qj.dtype
        chains, M = t["chains"], t["M"]
        arm = self.robots[robot].armature
        # assemble H by blocks (branch-induced sparsity is structural: the off-chain blocks are zeros)
        row_base = [M]
        rows = []
        for c in lay.chains:
            d = chains[c.name]
            HkB = d["L"].transpose(-1, -2) @ d["A"]  # (B, n_k, 6)
            Hkk = d["L"].transpose(-1, -2) @ d["L"]
            if arm is not None:
                Hkk = Hkk + torch.diag_embed(arm[c.j_slice].to(dt).expand(B, c.nv))
            row_base.append(HkB.transpose(-1, -2))
            blocks = [HkB]
            for c2 in lay.chains:
                blocks.append(Hkk if c2.name == c.name else torch.zeros(B, c.nv, c2.nv, dtype=dt))
            rows.append(torch.cat(blocks, -1))
        t["H"] = torch.cat([torch.cat(row_base, -1)] + rows, -2)
        t["S"] = M - sum(d["A"].transpose(-1, -2) @ d["A"] for d in chains.values())
        return t

    def factor(self, robot: str, qj: torch.Tensor) -> torch.Tensor:
        """(B, nv, nv) lower-triangular ``L`` with ``LᵀL = H`` and the branch-induced sparsity (eq. 4)."""
        t = self.composite_terms(robot, qj)
        lay = self.layout(robot)
        B = qj.shape[0]
        L = torch.zeros(B, lay.nv, lay.nv, dtype=qj.dtype)
        S = t["S"]
        arm = self.robots[robot].armature
        for c in lay.chains:
            d = t["chains"][c.name]
            Lk, Ak = d["L"], d["A"]
            if arm is not None:  # fold the armature in: L'ᵀL' = LᵀL + diag(a), A' = L'⁻ᵀLᵀA keeps H_kB
                Lk2 = reversed_cholesky(t["H"][:, c.v_slice, c.v_slice])
                Ak = torch.linalg.solve_triangular(Lk2.transpose(-1, -2), Lk.transpose(-1, -2) @ Ak, upper=True)
                S = S + d["A"].transpose(-1, -2) @ d["A"] - Ak.transpose(-1, -2) @ Ak
                Lk = Lk2
            L[:, c.v_slice, :6] = Ak
            L[:, c.v_slice, c.v_slice] = Lk
        L[:, :6, :6] = reversed_cholesky(S)
        return L

    # -------------------------------------------------------------------------------------- dynamics
    def terms(self, robot: str, q: torch.Tensor, v: torch.Tensor, a: torch.Tensor, *,
              create_graph: bool = False, separate: bool = True) -> dict:
        """Inertial, Coriolis, gravity, friction (B, nv) of ``robot``; plus ``mass_aux`` and energy terms."""
        lay = self.layout(robot)
        qj = q[..., 7:lay.nq]
        g_base = gravity_in_base(q[..., 3:7], GRAVITY).detach()

        def fn(x):
            t = self.blocks(robot, x)
            P = -(g_base * t["h"]).sum(-1)
            aux = {"m": t["m"], "h": t["h"], "U": {k: d["U"] for k, d in t["chains"].items()}}
            return (self.products(robot, t, v), self.products(robot, t, a), P), aux

        t = lagrangian_terms(fn, qj, v, a, n_base=6, create_graph=create_graph, separate=separate)
        m, h = t.aux["m"], t.aux["h"]
        g_rows = torch.cat([-m[:, None] * g_base, torch.linalg.cross(g_base, h)], -1)
        gravity = t.gravity + torch.cat([g_rows, torch.zeros_like(v[..., 6:])], -1)
        part = self.robots[robot]
        friction = torch.zeros_like(v)
        if part.friction is not None:
            friction = torch.cat([torch.zeros_like(v[..., :6]), part.friction(v[..., 6:])], -1)
        return {"inertial": t.inertial, "coriolis": t.coriolis, "gravity": gravity, "friction": friction,
                "energy_rate": (v * (t.inertial + t.coriolis + gravity)).sum(-1), "U": t.aux["U"]}

    def mass_loss(self, U: dict) -> torch.Tensor:
        """Auxiliary chain-mass loss (eq. 20-21): ``Σ_k mean softplus(λ_max(U_k) − m_k)``."""
        total = 0.0
        for name, u in U.items():
            lam = torch.linalg.eigvalsh(0.5 * (u + u.transpose(-1, -2)))[..., -1]
            total = total + nn.functional.softplus(lam - self.chain_mass(name).to(lam.dtype)).mean()
        return total

    def loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        create = torch.is_grad_enabled()
        robot_idx = batch.get("robot")
        sse, count, mass, energy, n_rob = 0.0, 0, 0.0, 0.0, 0
        for r, name in enumerate(self.robot_names):
            lay = self.layouts[r]
            if robot_idx is None:
                rows = slice(None)
                nb = batch["q"].shape[0]
            else:
                sel = robot_idx == r
                nb = int(sel.sum())
                if nb == 0:
                    continue
                rows = sel
            q = batch["q"][rows][..., :lay.nq]
            v = batch["v"][rows][..., :lay.nv]
            a = batch["a"][rows][..., :lay.nv]
            tau = batch["tau"][rows][..., :lay.nv]
            t = self.terms(name, q, v, a, create_graph=create, separate=False)
            pred = t["inertial"] + t["coriolis"] + t["gravity"] + t["friction"]
            scale = self.robots[name].tau_scale.to(q.dtype)
            sse = sse + (((pred - tau) / scale) ** 2).sum()
            count += nb * lay.nv
            if self.modular and self.w_m > 0:
                mass = mass + self.mass_loss(t["U"]) * nb
            if self.energy_loss > 0:
                power = (v * (tau - t["friction"])).sum(-1)
                p_scale = (scale * v.abs()).sum(-1).mean().clamp_min(1e-12)
                energy = energy + (((t["energy_rate"] - power) / p_scale) ** 2).sum()
            n_rob += nb
        torque = sse / count
        loss = torque
        logs = {"torque": float(torque.detach())}
        if self.modular and self.w_m > 0:
            mass = mass / n_rob
            loss = loss + self.w_m * mass
            logs["mass"] = float(mass.detach())
        if self.energy_loss > 0:
            energy = energy / n_rob
            loss = loss + self.energy_loss * energy
            logs["energy"] = float(energy.detach())
        return loss, logs

    def potential(self, robot: str, q: torch.Tensor) -> torch.Tensor:
        """(B,) potential energy ``−gᵀ(m p_B + R_B h)`` (J), world frame."""
        lay = self.layout(robot)
        t = self.blocks(robot, q[..., 7:lay.nq])
        g_base = gravity_in_base(q[..., 3:7], GRAVITY)
        g = torch.as_tensor(GRAVITY, dtype=q.dtype)
        return -(t["m"] * (q[..., :3] @ g)) - (g_base * t["h"]).sum(-1)


# ============================================================================================== wrappers
class _FeLaNBase(TorchInverseDynamicsModel, InverseDynamicsModel):
    """Shared numpy-facing part of FeLaN and modular FeLaN (learned state ``module_``, ``history_``)."""

    def __init__(self, robot, settings=None, *, training=None, warm_start: bool = False):
        if isinstance(robot, list):
            robot = tuple(robot)
        super().__init__(robot, settings, training=training, warm_start=warm_start)
        if not self.robots:
            raise ConfigError(f"{type(self).__name__} needs a floating-base robot")
        self.layouts = tuple(robot_layout(r) for r in self.robots)
        chains = {c.name for lay in self.layouts for c in lay.chains}
        for name in getattr(self.settings, "freeze_chains", ()):
            if name not in chains:
                raise unknown_name_error("chain", name, chains, ConfigError)

    def _build_module(self) -> FeLaNNetwork:
        settings = self.settings
        if settings.total_mass_guess is None:  # the CAD mass: a 61-kg robot does not start at 10 kg
            settings = settings.replace(total_mass_guess=float(np.mean([r.total_mass for r in self.robots])))
        return FeLaNNetwork(self.layouts, settings, mass_init=self._mass_init_values())

    def _mass_init_values(self) -> dict | None:
        """``mass_init="cad"``: the given robots' own chain and base masses (chains shared by name take the
        mean over the robots); otherwise None (the network's default split)."""
        if getattr(self.settings, "mass_init", "split") == "split":
            return None
        chains: dict[str, list[float]] = {}
        base = {}
        for r in self.robots:
            masses = {k: float(np.ravel(v.mass)[0]) for k, v in r.chain_inertia(r.neutral()).items()}
            base[r.name] = masses.pop("base")
            for k, m in masses.items():
                chains.setdefault(k, []).append(m)
        return {"chains": {k: float(np.mean(v)) for k, v in chains.items()}, "base": base}

    # -------------------------------------------------------------------------------------- data
    def _robot_index(self, name: str) -> int:
        for i, r in enumerate(self.robots):
            if r.name == name:
                return i
        raise DatasetError(f"data of robot {name!r}; this model has robots {[r.name for r in self.robots]}")

    def tensors(self, data) -> dict:
        """Training tensors: ``q``, ``v``, ``a`` and the generalised-force target ``tau`` (padded to the
        largest robot), ``robot`` (N,) index, ``trajectory`` (N,) (offset per robot to stay distinct)."""
        from ..data.dataset import DatasetCollection
        from ..data import generalized_force_target

        parts = data.parts if isinstance(data, DatasetCollection) else (data,)
        nq = max(lay.nq for lay in self.layouts)
        nv = max(lay.nv for lay in self.layouts)
        cols = {k: [] for k in ("q", "v", "a", "tau", "robot", "trajectory")}
        offset = 0
        for p in parts:
            r = self._robot_index(p.robot)
            robot = self.robots[r]
            p.check_robot(robot)
            target = generalized_force_target(p, robot).values
            pad = lambda x, w: np.pad(np.asarray(x, float), ((0, 0), (0, w - x.shape[1])))  # noqa: E731
            cols["q"].append(pad(p.q, nq))
            cols["v"].append(pad(p.v, nv))
            cols["a"].append(pad(p.a, nv))
            cols["tau"].append(pad(target, nv))
            cols["robot"].append(np.full(len(p), r))
            traj = np.asarray(p.trajectory, dtype=np.int64)
            cols["trajectory"].append(traj + offset)
            offset += int(traj.max()) + 1
        out = {k: torch.as_tensor(np.concatenate(v), dtype=torch.float64) for k, v in cols.items()
               if k not in ("robot", "trajectory")}
        out["robot"] = torch.as_tensor(np.concatenate(cols["robot"]), dtype=torch.int64)
        out["trajectory"] = torch.as_tensor(np.concatenate(cols["trajectory"]), dtype=torch.int64)
        return out

    def _prepare_module(self, module: FeLaNNetwork) -> None:
        """Family-specific changes to a module before training (chain reuse, frozen chains)."""

    def _fit(self, data, val_data) -> None:
        train_data = self.tensors(data)
        val = None if val_data is None else self.tensors(val_data)
        module = self._module_for_fit()
        self._prepare_module(module)
        for r, name in enumerate(module.robot_names):
            sel = train_data["robot"] == r
            if sel.any():
                nv = self.layouts[r].nv
                module.robots[name].tau_scale.copy_(row_scale(train_data["tau"][sel][:, :nv]))
        self.module_ = module
        self._train_module(train_data, val)

    # -------------------------------------------------------------------------------------- evaluation
    def _layout(self, robot: str | None) -> RobotLayout:
        return self.layouts[0] if robot is None else self.module_.layout(robot)

    def _eval_batch(self, q, v, a, robot=None):
        t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
        out = self.module_.terms(self._layout(robot).name, t(q), t(v), t(a), create_graph=False)
        return {k: out[k] for k in ("inertial", "coriolis", "gravity", "friction")}

    def _decompose(self, q, v, a, robot=None) -> TorqueDecomposition:
        out = self._evaluate(q, v, a, robot)
        return TorqueDecomposition(out["inertial"], out["coriolis"], out["gravity"], out["friction"])

    def _mass_matrix(self, q, robot=None) -> np.ndarray:
        lay = self._layout(robot)
        with torch.no_grad():
            return self.module_.composite_terms(lay.name, torch.as_tensor(q[:, 7:]))["H"].detach().numpy()

    def _friction(self, v, robot=None) -> np.ndarray:
        f = self.module_.robots[self._layout(robot).name].friction
        out = np.zeros_like(v)
        if f is not None:
            with torch.no_grad():
                out[:, 6:] = f(torch.as_tensor(v[:, 6:], dtype=torch.float64)).numpy()
        return out

    def _chain_inertia(self, q, robot=None) -> dict:
        """Composite inertia per chain and of the base (modular) or of the whole robot (``"total"``, FeLaN),
        base frame, arrays (N, ...)."""
        lay = self._layout(robot)
        with torch.no_grad():
            t = self.module_.composite_terms(lay.name, torch.as_tensor(q[:, 7:]))

        def pack(m, h, inertia):
            return ChainInertia(*(x.detach().numpy().copy() for x in (m, h, inertia)))

        if t["base"] is None:
            return {"total": pack(t["m"], t["h"], t["I"])}
        out = {"base": pack(t["base"]["m"], t["base"]["h"], t["base"]["I"])}
        for name, d in t["chains"].items():
            out[name] = pack(d["m"], d["h"], d["I"])
        return out

    def export(self, robot: str | None = None):
        """The torch-free :class:`~hybrid_felan.models.export.FeLaNEvaluator` of one robot of the model."""
        self._check_fitted()
        from .export import export_felan

        return export_felan(self.module_, self._layout(robot).name)


class FeLaN(_FeLaNBase):
    """The original FeLaN of one floating-base robot (chain networks + one all-joint composite network).

    Parameters
    ----------
    robot : RobotModel (floating base, one coordinate per joint)
    settings : FeLaNSettings, optional
    training : TrainingConfig, optional
    warm_start : bool
        ``fit`` continues from the fitted weights instead of a fresh initialisation.
    """

    family = "felan"
    Settings = FeLaNSettings

    def __init__(self, robot, settings: FeLaNSettings | None = None, *, training=None, warm_start: bool = False):
        if isinstance(robot, (tuple, list)):
            raise ConfigError("the original FeLaN has an all-joint network: one robot only (use ModularFeLaN)")
        super().__init__(robot, settings, training=training, warm_start=warm_start)


class ModularFeLaN(_FeLaNBase):
    """Modular FeLaN of one or several floating-base robots (chain networks shared by name).

    Parameters
    ----------
    robot : RobotModel or tuple of RobotModel
    settings : ModularFeLaNSettings, optional
    training : TrainingConfig, optional
    warm_start : bool
        ``fit`` continues from the fitted weights instead of a fresh initialisation.

    Learned state: ``module_``, ``history_`` and ``loaded_chains_`` (the chains copied from
    ``settings.chains_from``).
    """

    family = "modular_felan"
    Settings = ModularFeLaNSettings
    multi_robot = True

    def _prepare_module(self, module: FeLaNNetwork) -> None:
        if self.settings.chains_from is not None and self._starts_from_scratch():
            self.loaded_chains_ = copy_chains(module, Path(self.settings.chains_from))
        for name in self.settings.freeze_chains:
            for p in module.chain_nets[name].parameters():
                p.requires_grad_(False)
            module.chain_raw_mass[name].requires_grad_(False)


def copy_chains(module: FeLaNNetwork, folder: Path) -> tuple[str, ...]:
    """Copy every chain network (and chain mass) that ``module`` shares by name with the modular FeLaN saved in
    ``folder``; return the names copied."""
    from .persistence import MODEL_FILE

    path = folder / "weights.pt"
    meta = folder / MODEL_FILE
    if not path.is_file() or not meta.is_file():
        raise ConfigError(f"chains_from {folder} is not a saved model folder (no {MODEL_FILE} / weights.pt)")
    from .persistence import load_weights

    state = load_weights(path, what="chains_from weights")
    copied = []
    for name in module.chain_names:
        prefix = f"chain_nets.{name}."
        sub = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
        if not sub:
            continue
        try:
            module.chain_nets[name].load_state_dict(sub)
        except RuntimeError as err:
            raise ConfigError(f"chain {name!r} of {folder} does not fit this model's chain network: {err}") from err
        key = f"chain_raw_mass.{name}"
        if key in state:
            with torch.no_grad():
                module.chain_raw_mass[name].copy_(state[key])
        copied.append(name)
    if not copied:
        raise ConfigError(f"chains_from {folder} shares no chain with this model ({', '.join(module.chain_names)})")
    return tuple(copied)
