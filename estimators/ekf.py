"""Contact-force EKF on a floating-base dynamics model (any :class:`hybrid_felan.dynamics.Dynamics`).

State ``x = [ν, f]``: the generalised velocity (base twist in the base frame, joint velocities) and a 3-D world
force per foot, acting at the lowest point of the foot's sphere. Process (one tick ``dt``)::

    ν⁺ = ν + dt·H⁻¹(Sᵀτ + Σ_c J_cᵀ f_c − nle(q, ν) − friction(ν)),    f⁺ = f + w   (random walk)

with the base orientation from the IMU quaternion and the joints from the encoders. Measurements: joint
velocities, gyro ``R_biᵀω``, accelerometer ``R_biᵀ(ν̇_lin + ω̇×r + ω×v + ω×(ω×r) − R_wbᵀg)`` (``ν̇`` the same
``H⁻¹(…)`` at this tick's torques: the local-frame derivative, Pinocchio's convention), zero velocity of stance
feet, zero force of feet clearly in the air (higher than ``air_height`` above the lowest foot; a foot near the
floor whose force fell below the contact threshold keeps a free force estimate, so that it can come back). The
covariance propagation neglects ``∂(nle + friction)/∂ν`` (the mean propagation is exact).

filterpy's ``ExtendedKalmanFilter`` carries the state and covariance. Its linear predict is replaced by the
process above (``predict_x``; ``predict`` forms ``F P Fᵀ + Q`` from the block structure of ``F``), and the
update is filterpy's Joseph form on the innovation covariance ``S`` that the χ² gate already built
(``joseph_update``; filterpy's ``update`` would rebuild ``S`` and take a general inverse). Per tick the
dynamics are asked for ``(H, nle)`` once at the prior velocity (``evaluate(q, v)`` when the model has it, as the
exported evaluators and ``RobotModel`` do) and for ``nle`` once at the posterior velocity (next tick's drift).

Stale inputs: a joint marked invalid (its CAN frame is old) gives no velocity measurement; its angle is held,
so its chain is taken as locked (its rows drop out of ``H⁻¹(…)``: zero acceleration, its held torque unused) and
a weak zero-velocity prior (``stale_velocity_noise``) replaces the measurement. A foot whose chain holds such a
joint gets neither a stance nor a swing update (its force is a free random walk, seen only through the base;
its contact state frozen). An invalid IMU gives no gyro or accelerometer update and the orientation stays the
last valid one. Non-finite values are refused in valid channels and replaced by the last used value in invalid
ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from filterpy.kalman import ExtendedKalmanFilter
from scipy.linalg import lapack
from scipy.stats import chi2

from ..config import Config
from ..conventions import GRAVITY
from ..errors import ConfigError, HybridFelanError
from ..robots.robot_model import RobotModel
from .contact_model import PointContacts, foot_spheres

__all__ = ["EstimationError", "ContactEKFSettings", "EKFOutput", "ContactEKF", "ContactKalmanFilter", "skew"]

_IMU_FIELDS = ((slice(0, 3), "gyro", 3), (slice(3, 6), "acc", 3), (slice(6, 10), "quat_wxyz", 4))


class EstimationError(HybridFelanError, RuntimeError):
    """The filter cannot go on (its covariance lost definiteness, a non-finite input or state, a bad input)."""


def skew(x: np.ndarray) -> np.ndarray:
    """(3, 3) ``[x]×`` with ``[x]× y = x × y``."""
    return np.array([[0.0, -x[2], x[1]], [x[2], 0.0, -x[0]], [-x[1], x[0], 0.0]])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a × b`` of two 3-vectors (``np.cross`` costs ten times more on one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _quat_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """(3, 3) rotation of the unit quaternion ``w + xi + yj + zk``."""
    return np.array([[1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
                     [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
                     [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)]])


@dataclass(frozen=True)
class ContactEKFSettings(Config):
    """Noise densities and thresholds of :class:`ContactEKF` (SI units).

    ``velocity_process`` (m/s/√s, rad/s/√s) and ``force_process`` (N/√s) are process-noise densities
    (``Q = σ²·dt``); the ``*_noise`` fields are measurement standard deviations; a foot enters contact when its
    estimated normal force exceeds ``contact_on`` times its share of the weight and leaves below ``contact_off``;
    a foot higher than ``air_height`` above the lowest foot is taken as in the air. An update group whose
    innovation exceeds the ``gate_probability`` quantile of χ² is rejected (None: no gating); a group rejected
    ``gate_reset`` ticks in a row is taken again (the state, not the sensor, has gone wrong: a gate that kept
    refusing it would lock the filter out; each reset is counted in ``gate_resets``). The joint encoders are
    never gated: they measure the state directly, and a rejected encoder group only lets the state run away.

    The defaults were tuned on CAN logs of ``simulate-can`` scenarios (seeds 31-35, not the benchmark's):
    ``acc_noise`` is the accelerometer's weight in the filter, not the sensor's datasheet noise: the specific
    force it measures also carries every unmodelled force on the trunk (a push of 10 % of the weight is
    1 m/s²), the bias (±0.1 m/s²) and vibration, and a tight value turns each of those into foot forces (the
    worst foot's RMSE with the true model on a pushed b1: 3.2 % of the weight at 0.05 m/s², 0.12 % at 10). With
    the joint torques and the stance feet the forces are observable without it. ``force_process`` 300 N/√s
    (9.5 N per 1-ms tick) smooths the per-tick noise of the torques and still follows a foot's lift-off within
    the contact hysteresis; ``stance_velocity_noise`` 0.03 m/s covers the slip and roll of a rubber foot.
    ``stale_velocity_noise`` (rad/s) is the standard deviation of the zero-velocity prior that replaces the
    velocity measurement of a stale (locked) joint; loose, so that the joint's first fresh reading passes the
    gate.
    """

    dt: float = 0.001
    velocity_process: float = 0.5
    force_process: float = 300.0
    joint_velocity_noise: float = 0.02
    gyro_noise: float = 0.005
    acc_noise: float = 10.0
    stance_velocity_noise: float = 0.03
    swing_force_noise: float = 0.5
    stale_velocity_noise: float = 3.0
    contact_on: float = 0.15
    contact_off: float = 0.05
    air_height: float = 0.03
    gate_probability: float | None = 0.99999
    gate_reset: int = 20
    initial_velocity_std: float = 0.1
    initial_force_std: float = 50.0
    wrench_process: float = 300.0
    initial_wrench_std: float = 20.0

    def __post_init__(self):
        for name in ("dt", "velocity_process", "force_process", "joint_velocity_noise", "gyro_noise",
                     "acc_noise", "stance_velocity_noise", "swing_force_noise", "stale_velocity_noise", "air_height",
                     "initial_velocity_std", "initial_force_std", "wrench_process", "initial_wrench_std"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ConfigError(f"EKF setting {name} must be a number > 0, got {value!r}")
        if not 0 <= self.contact_off < self.contact_on:
            raise ConfigError(f"EKF settings need 0 <= contact_off < contact_on, got {self.contact_off!r}, "
                              f"{self.contact_on!r}")
        if not (isinstance(self.gate_reset, (int, np.integer)) and not isinstance(self.gate_reset, bool)
                and self.gate_reset >= 1):
            raise ConfigError(f"EKF setting gate_reset must be an integer >= 1 (ticks), got {self.gate_reset!r}")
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
    velocity : (nv,) the estimated generalised velocity (m/s, rad/s; base twist in the base frame)
    nis : float, normalised innovation squared of the accepted measurements; dof : int, their number
    rejected : tuple of str, measurement groups rejected by the gate this tick
    valid : bool, every joint and the IMU were fresh this tick (False: a degraded tick)
    foot_valid : (n_feet,) bool, the foot's chain had no stale joint (False: its force was not measured this
        tick, a free random walk, and its contact state is the last one)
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
    valid: bool
    foot_valid: np.ndarray
    wrench: np.ndarray | None = None
    wrench_cov: np.ndarray | None = None


class ContactKalmanFilter(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear process ``x⁺ = x + dt·[d + A f; 0]`` and in-place algebra.

    ``drift`` (nv,) ``d = H⁻¹(Sᵀτ − nle − friction)`` and ``coupling`` (nv, n_f) ``A = H⁻¹J_cᵀ`` are set by the
    estimator before each :meth:`predict`; ``F = [[I, dt·A], [0, I]]``.
    """

    def __init__(self, dim_x: int, nv: int, dt: float, q_diag: np.ndarray, max_z: int):
        super().__init__(dim_x, 1)
        self.nv, self.dt = nv, dt
        self.x = np.zeros(dim_x)
        self.P = np.eye(dim_x)
        self.Q = np.diag(q_diag)
        self._q_diag = q_diag
        self.drift = np.zeros(nv)
        self.coupling = np.zeros((nv, dim_x - nv))
        self.F = np.eye(dim_x)
        self._dtA = np.zeros((nv, dim_x - nv))
        self._AP = np.zeros((nv, dim_x))
        self._PA = np.zeros((dim_x, nv))
        self._T = np.zeros((dim_x, dim_x))
        self._KH = np.zeros((dim_x, dim_x))
        self._KRK = np.zeros((dim_x, dim_x))
        self._flat = {name: np.zeros(size) for name, size in
                      (("K", dim_x * max_z), ("KR", dim_x * max_z), ("SI", max_z * max_z))}
        self.x_prior, self.P_prior = self.x.copy(), self.P.copy()
        self.x_post, self.P_post = self.x.copy(), self.P.copy()

    def predict_x(self, u=0):
        nv = self.nv
        self.x[:nv] += self.dt * (self.drift + self.coupling @ self.x[nv:])

    def predict(self, u=0):
        """filterpy's predict, ``P ← F P Fᵀ + Q``, using ``F = I + E`` with ``E`` only in the (ν, f) block."""
        self.predict_x(u)
        nv, P = self.nv, self.P
        dtA = np.multiply(self.dt, self.coupling, out=self._dtA)
        self.F[:nv, nv:] = dtA
        P[:nv] += np.dot(dtA, P[nv:], out=self._AP)  # F P
        P[:, :nv] += np.dot(P[:, nv:], dtA.T, out=self._PA)  # (F P) Fᵀ
        P.reshape(-1)[::P.shape[0] + 1] += self._q_diag
        np.copyto(self.x_prior, self.x)
        np.copyto(self.P_prior, P)

    def joseph_update(self, Hm: np.ndarray, y: np.ndarray, r: np.ndarray, PHT: np.ndarray, S: np.ndarray,
                      factor: np.ndarray | None = None):
        """filterpy's update with the innovation ``y = z − h(x)`` (m,), ``H`` (m, dim_x), ``R = diag(r)`` and the
        already formed ``PHT = P Hᵀ`` and ``S = H P Hᵀ + R``: ``K = P Hᵀ S⁻¹``, ``x ← x + K y``,
        ``P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ`` (Joseph form). ``S⁻¹`` from the Cholesky factor of ``S``
        (``factor``: the upper one, ``S = UᵀU``, lower triangle zero, when already computed; it is overwritten).

        Raises
        ------
        EstimationError
            ``S`` is not positive definite.
        """
        m, n = len(y), self.dim_x
        c, info = (factor, 0) if factor is not None else lapack.dpotrf(S, lower=False, clean=True)
        if info == 0:
            c, info = lapack.dpotri(c, lower=False, overwrite_c=True)
        if info != 0:
            raise EstimationError(f"the innovation covariance of {m} measurements is not positive definite")
        SI = np.add(c, c.T, out=self._flat["SI"][:m * m].reshape(m, m))
        SI.reshape(-1)[::m + 1] *= 0.5  # c is upper triangular: c + cᵀ doubles the diagonal
        K = np.dot(PHT, SI, out=self._flat["K"][:n * m].reshape(n, m))
        self.x += K @ y
        I_KH = np.subtract(self._I, np.dot(K, Hm, out=self._KH), out=self._KH)
        np.dot(I_KH, self.P, out=self._T)
        np.dot(self._T, I_KH.T, out=self.P)
        KR = np.multiply(K, r, out=self._flat["KR"][:n * m].reshape(n, m))
        self.P += np.dot(KR, K.T, out=self._KRK)
        self.y, self.S, self.SI, self.K = y, S, SI, K
        self.dim_z = m
        np.copyto(self.x_post, self.x)
        np.copyto(self.P_post, self.P)


@dataclass(frozen=True)
class _Layout:
    """The measured rows of one pattern (which joints, IMU, stance and swing feet), in stack order.

    The joint-velocity group takes the first ``n_joint`` rows, 3-row groups (``names``) follow, then the stale
    joints' zero-velocity prior (never gated); ``blocks`` is a zero (3g, 3g) work matrix whose diagonal 3×3
    blocks (``block_mask``) receive the 3-row groups' blocks of ``S``.
    """

    rows: np.ndarray  # (m,) indices into the full measurement stack
    r: np.ndarray  # (m,) noise variances
    n_joint: int
    names: tuple[str, ...]
    blocks: np.ndarray
    block_mask: np.ndarray


class ContactEKF:
    """Online contact forces of a floating-base robot from joint and IMU measurements.

    Parameters
    ----------
    dynamics : Dynamics
        The model (``RobotModel`` — the CAD prior —, a fitted model's view, an exported evaluator). When it has
        ``evaluate(q, v) -> (H, nle)`` that one call serves each tick's prior.
    robot : RobotModel
        Kinematics: contact frames, foot spheres (collision geometry), the IMU frame.
    imu_frame : str
        The frame whose axes are the IMU's (on the base body).
    settings : ContactEKFSettings, optional
    foot_radius : float, optional
        Spheres of this radius at the contact frames instead of the URDF's collision spheres.
    wrench_frame : str, optional
        A frame (an arm's end effector) that gets a 6-D wrench in the state, ``[f; m]`` on the robot, world
        axes, at the frame's origin: a random walk (``wrench_process`` N/√s, N·m/√s) seen through the joint
        torques and the base's motion (no direct measurement).

    Raises
    ------
    ConfigError
        A fixed-base robot, a dynamics model of another size, an IMU frame off the base body.
    """

    def __init__(self, dynamics, robot, *, imu_frame: str, settings: ContactEKFSettings | None = None,
                 foot_radius: float | None = None, wrench_frame: str | None = None):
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
        self.nj = nj = robot.n_actuated
        self.nw = 0 if wrench_frame is None else 6
        self.dim = nv + 3 * nf + self.nw
        self.wrench_frame = wrench_frame
        if wrench_frame is not None:
            self._wrench_fid = robot.frame_id(wrench_frame)
            self._wrench_J = np.zeros((6, nv))
        frame = robot.model.frames[robot.frame_id(imu_frame)]
        if frame.parentJoint != 1:
            raise ConfigError(f"IMU frame {imu_frame!r} is not on the base body of {robot.name}")
        self.R_bi = np.array(frame.placement.rotation)
        self.r_imu = np.array(frame.placement.translation)
        self._q_bi = _matrix_quat(self.R_bi)
        self.weight = robot.total_mass * abs(GRAVITY[2])
        evaluate = getattr(dynamics, "evaluate", None)
        self._evaluate = evaluate if callable(evaluate) else (
            lambda q, v: (dynamics.mass_matrix(q), dynamics.nonlinear_effects(q, v)))
        # RobotModel.friction is zero by definition (the CAD model knows none): not asked for twice a tick
        self._frictionless = getattr(type(dynamics), "friction", None) is RobotModel.friction
        self.joint_names = robot.joint_names
        self._foot_joints = self.contacts.support[:, nv - nj:]  # (n_feet, nj): the joints of each foot's chain
        self._measurement_buffers()
        q_diag = np.r_[np.full(nv, s.velocity_process ** 2 * s.dt), np.full(3 * nf, s.force_process ** 2 * s.dt),
                       np.full(self.nw, s.wrench_process ** 2 * s.dt)]
        self.filter = ContactKalmanFilter(self.dim, nv, s.dt, q_diag, len(self._z))
        self._gate = None if s.gate_probability is None else chi2.ppf(s.gate_probability, np.arange(nj + 4))
        self.q = robot.neutral()
        self.R_wb = np.eye(3)  # base to world, set by each valid tick's IMU quaternion
        self._joints_in = np.zeros((3, nj))  # this tick's q, v, tau (rad, rad/s, N·m)
        self._joints_last = np.zeros((3, nj))
        self._joints_last[0] = self.q[7:]
        self._imu_in = np.zeros(10)  # gyro, acc, quaternion wxyz
        self._all_valid = np.ones(nj, dtype=bool)
        self._started = False
        self.contact = np.ones(nf, dtype=bool)
        self.airborne = np.zeros(nf, dtype=bool)
        self.ticks = 0
        self.rejections = 0
        self.gate_resets = 0
        self._rejected_run: dict[str, int] = {}  # group -> consecutive rejected ticks

    # ------------------------------------------------------------------------------------------ inputs
    def _joint_inputs(self, t, q_joints, v_joints, tau_joints, joint_valid) -> np.ndarray:
        """Copy the joint channels into ``_joints_in`` (3, nj); returns the (nj,) bool validity."""
        nj, buf = self.nj, self._joints_in
        for row, (name, value) in enumerate((("q_joints", q_joints), ("v_joints", v_joints),
                                             ("tau_joints", tau_joints))):
            value = np.asarray(value, dtype=float)
            if value.shape != (nj,):
                raise EstimationError(f"{name} must have shape ({nj},) (the robot's actuated joints), got "
                                      f"{value.shape}")
            buf[row] = value
        if joint_valid is None:
            valid = self._all_valid
        else:
            valid = np.asarray(joint_valid)
            if valid.shape != (nj,) or valid.dtype != bool:
                raise EstimationError(f"joint_valid must be a ({nj},) bool array, got {valid.dtype} "
                                      f"{valid.shape}")
            if valid.all():
                valid = self._all_valid
        flat = buf.reshape(-1)
        if not math.isfinite(flat @ flat):  # finite iff every entry is (for |values| < 1e150)
            finite = np.isfinite(buf)
            bad = ~finite & valid
            if bad.any():
                row, j = (int(i[0]) for i in np.nonzero(bad))
                channel = ("q_joints", "v_joints", "tau_joints")[row]
                raise EstimationError(f"{channel}[{j}] ({self.joint_names[j]}) is {buf[row, j]} at t={t:.4f} s, "
                                      "and joint_valid marks the joint valid")
            np.copyto(buf, self._joints_last, where=~finite)  # before a joint's first frame: the last value
        np.copyto(self._joints_last, buf)
        return valid

    def _imu_inputs(self, t, gyro, acc, quat_wxyz) -> None:
        """Copy the IMU channels into ``_imu_in`` and set the base orientation (``R_wb``, ``q[3:7]``)."""
        buf = self._imu_in
        for (sl, name, n), value in zip(_IMU_FIELDS, (gyro, acc, quat_wxyz)):
            value = np.asarray(value, dtype=float)
            if value.shape != (n,):
                raise EstimationError(f"{name} must have shape ({n},), got {value.shape}")
            buf[sl] = value
        if not math.isfinite(buf @ buf):  # finite iff every entry is (for |values| < 1e150)
            names = [name for sl, name, _ in _IMU_FIELDS if not np.isfinite(buf[sl]).all()]
            if names:
                raise EstimationError(f"IMU {', '.join(names)} not finite at t={t:.4f} s, and imu_valid marks the "
                                      "IMU valid")
        w, x, y, z = buf[6:].tolist()
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        if not 0.5 < norm < 2.0:
            raise EstimationError(f"IMU quaternion {buf[6:].tolist()} at t={t:.4f} s is not a rotation")
        w, x, y, z = w / norm, x / norm, y / norm, z / norm
        if self._q_bi is not None:  # q_wb = q_wi ⊗ q_biᶜ
            bw, bx, by, bz = self._q_bi
            w, x, y, z = (w * bw + x * bx + y * by + z * bz, -w * bx + x * bw - y * bz + z * by,
                          -w * by + x * bz + y * bw - z * bx, -w * bz - x * by + y * bx + z * bw)
        self.R_wb = _quat_matrix(w, x, y, z)
        self.q[3:7] = x, y, z, w

    # ------------------------------------------------------------------------------------------ model
    def _factor(self, H, t) -> np.ndarray:
        c, info = lapack.dpotrf(H, lower=False, clean=False)
        if info != 0:
            raise EstimationError(f"the dynamics model's mass matrix is not positive definite at t={t:.4f} s")
        return c

    @staticmethod
    def _solve(c, rhs, free):
        """``H⁻¹ rhs`` from the Cholesky factor ``c``; with ``free`` (nv,) bool, of ``H`` on the free rows only
        (the stale joints locked: zero rows)."""
        if free is None:
            return lapack.dpotrs(c, rhs, lower=False)[0]
        out = np.zeros(rhs.shape)
        out[free] = lapack.dpotrs(c, rhs[free], lower=False)[0]
        return out

    def _drift(self, c, effects, tau_joints, free) -> np.ndarray:
        """``H⁻¹b`` (nv,) with ``b = Sᵀτ − effects`` (``effects = nle(q, ν) + friction(ν)``)."""
        b = np.negative(effects, out=self._b)
        b[self.nv - self.nj:] += tau_joints
        return self._solve(c, b, free)

    # ------------------------------------------------------------------------------------------ step
    def step(self, t: float, q_joints, v_joints, tau_joints, gyro, acc, quat_wxyz, *,
             joint_valid=None, imu_valid: bool = True) -> EKFOutput:
        """One tick: predict with the previous tick's torques, update with this tick's measurements.

        Parameters
        ----------
        t : float, s
        q_joints, v_joints, tau_joints : (n_act,) rad, rad/s, N·m, robot order
        gyro, acc : (3,) rad/s, m/s², IMU frame; quat_wxyz : (4,) IMU to world ``[w, x, y, z]``
        joint_valid : (n_act,) bool, optional
            False: the joint's values are stale (its bus dropped out: the last received ones, NaN before the
            first); default all True.
        imu_valid : bool
            False: the IMU values are stale (ignored; the orientation stays the last valid one).

        Raises
        ------
        EstimationError
            A non-finite value in a valid channel, an input of the wrong shape, a quaternion that is no
            rotation, or the filter lost positive definiteness.
        """
        t = float(t)
        nv, nf, dyn = self.nv, self.n_feet, self.dynamics
        joint_valid = self._joint_inputs(t, q_joints, v_joints, tau_joints, joint_valid)
        imu_valid = bool(imu_valid)
        if imu_valid:
            self._imu_inputs(t, gyro, acc, quat_wxyz)
        qj, vj, tau = self._joints_in
        q = self.q
        q[7:] = qj
        f = self.filter
        if not self._started:
            self._start(vj, imu_valid)
        else:
            f.predict()
        x = f.x
        v = x[:nv]
        H, nle = self._evaluate(q, v)
        free = None if joint_valid is self._all_valid else np.r_[np.ones(nv - self.nj, dtype=bool), joint_valid]
        c = self._factor(H if free is None else H[np.ix_(free, free)], t)
        self.contacts.update(q)
        JT = self.contacts.jacobians.reshape(3 * nf, nv).T
        if self.nw:  # the end effector's 6-D wrench: its world-aligned frame Jacobian
            c_ = self.contacts
            pin.updateFramePlacement(c_.model, c_.data, self._wrench_fid)
            self._wrench_J[:] = pin.getFrameJacobian(c_.model, c_.data, self._wrench_fid,
                                                     pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            JT = np.hstack([JT, self._wrench_J.T])
        Hinv_JT = self._solve(c, JT, free)
        Hinv_b = self._drift(c, nle if self._frictionless else nle + dyn.friction(v), tau, free)
        stale = None if free is None else (self._foot_joints & ~joint_valid).any(axis=1)
        self._update_contacts(stale)
        rejected, nis, dof = self._update(Hinv_b, Hinv_JT, vj, joint_valid, imu_valid, stale)
        self._check_covariance(t)
        v = x[:nv]
        effects = dyn.nonlinear_effects(q, v)
        f.drift = self._drift(c, effects if self._frictionless else effects + dyn.friction(v), tau, free)
        f.coupling = Hinv_JT
        self.ticks += 1
        nfc = nv + 3 * nf
        forces = x[nv:nfc].reshape(nf, 3).copy()
        cov = f.P[nv:nfc, nv:nfc].reshape(nf, 3, nf, 3).diagonal(axis1=0, axis2=2).transpose(2, 0, 1).copy()
        wrench = wrench_cov = None
        if self.nw:
            wrench, wrench_cov = x[nfc:].copy(), f.P[nfc:, nfc:].copy()
        foot_valid = np.ones(nf, dtype=bool) if stale is None else ~stale
        return EKFOutput(t, forces, cov, self.contact.copy(), self._probability(forces), x[:nv].copy(), nis, dof,
                         rejected, imu_valid and (stale is None or bool(joint_valid.all())), foot_valid, wrench,
                         wrench_cov)

    def _start(self, v_joints, imu_valid):
        s, nv, nf = self.settings, self.nv, self.n_feet
        x = self.filter.x
        x[:] = 0.0
        if imu_valid:
            x[3:6] = self.R_bi @ self._imu_in[:3]
        x[nv - self.nj:nv] = v_joints
        x[nv + 2:nv + 3 * nf:3] = self.weight / nf
        P = self.filter.P
        P[:] = 0.0
        P.reshape(-1)[::self.dim + 1] = np.r_[np.full(nv, s.initial_velocity_std ** 2),
                                              np.full(3 * nf, s.initial_force_std ** 2),
                                              np.full(self.nw, s.initial_wrench_std ** 2)]
        self._started = True

    def _update_contacts(self, stale):
        s, nv = self.settings, self.nv
        fz = self.filter.x[nv + 2:nv + 3 * self.n_feet:3]
        share = self.weight / self.n_feet
        on = fz > s.contact_on * share
        off = fz < s.contact_off * share
        heights = self.contacts.points[:, 2]
        airborne = heights - heights.min() > s.air_height
        # on: in contact unless in the air; off or in the air: not in contact; in between: unchanged
        contact = (on & ~airborne) | (self.contact & ~(off | airborne))
        if stale is not None:  # a foot on a stale chain keeps its last state
            airborne = np.where(stale, self.airborne, airborne)
            contact = np.where(stale, self.contact, contact)
        self.airborne, self.contact = airborne, contact

    def _probability(self, forces) -> np.ndarray:
        """Contact probability per foot: a logistic in the normal force (½ midway between the hysteresis
        thresholds) times the foot-ground distance prior, a logistic in the foot's height above the lowest foot
        (½ at half ``air_height``, ~0 beyond it)."""
        share = self.weight / self.n_feet
        s = self.settings
        mid, width = 0.5 * (s.contact_on + s.contact_off) * share, 0.25 * (s.contact_on - s.contact_off) * share
        h_mid, h_width = 0.5 * s.air_height, 0.05 * s.air_height
        heights = self.contacts.points[:, 2].tolist()
        lowest = min(heights)
        exp = math.exp
        out = np.empty(self.n_feet)
        for k, (fz, h) in enumerate(zip(forces[:, 2].tolist(), heights)):  # 4 feet: scalars beat array calls
            a = min(max((h - lowest - h_mid) / h_width, -50.0), 50.0)
            b = min(max(-(fz - mid) / width, -50.0), 50.0)
            out[k] = 1.0 / ((1.0 + exp(a)) * (1.0 + exp(b)))
        return out

    # ------------------------------------------------------------------------------------------ measurements
    def _measurement_buffers(self):
        """The full measurement stack, built once: rows ``[joint velocities (nj), gyro (3), accelerometer (3),
        per foot: stance velocity (3), swing force (3), stale joints' zero velocity (nj)]``; constant Jacobian
        rows, measured values and noises filled here."""
        s, nv, nf, nj, dim = self.settings, self.nv, self.n_feet, self.nj, self.dim
        n = nj + 6 + 6 * nf + nj
        self._H = np.zeros((n, dim))
        self._z = np.zeros(n)
        self._hx = np.zeros(n)
        self._y = np.zeros(n)
        self._r = np.zeros(n)
        self._H[:nj, nv - nj:nv] = np.eye(nj)
        self._r[:nj] = s.joint_velocity_noise ** 2
        self._H[nj:nj + 3, 3:6] = self.R_bi.T
        self._r[nj:nj + 3] = s.gyro_noise ** 2
        self._r[nj + 3:nj + 6] = s.acc_noise ** 2
        feet = self._H[nj + 6:nj + 6 + 6 * nf].reshape(nf, 6, dim)
        for k in range(nf):
            feet[k, 3:, nv + 3 * k:nv + 3 * k + 3] = np.eye(3)
        self._r[nj + 6:n - nj].reshape(nf, 6)[:, :3] = s.stance_velocity_noise ** 2
        self._r[nj + 6:n - nj].reshape(nf, 6)[:, 3:] = s.swing_force_noise ** 2
        self._H[n - nj:, nv - nj:nv] = np.eye(nj)
        self._r[n - nj:] = s.stale_velocity_noise ** 2
        self._feet_H = feet  # views of the stack
        self._feet_hx = self._hx[nj + 6:n - nj].reshape(nf, 6)
        self._layouts: dict[tuple, _Layout] = {}
        Rt = self.R_bi.T
        self._acc_map = np.hstack([Rt, -Rt @ skew(self.r_imu)])  # R_biᵀ(a_lin + a_ang × r) = M a[:6]
        self._g = abs(GRAVITY[2])
        self._Rt = None if self._q_bi is None else Rt
        self._r_list = self.r_imu.tolist()
        self._b = np.zeros(nv)
        self._PHT = np.zeros(dim * n)
        self._S = np.zeros(n * n)
        self._Hm = np.zeros(n * dim)
        self._ym = np.zeros(n)

    def _layout(self, joint_valid, imu_valid, stance, swing) -> _Layout:
        """The rows measured with these joints, IMU and stance / swing feet (cached per pattern)."""
        key = (joint_valid.tobytes(), imu_valid, stance.tobytes(), swing.tobytes())
        layout = self._layouts.get(key)
        if layout is not None:
            return layout
        if len(self._layouts) > 512:
            self._layouts.clear()
        nj, nf = self.nj, self.n_feet
        active = np.zeros(len(self._z), dtype=bool)
        active[:nj] = joint_valid
        active[nj:nj + 6] = imu_valid
        feet = active[nj + 6:nj + 6 + 6 * nf].reshape(nf, 2, 3)
        feet[:, 0] = stance[:, None]
        feet[:, 1] = swing[:, None]
        active[nj + 6 + 6 * nf:] = ~joint_valid
        rows = np.flatnonzero(active)
        n_joint = int(np.count_nonzero(rows < nj))
        n_prior = int(np.count_nonzero(~joint_valid))
        names = []
        for row in rows[n_joint:len(rows) - n_prior:3].tolist():
            if row == nj:
                names.append("gyro")
            elif row == nj + 3:
                names.append("accelerometer")
            else:
                k, kind = divmod(row - nj - 6, 6)
                names.append(f"{'stance' if kind == 0 else 'swing'}_{self.contacts.feet[k].frame}")
        g = len(names)
        mask = np.kron(np.eye(g, dtype=bool), np.ones((3, 3), dtype=bool))
        layout = self._layouts[key] = _Layout(rows, self._r[rows], n_joint, tuple(names), np.zeros((3 * g, 3 * g)),
                                              mask)
        return layout

    def _fill(self, Hinv_b, Hinv_JT, v_joints, joint_valid, imu_valid):
        """This tick's rows of the full stack: ``z − h(x)`` into ``_y`` and the state-dependent Jacobian rows."""
        nv, nj = self.nv, self.nj
        x = self.filter.x
        v, w = x[:3], x[3:6]
        Hm, z, hx = self._H, self._z, self._hx
        z[:nj] = v_joints
        hx[:nj] = x[nv - nj:nv]
        if joint_valid is not self._all_valid:
            hx[len(hx) - nj:] = x[nv - nj:nv]  # the stale joints' zero-velocity prior
        if imu_valid:
            Rt = self._Rt  # None: the IMU axes are the base's
            z[nj:nj + 6] = self._imu_in[:6]
            hx[nj:nj + 3] = w if Rt is None else Rt @ w
            a6 = Hinv_b[:6] + Hinv_JT[:6] @ x[nv:]
            local, Ha6 = self._acc_terms(v.tolist(), w.tolist())
            hx[nj + 3:nj + 6] = self._acc_map @ a6 + (local if Rt is None else Rt @ local)
            Ha = Hm[nj + 3:nj + 6]
            Ha[:, nv:] = self._acc_map @ Hinv_JT[:6]
            Ha[:, :6] = Ha6 if Rt is None else Rt @ Ha6
        J = self.contacts.jacobians
        self._feet_H[:, :3, :nv] = J
        self._feet_hx[:, :3] = J @ x[:nv]
        self._feet_hx[:, 3:] = x[nv:nv + 3 * self.n_feet].reshape(-1, 3)
        np.subtract(z, hx, out=self._y)

    def _acc_terms(self, v, w):
        """The base-frame accelerometer terms that ``ν̇`` does not carry, ``ω×v + ω×(ω×r) − R_wbᵀg`` (3,), and
        their Jacobian (3, 6) in ``(v, ω)``: ``[[ω]×, −[v]× + (ω·r)I + ω rᵀ − 2 r ωᵀ]`` (lists of floats in)."""
        r0, r1, r2 = self._r_list
        v0, v1, v2 = v
        w0, w1, w2 = w
        c0, c1, c2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0  # ω × r
        g0, g1, g2 = (self._g * self.R_wb[2]).tolist()
        local = np.array([w1 * v2 - w2 * v1 + w1 * c2 - w2 * c1 + g0,
                          w2 * v0 - w0 * v2 + w2 * c0 - w0 * c2 + g1,
                          w0 * v1 - w1 * v0 + w0 * c1 - w1 * c0 + g2])
        wr = w0 * r0 + w1 * r1 + w2 * r2
        J = np.array([[0.0, -w2, w1, wr + w0 * r0 - 2.0 * r0 * w0, v2 + w0 * r1 - 2.0 * r0 * w1,
                       -v1 + w0 * r2 - 2.0 * r0 * w2],
                      [w2, 0.0, -w0, -v2 + w1 * r0 - 2.0 * r1 * w0, wr + w1 * r1 - 2.0 * r1 * w1,
                       v0 + w1 * r2 - 2.0 * r1 * w2],
                      [-w1, w0, 0.0, v1 + w2 * r0 - 2.0 * r2 * w0, -v0 + w2 * r1 - 2.0 * r2 * w1,
                       wr + w2 * r2 - 2.0 * r2 * w2]])
        return local, J

    def _update(self, Hinv_b, Hinv_JT, v_joints, joint_valid, imu_valid, stale):
        """Measure, gate each group on its block of the stacked ``S``, update; returns (rejected, nis, dof)."""
        f, dim = self.filter, self.dim
        self._fill(Hinv_b, Hinv_JT, v_joints, joint_valid, imu_valid)
        stance = self.contact
        swing = ~self.contact & self.airborne  # near the floor, out of contact: the force stays free
        if stale is not None:
            stance, swing = stance & ~stale, swing & ~stale
        layout = self._layout(joint_valid, imu_valid, stance, swing)
        m = len(layout.rows)
        if m == 0:
            return (), 0.0, 0
        Hm = np.take(self._H, layout.rows, axis=0, out=self._Hm[:m * dim].reshape(m, dim))
        y = np.take(self._y, layout.rows, out=self._ym[:m])
        r = layout.r
        PHT = np.dot(f.P, Hm.T, out=self._PHT[:dim * m].reshape(dim, m))
        S = np.dot(Hm, PHT, out=self._S[:m * m].reshape(m, m))
        S.reshape(-1)[::m + 1] += r
        factor, info = lapack.dpotrf(S, lower=False, clean=True)
        if info != 0:
            raise EstimationError(f"the innovation covariance of {m} measurements is not positive definite")
        rejected = ()
        if self._gate is not None:
            keep = self._gated(layout, y, S, factor)
            if keep is not None:
                rejected, keep = keep
                self.rejections += len(rejected)
                if not keep.any():
                    return rejected, 0.0, 0
                Hm, y, r, PHT, S = Hm[keep], y[keep], r[keep], PHT[:, keep], S[np.ix_(keep, keep)]
                factor = None
        f.joseph_update(Hm, y, r, PHT, S, factor)
        nis = float(y @ (f.SI @ y))
        return rejected, nis, len(y)

    def _gated(self, layout: _Layout, y, S, factor):
        """None when every group passes the χ² gate, else (rejected group names, (m,) bool rows to keep).

        The joint group comes first: its NIS is ``|U₁₁⁻ᵀ y₁|²`` with ``U₁₁`` the leading block of the Cholesky
        factor ``U`` of the whole ``S`` (the first entries of ``U⁻ᵀ y``). The 3-row groups solve one
        block-diagonal system made of their blocks of ``S``.
        """
        n0, m, gate = layout.n_joint, len(y), self._gate
        n3 = n0 + 3 * len(layout.names)
        if n3 == n0:
            return None
        blocks = layout.blocks
        np.copyto(blocks, S[n0:n3, n0:n3], where=layout.block_mask)
        y3 = y[n0:n3]
        _, sol, info = lapack.dposv(blocks, y3)
        if info != 0:
            raise EstimationError("a measurement group's innovation covariance is not positive definite")
        nis = (y3 * sol).reshape(-1, 3).sum(axis=1)
        bad = ~(nis <= gate[3])
        runs = self._rejected_run
        if not bad.any():
            if runs:
                runs.clear()
            return None
        for k, name in enumerate(layout.names):
            if not bad[k]:
                runs.pop(name, None)
                continue
            runs[name] = runs.get(name, 0) + 1
            if runs[name] > self.settings.gate_reset:  # refused too long: take it, the state has gone wrong
                bad[k] = False
                runs[name] = 0
                self.gate_resets += 1
        if not bad.any():
            return None
        keep = np.ones(m, dtype=bool)
        keep[n0:n3] = np.repeat(~bad, 3)
        return tuple(name for name, b in zip(layout.names, bad) if b), keep

    def _check_covariance(self, t):
        f = self.filter
        P = f.P
        np.add(P, P.T, out=f._T)
        np.multiply(f._T, 0.5, out=P)
        if lapack.dpotrf(P, lower=False, clean=False)[1] != 0:
            raise EstimationError(f"the EKF covariance lost positive definiteness at t={t:.4f} s")
        if not np.isfinite(f.x).all():
            raise EstimationError(f"the EKF state became non-finite at t={t:.4f} s")


def _matrix_quat(R: np.ndarray):
    """``(w, x, y, z)`` of rotation ``R`` (3, 3), None for the identity."""
    if np.allclose(R, np.eye(3), rtol=0.0, atol=1e-15):
        return None
    quat = pin.Quaternion(np.asarray(R, float))
    return float(quat.w), float(quat.x), float(quat.y), float(quat.z)
