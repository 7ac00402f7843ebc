"""NumPy evaluator of FeLaN and modular FeLaN (``hybrid_felan.models.felan``), one robot at a time.

The mass matrix is FeLaN's ``H = [[M, Aᵀ L], [Lᵀ A, LᵀL + diag(armature)]]``: ``L`` block-diagonal over the
chains (softplus diagonal), ``A = [A_L, A_R]`` the chains' base couplings, ``M`` the composite spatial inertia
``[[m·1, −[h]×], [[h]×, I]]``. The linear coupling is bounded, ``A_L = √m_g·raw·R_g⁻ᵀ`` with
``R_g R_gᵀ = 1 + rawᵀraw``, and the rotational inertia is ``I_g = A_RᵀA_R + (X R_gᵀ)(X R_gᵀ)ᵀ/m_g + P_g``
with ``X = [h_g]× − A_RᵀA_L``, per group ``g``: each chain (modular; plus the constant trunk) or the whole
robot (FeLaN, ``h`` and ``P`` from its all-joint network).

Coriolis forces ``Ḣν − ½∂(νᵀHν)/∂q + [V ×* (Hν)_B, 0]`` come from one tangent pass of the stacked networks
(``ẏ`` along ``q̇``, then the tangents of the blocks above, the Cholesky factor's by
``Ṙ = R·Φ(R⁻¹ṠR⁻ᵀ)``) and one reverse pass of the cotangent ``∂(½νᵀHν)/∂y`` (derived by hand through the
same blocks) together with that of the potential ``P = −g_Bᵀh``. Gravity: base rows ``[−m g_B, g_B × h]``.
"""

from __future__ import annotations

import numpy as np

from ...conventions import GRAVITY, friction_torque
from ...errors import ConfigError, unknown_name_error
from ._base import NumpyEvaluator
from ._network import StackedMLP, as_numpy, mv, softplus_and_slope

__all__ = ["FeLaNEvaluator", "export_felan", "SCHUR_FORMS"]

SCHUR_FORMS = ("cholesky", "inertia")
_EYE3 = np.eye(3)
_LOWER = np.tril(np.ones((3, 3)))
_HALF_LOWER = np.tril(np.ones((3, 3))) - 0.5 * np.eye(3)  # Φ: lower triangle, halved diagonal
_LS_FLAT = np.array([0, 4, 8, 3, 6, 7])  # tril_from_vector(·, 3): diagonal, then (1,0), (2,0), (2,1)
_SKEW9 = np.zeros((3, 9))  # [h]×.ravel() = h @ _SKEW9
for _i, _j, _k, _sign in ((0, 1, 2, -1), (0, 2, 1, 1), (1, 0, 2, 1), (1, 2, 0, -1), (2, 0, 1, -1), (2, 1, 0, 1)):
    _SKEW9[_k, 3 * _i + _j] = _sign
_CROSS93 = -_SKEW9.reshape(3, 3, 3).transpose(1, 2, 0).reshape(9, 3)  # (a ⊗ b).ravel() @ _CROSS93 = a × b


def _skew(h: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) with ``[h]× x = h × x``."""
    return (h @ _SKEW9).reshape(h.shape + (3,))


def _vee_antisymmetric(X: np.ndarray) -> np.ndarray:
    """``∂ tr(Xᵀ[h]×)/∂h`` of (..., 3, 3) matrices."""
    return X.reshape(X.shape[:-2] + (9,)) @ _SKEW9.T


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a × b`` of (..., 3) arrays."""
    outer = a[..., :, None] * b[..., None, :]
    return outer.reshape(outer.shape[:-2] + (9,)) @ _CROSS93


def _gravity_in_base(quat_xyzw: np.ndarray, gravity=GRAVITY) -> np.ndarray:
    """``R_Bᵀ g`` (..., 3): world gravity in the base frame, from base quaternions (..., 4) ``xyzw``
    (normalised first)."""
    qn = quat_xyzw / np.sqrt((quat_xyzw * quat_xyzw).sum(-1))[..., None]
    u, w = qn[..., :3], qn[..., 3:]
    g = np.asarray(gravity, float)
    t = 2.0 * _cross(u, np.broadcast_to(g, u.shape))  # Rᵀg = g − w t + u × t (the conjugate rotation)
    return g - w * t + _cross(u, t)


