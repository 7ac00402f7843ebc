"""Contact-force EKF on a floating-base dynamics model (any :class:`hybrid_felan.dynamics.Dynamics`).

State ``x = [ν, f]``: the generalised velocity (base twist in the base frame, joint velocities) and a 3-D world
force per foot, acting at the lowest point of the foot's sphere. Process (one tick ``dt``)::

    ν⁺ = ν + dt·H⁻¹(Sᵀτ + Σ_c J_cᵀ f_c − nle(q, ν) − friction(ν)),    f⁺ = f + w   (random walk)

with the base orientation from the IMU quaternion and the joints from the encoders. Measurements: joint
velocities, gyro ``R_biᵀω``, accelerometer ``R_biᵀ(ν̇_lin + ω̇×r + ω×v + ω×(ω×r) − R_wbᵀg)`` (``ν̇`` the same
``H⁻¹(…)`` at this tick's torques: the local-frame derivative, Pinocchio's convention), zero velocity of stance
feet, zero force of feet clearly in the air (higher than ``air_height`` above the lowest foot; a foot near the
floor whose force fell below the contact threshold keeps a free force estimate, so that it can come back). The covariance propagation neglects ``∂(nle + friction)/∂ν`` (the mean
propagation is exact). filterpy's ``ExtendedKalmanFilter`` does the update (Joseph form); its linear predict is
replaced by the process above (``predict_x`` and ``F``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import scipy.linalg
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from ..config import Config
from ..conventions import GRAVITY
from ..errors import ConfigError, HybridFelanError
from .contact_model import PointContacts, foot_spheres

__all__ = ["EstimationError", "ContactEKFSettings", "EKFOutput", "ContactEKF", "skew"]


class EstimationError(HybridFelanError, RuntimeError):
    """The filter cannot go on (its covariance lost definiteness, a non-finite input or state)."""


def skew(x: np.ndarray) -> np.ndarray:
    """(3, 3) ``[x]×`` with ``[x]× y = x × y``."""
    return np.array([[0.0, -x[2], x[1]], [x[2], 0.0, -x[0]], [-x[1], x[0], 0.0]])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a × b`` of two 3-vectors (``np.cross`` costs ten times more on one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@dataclass(frozen=True)
class ContactEKFSettings(Config):
    """Noise densities and thresholds of :class:`ContactEKF` (SI units).

    ``velocity_process`` (m/s/√s, rad/s/√s) and ``force_process`` (N/√s) are process-noise densities
    (``Q = σ²·dt``); the ``*_noise`` fields are measurement standard deviations; a foot enters contact when its
    estimated normal force exceeds ``contact_on`` times its share of the weight and leaves below ``contact_off``;
    a foot higher than ``air_height`` above the lowest foot is taken as in the air. An update group whose
    innovation exceeds the ``gate_probability`` quantile of χ² is rejected (None: no gating).
    """

    dt: float = 0.001
    velocity_process: float = 0.5
    force_process: float = 5000.0
    joint_velocity_noise: float = 0.02
    gyro_noise: float = 0.005
    acc_noise: float = 0.05
    stance_velocity_noise: float = 0.01
    swing_force_noise: float = 0.5
    contact_on: float = 0.15
    contact_off: float = 0.05
    air_height: float = 0.03
    gate_probability: float | None = 0.99999
    initial_velocity_std: float = 0.1
    initial_force_std: float = 50.0

    def __post_init__(self):
        for name in ("dt", "velocity_process", "force_process", "joint_velocity_noise", "gyro_noise",
                     "acc_noise", "stance_velocity_noise", "swing_force_noise", "air_height",
                     "initial_velocity_std", "initial_force_std"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ConfigError(f"EKF setting {name} must be a number > 0, got {value!r}")
        if not 0 <= self.contact_off < self.contact_on:
            raise ConfigError(f"EKF settings need 0 <= contact_off < contact_on, got {self.contact_off!r}, "
                              f"{self.contact_on!r}")
        if self.gate_probability is not None and not 0 < self.gate_probability < 1:
            raise ConfigError(f"gate_probability must be in (0, 1) or None, got {self.gate_probability!r}")


@dataclass(frozen=True)
class EKFOutput:
    """One tick of the estimator.

    Attributes
    ----------
    t : float, s
    forces : (n_feet, 3) N, world frame, on each foot at its sphere's lowest point
    force_cov : (n_feet, 3, 3) N²
    contact : (n_feet,) bool; contact_probability : (n_feet,)
    velocity : (nv,) the estimated generalised velocity
    nis : float, normalised innovation squared of the accepted measurements; dof : int, their number
    rejected : tuple of str, measurement groups rejected by the gate this tick
    """

    t: float
    forces: np.ndarray
    force_cov: np.ndarray
    contact: np.ndarray
    contact_probability: np.ndarray
    velocity: np.ndarray
    nis: float
    dof: int
    rejected: tuple[str, ...]


class _Filter(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear process: ``x⁺ = x + dt·[A(x); 0]`` (A set by the estimator)."""

    def __init__(self, dim_x: int, dim_z: int, process):
        super().__init__(dim_x, dim_z)
        self.x = np.zeros(dim_x)
        self.process = process

    def predict_x(self, u=0):
        self.x = self.process(self.x)


