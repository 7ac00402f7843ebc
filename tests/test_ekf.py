"""The contact EKF against MuJoCo (a different engine): with the true robot's model and noiseless streams its
forces follow MuJoCo's foot forces; the foot spheres and point Jacobians against independent computations."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.errors import ConfigError, RobotModelError
from hybrid_felan.estimators.contact_model import PointContacts, foot_spheres
from hybrid_felan.estimators.ekf import ContactEKF, ContactEKFSettings
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.contact import ContactSimConfig, simulate_contact
from hybrid_felan.sim.mujoco_model import foot_geometries


@pytest.fixture(scope="module")
def b1():
    return RobotModel.from_name("b1")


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


def run(ekf, data):
    out = []
    for i in range(len(data)):
        q = data.q[i]
        out.append(ekf.step(data.t[i], q[7:], data.v[i, 6:], data.tau[i, 6:], data.extras["imu_gyro"][i],
                            data.extras["imu_acc"][i], np.r_[q[6], q[3:6]]))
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
    without contact chatter (at least 85 % of them), the RMSE over every foot and axis is below 1 % of the
    weight (measured: 3.6 N, 0.66 %, on this seed; 0.3 N on seed 0, whose feet chatter less); every tick's
    covariance is positive definite (the filter raises otherwise)."""
    dt = float(np.median(np.diff(standing.t)))
    ekf = ContactEKF(b1, b1, imu_frame="base", settings=ContactEKFSettings(dt=dt, stance_velocity_noise=0.03))
    out = run(ekf, standing)
    est = np.stack([o.forces for o in out])
    weight = b1.total_mass * 9.81
    assert steady(standing.extras["contact_state"])[20:-2].mean() > 0.85
    rmse = force_rmse(est, standing, b1.contact_frames)
    assert rmse < 0.01 * weight, rmse
    state = np.stack([o.contact for o in out])
    ok = steady(standing.extras["contact_state"])
    assert np.mean((state == standing.extras["contact_state"])[ok]) > 0.97
    cov = np.stack([o.force_cov for o in out])
    assert np.all(np.linalg.eigvalsh(cov[20:]) > 0) and np.allclose(cov, np.swapaxes(cov, -1, -2))


def test_a_wrong_model_gives_a_worse_force_estimate(b1, standing):
    """The dynamics matter: the CAD model with a trunk 10 % lighter than the truth misses the weight split
    (measured: 6.5 N against 3.6 N)."""
    params = b1.inertial_parameters()
    params[0] *= 0.9
    light = b1.with_inertial_parameters(params)
    dt = float(np.median(np.diff(standing.t)))
    settings = ContactEKFSettings(dt=dt, stance_velocity_noise=0.03)
    right = np.stack([o.forces for o in run(ContactEKF(b1, b1, imu_frame="base", settings=settings), standing)])
    wrong = np.stack([o.forces for o in run(ContactEKF(light, b1, imu_frame="base", settings=settings), standing)])
    assert force_rmse(wrong, standing, b1.contact_frames) > 1.5 * force_rmse(right, standing, b1.contact_frames)
