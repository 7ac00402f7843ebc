"""The hybrid model: Pinocchio's CAD dynamics as the prior, modular-FeLaN chain residuals, a consistency QP.

Two ways to correct the CAD rigid body (``correction=``):

``"parameters"`` (default) — every body of positive CAD mass gets consistent inertial parameters::

    τ̂ = rnea_CAD(q, ν, ν̇) + Y(q, ν, ν̇)(π̂ − π_CAD) + Δa·q̈              (corrected rigid body + armature)
        + ΔH(q) ν̇ + ΔC(q, ν) ν + f_c tanh(q̇/v_s) + f_v q̇                (residual inertia, friction)

* ``π_b(θ_b)`` from the pseudo-inertia ``J_b = C_b L(θ_b) L(θ_b)ᵀ C_b`` (``C_b = J_b,CAD^{1/2}``, ``L`` lower
  triangular with diagonal ``exp θ``; :func:`body_parameters`): consistent by construction, ``θ = 0`` is
  the CAD body, ten dimensionless coordinates per body; masses, centres of mass and rotational inertias
  (hence gravity torques of CoM errors) are all learnable. ``Y`` is ``RobotModel.regressor`` restricted to
  those bodies, precomputed per sample as data (float32; it multiplies only the correction), so the prior
  term is linear in ``π̂``. A ridge ``parameter_prior · mean θ²`` keeps what torques cannot identify near
  CAD, and ``chain_mass_prior · mean_k((m̂_k − m_k^CAD)/m_k^CAD)²`` decides the one split they cannot see
  (mass between the trunk and a chain's first body at its joint) in favour of the heavy trunk. Before the
  networks train, :func:`~hybrid_felan.models._hybrid_warm_start.warm_start_rigid` fits θ, armature and
  friction by Levenberg–Marquardt (``warm_start=True``), which Adam alone reaches slowly and less exactly.
* The bodies' masses and neutral first moments, summed per group (the trunk, each chain), go through
  :class:`~hybrid_felan.models.consistency.ChainConsistencyProjection` (positive masses, the total mass when
  given, then CoM boxes — by default from the link geometry, ``com_lo = com_hi = "geometry"``); each group's
  bodies are scaled by ``m̂_k / m_k(θ)`` and, when its CoM left its box, moved with the projected CoM (a
  scaled or moved consistent body stays consistent), so the gradients pass the QP.
* ``Δa = softplus(·) ≥ 0`` per actuated joint (added to the CAD armature; starts at ``armature_init``).
* Evaluation (:meth:`HybridModel.decompose`, ``mass_matrix``, ``chain_inertia``, ``export``) runs Pinocchio
  on :meth:`HybridModel.corrected_robot` (``π̂`` and the armature baked in), which equals the training
  expression by linearity.

``"mass"`` — one mass scale per group (the original hybrid). Generalised forces (floating or fixed base)::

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
  ``m_k ≥ m_min_k``, ``Σ_k m_k = M`` when the total mass is known, CoM boxes), which passes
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

from ..conventions import pseudo_inertia
from ..errors import ConfigError, DatasetError, RobotModelError, unknown_name_error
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
           "group_prior_robots", "scaled_robot", "residual_layout", "CORRECTIONS", "body_parameters",
           "parameters_from_pseudo_inertia"]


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


CORRECTIONS = ("mass", "parameters")


def _sqrt_psd(J: np.ndarray) -> np.ndarray:
    """Symmetric square root ``C`` (..., 4, 4) of PSD pseudo-inertias: ``C C = J`` (negative roundoff clipped)."""
    w, u = np.linalg.eigh(0.5 * (J + np.swapaxes(J, -1, -2)))
    return (u * np.sqrt(np.maximum(w, 0.0))[..., None, :]) @ np.swapaxes(u, -1, -2)


def parameters_from_pseudo_inertia(J: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) pseudo-inertia -> (..., 10) parameters in Pinocchio's order (torch, differentiable).

    ``J = [[Σ, h], [hᵀ, m]]``, ``Ī = tr(Σ)·1 − Σ`` (the inverse of ``conventions.pseudo_inertia``).
    """
    S = J[..., :3, :3]
    tr = S.diagonal(dim1=-2, dim2=-1).sum(-1)
    inertia = tr[..., None, None] * torch.eye(3, dtype=J.dtype) - S
    return torch.stack([J[..., 3, 3], J[..., 0, 3], J[..., 1, 3], J[..., 2, 3], inertia[..., 0, 0],
                        inertia[..., 0, 1], inertia[..., 1, 1], inertia[..., 0, 2], inertia[..., 1, 2],
                        inertia[..., 2, 2]], -1)


