"""Gaussian-process inverse dynamics with the geometrically inspired polynomial (GIP) kernel (second seed, sec. 3-6).

One exact GP per joint torque (gpytorch ``ExactGP``, zero prior mean, Gaussian noise), on the features
``x̄ = [cos q_r, sin q_r, q_p, q̈, q̇_v]`` (``q_r`` the revolute joints, ``q_p`` the prismatic ones, ``q̇_v``
the products ``q̇_i q̇_j``, ``i <= j``). The multiplicative polynomial kernel of order ``p`` (eq. 5) is

    k_MPK^(p)(x, x') = Π_{s=1..p} (σ_s² + xᵀ Σ_s x'),     Σ_s diagonal, distinct per factor,

and the GIP kernel of joint ``i`` (eq. 6) is the product of one order-2 MPK per revolute joint ``b`` on
``[cos q_b, sin q_b]``, one order-2 MPK per prismatic joint on ``q_b`` and one order-1 MPK on ``[q̈, q̇_v]``.
The friction extension (sec. 6.2) adds, to the GP of joint ``i``, the linear kernel
``w_v q̇_i q̇_i' + w_s sign(q̇_i) sign(q̇_i')`` (no offset: no friction at rest).

The torque decomposition is the seed's sec. 5 on the rigid part of the posterior mean (the friction kernel's
part ``k_F(x*, X) α`` removed first): ``g = f(q, 0, 0)``, ``m = f(q, 0, q̈) − g``, ``c = f(q, q̇, 0) − g``.
Because the GIP mean is affine in ``[q̈, q̇_v]``, all three come from one position-kernel evaluation (the
decomposed form of ``hybrid_felan.models.export.gp``) and ``predict`` is their sum. With ``prior=True`` the GPs
learn ``τ − rnea_CAD(q, q̇, q̈)`` and the CAD terms are added back.

The seed's RBF-GP baseline (:class:`RBFGPModel`, ARD squared-exponential kernel on ``[q, q̇, q̈]``) shares the
fitting machinery (:class:`ExactGPModel`); its decomposition is the zeroed-input one of a black box.

The kernel matrix is formed densely (not as gpytorch's lazy products, whose ``MulLinearOperator`` takes
Lanczos root decompositions of its factors) and every solve is a Cholesky factorisation.

Scale: the exact GP up to :data:`EXACT_LIMIT` training samples; above, by default (``approximation="auto"``,
with a warning), the SGPR approximation of Titsias (2009) through gpytorch's ``InducingPointKernel``: ``m``
inducing points ``Z`` (a seeded subset of the training inputs, fixed and shared by every joint's GP),
hyperparameters by the collapsed bound, posterior mean ``k(x*, Z) α_Z``. The mean keeps the exact GP's form with
``Z`` in place of ``X``, so the decomposition, ``H(q)`` and the NumPy export are unchanged.

Robot-free models (data without a URDF, such as SARCOS): ``GIPModel(None, GIPSettings(joint_kinds=...))`` and
``RBFGPModel(None, RBFGPSettings(n_dof=...))`` learn the data's ``tau`` (no CAD prior).
"""

from __future__ import annotations

import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from functools import reduce

import gpytorch
import numpy as np
import torch
from linear_operator import to_dense
from linear_operator.utils.cholesky import psd_safe_cholesky
from linear_operator.utils.errors import NanError, NotPSDError

from ..config import Config, is_integer, is_number
from ..data.target import generalized_force_target
from ..errors import ConfigError, DatasetError
from .base import InverseDynamicsModel, TorqueDecomposition
from .export.gp import (JOINT_KINDS, GIPEvaluator, GIPLayout, cad_prior, zeroed_input_decomposition,
                        zeroed_input_mass_matrix)

__all__ = ["GPSettings", "GIPSettings", "RBFGPSettings", "ExactGPModel", "GIPModel", "RBFGPModel", "GIPLayout",
           "GPPosterior", "MPKernel", "GIPKernel", "JointGP", "joint_kinds", "OPTIMIZERS", "APPROXIMATIONS",
           "EXACT_LIMIT"]

#: hyperparameter optimisers of :class:`GPSettings`
OPTIMIZERS = ("lbfgs", "adam")
#: ``GPSettings.approximation`` values
APPROXIMATIONS = ("auto", "exact", "inducing")
#: training samples up to which ``approximation="auto"`` fits the exact GP: a memory and time limit (one posterior
#: refit of the 7-DOF GIP at 5000 samples: 249 s, 5.2 GB peak; a 50-iteration hyperparameter search there would take
#: hours on 2 cores, estimated from that refit: ``tools/benchmarks/gp_sarcos.py --posterior-scale``)
EXACT_LIMIT = 5000

_DTYPE = torch.float64


@contextmanager
def _exact(jitter: float, low_rank: bool = False):
    """gpytorch's exact path: Cholesky for every size (never CG / Lanczos), exact predictive variances.

    ``low_rank``: the SGPR likelihood through its operator's own ``inv_quad_logdet`` (Woodbury, O(N m²); a
    dense Cholesky of the N × N matrix otherwise)."""
    with gpytorch.settings.max_cholesky_size(10**9), gpytorch.settings.cholesky_jitter(double_value=jitter), \
            gpytorch.settings.fast_pred_var(False), \
            gpytorch.settings.fast_computations(False, log_prob=low_rank, solves=False):
        yield