class ContactEKF:
    """Online contact forces of a floating-base robot from joint and IMU measurements.

    Parameters
    ----------
    dynamics : Dynamics
        The model (``RobotModel`` — the CAD prior —, a fitted model's view, an exported evaluator).
    robot : RobotModel
        Kinematics: contact frames, foot spheres (collision geometry), the IMU frame.
    imu_frame : str
        The frame whose axes are the IMU's (on the base body).
    settings : ContactEKFSettings, optional
    foot_radius : float, optional
        Spheres of this radius at the contact frames instead of the URDF's collision spheres.
    """

    def __init__(self, dynamics, robot, *, imu_frame: str, settings: ContactEKFSettings | None = None,
                 foot_radius: float | None = None):
        if not robot.floating_base:
            raise ConfigError(f"{robot.name} has a fixed base: the contact EKF needs a floating base")
        if (dynamics.nq, dynamics.nv) != (robot.nq, robot.nv):
            raise ConfigError(f"the dynamics model has nq={dynamics.nq}, nv={dynamics.nv}; robot {robot.name} "
                              f"has nq={robot.nq}, nv={robot.nv}")
        self.dynamics, self.robot = dynamics, robot
        self.settings = s = settings or ContactEKFSettings()
        self.contacts = PointContacts(robot, foot_spheres(robot, radius=foot_radius))
        self.n_feet = nf = self.contacts.n
        self.nv = nv = robot.nv
        self.nj = robot.n_actuated
        self.dim = nv + 3 * nf
        frame = robot.model.frames[robot.frame_id(imu_frame)]
        if frame.parentJoint != 1:
            raise ConfigError(f"IMU frame {imu_frame!r} is not on the base body of {robot.name}")
        self.R_bi = np.array(frame.placement.rotation)
        self.r_imu = np.array(frame.placement.translation)
        self.weight = robot.total_mass * abs(GRAVITY[2])
        self.filter = _Filter(self.dim, 1, self._process)
        self._I = np.eye(self.dim)
        self._Q = np.diag(np.r_[np.full(nv, s.velocity_process ** 2 * s.dt), np.full(3 * nf, s.force_process ** 2 * s.dt)])
        self._gate = None if s.gate_probability is None else {k: chi2.ppf(s.gate_probability, k) for k in range(1, 64)}
        self.q = robot.neutral()
        self.R_wb = np.eye(3)  # base to world, set by each tick's IMU quaternion
        self._cached = None  # (Hinv_b, Hinv_JT) of the previous tick, for the predict
        self._started = False
        self.contact = np.ones(nf, dtype=bool)
        self.airborne = np.zeros(nf, dtype=bool)
        self._measurement_buffers()
        self.ticks = 0
        self.rejections = 0

    # ------------------------------------------------------------------------------------------ model
    def _configuration(self, q_joints, quat_wxyz) -> np.ndarray:
        w, x, y, z = (float(c) for c in quat_wxyz)
        norm = np.sqrt(w * w + x * x + y * y + z * z)
        if not np.isfinite(norm) or norm < 0.5:
            raise EstimationError(f"IMU quaternion {list(quat_wxyz)} is not a rotation")
        R_wi = pin.Quaternion(w / norm, x / norm, y / norm, z / norm).toRotationMatrix()
        R_wb = R_wi @ self.R_bi.T
        self.R_wb = R_wb
        q = self.q
        q[:3] = 0.0
        q[3:7] = pin.Quaternion(R_wb).coeffs()  # xyzw
        q[7:] = q_joints
        return q

    def _kinematics(self, q):
        """Cholesky factor of ``H(q)`` and ``H⁻¹J_cᵀ`` (nv, 3·n_feet) at this tick's configuration."""
        factor = scipy.linalg.cho_factor(self.dynamics.mass_matrix(q), check_finite=False)
        self.contacts.update(q)
        JT = self.contacts.jacobians.reshape(3 * self.n_feet, self.nv).T
        return factor, scipy.linalg.cho_solve(factor, JT, check_finite=False)

    def _drift(self, q, v, tau_joints, factor):
        """``H⁻¹b`` with ``b = Sᵀτ − nle(q, ν) − friction(ν)``."""
        d = self.dynamics
        b = -(d.nonlinear_effects(q, v) + d.friction(v))
        b[6:] += tau_joints
        return scipy.linalg.cho_solve(factor, b, check_finite=False)

    def _process(self, x):
        Hinv_b, Hinv_JT = self._cached
        out = x.copy()
        out[:self.nv] += self.settings.dt * (Hinv_b + Hinv_JT @ x[self.nv:])
        return out

    # ------------------------------------------------------------------------------------------ step
    def step(self, t: float, q_joints, v_joints, tau_joints, gyro, acc, quat_wxyz) -> EKFOutput:
        """One tick: predict with the previous tick's torques, update with this tick's measurements.

        Parameters are joint side (robot order, rad, rad/s, N·m) and IMU frame (rad/s, m/s², ``[w, x, y, z]``
        IMU to world).
        """
        nv, nf = self.nv, self.n_feet
        f = self.filter
        q = self._configuration(q_joints, quat_wxyz)
        if not self._started:
            self._start(v_joints, gyro)
        else:
            f.F = self._transition()
            f.Q = self._Q
            f.predict()
        factor, Hinv_JT = self._kinematics(q)
        Hinv_b = self._drift(q, f.x[:nv], tau_joints, factor)
        self._update_contacts()
        rejected, nis, dof = self._update(Hinv_b, Hinv_JT, np.asarray(v_joints, float), np.asarray(gyro, float),
                                          np.asarray(acc, float))
        self._check_covariance(t)
        self._cached = (self._drift(q, f.x[:nv], tau_joints, factor), Hinv_JT)
        self.ticks += 1
        forces = f.x[nv:].reshape(nf, 3).copy()
        cov = np.stack([f.P[nv + 3 * k:nv + 3 * k + 3, nv + 3 * k:nv + 3 * k + 3] for k in range(nf)])
        return EKFOutput(float(t), forces, cov, self.contact.copy(), self._probability(forces), f.x[:nv].copy(),
                         nis, dof, rejected)

    def _start(self, v_joints, gyro):
        s, nv, nf = self.settings, self.nv, self.n_feet
        x = np.zeros(self.dim)
        x[3:6] = self.R_bi @ np.asarray(gyro, float)
        x[6:nv] = v_joints
        x[nv + 2::3] = self.weight / nf
        self.filter.x = x
        self.filter.P = np.diag(np.r_[np.full(nv, s.initial_velocity_std ** 2),
                                      np.full(3 * nf, s.initial_force_std ** 2)])
        self._started = True

    def _transition(self) -> np.ndarray:
        _, Hinv_JT = self._cached
        F = self._I.copy()
        F[:self.nv, self.nv:] = self.settings.dt * Hinv_JT
        return F

    def _update_contacts(self):
        s, nv = self.settings, self.nv
        fz = self.filter.x[nv + 2::3]
        share = self.weight / self.n_feet
        on = fz > s.contact_on * share
        off = fz < s.contact_off * share
        heights = self.contacts.points[:, 2]
        self.airborne = heights - heights.min() > s.air_height
        self.contact = np.where(on & ~self.airborne, True, np.where(off | self.airborne, False, self.contact))

    def _probability(self, forces) -> np.ndarray:
        share = self.weight / self.n_feet
        s = self.settings
        mid, width = 0.5 * (s.contact_on + s.contact_off) * share, 0.25 * (s.contact_on - s.contact_off) * share
        return 1.0 / (1.0 + np.exp(-(forces[:, 2] - mid) / width))

    def _measurement_buffers(self):
        """The constant parts of the measurement model, built once: Jacobian rows and noise of each group."""
        s, nv, nf, dim = self.settings, self.nv, self.n_feet, self.dim
        Hj = np.zeros((self.nj, dim))
        Hj[:, 6:nv] = np.eye(self.nj)
        Hg = np.zeros((3, dim))
        Hg[:, 3:6] = self.R_bi.T
        swing = []
        for k in range(nf):
            Hf = np.zeros((3, dim))
            Hf[:, nv + 3 * k:nv + 3 * k + 3] = np.eye(3)
            swing.append(Hf)
        self._meas = {
            "Hj": Hj, "rj": np.full(self.nj, s.joint_velocity_noise ** 2), "Hg": Hg, "rg": np.full(3, s.gyro_noise ** 2),
            "Ha": np.zeros((3, dim)), "ra": np.full(3, s.acc_noise ** 2),
            "Hs": [np.zeros((3, dim)) for _ in range(nf)], "rs": np.full(3, s.stance_velocity_noise ** 2),
            "Hf": swing, "rf": np.full(3, s.swing_force_noise ** 2), "zero": np.zeros(3),
            "stance": [f"stance_{f.frame}" for f in self.contacts.feet],
            "swing": [f"swing_{f.frame}" for f in self.contacts.feet],
            "g_base": -GRAVITY, "eye": np.eye(3), "skew_r": skew(self.r_imu),
        }

    def _groups(self, Hinv_b, Hinv_JT, v_joints, gyro, acc):
        """Measurement groups ``(name, z, h(x), H, R diagonal)`` at the prior state."""
        nv, nf, m = self.nv, self.n_feet, self._meas
        x = self.filter.x
        v, w = x[:3], x[3:6]
        Rt = self.R_bi.T
        groups = [("joint_velocity", v_joints, x[6:nv], m["Hj"], m["rj"]), ("gyro", gyro, Rt @ w, m["Hg"], m["rg"])]
        a = Hinv_b + Hinv_JT @ x[nv:]
        r = self.r_imu
        h_acc = Rt @ (a[:3] + _cross(a[3:6], r) + _cross(w, v) + _cross(w, _cross(w, r)) + self.R_wb.T @ m["g_base"])
        Ha = m["Ha"]
        Ha[:, nv:] = Rt @ (Hinv_JT[:3] - m["skew_r"] @ Hinv_JT[3:6])
        Ha[:, :3] = Rt @ skew(w)
        Ha[:, 3:6] = Rt @ (-skew(v) + np.dot(w, r) * m["eye"] + np.outer(w, r) - 2 * np.outer(r, w))
        groups.append(("accelerometer", acc, h_acc, Ha, m["ra"]))
        for k in range(nf):
            if self.contact[k]:
                J = self.contacts.jacobians[k]
                Hs = m["Hs"][k]
                Hs[:, :nv] = J
                groups.append((m["stance"][k], m["zero"], J @ x[:nv], Hs, m["rs"]))
            elif self.airborne[k]:  # clearly in the air: no force; near the floor the force stays free
                groups.append((m["swing"][k], m["zero"], x[nv + 3 * k:nv + 3 * k + 3], m["Hf"][k], m["rf"]))
        return groups

    def _update(self, Hinv_b, Hinv_JT, v_joints, gyro, acc):
        f = self.filter
        groups = self._groups(Hinv_b, Hinv_JT, v_joints, gyro, acc)
        z = np.concatenate([g[1] for g in groups])
        hx = np.concatenate([g[2] for g in groups])
        Hm = np.vstack([g[3] for g in groups])
        r = np.concatenate([g[4] for g in groups])
        rejected = []
        if self._gate is not None:  # each group's NIS from its block of the stacked innovation covariance
            S = Hm @ f.P @ Hm.T
            S[np.diag_indices_from(S)] += r
            y = z - hx
            keep = np.ones(len(z), dtype=bool)
            start = 0
            for name, zg, *_ in groups:
                sl = slice(start, start + len(zg))
                start = sl.stop
                if y[sl] @ np.linalg.solve(S[sl, sl], y[sl]) > self._gate[len(zg)]:
                    rejected.append(name)
                    keep[sl] = False
            self.rejections += len(rejected)
            if not keep.any():
                return tuple(rejected), 0.0, 0
            if rejected:
                z, hx, Hm, r = z[keep], hx[keep], Hm[keep], r[keep]
        f.dim_z = len(z)
        f.update(z, lambda _x: Hm, lambda _x: hx, R=np.diag(r))
        nis = float(f.y @ f.SI @ f.y)
        return tuple(rejected), nis, len(z)

    def _check_covariance(self, t):
        P = self.filter.P
        P = 0.5 * (P + P.T)
        self.filter.P = P
        try:
            np.linalg.cholesky(P)
        except np.linalg.LinAlgError as err:
            raise EstimationError(f"the EKF covariance lost positive definiteness at t={t:.4f} s") from err
        if not np.all(np.isfinite(self.filter.x)):
            raise EstimationError(f"the EKF state became non-finite at t={t:.4f} s")
