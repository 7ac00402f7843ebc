"""NumPy evaluator of a trained hybrid model (``hybrid_felan.models.hybrid``), for the online path.

``H(q) = crba_corr(q) + ΔLᵀΔL`` and ``nle(q, ν) = nle_corr(q, ν) + ΔḢν − ½∂(νᵀΔHν)/∂q (+ V ×* (ΔHν)_B)``
where ``*_corr`` is Pinocchio on the corrected model (the hybrid's corrected body parameters and learned
armature baked in: its rigid-body part, by linearity in the inertial parameters) and ``ΔL`` the residual
factor of the chain networks. The chain networks are stacked into one block-diagonal network, evaluated with
one tangent (``ΔL̇``) and one reverse pass of the cotangent ``ȳ_o = (ΔLν)[row_o] ν[col_o]``.

With a sensor delay ``d`` (the hybrid's ``sensor_delay_``) the states given are those the sensor reports, ``d``
late: every method taking ``ν`` evaluates at :func:`shift_states` (``mass_matrix(q)``, ``gravity(q)`` and
``friction(v)`` at the states given, which lack the derivatives to shift them).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ...conventions import friction_torque
from .heads import joint_heads_torque
from ...errors import ConfigError, unknown_name_error
from ...robots.robot_model import ChainInertia, RobotModel
from ._base import NumpyEvaluator
from ._network import NUMPY_ACTIVATIONS, StackedMLP, mv

__all__ = ["HybridEvaluator", "shift_states"]


def shift_states(robot: RobotModel, q: np.ndarray, v: np.ndarray, a: np.ndarray | None, delay: float):
    """The states ``delay`` later, to second order in ``q``, first in ``ν``: ``q ⊕ (d ν + d²/2 ν̇)``,
    ``ν + d ν̇``, ``ν̇``.

    The instantaneous counterpart of :func:`hybrid_felan.data.delay.advance_states` (which interpolates along a
    trajectory): the error is ``O(d³ q⃛)`` in ``q`` and ``O(d² q⃛)`` in ``ν``, ``d q⃛`` in ``ν̇`` (a sensor delay
    of a few ms against excitation periods of seconds). ``⊕`` is ``pinocchio.integrate`` (the base pose's
    exponential map on a floating base, ``+`` on the joints).

    Parameters
    ----------
    robot : RobotModel
    q : (..., nq)
    v, a : (..., nv), rad/s, rad/s² (``a`` None: zero, and None is returned)
    delay : float, s

    Returns
    -------
    q, v, a : the shifted states, the input shapes
    """
    if not delay:
        return q, v, a
    acc = np.zeros_like(v) if a is None else a
    step = delay * v + 0.5 * delay ** 2 * acc
    if robot.floating_base:
        flat_q, flat_step = np.reshape(q, (-1, robot.nq)), np.reshape(step, (-1, robot.nv))
        shifted = np.array([pin.integrate(robot.model, x, dx) for x, dx in zip(flat_q, flat_step)])
        q = shifted.reshape(np.shape(q))
    else:
        q = q + step
    return q, v + delay * acc, a


class HybridEvaluator(NumpyEvaluator):
    """NumPy evaluator of a :class:`~hybrid_felan.models.hybrid.HybridModel` (one robot).

    Build it with ``HybridModel.export()`` or :meth:`load`.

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
    heads : dict or None
        Coefficients of the per-joint heads (``JointHeads.coefficients``, NumPy): the potential and offsets
        are part of the gravity term, the position-dependent friction of the friction term of
        :meth:`decompose` (``friction(v)`` has no ``q`` and leaves it out).
    head_harmonics : int
    sensor_delay : float, s
        The kept sensor delay (0: none): the states are shifted by :func:`shift_states` (see the module).
    """

    families = ("hybrid",)
    family = "hybrid"

    def __init__(self, cad: RobotModel, *, inertial_parameters: np.ndarray, networks: dict, activation: str,
                 base_factor: np.ndarray | None = None, coulomb=None, viscous=None, heads: dict | None = None,
                 head_harmonics: int = 3, sensor_delay: float = 0.0):
        if activation not in NUMPY_ACTIVATIONS:
            raise unknown_name_error("activation", activation, NUMPY_ACTIVATIONS, ConfigError)
        self.cad = cad
        self.robot = cad.with_inertial_parameters(np.asarray(inertial_parameters, float), name=cad.name)
        self.model = self.robot.model
        self.data = self.model.createData()  # this instance's own Pinocchio data
        self.activation = activation
        self.floating = cad.floating_base
        self.nv, self.nq = cad.nv, cad.nq
        self.nb = 6 if self.floating else 0
        self.q0 = 7 if self.floating else 0
        self.networks = {k: [(np.array(W, float), np.array(b, float)) for W, b in v] for k, v in networks.items()}
        self.base_factor = None if base_factor is None else np.array(base_factor, float)
        n_act = cad.n_actuated
        self.has_friction = coulomb is not None or viscous is not None
        self.coulomb = np.zeros(n_act) if coulomb is None else np.array(coulomb, float)
        self.viscous = np.zeros(n_act) if viscous is None else np.array(viscous, float)
        self.heads = {k: np.array(c, float) for k, c in (heads or {}).items()}
        self.head_harmonics = int(head_harmonics)
        self.sensor_delay = float(sensor_delay)
        if not np.isfinite(self.sensor_delay):
            raise ConfigError(f"sensor_delay must be a finite number (s), got {sensor_delay!r}")
        self._prepare()

    def _qva(self, q, v, a=None):
        q, v, a = super()._qva(q, v, a)
        return shift_states(self.cad, q, v, a, self.sensor_delay)

    # ------------------------------------------------------------------------------------------ setup
    def _prepare(self):
        """The stacked residual network and the map of its outputs to the entries of ``ΔL``."""
        self.has_residual = bool(self.networks)
        if not self.has_residual:
            return
        chains = [c for c in self.cad.chains if c.name in self.networks]
        if len(chains) != len(self.networks):
            names = sorted(set(self.networks) - {c.name for c in self.cad.chains})
            raise ConfigError(f"residual networks for unknown chains {names}; chains: "
                              f"{[c.name for c in self.cad.chains]}")
        nb, nv = self.nb, self.nv
        self.net = StackedMLP([(self.networks[c.name], np.arange(c.v_slice.start - nb, c.v_slice.stop - nb))
                               for c in chains], nv - nb, self.activation)
        # output -> (row, col) of ΔL: chain rows first, in network order; 3 angular base rows appended
        rows, cols = [], []
        row0 = 0
        self._chain_rows = {}
        for c in chains:
            n, vs = c.nv, c.v_slice.start
            tr, tc = np.tril_indices(n, -1)
            rows += list(row0 + np.arange(n)) + list(row0 + tr)
            cols += list(vs + np.arange(n)) + list(vs + tc)
            if self.floating:
                ar, ac = np.meshgrid(np.arange(n), np.arange(3), indexing="ij")
                rows += list(row0 + ar.ravel())
                cols += list(3 + ac.ravel())
            self._chain_rows[c.name] = slice(row0, row0 + n)
            row0 += n
        self.out_rows, self.out_cols = np.asarray(rows), np.asarray(cols)
        self.n_rows = row0 + (3 if self.floating else 0)
        self.out_flat = self.out_rows * nv + self.out_cols
        R_const = np.zeros((self.n_rows, nv))  # the constant base rows of ΔL
        if self.floating and self.base_factor is not None:
            LB = np.zeros((3, 3))
            LB[np.diag_indices(3)] = self.base_factor[:3]
            LB[np.tril_indices(3, -1)] = self.base_factor[3:]
            R_const[row0:, 3:6] = LB
        self._R_flat = R_const.ravel()
        self._R1, self._Rd1 = self._R_flat.copy(), np.zeros_like(self._R_flat)  # one-sample work arrays

    # ------------------------------------------------------------------------------------------ residual
    def _factor(self, y: np.ndarray, constant: bool = True) -> np.ndarray:
        """(..., n_rows, nv) ``ΔL`` (or its tangent, ``constant=False``) from network outputs (..., n_out)."""
        lead = y.shape[:-1]
        if not lead:  # one sample: this instance's own buffers (the scatter never touches the base rows)
            R = self._R1 if constant else self._Rd1
        elif constant:
            R = np.broadcast_to(self._R_flat, lead + self._R_flat.shape).copy()
        else:
            R = np.zeros(lead + self._R_flat.shape)
        R[..., self.out_flat] = y
        return R.reshape(lead + (self.n_rows, self.nv))

    def residual_terms(self, q: np.ndarray, v: np.ndarray, a: np.ndarray | None = None, *,
                       mass_matrix: bool = False):
        """Residual ``ΔH a`` (None without ``a``), ``ΔḢν − ½∂(νᵀΔHν)/∂q (+ V ×* (ΔHν)_B)`` and, with
        ``mass_matrix``, ``ΔH`` (else None): (nv,) / (nv, nv) or batched; zeros without networks."""
        if not self.has_residual:
            z = np.zeros_like(v)
            return (None if a is None else z), z, (np.zeros(v.shape + (self.nv,)) if mass_matrix else None)
        nb = self.nb
        y, yd, slopes = self.net.forward_tangent(q[..., self.q0:], v[..., nb:])
        R, Rd = self._factor(y), self._factor(yd, constant=False)
        RT = R.mT
        w = mv(R, v)
        bias = mv(Rd.mT, w) + mv(RT, mv(Rd, v))
        bias[..., nb:] -= self.net.reverse(w[..., self.out_rows] * v[..., self.out_cols], slopes)
        if self.floating:
            # V ×* p with p = (ΔHν)[:6] = [0, n]: ΔL has no linear base columns, so only ω × n remains
            n = mv(RT[..., 3:6, :], w)
            if v.ndim == 1:  # one sample: Python floats are cheaper than nine 0-d array operations
                n0, n1, n2 = n.tolist()
                w0, w1, w2 = v[3:6].tolist()
                bias[3:6] += (w1 * n2 - w2 * n1, w2 * n0 - w0 * n2, w0 * n1 - w1 * n0)
            else:
                n0, n1, n2 = n[..., 0], n[..., 1], n[..., 2]
                w0, w1, w2 = v[..., 3], v[..., 4], v[..., 5]
                bias[..., 3] += w1 * n2 - w2 * n1
                bias[..., 4] += w2 * n0 - w0 * n2
                bias[..., 5] += w0 * n1 - w1 * n0
        return (None if a is None else mv(RT, mv(R, a))), bias, (RT @ R if mass_matrix else None)

    def _residual_mass_matrix(self, q):
        R = self._factor(self.net.forward(q[..., self.q0:]))
        return R.mT @ R

    def _pinocchio(self, fn, *args) -> np.ndarray:
        """``fn(model, data, *sample)`` of one sample or each sample of a batch (this instance's data)."""
        if args[0].ndim == 1:
            return fn(self.model, self.data, *args).copy()
        model, data = self.model, self.data
        return np.stack([fn(model, data, *x) for x in zip(*args)])

    # ------------------------------------------------------------------------------------------ heads
    def head_terms(self, q, v) -> tuple[np.ndarray, np.ndarray]:
        """The per-joint heads as generalised forces (zero base rows): ``(potential + offset, position-dependent
        friction)``, each (nv,) or (N, nv)."""
        conservative, dissipative = np.zeros_like(v), np.zeros_like(v)
        if self.heads:
            nb = self.nb
            t = joint_heads_torque(q[..., self.q0:], v[..., nb:], self.heads, self.head_harmonics)
            for key in ("potential", "offset"):
                if key in t:
                    conservative[..., nb:] += t[key]
            if "position_friction" in t:
                dissipative[..., nb:] += t["position_friction"]
        return conservative, dissipative

    # ------------------------------------------------------------------------------------------ hooks
    def _terms(self, q, v, a):
        gravity = self._pinocchio(pin.computeGeneralizedGravity, q)
        coriolis = self._pinocchio(pin.nonLinearEffects, q, v) - gravity
        inertial = mv(self._pinocchio(pin.crba, q), a)  # the binding returns a symmetrised copy
        if self.has_residual:
            dHa, dC, _ = self.residual_terms(q, v, a)
            inertial += dHa
            coriolis += dC
        friction = self._friction(v)
        if self.heads:
            potential, position_friction = self.head_terms(q, v)
            gravity += potential
            friction += position_friction
        return inertial, coriolis, gravity, friction

    def _inverse_dynamics(self, q, v, a):
        out = self._pinocchio(pin.rnea, q, v, a)
        if self.has_residual:
            dHa, dC, _ = self.residual_terms(q, v, a)
            out += dHa + dC
        if self.heads:
            potential, position_friction = self.head_terms(q, v)
            out += potential + position_friction
        return out + self._friction(v)

    def _nonlinear_effects(self, q, v):
        out = self._pinocchio(pin.nonLinearEffects, q, v)
        if self.has_residual:
            out += self.residual_terms(q, v)[1]
        if self.heads:
            out += self.head_terms(q, v)[0]
        return out

    def _gravity(self, q):
        """``g(q)`` plus the potential and offset heads (the residual inertia carries no potential energy)."""
        out = self._pinocchio(pin.computeGeneralizedGravity, q)
        if self.heads:
            out += self.head_terms(q, np.zeros(q.shape[:-1] + (self.nv,)))[0]
        return out

    def _mass_matrix(self, q):
        H = self._pinocchio(pin.crba, q)  # the binding returns a symmetrised copy
        if self.has_residual:
            H += self._residual_mass_matrix(q)
        return H

    def _friction(self, v):
        out = np.zeros_like(v)
        out[..., self.nb:] = friction_torque(v[..., self.nb:], self.coulomb, self.viscous)
        return out

    def _chain_inertia(self, q):
        """Per-chain composite inertia of the corrected model plus the residual's angular blocks."""
        cad = self.robot.chain_inertia(q)
        if not (self.has_residual and self.floating):
            return cad
        R = self._factor(self.net.forward(q[..., self.q0:]))
        out = {}
        for name, ci in cad.items():
            rows = self._chain_rows.get(name, slice(self.n_rows - 3, self.n_rows) if name == "base" else None)
            extra = 0.0
            if rows is not None:
                A = R[:, rows, 3:6]
                extra = A.transpose(0, 2, 1) @ A
            out[name] = ChainInertia(ci.mass, ci.first_moment, ci.rotational_inertia + extra)
        return out

    # ------------------------------------------------------------------------------------------ one sample
    def evaluate(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(H(q), nle(q, ν))`` in one call ((nv, nv) and (nv,), or batched) — the online path."""
        q, v, _ = self._qva(q, v)
        H = self._pinocchio(pin.crba, q)  # the binding returns a symmetrised copy
        nle = self._pinocchio(pin.nonLinearEffects, q, v)
        if self.has_residual:
            _, dC, dH = self.residual_terms(q, v, mass_matrix=True)
            H += dH
            nle += dC
        if self.heads:
            nle += self.head_terms(q, v)[0]
        return H, nle

    def rnea(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Same as :meth:`inverse_dynamics` (predicted generalised forces ``H a + nle + friction``)."""
        return self.inverse_dynamics(q, v, a)

    # ------------------------------------------------------------------------------------------ files
    def _header(self) -> dict:
        cad = self.cad
        if cad.urdf_path is None:
            raise ConfigError(f"the CAD robot {cad.name} has no URDF path: cannot save an evaluator that can be "
                              "reloaded")
        return {"robot": cad.name, "urdf": str(cad.urdf_path), "floating_base": cad.floating_base,
                "locked_joints": list(cad.locked_joints), "contact_frames": list(cad.contact_frames),
                "end_effector": cad.end_effector, "activation": self.activation,
                "chains": {k: len(v) for k, v in self.networks.items()}, "has_friction": self.has_friction,
                "heads": sorted(self.heads), "head_harmonics": self.head_harmonics,
                "sensor_delay": self.sensor_delay}

    def _arrays(self) -> dict:
        arrays = {"inertial_parameters": self.robot.inertial_parameters(), "armature": np.asarray(self.cad.armature),
                  "coulomb": self.coulomb, "viscous": self.viscous}
        if self.base_factor is not None:
            arrays["base_factor"] = self.base_factor
        for name, layers in self.networks.items():
            for k, (W, b) in enumerate(layers):
                arrays[f"net/{name}/{k}/W"], arrays[f"net/{name}/{k}/b"] = W, b
        for name, c in self.heads.items():
            arrays[f"heads/{name}"] = c
        return arrays

    @classmethod
    def _from_file(cls, header, arrays, path):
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
                   coulomb=arrays["coulomb"] if fr else None, viscous=arrays["viscous"] if fr else None,
                   heads={k: arrays[f"heads/{k}"] for k in header.get("heads", ())},
                   head_harmonics=header.get("head_harmonics", 3), sensor_delay=header.get("sensor_delay", 0.0))
