"""NumPy evaluator of DeLaN (``hybrid_felan.models.delan``): ``H = LLᵀ + ε·1``, a potential ``V``, friction.

``τ = H q̈ + Ḣq̇ − ½∂(q̇ᵀHq̇)/∂q + ∂V/∂q + friction`` with ``Ḣq̇ = L̇(Lᵀq̇) + L(L̇ᵀq̇)`` from one tangent
pass of the network (``L̇`` along ``q̇``) and both gradients from one reverse pass of two cotangents
(``∂(½|Lᵀq̇|²)/∂L = q̇(Lᵀq̇)ᵀ`` on the lower triangle, and ``∂V/∂y``).

The torch network reads ``x = (q − c)/r`` (and ``cos q``, ``sin q`` of its trig joints) and scales its potential
output by ``s_V``; :func:`export_delan` folds both into the weights (``W₀ ← W₀ diag(1/r)``, ``b₀ ← b₀ − W₀ (c/r)``
on the scaled columns, the potential row of the last layer times ``s_V``), so the evaluator's inputs are
``q`` of the other joints, then ``cos q``, ``sin q`` of the trig joints: their tangent is ``(q̇, −sin q q̇, cos q q̇)``
and a cotangent ``x̄`` returns to ``q̄ = x̄_q`` and ``−sin q x̄_cos + cos q x̄_sin``. The per-joint heads
(:mod:`~hybrid_felan.models.export.heads`) add to the gravity (potential, offset) and friction terms.
"""

from __future__ import annotations

import numpy as np

from ...conventions import friction_torque
from ...errors import ConfigError
from ._base import NumpyEvaluator
from ._network import StackedMLP, as_numpy, mv, softplus_and_slope
from .heads import joint_heads_torque

__all__ = ["DeLaNEvaluator", "export_delan"]


