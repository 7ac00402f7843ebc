"""Baselines of the contact EKF: the quasi-static inversion (the floor) and the generalised-momentum observer.

Both take the EKF's per-tick inputs (joint encoders and torques, the IMU) and answer a :class:`BaselineOutput`,
so one pipeline drives any of them. The base orientation comes from the IMU quaternion and the IMU frame's
placement on the base, the joints from the encoders; the base position is irrelevant (``H``, ``nle``, ``g`` and
the world-aligned point Jacobians of a free flyer do not depend on it) and set to 0. Foot forces act at the
lowest point of each foot's sphere (:mod:`hybrid_felan.estimators.contact_model`).

Torch-free (the online path).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..config import Config, is_number
from ..conventions import GRAVITY
from ..errors import ConfigError
from .contact_model import PointContacts, foot_spheres
from .ekf import EstimationError

__all__ = ["BaselineOutput", "QuasiStaticInversion", "MomentumObserverSettings", "MomentumObserver"]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a × b`` of two 3-vectors (``np.cross`` costs ten times more on one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _solve_normal(A: np.ndarray, b: np.ndarray, damping: float = 0.0) -> np.ndarray:
    """``argmin |A x − b|² + λ|x|²`` with ``λ = damping · mean(diag AᵀA)``, by the normal equations (A is a
    few tens of rows: this is several times cheaper than an SVD); plain least squares if they are singular."""
    N = A.T @ A
    if damping:
        N[np.diag_indices_from(N)] += damping * np.trace(N) / len(N)
    try:
        return np.linalg.solve(N, A.T @ b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, b, rcond=None)[0]


@dataclass(frozen=True)
class BaselineOutput:
    """One tick of a baseline estimator.

    Attributes
    ----------
    t : float, s
    forces : (n_feet, 3) N, world frame, on each foot at its sphere's lowest point (0 for feet not in contact)
    contact : (n_feet,) bool
    """

    t: float
    forces: np.ndarray
    contact: np.ndarray

    def __post_init__(self):
        if self.forces.ndim != 2 or self.forces.shape[1] != 3 or self.contact.shape != self.forces.shape[:1]:
            raise EstimationError(f"baseline output: forces must be (n_feet, 3) and contact (n_feet,), got "
                                  f"{self.forces.shape} and {self.contact.shape}")


class _Baseline:
    """Shared set-up and the template ``step``: input checks, configuration, stale-input handling; the
    estimator fills :meth:`_estimate`.

    Stale inputs: a stale joint (``joint_valid[j]`` False) keeps the value it is given (the last one received)
    in the configuration, its row of the force balance is dropped, and the feet it moves are left out of
    whatever needs their kinematics where another foot can serve; a stale IMU (``imu_valid`` False) is replaced
    by the last valid IMU sample (the given one if none came yet).
    """

    def __init__(self, dynamics, robot, *, imu_frame: str, foot_radius: float | None):
        if not robot.floating_base:
            raise ConfigError(f"{robot.name} has a fixed base: the contact baselines need a floating base")
        if (dynamics.nq, dynamics.nv) != (robot.nq, robot.nv):
            raise ConfigError(f"the dynamics model has nq={dynamics.nq}, nv={dynamics.nv}; robot {robot.name} "
                              f"has nq={robot.nq}, nv={robot.nv}")
        frame = robot.model.frames[robot.frame_id(imu_frame)]
        if frame.parentJoint != 1:
            raise ConfigError(f"IMU frame {imu_frame!r} is not on the base body of {robot.name}")
        self.dynamics, self.robot = dynamics, robot
        self.contacts = PointContacts(robot, foot_spheres(robot, radius=foot_radius))
        self.frames = tuple(f.frame for f in self.contacts.feet)
        self.n_feet = self.contacts.n
        self.nv, self.nj = robot.nv, robot.n_actuated
        self.R_bi = np.array(frame.placement.rotation)
        self.weight = robot.total_mass * abs(GRAVITY[2])
        self.q = robot.neutral()
        self.R_wb = np.eye(3)
        self._imu = None  # (gyro, acc, quat) of the last valid IMU sample
        # (n_feet, n_act) bool: the actuated joints that move each foot (its support path)
        model = robot.model
        self.foot_joints = np.zeros((self.n_feet, self.nj), dtype=bool)
        for k, foot in enumerate(self.contacts.feet):
            for j in model.supports[foot.joint]:
                idx = model.joints[j].idx_v - (self.nv - self.nj)
                if j > 1 and 0 <= idx < self.nj:
                    self.foot_joints[k, idx:idx + model.joints[j].nv] = True
        self.ticks = 0

    # ------------------------------------------------------------------------------------------ inputs
    def _joint_mask(self, joint_valid) -> np.ndarray:
        if joint_valid is None:
            return np.ones(self.nj, dtype=bool)
        mask = np.asarray(joint_valid, dtype=bool)
        if mask.shape != (self.nj,):
            raise EstimationError(f"joint_valid must be ({self.nj},) bool (robot joint order), got shape {mask.shape}")
        return mask

    def _imu_sample(self, gyro, acc, quat_wxyz, imu_valid: bool):
        sample = (np.asarray(gyro, float), np.asarray(acc, float), np.asarray(quat_wxyz, float))
        if imu_valid or self._imu is None:
            self._imu = sample
        return self._imu

    def _configuration(self, q_joints, quat_wxyz) -> np.ndarray:
        """(nq,) ``q`` with the base orientation ``R_wb = R_wi R_biᵀ`` from the IMU quaternion (IMU -> world, wxyz)."""
        w, x, y, z = (float(c) for c in quat_wxyz)
        norm = np.sqrt(w * w + x * x + y * y + z * z)
        if not np.isfinite(norm) or norm < 0.5:
            raise EstimationError(f"IMU quaternion {list(quat_wxyz)} is not a rotation")
        R_wb = pin.Quaternion(w / norm, x / norm, y / norm, z / norm).toRotationMatrix() @ self.R_bi.T
        self.R_wb = R_wb
        q = self.q
        q[3:7] = pin.Quaternion(R_wb).coeffs()  # xyzw
        q[7:] = q_joints
        return q

    def _rows(self, valid: np.ndarray) -> np.ndarray | slice:
        """Rows of the force balance to use: the base rows and the fresh joints' rows ((nv,) bool, or all)."""
        if valid.all():
            return slice(None)
        return np.concatenate([np.ones(self.nv - self.nj, dtype=bool), valid])

    # ------------------------------------------------------------------------------------------ step
    def step(self, t: float, q_joints, v_joints, tau_joints, gyro, acc, quat_wxyz, *, joint_valid=None,
             imu_valid: bool = True, contact=None) -> BaselineOutput:
        """One tick.

        Parameters
        ----------
        t : float, s
        q_joints, v_joints, tau_joints : (n_act,) rad, rad/s, N·m, robot joint order
        gyro : (3,) rad/s, IMU frame; acc : (3,) m/s², IMU frame (specific force); quat_wxyz : (4,) IMU -> world
        joint_valid : (n_act,) bool, optional; False marks a stale joint
        imu_valid : bool; False marks a stale IMU sample
        contact : (n_feet,) bool, optional; the true contact set (only the quasi-static inversion reads it)

        Raises
        ------
        EstimationError
            A non-finite input, a quaternion that is not a rotation, a wrongly shaped ``joint_valid`` or
            ``contact``, or (quasi-static inversion) no ``contact``.
        """
        valid = self._joint_mask(joint_valid)
        gyro, acc, quat = self._imu_sample(gyro, acc, quat_wxyz, bool(imu_valid))
        q_joints, v_joints, tau_joints = (np.asarray(a, float) for a in (q_joints, v_joints, tau_joints))
        inputs = (("q_joints", q_joints, self.nj), ("v_joints", v_joints, self.nj),
                  ("tau_joints", tau_joints, self.nj), ("gyro", gyro, 3), ("acc", acc, 3))
        if any(value.shape != (size,) for _, value, size in inputs) or not np.isfinite(
                np.concatenate([value for _, value, _ in inputs])).all():
            for name, value, size in inputs:
                if value.shape != (size,) or not np.isfinite(value).all():
                    raise EstimationError(f"{type(self).__name__}: {name} must be ({size},) finite at t={t}, "
                                          f"got {value.shape if value.shape != (size,) else value}")
        q = self._configuration(q_joints, quat)
        forces, state = self._estimate(t, q, v_joints, tau_joints, gyro, acc, valid, contact)
        self.ticks += 1
        return BaselineOutput(float(t), forces, state)

    def _estimate(self, t, q, v_joints, tau_joints, gyro, acc, valid, contact):
        raise NotImplementedError


