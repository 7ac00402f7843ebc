"""The seed's excitation protocol: limits, analytic derivatives, torques against Pinocchio, determinism."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.errors import ConfigError, SimulationError
from hybrid_felan.conventions import friction_torque
from hybrid_felan.sim.true_robot import make_true_robot
from hybrid_felan.sim import ExcitationConfig, MultisineTrajectory, draw_multisine, get_scenario, simulate_excitation
from hybrid_felan.sim.excitation import ACCELERATION_LIMITS, joint_limits


@pytest.fixture(scope="module")
def panda_true(robots):
    return make_true_robot(robots["panda"], seed=3, coulomb=0.3, viscous=0.05, armature=0.01)


@pytest.mark.parametrize("mode", ["worst_case", "per_draw"])
def test_limits_hold_on_a_dense_grid(robots, mode):
    rng = np.random.default_rng(0)
    n = 6
    pos, vel, acc = np.full(n, 1.2), np.full(n, 2.0), np.full(n, 5.0)
    traj, c = draw_multisine(rng, np.zeros(n), pos, vel, acc, n_sinusoids=50, omega_f=0.02, mode=mode)
    t = np.linspace(0.0, 2 * np.pi / 0.02, 40001)  # one full fundamental period
    q, qd, qdd = traj.evaluate(t)
    assert np.all(np.abs(q) <= pos + 1e-12) and np.all(np.abs(qd) <= vel + 1e-12)
    assert np.all(np.abs(qdd) <= acc + 1e-12)
    if mode == "worst_case":
        assert np.all(np.abs(traj.a) <= c[:, None]) and np.all(np.abs(traj.b) <= c[:, None])
        w = 0.02 * np.arange(1, 51)
        expected = np.min([pos / (np.sqrt(2) * np.sum(1 / w)), vel / (np.sqrt(2) * 50), acc / (np.sqrt(2) * w.sum())],
                          axis=0)
        np.testing.assert_allclose(c, expected)
    else:  # scaled to touch the binding analytic bound exactly
        bounds = np.stack(traj.bounds())
        np.testing.assert_allclose(np.max(bounds / np.stack([pos, vel, acc]), axis=0), 1.0)


def test_derivatives_are_analytic():
    rng = np.random.default_rng(1)
    traj, _ = draw_multisine(rng, np.array([0.3, -0.2]), np.ones(2), np.ones(2), np.ones(2), n_sinusoids=50,
                             omega_f=0.02)
    t, h = np.linspace(0, 50, 101), 1e-4
    q, qd, qdd = traj.evaluate(t)
    qp, qdp, _ = traj.evaluate(t + h)
    qm, qdm, _ = traj.evaluate(t - h)
    np.testing.assert_allclose((qp - qm) / (2 * h), qd, atol=1e-8)
    np.testing.assert_allclose((qdp - qdm) / (2 * h), qdd, atol=1e-8)


def test_panda_active_joints_within_urdf_limits(panda_true):
    cfg = ExcitationConfig(active_joints=4, n_trajectories=3, seed=7)
    data = simulate_excitation(panda_true, cfg)
    robot = panda_true.robot
    assert len(data) == 3 * 500 and data.trajectories.tolist() == [0, 1, 2]
    lo, hi, vel = joint_limits(robot)
    acc = np.array(ACCELERATION_LIMITS["panda"])
    assert np.all(data.q >= lo) and np.all(data.q <= hi)
    assert np.all(np.abs(data.v) <= 0.9 * vel) and np.all(np.abs(data.a) <= 0.9 * acc)
    # inactive joints 5..7 held at the middle of their range
    np.testing.assert_array_equal(data.q[:, 4:], np.tile(0.5 * (lo[4:] + hi[4:]), (len(data), 1)))
    assert not data.v[:, 4:].any() and not data.a[:, 4:].any()
    assert np.all(data.v[:, :4].std(axis=0) > 0)
    np.testing.assert_allclose(data.t[:500], np.arange(500) * cfg.dt)


def test_torques_and_decomposition_against_pinocchio(panda_true):
    data = simulate_excitation(panda_true, ExcitationConfig(n_samples=200, seed=2))
    model = panda_true.robot.model
    pdata = model.createData()
    clean = data.extras["tau_noiseless"]
    for i in range(0, len(data), 17):
        q, v, a = data.q[i], data.v[i], data.a[i]
        fric = friction_torque(v, panda_true.coulomb, panda_true.viscous)
        np.testing.assert_allclose(clean[i], pin.rnea(model, pdata, q, v, a) + fric, atol=1e-10)
        np.testing.assert_allclose(data.extras["inertial"][i], pin.crba(model, pdata, q) @ a, atol=1e-10)
        np.testing.assert_allclose(data.extras["gravity"][i], pin.computeGeneralizedGravity(model, pdata, q),
                                   atol=1e-10)
        np.testing.assert_allclose(data.extras["coriolis"][i], pin.computeCoriolisMatrix(model, pdata, q, v) @ v,
                                   atol=1e-10)
        np.testing.assert_allclose(data.extras["friction"][i], fric, atol=1e-14)
    total = sum(data.extras[k] for k in ("inertial", "coriolis", "gravity", "friction"))
    np.testing.assert_allclose(total, clean, atol=1e-9)
    noise = data.tau - clean
    assert abs(noise.std() - 0.01) < 0.001 and abs(noise.mean()) < 0.001


def test_deterministic_for_a_seed(panda_true):
    cfg = ExcitationConfig(n_samples=50, seed=11)
    one, two = simulate_excitation(panda_true, cfg), simulate_excitation(panda_true, cfg)
    assert one.equals(two)
    other = simulate_excitation(panda_true, ExcitationConfig(n_samples=50, seed=12))
    assert not np.array_equal(one.q, other.q)


def test_floating_base_fixture_wrench(robots):
    robot = robots["b1"]
    data = simulate_excitation(robot, ExcitationConfig(n_samples=40, noise_std=0.0, omega_f=0.5, seed=4))
    frame = "root_joint"
    wrench = data.contact_forces[frame]
    assert wrench.shape == (40, 6) and not data.tau[:, :6].any()
    jac = robot.frame_jacobian(data.q, frame, "local_world_aligned")
    np.testing.assert_allclose(robot.rnea(data.q, data.v, data.a),
                               data.tau + np.einsum("nki,nk->ni", jac, wrench), atol=1e-9)
    # the fixture carries the weight
    np.testing.assert_allclose(wrench[:, 2].mean(), robot.total_mass * 9.81, rtol=0.05)


def test_config_errors(robots):
    with pytest.raises(ConfigError, match=r"unknown keys \[.samples.\] in ExcitationConfig; valid keys: n_samples"):
        ExcitationConfig.from_dict({"n_samples": 10, "samples": 3})
    with pytest.raises(ConfigError, match="limit_scale"):
        ExcitationConfig(limit_scale=1.5)
    with pytest.raises(ConfigError, match="active_joints"):
        simulate_excitation(robots["panda"], ExcitationConfig(active_joints=8))
    with pytest.raises(ConfigError, match="7 values"):
        simulate_excitation(robots["panda"], ExcitationConfig(acceleration_limits=(1.0, 2.0)))
    cfg = ExcitationConfig.from_dict({"active_joints": 3, "velocity_limits": [1.0] * 7})
    assert cfg.velocity_limits == (1.0,) * 7
    assert ExcitationConfig.from_dict(cfg.to_dict()) == cfg


def test_registry():
    scenario = get_scenario("excitation")
    assert scenario.config_class is ExcitationConfig and scenario.simulate is simulate_excitation
    with pytest.raises(SimulationError, match="valid scenarios: contact, excitation, free_floating"):
        get_scenario("walking")
    assert isinstance(MultisineTrajectory, type)


def test_contact_scenario_without_mujoco(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "mujoco" else real(name, *a))
    with pytest.raises(SimulationError, match=r"pip install -e '\.\[sim\]'"):
        get_scenario("contact")
