"""The contact EKF against MuJoCo (a different engine): with the true robot's model and noiseless streams its
forces follow MuJoCo's foot forces; the foot spheres and point Jacobians against independent computations."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.errors import ConfigError, RobotModelError
from hybrid_felan.estimators.contact_model import PointContacts, foot_spheres
from filterpy.kalman import ExtendedKalmanFilter

from hybrid_felan.estimators.ekf import ContactEKF, ContactEKFSettings, EstimationError
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.contact import ContactSimConfig, simulate_contact
from hybrid_felan.sim.mujoco_model import foot_geometries


@pytest.fixture(scope="module")
def standing(b1):
    """1 s of the CAD b1 (its own true robot) standing and excited in MuJoCo, no pushes."""
    return simulate_contact(b1, ContactSimConfig(duration=1.0, push_rate=0.0, seed=3))


def test_foot_spheres_from_the_collision_model_match_the_simulators_urdf_reading(b1):
    spheres = foot_spheres(b1)
    reference = foot_geometries(b1)
    assert [s.frame for s in spheres] == list(b1.contact_frames)
    for s, g in zip(spheres, reference):
        assert s.joint == g.joint_id and s.radius == pytest.approx(g.radius)
        np.testing.assert_allclose(s.center, g.center, atol=1e-12)
    with pytest.raises(RobotModelError, match="'FL_foot' has no collision sphere"):
        foot_spheres(RobotModel.from_name("go2"))
    assert foot_spheres(RobotModel.from_name("go2"), radius=0.02)[0].radius == 0.02


def test_point_jacobian_is_the_velocity_of_the_material_point_at_the_contact(b1, rng):
    contacts = PointContacts(b1, foot_spheres(b1))
    q = b1.random_configurations(1, rng)[0]
    v = rng.standard_normal(b1.nv)
    contacts.update(q)
    data = b1.model.createData()
    pin.forwardKinematics(b1.model, data, q)
    for k, foot in enumerate(contacts.feet):
        local = data.oMi[foot.joint].actInv(contacts.points[k])  # the material point, joint frame

        def position(qq):
            d = b1.model.createData()
            pin.forwardKinematics(b1.model, d, qq)
            return d.oMi[foot.joint].act(local)

        eps = 1e-6
        fd = (position(pin.integrate(b1.model, q, eps * v)) - position(pin.integrate(b1.model, q, -eps * v))) / (2 * eps)
        np.testing.assert_allclose(contacts.jacobians[k] @ v, fd, atol=1e-7)
        assert contacts.points[k, 2] == pytest.approx(contacts.centers[k, 2] - foot.radius)


def test_settings_are_checked():
    with pytest.raises(ConfigError, match="contact_off < contact_on"):
        ContactEKFSettings(contact_on=0.1, contact_off=0.2)
    with pytest.raises(ConfigError, match="acc_noise must be a number > 0"):
        ContactEKFSettings(acc_noise=0.0)
    with pytest.raises(ConfigError, match=r"unknown keys \['gyro_nosie'\]"):
        ContactEKFSettings.from_dict({"gyro_nosie": 1.0})


def test_a_fixed_base_robot_and_an_off_base_imu_are_refused(b1):
    panda = RobotModel.from_name("panda")
    with pytest.raises(ConfigError, match="fixed base"):
        ContactEKF(panda, panda, imu_frame="panda_link0")
    with pytest.raises(ConfigError, match="not on the base body"):
        ContactEKF(b1, b1, imu_frame="FL_foot")


def run(ekf, data, stale_joints=(), stale=(np.inf, np.inf)):
    """Every tick of ``data`` through ``ekf``; ``stale_joints`` frozen at their last values (joint_valid False)
    for ``stale[0] <= t < stale[1]``, as a CAN bus drop-out leaves them."""
    out = []
    held = None
    stale_joints = np.asarray(stale_joints, dtype=int)
    for i in range(len(data)):
        q = data.q[i]
        qj, vj, tj = q[7:].copy(), data.v[i, 6:].copy(), data.tau[i, 6:].copy()
        valid = np.ones(len(qj), dtype=bool)
        if stale[0] <= data.t[i] < stale[1]:
            if held is None:
                held = qj[stale_joints], vj[stale_joints], tj[stale_joints]
            qj[stale_joints], vj[stale_joints], tj[stale_joints] = held
            valid[stale_joints] = False
        out.append(ekf.step(data.t[i], qj, vj, tj, data.extras["imu_gyro"][i], data.extras["imu_acc"][i],
                            np.r_[q[6], q[3:6]], joint_valid=valid))
    return out


def steady(contact_state: np.ndarray, half: int = 2) -> np.ndarray:
    """(N, n_feet) ticks whose foot keeps its contact state over ±``half`` ticks. MuJoCo's soft contacts chatter
    (a stance foot's force drops to zero for single ticks); no filter sees a 1-ms impulse, so scores skip them."""
    n = len(contact_state)
    out = np.zeros_like(contact_state, dtype=bool)
    for i in range(half, n - half):
        out[i] = np.all(contact_state[i - half:i + half + 1] == contact_state[i], axis=0)
    return out


def force_rmse(est, data, frames, start=20) -> float:
    truth = np.stack([data.contact_forces[f] for f in frames], 1)
    mask = steady(data.extras["contact_state"])
    mask[:start] = False
    return float(np.sqrt(np.mean((est - truth)[mask] ** 2)))


def test_with_the_true_model_and_noiseless_streams_the_forces_are_mujocos(b1, standing):
    """MuJoCo's feet slip (soft contacts): the stance-velocity noise covers a few cm/s. After 20 ticks, on ticks
    without contact chatter (at least 85 % of them), the RMSE over every foot and axis is below 0.5 % of the
    weight, 2.7 N (measured: 1.35 N, 0.25 %, on this seed with the default settings); every tick's covariance
    is positive definite (the filter raises otherwise)."""
    dt = float(np.median(np.diff(standing.t)))
    ekf = ContactEKF(b1, b1, imu_frame="base", settings=ContactEKFSettings(dt=dt))
    out = run(ekf, standing)
    est = np.stack([o.forces for o in out])
    weight = b1.total_mass * 9.81
    assert steady(standing.extras["contact_state"])[20:-2].mean() > 0.85
    rmse = force_rmse(est, standing, b1.contact_frames)
    assert rmse < 0.005 * weight, rmse
    state = np.stack([o.contact for o in out])
    ok = steady(standing.extras["contact_state"])
    assert np.mean((state == standing.extras["contact_state"])[ok]) > 0.97
    cov = np.stack([o.force_cov for o in out])
    assert np.all(np.linalg.eigvalsh(cov[20:]) > 0) and np.allclose(cov, np.swapaxes(cov, -1, -2))


def test_a_wrong_model_gives_a_worse_force_estimate(b1, standing):
    """The dynamics matter: the forces come mostly from the joint torques through the legs' dynamics, so a CAD
    model whose calves are 30 % too heavy misplaces them (measured: 2.04 N against 1.35 N)."""
    params = b1.inertial_parameters()
    for i, name in enumerate(b1.body_names):
        if "calf" in name:
            params[i] *= 1.3
    heavy = b1.with_inertial_parameters(params)
    dt = float(np.median(np.diff(standing.t)))
    settings = ContactEKFSettings(dt=dt)
    right = np.stack([o.forces for o in run(ContactEKF(b1, b1, imu_frame="base", settings=settings), standing)])
    wrong = np.stack([o.forces for o in run(ContactEKF(heavy, b1, imu_frame="base", settings=settings), standing)])
    assert force_rmse(wrong, standing, b1.contact_frames) > 1.4 * force_rmse(right, standing, b1.contact_frames)


@pytest.fixture(scope="module")
def undisturbed(b1, standing):
    dt = float(np.median(np.diff(standing.t)))
    settings = ContactEKFSettings(dt=dt, stance_velocity_noise=0.03)
    return settings, run(ContactEKF(b1, b1, imu_frame="base", settings=settings), standing)


def per_foot_rmse(est, data, frames, window) -> np.ndarray:
    truth = np.stack([data.contact_forces[f] for f in frames], 1)
    mask = steady(data.extras["contact_state"]) & ((data.t >= window[0]) & (data.t < window[1]))[:, None]
    return np.array([np.sqrt(np.mean((est[mask[:, k], k] - truth[mask[:, k], k]) ** 2)) for k in range(len(frames))])


def test_a_leg_bus_drop_out_degrades_that_foot_and_the_filter_recovers(b1, standing, undisturbed):
    """The FL leg's three joints frozen (last q, v, τ; joint_valid False) for 200 ms: no exception, every tick's
    force covariance symmetric positive definite, the FL force flagged (``foot_valid``) on exactly those ticks,
    and 100 ms after the bus returns each foot's force RMSE (to the end of the run) is within 5 % of the
    undisturbed run's (measured: equal to 0.01 N); during the drop-out the FL force is seen only through the
    base's motion, so it degrades (measured 31 N on FL, 1.0-2.2 N on the others), bounded by 10 % of the
    weight."""
    settings, base = undisturbed
    ekf = ContactEKF(b1, b1, imu_frame="base", settings=settings)
    leg = np.flatnonzero(ekf.contacts.support[0, 6:])
    assert [b1.joint_names[j] for j in leg] == ["FL_hip_joint", "FL_thigh_joint", "FL_calf_joint"]
    out = run(ekf, standing, leg, stale=(0.4, 0.6))
    dropped = (standing.t >= 0.4) & (standing.t < 0.6)
    np.testing.assert_array_equal([not o.foot_valid[0] for o in out], dropped)
    np.testing.assert_array_equal([not o.valid for o in out], dropped)
    assert all(o.foot_valid[1:].all() for o in out)
    cov = np.stack([o.force_cov for o in out])
    assert np.all(np.linalg.eigvalsh(cov) > 0) and np.allclose(cov, np.swapaxes(cov, -1, -2))
    est = np.stack([o.forces for o in out])
    after = per_foot_rmse(est, standing, b1.contact_frames, (0.7, 1.0))
    reference = per_foot_rmse(np.stack([o.forces for o in base]), standing, b1.contact_frames, (0.7, 1.0))
    assert np.all(after <= 1.05 * reference), (after, reference)
    during = per_foot_rmse(est, standing, b1.contact_frames, (0.4, 0.6))
    assert during[0] < 0.1 * b1.total_mass * 9.81 and np.all(during[1:] < 0.01 * b1.total_mass * 9.81), during


def test_stale_imu_and_not_yet_received_joints(b1, standing, undisturbed):
    """An IMU stale for 100 ms (its readings garbage) changes nothing after 200 ms more (measured: < 0.01 N); NaN
    is accepted in channels marked invalid (a joint before its first frame) and refused in valid ones."""
    settings, base = undisturbed
    ekf = ContactEKF(b1, b1, imu_frame="base", settings=settings)
    valid = np.zeros(b1.n_actuated, dtype=bool)
    nan = np.full(b1.n_actuated, np.nan)
    first = ekf.step(0.0, nan, nan, nan, np.zeros(3), np.r_[0, 0, 9.81], [1.0, 0, 0, 0], joint_valid=valid)
    assert not first.valid and not first.foot_valid.any() and np.all(np.isfinite(first.forces))
    ekf = ContactEKF(b1, b1, imu_frame="base", settings=settings)
    out = []
    for i in range(len(standing)):
        q = standing.q[i]
        bad = 0.3 <= standing.t[i] < 0.4
        imu = (np.full(3, np.nan), np.full(3, 1e3), np.full(4, np.nan)) if bad else (
            standing.extras["imu_gyro"][i], standing.extras["imu_acc"][i], np.r_[q[6], q[3:6]])
        out.append(ekf.step(standing.t[i], q[7:], standing.v[i, 6:], standing.tau[i, 6:], *imu, imu_valid=not bad))
    late = standing.t >= 0.6
    gap = np.abs(np.stack([o.forces for o in out]) - np.stack([o.forces for o in base]))[late]
    assert gap.max() < 0.5, gap.max()
    assert [o.valid for o in out] == list(~((standing.t >= 0.3) & (standing.t < 0.4)))
    q = standing.q[0]
    args = [q[7:].copy(), standing.v[0, 6:].copy(), standing.tau[0, 6:], np.zeros(3), np.r_[0, 0, 9.81],
            [1.0, 0, 0, 0]]
    args[1][3] = np.nan
    with pytest.raises(EstimationError, match=r"v_joints\[3\] \(FR_hip_joint\) is nan .* marks the joint valid"):
        ContactEKF(b1, b1, imu_frame="base").step(0.0, *args)
    args[1][3] = 0.0
    args[3] = [0.0, np.nan, 0.0]
    with pytest.raises(EstimationError, match="IMU gyro not finite"):
        ContactEKF(b1, b1, imu_frame="base").step(0.0, *args)
    with pytest.raises(EstimationError, match=r"q_joints must have shape \(12,\)"):
        ContactEKF(b1, b1, imu_frame="base").step(0.0, args[0][:5], *args[1:])
    with pytest.raises(EstimationError, match="joint_valid must be a"):
        ContactEKF(b1, b1, imu_frame="base").step(0.0, *args[:3], np.zeros(3), *args[4:], joint_valid=[1] * 12)


def test_a_long_run_keeps_the_covariance_positive_definite_and_the_nis_bounded(b1):
    """10 s simulated standing (no pushes: with pushes at 0.5/s on this seed the filter diverges after 8.7 s, the
    previous implementation identically — an open problem): every tick's covariance is symmetric positive
    definite (the filter checks P by Cholesky each tick and raises otherwise; the force blocks are checked here)
    and the NIS per degree of freedom does not grow: its 99th percentile over the last 5 s is below 1.5 times
    the first 5 s's (measured: 21.5 against 17.9) and its maximum below 50 (measured 29.8; the streams are
    noiseless, MuJoCo's soft contacts are the innovation)."""
    data = simulate_contact(b1, ContactSimConfig(duration=10.0, push_rate=0.0, seed=5))
    dt = float(np.median(np.diff(data.t)))
    ekf = ContactEKF(b1, b1, imu_frame="base", settings=ContactEKFSettings(dt=dt, stance_velocity_noise=0.03))
    out = run(ekf, data)
    P = ekf.filter.P
    assert np.array_equal(P, P.T) and np.linalg.eigvalsh(P).min() > 0
    cov = np.stack([o.force_cov for o in out])
    assert np.all(np.linalg.eigvalsh(cov) > 0) and np.array_equal(cov, np.swapaxes(cov, -1, -2))
    ratio = np.array([o.nis / max(o.dof, 1) for o in out])
    half = len(out) // 2
    early, late = np.percentile(ratio[50:half], 99), np.percentile(ratio[half:], 99)
    assert late < 1.5 * early, (early, late)
    assert ratio[50:].max() < 50


def test_the_update_and_predict_are_filterpys(rng):
    """The filter's in-place predict and Joseph update against filterpy's own (explicit ``F``, ``update`` with
    ``R = diag(r)``) on a random problem: equal to 1e-12 relative."""
    from hybrid_felan.estimators.ekf import ContactKalmanFilter

    nv, nfc, m = 8, 6, 9
    dim = nv + nfc
    A = rng.standard_normal((dim, dim))
    P0 = A @ A.T + np.eye(dim)
    q_diag = rng.random(dim)
    f = ContactKalmanFilter(dim, nv, 0.01, q_diag, m)
    f.P[:] = P0
    f.x[:] = rng.standard_normal(dim)
    f.drift, f.coupling = rng.standard_normal(nv), rng.standard_normal((nv, nfc))
    ref = ExtendedKalmanFilter(dim, m)
    ref.x, ref.P, ref.Q = f.x.copy(), P0.copy(), np.diag(q_diag)
    ref.F = np.eye(dim)
    ref.F[:nv, nv:] = 0.01 * f.coupling
    x_next = f.x.copy()
    x_next[:nv] += 0.01 * (f.drift + f.coupling @ f.x[nv:])
    f.predict()
    ref.predict()
    np.testing.assert_allclose(f.P, ref.P, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(f.x, x_next, rtol=1e-14)
    ref.x = f.x.copy()
    Hm = rng.standard_normal((m, dim))
    r = rng.random(m) + 0.1
    z = rng.standard_normal(m)
    y = z - Hm @ f.x
    PHT = f.P @ Hm.T
    S = Hm @ PHT + np.diag(r)
    f.joseph_update(Hm, y, r, PHT, S)
    ref.update(z, lambda _x: Hm, lambda x: Hm @ x, R=np.diag(r))
    for name in ("x", "P", "y", "S", "SI", "K"):
        np.testing.assert_allclose(getattr(f, name), getattr(ref, name), rtol=1e-10, atol=1e-12, err_msg=name)
    with pytest.raises(EstimationError, match="not positive definite"):
        f.joseph_update(Hm, y, r, PHT, -S)


def test_the_fused_dynamics_call_is_the_two_separate_ones(b1, rng):
    """``RobotModel.evaluate`` (one call per tick in the EKF) gives ``mass_matrix`` and ``nonlinear_effects``
    exactly, for one sample and a batch."""
    q = b1.random_configurations(3, rng)
    v = rng.standard_normal((3, b1.nv))
    H, nle = b1.evaluate(q[0], v[0])
    assert np.array_equal(H, b1.mass_matrix(q[0])) and np.array_equal(nle, b1.nonlinear_effects(q[0], v[0]))
    H, nle = b1.evaluate(q, v)
    assert H.shape == (3, b1.nv, b1.nv) and np.array_equal(nle, b1.nonlinear_effects(q, v))


def test_an_end_effector_wrench_state_recovers_a_held_load():
    """b1_z1 standing, its gripper loaded with (0, 0, −20) N (a 2-kg object) from 0.5 s in MuJoCo, the arm moving:
    with a wrench state at the end effector the EKF reads the load through the arm's torques (measured: −20.00 N,
    std 0.01 N, after 1 s) and the feet stay within 0.2 N RMS (measured 0.05 N; 0.44 N without the wrench
    state, which has nowhere to put the arm's load)."""
    from hybrid_felan.estimators.online import steady_mask

    robot = RobotModel.from_name("b1_z1")
    data = simulate_contact(robot, ContactSimConfig(duration=1.5, push_rate=0.0, leg_amplitude=0.0,
                                                    arm_amplitude=0.2, hand_load=(0.0, 0.0, -20.0), seed=2))
    np.testing.assert_allclose(data.extras["hand_force"][-1], [0.0, 0.0, -20.0])
    truth = np.stack([data.contact_forces[f] for f in robot.contact_frames], 1)
    mask = steady_mask(data.extras["contact_state"])
    mask[:50] = False
    late = data.t > 1.0
    rmse = {}
    for frame in (None, robot.end_effector):
        ekf = ContactEKF(robot, robot, imu_frame="base", wrench_frame=frame)
        out = run(ekf, data)
        rmse[frame] = np.sqrt(np.mean((np.stack([o.forces for o in out]) - truth)[mask] ** 2))
        if frame is not None:
            wrench = np.stack([o.wrench for o in out])[late]
            np.testing.assert_allclose(wrench.mean(axis=0), [0, 0, -20, 0, 0, 0], atol=0.5)
            assert np.all(np.linalg.eigvalsh(out[-1].wrench_cov) > 0)
        else:
            assert out[-1].wrench is None
    assert rmse[robot.end_effector] < 0.2 and rmse[None] > 2 * rmse[robot.end_effector], rmse
    with pytest.raises(RobotModelError, match="no_such_frame"):
        ContactEKF(robot, robot, imu_frame="base", wrench_frame="no_such_frame")
