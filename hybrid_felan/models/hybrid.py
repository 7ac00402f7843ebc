"""The hybrid model: Pinocchio's CAD dynamics as the prior, consistent body corrections, chain residuals.

Generalised forces (floating or fixed base)::

    τ̂ = rnea_CAD(q, ν, ν̇) + Y(q, ν, ν̇)(π̂ − π_CAD) + Δa·q̈              (corrected rigid body + armature)
        + ΔH(q) ν̇ + ΔC(q, ν) ν + f_c tanh(q̇/v_s) + f_v q̇                (residual inertia, friction)
        + τ_heads(q_j, q̇_j)                                                (per-joint heads, off by default)

* ``π̂_b(θ_b)``: pseudo-inertia ``J_b = C_b L(θ_b) L(θ_b)ᵀ C_b`` (``C_b = J_b,CAD^{1/2}``, ``L`` lower
  triangular with diagonal ``exp θ``; :func:`body_parameters`) for every body of positive CAD mass:
  consistent by construction, ``θ = 0`` is CAD. ``Y`` is ``RobotModel.regressor`` restricted to those
  bodies, computed once per sample as data, so the prior term is linear in ``π̂``.
* The bodies' masses and neutral first moments, summed per group (the trunk, each chain), go through
  :class:`~hybrid_felan.models.consistency.ChainConsistencyProjection` (positive masses, the total mass when
  given, CoM boxes from the link geometry); each group's bodies are scaled and, when its CoM left its box,
  moved with the projected CoM, so the corrected bodies stay consistent and gradients pass the QP.
* ``ΔH = ΔLᵀΔL``, ``ΔL`` branch-sparse like FeLaN's: chain ``k``'s rows ``[0, ΔA_k, …, ΔL_k, …]`` from its
  network on ``q_k``; on a floating base the rows ``[0, ΔL_B]`` on the angular block. The linear columns are
  zero: the residual never changes the total mass or first moment (the QP's job). ``ΔC ν`` by one JVP and
  one reverse pass (:func:`~hybrid_felan.models.lagrangian.lagrangian_terms`).
* The training loss is the squared norm of :meth:`HybridNetwork.residuals` (torque rows over their scale,
  a ridge on ``θ``, a relative chain-mass prior); the Levenberg–Marquardt warm start runs
  ``scipy.optimize.least_squares`` on the same residuals (``_hybrid_warm_start``).
* The per-joint heads (:mod:`~hybrid_felan.models.joint_heads`, ``joint_heads``): a residual potential (a
  spring and a Fourier torque in each joint's own position), offsets, position-dependent friction; linear in
  their coefficients, which the warm start fits with the rigid part, with a ridge toward zero (``head_prior``).
  The potential and offsets are part of ``gravity`` in :meth:`HybridModel.decompose`, the position-dependent
  friction part of ``friction`` (``friction(v)`` of the ``Dynamics`` protocol, which has no ``q``, leaves it out).
* The sensor delay (``sensor_delay="estimate"``, off by default): a delay ``d`` estimated on the training data,
  the model fitted on the states advanced by it, kept only where the validation (or the estimate's residual curve)
  says it helps (:meth:`HybridModel._choose_sensor_delay`, ``selection_["terms"]["sensor_delay"]``). A kept ``d``
  (``sensor_delay_``, s) shifts the states the evaluation methods get to ``q + d q̇ + d²/2 q̈``, ``q̇ + d q̈``, ``q̈``
  (:func:`~hybrid_felan.models.export.hybrid.shift_states`; ``mass_matrix(q)`` and ``friction(v)`` unshifted).
* Evaluation runs Pinocchio on :meth:`HybridModel.corrected_robot` (``π̂`` and the armature baked in),
  equal to the training expression by linearity in the inertial parameters.

With ``residual=False``, ``friction=False`` and ``θ = 0`` the model is Pinocchio's CAD model. One model can
hold several robots: the residual networks are shared by chain name, the chain bodies' corrections by body
name (``share_bodies``); the trunk's correction, the projection, the base factor, armature and friction are
per robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from ..config import Config
from ..conventions import inv_softplus, pseudo_inertia
from ..errors import ConfigError, DatasetError, NotFittedError, RobotModelError, unknown_name_error
from ..robots.robot_model import ChainInertia
from .base import InverseDynamicsModel, TorqueDecomposition
from .joint_heads import HEAD_NAMES, JointHeads, joint_heads_torque
from .lagrangian import (
    ACTIVATIONS,
    MLP,
    JointFriction,
    TorchInverseDynamicsModel,
    friction_torch,
    lagrangian_terms,
    n_tril,
    row_scale,
    seeded_generator,
    stacked_forward,
    tril_from_vector,
)

__all__ = ["SENSOR_DELAY_MODES", "DELAY_SIGNIFICANCE", "HybridSettings", "HybridNetwork", "HybridModel",
           "RigidCorrection", "MassGroup", "CorrectedBody", "mass_groups", "group_neutral_moments", "residual_layout", "body_parameters",
           "parameters_from_pseudo_inertia"]


# ---------------------------------------------------------------------------------------------- settings
SENSOR_DELAY_MODES = ("none", "estimate")
"""Values of :attr:`HybridSettings.sensor_delay`."""

DELAY_SIGNIFICANCE = 0.01
"""Without validation trajectories a sensor delay is kept when the estimate's residual at it is at least this
fraction below its residual at zero delay (the noise alone lowers it by about one part in the number of equations)."""


def _frozen(value):
    """Lists and arrays as nested tuples of floats (mapping values too), so settings compare equal after JSON."""
    if isinstance(value, Mapping):
        return {str(k): _frozen(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return tuple(_frozen(v) for v in value)
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value


@dataclass(frozen=True)
class HybridSettings(Config):
    """Settings of :class:`HybridModel`, passed down whole to :class:`HybridNetwork`.

    Attributes
    ----------
    width, depth, activation : hidden width, hidden layers and activation of the chain residual networks
    residual : learn the residual inertia ``ΔH`` (False: rigid-body corrections and friction only)
    residual_scale : scale of the networks' initial output layer and of the initial base factor
    friction, armature : learn joint Coulomb + viscous friction / a per-joint armature ``Δa ≥ 0``
    armature_init : kg·m², initial ``Δa`` (added to the CAD armature)
    total_mass : kg, known total mass (a projection constraint), or a mapping robot name -> kg
    m_min_fraction : lower bound of each group's mass as a fraction of its CAD mass, in (0, 1)
    com_lo, com_hi : ``"geometry"`` (boxes from the link collision geometry grown by ``com_margin``), boxes
        (G, 3) m (base frame, neutral configuration, trunk first), a mapping robot -> boxes, or None
    com_margin : m
    mass_weights : (G,) projection weights of the group masses (or a mapping robot -> weights); None: ones
    parameter_prior : weight of ``mean θ²`` (keeps what the torques cannot identify at CAD)
    chain_mass_prior : weight of ``Σ_robots mean_k ((m̂_k − m_k,CAD)/m_k,CAD)²``: mass the torques cannot place
        (the trunk versus a chain's first body) goes to the heavy trunk
    share_bodies : several robots: one correction per chain-body name (same hardware) or one per robot
    levenberg_marquardt : fit ``θ``, armature and friction by ``scipy.optimize.least_squares`` on the
        model's residuals before Adam (Adam alone reaches them slowly and less exactly)
    lm_iterations, lm_samples : its Jacobian evaluations at most, and the rows it uses (seeded subset)
    joint_heads : per-joint heads that are on, a subset of ``("potential", "offset", "position_friction")``
    head_harmonics : harmonics of the potential and position-dependent friction heads
    head_prior : weight of the mean squared head coefficient (keeps a head at zero unless the torques need it)
    residual_prior : weight of the mean squared output-layer weight of the residual networks (a prior toward
        ``ΔH = 0``: the residual inertia stays small unless the torques need it)
    holdout_fraction : when training has no validation set (``val_fraction`` 0, no ``val_data``), this fraction of
        the training trajectories (whole ones) is held out for validation: early stopping, the best epoch and the
        selection of terms; nothing is held out when it would be less than one trajectory (a quarter: fewer than
        four trajectories, where one held out would cost a third or half of the data) or with 0
    select_terms : after training, keep the residual networks and each joint head only where they lower the
        validation loss against the same model with that term switched off (:attr:`HybridModel.selection_`)
    sensor_delay : ``"none"`` or ``"estimate"``: estimate the sensor delay ``d`` from the training data
        (:func:`~hybrid_felan.data.delay.estimate_sensor_delay` with the heads' harmonics when heads are on), fit
        on the states advanced by it (:func:`~hybrid_felan.data.delay.advance_states`) and keep it only where it
        earns its place (see :meth:`HybridModel._choose_sensor_delay`); a kept delay shifts the states given to
        the evaluation methods (:func:`~hybrid_felan.models.export.hybrid.shift_states`)
    max_sensor_delay : s, the estimate's grid spans ``[0, max_sensor_delay]`` (step a tenth of it)
    freeze_chains : chains whose networks and body corrections are not trained
    chains_from : folder of a saved hybrid whose networks and body corrections initialise the common chains
    seed : weight initialisation and the warm start's subset
    """

    config_name = "hybrid settings"

    width: int = 16
    depth: int = 2
    activation: str = "softplus"
    residual: bool = True
    residual_scale: float = 0.1
    friction: bool = True
    armature: bool = True
    armature_init: float = 1e-3
    total_mass: Any = None
    m_min_fraction: float = 0.2
    com_lo: Any = "geometry"
    com_hi: Any = "geometry"
    com_margin: float = 0.02
    mass_weights: Any = None
    parameter_prior: float = 1e-3
    chain_mass_prior: float = 1e-3
    share_bodies: bool = True
    levenberg_marquardt: bool = True
    lm_iterations: int = 25
    lm_samples: int = 4096
    joint_heads: tuple[str, ...] = ()
    head_harmonics: int = 3
    head_prior: float = 1e-3
    residual_prior: float = 0.0
    holdout_fraction: float = 0.25
    select_terms: bool = True
    sensor_delay: str = "none"
    max_sensor_delay: float = 0.02
    freeze_chains: tuple[str, ...] = ()
    chains_from: str | None = None
    seed: int = 0

    def __post_init__(self):
        for name in ("total_mass", "com_lo", "com_hi", "mass_weights"):  # JSON lists and arrays -> tuples
            object.__setattr__(self, name, _frozen(getattr(self, name)))

        def need(ok: bool, name: str, what: str):
            if not ok:
                raise ConfigError(f"hybrid setting {name!r} must be {what}, got {getattr(self, name)!r}")

        def is_int(x):
            return isinstance(x, (int, np.integer)) and not isinstance(x, bool)

        def is_num(x):
            return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)

        need(is_int(self.width) and self.width >= 1, "width", "an integer >= 1")
        need(is_int(self.depth) and self.depth >= 0, "depth", "an integer >= 0")
        if self.activation not in ACTIVATIONS:
            raise unknown_name_error("activation", self.activation, ACTIVATIONS, ConfigError)
        for name in ("residual", "friction", "armature", "share_bodies", "levenberg_marquardt"):
            need(isinstance(getattr(self, name), bool), name, "a bool")
        need(is_num(self.residual_scale) and self.residual_scale > 0, "residual_scale", "a number > 0")
        need(is_num(self.armature_init) and self.armature_init > 0, "armature_init", "a number > 0")
        need(is_num(self.m_min_fraction) and 0 < self.m_min_fraction < 1, "m_min_fraction", "a number in (0, 1)")
        need(is_num(self.com_margin) and self.com_margin >= 0, "com_margin", "a number >= 0")
        need(is_num(self.parameter_prior) and self.parameter_prior >= 0, "parameter_prior", "a number >= 0")
        need(is_num(self.chain_mass_prior) and self.chain_mass_prior >= 0, "chain_mass_prior", "a number >= 0")
        need(is_int(self.lm_iterations) and self.lm_iterations >= 1, "lm_iterations", "an integer >= 1")
        need(is_int(self.lm_samples) and self.lm_samples >= 1, "lm_samples", "an integer >= 1")
        need(is_int(self.seed), "seed", "an integer")
        need(isinstance(self.joint_heads, (tuple, list)) and all(isinstance(h, str) for h in self.joint_heads),
             "joint_heads", f"a list of head names from {list(HEAD_NAMES)}")
        object.__setattr__(self, "joint_heads", tuple(self.joint_heads))
        unknown = sorted(set(self.joint_heads) - set(HEAD_NAMES))
        if unknown:
            raise ConfigError(f"hybrid setting 'joint_heads' names unknown heads {unknown}; heads: "
                              f"{', '.join(HEAD_NAMES)}")
        need(is_int(self.head_harmonics) and self.head_harmonics >= 1, "head_harmonics", "an integer >= 1")
        need(is_num(self.head_prior) and self.head_prior >= 0, "head_prior", "a number >= 0")
        need(is_num(self.residual_prior) and self.residual_prior >= 0, "residual_prior", "a number >= 0")
        need(is_num(self.holdout_fraction) and 0 <= self.holdout_fraction < 1, "holdout_fraction",
             "a number in [0, 1)")
        need(isinstance(self.select_terms, bool), "select_terms", "a bool")
        if self.sensor_delay not in SENSOR_DELAY_MODES:
            raise unknown_name_error("sensor_delay", self.sensor_delay, SENSOR_DELAY_MODES, ConfigError)
        need(is_num(self.max_sensor_delay) and math.isfinite(self.max_sensor_delay) and self.max_sensor_delay > 0,
             "max_sensor_delay", "a finite number > 0 (s)")
        need(self.total_mass is None or isinstance(self.total_mass, Mapping)
             or (is_num(self.total_mass) and self.total_mass > 0), "total_mass",
             "None, a mass > 0 kg or a mapping robot -> kg")
        for name in ("com_lo", "com_hi"):
            value = getattr(self, name)
            need(not isinstance(value, str) or value == "geometry", name, "'geometry', boxes, a mapping or None")
        if (self.com_lo == "geometry") != (self.com_hi == "geometry"):
            raise ConfigError(f"com_lo and com_hi must both be 'geometry' (or boxes / None), got {self.com_lo!r}, "
                              f"{self.com_hi!r}")
        need(isinstance(self.freeze_chains, (tuple, list)) and all(isinstance(c, str) for c in self.freeze_chains),
             "freeze_chains", "a list of chain names")
        object.__setattr__(self, "freeze_chains", tuple(self.freeze_chains))
        need(self.chains_from is None or isinstance(self.chains_from, (str, Path)), "chains_from", "None or a folder")
        if self.chains_from is not None:
            object.__setattr__(self, "chains_from", str(self.chains_from))

    def per_robot(self, name: str, robots: tuple[str, ...]):
        """``total_mass``, ``com_lo``, ``com_hi``, ``mass_weights`` of robot ``name`` (a value given once applies
        to a single robot, a mapping by robot name to several)."""
        out = []
        for field in ("total_mass", "com_lo", "com_hi", "mass_weights"):
            value = getattr(self, field)
            if isinstance(value, Mapping):
                unknown = sorted(set(value) - set(robots))
                if unknown:
                    raise ConfigError(f"hybrid setting {field!r} names unknown robots {unknown}; "
                                      f"robots: {list(robots)}")
                value = value.get(name)
            elif value is not None and not isinstance(value, str) and len(robots) > 1:
                raise ConfigError(f"hybrid setting {field!r} must be a mapping robot name -> value for a model of "
                                  f"several robots {list(robots)}")
            out.append(value)
        return tuple(out)


# ---------------------------------------------------------------------------------------------- structure
@dataclass(frozen=True)
class MassGroup:
    """A group of bodies whose summed mass and first moment the projection keeps consistent.

    Attributes
    ----------
    name : the chain's name (``"base"`` for the trunk)
    joint_ids : Pinocchio joint (= body) ids
    shared : corrections shared by name across robots (False for the trunk)
    """

    name: str
    joint_ids: tuple[int, ...]
    shared: bool


@dataclass(frozen=True)
class CorrectedBody:
    """A body of positive CAD mass with its own consistent correction ``θ`` (10 coordinates).

    Attributes
    ----------
    name, joint_id : Pinocchio body name and joint id
    group : index of its :class:`MassGroup`
    chain : its chain's name
    parameter : state-dict name of its ``θ`` in :class:`HybridNetwork`
    """

    name: str
    joint_id: int
    group: int
    chain: str
    parameter: str


def mass_groups(cad) -> list[MassGroup]:
    """The trunk (floating base) and each chain of ``cad`` as mass groups, trunk first."""
    return [MassGroup(c.name, tuple(c.joint_ids), c.name != "base") for c in cad.all_chains]


def group_neutral_moments(cad, groups) -> tuple[np.ndarray, np.ndarray]:
    """CAD mass (G,) kg and first moment at the neutral configuration (G, 3) kg·m (base frame) per group."""
    import pinocchio as pin

    model, data = cad.model, cad.new_data()
    pin.forwardKinematics(model, data, cad.neutral())
    m = np.zeros(len(groups))
    h = np.zeros((len(groups), 3))
    for k, g in enumerate(groups):
        for j in g.joint_ids:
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
    return [{"name": c.name, "nv": c.nv, "v_slice": c.v_slice,
             "j_slice": slice(c.v_slice.start - nb, c.v_slice.stop - nb),
             "n_out": n_tril(c.nv) + (3 * c.nv if cad.floating_base else 0)} for c in cad.chains]


# ---------------------------------------------------------------------------------------------- body maths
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
    """Consistent body parameters (..., 10) from relative log-Cholesky coordinates ``θ`` (..., 10).

    ``J(θ) = C L(θ) L(θ)ᵀ C`` with ``C = J_CAD^{1/2}`` (``sqrt_cad``, (..., 4, 4)) and ``L`` lower triangular,
    diagonal ``exp(θ[:4])``, strict lower triangle ``θ[4:]``: ``J(θ) ⪰ 0`` for every θ and ``θ = 0`` gives the
    CAD body. Dimensionless, so one learning rate and one ridge weight fit bodies of any size.
    """
    L = tril_from_vector(theta, 4, diag=torch.exp)
    CL = sqrt_cad.to(theta.dtype) @ L
    return parameters_from_pseudo_inertia(CL @ CL.transpose(-1, -2))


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


def _key(name: str) -> str:
    """A ParameterDict key for a body name (no dots)."""
    return name.replace(".", "_")


@dataclass(frozen=True)
class RigidCorrection:
    """The rigid-body state of every robot of a :class:`HybridNetwork` (what the warm start varies).

    Attributes
    ----------
    theta : state-dict name -> (10,) body coordinates (each shared one once)
    parameters : robot -> (n_b, 10) corrected body parameters ``π̂`` (projected)
    masses : robot -> (G,) projected group masses, kg
    armature : robot -> (n_actuated,) learned armature kg·m², or None
    coulomb, viscous : robot -> (n_actuated,) friction coefficients, or None
    heads : robot -> flat per-joint head coefficients (``JointHeads.flat``), or None
    """

    theta: dict
    parameters: dict
    masses: dict
    armature: dict
    coulomb: dict
    viscous: dict
    heads: dict

    _FIELDS = ("parameters", "masses", "armature", "coulomb", "viscous", "heads")

    def flatten(self, *, theta: bool = True) -> torch.Tensor:
        """Every tensor in one vector, θ last (the order :meth:`unflatten` reads); ``theta=False`` leaves θ out."""
        parts = [t.reshape(-1) for f in self._FIELDS for t in getattr(self, f).values() if t is not None]
        return torch.cat(parts + ([t.reshape(-1) for t in self.theta.values()] if theta else []))

    def unflatten(self, flat: torch.Tensor) -> "RigidCorrection":
        """A correction of this one's shapes filled from ``flat``."""
        pos = 0

        def take(t):
            nonlocal pos
            if t is None:
                return None
            out = flat[pos:pos + t.numel()].reshape(t.shape)
            pos += t.numel()
            return out

        fields = {f: {k: take(t) for k, t in getattr(self, f).items()} for f in self._FIELDS}
        return RigidCorrection(theta={k: take(t) for k, t in self.theta.items()}, **fields)


# ---------------------------------------------------------------------------------------------- torch module
class _HybridRobot(nn.Module):
    """Per-robot part of the hybrid: corrected bodies, projection, base residual factor, armature, friction."""

    def __init__(self, cad, settings: HybridSettings, *, robots: tuple[str, ...], gen: torch.Generator):
        super().__init__()
        from .consistency import ChainConsistencyProjection  # lazy: proxsuite

        self.name = cad.name
        self.floating = bool(cad.floating_base)
        self.nq, self.nv = cad.nq, cad.nv
        self.n_base = 6 if self.floating else 0
        self.layout = residual_layout(cad)
        self.chain_names = tuple(d["name"] for d in self.layout)
        self.groups = mass_groups(cad)
        self.group_names = tuple(g.name for g in self.groups)
        m_cad, _ = group_neutral_moments(cad, self.groups)
        self.register_buffer("m_cad", torch.as_tensor(m_cad, dtype=torch.float64))
        self.own_theta = nn.ParameterDict()
        self._init_bodies(cad, settings.share_bodies)
        total_mass, com_lo, com_hi, weights = settings.per_robot(cad.name, robots)
        self.projection = ChainConsistencyProjection(self.group_names, settings.m_min_fraction * m_cad,
                                                     total_mass=total_mass, base_mass=0.0, weights=weights)
        if com_lo == "geometry":
            com_lo, com_hi = self._geometry_boxes(cad, settings.com_margin)
        self.com_lo = None if com_lo is None else torch.as_tensor(np.asarray(com_lo, float))
        self.com_hi = None if com_hi is None else torch.as_tensor(np.asarray(com_hi, float))
        self.armature_raw = (nn.Parameter(torch.full((cad.n_actuated,), inv_softplus(settings.armature_init),
                                                     dtype=torch.float64)) if settings.armature else None)
        self.base_factor = None
        if settings.residual and self.floating:
            base = torch.zeros(6, dtype=torch.float64)
            base[:3] = settings.residual_scale * 0.1 * (torch.rand(3, generator=gen, dtype=torch.float64) + 0.5)
            self.base_factor = nn.Parameter(base)
        self.friction = JointFriction(cad.n_actuated) if settings.friction else None
        self.heads = (JointHeads(cad.n_actuated, settings.joint_heads, harmonics=settings.head_harmonics)
                      if settings.joint_heads else None)
        self.register_buffer("tau_scale", torch.ones(cad.nv, dtype=torch.float64))

    def _init_bodies(self, cad, share: bool) -> None:
        """Bodies of positive CAD mass: CAD parameters, pseudo-inertia square roots, neutral placements, θ."""
        import pinocchio as pin

        model, data = cad.model, cad.new_data()
        pin.forwardKinematics(model, data, cad.neutral())
        self.bodies: list[CorrectedBody] = []
        for k, g in enumerate(self.groups):
            for j in g.joint_ids:
                if model.inertias[j].mass > 0:
                    key = _key(model.names[j])
                    name = f"body_theta.{key}" if g.shared and share else f"robots.{cad.name}.own_theta.{key}"
                    self.bodies.append(CorrectedBody(model.names[j], j, k, g.name, name))
        if not self.bodies:
            raise ConfigError(f"{cad.name}: no body of positive mass to correct")
        params = cad.inertial_parameters()[[b.joint_id - 1 for b in self.bodies]]
        self.register_buffer("pi_cad", torch.as_tensor(params, dtype=torch.float64))
        self.register_buffer("sqrt_cad", torch.as_tensor(_sqrt_psd(pseudo_inertia(params)), dtype=torch.float64))
        rot = np.stack([data.oMi[b.joint_id].rotation for b in self.bodies])
        pos = np.stack([data.oMi[b.joint_id].translation for b in self.bodies])
        self.register_buffer("rot_neutral", torch.as_tensor(rot, dtype=torch.float64))
        self.register_buffer("pos_neutral", torch.as_tensor(pos, dtype=torch.float64))
        self.register_buffer("body_group", torch.as_tensor([b.group for b in self.bodies], dtype=torch.int64))
        for b in self.bodies:
            if b.parameter.startswith("robots."):
                self.own_theta[_key(b.name)] = nn.Parameter(torch.zeros(10, dtype=torch.float64))

    def _geometry_boxes(self, cad, margin: float):
        """Each group's CoM box from its bodies' collision geometry and CAD CoMs (neutral, base frame)."""
        from ..robots.geometry import group_com_boxes

        try:
            return group_com_boxes(cad, [g.joint_ids for g in self.groups], margin=margin)
        except RobotModelError as err:
            raise ConfigError(f"{cad.name}: no CoM boxes from the link geometry ({err}); set com_lo and com_hi "
                              "to None or to explicit boxes") from err


class HybridNetwork(nn.Module):
    """Torch module of the hybrid model (see the module docstring).

    Parameters
    ----------
    cads : sequence of RobotModel
        The CAD robots (chains shared by name must have the same number of joints).
    settings : HybridSettings
    """

    def __init__(self, cads, settings: HybridSettings):
        super().__init__()
        self.settings = settings
        cads = self._check_robots(tuple(cads))
        self.robot_names = tuple(c.name for c in cads)
        self.floating = cads[0].floating_base
        gen = seeded_generator(settings.seed)
        dims: dict[str, int] = {}
        for cad in cads:
            for d in residual_layout(cad):
                if dims.setdefault(d["name"], d["nv"]) != d["nv"]:
                    raise ConfigError(f"chain {d['name']!r} has {dims[d['name']]} joints in one robot and "
                                      f"{d['nv']} in {cad.name}: chains shared by name must match")
        self.chain_names = tuple(dims)
        self.nets = None
        if settings.residual:
            n_out = lambda n: n_tril(n) + (3 * n if self.floating else 0)  # noqa: E731
            self.nets = nn.ModuleDict({
                name: MLP(n, n_out(n), width=settings.width, depth=settings.depth, activation=settings.activation,
                          generator=gen, out_scale=settings.residual_scale) for name, n in dims.items()})
        self.robots = nn.ModuleDict({c.name: _HybridRobot(c, settings, robots=self.robot_names, gen=gen)
                                     for c in cads})
        self.body_theta = nn.ParameterDict()  # chain bodies shared by name; the others are ``own_theta``
        for part in self.robots.values():
            for b in part.bodies:
                key = b.parameter[len("body_theta."):]
                if b.parameter.startswith("body_theta.") and key not in self.body_theta:
                    self.body_theta[key] = nn.Parameter(torch.zeros(10, dtype=torch.float64))

    @staticmethod
    def _check_robots(cads: tuple) -> tuple:
        if not cads:
            raise ConfigError("the hybrid model needs at least one CAD robot")
        names = [c.name for c in cads]
        if len(set(names)) != len(names):
            raise ConfigError(f"robot names must be distinct, got {names}")
        if len({c.floating_base for c in cads}) != 1:
            raise ConfigError("the robots of one hybrid model must all be floating-base or all fixed-base")
        return cads

    def part(self, robot: str) -> _HybridRobot:
        if robot not in self.robots:
            raise unknown_name_error("robot", robot, self.robot_names, ConfigError)
        return self.robots[robot]

    def chain_parameter_names(self, chain: str) -> list[str]:
        """State-dict names of what chain ``chain`` shares across robots: its network and its bodies' θ."""
        if chain not in self.chain_names:
            raise unknown_name_error("chain", chain, self.chain_names, ConfigError)
        names = [] if self.nets is None else [f"nets.{chain}.{n}" for n, _ in self.nets[chain].named_parameters()]
        for part in self.robots.values():
            names += [b.parameter for b in part.bodies
                      if b.chain == chain and b.parameter.startswith("body_theta.") and b.parameter not in names]
        return names

    def theta_names(self) -> list[str]:
        """State-dict names of every body's θ, each shared one once."""
        return [f"body_theta.{k}" for k in self.body_theta] + [
            f"robots.{n}.own_theta.{k}" for n, p in self.robots.items() for k in p.own_theta]

    # -------------------------------------------------------------------------------------- rigid part
    def corrected_parameters(self, robot: str, theta: torch.Tensor | None = None
                             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Corrected body parameters ``π̂`` (n_b, 10), projected group masses (G,) and neutral first moments.

        ``π_b(θ_b)`` (:func:`body_parameters`) are summed per group into a mass and a neutral first moment
        (base frame), projected by the consistency QP (masses first, then the CoM boxes), and each group's
        bodies are scaled by ``m̂_k / m_k(θ)`` and moved with the projected CoM. Gradients flow through the QP.
        ``theta`` (n_b, 10) replaces the robot's own coordinates.
        """
        p = self.part(robot)
        if theta is None:
            params = dict(self.named_parameters())
            theta = torch.stack([params[b.parameter] for b in p.bodies])
        pi = body_parameters(theta, p.sqrt_cad)
        m_b, h_b = pi[:, 0], pi[:, 1:4]
        h_world = torch.einsum("bij,bj->bi", p.rot_neutral, h_b) + p.pos_neutral * m_b[:, None]
        G = len(p.groups)
        m_raw = torch.zeros(G, dtype=pi.dtype).index_add(0, p.body_group, m_b)
        h_raw = torch.zeros(G, 3, dtype=pi.dtype).index_add(0, p.body_group, h_world)
        if p.com_lo is None and p.com_hi is None:
            m, h = p.projection(m_raw[None], h_raw[None])
            return (m[0] / m_raw)[p.body_group][:, None] * pi, m[0], h[0]
        m1, _ = p.projection(m_raw[None], h_raw[None])
        m, h = p.projection(m1, (m1[0] / m_raw)[None, :, None] * h_raw[None], lo=p.com_lo, hi=p.com_hi)
        m, h = m[0], h[0]
        scaled = (m / m_raw)[p.body_group][:, None] * pi
        shift = (h / m[:, None] - h_raw / m_raw[:, None])[p.body_group]  # base frame, neutral configuration
        if not bool((shift != 0).any()):
            return scaled, m, h
        return _translate_bodies(scaled, torch.einsum("bji,bj->bi", p.rot_neutral, shift)), m, h

    def rigid_correction(self, values: Mapping[str, torch.Tensor] | None = None) -> RigidCorrection:
        """θ, ``π̂``, group masses, armature and friction of every robot; ``values`` (state-dict name ->
        tensor) replaces parameters (the warm start's Jacobian)."""
        params = dict(self.named_parameters())
        params.update(values or {})
        theta = {n: params[n] for n in self.theta_names()}
        out = {f: {} for f in RigidCorrection._FIELDS}
        soft = nn.functional.softplus
        for name, p in self.robots.items():
            pi, m, _ = self.corrected_parameters(name, torch.stack([theta[b.parameter] for b in p.bodies]))
            out["parameters"][name], out["masses"][name] = pi, m
            out["armature"][name] = None if p.armature_raw is None else soft(params[f"robots.{name}.armature_raw"])
            has = p.friction is not None
            out["coulomb"][name] = soft(params[f"robots.{name}.friction.raw_coulomb"]) if has else None
            out["viscous"][name] = soft(params[f"robots.{name}.friction.raw_viscous"]) if has else None
            out["heads"][name] = None if p.heads is None else torch.cat(
                [params[f"robots.{name}.heads.{n}"].reshape(-1) for n, _ in p.heads.named_parameters()])
        return RigidCorrection(theta=theta, **out)

    def rigid_forces(self, robot: str, correction: RigidCorrection, cad_rnea: torch.Tensor, Y: torch.Tensor,
                     v: torch.Tensor, a: torch.Tensor, q: torch.Tensor | None = None) -> torch.Tensor:
        """``rnea_CAD + Y (π̂ − π_CAD) + Δa·q̈ + friction + heads`` (B, nv): everything but the residual networks.

        ``Y`` (B, nv', ≥10·n_b) is the regressor restricted to the corrected bodies (padding allowed); by
        linearity ``rnea_CAD + Y(π̂ − π_CAD)`` is the RNEA of the corrected robot. ``q`` (B, nq) is needed
        when the per-joint heads are on.
        """
        p = self.part(robot)
        nb = p.n_base
        dpi = (correction.parameters[robot] - p.pi_cad).reshape(-1).to(cad_rnea.dtype)
        Yb = Y[:, :p.nv, :dpi.numel()].to(cad_rnea.dtype)
        # a matrix-vector product (not einsum): batched by the warm start's vmap it stays one matrix product
        out = cad_rnea + (Yb.reshape(-1, dpi.numel()) @ dpi).reshape(Yb.shape[:2])
        joint = torch.zeros_like(a[..., nb:])
        if correction.armature[robot] is not None:
            joint = joint + correction.armature[robot] * a[..., nb:]
        if correction.coulomb[robot] is not None:
            joint = joint + friction_torch(v[..., nb:], correction.coulomb[robot], correction.viscous[robot])
        if correction.heads[robot] is not None:
            if q is None:
                raise ConfigError("rigid_forces needs q when the per-joint heads are on")
            coefs = p.heads.unflatten(correction.heads[robot].to(v.dtype))
            terms = joint_heads_torque(q[..., (7 if p.floating else 0):p.nq], v[..., nb:], coefs,
                                       p.heads.harmonics, lib=torch)
            joint = joint + sum(terms.values())
        return out + torch.cat([torch.zeros_like(a[..., :nb]), joint], -1)

    # -------------------------------------------------------------------------------------- residual
    def residual_factor(self, robot: str, qj: torch.Tensor) -> torch.Tensor:
        """(B, n_rows, nv) rows of ``ΔL`` (chain rows, then 3 angular base rows on a floating base)."""
        p = self.part(robot)
        B, dt = qj.shape[0], qj.dtype
        outputs = {}
        by_size: dict[int, list[dict]] = {}
        for d in p.layout:
            by_size.setdefault(d["nv"], []).append(d)
        for group in by_size.values():  # same-size chains through one batched network pass
            y = stacked_forward([self.nets[d["name"]] for d in group],
                                torch.stack([qj[..., d["j_slice"]] for d in group]))
            for g, d in enumerate(group):
                outputs[d["name"]] = y[g]
        rows = []
        for d in p.layout:
            n, y = d["nv"], outputs[d["name"]]
            blocks = []
            if p.floating:
                blocks += [torch.zeros(B, n, 3, dtype=dt), y[..., n_tril(n):].reshape(B, n, 3)]
            for d2 in p.layout:
                blocks.append(tril_from_vector(y[..., :n_tril(n)], n) if d2 is d
                              else torch.zeros(B, n, d2["nv"], dtype=dt))
            rows.append(torch.cat(blocks, -1))
        if p.floating:
            LB = tril_from_vector(p.base_factor.to(dt), 3).expand(B, 3, 3)
            rows.append(torch.cat([torch.zeros(B, 3, 3, dtype=dt), LB, torch.zeros(B, 3, p.nv - 6, dtype=dt)], -1))
        return torch.cat(rows, -2)

    def residual_mass_matrix(self, robot: str, qj: torch.Tensor) -> torch.Tensor:
        """``ΔH = ΔLᵀΔL`` (B, nv, nv) at joint positions ``qj`` (B, n_j)."""
        R = self.residual_factor(robot, qj)
        return R.transpose(-1, -2) @ R

    def residual_terms(self, robot: str, q, v, a, *, create_graph: bool) -> dict:
        """Residual inertial and Coriolis forces (B, nv) at ``q`` (B, nq), ``v``, ``a`` (B, nv)."""
        p = self.part(robot)
        qj = q[..., (7 if p.floating else 0):]
        if not self.settings.residual:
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
        """Learned friction as a generalised force (B, nv) (zero base rows; zero without friction)."""
        p = self.part(robot)
        if p.friction is None:
            return torch.zeros_like(v)
        return torch.cat([torch.zeros_like(v[..., :p.n_base]), p.friction(v[..., p.n_base:])], -1)

    # -------------------------------------------------------------------------------------- loss
    def _robot_rows(self, batch: Mapping[str, torch.Tensor]):
        """(robot name, row selector) of every robot with rows in ``batch``."""
        idx = batch.get("robot")
        for r, name in enumerate(self.robot_names):
            rows = slice(None) if idx is None else (idx == r)
            if idx is None or bool(rows.any()):
                yield name, rows

    def network_forces(self, batch: Mapping[str, torch.Tensor], *, create_graph: bool) -> dict:
        """Residual networks' inertial + Coriolis forces (B_r, nv_r) per robot of ``batch``."""
        out = {}
        for name, rows in self._robot_rows(batch):
            p = self.robots[name]
            res = self.residual_terms(name, batch["q"][rows][..., :p.nq], batch["v"][rows][..., :p.nv],
                                      batch["a"][rows][..., :p.nv], create_graph=create_graph)
            out[name] = res["inertial"] + res["coriolis"]
        return out

    def residual_blocks(self, batch: Mapping[str, torch.Tensor], *, correction: RigidCorrection | None = None,
                        network_forces: Mapping[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """Unweighted residual blocks whose squared norms are the loss terms.

        ``torque``: ``mask·(τ̂ − τ)/σ / √count`` over the known rows; ``parameter_prior``: every θ over
        ``√n_θ`` (squared norm ``mean θ²``); ``chain_mass_prior``: ``(m̂_k − m_k,CAD)/m_k,CAD / √G`` per robot.
        ``correction`` and ``network_forces`` replace the module's own (the warm start holds the networks).
        """
        correction = self.rigid_correction() if correction is None else correction
        if network_forces is None:
            network_forces = self.network_forces(batch, create_graph=torch.is_grad_enabled())
        torque, count = [], 0.0
        for name, rows in self._robot_rows(batch):
            p = self.robots[name]
            v, a = batch["v"][rows][..., :p.nv], batch["a"][rows][..., :p.nv]
            pred = self.rigid_forces(name, correction, batch["cad_rnea"][rows][..., :p.nv], batch["Y"][rows], v, a,
                                     batch["q"][rows][..., :p.nq])
            mask = batch["mask"][rows][..., :p.nv]
            err = mask * (pred + network_forces[name] - batch["tau"][rows][..., :p.nv]) / p.tau_scale.to(pred.dtype)
            torque.append(err.reshape(-1))
            count = count + mask.sum()
        thetas = torch.stack(list(correction.theta.values()))
        masses = [(correction.masses[n] - p.m_cad) / p.m_cad / math.sqrt(len(p.groups)) for n, p in self.robots.items()]
        heads = [h for h in correction.heads.values() if h is not None]
        heads = torch.cat(heads) if heads else torch.zeros(0, dtype=thetas.dtype)
        out_layers = ([] if self.nets is None or not self.settings.residual_prior else
                      [t.reshape(-1) for net in self.nets.values() for t in (net.layers[-1].weight, net.layers[-1].bias)])
        out_layers = torch.cat(out_layers) if out_layers else torch.zeros(0, dtype=thetas.dtype)
        return {"torque": torch.cat(torque) / torch.sqrt(torch.clamp(torch.as_tensor(count), min=1.0)),
                "parameter_prior": thetas.reshape(-1) / math.sqrt(thetas.numel()),
                "chain_mass_prior": torch.cat(masses),
                "head_prior": heads / math.sqrt(max(heads.numel(), 1)),
                "residual_prior": out_layers / math.sqrt(max(out_layers.numel(), 1))}

    def block_weights(self) -> dict[str, float]:
        """Weight of each residual block in the loss."""
        return {"torque": 1.0, "parameter_prior": float(self.settings.parameter_prior),
                "chain_mass_prior": float(self.settings.chain_mass_prior),
                "head_prior": float(self.settings.head_prior),
                "residual_prior": float(self.settings.residual_prior)}

    def residuals(self, batch: Mapping[str, torch.Tensor], *, correction: RigidCorrection | None = None,
                  network_forces: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
        """The weighted residual vector ``r`` of a batch: the training loss is ``|r|²``."""
        blocks = self.residual_blocks(batch, correction=correction, network_forces=network_forces)
        w = self.block_weights()
        return torch.cat([math.sqrt(w[k]) * b for k, b in blocks.items() if w[k] > 0])

    def loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """``|r|²`` of :meth:`residuals` and the squared norm of each unweighted block (logs)."""
        blocks = self.residual_blocks(batch)
        w = self.block_weights()
        sq = {k: b.pow(2).sum() for k, b in blocks.items()}
        total = sum(w[k] * s for k, s in sq.items() if w[k] > 0)
        return total, {k: float(s.detach()) for k, s in sq.items()}


# ---------------------------------------------------------------------------------------------- the model
class HybridModel(TorchInverseDynamicsModel, InverseDynamicsModel):
    """Pinocchio CAD prior + consistent body corrections + modular-FeLaN chain residuals (one or more robots).

    ``HybridModel(robot, settings=None, *, training=None, warm_start=False)``: ``robot`` one RobotModel or a
    tuple of them, ``settings`` a :class:`HybridSettings`, ``training`` a
    :class:`~hybrid_felan.models.training.TrainingConfig`. Learned state: ``module_`` (:class:`HybridNetwork`),
    ``history_``, ``warm_start_`` (the Levenberg–Marquardt result or None), ``loaded_chains_``, ``selection_``
    (which learned terms the validation kept, see :meth:`_select_terms`; saved with the model) and ``refit_`` (the
    warm start run again without the dropped terms, or None).
    """

    family = "hybrid"
    Settings = HybridSettings
    multi_robot = True

    def _build_module(self) -> HybridNetwork:
        return HybridNetwork(self.robots, self.settings)

    # -------------------------------------------------------------------------------------- fit
    def _fit(self, data, val_data) -> None:
        fresh = self._starts_from_scratch()
        if fresh:
            self.sensor_delay_, delay_selection = self._choose_sensor_delay(data, val_data)
        if getattr(self, "sensor_delay_", 0.0):
            from ..data.delay import advance_states

            floating = self.robots[0].floating_base
            data = advance_states(data, self.sensor_delay_, floating_base=floating)
            val_data = None if val_data is None else advance_states(val_data, self.sensor_delay_,
                                                                    floating_base=floating)
        self.module_ = self._module_for_fit()
        if fresh:
            self.loaded_chains_ = self._reuse_chains()
            self._freeze_chains()
        train_t = self.tensors(data)
        val_t = None if val_data is None else self.tensors(val_data)
        if fresh:
            self._set_row_scales(train_t)
            train_t, val_t = self._split_validation(train_t, val_t)
        self.warm_start_ = None
        if fresh and self.settings.levenberg_marquardt:
            t = self.training
            if not (t is not None and t.resume and t.checkpoint_path and Path(t.checkpoint_path).is_file()):
                # (a resumed run's checkpoint holds the warm-started, further trained state: no second warm start)
                self.warm_start_ = self._warm_start(train_t)
        self._train_module(train_t, val_t)
        if fresh or not hasattr(self, "selection_"):
            self.refit_ = None
            self.selection_ = self._select_terms(val_t)
            dropped = [t for t, r in self.selection_["terms"].items() if not r["kept"]]
            if dropped and self.settings.levenberg_marquardt:
                self._refit_without(dropped, train_t, val_t)
            if delay_selection is not None:
                self.selection_["terms"]["sensor_delay"] = delay_selection

    def _choose_sensor_delay(self, data, val_data) -> tuple[float, dict | None]:
        """The sensor delay (s) the fit uses and its selection record (None with ``sensor_delay="none"``).

        The delay ``d`` estimated on the training data (:func:`~hybrid_felan.data.delay.estimate_sensor_delay`,
        the heads' harmonics when heads are on) is refused at an end of its grid (at ``max_sensor_delay`` with a
        warning: the delay may lie beyond it). Otherwise, with validation trajectories (``val_data``, the
        training's ``val_fraction`` or the ``holdout_fraction`` split, the same trajectories as the fit's), two
        rigid probes (residual off, heads on, Levenberg–Marquardt only) are fitted on the other trajectories, one
        as recorded and one advanced by ``d``; ``d`` is kept when the delayed probe, evaluated on the recorded
        validation states shifted by :func:`~hybrid_felan.models.export.hybrid.shift_states`, has the lower
        validation nMSE. Without validation trajectories it is kept when the estimate's residual at ``d`` is at
        least :data:`DELAY_SIGNIFICANCE` below its residual at zero delay.
        """
        if self.settings.sensor_delay == "none":
            return 0.0, None
        import warnings

        from ..data.dataset import TrajectoryDataset
        from ..data.delay import delay_regression_residual, estimate_sensor_delay

        if not isinstance(data, TrajectoryDataset):
            raise ConfigError(f"hybrid setting sensor_delay='estimate' needs the data of one robot (a "
                              f"TrajectoryDataset), got {type(data).__name__}")
        cad = self._cad(data.robot)
        top = self.settings.max_sensor_delay
        harmonics = self.settings.head_harmonics if self.settings.joint_heads else 0
        est = estimate_sensor_delay(data, cad, max_delay=top, step=top / 10, harmonics=harmonics)
        record = {"kept": False, "estimate_s": est.delay, "harmonics": harmonics,
                  "residual_at_zero": float(est.residuals[0]), "residual_at_estimate": float(np.min(est.residuals))}
        if est.at_bound:
            if est.delay > 0:
                warnings.warn(f"hybrid: the sensor delay estimate lies at max_sensor_delay = {top!r} s (the delay "
                              f"may be larger): not kept; raise max_sensor_delay", stacklevel=3)
            record["reason"] = f"estimate at the end of its grid [0, {top!r}] s"
            return 0.0, record
        record["residual_at_estimate"] = delay_regression_residual(data, cad, est.delay, harmonics=harmonics)
        split = self._validation_split(data, val_data)
        if split is None:
            drop = 1.0 - record["residual_at_estimate"] / record["residual_at_zero"]
            record.update(rule="residual curve", residual_drop=drop, kept=bool(drop >= DELAY_SIGNIFICANCE))
        else:
            losses = [self._delay_probe_loss(*split, d) for d in (0.0, est.delay)]
            record.update(rule="validation", validation_nmse_without=losses[0], validation_nmse_with=losses[1],
                          kept=bool(losses[1] < losses[0]))
        return (est.delay if record["kept"] else 0.0), record

    def _validation_split(self, data, val_data):
        """``(train, validation)`` data sets by the rule of :meth:`_split_validation` (the same trajectories), or
        None without validation trajectories."""
        if val_data is not None:
            return data, val_data
        fraction, seed = self._validation_fraction(len(data.trajectories))
        return data.split_by_trajectory(fraction, seed=seed) if fraction else None

    def _validation_fraction(self, n_traj: int) -> tuple[float, int]:
        """``(fraction, seed)`` of the validation split of ``n_traj`` training trajectories when no validation data
        are given: the training's ``val_fraction`` when > 0, else ``holdout_fraction`` when it holds out at least
        one trajectory (e.g. a quarter: 4 trajectories or more); fraction 0: no split."""
        from .training import TrainingConfig

        config = self.training if self.training is not None else TrainingConfig()
        if config.val_fraction > 0:
            return config.val_fraction, config.seed
        if int(self.settings.holdout_fraction * n_traj) >= 1:
            return self.settings.holdout_fraction, config.seed
        return 0.0, config.seed

    def _delay_probe_loss(self, train, val, delay: float) -> float:
        """Mean validation nMSE (known generalised-force rows) of a rigid probe (residual off, warm start only)
        fitted on ``train`` advanced by ``delay`` and evaluated on ``val``'s states shifted by ``delay``."""
        from ..data import generalized_force_target
        from ..data.delay import advance_states
        from .export.hybrid import shift_states
        from .metrics import nmse_per_joint
        from .training import TrainingConfig

        cad = self._cad(train.robot)
        settings = self.settings.replace(sensor_delay="none", residual=False, select_terms=False,
                                         holdout_fraction=0.0, levenberg_marquardt=True)
        training = (self.training or TrainingConfig()).replace(epochs=0, val_fraction=0.0, checkpoint_path=None,
                                                               resume=False, progress=False)
        probe = HybridModel(self.robots, settings, training=training)
        probe.fit(advance_states(train, delay, floating_base=cad.floating_base) if delay else train)
        q, v, a = shift_states(cad, val.q, val.v, val.a, delay)
        target = generalized_force_target(val, cad)
        rows = target.known_indices
        pred = probe.for_robot(cad.name).predict(q, v, a) if len(self.robots) > 1 else probe.predict(q, v, a)
        return float(np.mean(nmse_per_joint(target.values[:, rows], pred[:, rows])))

    def _warm_start(self, train_t: dict):
        """The Levenberg–Marquardt fit of the rigid-body variables (and heads) on ``train_t``."""
        from ._hybrid_warm_start import warm_start_rigid

        return warm_start_rigid(self.module_, train_t, iterations=self.settings.lm_iterations,
                                max_samples=self.settings.lm_samples, seed=self.settings.seed)

    def _refit_without(self, dropped: list[str], train_t: dict, val_t: dict) -> None:
        """The rigid part was fitted beside the dropped terms: freeze them (zero) and fit it again (``refit_``)."""
        for term in dropped:
            for p in self._term_parameters(term):
                p.requires_grad_(False)
        self.refit_ = self._warm_start(train_t)
        self.selection_["refit"] = "warm start again without " + ", ".join(dropped)
        self.selection_["validation_loss_refit"] = self.validation_loss(val_t)

    # -------------------------------------------------------------------------------------- selection
    def _selectable_terms(self) -> list[str]:
        """The learned terms the validation may switch off: ``"residual"`` (the chain networks and base factors)
        and each joint head that is on."""
        return (["residual"] if self.settings.residual else []) + list(self.settings.joint_heads)

    def _term_parameters(self, term: str) -> list[torch.Tensor]:
        """The parameters whose zeroing switches ``term`` off exactly (the networks' output layers, the base
        factors; a head's coefficients)."""
        m = self.module_
        if term == "residual":
            out = [t for net in m.nets.values() for t in (net.layers[-1].weight, net.layers[-1].bias)]
            return out + [p.base_factor for p in m.robots.values() if p.base_factor is not None]
        names = {"potential": ("spring", "potential_coef"), "offset": ("offset",),
                 "position_friction": ("position_friction_coef",)}[term]
        return [getattr(p.heads, n) for p in m.robots.values() if p.heads is not None for n in names]

    def validation_loss(self, tensors: dict) -> float:
        """Mean squared scaled torque error (the loss's torque term) of the module on ``tensors``."""
        blocks = self.module_.residual_blocks(tensors)
        return float(blocks["torque"].detach().pow(2).sum())

    def _select_terms(self, val_t: dict | None) -> dict:
        """Switch off every selectable term that does not lower the validation loss; what was kept and why.

        Greedy, in the order of :meth:`_selectable_terms`: a term stays when the validation loss with it is
        lower than with it zeroed; a dropped term is zeroed for good (its outputs are then exactly zero).
        """
        terms = self._selectable_terms()
        if not terms:
            return {"selected": False, "reason": "no selectable term (residual and joint heads off)", "terms": {}}
        if not self.settings.select_terms:
            return {"selected": False, "reason": "select_terms is off", "terms": {t: {"kept": True} for t in terms}}
        if val_t is None:
            return {"selected": False, "reason": "no validation trajectories (fewer than 1 / holdout_fraction "
                    "trajectories, or holdout_fraction 0)",
                    "terms": {t: {"kept": True} for t in terms}}
        loss = self.validation_loss(val_t)
        out = {"selected": True, "validation_samples": int(val_t["q"].shape[0]), "validation_loss": loss, "terms": {}}
        for term in terms:
            params = self._term_parameters(term)
            saved = [p.detach().clone() for p in params]
            with torch.no_grad():
                for p in params:
                    p.zero_()
            without = self.validation_loss(val_t)
            kept = loss < without
            if kept:
                with torch.no_grad():
                    for p, x in zip(params, saved):
                        p.copy_(x)
            else:
                loss = without
            out["terms"][term] = {"kept": bool(kept), "validation_loss_without": without}
        out["validation_loss_selected"] = loss
        dropped = [t for t, r in out["terms"].items() if not r["kept"]]
        if dropped:
            import logging

            logging.getLogger(__name__).info("hybrid: the validation trajectories dropped %s (no lower validation "
                                             "loss with them)", ", ".join(dropped))
        return out

    def kept_terms(self) -> tuple[str, ...]:
        """The selectable terms that the validation kept (all of them when nothing was selected)."""
        self._check_fitted()
        return tuple(t for t, r in self.selection_["terms"].items() if r["kept"])

    def _json_state(self) -> dict:
        return {"selection": getattr(self, "selection_", None), "sensor_delay": getattr(self, "sensor_delay_", 0.0)}

    def _read_state(self, folder, meta: dict) -> None:
        super()._read_state(folder, meta)
        self.sensor_delay_ = float((meta.get("state") or {}).get("sensor_delay") or 0.0)
        self.selection_ = (meta.get("state") or {}).get("selection") or {
            "selected": False, "reason": "saved before term selection", "terms": {t: {"kept": True}
                                                                                for t in self._selectable_terms()}}

    def _reuse_chains(self) -> tuple[str, ...]:
        """Copy the common chains' networks and body θ from ``settings.chains_from``; their names."""
        src = self.settings.chains_from
        if src is None:
            return ()
        path = Path(src) / self.weights_file
        if not path.is_file():
            raise ConfigError(f"chains_from: no weights file {path} (a folder written by HybridModel.save)")
        from .persistence import load_weights

        state = load_weights(path, what="chains_from weights")
        params = dict(self.module_.named_parameters())
        copied = []
        for chain in self.module_.chain_names:
            names = self.module_.chain_parameter_names(chain)
            if not names or any(n not in state or state[n].shape != params[n].shape for n in names):
                continue
            with torch.no_grad():
                for n in names:
                    params[n].copy_(state[n])
            copied.append(chain)
        return tuple(copied)

    def _freeze_chains(self) -> None:
        params = dict(self.module_.named_parameters())
        for chain in self.settings.freeze_chains:
            for n in self.module_.chain_parameter_names(chain):
                params[n].requires_grad_(False)

    def _set_row_scales(self, tensors: dict) -> None:
        """Each robot's ``tau_scale`` from the standard deviation of its known target rows."""
        m = self.module_
        for r, name in enumerate(m.robot_names):
            sel = tensors["robot"] == r
            if sel.any():
                nv = m.robots[name].nv
                known = tensors["mask"][sel][:, :nv].bool().all(0)
                scale = row_scale(tensors["tau"][sel][:, :nv])
                m.robots[name].tau_scale.copy_(torch.where(known, scale, torch.ones_like(scale)))

    def _split_validation(self, train_t: dict, val_t: dict | None):
        """The validation split: ``train``'s own (same function, same seed) when ``val_fraction`` > 0, else
        ``holdout_fraction`` of the trajectories when there are at least two; the warm start, the training and
        the term selection then see no validation row."""
        from .training import split_tensors_by_trajectory

        if val_t is not None:
            return train_t, val_t
        fraction, seed = self._validation_fraction(len(torch.unique(train_t["trajectory"])))
        return split_tensors_by_trajectory(train_t, fraction, seed=seed) if fraction else (train_t, val_t)

    def tensors(self, data) -> dict:
        """Training tensors, padded to the largest robot: ``q, v, a``, the generalised-force target ``tau``, its
        known-row ``mask`` (N, nv), the prior ``cad_rnea`` (N, nv), the corrected bodies' regressor ``Y``
        (N, nv, 10·n_b, float32), ``robot`` and ``trajectory``."""
        from ..data.dataset import DatasetCollection

        if getattr(self, "module_", None) is None:
            raise NotFittedError("HybridModel has no module yet: call fit(data) first")
        parts = data.parts if isinstance(data, DatasetCollection) else (data,)
        nq = max(r.nq for r in self.robots)
        nv = max(r.nv for r in self.robots)
        P = max(10 * len(p.bodies) for p in self.module_.robots.values())
        names = [r.name for r in self.robots]
        cols: dict[str, list] = {}
        offset = 0
        for part in parts:
            if part.robot not in names:
                raise DatasetError(f"data of robot {part.robot!r}; this model has robots {names}")
            for k, x in self._part_tensors(part, nq, nv, P).items():
                cols.setdefault(k, []).append(x)
            cols.setdefault("robot", []).append(np.full(len(part), names.index(part.robot)))
            traj = np.asarray(part.trajectory, dtype=np.int64)
            cols.setdefault("trajectory", []).append(traj + offset)
            offset += int(traj.max()) + 1
        out = {k: torch.as_tensor(np.concatenate(v), dtype=torch.float64) for k, v in cols.items()
               if k not in ("robot", "trajectory", "Y")}
        out["Y"] = torch.as_tensor(np.concatenate(cols["Y"]))
        out["robot"] = torch.as_tensor(np.concatenate(cols["robot"]), dtype=torch.int64)
        out["trajectory"] = torch.as_tensor(np.concatenate(cols["trajectory"]), dtype=torch.int64)
        return out

    def _part_tensors(self, part, nq: int, nv: int, P: int) -> dict[str, np.ndarray]:
        """One robot's data set as padded arrays (see :meth:`tensors`)."""
        from ..data import generalized_force_target

        cad = self._cad(part.robot)
        part.check_robot(cad)
        target = generalized_force_target(part, cad)
        if not target.all_known and not target.known_rows.any():
            raise DatasetError(f"data of {cad.name}: no generalised-force row is known ({target.source})")
        pad = lambda x, w: np.pad(np.asarray(x, float), ((0, 0), (0, w - np.shape(x)[1])))  # noqa: E731
        cols = np.concatenate([np.arange(10 * (b.joint_id - 1), 10 * b.joint_id)
                               for b in self.module_.part(cad.name).bodies])
        Y = np.empty((len(part), cad.nv, cols.size), dtype=np.float32)
        for s in range(0, len(part), 2048):
            Y[s:s + 2048] = cad.regressor(part.q[s:s + 2048], part.v[s:s + 2048], part.a[s:s + 2048])[..., cols]
        mask = np.broadcast_to(target.known_rows.astype(float), (len(part), cad.nv))
        return {"q": pad(part.q, nq), "v": pad(part.v, nv), "a": pad(part.a, nv), "tau": pad(target.values, nv),
                "mask": pad(mask, nv), "cad_rnea": pad(cad.rnea(part.q, part.v, part.a), nv),
                "Y": np.pad(Y, ((0, 0), (0, nv - cad.nv), (0, P - cols.size)))}

    # -------------------------------------------------------------------------------------- robots
    def _cad(self, robot: str | None):
        names = [r.name for r in self.robots]
        if robot is None:
            if len(names) == 1:
                return self.robots[0]
            raise ConfigError(f"this hybrid has robots {names}: name one")
        if robot not in names:
            raise unknown_name_error("robot", robot, names, ConfigError)
        return self.robots[names.index(robot)]

    def corrected_robot(self, robot: str | None = None):
        """The CAD robot with the corrected (projected) body parameters and the learned armature baked in."""
        self._check_fitted()
        cad = self._cad(robot)
        p = self.module_.part(cad.name)
        with torch.no_grad():
            pi = self.module_.corrected_parameters(cad.name)[0].numpy()
        params = cad.inertial_parameters()
        params[[b.joint_id - 1 for b in p.bodies]] = pi
        r = cad.with_inertial_parameters(params, name=cad.name)
        if p.armature_raw is not None:
            with torch.no_grad():
                arm = nn.functional.softplus(p.armature_raw).numpy()
            r = r.with_armature(cad.armature + arm, name=cad.name)
        return r

    def chain_masses(self, robot: str | None = None) -> dict[str, float]:
        """Corrected (projected) masses of the trunk (``"base"``) and the chains, kg."""
        self._check_fitted()
        cad = self._cad(robot)
        p = self.module_.part(cad.name)
        with torch.no_grad():
            m = self.module_.corrected_parameters(cad.name)[1].numpy()
        return {g.name: float(m[k]) for k, g in enumerate(p.groups)}

    # -------------------------------------------------------------------------------------- hooks
    def _evaluate(self, q, v, a, robot: str | None = None) -> dict[str, np.ndarray]:
        """The terms at the states shifted by the kept sensor delay (:func:`~.export.hybrid.shift_states`)."""
        delay = getattr(self, "sensor_delay_", 0.0)
        if delay:
            from .export.hybrid import shift_states

            q, v, a = shift_states(self._cad(robot), q, v, a, delay)
        return super()._evaluate(q, v, a, robot)

    def _eval_batch(self, q, v, a, robot):
        name = self._cad(robot).name
        m = self.module_
        r = self.corrected_robot(name)
        g = r.gravity(q)
        nle = r.nonlinear_effects(q, v)
        qt, vt, at = (torch.as_tensor(x) for x in (q, v, a))
        res = m.residual_terms(name, qt, vt, at, create_graph=False)
        gravity, friction = torch.as_tensor(g), m.joint_friction(name, vt)
        p = m.part(name)
        if p.heads is not None:
            nb = p.n_base
            heads = p.heads.terms(qt[..., (7 if p.floating else 0):], vt[..., nb:])
            pad = lambda x: torch.cat([torch.zeros_like(vt[..., :nb]), x], -1)  # noqa: E731
            for key in ("potential", "offset"):
                if key in heads:
                    gravity = gravity + pad(heads[key])
            if "position_friction" in heads:
                friction = friction + pad(heads["position_friction"])
        return {"inertial": torch.as_tensor(r.rnea(q, v, a) - nle) + res["inertial"],
                "coriolis": torch.as_tensor(nle - g) + res["coriolis"], "gravity": gravity, "friction": friction}

    def _decompose(self, q, v, a, robot: str | None = None) -> TorqueDecomposition:
        out = self._evaluate(q, v, a, robot)
        return TorqueDecomposition(out["inertial"], out["coriolis"], out["gravity"], out["friction"])

    def _mass_matrix(self, q, robot: str | None = None) -> np.ndarray:
        cad = self._cad(robot)
        H = self.corrected_robot(cad.name).mass_matrix(q)  # linear in the parameters: H of the corrected robot
        if self.settings.residual:
            with torch.no_grad():
                qj = torch.as_tensor(q[:, (7 if cad.floating_base else 0):])
                H = H + self.module_.residual_mass_matrix(cad.name, qj).numpy()
        return H

    def _friction(self, v, robot: str | None = None) -> np.ndarray:
        with torch.no_grad():
            return self.module_.joint_friction(self._cad(robot).name, torch.as_tensor(v)).numpy()

    def _chain_inertia(self, q, robot: str | None = None) -> dict[str, ChainInertia]:
        """Per-chain composite inertia (base frame) of the corrected robot; on a floating base the residual's
        angular blocks ``ΔA_kᵀΔA_k`` (chain ``k``) and ``ΔL_BᵀΔL_B`` (trunk) add to the rotational inertia."""
        cad = self._cad(robot)
        out = self.corrected_robot(cad.name).chain_inertia(q)
        if not (self.settings.residual and cad.floating_base):
            return out
        p = self.module_.part(cad.name)
        with torch.no_grad():
            R = self.module_.residual_factor(cad.name, torch.as_tensor(q[:, 7:])).numpy()
        blocks = {d["name"]: R[:, d["v_slice"].start - 6:d["v_slice"].stop - 6, 3:6] for d in p.layout}
        blocks["base"] = R[:, -3:, 3:6]
        return {name: ChainInertia(ci.mass, ci.first_moment,
                                   ci.rotational_inertia + np.einsum("bni,bnj->bij", blocks[name], blocks[name]))
                for name, ci in out.items()}

    # -------------------------------------------------------------------------------------- export
    def export(self, robot: str | None = None):
        """The NumPy evaluator (``hybrid_felan.models.export.HybridEvaluator``) of one robot of this model."""
        from .export import HybridEvaluator

        self._check_fitted()
        r = self._cad(robot)
        m = self.module_
        p = m.part(r.name)
        corrected = self.corrected_robot(r.name)
        if p.armature_raw is not None:  # the evaluator keeps its robot's armature (and saves it)
            r = r.with_armature(corrected.armature, name=r.name)
        with torch.no_grad():
            nets = {}
            if m.nets is not None and "residual" in self.kept_terms():
                for name in p.chain_names:
                    nets[name] = [(layer.weight.numpy().copy(), layer.bias.numpy().copy())
                                  for layer in m.nets[name].layers]
            base_factor = None if p.base_factor is None else p.base_factor.numpy().copy()
            coulomb = viscous = None
            if p.friction is not None:
                coulomb, viscous = p.friction.coulomb.numpy().copy(), p.friction.viscous.numpy().copy()
            kept = self.kept_terms()
            heads = None if p.heads is None else {
                k: c.numpy().copy() for k, c in p.heads.coefficients().items()
                if {"spring": "potential"}.get(k, k) in kept}
        return HybridEvaluator(r, inertial_parameters=corrected.inertial_parameters(), networks=nets,
                               activation=self.settings.activation, base_factor=base_factor, coulomb=coulomb,
                               viscous=viscous, heads=heads, head_harmonics=self.settings.head_harmonics,
                               sensor_delay=getattr(self, "sensor_delay_", 0.0))
