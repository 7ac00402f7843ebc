"""The EKF's baselines: the quasi-static inversion against MuJoCo's forces on a robot at rest and against the EKF
on a moving one; the momentum observer's step response in a model-only simulation (Pinocchio integrated here,
a known external force) and its forces against MuJoCo; settings and inputs refused by name; stale inputs."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.errors import ConfigError
from hybrid_felan.estimators.baselines import (BaselineOutput, MomentumObserver, MomentumObserverSettings,
                                               QuasiStaticInversion)
from hybrid_felan.estimators.contact_model import PointContacts, foot_spheres
from hybrid_felan.estimators.ekf import ContactEKF, ContactEKFSettings, EstimationError
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.contact import ContactSimConfig, simulate_contact, stance_configuration

from test_ekf import force_rmse, steady


@pytest.fixture(scope="module")
def moving(b1):
    """1 s of the CAD b1 (its own true robot) standing, legs excited, no pushes (the EKF test's data)."""
    return simulate_contact(b1, ContactSimConfig(duration=1.0, push_rate=0.0, seed=3))


@pytest.fixture(scope="module")
def still(b1):
    """0.2 s of b1 standing still after a 1 s settle: no excitation, no pushes."""
    return simulate_contact(b1, ContactSimConfig(duration=0.2, settle=1.0, leg_amplitude=0.0, push_rate=0.0, seed=3))


def drive(estimator, data, *, contact=False, joint_valid=None):
    """The estimator's outputs over a data set, fed as the EKF test feeds the EKF (IMU on the base)."""
    out = []
    for i in range(len(data)):
        q = data.q[i]
        kwargs = {"contact": data.extras["contact_state"][i]} if contact else {}
        if joint_valid is not None:
            kwargs["joint_valid"] = joint_valid(i)
        out.append(estimator.step(data.t[i], q[7:], data.v[i, 6:], data.tau[i, 6:], data.extras["imu_gyro"][i],
                                  data.extras["imu_acc"][i], np.r_[q[6], q[3:6]], **kwargs))
    return out


def forces_of(out) -> np.ndarray:
    return np.stack([o.forces for o in out])


# ---------------------------------------------------------------------------------------- quasi-static
def test_quasi_static_inversion_equals_mujoco_on_a_robot_at_rest(b1, still):
    """At rest ``Sᵀτ + Σ J_cᵀ f_c = g`` holds; MuJoCo's soft contacts leave a slow creep (|ν| < 2.4 mm/s,
    |ν̇| < 0.013 after the settle). Every tick's force is within 0.1 % of the weight (0.55 N) of MuJoCo's on
    every foot and axis (measured: max 0.13 N, 0.023 %; 0.38 N after a 0.5 s settle, still swaying); a foot
    declared in the air gets 0 and the contact set is the one given."""
    assert still.extras["contact_state"].all()
    assert np.abs(still.v).max() < 0.01 and np.abs(still.a).max() < 0.05  # at rest
    out = drive(QuasiStaticInversion(b1, b1, imu_frame="base"), still, contact=True)
    truth = np.stack([still.contact_forces[f] for f in b1.contact_frames], 1)
    weight = b1.total_mass * 9.81
    assert np.abs(forces_of(out) - truth).max() < 0.001 * weight
    qs = QuasiStaticInversion(b1, b1, imu_frame="base")
    q = still.q[0]
    one = qs.step(0.0, q[7:], still.v[0, 6:], still.tau[0, 6:], still.extras["imu_gyro"][0],
                  still.extras["imu_acc"][0], np.r_[q[6], q[3:6]], contact=np.array([True, True, False, True]))
    assert np.all(one.forces[2] == 0.0) and one.contact.tolist() == [True, True, False, True]
    assert isinstance(one, BaselineOutput)


def test_quasi_static_inversion_is_the_floor_on_a_moving_robot(b1, moving):
    """On the excited motion the neglected ``H ν̇ + C ν`` makes the inversion several times worse than the EKF
    (measured on this seed: QS 20.1 N, EKF 3.6 N)."""
    qs = force_rmse(forces_of(drive(QuasiStaticInversion(b1, b1, imu_frame="base"), moving, contact=True)),
                    moving, b1.contact_frames)
    ekf = ContactEKF(b1, b1, imu_frame="base", settings=ContactEKFSettings(dt=0.001, stance_velocity_noise=0.03))
    filtered = force_rmse(forces_of(drive(ekf, moving)), moving, b1.contact_frames)
    assert qs > 2.0 * filtered, (qs, filtered)


def test_the_quasi_static_inversion_needs_the_contact_set(b1, still):
    qs = QuasiStaticInversion(b1, b1, imu_frame="base")
    q = still.q[0]
    args = (0.0, q[7:], still.v[0, 6:], still.tau[0, 6:], np.zeros(3), np.zeros(3), np.r_[q[6], q[3:6]])
    with pytest.raises(EstimationError, match=r"needs the true contact set: pass contact="):
        qs.step(*args)
    with pytest.raises(EstimationError, match=r"contact must be \(4,\) bool"):
        qs.step(*args, contact=np.ones(3, dtype=bool))


# ---------------------------------------------------------------------------------------- momentum observer
def _free_fall(robot, *, dt, n_ticks, step_tick, force, substeps=10):
    """Pinocchio's dynamics integrated here: b1 in free fall (no floor), joints under PD around the stance plus
    a sinusoid, and from tick ``step_tick`` a constant world force ``force`` (N) at the FL foot sphere's lowest
    point. Semi-implicit Euler with ``substeps`` per tick. Returns the per-tick streams and the external
    generalised force ``J_FLᵀ f`` (nv,) at each tick (0 before the step)."""
    model, data = robot.model, robot.model.createData()
    contacts = PointContacts(robot, foot_spheres(robot)[:1])
    q = stance_configuration(robot)
    q_ref = q[7:].copy()
    v = np.zeros(robot.nv)
    h = dt / substeps
    rows = {k: [] for k in ("q", "v", "tau", "gyro", "acc", "quat", "external")}

    def torques(t, q, v):
        target = q_ref + 0.1 * np.sin(2 * np.pi * 1.5 * t + np.arange(robot.n_actuated))
        return 300.0 * (target - q[7:]) - 5.0 * v[6:]

    for k in range(n_ticks):
        t = k * dt
        for j in range(substeps):
            s = t + j * h
            tau = torques(s, q, v)
            contacts.update(q)
            external = contacts.jacobians[0].T @ force if k >= step_tick else np.zeros(robot.nv)
            a = pin.aba(model, data, q, v, np.r_[np.zeros(6), tau] + external)
            if j == 0:  # the tick's sample
                R = pin.Quaternion(q[3:7]).toRotationMatrix()
                rows["q"].append(q.copy()), rows["v"].append(v.copy()), rows["tau"].append(tau)
                rows["gyro"].append(v[3:6].copy())
                rows["acc"].append(a[:3] + np.cross(v[3:6], v[:3]) - R.T @ model.gravity.linear)
                rows["quat"].append(np.r_[q[6], q[3:6]]), rows["external"].append(external)
            v = v + h * a
            q = pin.integrate(model, q, h * v)
    return {k: np.array(x) for k, x in rows.items()}


def test_the_momentum_residual_follows_a_constant_external_force_as_one_minus_exp(b1):
    """A constant 60 N world force at the FL foot from t1 = 0.04 s on a b1 falling freely with moving joints
    (Pinocchio integrated here, 10 substeps per tick): the observer's residual equals
    ``(1 − e^{−K(t − t1)}) J_FLᵀ f`` within 2 % of ``|J_FLᵀ f|`` at every tick (measured: 0.99 %, mostly
    ``J_FL`` changing with the motion under the lag), is below 1 % before the step (measured 0.59 %: the
    simulation's and the observer's discretisations, the accelerometer's integral), and
    the least-squares force of FL follows ``(1 − e^{−K(t − t1)}) f`` within 2 % of ``|f|`` (measured 0.89 %),
    the other feet carry less than 2 % (measured 0.64 %). No foot is
    ever believed in contact (``contact_on`` above the load), so the base velocity is the accelerometer's."""
    dt, K, step = 0.001, 150.0, 40
    force = np.array([20.0, -10.0, 55.0])
    streams = _free_fall(b1, dt=dt, n_ticks=120, step_tick=step, force=force)
    settings = MomentumObserverSettings(dt=dt, gain=K, warm_start=False, contact_on=50.0, contact_off=1.0)
    mo = MomentumObserver(b1, b1, imu_frame="base", settings=settings)
    residual, fitted = [], []
    for k in range(len(streams["q"])):
        q = streams["q"][k]
        mo.step(k * dt, q[7:], streams["v"][k, 6:], streams["tau"][k], streams["gyro"][k], streams["acc"][k],
                streams["quat"][k])
        residual.append(mo.residual.copy())
        fitted.append(mo.all_forces.copy())
        assert not mo.contact.any()
    residual, fitted = np.array(residual), np.array(fitted)
    t = np.arange(len(residual)) * dt
    rise = np.clip(1.0 - np.exp(-K * (t - step * dt)), 0.0, None)
    scale = np.linalg.norm(streams["external"][step:], axis=1).max()
    error = np.linalg.norm(residual - rise[:, None] * streams["external"], axis=1) / scale
    assert error[:step].max() < 0.01, error[:step].max()
    assert error.max() < 0.02, error.max()
    np.testing.assert_allclose(fitted[:, 0], rise[:, None] * force, atol=0.02 * np.linalg.norm(force))
    assert np.abs(fitted[:, 1:]).max() < 0.02 * np.linalg.norm(force)


def test_with_the_true_model_and_noiseless_streams_the_observers_forces_are_mujocos(b1, moving):
    """Default settings (K = 200 /s, velocity time constant 0.5 s, tuned on seeds 5 and 7): after 20 ticks, on
    steady ticks, the force RMSE over every foot and axis is below 0.8 % of the weight (4.4 N; measured on this
    seed: 3.48 N, 0.64 %; the EKF: 3.59 N) and the contact state is right on 97 % of them (measured: all)."""
    out = drive(MomentumObserver(b1, b1, imu_frame="base"), moving)
    rmse = force_rmse(forces_of(out), moving, b1.contact_frames)
    assert rmse < 0.008 * b1.total_mass * 9.81, rmse
    ok = steady(moving.extras["contact_state"])
    ok[:20] = False
    state = np.stack([o.contact for o in out])
    assert np.mean((state == moving.extras["contact_state"])[ok]) > 0.97


def test_settings_are_checked():
    with pytest.raises(ConfigError, match=r"MomentumObserverSettings.gain must be a number > 0, got -1.0"):
        MomentumObserverSettings(gain=-1.0)
    with pytest.raises(ConfigError, match=r"MomentumObserverSettings.dt must be a number > 0"):
        MomentumObserverSettings(dt=0)
    with pytest.raises(ConfigError, match=r"contact_off < contact_on, got contact_off=0.3, contact_on=0.2"):
        MomentumObserverSettings(contact_on=0.2, contact_off=0.3)
    with pytest.raises(ConfigError, match=r"velocity_time_constant must be a number > 0 or None"):
        MomentumObserverSettings(velocity_time_constant=0.0)
    with pytest.raises(ConfigError, match=r"unknown keys \['gian'\]"):
        MomentumObserverSettings.from_dict({"gian": 10.0})
    s = MomentumObserverSettings(gain=50.0, velocity_time_constant=None)
    assert MomentumObserverSettings.from_dict(s.to_dict()) == s


def test_a_fixed_base_robot_and_an_off_base_imu_are_refused(b1):
    panda = RobotModel.from_name("panda")
    with pytest.raises(ConfigError, match="fixed base"):
        MomentumObserver(panda, panda, imu_frame="panda_link0")
    with pytest.raises(ConfigError, match="'FL_foot' is not on the base body"):
        QuasiStaticInversion(b1, b1, imu_frame="FL_foot")


def _stale_run(estimator, data, *, flagged: bool, contact: bool, stale_joint: int = 2, ticks: int = 300):
    """Every third tick joint ``stale_joint`` (robot order; 2: the FL calf) repeats its previous value, and the
    IMU sends garbage gyro readings for ticks 100-104; ``flagged``: the estimator is told (joint_valid,
    imu_valid)."""
    rng = np.random.default_rng(7)
    frozen = data.q[:ticks, 7 + stale_joint].copy()
    for i in range(1, ticks):
        if i % 3 == 0:
            frozen[i] = frozen[i - 1]
    out = []
    for i in range(ticks):
        q = data.q[i].copy()
        q[7 + stale_joint] = frozen[i]
        imu_ok = not 100 <= i < 105
        gyro = data.extras["imu_gyro"][i] if imu_ok else 50 * rng.standard_normal(3)
        valid = np.ones(len(q) - 7, dtype=bool)
        valid[stale_joint] = i % 3 != 0 or not flagged
        kwargs = {"contact": data.extras["contact_state"][i]} if contact else {}
        out.append(estimator.step(data.t[i], q[7:], data.v[i, 6:], data.tau[i, 6:], gyro, data.extras["imu_acc"][i],
                                  np.r_[q[6], q[3:6]], joint_valid=valid, imu_valid=imu_ok or not flagged,
                                  **kwargs))
    return forces_of(out)


def test_stale_joints_and_imu_do_not_crash_and_give_finite_forces(b1, moving):
    """A joint stale every third tick and 5 ticks of garbage gyro: both baselines run on, finite, and after 20
    ticks their RMSE over the 300 ticks against MuJoCo stays within 1 % (observer; measured 1.3 N, 0.24 %) and
    2 % (inversion; measured 6.6 N) of the weight. The observer told nothing trusts the garbage gyro
    (measured: 1.3 kN). A wrong-length mask is refused by name."""
    truth = np.stack([moving.contact_forces[f] for f in b1.contact_frames], 1)[20:300]
    weight = b1.total_mass * 9.81

    def rmse(forces):
        assert np.all(np.isfinite(forces))
        return float(np.sqrt(np.mean((forces[20:] - truth) ** 2)))

    observed = rmse(_stale_run(MomentumObserver(b1, b1, imu_frame="base"), moving, flagged=True, contact=False))
    assert observed < 0.01 * weight, observed
    inverted = rmse(_stale_run(QuasiStaticInversion(b1, b1, imu_frame="base"), moving, flagged=True, contact=True))
    assert inverted < 0.02 * weight, inverted
    blind = rmse(_stale_run(MomentumObserver(b1, b1, imu_frame="base"), moving, flagged=False, contact=False))
    assert blind > 10 * observed, (blind, observed)
    q = moving.q[0]
    with pytest.raises(EstimationError, match=r"joint_valid must be \(12,\) bool"):
        QuasiStaticInversion(b1, b1, imu_frame="base").step(
            0.0, q[7:], moving.v[0, 6:], moving.tau[0, 6:], np.zeros(3), np.zeros(3), np.r_[q[6], q[3:6]],
            joint_valid=np.ones(3, dtype=bool), contact=np.ones(4, dtype=bool))
    with pytest.raises(EstimationError, match=r"v_joints must be \(12,\) finite"):
        MomentumObserver(b1, b1, imu_frame="base").step(
            0.0, q[7:], np.full(12, np.nan), moving.tau[0, 6:], np.zeros(3), np.zeros(3), np.r_[q[6], q[3:6]])