class QuasiStaticInversion(_Baseline):
    """The floor: gravity only, the true contact set.

    Solves ``Sᵀτ + Σ_{c ∈ C} J_cᵀ f_c = g(q)`` for the forces of the feet in contact ``C`` by least squares over
    the ``nv`` rows (base wrench rows in N and N·m, joint rows in N·m, unweighted; the rows of stale joints are
    dropped); the feet not in contact get 0. Exact for a robot at rest; its error on a moving robot is the
    neglected ``H ν̇ + C ν + friction``.

    Parameters
    ----------
    dynamics : Dynamics
        Only ``gravity(q)`` is used.
    robot : RobotModel
        Kinematics: contact frames, foot spheres, the IMU frame.
    imu_frame : str
        The frame whose axes are the IMU's (on the base body).
    foot_radius : float, optional
        Spheres of this radius at the contact frames instead of the URDF's collision spheres.
    """

    def __init__(self, dynamics, robot, *, imu_frame: str, foot_radius: float | None = None):
        super().__init__(dynamics, robot, imu_frame=imu_frame, foot_radius=foot_radius)

    def _estimate(self, t, q, v_joints, tau_joints, gyro, acc, valid, contact):
        if contact is None:
            raise EstimationError("QuasiStaticInversion needs the true contact set: pass contact= (n_feet,) bool "
                                  f"in foot order {list(self.frames)}")
        contact = np.asarray(contact, dtype=bool)
        if contact.shape != (self.n_feet,):
            raise EstimationError(f"contact must be ({self.n_feet},) bool in foot order {list(self.frames)}, "
                                  f"got shape {contact.shape}")
        forces = np.zeros((self.n_feet, 3))
        feet = np.flatnonzero(contact)
        if feet.size:
            self.contacts.update(q)
            b = np.array(self.dynamics.gravity(q), dtype=float)
            b[self.nv - self.nj:] -= tau_joints
            rows = self._rows(valid)
            A = self.contacts.jacobians[feet].reshape(3 * feet.size, self.nv).T[rows]
            forces[feet] = _solve_normal(A, b[rows]).reshape(feet.size, 3)
        return forces, contact.copy()