def _product(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``x.prod(dim)`` as a chain of multiplications (torch's ``prod`` backward is several times slower)."""
    return reduce(torch.mul, x.unbind(dim))


def joint_kinds(robot) -> tuple[str, ...]:
    """``"revolute"`` or ``"prismatic"`` for each joint of a fixed-base robot, in Pinocchio's order.

    Raises
    ------
    ConfigError
        A floating base, or a joint that is neither a one-coordinate revolute nor a prismatic joint (naming it).
    """
    if robot.floating_base or robot.nq != robot.nv:
        raise ConfigError(f"the GIP kernel needs a fixed-base robot with nq == nv; {robot.name} has "
                          f"floating_base={robot.floating_base}, nq={robot.nq}, nv={robot.nv}")
    kinds = robot.joint_kinds
    for name, kind, joint in zip(robot.joint_names, kinds, list(robot.model.joints)[1:]):
        if kind == "other":
            raise ConfigError(f"joint {name!r} of {robot.name} is a {joint.shortname()}: the GIP kernel takes "
                              "revolute (one coordinate) and prismatic joints only")
    return kinds


class MPKernel(gpytorch.kernels.Kernel):
    """Multiplicative polynomial kernel of order ``p`` (the seed's eq. 5), dense.

    ``k(x, x') = Π_{s=1..p} (σ_s² + xᵀ Σ_s x')`` with ``Σ_s = diag(w_s)``; ``offset=False`` drops the ``σ_s²``
    (a homogeneous polynomial). Positive hyperparameters through softplus (gpytorch's ``Positive``):
    ``offset`` (p,) = ``σ_s²`` and ``weights`` (p, d) = ``diag Σ_s``, in the squared inverse units of the inputs.

    Parameters
    ----------
    order : int
        ``p`` >= 1.
    n_inputs : int
        ``d``, the width of the inputs ``x`` (…, N, d) the kernel is called on.
    offset : bool
        Keep the ``σ_s²`` terms.
    """

    has_lengthscale = False

    def __init__(self, order: int, n_inputs: int, *, offset: bool = True, **kwargs):
        super().__init__(**kwargs)
        if not (is_integer(order) and order >= 1 and is_integer(n_inputs) and n_inputs >= 1):
            raise ConfigError(f"MPKernel needs order >= 1 and n_inputs >= 1, got {order!r}, {n_inputs!r}")
        self.order, self.n_inputs, self.has_offset = int(order), int(n_inputs), bool(offset)
        self.register_parameter("raw_weights", torch.nn.Parameter(torch.zeros(*self.batch_shape, order, n_inputs)))
        self.register_constraint("raw_weights", gpytorch.constraints.Positive())
        if offset:
            self.register_parameter("raw_offset", torch.nn.Parameter(torch.zeros(*self.batch_shape, order)))
            self.register_constraint("raw_offset", gpytorch.constraints.Positive())

    @property
    def weights(self) -> torch.Tensor:
        return self.raw_weights_constraint.transform(self.raw_weights)

    @weights.setter
    def weights(self, value) -> None:
        self.initialize(raw_weights=self.raw_weights_constraint.inverse_transform(torch.as_tensor(value, dtype=self.raw_weights.dtype)))

    @property
    def offset(self) -> torch.Tensor:
        if not self.has_offset:
            return torch.zeros(*self.batch_shape, self.order, dtype=self.raw_weights.dtype)
        return self.raw_offset_constraint.transform(self.raw_offset)

    @offset.setter
    def offset(self, value) -> None:
        if not self.has_offset:
            raise ConfigError("this MPKernel has no offset")
        self.initialize(raw_offset=self.raw_offset_constraint.inverse_transform(torch.as_tensor(value, dtype=self.raw_offset.dtype)))

    def forward(self, x1: torch.Tensor, x2: torch.Tensor, diag: bool = False, last_dim_is_batch: bool = False,
                **params) -> torch.Tensor:
        if last_dim_is_batch:
            raise NotImplementedError("MPKernel does not take last_dim_is_batch")
        if x1.shape[-1] != self.n_inputs or x2.shape[-1] != self.n_inputs:
            raise DatasetError(f"MPKernel of {self.n_inputs} inputs called on widths {x1.shape[-1]}, {x2.shape[-1]}")
        return _product(self.factors(x1, x2, diag), -2 if diag else -3)

    def factors(self, x1: torch.Tensor, x2: torch.Tensor, diag: bool = False) -> torch.Tensor:
        """The ``p`` linear kernels ``σ_s² + x1ᵀ Σ_s x2``, (…, p, N1, N2) (``diag``: (…, p, N))."""
        weights, offset = self.weights, self.offset  # (…, p, d), (…, p)
        x1w = x1.unsqueeze(-3) * weights.unsqueeze(-2)  # (…, p, N1, d)
        if diag:
            return (x1w * x2.unsqueeze(-3)).sum(-1) + offset[..., None]
        # in place: one pass less over the (p, N1, N2) block
        return torch.matmul(x1w, x2.unsqueeze(-3).transpose(-1, -2)).add_(offset[..., None, None])


class GIPKernel(gpytorch.kernels.Kernel):
    """The GIP kernel of one joint's GP (eq. 6), plus the friction kernel of sec. 6.2, on :class:`GIPLayout` inputs.

    ``k = [Π_b k_MPK^(2)(pos_b, pos_b')] · k_MPK^(1)([q̈, q̇_v], ·) + k_F([q̇_i, sign q̇_i], ·)``. The order-2 MPKs
    of the revolute joints are one :class:`MPKernel` of batch shape (N_r,) (joint ``b``'s hyperparameters in
    row ``b``), those of the prismatic joints one of batch shape (N_p,).

    Parameters
    ----------
    layout : GIPLayout
    joint : int
        The joint whose torque the GP models (its friction columns).
    friction : bool
        Add the friction kernel.
    """

    has_lengthscale = False

    def __init__(self, layout: GIPLayout, joint: int, *, friction: bool = False, **kwargs):
        super().__init__(**kwargs)
        self.layout, self.joint = layout, int(joint)
        groups = [(layout.revolute, 2), (layout.prismatic, 1)]
        self._position_columns = [torch.as_tensor([layout.position_columns(int(b)) for b in joints]).reshape(-1, n)
                                  for joints, n in groups]
        self.revolute, self.prismatic = (MPKernel(2, n, batch_shape=torch.Size([len(joints)])) if len(joints) else None
                                         for joints, n in groups)
        d = layout.dynamic_columns
        self._dynamic_columns = torch.arange(d.start, d.stop)
        self._friction_columns = torch.as_tensor(layout.friction_columns(self.joint))
        self.dynamic = MPKernel(1, len(self._dynamic_columns))
        self.friction = MPKernel(1, 2, offset=False) if friction else None

    @property
    def batch_shape(self) -> torch.Size:
        # its own (empty): the per-joint batch of the position MPKs is internal (gpytorch would broadcast it)
        return self._batch_shape

    @batch_shape.setter
    def batch_shape(self, value) -> None:
        self._batch_shape = torch.Size(value)

    def _kernels(self):
        """(kernel, input columns) of every factor and term; columns (…, n_inputs)."""
        pos = [(k, c) for k, c in zip((self.revolute, self.prismatic), self._position_columns) if k is not None]
        return pos, (self.dynamic, self._dynamic_columns), (self.friction, self._friction_columns)

    def position_part(self, x1, x2, diag: bool = False) -> torch.Tensor:
        """``Π_b k_MPK^(2)`` over the joints' position inputs."""
        out = None
        for kernel, cols in self._kernels()[0]:
            # (…, N, n_joints, n_in) -> (…, n_joints, N, n_in): one batch member per joint; then the product of
            # the n_joints × 2 linear factors in one reduction
            f = kernel.factors(x1[..., cols].transpose(-3, -2), x2[..., cols].transpose(-3, -2), diag=diag)
            k = _product(f.flatten(-4 if not diag else -3, -3 if not diag else -2), -2 if diag else -3)
            out = k if out is None else out * k
        return out

    def rigid_part(self, x1, x2, diag: bool = False) -> torch.Tensor:
        """The GIP kernel of eq. 6 (no friction)."""
        c = self._dynamic_columns
        return self.position_part(x1, x2, diag) * self.dynamic.forward(x1[..., c], x2[..., c], diag=diag)

    def friction_part(self, x1, x2, diag: bool = False) -> torch.Tensor:
        """The friction kernel (zeros without friction)."""
        if self.friction is None:
            shape = x1.shape[:-1] if diag else (*x1.shape[:-1], x2.shape[-2])
            return torch.zeros(shape, dtype=x1.dtype)
        c = self._friction_columns
        return self.friction.forward(x1[..., c], x2[..., c], diag=diag)

    def forward(self, x1, x2, diag: bool = False, last_dim_is_batch: bool = False, **params) -> torch.Tensor:
        if last_dim_is_batch:
            raise NotImplementedError("GIPKernel does not take last_dim_is_batch")
        out = self.rigid_part(x1, x2, diag)
        return out if self.friction is None else out + self.friction_part(x1, x2, diag)

    def initialize_from(self, x: torch.Tensor) -> None:
        """Data-scaled starting hyperparameters: each linear factor ``σ² + xᵀΣx`` about 1 on the data ``x``
        (N, n_features), its weight split evenly over its inputs, the two factors of an order-2 MPK distinct."""
        second = x.pow(2).mean(0)
        second = torch.where(second > 1e-12, second, torch.ones_like(second))
        pos, dynamic, friction = self._kernels()
        for kernel, cols in (*pos, dynamic, *([friction] if self.friction is not None else [])):
            base = 0.5 / (cols.shape[-1] * second[cols])
            kernel.weights = torch.stack([base * (1.0 + 0.5 * s) for s in range(kernel.order)], dim=-2)
            if kernel.has_offset:
                offset = torch.tensor([0.5 / (1.0 + 0.5 * s) for s in range(kernel.order)], dtype=_DTYPE)
                kernel.offset = offset.expand(*kernel.batch_shape, kernel.order)


class _InducingPointKernel(gpytorch.kernels.InducingPointKernel):
    """gpytorch's SGPR kernel with its base kernel's batch shape (gpytorch would broadcast the GIP kernel's
    internal per-joint batches into it)."""

    @property
    def batch_shape(self) -> torch.Size:
        return self.base_kernel.batch_shape

    @batch_shape.setter
    def batch_shape(self, value) -> None:
        self._batch_shape = torch.Size(value)


class JointGP(gpytorch.models.ExactGP):
    """The GP of one joint torque: zero mean, a kernel, a Gaussian likelihood; exact, or SGPR (Titsias 2009)
    through gpytorch's ``InducingPointKernel`` when ``inducing_points`` are given (kept fixed: every joint's GP
    shares them, so the posterior mean is one ``k(x*, Z) α_Z`` per joint).

    Parameters
    ----------
    x : (N, n_features) tensor
        Training inputs (:meth:`GIPLayout.features`).
    y : (N,) tensor
        Training torques of the joint, scaled (dimensionless).
    kernel : gpytorch.kernels.Kernel
        A :class:`GIPKernel` (or the RBF baseline's kernel).
    noise_floor : float
        Lower bound of the noise variance (of the scaled torques).
    inducing_points : (m, n_features) tensor, optional
        ``Z`` of the SGPR approximation; None: the exact GP.
    """

    def __init__(self, x: torch.Tensor, y: torch.Tensor, kernel: GIPKernel, noise_floor: float,
                 inducing_points: torch.Tensor | None = None):
        likelihood = gpytorch.likelihoods.GaussianLikelihood(
            noise_constraint=gpytorch.constraints.GreaterThan(noise_floor))
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.inducing = inducing_points is not None
        if self.inducing:
            kernel = _InducingPointKernel(kernel, inducing_points.clone(), likelihood)
            kernel.inducing_points.requires_grad_(False)
        self.covar_module = kernel

    @property
    def base_kernel(self) -> gpytorch.kernels.Kernel:
        """The GIP (or RBF) kernel itself, also under the SGPR wrapper."""
        return self.covar_module.base_kernel if self.inducing else self.covar_module

    @property
    def inducing_points(self) -> torch.Tensor | None:
        """``Z`` (m, n_features), or None for the exact GP."""
        return self.covar_module.inducing_points.detach() if self.inducing else None

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


@dataclass(frozen=True)
class GPPosterior:
    """Posterior of the joint torques at N states.

    Attributes
    ----------
    mean : (N, n) N·m (N on prismatic joints)
        Posterior mean (with ``prior=True``: CAD ``rnea`` plus the GP's mean).
    variance : (N, n) N²·m²
        Posterior variance of the latent torque (noise excluded).
    """

    mean: np.ndarray
    variance: np.ndarray

    def __post_init__(self):
        if np.shape(self.mean) != np.shape(self.variance):
            raise ValueError(f"mean and variance have shapes {np.shape(self.mean)}, {np.shape(self.variance)}")

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.variance)



@dataclass(frozen=True)
class GPSettings(Config):
    """Settings shared by the exact-GP families (:class:`GIPModel`, :class:`RBFGPModel`).

    Attributes
    ----------
    prior : bool
        Learn the residual ``τ − rnea(q, q̇, q̈)`` of the robot's own (CAD) model; the CAD terms are added back.
    optimizer : {"lbfgs", "adam"}
        Marginal-likelihood maximiser: torch's L-BFGS with a strong-Wolfe line search, or Adam.
    iterations : int
        L-BFGS iterations (function evaluations are at most 1.25× that) or Adam steps, per joint; 0 keeps the
        data-scaled starting hyperparameters.
    learning_rate : float
        Adam's step size (L-BFGS takes steps of 1 with its line search).
    noise_floor : float
        Lower bound of the noise variance, as a fraction of the joint torque's mean square.
    jitter : float
        First diagonal jitter gpytorch adds when a Cholesky factorisation fails (then ×10, three tries), as a
        fraction of the scaled torques' variance.
    approximation : {"auto", "exact", "inducing"}
        ``"exact"``: the exact GP (O(N³) time, O(N²) memory); ``"inducing"``: the SGPR approximation on
        ``n_inducing`` inducing points (O(N m²)); ``"auto"``: exact up to :data:`EXACT_LIMIT` samples, inducing
        above (with a warning).
    n_inducing : int
        ``m``, the number of inducing points: a seeded random subset of the training inputs, kept fixed (all
        of them, in order, when ``m >= N``).
    seed : int
        Seed of the inducing-point subset.
    """

    prior: bool = False
    optimizer: str = "lbfgs"
    iterations: int = 50
    learning_rate: float = 0.05
    noise_floor: float = 1e-8
    jitter: float = 1e-8
    approximation: str = "auto"
    n_inducing: int = 1000
    seed: int = 0

    def __post_init__(self):
        self.require(isinstance(self.prior, bool), "prior", "true or false")
        self.require(self.optimizer in OPTIMIZERS, "optimizer", f"one of {', '.join(OPTIMIZERS)}")
        self.require(is_integer(self.iterations) and self.iterations >= 0, "iterations", "an integer >= 0")
        for name in ("learning_rate", "noise_floor", "jitter"):
            value = getattr(self, name)
            self.require(is_number(value) and np.isfinite(value) and value > 0, name, "a finite number > 0")
        self.require(self.approximation in APPROXIMATIONS, "approximation", f"one of {', '.join(APPROXIMATIONS)}")
        self.require(is_integer(self.n_inducing) and self.n_inducing >= 1, "n_inducing", "an integer >= 1")
        self.require(is_integer(self.seed), "seed", "an integer")


@dataclass(frozen=True)
class GIPSettings(GPSettings):
    """Settings of :class:`GIPModel`: those of :class:`GPSettings` and

    Attributes
    ----------
    friction : bool
        Add the friction kernel of sec. 6.2 to each joint's GP.
    joint_kinds : tuple of {"revolute", "prismatic"}, optional
        The joints of a robot-free model (``GIPModel(None, ...)``, data without a URDF such as SARCOS); with a
        robot it must be None or equal the robot's (:func:`joint_kinds`).
    """

    friction: bool = False
    joint_kinds: tuple[str, ...] | None = None

    def __post_init__(self):
        super().__post_init__()
        self.require(isinstance(self.friction, bool), "friction", "true or false")
        if self.joint_kinds is not None:
            if isinstance(self.joint_kinds, list):
                object.__setattr__(self, "joint_kinds", tuple(self.joint_kinds))
            self.require(isinstance(self.joint_kinds, tuple) and len(self.joint_kinds) > 0
                         and all(k in JOINT_KINDS for k in self.joint_kinds), "joint_kinds",
                         f"None or a non-empty list of {' / '.join(JOINT_KINDS)}")


@dataclass(frozen=True)
class RBFGPSettings(GPSettings):
    """Settings of :class:`RBFGPModel`: those of :class:`GPSettings` (a black box has no friction kernel) and

    Attributes
    ----------
    n_dof : int, optional
        The joint count of a robot-free model (``RBFGPModel(None, ...)``); with a robot None or its ``nv``.
    """

    n_dof: int | None = None

    def __post_init__(self):
        super().__post_init__()
        self.require(self.n_dof is None or (is_integer(self.n_dof) and self.n_dof >= 1), "n_dof",
                     "None or an integer >= 1")


class ExactGPModel(InverseDynamicsModel):
    """Base of the GP families: one gpytorch GP per joint torque, exact or SGPR (``GPSettings.approximation``).

    ``fit`` maximises each joint's marginal likelihood over its kernel hyperparameters and noise (gpytorch
    ``ExactMarginalLogLikelihood``, float64, Cholesky only; for SGPR the same object adds the inducing-point
    kernel's trace term, giving Titsias' collapsed bound), then keeps the weights ``α`` of the posterior mean
    ``k(x*, S) α`` on the support points ``S``:

    * exact: ``S = X``, ``α = (K_XX + σ²I)⁻¹ y``;
    * SGPR (``m`` fixed inducing points ``Z`` shared by every joint): ``S = Z``,
      ``α_Z = (σ² K_ZZ + K_ZX K_XZ)⁻¹ K_ZX y``, formed as ``L⁻ᵀ B⁻¹ A y`` with ``L Lᵀ = K_ZZ``,
      ``A = L⁻¹ K_ZX`` and ``B = σ²I + AAᵀ``; the predictive variance is
      ``k** − |L⁻¹k_Z*|² + σ² |L_B⁻¹ L⁻¹ k_Z*|²``.

    :meth:`posterior` adds the variance. A family fills ``_features`` (the GP inputs), ``_new_kernel``,
    ``_initialize``, ``_joint_count`` (the joints, from the robot or the settings) and ``_gp_decompose`` /
    ``_gp_mass_matrix`` / ``_gp_friction`` (the GPs' part, N·m; the CAD prior's terms are added here).
    Without a robot (``robot=None``, sizes from the settings) the GPs learn the data's ``tau``.

    Learned state: ``gps_`` (one :class:`JointGP` per joint), ``alpha_`` (n, N_s), ``x_train_`` (N_s, n_features)
    the support points (the training inputs, or the inducing points), ``approximation_`` ("exact" or
    "inducing"), ``y_scale_`` (n,) N·m (the root mean square of each joint's target), ``mll_`` (n,) the final
    marginal log-likelihood (SGPR: its lower bound) per sample of each joint (of the scaled torques),
    ``optimiser_`` one record per joint of the hyperparameter search: ``iterations`` and ``evaluations`` used,
    ``converged`` (L-BFGS stopped on its gradient / change tolerances before its iteration or evaluation limit;
    None for Adam's fixed steps and for 0 iterations) and ``stopped`` (``"tolerance"``, ``"iteration_limit"``,
    ``"failed_step"``, ``"fixed_steps"``, ``"none"``). A fit with a joint at its limit warns: its
    hyperparameters are not a maximum of the marginal likelihood.
    """

    trains = False
    weights_file = "weights.pt"

    def __init__(self, robot, settings=None, *, training=None, warm_start: bool = False):
        super().__init__(robot, settings, training=training, warm_start=warm_start)
        if training is not None:
            raise ConfigError(f"the {type(self).__name__} does not take a training config: pass training=None "
                              f"and set {self.Settings.__name__}.iterations / optimizer")
        if robot is None and self.settings.prior:
            raise ConfigError(f"{self.Settings.__name__}.prior=True needs a robot (its CAD model is the prior); "
                              "a robot-free GP learns the data's tau")
        self.kinds, self._n_dof = self._joint_count(robot)

    def _joint_count(self, robot) -> tuple[tuple[str, ...] | None, int]:
        """``(joint kinds or None, n_dof)`` of the robot or, robot-free, of the settings (ConfigError if neither,
        or if they contradict)."""
        raise NotImplementedError

    @property
    def n_dof(self) -> int:
        return self._n_dof

    def joint_name(self, joint: int) -> str:
        """The robot's name of joint ``joint`` (its index for a robot-free model)."""
        return self.robot.joint_names[joint] if self.robot is not None else str(joint)

    # ------------------------------------------------------------------------------------------ hooks
    def _features(self, q, v, a) -> torch.Tensor:
        """GP inputs (N, n_features), float64."""
        raise NotImplementedError

    @property
    def n_features(self) -> int:
        raise NotImplementedError

    def _new_kernel(self, joint: int) -> gpytorch.kernels.Kernel:
        raise NotImplementedError

    def _initialize(self, kernel, x: torch.Tensor) -> None:
        """Data-scaled starting hyperparameters of a new kernel."""
        raise NotImplementedError

    def _gp_decompose(self, q, v, a) -> TorqueDecomposition:
        raise NotImplementedError

    def _gp_mass_matrix(self, q) -> np.ndarray:
        raise NotImplementedError

    def _gp_friction(self, v) -> np.ndarray:
        return np.zeros_like(v)

    # ------------------------------------------------------------------------------------------- fit
    def _target(self, data) -> np.ndarray:
        """(N, n) what the GPs learn: the generalised force, less the CAD ``rnea`` with ``prior``."""
        if not hasattr(data, "q"):
            raise DatasetError(f"the {type(self).__name__} fits one robot's TrajectoryDataset")
        if data.nq != self.n_dof or data.nv != self.n_dof:
            raise DatasetError(f"data have nq={data.nq}, nv={data.nv}; this {type(self).__name__} has "
                               f"n_dof={self.n_dof}")
        y = generalized_force_target(data, self.robot).values
        if self.settings.prior:
            self.prior_ = cad_prior(self.robot)
            y = y - self.prior_.predict(data.q, data.v, data.a)
        return y

    def _approximation(self, n_samples: int) -> str:
        """``"exact"`` or ``"inducing"`` for ``n_samples`` training samples (``"auto"``: above
        :data:`EXACT_LIMIT`, with a warning)."""
        s = self.settings
        if s.approximation != "auto":
            return s.approximation
        if n_samples <= EXACT_LIMIT:
            return "exact"
        warnings.warn(f"{type(self).__name__}: {n_samples} training samples > {EXACT_LIMIT}: fitting the SGPR "
                      f"approximation on {min(s.n_inducing, n_samples)} inducing points (approximation='exact' "
                      "forces the exact GP)", UserWarning, stacklevel=4)
        return "inducing"

    def _inducing_inputs(self, x: torch.Tensor) -> torch.Tensor:
        """``Z`` (m, n_features): a seeded random subset of the training inputs (all of them when m >= N)."""
        N, m = x.shape[0], self.settings.n_inducing
        if m >= N:
            return x.clone()
        idx = np.sort(np.random.default_rng(self.settings.seed).choice(N, m, replace=False))
        return x[torch.as_tensor(idx)].clone()

    def _fit(self, data, val_data) -> None:
        y = self._target(data)
        x = self._features(data.q, data.v, data.a)
        approximation = self._approximation(x.shape[0])
        z = self._inducing_inputs(x) if approximation == "inducing" else None
        scale = np.sqrt(np.mean(y ** 2, axis=0))
        scale = np.where(scale > 0, scale, 1.0)
        previous = None if self._starts_from_scratch() else self.gps_
        gps, alphas, mll, factors, searches = [], [], [], [], []
        for j in range(self.n_dof):
            yj = torch.as_tensor(y[:, j] / scale[j], dtype=_DTYPE)
            gp = self._new_gp(x, yj, j, z)
            if previous is not None:  # the hyperparameters, also across approximations (exact <-> SGPR)
                gp.base_kernel.load_state_dict(previous[j].base_kernel.state_dict(), strict=False)
                gp.likelihood.load_state_dict(previous[j].likelihood.state_dict(), strict=False)
            else:
                self._initialize(gp.base_kernel, x)
                gp.likelihood.noise = max(1e-4, 10 * self.settings.noise_floor)
            value, search = self._optimise(gp, j)
            mll.append(value)
            searches.append(search)
            alpha, f = self._alpha(gp, j)
            alphas.append(alpha)
            factors.append(f)
            gps.append(gp)
        self.gps_, self.alpha_, self.x_train_ = gps, torch.stack(alphas), x if z is None else z
        self.approximation_, self.sgpr_factors_ = approximation, factors
        self.y_scale_, self.mll_, self.optimiser_ = scale, np.array(mll), searches
        self._warn_unconverged()

    def _warn_unconverged(self) -> None:
        """Warn when a joint's L-BFGS search stopped at its iteration / evaluation limit or at a failed step."""
        short = [f"{self.joint_name(j)} ({r['stopped']}, {r['iterations']} iterations)"
                 for j, r in enumerate(self.optimiser_) if r["converged"] is False]
        if short:
            warnings.warn(f"{self.family.upper()} GP: the marginal-likelihood search did not converge on "
                          f"{len(short)} of {self.n_dof} joints: {', '.join(short)}; their hyperparameters are not "
                          f"a maximum (raise {self.Settings.__name__}.iterations, now {self.settings.iterations})",
                          UserWarning, stacklevel=4)

    def _new_gp(self, x, y, joint: int, inducing_points: torch.Tensor | None = None) -> JointGP:
        return JointGP(x, y, self._new_kernel(joint), self.settings.noise_floor, inducing_points).to(_DTYPE)

    def _not_pd(self, gp: JointGP, joint: int, err: Exception) -> DatasetError:
        n = gp.train_inputs[0].shape[0]
        what = (f"the inducing-point matrix K_ZZ ({gp.inducing_points.shape[0]} points) or σ²K_ZZ + K_ZX K_XZ"
                if gp.inducing else "the kernel matrix K + σ²I")
        return DatasetError(f"{self.family.upper()} GP of joint {self.joint_name(joint)!r}: {what} of {n} samples "
                            f"is not positive definite even with jitter (from {self.settings.jitter:g}, 3 tries); "
                            "duplicate samples, a degenerate joint or too small a noise_floor / jitter "
                            f"({err})")

    def _optimise(self, gp: JointGP, joint: int) -> tuple[float, dict]:
        """Maximise the marginal likelihood (SGPR: Titsias' bound) of joint ``joint``'s GP; its final value per
        sample and the search's record (class docstring, ``optimiser_``)."""
        s = self.settings
        gp.train()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(gp.likelihood, gp)
        x, y = gp.train_inputs[0], gp.train_targets
        params = [p for p in gp.parameters() if p.requires_grad]
        search = {"iterations": 0, "evaluations": 0, "converged": None, "stopped": "none"}

        def loss_value():
            return -mll(gp(x), y)

        try:
            with _exact(s.jitter, low_rank=gp.inducing):
                if s.iterations and s.optimizer == "lbfgs":
                    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=s.iterations, line_search_fn="strong_wolfe",
                                            tolerance_grad=1e-5, tolerance_change=1e-9, history_size=20)
                    best = [float("inf"), {k: v.clone() for k, v in gp.state_dict().items()}]
                    # a Gaussian density with noise variance >= σ²_min is at most (2πσ²_min)^(-1/2) per sample:
                    # a value above it (seen: SGPR's bound at 5e8 on SARCOS) is a numerical breakdown, not a fit
                    ceiling = -0.5 * np.log(2 * np.pi * s.noise_floor)

                    def closure():
                        opt.zero_grad()
                        loss = loss_value()
                        value = float(loss.detach())
                        if not np.isfinite(value):
                            raise NanError(f"marginal likelihood {value}")
                        if -value > ceiling + 1e-9 * abs(ceiling):
                            raise NanError(f"marginal likelihood per sample {-value:.4g} above its ceiling "
                                           f"{ceiling:.4g} for the noise floor {s.noise_floor:g}")
                        if value < best[0]:
                            best[:] = [value, {k: v.detach().clone() for k, v in gp.state_dict().items()}]
                        loss.backward()
                        return loss

                    failed = None
                    try:
                        opt.step(closure)
                    except (NotPSDError, NanError) as err:  # a line-search trial left the positive-definite region
                        failed = err
                    state = opt.state[opt.param_groups[0]["params"][0]]
                    search["iterations"], search["evaluations"] = state.get("n_iter", 0), state.get("func_evals", 0)
                    at_limit = (search["iterations"] >= s.iterations
                                or search["evaluations"] >= opt.param_groups[0]["max_eval"])
                    search["stopped"] = "failed_step" if failed else "iteration_limit" if at_limit else "tolerance"
                    search["converged"] = search["stopped"] == "tolerance"
                    if failed is not None:
                        gp.load_state_dict(best[1])
                        warnings.warn(f"{self.family.upper()} GP of joint {self.joint_name(joint)!r}: L-BFGS stopped "
                                      f"at a failed step ({type(failed).__name__}); kept the best hyperparameters it "
                                      f"had reached (marginal likelihood per sample {-best[0]:.4g})",
                                      stacklevel=3)
                elif s.iterations:
                    search.update(iterations=s.iterations, evaluations=s.iterations, stopped="fixed_steps")
                    opt = torch.optim.Adam(params, lr=s.learning_rate)
                    for _ in range(s.iterations):
                        opt.zero_grad()
                        loss = loss_value()
                        loss.backward()
                        opt.step()
                with torch.no_grad():
                    value = -float(loss_value())
        except (NotPSDError, NanError) as err:
            raise self._not_pd(gp, joint, err) from err
        if not np.isfinite(value):
            raise self._not_pd(gp, joint, ValueError(f"marginal likelihood {value}"))
        return value, search

    def _alpha(self, gp: JointGP, joint: int) -> tuple[torch.Tensor, tuple | None]:
        """``α`` (N_s,) of the posterior mean and, for SGPR, the factors ``(L, L_B, σ²)`` of its variance.

        Exact: ``(K + σ²I)⁻¹ y``, gpytorch's own mean cache of the posterior. SGPR: ``L⁻ᵀ B⁻¹ A y`` (class
        docstring), ``K_ZX`` formed in blocks of samples.
        """
        gp.eval()
        try:
            with torch.no_grad(), _exact(self.settings.jitter):
                if not gp.inducing:
                    gp(gp.train_inputs[0][:1])
                    return gp.prediction_strategy.mean_cache.detach().clone(), None
                kernel, z = gp.base_kernel, gp.inducing_points
                x, y = gp.train_inputs[0], gp.train_targets
                noise = gp.likelihood.noise.detach().reshape(())
                L = psd_safe_cholesky(to_dense(kernel.forward(z, z)))
                AAt = torch.zeros(z.shape[0], z.shape[0], dtype=_DTYPE)
                Ay = torch.zeros(z.shape[0], dtype=_DTYPE)
                for s in self._blocks(x.shape[0], z.shape[0]):
                    A = torch.linalg.solve_triangular(L, to_dense(kernel.forward(z, x[s])), upper=False)
                    AAt += A @ A.T
                    Ay += A @ y[s]
                LB = psd_safe_cholesky(AAt + noise * torch.eye(z.shape[0], dtype=_DTYPE))
                u = torch.cholesky_solve(Ay[:, None], LB)
                alpha = torch.linalg.solve_triangular(L.T, u, upper=True)[:, 0]
                return alpha, (L, LB, noise)
        except (NotPSDError, NanError) as err:
            raise self._not_pd(gp, joint, err) from err

    def _blocks(self, n: int, width: int) -> list[slice]:
        """Slices of ``n`` samples such that a (14, block, width) kernel work array stays near 2·10⁷ numbers."""
        size = max(1, int(2e7 // (14 * max(width, 1))))
        return [slice(s, min(s + size, n)) for s in range(0, n, size)]

    # ------------------------------------------------------------------------------------- evaluation
    def _sizes(self) -> tuple[int, int]:
        return self.n_dof, self.n_dof

    def _decompose(self, q, v, a, robot=None) -> TorqueDecomposition:
        d = self._gp_decompose(q, v, a)
        if not self.settings.prior:
            return d
        p = self.prior_.decompose(q, v, a)
        return TorqueDecomposition(d.inertial + p.inertial, d.coriolis + p.coriolis, d.gravity + p.gravity,
                                   d.friction + p.friction)

    def _mass_matrix(self, q, robot=None) -> np.ndarray:
        H = self._gp_mass_matrix(q)
        return H + self.prior_.mass_matrix(q) if self.settings.prior else H

    def _friction(self, v, robot=None) -> np.ndarray:
        return self._gp_friction(v)

    def _chain_inertia(self, q, robot=None) -> dict:
        """Empty: the GPs learn torques, no body or chain inertia to report."""
        return {}

    def _batch(self, q, v, a):
        from ..data.batch import as_batch

        self._check_fitted()
        n = self.n_dof
        qb, vb, ab = as_batch(q, n, "q"), as_batch(v, n, "v"), as_batch(a, n, "a")
        if not (qb.shape[0] == vb.shape[0] == ab.shape[0]):
            raise DatasetError(f"q, v, a have different numbers of samples: {qb.shape[0]}, {vb.shape[0]}, {ab.shape[0]}")
        return qb, vb, ab

    def _mean(self, q, v, a) -> np.ndarray:
        """Posterior mean of the GPs (M, n) N·m at states (M, n), ``k(x*, S) α`` per joint."""
        x = self._features(q, v, a)
        with torch.no_grad():
            out = [torch.cat([gp.base_kernel.forward(x[s], self.x_train_) @ self.alpha_[j]
                              for s in self._blocks(x.shape[0], self.x_train_.shape[0])])
                   for j, gp in enumerate(self.gps_)]
        return torch.stack(out, -1).numpy() * self.y_scale_[None, :]

    def _sgpr_posterior(self, j: int, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """SGPR mean and latent variance of joint ``j``'s scaled torque at inputs x (M, n_features)."""
        kernel, z = self.gps_[j].base_kernel, self.x_train_
        L, LB, noise = self.sgpr_factors_[j]
        means, variances = [], []
        for s in self._blocks(x.shape[0], z.shape[0]):
            kzx = to_dense(kernel.forward(z, x[s]))
            v1 = torch.linalg.solve_triangular(L, kzx, upper=False)
            v2 = torch.linalg.solve_triangular(LB, v1, upper=False)
            means.append(kzx.T @ self.alpha_[j])
            kxx = to_dense(kernel.forward(x[s], x[s], diag=True))
            variances.append((kxx - v1.pow(2).sum(0) + noise * v2.pow(2).sum(0)).clamp_min(0.0))
        return torch.cat(means), torch.cat(variances)

    def posterior(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> GPPosterior:
        """Posterior mean and variance of the joint torques (exact: gpytorch's predictive distribution; SGPR:
        Titsias' predictive distribution, class docstring).

        Parameters
        ----------
        q, v, a : (N, n) or (n,)
            Positions (rad, m), velocities, accelerations.

        Returns
        -------
        GPPosterior
            ``mean``, ``variance`` (N, n) (or (n,) for one sample); the variance excludes the noise.
        """
        qb, vb, ab = self._batch(q, v, a)
        x = self._features(qb, vb, ab)
        means, variances = [], []
        with torch.no_grad(), _exact(self.settings.jitter):
            for j, gp in enumerate(self.gps_):
                if gp.inducing:
                    mean, var = self._sgpr_posterior(j, x)
                else:
                    gp.eval()
                    out = gp(x)
                    mean, var = out.mean, out.variance
                means.append(mean)
                variances.append(var)
        scale = self.y_scale_[None, :]
        mean = torch.stack(means, -1).numpy() * scale
        var = torch.stack(variances, -1).numpy() * scale ** 2
        if self.settings.prior:
            mean = mean + self.prior_.predict(qb, vb, ab)
        single = np.ndim(q) == 1
        return GPPosterior(mean[0], var[0]) if single else GPPosterior(mean, var)

    # ------------------------------------------------------------------------------------ persistence
    def _json_state(self) -> dict:
        return {"y_scale": self.y_scale_.tolist(), "mll": self.mll_.tolist(), "approximation": self.approximation_,
                "optimiser": self.optimiser_}

    def _write_state(self, folder) -> None:
        """``weights.pt``: every joint GP's state_dict (``joint<j>.``…, with the inducing points for SGPR) and
        the training inputs and targets."""
        from pathlib import Path

        from .persistence import save_weights

        state = {"x_train": self.gps_[0].train_inputs[0]}
        for j, gp in enumerate(self.gps_):
            state[f"y_train.{j}"] = gp.train_targets
            state.update({f"joint{j}.{k}": t for k, t in gp.state_dict().items()})
        save_weights(state, Path(folder) / self.weights_file)

    def _read_state(self, folder, meta: dict) -> None:
        """Rebuild the GPs from ``weights.pt`` and recompute ``α`` (one Cholesky per joint)."""
        from pathlib import Path

        from .persistence import load_weights

        path = Path(folder) / self.weights_file
        state = load_weights(path)
        n = self.n_dof
        try:
            approximation = meta["state"].get("approximation", "exact")  # saves before SGPR are exact
            if approximation not in ("exact", "inducing"):
                raise ValueError(f"approximation {approximation!r} is neither 'exact' nor 'inducing'")
            x = state["x_train"].to(_DTYPE)
            if x.ndim != 2 or x.shape[1] != self.n_features:
                raise ValueError(f"x_train has shape {tuple(x.shape)}, expected (N, {self.n_features})")
            z = state["joint0.covar_module.inducing_points"].to(_DTYPE) if approximation == "inducing" else None
            scale = np.asarray(meta["state"]["y_scale"], dtype=float).reshape(n)
            self.mll_ = np.asarray(meta["state"]["mll"], dtype=float).reshape(n)
            unknown = {"iterations": None, "evaluations": None, "converged": None, "stopped": "not_saved"}
            self.optimiser_ = list(meta["state"].get("optimiser") or [unknown] * n)  # saves before the record
            gps = []
            for j in range(n):
                gp = self._new_gp(x, state[f"y_train.{j}"].to(_DTYPE), j, z)
                prefix = f"joint{j}."
                gp.load_state_dict({k[len(prefix):]: t for k, t in state.items() if k.startswith(prefix)})
                gps.append(gp)
        except (KeyError, ValueError, TypeError, RuntimeError) as err:
            raise ConfigError(f"saved {self.family} model {path} does not fit the settings and robot of its "
                              f"model.json: {err}") from err
        self.gps_, self.y_scale_, self.approximation_ = gps, scale, approximation
        self.x_train_ = x if z is None else z
        alphas, self.sgpr_factors_ = zip(*(self._alpha(gp, j) for j, gp in enumerate(gps)))
        self.alpha_, self.sgpr_factors_ = torch.stack(alphas), list(self.sgpr_factors_)
        if self.settings.prior:
            self.prior_ = cad_prior(self.robot)


class GIPModel(ExactGPModel):
    """GP inverse dynamics of a fixed-base robot with the GIP kernel, one exact GP per joint (the contract of ``base``).

    The posterior mean is evaluated in the decomposed form of ``hybrid_felan.models.export.gp`` (one position
    kernel evaluation gives gravity, inertial and Coriolis terms; ``H_jk = w_jk γ_jk``), so ``predict`` is
    ``decompose(...).total`` exactly; :meth:`export` gives the same in NumPy.

    With the SGPR approximation the same holds with the inducing points as the support points (the mean is
    ``k(x*, Z) α_Z``), so the decomposition, the mass matrix and the export are those of the exact GP.

    Parameters
    ----------
    robot : RobotModel or None
        A fixed-base robot of revolute and prismatic joints (its CAD terms are the prior with ``prior=True``);
        None with ``settings.joint_kinds`` set (data without a URDF; ``prior`` must then be False).
    settings : GIPSettings, optional
    training : None
        The GP does not take a TrainingConfig.
    """

    family = "gip"
    Settings = GIPSettings

    def __init__(self, robot, settings: GIPSettings | None = None, *, training=None, warm_start: bool = False):
        super().__init__(robot, settings, training=training, warm_start=warm_start)
        self.layout = GIPLayout(self.kinds)

    def _joint_count(self, robot):
        given = self.settings.joint_kinds
        if robot is None:
            if given is None:
                raise ConfigError("the GIP model needs a robot or GIPSettings.joint_kinds (the joint kinds shape "
                                  "the kernel)")
            return given, len(given)
        kinds = joint_kinds(robot)
        if given is not None and tuple(given) != kinds:
            raise ConfigError(f"GIPSettings.joint_kinds={list(given)} contradicts robot {robot.name} (joint kinds "
                              f"{list(kinds)})")
        return kinds, len(kinds)

    def _features(self, q, v, a) -> torch.Tensor:
        return torch.as_tensor(self.layout.features(q, v, a), dtype=_DTYPE)

    @property
    def n_features(self) -> int:
        return self.layout.n_features

    def _new_kernel(self, joint: int) -> GIPKernel:
        return GIPKernel(self.layout, joint, friction=self.settings.friction)

    def _initialize(self, kernel, x) -> None:
        kernel.initialize_from(x)

    def _gamma(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """``β (M, n)`` and ``γ (M, n, n_d)`` of ``hybrid_felan.models.export.gp`` at positions q (M, n), scaled."""
        x = self._features(q, np.zeros_like(q), np.zeros_like(q))
        X = self.x_train_
        D = X[:, self.layout.dynamic_columns]
        scale = torch.as_tensor(self.y_scale_, dtype=_DTYPE)
        beta, gamma = [], []
        with torch.no_grad():
            for s in self._blocks(x.shape[0], X.shape[0] * self.n_dof):
                B = torch.stack([gp.base_kernel.position_part(x[s], X) * (self.alpha_[j] * scale[j])
                                 for j, gp in enumerate(self.gps_)], 1)  # (M, n, N)
                beta.append(B.sum(-1))
                gamma.append(B @ D)
        return torch.cat(beta), torch.cat(gamma)

    def _dynamic_hyper(self):
        """``(o (n,), w (n, n_d))`` of the order-1 kernels on ``[q̈, q̇_v]``."""
        with torch.no_grad():
            o = torch.stack([gp.base_kernel.dynamic.offset[0] for gp in self.gps_]).numpy()
            w = torch.stack([gp.base_kernel.dynamic.weights[0] for gp in self.gps_]).numpy()
        return o, w

    def _gp_decompose(self, q, v, a) -> TorqueDecomposition:
        """Seed's sec. 5 on the rigid part of the GPs' mean (the friction part apart)."""
        n = self.n_dof
        beta, gamma = (t.numpy() for t in self._gamma(q))
        o, w = self._dynamic_hyper()
        i, j = self.layout.pairs
        m = np.einsum("mk,jk,mjk->mj", a, w[:, :n], gamma[..., :n])
        c = np.einsum("mk,jk,mjk->mj", v[:, i] * v[:, j], w[:, n:], gamma[..., n:])
        return TorqueDecomposition(m, c, o * beta, self._gp_friction(v))

    def _gp_mass_matrix(self, q) -> np.ndarray:
        """``H_jk = w_jk γ_jk`` (not symmetrised: the GIP kernel does not impose it)."""
        n = self.n_dof
        _, w = self._dynamic_hyper()
        return w[:, :n] * self._gamma(q)[1].numpy()[..., :n]

    def _gp_friction(self, v) -> np.ndarray:
        if not self.settings.friction:
            return np.zeros_like(v)
        x = self._features(np.zeros_like(v), v, np.zeros_like(v))
        with torch.no_grad():
            out = [gp.base_kernel.friction_part(x, self.x_train_) @ self.alpha_[j] for j, gp in enumerate(self.gps_)]
        return torch.stack(out, -1).numpy() * self.y_scale_[None, :]

    def export(self, robot: str | None = None) -> GIPEvaluator:
        """The torch-free :class:`~hybrid_felan.models.export.GIPEvaluator` of the fitted GPs (SGPR: on the
        inducing points, with ``α_Z``: the same mean)."""
        self._check_fitted()
        if robot is not None and (self.robot is None or robot != self.robot.name):
            raise ConfigError(f"this GIPModel is of robot {None if self.robot is None else self.robot.name!r}, "
                              f"not {robot!r}")
        n, lay = self.n_dof, self.layout
        n_r, n_p = len(lay.revolute), len(lay.prismatic)

        def stack(get, shape):
            with torch.no_grad():
                return np.stack([get(gp.base_kernel).detach().numpy() if get(gp.base_kernel) is not None
                                 else np.zeros(shape) for gp in self.gps_]).reshape((n, *shape))

        group = {}
        for key, size, m in (("revolute", n_r, 2), ("prismatic", n_p, 1)):
            group[f"{key}_weights"] = stack(lambda k: None if getattr(k, key) is None else getattr(k, key).weights,
                                            (size, 2, m))
            group[f"{key}_offset"] = stack(lambda k: None if getattr(k, key) is None else getattr(k, key).offset,
                                           (size, 2))
        o, w = self._dynamic_hyper()
        friction = stack(lambda k: k.friction.weights, (2,)) if self.settings.friction else None
        alpha = self.alpha_.numpy() * self.y_scale_[:, None]
        return GIPEvaluator(lay.kinds, self.x_train_.numpy(), alpha, **group, dynamic_weights=w, dynamic_offset=o,
                            friction_weights=friction, prior=self.robot if self.settings.prior else None)


class RBFGPModel(ExactGPModel):
    """The seed's RBF-GP baseline: one exact GP per joint on ``x = [q, q̇, q̈]`` with an ARD squared-exponential
    kernel ``k(x, x') = s² exp(−½ Σ_k (x_k − x'_k)² / ℓ_k²)`` (gpytorch ``ScaleKernel(RBFKernel(ard_num_dims=3n))``).

    Same fitting machinery as :class:`GIPModel` (exact marginal likelihood, Cholesky); the torque decomposition
    is the zeroed-input one of a black box (``hybrid_felan.models.export.gp.zeroed_input_decomposition``),
    friction zero (with ``prior=True`` the CAD terms are added to each).

    Parameters
    ----------
    robot : RobotModel or None
        A fixed-base robot (its CAD terms are the prior with ``prior=True``); None with ``settings.n_dof`` set.
    settings : RBFGPSettings, optional
    training : None
    """

    family = "rbf_gp"
    Settings = RBFGPSettings

    def _joint_count(self, robot):
        n = self.settings.n_dof
        if robot is None:
            if n is None:
                raise ConfigError("the RBF-GP model needs a robot or RBFGPSettings.n_dof")
            return None, int(n)
        kinds = joint_kinds(robot)
        if n is not None and n != len(kinds):
            raise ConfigError(f"RBFGPSettings.n_dof={n} contradicts robot {robot.name} (nv={robot.nv})")
        return kinds, len(kinds)

    def _features(self, q, v, a) -> torch.Tensor:
        return torch.as_tensor(np.concatenate([q, v, a], axis=-1), dtype=_DTYPE)

    @property
    def n_features(self) -> int:
        return 3 * self.n_dof

    def _new_kernel(self, joint: int):
        return gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=self.n_features))

    def _initialize(self, kernel, x) -> None:
        """Length scales the inputs' standard deviations (1 where an input does not vary), output scale 1."""
        std = x.std(0) if x.shape[0] > 1 else torch.ones(x.shape[1], dtype=x.dtype)
        kernel.base_kernel.lengthscale = torch.where(std > 1e-9, std, torch.ones_like(std))[None]
        kernel.outputscale = 1.0

    def _gp_decompose(self, q, v, a) -> TorqueDecomposition:
        return zeroed_input_decomposition(self._mean, q, v, a)

    def _gp_mass_matrix(self, q) -> np.ndarray:
        return zeroed_input_mass_matrix(self._mean, q)