def body_parameters(theta: torch.Tensor, sqrt_cad: torch.Tensor) -> torch.Tensor:
    """Consistent body parameters from relative log-Cholesky coordinates.

    ``J(θ) = C L(θ) L(θ)ᵀ C`` with ``C = J_CAD^{1/2}`` and ``L`` lower triangular (4×4), diagonal
    ``exp(θ[:4])``, strict lower triangle ``θ[4:]``. ``J(θ) ⪰ 0`` for every θ (consistent by construction)
    and ``θ = 0`` gives the CAD body (``J = C² = J_CAD``); the coordinates are dimensionless, so one
    learning rate and one ridge weight fit bodies of very different size.

    Parameters
    ----------
    theta : (..., 10)
    sqrt_cad : (..., 4, 4) symmetric square roots of the CAD pseudo-inertias

    Returns
    -------
    (..., 10) parameters ``[m, mcx, mcy, mcz, Ixx, Ixy, Iyy, Ixz, Iyz, Izz]`` (body frame).
    """
    L = tril_from_vector(theta, 4, diag=torch.exp)
    CL = sqrt_cad.to(theta.dtype) @ L
    return parameters_from_pseudo_inertia(CL @ CL.transpose(-1, -2))


def _inv_softplus(x: float) -> float:
    return float(np.log(np.expm1(x)))


def _geometry_com_boxes(cad, groups: list[dict], com_lo, com_hi, margin: float):
    """``com_lo = com_hi = "geometry"``: each group's CoM box from its bodies' collision geometry and CAD CoMs
    (:func:`~hybrid_felan.robots.geometry.group_com_boxes`, neutral configuration, base frame)."""
    from ..robots.geometry import group_com_boxes

    if com_lo != "geometry" or com_hi != "geometry":
        raise ConfigError(f"com_lo and com_hi must both be 'geometry' (or arrays / None), got {com_lo!r}, {com_hi!r}")
    if not margin >= 0:
        raise ConfigError(f"com_margin must be >= 0, got {margin!r}")
    try:
        return group_com_boxes(cad, [g["joint_ids"] for g in groups], margin=margin)
    except RobotModelError as err:
        raise ConfigError(f"{cad.name}: no CoM boxes from the link geometry ({err}); pass com_lo=None, "
                          "com_hi=None or explicit boxes") from err