class DeLaNEvaluator(NumpyEvaluator):
    """Torch-free DeLaN of a fixed-base robot with ``n_dof`` joints (``nq = nv = n_dof``).

    Parameters
    ----------
    layers : list of (W (out, in), b (out,))
        The network (``n_dof`` inputs, ``n_dof(n_dof+1)/2 + 1`` outputs: the diagonal of ``L`` (softplus),
        its strict lower triangle row by row, then ``V``).
    activation : str
    diag_eps : float
        ``ε`` of ``H = LLᵀ + ε·1``, kg·m².
    coulomb, viscous : (n_dof,) or None
        Joint friction (N·m and N·m·s/rad); None: no friction.
    heads : dict or None
        Coefficients of the per-joint heads (``JointHeads.coefficients``, NumPy); None: no heads.
    head_harmonics : int
        Harmonics of the potential and position-dependent friction heads.
    trig : (n_dof,) bool or None
        The joints the network reads as ``(cos q, sin q)`` (its inputs: ``q`` of the others, then ``cos q``,
        ``sin q`` of these); None: none (the network reads ``q``).
    """

    families = ("delan",)
    family = "delan"

    def __init__(self, layers, *, activation: str, diag_eps: float, coulomb=None, viscous=None,
                 heads: dict | None = None, head_harmonics: int = 3, trig=None):
        layers = [(np.array(W, float), np.array(b, float)) for W, b in layers]
        n_in = layers[0][0].shape[1]
        trig = np.zeros(n_in, dtype=bool) if trig is None else np.asarray(trig, dtype=bool).reshape(-1)
        n = n_in - int(trig.sum())
        if trig.size != n:
            raise ConfigError(f"a DeLaN network with {n_in} inputs and {int(trig.sum())} trig joints has "
                              f"{n} joints, but the trig mask has {trig.size} entries")
        self.trig = trig
        self._lin, self._trig = np.flatnonzero(~trig), np.flatnonzero(trig)
        if layers[-1][0].shape[0] != n * (n + 1) // 2 + 1:
            raise ConfigError(f"a DeLaN network on {n} joints has {n * (n + 1) // 2 + 1} outputs, got "
                              f"{layers[-1][0].shape[0]}")
        if (coulomb is None) != (viscous is None):
            raise ConfigError("give both coulomb and viscous friction, or neither")
        self.n_dof = self.nq = self.nv = n
        self.layers = layers
        self.activation = activation
        self.diag_eps = float(diag_eps)
        self.net = StackedMLP([(layers, np.arange(n_in))], n_in, activation)
        self.has_friction = coulomb is not None
        self.coulomb = np.zeros(n) if coulomb is None else np.array(coulomb, float).reshape(n)
        self.viscous = np.zeros(n) if viscous is None else np.array(viscous, float).reshape(n)
        self.heads = {k: np.array(c, float) for k, c in (heads or {}).items()}
        self.head_harmonics = int(head_harmonics)
        rows, cols = np.tril_indices(n, -1)
        self._diag = np.arange(n) * (n + 1)  # flat index of L[i, i]
        self._lower = rows * n + cols  # flat index of the strict lower triangle, row by row
        self._n_tril = n * (n + 1) // 2
        self._eye_eps = self.diag_eps * np.eye(n)
        # one-sample work arrays of this instance (scatter targets, the cotangent buffer)
        self._work = {"L": np.zeros(n * n), "Ld": np.zeros(n * n)}
        self._ybar = np.zeros((2, self.net.n_out))
        self._ybar[1, -1] = 1.0
        self._ybar1 = np.zeros((1, self.net.n_out))
        self._ybar1[0, -1] = 1.0

    # ------------------------------------------------------------------------------------------ pieces
    def _factor(self, key: str, y: np.ndarray, diag: np.ndarray) -> np.ndarray:
        """``L`` (..., n, n) (or its tangent) from outputs (..., n_out) with the given diagonal."""
        n = self.n_dof
        shape = y.shape[:-1] + (n * n,)
        if shape == (n * n,):  # one sample: this instance's own scatter target (off-pattern entries stay 0)
            L = self._work[key]
        else:
            L = np.zeros(shape)
        L[..., self._diag] = diag
        L[..., self._lower] = y[..., n:self._n_tril]
        return L.reshape(y.shape[:-1] + (n, n))

    def head_terms(self, q, v) -> tuple[np.ndarray, np.ndarray]:
        """N·m, ``(potential + offset, position-dependent friction)`` of the per-joint heads, each like ``v``."""
        conservative, dissipative = np.zeros_like(v), np.zeros_like(v)
        t = joint_heads_torque(q, v, self.heads, self.head_harmonics)
        for key in ("potential", "offset"):
            if key in t:
                conservative += t[key]
        if "position_friction" in t:
            dissipative += t["position_friction"]
        return conservative, dissipative

    def _inputs(self, q, v=None):
        """The network's inputs at ``q`` and (with ``v``) their tangent along ``q̇`` (``q``, ``q̇`` without trig joints)."""
        if not self._trig.size:
            return q, v
        qt = q[..., self._trig]
        c, s = np.cos(qt), np.sin(qt)
        x = np.concatenate([q[..., self._lin], c, s], -1)
        if v is None:
            return x, None
        vt = v[..., self._trig]
        return x, np.concatenate([v[..., self._lin], -s * vt, c * vt], -1)

    def _reverse(self, ybar, slopes, q):
        """Cotangents ``ȳ`` (..., k, n_out) pulled back to the joint positions: (..., k, n_dof)."""
        xbar = self.net.reverse(ybar, slopes)
        if not self._trig.size:
            return xbar
        n_lin, n_t = self._lin.size, self._trig.size
        qt = q[..., None, self._trig]
        out = np.empty(xbar.shape[:-1] + (self.n_dof,))
        out[..., self._lin] = xbar[..., :n_lin]
        out[..., self._trig] = -np.sin(qt) * xbar[..., n_lin:n_lin + n_t] + np.cos(qt) * xbar[..., n_lin + n_t:]
        return out

    # ------------------------------------------------------------------------------------------ hooks
    def _pass(self, q, v):
        """One tangent pass: ``L``, ``L̇`` (along q̇), ``u = Lᵀq̇``, ``q̇uᵀ`` flattened (the cotangent of ``L``),
        the diagonal's softplus slopes and the network's slopes."""
        n = self.n_dof
        y, yd, slopes = self.net.forward_tangent(*self._inputs(q, v))
        d, s = softplus_and_slope(y[..., :n])
        L = self._factor("L", y, d)
        Ld = self._factor("Ld", yd, s * yd[..., :n])
        u = mv(L.mT, v)
        G = (v[..., :, None] * u[..., None, :]).reshape(v.shape[:-1] + (n * n,))
        return L, Ld, u, G, s, slopes

    def _terms(self, q, v, a):
        n = self.n_dof
        L, Ld, u, G, s, slopes = self._pass(q, v)
        Lt = L.mT
        inertial = mv(L, mv(Lt, a)) + self.diag_eps * a
        hdot_v = mv(Ld, u) + mv(L, mv(Ld.mT, v))
        # cotangents ∂(½|Lᵀq̇|²)/∂y and ∂V/∂y, through one reverse pass
        if v.ndim == 1:
            ybar = self._ybar  # its second row, ∂V/∂y = [0, …, 0, 1], is set once
        else:
            ybar = np.zeros(v.shape[:-1] + (2, self.net.n_out))
            ybar[..., 1, -1] = 1.0
        ybar[..., 0, :n] = G[..., self._diag] * s
        ybar[..., 0, n:self._n_tril] = G[..., self._lower]
        grads = self._reverse(ybar, slopes, q)
        gravity, friction = grads[..., 1, :], self._friction(v)
        if self.heads:
            conservative, dissipative = self.head_terms(q, v)
            gravity, friction = gravity + conservative, friction + dissipative
        return inertial, hdot_v - grads[..., 0, :], gravity, friction

    def _inverse_dynamics(self, q, v, a):
        """``H a + Ḣq̇ − ½∂(q̇ᵀHq̇)/∂q + ∂V/∂q + friction`` with one cotangent ``∂(V − ½|Lᵀq̇|²)/∂y``."""
        n = self.n_dof
        L, Ld, u, G, s, slopes = self._pass(q, v)
        tau = mv(L, mv(L.mT, a) + mv(Ld.mT, v)) + mv(Ld, u) + self.diag_eps * a  # H a + Ḣq̇
        if v.ndim == 1:
            ybar = self._ybar1  # its last entry, ∂V/∂V = 1, is set once
        else:
            ybar = np.zeros(v.shape[:-1] + (1, self.net.n_out))
            ybar[..., -1] = 1.0
        ybar[..., 0, :n] = G[..., self._diag] * -s
        ybar[..., 0, n:self._n_tril] = -G[..., self._lower]
        tau += self._reverse(ybar, slopes, q)[..., 0, :]
        if self.has_friction:
            tau += friction_torque(v, self.coulomb, self.viscous)
        if self.heads:
            conservative, dissipative = self.head_terms(q, v)
            tau += conservative + dissipative
        return tau

    def _mass_matrix(self, q):
        y = self.net.forward(self._inputs(q)[0])
        L = self._factor("L", y, softplus_and_slope(y[..., :self.n_dof])[0])
        return L @ L.mT + self._eye_eps

    def _friction(self, v):
        if not self.has_friction:
            return np.zeros_like(v)
        return friction_torque(v, self.coulomb, self.viscous)

    def _chain_inertia(self, q):
        """Empty: DeLaN learns ``H(q)`` and a potential, no body or chain inertia."""
        return {}

    # ------------------------------------------------------------------------------------------ files
    def _header(self) -> dict:
        return {"n_dof": self.n_dof, "activation": self.activation, "diag_eps": self.diag_eps,
                "n_layers": len(self.layers), "has_friction": self.has_friction, "heads": sorted(self.heads),
                "head_harmonics": self.head_harmonics, "trig": self.trig.tolist()}

    def _arrays(self) -> dict:
        out = {"coulomb": self.coulomb, "viscous": self.viscous}
        for k, (W, b) in enumerate(self.layers):
            out[f"net/{k}/W"], out[f"net/{k}/b"] = W, b
        for name, c in self.heads.items():
            out[f"heads/{name}"] = c
        return out

    @classmethod
    def _from_file(cls, header, arrays, path):
        layers = [(arrays[f"net/{k}/W"], arrays[f"net/{k}/b"]) for k in range(header["n_layers"])]
        fr = header["has_friction"]
        # files written before the heads existed have neither key: no heads
        return cls(layers, activation=header["activation"], diag_eps=header["diag_eps"],
                   coulomb=arrays["coulomb"] if fr else None, viscous=arrays["viscous"] if fr else None,
                   heads={k: arrays[f"heads/{k}"] for k in header.get("heads", ())},
                   head_harmonics=header.get("head_harmonics", 3), trig=header.get("trig"))