@dataclass(frozen=True)
class MomentumObserverSettings(Config):
    """Settings of :class:`MomentumObserver` (SI units).

    ``dt`` (s) is the tick period; ``gain`` K (1/s) the observer's bandwidth (the residual follows the external
    generalised force through ``K/(s + K)``); a foot enters contact when its estimated normal force exceeds
    ``contact_on`` times its share of the weight and leaves below ``contact_off``; ``damping`` is the Tikhonov
    weight of the force least squares, relative to the mean diagonal of its normal matrix; ``warm_start``
    starts the residual at the quasi-static ``g(q) − Sᵀτ`` instead of 0 (no start-up transient);
    ``velocity_time_constant`` (s) is the complementary filter's time constant of the base linear velocity
    (accelerometer above ``1/(2π·τ)`` Hz, leg kinematics below; None: kinematics alone).
    """

    dt: float = 0.001
    gain: float = 200.0
    contact_on: float = 0.15
    contact_off: float = 0.05
    damping: float = 1e-6
    warm_start: bool = True
    velocity_time_constant: float | None = 0.5

    def __post_init__(self):
        for name in ("dt", "gain"):
            value = getattr(self, name)
            self.require(is_number(value) and np.isfinite(value) and value > 0, name, "a number > 0")
        self.require(is_number(self.damping) and np.isfinite(self.damping) and self.damping >= 0, "damping",
                     "a number >= 0")
        self.require(isinstance(self.warm_start, (bool, np.bool_)), "warm_start", "a bool")
        tc = self.velocity_time_constant
        self.require(tc is None or (is_number(tc) and np.isfinite(tc) and tc > 0), "velocity_time_constant",
                     "a number > 0 or None")
        for name in ("contact_on", "contact_off"):
            self.require(is_number(getattr(self, name)), name, "a number")
        if not 0 <= self.contact_off < self.contact_on:
            raise ConfigError(f"MomentumObserverSettings need 0 <= contact_off < contact_on, got contact_off="
                              f"{self.contact_off!r}, contact_on={self.contact_on!r}")


