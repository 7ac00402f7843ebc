"""Joint effects outside the rigid-body class: springs, cable torques, Stribeck and position-dependent friction,
torque ripple and a sensor delay.

The simulated true robots are rigid bodies with armature and Coulomb + viscous friction, which is exactly what the
hybrid model's corrected rigid part can represent. These effects are what real joints add beyond that, so a learned
residual can be tested on a truth it cannot represent exactly. Each is off by default (zero amplitude) and seeded
(the phases of the position-dependent terms). Per actuated joint ``i``, the torque the drive must add is

- spring: ``k_i (q_i − q_rest,i)`` (a gravity-compensation spring);
- cable: ``Σ_h A_ih sin(h q_i + φ_ih)``, ``h = 1 … cable_harmonics`` (a cable harness; ``A_ih = cable · u_ih / h``
  with ``u_ih ~ U(0.5, 1)``);
- torque ripple: ``R_i sin(P q_i + ψ_i)`` (cogging, ``P = ripple_periods`` per revolution);
- Stribeck: ``(F_s,i) exp(−(q̇_i / v_s)²) tanh(q̇_i / v_c)``: the breakaway friction beyond Coulomb's;
- position-dependent friction: ``F_p,i sin(2 q_i + χ_i) tanh(q̇_i / v_c)`` (Coulomb friction that varies along
  the stroke),

with ``v_c`` the project's Coulomb velocity scale (:data:`hybrid_felan.conventions.COULOMB_VELOCITY_SCALE`). The
first three are conservative: they are ``∂V/∂q`` of the potential :meth:`BoundJointEffects.potential`. ``delay``
is a sensor delay: the simulators record the joint states ``delay`` seconds late relative to the torques.

Joint flexibility (a motor inertia behind a spring)
---------------------------------------------------
A joint with ``flexibility`` ``K_i > 0`` has a rotor of inertia ``B_i`` (``motor_inertia``, about the joint axis)
at motor position ``θ_i``, coupled to the link (position ``q_i``) by a torsional spring (the reduced model of
Spong 1987: the rotor's gyroscopic coupling with its carrier is neglected, as MuJoCo's joint armature neglects it)::

    link:   τ_link,i(q, q̇, q̈) = K_i (θ_i − q_i)
    motor:  τ_m,i = B_i θ̈_i + K_i (θ_i − q_i)

with ``τ_link`` every link-side torque of the rigid true robot (``rnea``, its friction and the terms above). Along a
planned link motion the motor must therefore follow ``θ = q + τ_link / K``, ``θ̈ = q̈ + τ̈_link / K``, and the drive
applies ``τ_m = τ_link + B θ̈`` (:meth:`BoundJointEffects.motor_side`); ``K → ∞`` is a rigid joint with armature
``B``. ``flexibility = 0`` (the default) is a rigid joint, where ``motor_inertia`` is unused. Link-side Coulomb
friction reverses within ``v_c / q̈`` (about 1 ms), so ``θ̈`` and ``τ_m`` spike at every velocity reversal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import Config, is_integer, is_number
from ..conventions import COULOMB_VELOCITY_SCALE
from ..errors import ConfigError

__all__ = ["JointEffects", "BoundJointEffects", "MotorSide", "EFFECT_TERMS", "delayed"]

EFFECT_TERMS = ("spring", "cable", "ripple", "stribeck", "position_friction")
"""Names of the torque terms of :meth:`BoundJointEffects.terms`, conservative ones first."""

_PER_JOINT = ("spring", "spring_rest", "stribeck", "position_friction", "ripple", "flexibility", "motor_inertia")
_NOT_A_TORQUE = ("spring_rest", "motor_inertia")  # settings that switch nothing on by themselves


def _per_joint(value, name: str):
    """A float stays a float; a sequence becomes a tuple of floats."""
    if is_number(value):
        return float(value)
    try:
        values = tuple(float(x) for x in value)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"joint effect {name!r} must be a number or a list of numbers, got {value!r}") from err
    if not values:
        raise ConfigError(f"joint effect {name!r} must not be an empty list")
    return values


@dataclass(frozen=True)
class JointEffects(Config):
    """Out-of-class joint effects of a true robot (see the module docstring); every amplitude 0 by default.

    Attributes
    ----------
    spring : N·m/rad, joint spring stiffness (a number or one per actuated joint), ≥ 0
    spring_rest : rad, the springs' rest positions
    cable : N·m, amplitude of the cable-like position-dependent torque, ≥ 0
    cable_harmonics : harmonics of the cable torque, ≥ 1
    ripple : N·m, torque-ripple amplitude, ≥ 0
    ripple_periods : ripple periods per revolution, ≥ 1
    stribeck : N·m, breakaway friction beyond Coulomb's (static minus Coulomb), ≥ 0
    stribeck_velocity : rad/s, the Stribeck velocity ``v_s`` > 0
    position_friction : N·m, amplitude of the position-dependent Coulomb friction, ≥ 0
    delay : s, sensor delay of the joint states, ≥ 0
    seed : seed of the phases (and the cable amplitudes' spread), ≥ 0
    flexibility : N·m/rad, joint stiffness ``K`` between motor and link (a number or one per actuated joint), ≥ 0;
        0 is a rigid joint
    motor_inertia : kg·m², rotor inertia ``B`` behind each flexible joint's spring, > 0 wherever ``K > 0``

    Raises
    ------
    ConfigError
        Naming the first bad field (negative, non-finite, a flexible joint without a motor inertia).
    """

    config_name = "joint_effects"

    spring: float | tuple[float, ...] = 0.0
    spring_rest: float | tuple[float, ...] = 0.0
    cable: float = 0.0
    cable_harmonics: int = 3
    ripple: float | tuple[float, ...] = 0.0
    ripple_periods: int = 6
    stribeck: float | tuple[float, ...] = 0.0
    stribeck_velocity: float = 0.05
    position_friction: float | tuple[float, ...] = 0.0
    delay: float = 0.0
    seed: int = 0
    flexibility: float | tuple[float, ...] = 0.0
    motor_inertia: float | tuple[float, ...] = 0.0

    def __post_init__(self):
        for name in _PER_JOINT:
            object.__setattr__(self, name, _per_joint(getattr(self, name), name))
            values = np.atleast_1d(getattr(self, name))
            if not np.isfinite(values).all() or (name != "spring_rest" and (values < 0).any()):
                raise ConfigError(f"joint effect {name!r} must be finite" + ("" if name == "spring_rest" else
                                  " and >= 0") + f", got {getattr(self, name)!r}")
        for name in ("cable", "delay"):
            value = getattr(self, name)
            if not (is_number(value) and np.isfinite(value) and value >= 0):
                raise ConfigError(f"joint effect {name!r} must be a finite number >= 0, got {value!r}")
        if not (is_number(self.stribeck_velocity) and np.isfinite(self.stribeck_velocity)
                and self.stribeck_velocity > 0):
            raise ConfigError(f"joint effect 'stribeck_velocity' must be a finite number > 0 (rad/s), got "
                              f"{self.stribeck_velocity!r}")
        for name in ("cable_harmonics", "ripple_periods"):
            if not (is_integer(getattr(self, name)) and getattr(self, name) >= 1):
                raise ConfigError(f"joint effect {name!r} must be an integer >= 1, got {getattr(self, name)!r}")
        if not (is_integer(self.seed) and self.seed >= 0):
            raise ConfigError(f"joint effect 'seed' must be an integer >= 0, got {self.seed!r}")
        k, b = np.atleast_1d(self.flexibility), np.atleast_1d(self.motor_inertia)
        if k.size == b.size or 1 in (k.size, b.size):  # other lengths are refused by bind, per robot
            _check_motor_inertia(*np.broadcast_arrays(k, b))

    @property
    def active(self) -> bool:
        """Any effect switched on (a torque term or a delay)."""
        return self.delay > 0 or self.cable > 0 or any(
            np.any(np.atleast_1d(getattr(self, n)) != 0) for n in _PER_JOINT if n not in _NOT_A_TORQUE)

    def bind(self, n_joints: int) -> "BoundJointEffects":
        """The effects on a robot of ``n_joints`` actuated joints (per-joint values checked, phases drawn)."""
        if not (is_integer(n_joints) and n_joints >= 1):
            raise ConfigError(f"n_joints must be an integer >= 1, got {n_joints!r}")

        def vector(name):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.ndim and value.shape != (n_joints,):
                raise ConfigError(f"joint effect {name!r} has {value.size} values for a robot of {n_joints} "
                                  "actuated joints: give one number or one per joint")
            return np.broadcast_to(value, (n_joints,)).copy()

        flexibility, motor_inertia = vector("flexibility"), vector("motor_inertia")
        _check_motor_inertia(flexibility, motor_inertia)
        rng = np.random.default_rng(self.seed)
        h = np.arange(1, self.cable_harmonics + 1)
        cable = self.cable * rng.uniform(0.5, 1.0, (n_joints, h.size)) / h
        cable_phase = rng.uniform(-np.pi, np.pi, (n_joints, h.size))
        ripple_phase = rng.uniform(-np.pi, np.pi, n_joints)
        friction_phase = rng.uniform(-np.pi, np.pi, n_joints)
        return BoundJointEffects(
            effects=self, spring=vector("spring"), spring_rest=vector("spring_rest"), harmonics=h.astype(float),
            cable=cable, cable_phase=cable_phase, ripple=vector("ripple"), ripple_phase=ripple_phase,
            stribeck=vector("stribeck"), position_friction=vector("position_friction"),
            friction_phase=friction_phase, flexibility=flexibility, motor_inertia=motor_inertia)


def _check_motor_inertia(flexibility: np.ndarray, motor_inertia: np.ndarray) -> None:
    missing = np.flatnonzero((flexibility > 0) & ~(motor_inertia > 0))
    if missing.size:
        raise ConfigError(f"joint effect 'motor_inertia' must be > 0 (kg·m²) on every flexible joint (flexibility "
                          f"> 0), but joint index {int(missing[0])} has flexibility {float(flexibility[missing[0]])!r} "
                          f"and motor_inertia {float(motor_inertia[missing[0]])!r}")


@dataclass(frozen=True)
class MotorSide:
    """The motor side of the joints along a link motion (:meth:`BoundJointEffects.motor_side`), each (…, n).

    On rigid joints the motor is the link (``θ = q``) and ``torque`` is ``τ_link``.

    Attributes
    ----------
    position, velocity, acceleration : rad, rad/s, rad/s²: the motor's ``θ, θ̇, θ̈``
    torque : N·m, ``τ_m = τ_link + B θ̈``, what the drive applies (the spring's torque on the link is ``τ_link``)
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    torque: np.ndarray


@dataclass(frozen=True, eq=False)
class BoundJointEffects:
    """:class:`JointEffects` on one robot: per-joint arrays (n,) and the seeded phases.

    ``cable`` and ``cable_phase`` are (n, H) for the harmonics ``harmonics`` (H,); ``flexibility`` (N·m/rad) and
    ``motor_inertia`` (kg·m²) are (n,).
    """

    effects: JointEffects
    spring: np.ndarray
    spring_rest: np.ndarray
    harmonics: np.ndarray
    cable: np.ndarray
    cable_phase: np.ndarray
    ripple: np.ndarray
    ripple_phase: np.ndarray
    stribeck: np.ndarray
    position_friction: np.ndarray
    friction_phase: np.ndarray
    flexibility: np.ndarray
    motor_inertia: np.ndarray

    @property
    def n_joints(self) -> int:
        return self.spring.shape[0]

    @property
    def flexible(self) -> np.ndarray:
        """(n,) bool, the joints with a spring between motor and link (``flexibility > 0``)."""
        return self.flexibility > 0

    def motor_side(self, q: np.ndarray, v: np.ndarray, a: np.ndarray, tau: np.ndarray, tau_dot: np.ndarray,
                   tau_ddot: np.ndarray) -> MotorSide:
        """The motor motion and drive torque that make the links follow ``(q, q̇, q̈)`` (see the module docstring).

        Parameters
        ----------
        q, v, a : (…, n) rad, rad/s, rad/s², the link motion of the actuated joints
        tau, tau_dot, tau_ddot : (…, n) N·m, N·m/s, N·m/s², ``τ_link`` and its first two time derivatives along it

        Returns
        -------
        MotorSide
            ``θ = q + τ/K``, ``θ̇ = q̇ + τ̇/K``, ``θ̈ = q̈ + τ̈/K``, ``τ_m = τ + B θ̈`` on flexible joints; the link's
            motion and ``τ`` on rigid ones.
        """
        q, v, a = (self._check(x, name) for x, name in ((q, "q"), (v, "v"), (a, "a")))
        tau, tau_dot, tau_ddot = (self._check(x, name) for x, name in
                                  ((tau, "tau"), (tau_dot, "tau_dot"), (tau_ddot, "tau_ddot")))
        flex = self.flexible
        compliance = np.divide(1.0, self.flexibility, out=np.zeros(self.n_joints), where=flex)  # rad/(N·m)
        theta_ddot = a + tau_ddot * compliance
        return MotorSide(position=q + tau * compliance, velocity=v + tau_dot * compliance, acceleration=theta_ddot,
                         torque=tau + np.where(flex, self.motor_inertia * theta_ddot, 0.0))

    @property
    def delay(self) -> float:
        """s, the sensor delay."""
        return self.effects.delay

    def _check(self, x: np.ndarray, name: str) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape[-1:] != (self.n_joints,):
            raise ConfigError(f"{name} must have {self.n_joints} joint columns, got shape {x.shape}")
        return x

    def potential(self, q: np.ndarray) -> np.ndarray:
        """J, the potential of the spring, cable and ripple terms at joint positions ``q`` (…, n); shape (…)."""
        q = self._check(q, "q")
        d = q - self.spring_rest
        phase = q[..., None] * self.harmonics + self.cable_phase
        periods = float(self.effects.ripple_periods)
        return (0.5 * self.spring * d ** 2).sum(-1) \
            - (self.cable / self.harmonics * np.cos(phase)).sum((-1, -2)) \
            - (self.ripple / periods * np.cos(periods * q + self.ripple_phase)).sum(-1)

    def terms(self, q: np.ndarray, v: np.ndarray) -> dict[str, np.ndarray]:
        """N·m, each torque term of :data:`EFFECT_TERMS` (…, n) at joint positions ``q`` and velocities ``v``."""
        q, v = self._check(q, "q"), self._check(v, "v")
        sign = np.tanh(v / COULOMB_VELOCITY_SCALE)
        phase = q[..., None] * self.harmonics + self.cable_phase
        vs = self.effects.stribeck_velocity
        return {
            "spring": self.spring * (q - self.spring_rest),
            "cable": (self.cable * np.sin(phase)).sum(-1),
            "ripple": self.ripple * np.sin(self.effects.ripple_periods * q + self.ripple_phase),
            "stribeck": self.stribeck * np.exp(-(v / vs) ** 2) * sign,
            "position_friction": self.position_friction * np.sin(2.0 * q + self.friction_phase) * sign,
        }

    def position_torque(self, q: np.ndarray) -> np.ndarray:
        """N·m (…, n): the conservative part, ``∂V/∂q`` (spring + cable + ripple)."""
        t = self.terms(q, np.zeros_like(np.asarray(q, dtype=float)))
        return t["spring"] + t["cable"] + t["ripple"]

    def friction(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """N·m (…, n): the dissipative part (Stribeck + position-dependent friction)."""
        t = self.terms(q, v)
        return t["stribeck"] + t["position_friction"]

    def torque(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """N·m (…, n): every term, the torque the drives add to the rigid-body robot's."""
        return sum(self.terms(q, v).values())


def delayed(t: np.ndarray, x: np.ndarray, delay: float) -> np.ndarray:
    """``x`` (N, d) sampled at times ``t`` (N,) as a sensor ``delay`` s late reports it: each column linearly
    interpolated at ``t − delay``, the first sample held before the start."""
    t, x = np.asarray(t, dtype=float), np.asarray(x, dtype=float)
    return np.stack([np.interp(t - delay, t, x[:, j]) for j in range(x.shape[1])], axis=1)