def _translate_bodies(pi: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Parameters (n, 10) of the same bodies with their centres of mass moved by ``d`` (n, 3), body frames.

    Mass and rotational inertia about the CoM are kept, so a consistent body stays consistent.
    """
    m, h = pi[:, :1], pi[:, 1:4]
    c = h / m
    c2 = c + d
    eye = torch.eye(3, dtype=pi.dtype)
    delta = m[:, :, None] * ((c2 * c2).sum(-1)[:, None, None] * eye - c2[:, :, None] * c2[:, None, :]
                             - (c * c).sum(-1)[:, None, None] * eye + c[:, :, None] * c[:, None, :])
    rot = torch.stack([delta[:, 0, 0], delta[:, 0, 1], delta[:, 1, 1], delta[:, 0, 2], delta[:, 1, 2],
                       delta[:, 2, 2]], -1)
    return torch.cat([pi[:, :1], h + m * d, pi[:, 4:] + rot], -1)


class _HybridRobot(nn.Module):
    """Per-robot part of the hybrid: CAD chain masses, projection, base residual factor, friction."""

    def __init__(self, cad, *, residual: bool, residual_scale: float, friction: bool, total_mass,
                 m_min_fraction: float, com_lo, com_hi, mass_weights, grouping: str, gen: torch.Generator,
                 correction: str = "parameters", armature: bool = False, armature_init: float = 1e-3,
                 share_bodies: bool = True, com_margin: float = 0.02):
        super().__init__()
        self.share_bodies = bool(share_bodies)
        from .consistency import ChainConsistencyProjection  # lazy: proxsuite

        self.name = cad.name
        self.floating = bool(cad.floating_base)
        self.nq, self.nv = cad.nq, cad.nv
        self.n_base = 6 if self.floating else 0
        self.layout = residual_layout(cad)
        self.chain_names = tuple(d["name"] for d in self.layout)
        # mass groups: the trunk (a per-robot correction) and the chains or bodies (shared by name)
        self.correction = correction
        self.groups = mass_groups(cad, "chain" if correction == "parameters" else grouping)
        self.group_names = tuple(g["name"] for g in self.groups)
        m_cad, h_cad = _group_neutral_moments(cad, self.groups)
        self.bodies: list[dict] = []
        self.own_theta = nn.ParameterDict()
        if correction == "parameters":
            self._init_parameter_correction(cad)
        self.armature_raw = (nn.Parameter(torch.full((cad.n_actuated,), _inv_softplus(armature_init),
                                                     dtype=torch.float64)) if armature else None)
        self.register_buffer("m_cad", torch.as_tensor(m_cad, dtype=torch.float64))
        self.register_buffer("h_cad_neutral", torch.as_tensor(h_cad, dtype=torch.float64))
        self.own_names = tuple(g["name"] for g in self.groups if not g["shared"])
        self.own_delta = nn.ParameterDict({
            _key(n): nn.Parameter(torch.zeros((), dtype=torch.float64)) for n in self.own_names})
        self.projection = ChainConsistencyProjection(
            self.group_names, m_min_fraction * m_cad, total_mass=total_mass, base_mass=0.0, weights=mass_weights)
        if isinstance(com_lo, str) or isinstance(com_hi, str):
            com_lo, com_hi = _geometry_com_boxes(cad, self.groups, com_lo, com_hi, com_margin)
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

    def _init_parameter_correction(self, cad) -> None:
        """Bodies of positive CAD mass: CAD parameters, pseudo-inertia square roots, neutral placements."""
        import pinocchio as pin

        model, data = cad.model, cad.new_data()
        pin.forwardKinematics(model, data, cad.neutral())
        for k, g in enumerate(self.groups):
            for j in g["joint_ids"]:
                if model.inertias[j].mass > 0:
                    self.bodies.append({"name": model.names[j], "joint_id": j, "group": k, "chain": g["chain"],
                                        "shared": g["shared"] and self.share_bodies})
        if not self.bodies:
            raise ConfigError(f"{cad.name}: no body of positive mass to correct")
        params = cad.inertial_parameters()[[b["joint_id"] - 1 for b in self.bodies]]
        self.register_buffer("pi_cad", torch.as_tensor(params, dtype=torch.float64))
        self.register_buffer("sqrt_cad", torch.as_tensor(_sqrt_psd(pseudo_inertia(params)), dtype=torch.float64))
        rot = np.stack([data.oMi[b["joint_id"]].rotation for b in self.bodies])
        pos = np.stack([data.oMi[b["joint_id"]].translation for b in self.bodies])
        self.register_buffer("rot_neutral", torch.as_tensor(rot, dtype=torch.float64))
        self.register_buffer("pos_neutral", torch.as_tensor(pos, dtype=torch.float64))
        self.register_buffer("body_group", torch.as_tensor([b["group"] for b in self.bodies], dtype=torch.int64))
        for b in self.bodies:
            if not b["shared"]:
                self.own_theta[_key(b["name"])] = nn.Parameter(torch.zeros(10, dtype=torch.float64))

    @property
    def armature(self) -> torch.Tensor | None:
        """(n_actuated,) learned armature (kg·m², ≥ 0, added to the CAD's), or None."""
        return None if self.armature_raw is None else nn.functional.softplus(self.armature_raw)


def _key(name: str) -> str:
    """A ParameterDict key for a group name (no dots)."""
    return name.replace(".", "_")


def _per_robot(value, cads, what: str):
    """A setting given once (one robot) or as a dict robot name -> value."""
    names = [c.name for c in cads]
    if isinstance(value, str):  # a named rule (e.g. com_lo="geometry") applies to every robot
        return {n: value for n in names}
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
    com_lo, com_hi : "geometry", (G, 3) (or dict robot -> (G, 3)) or None
        CoM boxes (m, base frame, at the neutral configuration) per group (base first) for the projection.
        ``"geometry"`` (default): from the groups' link collision geometry and CAD CoMs, grown by
        ``com_margin`` (:func:`~hybrid_felan.robots.geometry.group_com_boxes`). With
        ``correction="parameters"`` a group whose CoM leaves its box has all its bodies moved back with the
        projected CoM; with ``"mass"`` each group keeps its CAD CoM, which the box contains.
    com_margin : float, m
        Growth of the geometry boxes on every side.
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
    correction : {"parameters", "mass"}
        Per-body consistent parameter corrections (default; ``mass_grouping`` is then unused: the
        projection groups are the trunk and the chains) or one mass scale per group. On b1_z1 data of a
        perturbed true robot (4096 random states, 80 epochs; ``tools/benchmarks/hybrid_parameters.py``): held-out
        nMSE 0.00013 % against 0.36 % for ``"mass"``, 3.2 % for modular FeLaN and 6.8 % for CAD.
    parameter_prior : float
        Weight of ``mean θ²`` (``correction="parameters"``).
    armature : bool or None
        Learn a per-joint armature (None: with ``correction="parameters"`` only).
    armature_init : float, kg·m²
        Initial learned armature (added to the CAD's).
    chain_mass_prior : float
        Weight of ``Σ_robots mean_k ((m̂_k − m_k^CAD)/m_k^CAD)²`` over the projection groups (trunk, chains)
        (``correction="parameters"``): relative, so mass the torques cannot place (trunk versus a chain's
        first body at its joint) goes to the heavy trunk rather than into the chains.
    share_bodies : bool
        With several robots and ``correction="parameters"``: one body correction per chain body name for
        all robots (True: the robots' chains are the same hardware) or one per robot (False: physically
        different robots of one model, e.g. two quadrupeds, only the residual networks shared).
    """

    def __init__(self, cads, *, width: int = 16, depth: int = 2, activation: str = "softplus",
                 residual: bool = True, residual_scale: float = 0.1, friction: bool = True,
                 total_mass=None, m_min_fraction: float = 0.2, com_lo="geometry", com_hi="geometry", mass_weights=None,
                 mass_grouping: str = "body", mass_prior: float = 1e-2, seed: int = 0,
                 correction: str = "parameters", parameter_prior: float = 1e-3, armature=None,
                 armature_init: float = 1e-3, chain_mass_prior: float = 1e-3, share_bodies: bool = True,
                 com_margin: float = 0.02):
        super().__init__()
        if not chain_mass_prior >= 0:
            raise ConfigError(f"chain_mass_prior must be >= 0, got {chain_mass_prior!r}")
        self.chain_mass_prior = float(chain_mass_prior)
        if correction not in CORRECTIONS:
            raise unknown_name_error("correction", correction, CORRECTIONS, ConfigError)
        if not parameter_prior >= 0:
            raise ConfigError(f"parameter_prior must be >= 0, got {parameter_prior!r}")
        if not armature_init > 0:
            raise ConfigError(f"armature_init must be > 0, got {armature_init!r}")
        self.correction = correction
        self.parameter_prior = float(parameter_prior)
        learn_armature = (correction == "parameters") if armature is None else bool(armature)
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
        if correction == "parameters":
            shared = {}
        self.mass_delta = nn.ParameterDict({
            _key(name): nn.Parameter(torch.zeros((), dtype=torch.float64)) for name in shared})
        tm = _per_robot(total_mass, cads, "total_mass")
        lo = _per_robot(com_lo, cads, "com_lo")
        hi = _per_robot(com_hi, cads, "com_hi")
        mw = _per_robot(mass_weights, cads, "mass_weights")
        self.robots = nn.ModuleDict({
            c.name: _HybridRobot(c, residual=self.residual, residual_scale=residual_scale, friction=friction,
                                 total_mass=tm[c.name], m_min_fraction=m_min_fraction, com_lo=lo[c.name],
                                 com_hi=hi[c.name], mass_weights=mw[c.name], grouping=mass_grouping, gen=gen,
                                 correction=correction, armature=learn_armature, armature_init=armature_init,
                                 share_bodies=share_bodies, com_margin=com_margin)
            for c in cads})
        # body corrections shared by name (chain bodies); the trunk's are per robot (``own_theta``)
        self.body_theta = nn.ParameterDict()
        for part in self.robots.values():
            for b in part.bodies:
                if b["shared"] and _key(b["name"]) not in self.body_theta:
                    self.body_theta[_key(b["name"])] = nn.Parameter(torch.zeros(10, dtype=torch.float64))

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
        if self.correction == "parameters":
            _, m, h = self.corrected_parameters(robot)
            return m, h
        delta = torch.stack([self.mass_delta[_key(g["name"])] if g["shared"] else p.own_delta[_key(g["name"])]
                             for g in p.groups])
        m_raw = p.m_cad * (1.0 + delta)
        h_raw = (1.0 + delta)[:, None] * p.h_cad_neutral
        m, h = p.projection(m_raw[None], h_raw[None], lo=p.com_lo, hi=p.com_hi)
        return m[0], h[0]

    def body_theta_of(self, robot: str) -> torch.Tensor:
        """(n_b, 10) relative log-Cholesky coordinates of ``robot``'s corrected bodies (0 = CAD)."""
        p = self.part(robot)
        return torch.stack([self.body_theta[_key(b["name"])] if b["shared"] else p.own_theta[_key(b["name"])]
                            for b in p.bodies])

    def corrected_parameters(self, robot: str, theta: torch.Tensor | None = None
                             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Corrected body parameters ``π̂`` (n_b, 10), projected group masses (G,) and neutral first moments.

        ``π_b(θ_b)`` (:func:`body_parameters`, consistent) are summed per group (trunk, chains) into a mass
        and a first moment at the neutral configuration (base frame), projected by the consistency QP, and
        each group's bodies are scaled by ``m̂_k / m_k(θ)`` (a scaled consistent body stays consistent).
        Gradients flow through the QP to ``θ``. Bodies: ``part(robot).bodies`` (positive CAD mass).
        ``theta`` (n_b, 10) replaces the module's own coordinates (for Jacobians).
        """
        p = self.part(robot)
        pi = body_parameters(self.body_theta_of(robot) if theta is None else theta, p.sqrt_cad)
        m_b, h_b = pi[:, 0], pi[:, 1:4]
        h_world = torch.einsum("bij,bj->bi", p.rot_neutral, h_b) + p.pos_neutral * m_b[:, None]
        G = len(p.groups)
        m_raw = torch.zeros(G, dtype=pi.dtype).index_add(0, p.body_group, m_b)
        h_raw = torch.zeros(G, 3, dtype=pi.dtype).index_add(0, p.body_group, h_world)
        if p.com_lo is None and p.com_hi is None:
            m, h = p.projection(m_raw[None], h_raw[None])
            scale = m[0] / m_raw
            return scale[p.body_group][:, None] * pi, m[0], h[0]
        # masses first (scaling keeps each group's CoM), then the CoM boxes: the groups' bodies move with
        # the projected group CoM, so the corrected bodies have exactly the projected masses and moments
        m1, _ = p.projection(m_raw[None], h_raw[None])
        m, h = p.projection(m1, (m1[0] / m_raw)[None, :, None] * h_raw[None], lo=p.com_lo, hi=p.com_hi)
        m, h = m[0], h[0]
        scaled = (m / m_raw)[p.body_group][:, None] * pi
        shift = (h / m[:, None] - h_raw / m_raw[:, None])[p.body_group]  # base frame, neutral configuration
        if not bool((shift != 0).any()):
            return scaled, m, h
        return _translate_bodies(scaled, torch.einsum("bji,bj->bi", p.rot_neutral, shift)), m, h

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
            if self.correction == "parameters":
                rigid = self.rigid_parameter_forces(name, batch["cad_rnea"][rows][..., :p.nv],
                                                    batch["Y"][rows], a)
            else:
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
        if self.correction == "parameters":
            thetas = list(self.body_theta.values()) + [t for p in self.robots.values() for t in p.own_theta.values()]
            prior = torch.stack(thetas).pow(2).mean().to(torque.dtype)
            logs["parameter_prior"] = float(prior.detach())
            total = torque + self.parameter_prior * prior
            if self.chain_mass_prior > 0:
                mp = sum(((self.corrected_parameters(n)[1] - p.m_cad) / p.m_cad).pow(2).mean()
                         for n, p in self.robots.items()).to(torque.dtype)
                logs["chain_mass_prior"] = float(mp.detach())
                total = total + self.chain_mass_prior * mp
            return total, logs
        if self.mass_prior > 0:
            deltas = list(self.mass_delta.values()) + [d for p in self.robots.values() for d in p.own_delta.values()]
            prior = torch.stack(deltas).pow(2).mean().to(torque.dtype)
            logs["mass_prior"] = float(prior.detach())
            return torque + self.mass_prior * prior, logs
        return torque, logs

    def rigid_parameter_forces(self, robot: str, cad_rnea: torch.Tensor, Y: torch.Tensor,
                               a: torch.Tensor) -> torch.Tensor:
        """``rnea_CAD + Y (π̂ − π_CAD) + Δa·q̈`` (B, nv): the corrected rigid-body forces (+ learned armature).

        ``Y`` (B, nv', ≥10·n_b) is the regressor restricted to the corrected bodies (padded rows/columns
        allowed); by linearity ``rnea_CAD + Y(π̂ − π_CAD)`` is the RNEA of the corrected robot.
        """
        p = self.part(robot)
        dpi = (self.corrected_parameters(robot)[0] - p.pi_cad).reshape(-1).to(cad_rnea.dtype)
        out = cad_rnea + torch.einsum("bnp,p->bn", Y[:, :p.nv, :dpi.numel()].to(cad_rnea.dtype), dpi)
        if p.armature_raw is not None:
            arm = p.armature.to(a.dtype) * a[..., p.n_base:]
            out = out + torch.cat([torch.zeros_like(a[..., :p.n_base]), arm], -1)
        return out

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
    com_hi, com_margin, mass_weights, mass_grouping, mass_prior, seed, correction, parameter_prior, armature,
    armature_init
        See :class:`HybridNetwork`.
    warm_start : bool
        With ``correction="parameters"``: fit the rigid-body corrections, armature and friction by a few
        Levenberg–Marquardt steps before training (``_hybrid_warm_start``); its losses are ``warm_start_``.
    training : TrainingConfig, optional
    """

    family = "hybrid"

    def __init__(self, cads, *, width: int = 16, depth: int = 2, activation: str = "softplus",
                 residual: bool = True, residual_scale: float = 0.1, friction: bool = True,
                 total_mass=None, m_min_fraction: float = 0.2, com_lo="geometry", com_hi="geometry",
                 mass_weights=None, mass_grouping: str = "body", mass_prior: float = 1e-2, seed: int = 0,
                 training=None, freeze_chains: Sequence[str] = (), correction: str = "parameters",
                 parameter_prior: float = 1e-3, armature=None, armature_init: float = 1e-3,
                 warm_start: bool = True, chain_mass_prior: float = 1e-3, share_bodies: bool = True,
                 com_margin: float = 0.02):
        self.robots = (cads,) if hasattr(cads, "floating_base") else tuple(cads)
        self.com_margin = com_margin
        self.share_bodies = bool(share_bodies)
        self.chain_mass_prior = chain_mass_prior
        self.warm_start = bool(warm_start)
        self.correction, self.parameter_prior = correction, parameter_prior
        self.armature, self.armature_init = armature, armature_init
        self.freeze_chains = tuple(freeze_chains or ())
        self.mass_grouping, self.mass_prior = mass_grouping, mass_prior
        self.width, self.depth, self.activation = width, depth, activation
        self.residual, self.residual_scale, self.friction = residual, residual_scale, friction
        self.total_mass, self.m_min_fraction = total_mass, m_min_fraction
        self.com_lo, self.com_hi, self.mass_weights = com_lo, com_hi, mass_weights
        self.seed, self.training = seed, training
        self.module_ = self._build_module()
        self._group_robots = ({} if correction == "parameters" else
                              {r.name: group_prior_robots(r, self.module_.part(r.name).groups) for r in self.robots})
        for name in self.freeze_chains:
            if name not in self.module_.chain_names:
                raise unknown_name_error("chain", name, self.module_.chain_names, ConfigError)
            if self.module_.nets is not None:
                for p in self.module_.nets[name].parameters():
                    p.requires_grad_(False)
            for key in self._shared_keys(name):
                self._shared_dict()[1][key].requires_grad_(False)

    def _shared_dict(self):
        """(state-dict prefix, ParameterDict) of the chain corrections shared by name."""
        if self.module_.correction == "parameters":
            return "body_theta", self.module_.body_theta
        return "mass_delta", self.module_.mass_delta

    def _shared_keys(self, chain: str) -> list[str]:
        """Keys of the shared corrections (mass groups, or bodies with ``correction="parameters"``) of ``chain``."""
        keys = []
        for part in self.module_.robots.values():
            items = part.bodies if self.module_.correction == "parameters" else part.groups
            for g in items:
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
        state = self._source_state(source, HybridModel)
        m = self.module_
        prefix_c, shared = self._shared_dict()
        copied = []
        for name in (m.chain_names if chains is None else tuple(chains)):
            keys = self._shared_keys(name)
            if not keys or any(f"{prefix_c}.{k}" not in state for k in keys):
                if chains is not None:
                    raise ConfigError(f"source has no chain {name!r} (with the same mass groups)")
                continue
            with torch.no_grad():
                for k in keys:
                    shared[k].copy_(state[f"{prefix_c}.{k}"])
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
            if x is None or isinstance(x, (int, float, str)):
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
                "freeze_chains": list(self.freeze_chains), "correction": self.correction,
                "parameter_prior": self.parameter_prior, "armature": self.armature,
                "armature_init": self.armature_init, "warm_start": self.warm_start,
                "share_bodies": self.share_bodies, "com_margin": self.com_margin,
                "chain_mass_prior": self.chain_mass_prior}

    def _build_module(self) -> HybridNetwork:
        return HybridNetwork(self.robots, width=self.width, depth=self.depth, activation=self.activation,
                             residual=self.residual, residual_scale=self.residual_scale, friction=self.friction,
                             total_mass=self.total_mass, m_min_fraction=self.m_min_fraction, com_lo=self.com_lo,
                             com_hi=self.com_hi, mass_weights=self.mass_weights,
                             mass_grouping=self.mass_grouping, mass_prior=self.mass_prior, seed=self.seed,
                             correction=self.correction, parameter_prior=self.parameter_prior,
                             armature=self.armature, armature_init=self.armature_init,
                             chain_mass_prior=self.chain_mass_prior, share_bodies=self.share_bodies,
                             com_margin=self.com_margin)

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
        if self.module_.correction == "parameters":
            return self._parameter_prior_terms(cad, q, v, a, split=split)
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

    def _parameter_prior_terms(self, cad, q, v, a, *, split: bool) -> dict:
        """``correction="parameters"``: the corrected robot's split terms, or ``cad_rnea`` and the regressor
        ``Y`` (N, nv, 10·n_b) of the corrected bodies (float32: it multiplies the small correction only)."""
        if split:
            r = self.corrected_robot(cad.name)
            g = r.gravity(q)
            nle = r.nonlinear_effects(q, v)
            return {"inertial": torch.as_tensor(r.rnea(q, v, a) - nle), "coriolis": torch.as_tensor(nle - g),
                    "gravity": torch.as_tensor(g)}
        cols = np.concatenate([np.arange(10 * (b["joint_id"] - 1), 10 * b["joint_id"])
                               for b in self.module_.part(cad.name).bodies])
        n = len(q)
        Y = np.empty((n, cad.nv, cols.size), dtype=np.float32)
        for s in range(0, n, 2048):
            Y[s:s + 2048] = cad.regressor(q[s:s + 2048], v[s:s + 2048], a[s:s + 2048])[..., cols]
        return {"cad_rnea": torch.as_tensor(cad.rnea(q, v, a)), "Y": torch.as_tensor(Y)}

    def corrected_robot(self, robot: str | None = None):
        """The CAD robot with the corrected (projected) body parameters and the learned armature baked in.

        ``correction="parameters"``: ``π̂`` of every corrected body; ``"mass"``: each group's bodies scaled.
        The armature is the CAD's plus the learned one (when learned).
        """
        cad = self._cad(robot, self.robots[0].nq if robot is None and len(self.robots) == 1 else None)
        m = self.module_
        p = m.part(cad.name)
        if m.correction == "parameters":
            with torch.no_grad():
                pi = m.corrected_parameters(cad.name)[0].detach().numpy()
            params = cad.inertial_parameters()
            params[[b["joint_id"] - 1 for b in p.bodies]] = pi
            r = cad.with_inertial_parameters(params, name=cad.name)
        else:
            r = scaled_robot(cad, self._joint_scales(cad.name))
        if p.armature_raw is not None:
            with torch.no_grad():
                arm = p.armature.detach().numpy()
            r = r.with_armature(cad.armature + arm, name=cad.name)
        return r

    def tensors(self, data) -> dict:
        """Training tensors (padded to the largest robot): ``q, v, a``, the generalised-force target
        ``tau``, the prior ``cad_rnea`` (N, nv) and ``chain_rnea`` (N, K, nv), ``robot`` and ``trajectory``."""
        from ..data.dataset import DatasetCollection
        from .metrics import generalized_force_target

        parts = data.parts if isinstance(data, DatasetCollection) else (data,)
        nq = max(r.nq for r in self.robots)
        nv = max(r.nv for r in self.robots)
        K = max(len(p.groups) for p in self.module_.robots.values())
        P = max(10 * len(p.bodies) for p in self.module_.robots.values())
        by_params = self.module_.correction == "parameters"
        cols = {k: [] for k in ("q", "v", "a", "tau", "cad_rnea", "robot", "trajectory")}
        cols["Y" if by_params else "chain_rnea"] = []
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
            if by_params:
                Y = prior["Y"].numpy()
                cols["Y"].append(np.pad(Y, ((0, 0), (0, nv - Y.shape[1]), (0, P - Y.shape[2]))))
            else:
                cr = prior["chain_rnea"].detach().numpy()
                cols["chain_rnea"].append(np.pad(cr, ((0, 0), (0, K - cr.shape[1]), (0, nv - cr.shape[2]))))
            cols["robot"].append(np.full(len(part), names.index(part.robot)))
            traj = np.asarray(part.trajectory, dtype=np.int64)
            cols["trajectory"].append(traj + offset)
            offset += int(traj.max()) + 1
        out = {k: torch.as_tensor(np.concatenate(v), dtype=torch.float64) for k, v in cols.items()
               if k not in ("robot", "trajectory", "Y")}
        if by_params:
            out["Y"] = torch.as_tensor(np.concatenate(cols["Y"]))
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
        self.warm_start_ = None
        if self.warm_start and m.correction == "parameters":
            from ._hybrid_warm_start import warm_start_rigid
            from .training import TrainingConfig, split_tensors_by_trajectory

            config = self.training if self.training is not None else TrainingConfig()
            if val is None and getattr(config, "val_fraction", 0) > 0:
                # the split train() would make (same function, same seed): the warm start sees no validation row
                train_data, val = split_tensors_by_trajectory(train_data, config.val_fraction, seed=config.seed)
            self.warm_start_ = warm_start_rigid(m, train_data, seed=self.seed)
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
        if self.module_.correction == "parameters":
            out = self._parameter_prior_terms(self._cad(self._eval_robot), q, v, a, split=True)
            res = self.module_.residual_terms(self._eval_robot, torch.as_tensor(q), torch.as_tensor(v),
                                              torch.as_tensor(a), create_graph=False)
            return {"inertial": out["inertial"] + res["inertial"], "coriolis": out["coriolis"] + res["coriolis"],
                    "gravity": out["gravity"],
                    "friction": self.module_.joint_friction(self._eval_robot, torch.as_tensor(v))}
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
        H = self.corrected_robot(cad.name).mass_matrix(q)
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
        cad = self.corrected_robot(r.name).chain_inertia(qb)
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
        corrected = self.corrected_robot(r.name)
        params = corrected.inertial_parameters()
        if p.armature_raw is not None:  # the evaluator keeps its robot's armature (and saves it)
            r = r.with_armature(corrected.armature, name=r.name)
        with torch.no_grad():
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