def export_delan(module) -> DeLaNEvaluator:
    """The :class:`DeLaNEvaluator` of a ``hybrid_felan.models.delan.DeLaNNetwork`` (weights copied, the input
    scaling folded into the first layer and the potential scale into the last one's potential row)."""
    layers = [(as_numpy(layer.weight), as_numpy(layer.bias)) for layer in module.net.layers]
    trig = as_numpy(module.trig_mask).astype(bool)
    lin = ~trig
    inv_r = 1.0 / as_numpy(module.input_half_range)[lin]
    W0, b0 = layers[0]
    n_lin = int(lin.sum())
    W0 = W0.copy()
    b0 = b0 - W0[:, :n_lin] @ (as_numpy(module.input_centre)[lin] * inv_r)
    W0[:, :n_lin] *= inv_r
    layers[0] = (W0, b0)
    W, b = layers[-1]
    s_v = float(module.potential_scale)
    W[-1], b[-1] = s_v * W[-1], s_v * b[-1]
    f, h = module.friction, module.heads
    return DeLaNEvaluator(layers, activation=module.net.activation, diag_eps=module.diag_eps,
                          coulomb=None if f is None else as_numpy(f.coulomb),
                          viscous=None if f is None else as_numpy(f.viscous),
                          heads=None if h is None else {k: as_numpy(c) for k, c in h.coefficients().items()},
                          head_harmonics=3 if h is None else h.harmonics, trig=trig)
