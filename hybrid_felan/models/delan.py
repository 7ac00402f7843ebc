"""Deep Lagrangian Networks (DeLaN, Lutter et al. 2019; second seed eq. 7-10) for fixed-base robots.

``H(q) = L(q) L(q)ᵀ + ε·1`` with ``L`` lower triangular, a softplus diagonal and a linear strict lower
part; a potential ``V(q)``; both are heads of one shared network (the seed's Fig. 1). The inverse dynamics

    τ = H q̈ + Ḣ q̇ − ½ ∂(q̇ᵀ H q̇)/∂q + ∂V/∂q (+ f_c tanh(q̇/v_s) + f_v q̇)

with ``Ḣq̇`` by one forward-mode JVP and the gradients by reverse passes (see ``lagrangian``). The loss is
the torque residual (normalised per joint by the training torques' standard deviation) plus, with weight
``energy_loss``, the energy residual of eq. 10: ``Ê = q̇ᵀ H q̈ + ½ q̇ᵀ Ḣ q̇ + q̇ᵀ ∂V/∂q`` against
``Ė = q̇ᵀ(τ − friction)`` (the friction extension of the seed's section 6.2).

The network reads each revolute joint as ``(cos q, sin q)`` (``input_scaling="trig"``, the default) and the other
joints as scaled positions ``(q − c) / r`` (``c`` the centre and ``r`` the half range of each joint's limits), so
every input spans about ``[−1, 1]`` whatever the joint's range; the potential is ``V(q) = s_V · V_net(x) + Σ_i V_i(q_i)`` with an output scale ``s_V`` (the network's
outputs start O(1), a 7-DOF arm's potential differences are O(10–100) J) and optional per-joint heads
(:mod:`~hybrid_felan.models.joint_heads`: offsets, a joint potential, position-dependent friction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..config import Config, is_integer, is_number
from ..errors import ConfigError, DatasetError
from .base import InverseDynamicsModel, TorqueDecomposition
from .joint_heads import HEAD_NAMES, JointHeads
from .lagrangian import (
    ACTIVATIONS,
    MLP,
    JointFriction,
    SettingsDofs,
    TorchInverseDynamicsModel,
    lagrangian_terms,
    n_tril,
    row_scale,
    seeded_generator,
    tril_from_vector,
)

__all__ = ["DeLaNSettings", "DeLaNNetwork", "DeLaN", "INPUT_SCALINGS", "joint_limit_scaling", "trig_joints"]

#: ``DeLaNSettings.input_scaling`` values
INPUT_SCALINGS = ("none", "joint_limits", "trig")
#: the settings a ``model.json`` written before them lacks, with the values that format used
_FORMAT_BEFORE_SCALING = {"input_scaling": "none", "potential_scale": 1.0, "joint_heads": ()}
#: joint limits beyond this (rad or m) count as infinite (URDFs write ±1e10 or ±3.4e38 for "none")
_LIMIT_CAP = 1e3


def trig_joints(robot, n_dof: int) -> np.ndarray:
    """(n_dof,) bool: the joints the ``"trig"`` input scaling reads as ``(cos q, sin q)``: the revolute ones
    (:attr:`~hybrid_felan.robots.RobotModel.joint_kinds`); every joint when ``robot`` is None."""
    if robot is None:
        return np.ones(n_dof, dtype=bool)
    return np.array([k == "revolute" for k in robot.joint_kinds], dtype=bool)


def joint_limit_scaling(robot, n_dof: int) -> tuple[np.ndarray, np.ndarray]:
    """``(c, r)``, each (n_dof,): centre ``(lo + hi)/2`` and half range ``(hi − lo)/2`` of each joint's limits.

    Joints without finite limits (or with ``hi <= lo``), and every joint when ``robot`` is None, get ``c = 0``,
    ``r = 1`` (no scaling).
    """
    centre, half = np.zeros(n_dof), np.ones(n_dof)
    if robot is None:
        return centre, half
    lo = np.array(robot.model.lowerPositionLimit, dtype=float)
    hi = np.array(robot.model.upperPositionLimit, dtype=float)
    ok = np.isfinite(lo) & np.isfinite(hi) & (np.abs(lo) < _LIMIT_CAP) & (np.abs(hi) < _LIMIT_CAP) & (hi > lo)
    centre[ok], half[ok] = 0.5 * (lo[ok] + hi[ok]), 0.5 * (hi[ok] - lo[ok])
    return centre, half


@dataclass(frozen=True)
class DeLaNSettings(Config):
    """Settings of :class:`DeLaN` and its :class:`DeLaNNetwork`.

    Attributes
    ----------
    n_dof : int or None
        Number of joints when the model has no robot (with a robot: None, or its ``nv``).
    width, depth : int
        Hidden layer width (>= 1) and number of hidden layers (>= 0).
    activation : str
        One of ``lagrangian.ACTIVATIONS``.
    diag_eps : float
        ``ε`` of ``H = LLᵀ + ε·1`` (kg·m²), the lower bound on H's eigenvalues.
    friction : bool
        Learn Coulomb + viscous friction per joint.
    energy_loss : float
        Weight of the energy residual (0: torque loss only).
    seed : int
        Initialisation seed (same seed → same weights).
    input_scaling : {"trig", "joint_limits", "none"}
        ``"joint_limits"``: the network reads ``(q − c)/r`` with ``c``, ``r`` the centre and half range of the
        robot's joint limits (:func:`joint_limit_scaling`; no robot or no finite limits: ``q`` itself).
        ``"trig"`` (the default): each revolute joint is read as ``(cos q, sin q)`` (:func:`trig_joints`; every
        joint without a robot), the others as with ``"joint_limits"``. A revolute arm's inertia and gravity are
        2π-periodic polynomials in these features (the GIP kernel's insight, second seed eq. 6): measured on the
        7-DOF Panda (seed protocol over one period, one 500-sample trajectory, 5 unseen ones, 3 seeds) test nMSE
        0.0258 against 0.0804 with ``"joint_limits"``, on the real Panda 0.0719 against 0.174
        (``tools/benchmarks/delan_panda.py``). ``"none"``: ``q`` itself.
    potential_scale : float
        ``s_V > 0`` (J) multiplying the network's potential output.
    joint_heads : tuple of str
        Per-joint heads that are on, a subset of ``("potential", "offset", "position_friction")``
        (:class:`~hybrid_felan.models.joint_heads.JointHeads`, zero-initialised; a fit from scratch starts the
        offsets at the training torques' mean, :meth:`DeLaNNetwork.start_offsets`).
    head_harmonics : int
        Harmonics of the potential and position-dependent friction heads (>= 1).
    loss_scale_floor : float
        In [0, 1]: each joint's torque error is divided by ``max(std_j, f · max_k std_k)`` of the training torques
        (0: by its own ``std_j``). A joint whose training torques are mostly noise otherwise weighs as much as the
        others and its noise drives the shared network: on the 3-DOF Panda of the DOF study (joint 1: std
        0.011 N·m with 0.01 N·m noise, joint 2: 8.9 N·m; run 0, 5000 float32 steps) the training nMSE of joints
        2 and 3 stayed at 0.88 / 0.17 with 0 and reached 0.0000 / 0.0018 with 0.05 (test 0.0006 / 0.0027 against
        0.875 / 0.373). It trades the small joints for the large ones: on the 7-DOF Panda of the same study (run
        0) 0.05 gave a mean test nMSE of 0.135 against 0.122, joints 1 and 7 (test std 0.04 N·m) worse, joints 2-6
        better; hence off by default.

    A ``model.json`` written before ``input_scaling``, ``potential_scale`` and ``joint_heads`` existed is read
    with the values of that format (``"none"``, 1, none): the model it saved predicts as it did.
    """

    n_dof: int | None = None
    width: int = 64
    depth: int = 2
    activation: str = "softplus"
    diag_eps: float = 1e-3
    friction: bool = False
    energy_loss: float = 0.0
    seed: int = 0
    input_scaling: str = "trig"
    potential_scale: float = 10.0
    joint_heads: tuple[str, ...] = ("offset",)
    head_harmonics: int = 3
    loss_scale_floor: float = 0.0

    def __post_init__(self):
        self.require(is_number(self.loss_scale_floor) and 0 <= self.loss_scale_floor <= 1, "loss_scale_floor",
                     "a number in [0, 1]")
        if self.n_dof is not None and not (is_integer(self.n_dof) and self.n_dof >= 1):
            raise ConfigError(f"DeLaNSettings.n_dof must be None or a positive integer, got {self.n_dof!r}")
        if not (is_integer(self.width) and self.width >= 1 and is_integer(self.depth) and self.depth >= 0):
            raise ConfigError(f"DeLaNSettings: width must be >= 1 and depth >= 0, got width={self.width!r}, "
                              f"depth={self.depth!r}")
        if self.activation not in ACTIVATIONS:
            raise ConfigError(f"DeLaNSettings.activation {self.activation!r} is unknown; valid activations: "
                              f"{', '.join(ACTIVATIONS)}")
        if not (isinstance(self.diag_eps, (int, float)) and self.diag_eps >= 0
                and isinstance(self.energy_loss, (int, float)) and self.energy_loss >= 0):
            raise ConfigError(f"DeLaNSettings: diag_eps and energy_loss must be numbers >= 0, got "
                              f"{self.diag_eps!r}, {self.energy_loss!r}")
        if not isinstance(self.friction, bool) or not is_integer(self.seed):
            raise ConfigError(f"DeLaNSettings: friction must be a bool and seed an integer, got "
                              f"{self.friction!r}, {self.seed!r}")
        if self.input_scaling not in INPUT_SCALINGS:
            raise ConfigError(f"DeLaNSettings.input_scaling {self.input_scaling!r} is unknown; valid: "
                              f"{', '.join(INPUT_SCALINGS)}")
        self.require(isinstance(self.potential_scale, (int, float)) and not isinstance(self.potential_scale, bool)
                     and np.isfinite(self.potential_scale) and self.potential_scale > 0, "potential_scale",
                     "a finite number > 0")
        self.require(isinstance(self.joint_heads, (tuple, list)) and all(isinstance(h, str) for h in self.joint_heads),
                     "joint_heads", f"a list of head names from {list(HEAD_NAMES)}")
        object.__setattr__(self, "joint_heads", tuple(self.joint_heads))
        unknown = sorted(set(self.joint_heads) - set(HEAD_NAMES))
        if unknown:
            raise ConfigError(f"DeLaNSettings.joint_heads names unknown heads {unknown}; heads: {', '.join(HEAD_NAMES)}")
        self.require(is_integer(self.head_harmonics) and self.head_harmonics >= 1, "head_harmonics",
                     "an integer >= 1")


class DeLaNNetwork(nn.Module):
    """The torch module of DeLaN: one trunk, three heads (``l_D``, ``l_O``, ``V``).

    Parameters
    ----------
    n_dof : int
        Number of joints (``q``, ``q̇``, ``τ`` all (B, n_dof)).
    settings : DeLaNSettings, optional
        Network settings (default ``DeLaNSettings()``; its ``n_dof`` and ``input_scaling`` are ignored: the
        scaling is ``input_centre`` / ``input_half_range``).
    input_centre, input_half_range : (n_dof,) array, optional
        ``c`` (rad) and ``r`` (rad, > 0) of the network's input ``(q − c)/r`` (default 0 and 1: ``q`` itself).
    trig : (n_dof,) bool array, optional
        The joints read as ``(cos q, sin q)`` instead of ``(q − c)/r``; default: every joint when
        ``settings.input_scaling == "trig"``, none otherwise. The network's inputs are ``(q − c)/r`` of the other
        joints, then ``cos q`` and ``sin q`` of these.

    Buffers (saved with the weights): ``tau_scale`` (n,), ``input_centre`` (n,), ``input_half_range`` (n,),
    ``potential_scale`` (), J, ``trig_mask`` (n,) bool.
    """

    def __init__(self, n_dof: int, settings: DeLaNSettings | None = None, *, input_centre=None,
                 input_half_range=None, trig=None):
        super().__init__()
        s = DeLaNSettings() if settings is None else settings
        if not isinstance(s, DeLaNSettings):
            raise ConfigError(f"DeLaNNetwork takes DeLaNSettings, got {type(s).__name__}")
        if not (is_integer(n_dof) and n_dof >= 1):
            raise ConfigError(f"n_dof must be a positive integer, got {n_dof!r}")
        self.n_dof = int(n_dof)
        self.diag_eps = float(s.diag_eps)
        self.energy_loss = float(s.energy_loss)
        gen = seeded_generator(s.seed)
        if trig is None:
            trig = np.full(self.n_dof, s.input_scaling == "trig")
        trig = np.asarray(trig)
        if trig.shape != (self.n_dof,) or trig.dtype != bool:
            raise ConfigError(f"DeLaN trig joints must be a bool array of shape ({self.n_dof},), got {trig!r}")
        self.register_buffer("trig_mask", torch.as_tensor(trig))
        self._lin_index = torch.as_tensor(np.flatnonzero(~trig))
        self._trig_index = torch.as_tensor(np.flatnonzero(trig))
        self.net = MLP(self.n_dof + int(trig.sum()), n_tril(self.n_dof) + 1, width=s.width, depth=s.depth, activation=s.activation,
                       generator=gen)
        self.friction = JointFriction(self.n_dof) if s.friction else None
        self.heads = JointHeads(self.n_dof, s.joint_heads, harmonics=s.head_harmonics) if s.joint_heads else None
        self.register_buffer("tau_scale", torch.ones(self.n_dof, dtype=torch.float64))
        centre = np.zeros(self.n_dof) if input_centre is None else np.asarray(input_centre, float)
        half = np.ones(self.n_dof) if input_half_range is None else np.asarray(input_half_range, float)
        if centre.shape != (self.n_dof,) or half.shape != (self.n_dof,) or not (
                np.isfinite(centre).all() and np.isfinite(half).all() and (half > 0).all()):
            raise ConfigError(f"DeLaN input scaling needs a finite centre and a positive half range of shape "
                              f"({self.n_dof},), got {centre!r}, {half!r}")
        self.register_buffer("input_centre", torch.as_tensor(centre, dtype=torch.float64))
        self.register_buffer("input_half_range", torch.as_tensor(half, dtype=torch.float64))
        self.register_buffer("potential_scale", torch.tensor(float(s.potential_scale), dtype=torch.float64))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # a weights file of the format before the input scaling lacks its buffers: that format had none
        n = self.n_dof
        for name, value in (("input_centre", torch.zeros(n)), ("input_half_range", torch.ones(n)),
                            ("potential_scale", torch.tensor(1.0))):
            state_dict.setdefault(prefix + name, value.to(torch.float64))
        state_dict.setdefault(prefix + "trig_mask", torch.zeros(n, dtype=torch.bool))  # that format had none
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _outputs(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(L (B, n, n), V (B,))``: the factor of ``H`` and the potential ``s_V V_net(x) + Σ V_i(q_i)``."""
        out = self.net(self.inputs(q))
        L = tril_from_vector(out[..., :-1], self.n_dof, diag=nn.functional.softplus)
        V = self.potential_scale.to(q.dtype) * out[..., -1]
        if self.heads is not None:
            V = V + self.heads.potential(q)
        return L, V

    def inputs(self, q: torch.Tensor) -> torch.Tensor:
        """The network's inputs ``x`` (B, n + n_trig): ``(q − c)/r`` of the joints not in ``trig_mask``, then
        ``cos q`` and ``sin q`` of those in it (``(q − c)/r`` of every joint when none is)."""
        x = (q - self.input_centre.to(q.dtype)) / self.input_half_range.to(q.dtype)
        if len(self._trig_index) == 0:
            return x
        qt = q[..., self._trig_index]
        return torch.cat([x[..., self._lin_index], torch.cos(qt), torch.sin(qt)], -1)

    def start_offsets(self, tau: torch.Tensor) -> None:
        """Start the offset head (when on) at the mean training torque of each joint, N·m.

        Adam moves a parameter by about its learning rate per step, so offsets started at zero need thousands of
        steps to reach a 7-DOF arm's mean gravity torques (−34 N·m on the Panda's second joint in a seed-protocol
        set): the network's potential then learns the torques' variation about their mean instead of their mean.
        """
        if self.heads is not None and "offset" in self.heads.heads:
            with torch.no_grad():
                self.heads.offset.copy_(tau.mean(0).to(self.heads.offset.dtype))

    def mass_and_potential(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(H (B, n, n), V (B,))`` at joint positions ``q`` (B, n)."""
        L, V = self._outputs(q)
        H = L @ L.transpose(-1, -2) + self.diag_eps * torch.eye(self.n_dof, dtype=q.dtype)
        return H, V

    def joint_friction(self, q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """N·m (B, n): Coulomb + viscous friction plus the position-dependent friction head (zero when off)."""
        out = self.friction(v) if self.friction is not None else torch.zeros_like(v)
        if self.heads is not None and "position_friction" in self.heads.heads:
            out = out + self.heads.terms(q, v)["position_friction"]
        return out

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        return self.mass_and_potential(q)[0]

    def _products(self, q: torch.Tensor, v: torch.Tensor, a: torch.Tensor):
        """``(H v, H a, V)`` without forming ``H``: ``H x = L(Lᵀx) + εx``."""
        L, V = self._outputs(q)
        Lt = L.transpose(-1, -2)

        def prod(x):
            return torch.einsum("bij,bj->bi", L, torch.einsum("bij,bj->bi", Lt, x)) + self.diag_eps * x

        return prod(v), prod(a), V

    def terms(self, q, v, a, *, create_graph: bool = False, separate: bool = True) -> dict[str, torch.Tensor]:
        """Inertial, Coriolis, gravity and friction torques (B, n) and the energy rate ``Ê`` (B,).

        ``separate=False`` (training) merges ``∂V/∂q`` into ``coriolis`` (one reverse pass instead of two).
        """
        t = lagrangian_terms(lambda x: (self._products(x, v, a), {}), q, v, a, n_base=0,
                             create_graph=create_graph, separate=separate)
        friction = self.joint_friction(q, v)
        return {"inertial": t.inertial, "coriolis": t.coriolis, "gravity": t.gravity, "friction": friction,
                "energy_rate": (v * (t.inertial + t.coriolis + t.gravity)).sum(-1)}

    def loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        q, v, a, tau = batch["q"], batch["v"], batch["a"], batch["tau"]
        t = self.terms(q, v, a, create_graph=torch.is_grad_enabled(), separate=False)
        pred = t["inertial"] + t["coriolis"] + t["gravity"] + t["friction"]
        scale = self.tau_scale.to(q.dtype)
        torque = (((pred - tau) / scale) ** 2).mean()
        logs = {"torque": float(torque.detach())}
        loss = torque
        if self.energy_loss > 0:
            power = (v * (tau - t["friction"])).sum(-1)
            p_scale = (scale * v.abs()).sum(-1).mean().clamp_min(1e-12)
            energy = (((t["energy_rate"] - power) / p_scale) ** 2).mean()
            loss = loss + self.energy_loss * energy
            logs["energy"] = float(energy.detach())
        return loss, logs


class DeLaN(SettingsDofs, TorchInverseDynamicsModel, InverseDynamicsModel):
    """DeLaN inverse-dynamics model of a fixed-base robot (the contract of ``base``).

    Parameters
    ----------
    robot : RobotModel or None
        A fixed-base robot with one position coordinate per joint; None with ``settings.n_dof`` set (data
        sets are then checked only for shapes).
    settings : DeLaNSettings, optional
    training : TrainingConfig, optional
        Settings of ``fit`` (default ``TrainingConfig()``).
    warm_start : bool
        ``fit`` continues from the fitted weights instead of a fresh initialisation.

    Learned state: ``module_`` (a :class:`DeLaNNetwork`), ``history_``.
    """

    family = "delan"
    Settings = DeLaNSettings

    def __init__(self, robot=None, settings: DeLaNSettings | None = None, *, training=None,
                 warm_start: bool = False):
        super().__init__(robot, settings, training=training, warm_start=warm_start)
        n_dof = self.settings.n_dof
        if robot is not None:
            if robot.floating_base or robot.nq != robot.nv:
                raise ConfigError(f"DeLaN needs a fixed-base robot with nq == nv; {robot.name} has "
                                  f"floating_base={robot.floating_base}, nq={robot.nq}, nv={robot.nv} (use FeLaN)")
            if n_dof is not None and n_dof != robot.nv:
                raise ConfigError(f"DeLaNSettings.n_dof={n_dof} contradicts robot {robot.name} (nv={robot.nv})")
        elif n_dof is None:
            raise ConfigError("DeLaN needs a robot or DeLaNSettings.n_dof")

    def _build_module(self) -> DeLaNNetwork:
        centre = half = None
        if self.settings.input_scaling in ("joint_limits", "trig"):
            centre, half = joint_limit_scaling(self.robot, self.n_dof)
        trig = trig_joints(self.robot, self.n_dof) if self.settings.input_scaling == "trig" else None
        return DeLaNNetwork(self.n_dof, self.settings, input_centre=centre, input_half_range=half, trig=trig)

    def _read_state(self, folder, meta: dict) -> None:
        """Read ``weights.pt``; a model saved before the input scaling, the potential scale and the joint heads
        existed (its settings lack their keys, its weights the scaling buffers) is read with that format's values."""
        missing = {k: v for k, v in _FORMAT_BEFORE_SCALING.items() if k not in (meta.get("settings") or {})}
        if missing:
            self.settings = self.settings.replace(**missing)
        super()._read_state(folder, meta)

    def tensors(self, data) -> dict:
        """Training tensors ``q, v, a, tau`` (float64) and ``trajectory`` of a TrajectoryDataset."""
        if data.nq != self.n_dof or data.nv != self.n_dof:
            raise DatasetError(f"data have nq={data.nq}, nv={data.nv}; this DeLaN has n_dof={self.n_dof}")
        out = {k: torch.as_tensor(np.asarray(getattr(data, k)), dtype=torch.float64) for k in ("q", "v", "a", "tau")}
        out["trajectory"] = torch.as_tensor(np.asarray(data.trajectory), dtype=torch.int64)
        return out

    def _fit(self, data, val_data) -> None:
        train_data = self.tensors(data)
        val = None if val_data is None else self.tensors(val_data)
        fresh = self._starts_from_scratch()
        module = self._module_for_fit()
        scale = row_scale(train_data["tau"])
        module.tau_scale.copy_(torch.maximum(scale, self.settings.loss_scale_floor * scale.max()))
        if fresh:
            module.start_offsets(train_data["tau"])
        self.module_ = module
        self._train_module(train_data, val)

    def _eval_batch(self, q, v, a, robot=None):
        t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
        out = self.module_.terms(t(q), t(v), t(a), create_graph=False)
        return {k: out[k] for k in ("inertial", "coriolis", "gravity", "friction")}

    def _decompose(self, q, v, a, robot=None) -> TorqueDecomposition:
        out = self._evaluate(q, v, a)
        return TorqueDecomposition(out["inertial"], out["coriolis"], out["gravity"], out["friction"])

    def _mass_matrix(self, q, robot=None) -> np.ndarray:
        with torch.no_grad():
            return self.module_.mass_matrix(torch.as_tensor(q, dtype=torch.float64)).numpy()

    def _friction(self, v, robot=None) -> np.ndarray:
        """Coulomb + viscous friction; the position-dependent head needs ``q`` and is in ``decompose`` only."""
        f = self.module_.friction
        if f is None:
            return np.zeros_like(v)
        with torch.no_grad():
            return f(torch.as_tensor(v, dtype=torch.float64)).numpy()

    def _chain_inertia(self, q, robot=None) -> dict:
        """Empty: DeLaN learns ``H(q)`` and a potential, no body or chain inertia to report."""
        return {}

    def export(self, robot: str | None = None):
        """The torch-free :class:`~hybrid_felan.models.export.DeLaNEvaluator` of the fitted network."""
        self._check_fitted()
        from .export import export_delan

        return export_delan(self.module_)