class FeLaNEvaluator(NumpyEvaluator):
    """Torch-free FeLaN or modular FeLaN of one floating-base robot (``nq = nv + 1``, base ``[xyz, xyzw]``).

    Parameters
    ----------
    robot : str
        Robot name.
    chains : list of (name, n_joints, v_start)
        The robot's chains in order: joint velocities ``ν[v_start : v_start + n_joints]``.
    chain_networks : dict name -> list of (W (out, in), b (out,))
        Each chain's network on its own joints: ``n(n+1)/2`` entries of ``L_k`` (diagonal first), ``6n`` of
        ``[raw, A_R]`` row by row, and, modular, ``h_k`` (3) and the factor of ``P_k`` (6).
    activation : str
    modular : bool
    diag_eps : float
        Added to the softplus diagonal of every ``L_k``; FeLaN also adds it to ``P``'s eigenvalues.
    schur_form : {"cholesky", "inertia"}
        ``P = L_PᵀL_P (+ε)`` or ``tr(Σ)·1 − Σ`` with ``Σ = L_PᵀL_P (+ε)``.
    chain_masses : dict name -> kg
        Modular: each chain's mass ``m_k``.
    base_mass, base_first_moment (3,), base_inertia (3, 3)
        Modular: the trunk's constant composite inertia (kg, kg·m, kg·m² about the base origin).
    total_mass : float
        FeLaN: the robot's mass (kg).
    composite_network : list of (W, b)
        FeLaN: the all-joint network (``h`` (3) then the factor of ``P`` (6)).
    armature : (n_joints,) or None
        kg·m², added to the joint diagonal of ``H``.
    coulomb, viscous : (n_joints,) or None
        Joint friction.
    """

    families = ("felan", "modular_felan")

    def __init__(self, robot: str, chains, chain_networks: dict, *, activation: str, modular: bool,
                 diag_eps: float, schur_form: str = "cholesky", chain_masses: dict | None = None,
                 base_mass: float | None = None, base_first_moment=None, base_inertia=None,
                 total_mass: float | None = None, composite_network=None, armature=None, coulomb=None,
                 viscous=None):
        if schur_form not in SCHUR_FORMS:
            raise unknown_name_error("schur_form", schur_form, SCHUR_FORMS, ConfigError)
        self.robot_name = str(robot)
        self.chains = [(str(n), int(k), int(s)) for n, k, s in chains]
        missing = [c for c, _, _ in self.chains if c not in chain_networks]
        if missing:
            raise ConfigError(f"FeLaN evaluator of {robot}: no network for chains {missing}")
        self.modular = bool(modular)
        self.family = "modular_felan" if self.modular else "felan"
        self.activation, self.diag_eps, self.schur_form = activation, float(diag_eps), schur_form
        self.chain_networks = {c: [(np.array(W, float), np.array(b, float)) for W, b in chain_networks[c]]
                               for c, _, _ in self.chains}
        nj = sum(k for _, k, _ in self.chains)
        self.n_joints, self.nv, self.nq = nj, nj + 6, nj + 7
        start = 6
        for _, k, s in sorted(self.chains, key=lambda c: c[2]):
            if s != start:
                raise ConfigError(f"FeLaN evaluator of {robot}: chains {self.chains} do not tile the joint "
                                  "velocities")
            start += k
        if self.modular:
            if chain_masses is None or base_mass is None or base_first_moment is None or base_inertia is None:
                raise ConfigError("a modular FeLaN evaluator needs chain_masses and the base's mass, first "
                                  "moment and inertia")
            self.chain_masses = {c: float(chain_masses[c]) for c, _, _ in self.chains}
            self.base_mass = float(base_mass)
            self.base_first_moment = np.array(base_first_moment, float).reshape(3)
            self.base_inertia = np.array(base_inertia, float).reshape(3, 3)
            self.composite_network = None
        else:
            if total_mass is None or composite_network is None:
                raise ConfigError("a FeLaN evaluator needs total_mass and composite_network")
            self.total_mass = float(total_mass)
            self.composite_network = [(np.array(W, float), np.array(b, float)) for W, b in composite_network]
        self.armature = None if armature is None else np.array(armature, float).reshape(nj)
        if (coulomb is None) != (viscous is None):
            raise ConfigError("give both coulomb and viscous friction, or neither")
        self.has_friction = coulomb is not None
        self.coulomb = np.zeros(nj) if coulomb is None else np.array(coulomb, float).reshape(nj)
        self.viscous = np.zeros(nj) if viscous is None else np.array(viscous, float).reshape(nj)
        self._prepare()

    # ------------------------------------------------------------------------------------------ setup
    def _prepare(self):
        """The stacked network and the index maps from its outputs to ``L``, ``A``, and each group's arrays."""
        nj = self.n_joints
        nets = []
        src = {"Ld": [], "Ldst": [], "Lo": [], "Lodst": [], "A": [], "h": [], "LS": []}
        rows_of = {}
        out = 0
        for name, n, vs in self.chains:
            j0 = vs - 6
            rows_of[name] = np.arange(j0, j0 + n)
            layers = self.chain_networks[name]
            nets.append((layers, rows_of[name]))
            nt = n * (n + 1) // 2
            src["Ld"] += list(out + np.arange(n))
            src["Ldst"] += list((j0 + np.arange(n)) * (nj + 1))
            tr, tc = np.tril_indices(n, -1)
            src["Lo"] += list(out + n + np.arange(len(tr)))
            src["Lodst"] += list((j0 + tr) * nj + j0 + tc)
            src["A"].append(out + nt + np.arange(6 * n))  # row-major (n, 6) of this chain's rows
            if self.modular:
                src["h"].append(out + nt + 6 * n + np.arange(3))
                src["LS"].append(out + nt + 6 * n + 3 + np.arange(6))
            out += layers[-1][0].shape[0]
        if self.composite_network is not None:
            nets.append((self.composite_network, np.arange(nj)))
            src["h"].append(out + np.arange(3))
            src["LS"].append(out + 3 + np.arange(6))
            out += self.composite_network[-1][0].shape[0]
        self.net = StackedMLP(nets, nj, self.activation)
        if self.net.n_out != out:
            raise ConfigError(f"FeLaN evaluator of {self.robot_name}: networks give {self.net.n_out} outputs, "
                              f"the layout needs {out}")
        self._Ld_src, self._Ld_dst = np.array(src["Ld"]), np.array(src["Ldst"], dtype=int)
        self._Lo_src, self._Lo_dst = np.array(src["Lo"], dtype=int), np.array(src["Lodst"], dtype=int)
        # A's rows in joint order (the chains tile the joints; sort their row blocks by first joint)
        order = np.argsort([vs for _, _, vs in self.chains])
        self._A_src = np.concatenate([src["A"][i] for i in order])
        self._h_src = np.concatenate(src["h"])
        self._LS_src = np.concatenate(src["LS"])
        # groups: each chain (modular) or all joints (FeLaN); rows padded to P with a zero row (index nj)
        groups = [rows_of[name] for name, _, _ in self.chains] if self.modular else [np.arange(nj)]
        self.K = len(groups)
        self.P = P = max(len(g) for g in groups)
        pad = np.full((self.K, P), nj)
        for g, rows in enumerate(groups):
            pad[g, :len(rows)] = rows
        self._pad = pad.ravel()  # padded slot -> joint row (nj: none)
        self._unpad = np.empty(nj, dtype=int)  # joint row -> padded slot
        for slot, r in enumerate(self._pad):
            if r < nj:
                self._unpad[r] = slot
        if self.modular:
            m = np.array([self.chain_masses[name] for name, _, _ in self.chains])
            self._m_tot = self.base_mass + m.sum()
            self._I_const = self.base_inertia
            self._h_const = self.base_first_moment
            self._P_eps = 0.0
        else:
            m = np.array([self.total_mass])
            self._m_tot = self.total_mass
            self._I_const = np.zeros((3, 3))
            self._h_const = np.zeros(3)
            self._P_eps = self.diag_eps
        self._sqrt_m = np.sqrt(m)[:, None, None]
        self._inv_m = (1.0 / m)[:, None, None]
        self._arm = np.zeros(nj) if self.armature is None else self.armature
        self._arm_diag = np.diag(self._arm)
        K, n_out = self.K, self.net.n_out
        self._single_shapes = {"L": (nj * nj,), "Ld": (nj * nj,), "ypad": (nj + 1, 6), "ydpad": (nj + 1, 6),
                               "yLS": (K, 9), "ydLS": (K, 9), "ALb": (nj + 1, 3), "ybar": (2, n_out)}
        self._work: dict[str, np.ndarray] = {}
        self._xyz_per_group = np.tile(np.arange(3), K)

    # ------------------------------------------------------------------------------------------ work arrays
    def _zeros(self, key: str, shape: tuple) -> np.ndarray:
        """A zero-filled scatter target; one sample (``shape`` without a batch axis) reuses this instance's
        own buffer, whose entries outside the scattered pattern stay zero."""
        if shape != self._single_shapes[key]:
            return np.zeros(shape)
        buf = self._work.get(key)
        if buf is None:
            buf = self._work[key] = np.zeros(shape)
        return buf

    def _padded(self, key: str, rows: np.ndarray) -> np.ndarray:
        """(..., K, P, c) per-group view of per-joint rows (..., n_j, c), zero in the padding slots."""
        lead, c = rows.shape[:-2], rows.shape[-1]
        ext = self._zeros(key, lead + (self.n_joints + 1, c))
        ext[..., :self.n_joints, :] = rows
        return ext[..., self._pad, :].reshape(lead + (self.K, self.P, c))

    def _unpadded(self, x: np.ndarray) -> np.ndarray:
        """(..., n_j, c) per-joint rows of a per-group array (..., K, P, c)."""
        return x.reshape(x.shape[:-3] + (self.K * self.P, x.shape[-1]))[..., self._unpad, :]

    # ------------------------------------------------------------------------------------------ blocks
    def _factor(self, key: str, y: np.ndarray, diag: np.ndarray) -> np.ndarray:
        """Block-diagonal ``L`` (..., n_j, n_j) (or its tangent) with the given diagonal."""
        nj = self.n_joints
        L = self._zeros(key, y.shape[:-1] + (nj * nj,))
        L[..., self._Ld_dst] = diag
        L[..., self._Lo_dst] = y[..., self._Lo_src]
        return L.reshape(y.shape[:-1] + (nj, nj))

    def _group_arrays(self, key: str, y: np.ndarray):
        """``[raw, A_R]`` per joint row (..., n_j, 6), per group (..., K, P, 6), ``h`` (..., K, 3), ``L_P``."""
        lead = y.shape[:-1]
        Araw = y[..., self._A_src].reshape(lead + (self.n_joints, 6))
        grouped = self._padded(key + "pad", Araw)
        h = y[..., self._h_src].reshape(lead + (self.K, 3))
        LS = self._zeros(key + "LS", lead + (self.K, 9))
        LS[..., _LS_FLAT] = y[..., self._LS_src].reshape(lead + (self.K, 6))
        return Araw, grouped, h, LS.reshape(lead + (self.K, 3, 3))

    def _blocks(self, y: np.ndarray) -> dict:
        """The factor's blocks at network outputs ``y`` (..., n_out): every array the dynamics reuse."""
        b = {}
        sp, b["sp_slope"] = softplus_and_slope(y[..., self._Ld_src])
        b["L"] = self._factor("L", y, sp + self.diag_eps)
        Araw, grouped, h, LS = self._group_arrays("y", y)
        b["AR"] = Araw[..., 3:]
        b["raw_p"] = raw = grouped[..., :3]
        b["AR_p"] = AR = grouped[..., 3:]
        b["h"], b["LS"] = h, LS
        b["R"] = R = np.linalg.cholesky(raw.mT @ raw + _EYE3)
        b["Ri"] = Ri = np.linalg.inv(R)
        b["AL_p"] = AL = self._sqrt_m * (raw @ Ri.mT)
        b["X"] = X = _skew(h) - AR.mT @ AL
        b["XR"] = XR = X @ R.mT
        Sig = LS.mT @ LS
        if self._P_eps:
            Sig = Sig + self._P_eps * _EYE3
        if self.schur_form == "inertia":
            Sig = np.trace(Sig, axis1=-2, axis2=-1)[..., None, None] * _EYE3 - Sig
        b["I_g"] = Ig = AR.mT @ AR + (XR @ XR.mT) * self._inv_m + Sig
        b["I"] = Ig.sum(-3) + self._I_const
        b["h_tot"] = h.sum(-2) + self._h_const
        b["A"] = np.concatenate([self._unpadded(AL), b["AR"]], -1)
        return b

    def _spatial(self, m, h, inertia) -> np.ndarray:
        """(..., 6, 6) ``[[m·1, −[h]×], [[h]×, I]]``."""
        S = _skew(h)
        M = np.empty(h.shape[:-1] + (6, 6))
        M[..., :3, :3] = m * _EYE3
        M[..., :3, 3:] = -S
        M[..., 3:, :3] = S
        M[..., 3:, 3:] = inertia
        return M

    def _dense(self, b) -> np.ndarray:
        """(..., nv, nv) ``H`` from the blocks."""
        L, A = b["L"], b["A"]
        lead = L.shape[:-2]
        H = np.empty(lead + (self.nv, self.nv))
        H[..., :6, :6] = self._spatial(self._m_tot, b["h_tot"], b["I"])
        LA = L.mT @ A
        H[..., 6:, :6] = LA
        H[..., :6, 6:] = LA.mT
        H[..., 6:, 6:] = L.mT @ L + self._arm_diag
        return H

    # ------------------------------------------------------------------------------------------ hooks
    def _terms(self, q, v, a):
        lead = q.shape[:-1]
        vb, vj = v[..., :6], v[..., 6:]
        vl, om = vb[..., :3], vb[..., 3:]
        y, yd, slopes = self.net.forward_tangent(q[..., 7:], vj)
        b = self._blocks(y)
        H = self._dense(b)
        inertial, Hv = mv(H, a), mv(H, v)
        b["s"] = s = mv(b["L"], vj)  # L q̇ and w = A ν_B + L q̇: the factor's rows times ν
        b["w"] = mv(b["A"], vb) + s
        Hdv = self._hdot_v(b, yd, v)
        ybar = self._zeros("ybar", lead + (2, self.net.n_out))
        self._kinetic_cotangent(b, v, ybar[..., 0, :])
        gB = _gravity_in_base(q[..., 3:7])
        ybar[..., 1, self._h_src] = -gB[..., self._xyz_per_group]  # ∂P/∂h_g with P = −g_Bᵀh
        grads = self.net.reverse(ybar, slopes)  # ∂(½νᵀHν)/∂q and ∂P/∂q in one pass
        f, n = Hv[..., :3], Hv[..., 3:6]
        Hdv[..., :3] += _cross(om, f)  # V ×* p of the base rows
        Hdv[..., 3:6] += _cross(om, n) + _cross(vl, f)
        Hdv[..., 6:] -= grads[..., 0, :]
        gravity = np.concatenate([-self._m_tot * gB, _cross(gB, b["h_tot"]), grads[..., 1, :]], -1)
        return inertial, Hdv, gravity, self._friction(v)

    def _hdot_v(self, b: dict, yd: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``Ḣν`` (..., nv): the tangents of the blocks along q̇ from the network's tangent ``ẏ``."""
        L, A, R, Ri, AL, AR, raw, X, XR, LS = (b[k] for k in ("L", "A", "R", "Ri", "AL_p", "AR_p", "raw_p", "X",
                                                               "XR", "LS"))
        vb, vj = v[..., :6], v[..., 6:]
        Ld = self._factor("Ld", yd, b["sp_slope"] * yd[..., self._Ld_src])
        Adraw, groupd, hd, LSd = self._group_arrays("yd", yd)
        rawd, ARd = groupd[..., :3], groupd[..., 3:]
        Gd = rawd.mT @ raw
        Phi = (Ri @ (Gd + Gd.mT) @ Ri.mT) * _HALF_LOWER  # Ṙ = R Φ(R⁻¹ṠR⁻ᵀ)
        ALd = self._sqrt_m * (rawd @ Ri.mT) - AL @ Phi.mT
        Xd = _skew(hd) - ARd.mT @ AL - AR.mT @ ALd
        XRd = Xd @ R.mT + X @ (R @ Phi).mT
        T = ARd.mT @ AR + (XRd @ XR.mT) * self._inv_m
        Sd = LSd.mT @ LS
        Sd = Sd + Sd.mT
        if self.schur_form == "inertia":
            Sd = np.trace(Sd, axis1=-2, axis2=-1)[..., None, None] * _EYE3 - Sd
        Id = (T + T.mT + Sd).sum(-3)
        Ad = np.concatenate([self._unpadded(ALd), Adraw[..., 3:]], -1)
        sd = mv(Ld, vj)
        wd = mv(Ad, vb) + sd
        hd_tot = hd.sum(-2)
        top = mv(Ad.mT, b["s"]) + mv(A.mT, sd)  # Ṁν_B = [−ḣ × ω, ḣ × v + İω], plus Ȧᵀ(Lq̇) + Aᵀ(L̇q̇)
        top[..., :3] += _cross(vb[..., 3:], hd_tot)
        top[..., 3:] += _cross(hd_tot, vb[..., :3]) + mv(Id, vb[..., 3:])
        return np.concatenate([top, mv(Ld.mT, b["w"]) + mv(L.mT, wd)], -1)

    def _kinetic_cotangent(self, b: dict, v: np.ndarray, out: np.ndarray) -> None:
        """Write ``∂(½νᵀHν)/∂y`` (..., n_out) into ``out``: the reverse pass through the blocks."""
        R, Ri, AL, AR, raw, X, XR, LS, s, w = (b[k] for k in ("R", "Ri", "AL_p", "AR_p", "raw_p", "X", "XR", "LS",
                                                               "s", "w"))
        lead = v.shape[:-1]
        vl, om, vj = v[..., :3], v[..., 3:6], v[..., 6:]
        oo = (om[..., :, None] * om[..., None, :])[..., None, :, :]  # ωωᵀ = 2·∂K/∂I_g, (..., 1, 3, 3)
        XRb = (oo @ XR) * self._inv_m
        Xb = XRb @ R
        hb = _vee_antisymmetric(Xb) + _cross(vl, om)[..., None, :]
        ARb = mv(AR, om[..., None, :])[..., None] * om[..., None, None, :] - AL @ Xb.mT
        ALb = self._padded("ALb", s[..., :, None] * vl[..., None, :]) - AR @ Xb
        Rb = (XRb.mT @ X - Ri.mT @ ALb.mT @ AL) * _LOWER  # R is lower triangular: only those entries count
        Sb = Ri.mT @ ((R.mT @ Rb) * _HALF_LOWER) @ Ri  # the Cholesky factor's adjoint, S = 1 + rawᵀraw
        rawb = self._sqrt_m * (ALb @ Ri) + raw @ (Sb + Sb.mT)
        LSb = LS @ oo
        if self.schur_form == "inertia":
            LSb = (om * om).sum(-1)[..., None, None, None] * LS - LSb
        Lb = (w[..., :, None] * vj[..., None, :]).reshape(lead + (-1,))
        ARb_rows = s[..., :, None] * om[..., None, :] + self._unpadded(ARb)
        out[..., self._Ld_src] = Lb[..., self._Ld_dst] * b["sp_slope"]
        out[..., self._Lo_src] = Lb[..., self._Lo_dst]
        out[..., self._A_src] = np.concatenate([self._unpadded(rawb), ARb_rows], -1).reshape(lead + (-1,))
        out[..., self._h_src] = hb.reshape(lead + (-1,))
        out[..., self._LS_src] = LSb.reshape(lead + (self.K, 9))[..., _LS_FLAT].reshape(lead + (-1,))

    def _mass_matrix(self, q):
        return self._dense(self._blocks(self.net.forward(q[..., 7:])))

    def _friction(self, v):
        out = np.zeros_like(v)
        if self.has_friction:
            out[..., 6:] = friction_torque(v[..., 6:], self.coulomb, self.viscous)
        return out

    def _chain_inertia(self, q):
        from ...robots.robot_model import ChainInertia

        b = self._blocks(self.net.forward(q[..., 7:]))
        lead = q.shape[:-1]
        if not self.modular:
            return {"total": ChainInertia(np.full(lead, self.total_mass), b["h_tot"], b["I"])}
        out = {"base": ChainInertia(np.full(lead, self.base_mass),
                                    np.broadcast_to(self.base_first_moment, lead + (3,)).copy(),
                                    np.broadcast_to(self.base_inertia, lead + (3, 3)).copy())}
        for g, (name, _, _) in enumerate(self.chains):
            out[name] = ChainInertia(np.full(lead, self.chain_masses[name]), b["h"][..., g, :].copy(),
                                     b["I_g"][..., g, :, :].copy())
        return out

    # ------------------------------------------------------------------------------------------ files
    def _header(self) -> dict:
        h = {"robot": self.robot_name, "chains": [list(c) for c in self.chains], "activation": self.activation,
             "diag_eps": self.diag_eps, "schur_form": self.schur_form,
             "n_layers": len(next(iter(self.chain_networks.values()))), "has_friction": self.has_friction,
             "has_armature": self.armature is not None}
        if self.modular:
            h.update(chain_masses=self.chain_masses, base_mass=self.base_mass)
        else:
            h.update(total_mass=self.total_mass)
        return h

    def _arrays(self) -> dict:
        out = {"coulomb": self.coulomb, "viscous": self.viscous, "armature": self._arm}
        nets = dict(self.chain_networks)
        if self.modular:
            out["base_first_moment"], out["base_inertia"] = self.base_first_moment, self.base_inertia
        else:
            nets["__composite__"] = self.composite_network
        for name, layers in nets.items():
            for k, (W, b) in enumerate(layers):
                out[f"net/{name}/{k}/W"], out[f"net/{name}/{k}/b"] = W, b
        return out

    @classmethod
    def _from_file(cls, header, arrays, path):
        n = header["n_layers"]

        def net(name):
            return [(arrays[f"net/{name}/{k}/W"], arrays[f"net/{name}/{k}/b"]) for k in range(n)]

        chains = [tuple(c) for c in header["chains"]]
        modular = header["family"] == "modular_felan"
        fr = header["has_friction"]
        kw = dict(activation=header["activation"], modular=modular, diag_eps=header["diag_eps"],
                  schur_form=header["schur_form"], armature=arrays["armature"] if header["has_armature"] else None,
                  coulomb=arrays["coulomb"] if fr else None, viscous=arrays["viscous"] if fr else None)
        if modular:
            kw.update(chain_masses=header["chain_masses"], base_mass=header["base_mass"],
                      base_first_moment=arrays["base_first_moment"], base_inertia=arrays["base_inertia"])
        else:
            kw.update(total_mass=header["total_mass"], composite_network=net("__composite__"))
        return cls(header["robot"], chains, {c[0]: net(c[0]) for c in chains}, **kw)


def _layers(mlp) -> list:
    return [(as_numpy(layer.weight), as_numpy(layer.bias)) for layer in mlp.layers]


def export_felan(module, robot: str | None = None) -> FeLaNEvaluator:
    """The :class:`FeLaNEvaluator` of one robot of a ``hybrid_felan.models.felan.FeLaNNetwork`` (FeLaN or
    modular FeLaN; ``robot`` may be omitted when the module has one robot). Weights are copied."""
    names = tuple(module.robot_names)
    if robot is None:
        if len(names) != 1:
            raise ConfigError(f"this FeLaN module has robots {list(names)}: name one")
        robot = names[0]
    lay = module.layout(robot)
    part = module.robots[robot]
    chains = [(c.name, c.nv, c.v_slice.start) for c in lay.chains]
    nets = {c.name: _layers(module.chain_nets[c.name]) for c in lay.chains}
    activation = module.chain_nets[lay.chains[0].name].activation
    kw = {}
    if module.modular:
        mb = float(as_numpy(part.mass))
        hb = as_numpy(part.first_moment)
        f = as_numpy(part.sigma_factor)
        LS = np.zeros(9)
        LS[_LS_FLAT] = f
        LS = LS.reshape(3, 3)
        sigma = LS.T @ LS + module.diag_eps * _EYE3
        S = _skew(hb)
        Ib = S.T @ S / mb + np.trace(sigma) * _EYE3 - sigma
        kw.update(chain_masses={c.name: float(as_numpy(module.chain_mass(c.name))) for c in lay.chains},
                  base_mass=mb, base_first_moment=hb, base_inertia=Ib)
    else:
        kw.update(total_mass=float(as_numpy(part.mass)), composite_network=_layers(part.composite))
    fr = part.friction
    arm = part.armature
    return FeLaNEvaluator(robot, chains, nets, activation=activation, modular=module.modular,
                          diag_eps=module.diag_eps, schur_form=module.schur_form,
                          armature=None if arm is None else as_numpy(arm),
                          coulomb=None if fr is None else as_numpy(fr.coulomb),
                          viscous=None if fr is None else as_numpy(fr.viscous), **kw)
