"""NumPy evaluator of a trained hybrid model, for the online path (no torch import).

``H(q) = crba_corr(q) + ΔLᵀΔL`` and ``nle(q, ν) = nle_corr(q, ν) + ΔḢν − ½∂(νᵀΔHν)/∂q (+ V ×* (ΔHν)_B)``
where ``*_corr`` is Pinocchio on the corrected model — the hybrid's corrected body parameters (per-body
consistent parameters, or each mass group's bodies scaled) and its learned armature baked in, exactly the
hybrid's rigid-body part by linearity in the inertial parameters — and ``ΔL`` the
residual factor of the chain networks (see ``hybrid``). The per-chain networks are stacked into one
block-diagonal network (the Python call count does not grow with the number of chains) and evaluated
with one forward-mode tangent (``ΔL̇``) and one reverse pass (``∂(½|ΔLν|²)/∂q``); the networks' Jacobian
is never formed.

Files: :meth:`HybridEvaluator.save` writes one ``.npz`` (arrays + a JSON header with the robot's URDF,
locked joints, chain layout and activation); :meth:`HybridEvaluator.load` rebuilds the evaluator from it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..errors import ConfigError, unknown_name_error
from ..robots.robot_model import ChainInertia, RobotModel
from ..robots.true_robot import COULOMB_VELOCITY_SCALE

__all__ = ["HybridEvaluator", "NUMPY_ACTIVATIONS"]


_SOFTPLUS_THRESHOLD = 20.0  # torch.nn.Softplus: x itself above the threshold (and slope 1)


def _softplus(x):
    e = np.exp(np.minimum(x, _SOFTPLUS_THRESHOLD))
    return np.where(x > _SOFTPLUS_THRESHOLD, x, np.log1p(e))


def _d_softplus(x):
    e = np.exp(np.minimum(x, _SOFTPLUS_THRESHOLD))
    return np.where(x > _SOFTPLUS_THRESHOLD, 1.0, e / (1.0 + e))


def _tanh(x):
    return np.tanh(x)


def _d_tanh(x):
    return 1.0 - np.tanh(x) ** 2


def _relu(x):
    return np.maximum(x, 0.0)


def _d_relu(x):
    return (x > 0).astype(float)


def _elu(x):
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))


def _d_elu(x):
    return np.where(x > 0, 1.0, np.exp(np.minimum(x, 0.0)))


def _silu(x):
    return x * 0.5 * (1.0 + np.tanh(0.5 * x))


def _d_silu(x):
    s = 0.5 * (1.0 + np.tanh(0.5 * x))
    return s * (1.0 + x * (1.0 - s))


def _softplus_and_slope(x):
    if x.max() > _SOFTPLUS_THRESHOLD:  # rare: torch's linear branch
        return _softplus(x), _d_softplus(x)
    e = np.exp(x)
    e1 = e + 1.0
    return np.log(e1), e / e1


NUMPY_ACTIVATIONS = {"softplus": (_softplus, _d_softplus), "tanh": (_tanh, _d_tanh), "relu": (_relu, _d_relu),
                     "elu": (_elu, _d_elu), "silu": (_silu, _d_silu)}


def _block_diag(blocks: list[np.ndarray]) -> np.ndarray:
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    r = c = 0
    for b in blocks:
        out[r:r + b.shape[0], c:c + b.shape[1]] = b
        r += b.shape[0]
        c += b.shape[1]
    return out


class HybridEvaluator:
    """NumPy evaluator of a trained :class:`~hybrid_felan.models.hybrid.HybridModel`.

    Build it with ``HybridModel.export()`` or :meth:`load`. All methods take one sample: ``q`` (nq,),
    ``v`` (nv,) (Pinocchio's conventions; floating-base twist in the base frame).

    Parameters
    ----------
    cad : RobotModel
        The CAD robot (its URDF and locked joints are kept) with the corrected armature.
    inertial_parameters : (n_bodies, 10)
        The corrected parameters (``HybridModel.corrected_robot().inertial_parameters()``).
    networks : dict chain -> list of (W (out, in), b (out,))
        Residual networks (empty: no residual).
    activation : str
    base_factor : (6,) or None
        Entries of the constant 3×3 lower-triangular angular base factor ``ΔL_B`` (diagonal first).
    coulomb, viscous : (n_actuated,) or None
        Joint friction.
    """

    def __init__(self, cad: RobotModel, *, inertial_parameters: np.ndarray, networks: dict, activation: str,
                 base_factor: np.ndarray | None = None, coulomb=None, viscous=None):
        if activation not in NUMPY_ACTIVATIONS:
            raise unknown_name_error("activation", activation, NUMPY_ACTIVATIONS, ConfigError)
        self.cad = cad
        self.robot = cad.with_inertial_parameters(np.asarray(inertial_parameters, float), name=cad.name)
        self.model = self.robot.model
        self.data = self.model.createData()
        self.activation = activation
        self._act, self._dact = NUMPY_ACTIVATIONS[activation]
        act, dact = self._act, self._dact
        self._act_slope = _softplus_and_slope if activation == "softplus" else (lambda z: (act(z), dact(z)))
        self.floating = cad.floating_base
        self.nv, self.nq = cad.nv, cad.nq
        self.nb = 6 if self.floating else 0
        self.q0 = 7 if self.floating else 0
        self.networks = {k: [(np.asarray(W, float), np.asarray(b, float)) for W, b in v] for k, v in networks.items()}
        self.base_factor = None if base_factor is None else np.asarray(base_factor, float)
        n_act = cad.n_actuated
        self.coulomb = np.zeros(n_act) if coulomb is None else np.asarray(coulomb, float)
        self.viscous = np.zeros(n_act) if viscous is None else np.asarray(viscous, float)
        self.has_friction = coulomb is not None or viscous is not None
        self._prepare()

    # ------------------------------------------------------------------------------------------ setup
    def _prepare(self):
        """Stack the chain networks into one block-diagonal network and index maps of the factor ``ΔL``."""
        self.has_residual = bool(self.networks)
        if not self.has_residual:
            return
        chains = [c for c in self.cad.chains if c.name in self.networks]
        if len(chains) != len(self.networks):
            names = sorted(set(self.networks) - {c.name for c in self.cad.chains})
            raise ConfigError(f"residual networks for unknown chains {names}")
        depth = {len(self.networks[c.name]) for c in chains}
        if len(depth) != 1:
            raise ConfigError("all residual networks must have the same number of layers")
        n_layers = depth.pop()
        self.layers = []
        for k in range(n_layers):
            W = _block_diag([self.networks[c.name][k][0] for c in chains])
            b = np.concatenate([self.networks[c.name][k][1] for c in chains])
            self.layers.append((W, b))
        # the chains' joint coordinates in network order; folded into the first layer's columns so the
        # stacked network reads the joint vector directly and its Jacobian comes out in joint order
        self.in_index = np.concatenate([np.arange(c.v_slice.start - self.nb, c.v_slice.stop - self.nb)
                                        for c in chains])
        W0, b0 = self.layers[0]
        W0full = np.zeros((W0.shape[0], self.nv - self.nb))
        W0full[:, self.in_index] = W0
        self.layers[0] = (W0full, b0)
        # output -> (row, col) of ΔL (chain rows first, in network order; base rows appended)
        rows, cols = [], []
        row0 = 0
        for c in chains:
            n = c.nv
            vs = c.v_slice.start
            r_diag = np.arange(n)
            rr, cc = list(row0 + r_diag), list(vs + r_diag)
            tr, tc = np.tril_indices(n, -1)
            rr += list(row0 + tr)
            cc += list(vs + tc)
            if self.floating:
                ar, ac = np.meshgrid(np.arange(n), np.arange(3), indexing="ij")
                rr += list(row0 + ar.ravel())
                cc += list(3 + ac.ravel())
            rows += rr
            cols += cc
            row0 += n
        # contiguous transposes for the reverse pass
        self.layers_T = [np.ascontiguousarray(W.T) for W, _ in self.layers]
        self.n_rows_chain = row0
        self.out_rows = np.asarray(rows)
        self.out_cols = np.asarray(cols)
        self.out_flat = self.out_rows * self.nv + self.out_cols
        n_rows = row0 + (3 if self.floating else 0)
        self.n_rows = n_rows
        self.R_base = np.zeros((3, self.nv))
        if self.floating and self.base_factor is not None:
            LB = np.zeros((3, 3))
            LB[np.diag_indices(3)] = self.base_factor[:3]
            LB[np.tril_indices(3, -1)] = self.base_factor[3:]
            self.R_base[:, 3:6] = LB
        self._R = np.zeros((n_rows, self.nv))
        self._Rd = np.zeros((n_rows, self.nv))
        if self.floating:
            self._R[row0:] = self.R_base

    # ------------------------------------------------------------------------------------------ networks
    def network_outputs(self, qj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stacked residual-network outputs ``y`` (n_out,) and their Jacobian (n_out, n_joints)."""
        x = qj
        J = None
        act, dact = self._act, self._dact
        for W, b in self.layers[:-1]:
            z = W @ x + b
            J = dact(z)[:, None] * (W if J is None else W @ J)
            x = act(z)
        W, b = self.layers[-1]
        return W @ x + b, (W if J is None else W @ J)

    # ------------------------------------------------------------------------------------------ dynamics
    def _residual(self, q: np.ndarray, v: np.ndarray | None, need_bias: bool):
        """``ΔH`` (nv, nv) and, with ``need_bias``, ``ΔḢν − ½∂(νᵀΔHν)/∂q (+ V ×* (ΔHν)_B)`` (nv,).

        One forward pass of the stacked network with one tangent (``ẏ = (∂y/∂q) q̇``) and one reverse
        pass with the cotangent ``ȳ_o = w[row_o] ν[col_o]`` (``w = ΔLν``) give ``∂(½νᵀΔHν)/∂q``: the
        network's Jacobian itself is never formed.
        """
        R = self._R
        layers = self.layers
        x = q[self.q0:]
        if not need_bias:
            for W, b in layers[:-1]:
                x = self._act(W @ x + b)
            W, b = layers[-1]
            R.flat[self.out_flat] = W @ x + b
            return R.T @ R, None
        nb = self.nb
        xd = v[nb:]
        slopes = []
        act_slope = self._act_slope
        for W, b in layers[:-1]:
            x, s = act_slope(W @ x + b)
            xd = s * (W @ xd)
            slopes.append(s)
        W, b = layers[-1]
        R.flat[self.out_flat] = W @ x + b
        Rd = self._Rd
        Rd.flat[self.out_flat] = W @ xd
        w = R @ v
        RT = R.T
        dH = RT @ R
        bias = Rd.T @ w + RT @ (Rd @ v)
        # reverse pass: ∂(½|ΔLν|²)/∂q = (∂y/∂q)ᵀ ȳ
        WT = self.layers_T
        g = WT[-1] @ (w[self.out_rows] * v[self.out_cols])
        for k in range(len(slopes) - 1, -1, -1):
            g = WT[k] @ (slopes[k] * g)
        bias[nb:] -= g
        if self.floating:
            # V ×* p with p = (ΔHν)[:6] = [0, n]: ΔL has no linear base columns, so only ω × n remains
            n0, n1, n2 = (RT[3:6] @ w).tolist()
            w0, w1, w2 = v[3], v[4], v[5]
            bias[3] += w1 * n2 - w2 * n1
            bias[4] += w2 * n0 - w0 * n2
            bias[5] += w0 * n1 - w1 * n0
        return dH, bias

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """(nv, nv) ``H(q)`` of the hybrid model."""
        H = pin.crba(self.model, self.data, q)  # the Python binding returns a symmetrised copy
        if self.has_residual:
            H = H + self._residual(q, None, False)[0]
        return H

    def nonlinear_effects(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(nv,) ``C(q, ν)ν + g(q)`` of the hybrid model (friction excluded, see :meth:`friction`)."""
        return self.evaluate(q, v)[1]

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """(nv,) ``g(q)`` (the residual carries no potential energy)."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def friction(self, v: np.ndarray) -> np.ndarray:
        """(nv,) joint friction ``f_c tanh(q̇/v_s) + f_v q̇`` (zero on the base rows)."""
        out = np.zeros(self.nv)
        vj = v[self.nb:]
        out[self.nb:] = self.coulomb * np.tanh(vj / COULOMB_VELOCITY_SCALE) + self.viscous * vj
        return out

    def evaluate(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(H(q) (nv, nv), nle(q, ν) (nv,))`` in one call — the online path (crba + nle + residual)."""
        model, data = self.model, self.data
        H = pin.crba(model, data, q)  # the Python binding returns a symmetrised copy
        nle = pin.nonLinearEffects(model, data, q, v).copy()
        if self.has_residual:
            dH, bias = self._residual(q, v, True)
            H += dH
            nle += bias
        return H, nle

    def rnea(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """(nv,) predicted generalised forces ``H a + nle + friction``."""
        H, nle = self.evaluate(q, v)
        return H @ a + nle + self.friction(v)

    def chain_inertia(self, q: np.ndarray) -> dict:
        """Per-chain composite inertia of the corrected model (as ``HybridModel.chain_inertia``), one sample."""
        cad = self.robot.chain_inertia(q)
        if not (self.has_residual and self.floating):
            return cad
        y, _ = self.network_outputs(q[self.q0:])
        R = self._R
        R.flat[self.out_flat] = y
        out = {}
        row = 0
        for c in self.cad.chains:
            A = R[row:row + c.nv, 3:6]
            row += c.nv
            ci = cad[c.name]
            out[c.name] = ChainInertia(ci.mass, ci.first_moment, ci.rotational_inertia + A.T @ A)
        B = self.R_base[:, 3:6]
        ci = cad["base"]
        out["base"] = ChainInertia(ci.mass, ci.first_moment, ci.rotational_inertia + B.T @ B)
        return out

    # ------------------------------------------------------------------------------------------ files
    def save(self, path) -> Path:
        """Write the evaluator to one ``.npz`` file."""
        path = Path(path)
        cad = self.cad
        if cad.urdf_path is None:
            raise ConfigError("the CAD robot has no URDF path: cannot save an evaluator that can be reloaded")
        header = {
            "format": 1, "robot": cad.name, "urdf": str(cad.urdf_path), "floating_base": cad.floating_base,
            "locked_joints": list(cad.locked_joints), "contact_frames": list(cad.contact_frames),
            "end_effector": cad.end_effector, "activation": self.activation,
            "chains": {k: len(v) for k, v in self.networks.items()},
            "has_friction": self.has_friction,
        }
        arrays = {"header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
                  "inertial_parameters": self.robot.inertial_parameters(),
                  "armature": np.asarray(cad.armature), "coulomb": self.coulomb, "viscous": self.viscous}
        if self.base_factor is not None:
            arrays["base_factor"] = self.base_factor
        for name, layers in self.networks.items():
            for k, (W, b) in enumerate(layers):
                arrays[f"net/{name}/{k}/W"] = W
                arrays[f"net/{name}/{k}/b"] = b
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path) -> "HybridEvaluator":
        """Rebuild an evaluator written by :meth:`save` (the URDF must still exist)."""
        with np.load(path) as f:
            header = json.loads(bytes(f["header"]).decode())
            arrays = {k: f[k] for k in f.files}
        cad = RobotModel.from_urdf(header["urdf"], floating_base=header["floating_base"],
                                   locked_joints=header["locked_joints"], name=header["robot"],
                                   contact_frames=header["contact_frames"], end_effector=header["end_effector"])
        if np.any(arrays["armature"] > 0):
            cad = cad.with_armature(arrays["armature"], name=cad.name)
        nets = {name: [(arrays[f"net/{name}/{k}/W"], arrays[f"net/{name}/{k}/b"]) for k in range(n)]
                for name, n in header["chains"].items()}
        fr = header["has_friction"]
        return cls(cad, inertial_parameters=arrays["inertial_parameters"], networks=nets,
                   activation=header["activation"], base_factor=arrays.get("base_factor"),
                   coulomb=arrays["coulomb"] if fr else None, viscous=arrays["viscous"] if fr else None)