class MomentumObserver(_Baseline):
    """Generalised-momentum observer (De Luca & Mattone 2005; Bledt et al. 2018 for legged robots).

    With ``p = H(q)ν`` the equation of motion gives ``ṗ = Sᵀτ − nle(q, ν) − friction(ν) + Ḣν + Σ_c J_cᵀ f_c``
    (``ṗ = Hν̇ + Ḣν`` is calculus; it holds in Pinocchio's local base velocity too, as ``ν̇`` is the derivative of
    that ν). The residual ``ṙ = K(ṗ − β − r)``, ``β = Sᵀτ − nle − friction + Ḣν``, obeys ``ṙ = K(Σ J_cᵀf_c − r)``
    without the acceleration. Any :class:`~hybrid_felan.dynamics.Dynamics` serves: no Coriolis matrix is needed,
    because over one tick ``H_kν_k − H_{k−1}ν_{k−1} = H̄Δν + ΔH ν̄`` exactly (``H̄``, ``ν̄`` the means of the two
    ticks), so ``ΔH ν̄`` is the tick's ``∫Ḣν dt`` (second order) and ``Δp − ∫Ḣν dt = H̄Δν``. One tick::

        r_k = e^{−K dt} r_{k−1} + (1 − e^{−K dt}) (H̄Δν/dt − mean(Sᵀτ − nle − friction))

    the recursion of ``r_k = K_d(p_k − p_0 − Σ_i (β_i + r_{i−1}) dt)`` with ``K_d = (1 − e^{−K dt})/dt``: the exact
    discretisation of the first-order lag, so a step of the external force gives ``1 − e^{−K t}`` at the ticks
    and any ``K dt`` is stable (forward Euler's ``K`` is unstable beyond ``K dt = 2``).

    The velocity ``ν``: joints from the encoders; base angular from the gyro (``ω_b = R_bi ω_imu``); base
    linear from a complementary filter: the accelerometer's integral (``v̇ = R_bi a_imu + R_wbᵀg − ω̇×r −
    ω×(ω×r) − ω×v``, trapezoid over the tick) pulled with time constant ``velocity_time_constant`` towards the
    leg kinematics (least squares of ``J_c ν = 0`` over the feet believed in contact at the previous tick, those
    on a stale joint left out while another serves); the accelerometer alone with no foot believed in contact.
    ``velocity_time_constant=None``: the kinematics alone (the previous value in flight). The residual carries
    ``K·H·δν`` of a velocity error ``δν``: the kinematic velocity's tick-to-tick noise from feet that slip
    (mm/s on MuJoCo's soft contacts) costs tens of N at ``K = 200 /s``, which the accelerometer removes.

    Contact: hysteresis on each foot's normal force from the damped least squares of ``r ≈ Σ_c J_cᵀ f_c`` over
    every foot (``contact_on`` / ``contact_off`` times ``m|g|/n_feet``; a foot on a stale joint keeps its state).
    Forces: the same fit over the feet ``B`` now believed in contact only, ``r ≈ Σ_{c ∈ B} J_cᵀ f_c``, the others
    0 (rows of stale joints dropped from both). Judging contact on the fit over ``B`` would let a landing foot's
    load go to its neighbours through the base rows and delay its detection.

    Parameters
    ----------
    dynamics : Dynamics
        ``mass_matrix``, ``nonlinear_effects``, ``friction`` and (warm start) ``gravity`` are used.
    robot : RobotModel
        Kinematics: contact frames, foot spheres, the IMU frame.
    imu_frame : str
        The frame whose axes are the IMU's (on the base body).
    settings : MomentumObserverSettings, optional
    foot_radius : float, optional
        Spheres of this radius at the contact frames instead of the URDF's collision spheres.
    """

    def __init__(self, dynamics, robot, *, imu_frame: str, settings: MomentumObserverSettings | None = None,
                 foot_radius: float | None = None):
        super().__init__(dynamics, robot, imu_frame=imu_frame, foot_radius=foot_radius)
        self.settings = s = settings or MomentumObserverSettings()
        if not isinstance(s, MomentumObserverSettings):
            raise ConfigError(f"settings must be MomentumObserverSettings, got {type(s).__name__}")
        self.decay = float(np.exp(-s.gain * s.dt))
        self.contact = np.ones(self.n_feet, dtype=bool)
        self.residual = np.zeros(self.nv)
        self.velocity = np.zeros(self.nv)
        self.all_forces = np.zeros((self.n_feet, 3))  # N, world: the fit over every foot (contact decisions)
        self._previous = None  # (H, ν, Sᵀτ − nle − friction) of the previous tick
        tc = s.velocity_time_constant
        self._blend = None if tc is None else 1.0 - float(np.exp(-s.dt / tc))  # complementary filter, per tick
        self._base_acc = None  # m/s², base frame: the previous tick's derivative of the base linear velocity
        frame_r = robot.model.frames[robot.frame_id(imu_frame)].placement.translation
        self.r_imu = np.array(frame_r)
        self._imu_offset = bool(np.any(self.r_imu != 0.0))

    def _kinematic_velocity(self, v, valid):
        """Base linear velocity (base frame, m/s) with the stance feet still, ``J_c,lin v_lin = −J_c,rest ν_rest``
        in least squares over the believed-in-contact feet (those on a stale joint left out while another
        serves); None when no foot is believed in contact."""
        feet = self.contact & ~(self.foot_joints & ~valid).any(axis=1)
        if not feet.any():
            feet = self.contact
        if not feet.any():
            return None
        J = self.contacts.jacobians[feet]
        A = J[:, :, :3].reshape(-1, 3)
        b = -(J[:, :, 3:].reshape(-1, self.nv - 3) @ v[3:])
        return np.linalg.solve(A.T @ A, A.T @ b)

    def _acceleration(self, acc, v, w_dot):
        """``v̇_lin`` (base frame, m/s²): ``R_bi a_imu + R_wbᵀg − ω̇×r − ω×(ω×r) − ω×v`` (``r`` the IMU offset)."""
        w, r = v[3:6], self.r_imu
        a = self.R_bi @ acc + self.R_wb.T @ GRAVITY - _cross(w, v[:3])
        if self._imu_offset:
            a -= _cross(w_dot, r) + _cross(w, _cross(w, r))
        return a

    def _estimate(self, t, q, v_joints, tau_joints, gyro, acc, valid, contact):
        s, nb = self.settings, self.nv - self.nj
        d = self.dynamics
        self.contacts.update(q)
        v = self.velocity
        v[nb:] = v_joints
        w_prev = v[3:6].copy()
        v[3:6] = self.R_bi @ gyro
        kinematic = self._kinematic_velocity(v, valid)
        first = self._previous is None
        now = self._acceleration(acc, v, np.zeros(3) if first else (v[3:6] - w_prev) / s.dt)
        if first or self._blend is None:  # kinematics alone (the previous velocity in flight)
            if kinematic is not None:
                v[:3] = kinematic
        else:  # complementary filter: the accelerometer's integral, pulled towards the kinematics
            predicted = v[:3] + 0.5 * s.dt * (self._base_acc + now)
            v[:3] = predicted if kinematic is None else predicted + self._blend * (kinematic - predicted)
        self._base_acc = now
        H = np.asarray(d.mass_matrix(q), dtype=float)
        drive = -(np.asarray(d.nonlinear_effects(q, v), float) + np.asarray(d.friction(v), float))
        drive[nb:] += tau_joints
        if self._previous is None:
            if s.warm_start:
                self.residual = np.array(d.gravity(q), dtype=float)
                self.residual[nb:] -= tau_joints
        else:
            H0, v0, drive0 = self._previous
            measured = 0.5 * (H + H0) @ (v - v0) / s.dt - 0.5 * (drive + drive0)
            self.residual = self.decay * self.residual + (1.0 - self.decay) * measured
        self._previous = (H, v.copy(), drive)
        if not np.all(np.isfinite(self.residual)):
            raise EstimationError(f"MomentumObserver: the residual became non-finite at t={t:.4f} s")
        return self._forces(valid)

    def _forces(self, valid):
        nf, nv = self.n_feet, self.nv
        rows = self._rows(valid)
        r = self.residual[rows]
        JT = self.contacts.jacobians.reshape(3 * nf, nv).T[rows]  # (rows, 3·n_feet)
        every = _solve_normal(JT, r, self.settings.damping).reshape(nf, 3)
        self.all_forces = every
        fz = every[:, 2]
        share = self.weight / nf
        on, off = fz > self.settings.contact_on * share, fz < self.settings.contact_off * share
        held = (self.foot_joints & ~valid).any(axis=1)
        self.contact = np.where(held, self.contact, np.where(on, True, np.where(off, False, self.contact)))
        stance = np.flatnonzero(self.contact)
        if stance.size == nf:
            return every.copy(), self.contact.copy()
        forces = np.zeros((nf, 3))
        if stance.size:
            cols = (3 * stance[:, None] + np.arange(3)).ravel()
            forces[stance] = _solve_normal(JT[:, cols], r, self.settings.damping).reshape(-1, 3)
        return forces, self.contact.copy()
