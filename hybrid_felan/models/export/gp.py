"""NumPy evaluator of the GIP-kernel GP (``hybrid_felan.models.gp``), and the pieces the GP and DNN models share.

The posterior mean of joint ``j``'s GP is ``f_j(x*) = Σ_i α_ji k_j(x*, x_i)`` with ``α_j = (K_j + σ_j²I)⁻¹ y_j``
(scaled back to N·m). The GIP kernel is ``k_j = P_j(q*, q_i) · (o_j + d*ᵀ diag(w_j) d_i) + k_F``, ``d = [q̈, q̇_v]``
and ``P_j`` the product of the order-2 position MPKs, so with ``B_ji = α_ji P_j(q*, q_i)``::

    g_j = o_j Σ_i B_ji,   m_j = Σ_k w_jk q̈*_k γ_jk,   c_j = Σ_k w_j,n+k q̇*_v,k γ_j,n+k,   γ_j = Σ_i B_ji d_i,

the seed's sec. 5 terms (``g = f(q, 0, 0)``, ``m = f(q, 0, q̈) − g``, ``c = f(q, q̇, 0) − g``) from one position
kernel evaluation, ``H_jk = w_jk γ_jk`` and the friction kernel's part ``w_v,j q̇_j Σ_i α_ji q̇_ij +
w_s,j sign q̇_j Σ_i α_ji sign q̇_ij``. Each order-2 MPK ``(o₀ + (w₀∘z*)·z)(o₁ + (w₁∘z*)·z)`` on a joint's
position input ``z`` (``[cos q_b, sin q_b]`` or ``q_b``) is evaluated as ``c(z*)·[1, z, z⊗z]`` with training
features ``[1, z, z⊗z]`` kept, so one sample costs one small matrix product per joint, for every GP at once.

Also here, torch-free and shared by the GP and DNN models: :class:`GIPLayout` (the GIP inputs), :func:`cad_prior`
(the CAD model the residual GPs add back) and the zeroed-input decomposition of black-box models
(:func:`zeroed_input_decomposition`, :func:`zeroed_input_mass_matrix`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ...data.decomposition import TorqueDecomposition
from ...errors import ConfigError
from ._base import NumpyEvaluator

__all__ = ["GIPLayout", "GIPEvaluator", "JOINT_KINDS", "cad_prior", "zeroed_input_decomposition",
           "zeroed_input_mass_matrix"]

JOINT_KINDS = ("revolute", "prismatic")


@dataclass(frozen=True)
class GIPLayout:
    """Columns of the GP input ``x̄ = [cos q_r, sin q_r, q_p, q̈, q̇_v, q̇, sign q̇]`` of one robot.

    Attributes
    ----------
    kinds : tuple of str
        ``"revolute"`` / ``"prismatic"`` per joint (``hybrid_felan.models.gp.joint_kinds``).
    """

    kinds: tuple[str, ...]

    def __post_init__(self):
        if not self.kinds or any(k not in JOINT_KINDS for k in self.kinds):
            raise ConfigError(f"GIPLayout.kinds must be a non-empty list of 'revolute' / 'prismatic', got {self.kinds!r}")
        object.__setattr__(self, "kinds", tuple(self.kinds))

    @property
    def n_dof(self) -> int:
        return len(self.kinds)

    @property
    def revolute(self) -> np.ndarray:
        """(N_r,) int: the revolute joints."""
        return np.array([i for i, k in enumerate(self.kinds) if k == "revolute"], dtype=int)

    @property
    def prismatic(self) -> np.ndarray:
        """(N_p,) int: the prismatic joints."""
        return np.array([i for i, k in enumerate(self.kinds) if k == "prismatic"], dtype=int)

    @property
    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """``(i, j)`` with ``i <= j``, row-major: the factors of ``q̇_v``, n(n+1)/2 each."""
        return np.triu_indices(self.n_dof)

    @property
    def n_features(self) -> int:
        n = self.n_dof
        return 2 * len(self.revolute) + len(self.prismatic) + n + n * (n + 1) // 2 + 2 * n

    def position_columns(self, joint: int) -> list[int]:
        """Columns of joint ``joint``'s position kernel: ``[cos, sin]`` (revolute) or ``[q]`` (prismatic)."""
        n_r = len(self.revolute)
        if self.kinds[joint] == "revolute":
            b = int(np.flatnonzero(self.revolute == joint)[0])
            return [b, n_r + b]
        return [2 * n_r + int(np.flatnonzero(self.prismatic == joint)[0])]

    @property
    def dynamic_columns(self) -> slice:
        """Columns of ``[q̈, q̇_v]`` (the order-1 kernel)."""
        start = 2 * len(self.revolute) + len(self.prismatic)
        n = self.n_dof
        return slice(start, start + n + n * (n + 1) // 2)

    def friction_columns(self, joint: int) -> list[int]:
        """Columns ``[q̇_joint, sign q̇_joint]`` of the friction kernel of joint ``joint``'s GP."""
        v0 = self.dynamic_columns.stop
        return [v0 + joint, v0 + self.n_dof + joint]

    def features(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """The GP inputs ``x̄`` (N, n_features), float64, of positions ``q`` (rad or m), velocities ``v`` and
        accelerations ``a`` (N, n_dof) each."""
        q, v, a = (np.asarray(x, dtype=float) for x in (q, v, a))
        r, p = self.revolute, self.prismatic
        i, j = self.pairs
        return np.concatenate([np.cos(q[:, r]), np.sin(q[:, r]), q[:, p], a, v[:, i] * v[:, j], v, np.sign(v)],
                              axis=-1)


def cad_prior(robot):
    """The robot's own rigid-body model without friction, as a fitted :class:`NominalModel` (its ``fit`` only
    checks the robot: one sample at rest suffices) — the prior the residual GPs add back."""
    from ...data.dataset import TrajectoryDataset
    from ..nominal import NominalModel

    zero = np.zeros((1, robot.nv))
    rest = TrajectoryDataset(t=np.zeros(1), q=robot.neutral()[None], v=zero, a=zero, tau=zero, robot=robot.name)
    return NominalModel(robot).fit(rest)


def zeroed_input_decomposition(f: Callable, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> TorqueDecomposition:
    """The seed's sec. 5 decomposition of a black-box inverse dynamics ``f(q, q̇, q̈)`` (batched, (N, n) -> (N, n)).

    ``g = f(q, 0, 0)``, ``m = f(q, 0, q̈) − g`` and ``c = f(q, q̇, q̈) − f(q, 0, q̈)``, friction zero (a black box
    cannot separate it): the terms sum to ``f(q, q̇, q̈)``. ``c`` equals the seed's ``f(q, q̇, 0) − g`` when ``f`` is
    additive in ``q̇`` and ``q̈`` (as rigid-body dynamics are); it also carries a fitted model's cross terms.
    One call of ``f`` on the 3N stacked inputs.
    """
    n, zero = q.shape[0], np.zeros_like(v)
    out = f(np.concatenate([q, q, q]), np.concatenate([zero, zero, v]), np.concatenate([zero, a, a]))
    g, fa, fva = out[:n], out[n:2 * n], out[2 * n:]
    return TorqueDecomposition(fa - g, fva - fa, g, np.zeros_like(g))


def zeroed_input_mass_matrix(f: Callable, q: np.ndarray) -> np.ndarray:
    """``H(q)`` (N, n, n) of a black-box ``f``, column by column: ``H e_k = f(q, 0, e_k) − f(q, 0, 0)`` (one call
    of ``f`` on N(n+1) stacked inputs; ``H q̈ = m(q, q̈)`` only where ``f`` is linear in ``q̈``)."""
    N, n = q.shape
    a = np.concatenate([np.zeros((N, n)), np.repeat(np.eye(n)[None], N, 0).reshape(N * n, n)])
    out = f(np.concatenate([q, np.repeat(q, n, axis=0)]), np.zeros_like(a), a)
    g, cols = out[:N], out[N:].reshape(N, n, n)  # cols[s, k] = f(q_s, 0, e_k)
    return (cols - g[:, None, :]).transpose(0, 2, 1)


def _quadratic_features(z: np.ndarray) -> np.ndarray:
    """``[1, z, vec(z ⊗ z)]`` (..., 1 + m + m²) of inputs z (..., m)."""
    outer = (z[..., :, None] * z[..., None, :]).reshape(z.shape[:-1] + (-1,))
    return np.concatenate([np.ones(z.shape[:-1] + (1,)), z, outer], axis=-1)


def _quadratic_coefficients(z: np.ndarray, weights: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Coefficients ``c`` with ``(o₀ + (w₀∘z)·z')(o₁ + (w₁∘z)·z') = c·[1, z', z'⊗z']``.

    z (M, B, m) inputs of B joints; weights (n, B, 2, m), offset (n, B, 2) of n GPs -> (M, n, B, 1 + m + m²).
    """
    u = z[:, None, :, None, :] * weights[None]  # (M, n, B, 2, m)
    u0, u1 = u[..., 0, :], u[..., 1, :]
    o0, o1 = offset[None, ..., 0:1], offset[None, ..., 1:2]
    outer = (u0[..., :, None] * u1[..., None, :]).reshape(u0.shape[:-1] + (-1,))
    const = np.broadcast_to(o0 * o1, u0.shape[:-1] + (1,))
    return np.concatenate([const, o0 * u1 + o1 * u0, outer], axis=-1)


class GIPEvaluator(NumpyEvaluator):
    """Torch-free posterior mean of a fitted :class:`~hybrid_felan.models.gp.GIPModel` (``nq = nv = n``).

    Build it with ``GIPModel.export()`` or :meth:`load`.

    Parameters
    ----------
    kinds : tuple of str
        ``"revolute"`` / ``"prismatic"`` per joint.
    x_train : (N, n_features)
        Training inputs (:meth:`GIPLayout.features`).
    alpha : (n, N) N·m
        ``(K_j + σ_j²I)⁻¹ y_j`` per joint, times the joint's torque scale.
    revolute_weights, revolute_offset : (n, N_r, 2, 2), (n, N_r, 2)
        Diagonal weights and offsets of the order-2 MPKs on ``[cos q_b, sin q_b]``, GP by GP.
    prismatic_weights, prismatic_offset : (n, N_p, 2, 1), (n, N_p, 2)
        The same on ``q_b`` of the prismatic joints.
    dynamic_weights, dynamic_offset : (n, n + n(n+1)/2), (n,)
        The order-1 MPK on ``[q̈, q̇_v]``.
    friction_weights : (n, 2) or None
        ``[w_v, w_s]`` of each GP's friction kernel on ``[q̇_j, sign q̇_j]``; None: no friction kernel.
    prior : RobotModel or None
        The CAD robot whose rigid-body terms are added (a GP on the residual of the CAD model).
    chunk : int
        Samples per block of a batch (bounds the (chunk, n, N_r, N) work array).
    """

    families = ("gip",)
    family = "gip"

    def __init__(self, kinds, x_train, alpha, *, revolute_weights, revolute_offset, prismatic_weights,
                 prismatic_offset, dynamic_weights, dynamic_offset, friction_weights=None, prior=None,
                 chunk: int = 64):
        self.layout = layout = GIPLayout(tuple(kinds))
        n = self.n_dof = self.nq = self.nv = layout.n_dof
        self.x_train = np.array(x_train, float)
        self.alpha = np.array(alpha, float)
        N = self.x_train.shape[0]
        if self.x_train.shape != (N, layout.n_features) or self.alpha.shape != (n, N):
            raise ConfigError(f"GIP evaluator of {n} joints: x_train {self.x_train.shape} must be (N, "
                              f"{layout.n_features}) and alpha {self.alpha.shape} must be ({n}, N)")
        n_r, n_p, n_d = len(layout.revolute), len(layout.prismatic), layout.dynamic_columns.stop - layout.dynamic_columns.start
        self.hyper = {k: np.array(x, float).reshape(shape) for k, x, shape in (
            ("revolute_weights", revolute_weights, (n, n_r, 2, 2)), ("revolute_offset", revolute_offset, (n, n_r, 2)),
            ("prismatic_weights", prismatic_weights, (n, n_p, 2, 1)),
            ("prismatic_offset", prismatic_offset, (n, n_p, 2)),
            ("dynamic_weights", dynamic_weights, (n, n_d)), ("dynamic_offset", dynamic_offset, (n,)))}
        self.has_friction = friction_weights is not None
        self.friction_weights = np.zeros((n, 2)) if friction_weights is None else \
            np.array(friction_weights, float).reshape(n, 2)
        self.prior = prior
        self._prior = None if prior is None else cad_prior(prior)
        self.chunk = int(chunk)
        self._prepare()

    def _prepare(self):
        """Training-side arrays: position features per joint group, ``[1, d_i]``, the friction sums."""
        lay, x = self.layout, self.x_train
        n = self.n_dof
        # per joint group: (its joints, revolute?, training features (B, 1+m+m², N), D (B, n, 1+m+m²)) with
        # c(z*) = D ∘ [1, z*, z*⊗z*] the coefficients of (o₀ + (w₀∘z*)·z)(o₁ + (w₁∘z*)·z) = c(z*)·[1, z, z⊗z]:
        # D = [o₀o₁, o₀w₁ + o₁w₀, vec(w₀ ⊗ w₁)]
        self._groups = []
        for joints, key in ((lay.revolute, "revolute"), (lay.prismatic, "prismatic")):
            if len(joints):
                cols = np.array([lay.position_columns(int(b)) for b in joints])
                phi = np.ascontiguousarray(_quadratic_features(x[:, cols].transpose(1, 0, 2)).transpose(0, 2, 1))
                w = self.hyper[f"{key}_weights"].transpose(1, 0, 2, 3)  # (B, n, 2, m)
                o = self.hyper[f"{key}_offset"].transpose(1, 0, 2)  # (B, n, 2)
                w0, w1, o0, o1 = w[:, :, 0], w[:, :, 1], o[..., 0:1], o[..., 1:2]
                outer = (w0[..., :, None] * w1[..., None, :]).reshape(w0.shape[:2] + (-1,))
                D = np.ascontiguousarray(np.concatenate([o0 * o1, o0 * w1 + o1 * w0, outer], -1))
                self._groups.append((joints, key == "revolute", phi, D))
        # [1, q̈, q̇_v] per training sample: one product gives Σ_i B_ji and γ_j
        self._d_train = np.ascontiguousarray(np.concatenate([np.ones((x.shape[0], 1)), x[:, lay.dynamic_columns]], 1))
        fcols = np.array([lay.friction_columns(j) for j in range(n)])  # (n, 2)
        # Σ_i α_ji [q̇_ij, sign q̇_ij]: the friction part is w_v q̇ ρ_v + w_s sign(q̇) ρ_s
        rho = np.einsum("ji,jik->jk", self.alpha, x[:, fcols].transpose(1, 0, 2))
        self._friction_coef = self.friction_weights * rho  # (n, 2): [viscous, sign] coefficient per joint
        # [o_j, w_j]: the gravity, inertial and Coriolis weights of [1, q̈, q̇_v]
        self._w_dyn = np.concatenate([self.hyper["dynamic_offset"][:, None], self.hyper["dynamic_weights"]], 1)
        self._pairs = lay.pairs

    # ------------------------------------------------------------------------------------------ kernel
    def _gamma(self, q: np.ndarray) -> np.ndarray:
        """``[Σ_i B_ji, γ_j] ∘ [o_j, w_j]`` (M, n, 1 + n_d) at positions q (M, n): the weighted sums whose
        dot products with ``[1, q̈*, q̇*_v]`` split into gravity, inertial and Coriolis terms."""
        M, n = q.shape[0], self.n_dof
        P = None
        for joints, revolute, phi, D in self._groups:
            qb = q[:, joints].T  # (B, M)
            z = np.stack([np.cos(qb), np.sin(qb)], -1) if revolute else qb[..., None]  # (B, M, m)
            coef = (_quadratic_features(z)[:, :, None, :] * D[:, None]).reshape(D.shape[0], M * n, -1)
            B = D.shape[0]
            k = np.matmul(coef, phi)  # (B, M·n, N): each joint's order-2 MPK, for every GP
            k = np.multiply.reduce(k, axis=0) if B > 1 else k[0]
            P = k if P is None else P * k
        G = (P.reshape(M, n, -1) * self.alpha) @ self._d_train  # (M, n, 1 + n_d)
        return G * self._w_dyn

    def _friction_part(self, v):
        c = self._friction_coef
        return c[:, 0] * v + c[:, 1] * np.sign(v)

    def _gp_terms(self, q, v, a):
        """GP inertial, Coriolis, gravity, friction of a batch (M, n)."""
        n = self.n_dof
        G = self._gamma(q)
        i, j = self._pairs
        m = (G[..., 1:1 + n] * a[:, None, :]).sum(-1)
        c = (G[..., 1 + n:] * (v[:, i] * v[:, j])[:, None, :]).sum(-1)
        return m, c, G[..., 0], self._friction_part(v)

    # ------------------------------------------------------------------------------------------ hooks
    def _blocks(self, fn, *arrays):
        """``fn`` on one sample (as a batch of one) or on a batch in blocks of ``chunk`` samples."""
        single = arrays[0].ndim == 1
        arrays = [x[None] if single else x for x in arrays]
        N = arrays[0].shape[0]
        if N <= self.chunk:
            out = fn(*arrays)
        else:
            parts = [fn(*(x[s:s + self.chunk] for x in arrays)) for s in range(0, N, self.chunk)]
            out = tuple(np.concatenate(p) for p in zip(*parts)) if isinstance(parts[0], tuple) else np.concatenate(parts)
        if single:
            return tuple(x[0] for x in out) if isinstance(out, tuple) else out[0]
        return out

    def _terms(self, q, v, a):
        m, c, g, f = self._blocks(self._gp_terms, q, v, a)
        if self._prior is not None:
            d = self._prior.decompose(q, v, a)
            m, c, g, f = m + d.inertial, c + d.coriolis, g + d.gravity, f + d.friction
        return m, c, g, f

    def _inverse_dynamics(self, q, v, a):
        if q.ndim == 1 and self._prior is None:  # one sample: one weighted sum, no blocks
            i, j = self._pairs
            G = self._gamma(q[None])[0]
            return G @ np.concatenate([[1.0], a, v[i] * v[j]]) + self._friction_part(v)
        m, c, g, f = self._terms(q, v, a)
        return m + c + g + f  # the model's order of summation (TorqueDecomposition.total)

    def _mass_matrix(self, q):
        n = self.n_dof
        H = self._blocks(lambda x: self._gamma(x)[..., 1:1 + n], q)  # H_jk = w_jk γ_jk
        return H + self._prior.mass_matrix(q) if self._prior is not None else H

    def _friction(self, v):
        return self._friction_part(v)

    def _chain_inertia(self, q):
        """Empty: the GIP GP learns torques, no body or chain inertia."""
        return {}

    # ------------------------------------------------------------------------------------------ files
    def _header(self) -> dict:
        from ...robots.source import robot_source

        return {"kinds": list(self.layout.kinds), "has_friction": self.has_friction,
                "prior": None if self.prior is None else robot_source(self.prior).to_json()}

    def _arrays(self) -> dict:
        return {"x_train": self.x_train, "alpha": self.alpha, "friction_weights": self.friction_weights,
                **self.hyper}

    @classmethod
    def _from_file(cls, header, arrays, path):
        prior = None
        if header["prior"] is not None:
            from ...robots.source import build_robot

            prior = build_robot(header["prior"])
        hyper = {k: arrays[k] for k in ("revolute_weights", "revolute_offset", "prismatic_weights",
                                        "prismatic_offset", "dynamic_weights", "dynamic_offset")}
        return cls(header["kinds"], arrays["x_train"], arrays["alpha"], **hyper, prior=prior,
                   friction_weights=arrays["friction_weights"] if header["has_friction"] else None)
