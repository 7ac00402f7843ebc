"""Free-floating simulator: energy balance, centroidal momentum under gravity, equation of motion, determinism."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.conventions import GRAVITY
from hybrid_felan.errors import ConfigError, SimulationError
from hybrid_felan.conventions import friction_torque
from hybrid_felan.sim.true_robot import make_true_robot
from hybrid_felan.sim import FreeFloatingConfig, get_scenario, simulate_free_floating


@pytest.fixture(scope="module")
def b1_true(robots):
    return make_true_robot(robots["b1"], seed=5, coulomb=0.1, viscous=0.05, armature=0.005)


@pytest.fixture(scope="module")
def dense(b1_true):
    """Every 1 ms step recorded, RK4, PD tracking."""
    return simulate_free_floating(b1_true, FreeFloatingConfig(duration=0.4, record_every=1, seed=1))


def test_energy_balance(b1_true, dense):
    """d/dt (T + V) = ν_jᵀ(τ − f(ν)) along the trajectory, T and V from Pinocchio independently."""
    model = b1_true.robot.model
    pdata = model.createData()
    energy = np.array([pin.computeKineticEnergy(model, pdata, q, v) + pin.computePotentialEnergy(model, pdata, q)
                       for q, v in zip(dense.q, dense.v)])
    va = b1_true.robot.actuated_v_slice
    joint_v = dense.v[:, va]
    power = np.sum(joint_v * (dense.tau[:, va] - friction_torque(joint_v, b1_true.coulomb, b1_true.viscous)), axis=1)
    dt = dense.t[1] - dense.t[0]
    de_dt = (energy[2:] - energy[:-2]) / (2 * dt)
    scale = np.abs(power).max()
    assert scale > 1.0  # the motion does work
    np.testing.assert_allclose(de_dt, power[1:-1], atol=2e-3 * scale)
    # friction dissipates: the friction power is a visible part of the balance
    fric_power = np.sum(joint_v * friction_torque(joint_v, b1_true.coulomb, b1_true.viscous), axis=1)
    assert fric_power.min() >= 0 and fric_power.max() > 0.02 * scale


def test_centroidal_momentum_under_gravity(b1_true, dense):
    """With no contact, dh_lin/dt = m g and the angular momentum about the CoM is constant."""
    model = b1_true.robot.model
    pdata = model.createData()
    mass = b1_true.robot.total_mass
    h = []
    for q, v, a in zip(dense.q, dense.v, dense.a):
        hg = pin.computeCentroidalMomentum(model, pdata, q, v)
        h.append(np.concatenate([hg.linear, hg.angular]))
        pin.computeCentroidalMomentumTimeVariation(model, pdata, q, v, a)
        np.testing.assert_allclose(pdata.dhg.linear, mass * GRAVITY, atol=1e-8)
        np.testing.assert_allclose(pdata.dhg.angular, 0.0, atol=1e-8)
    h = np.array(h)
    dt = dense.t[1] - dense.t[0]
    np.testing.assert_allclose(np.diff(h[:, :3], axis=0) / dt, np.tile(mass * GRAVITY, (len(h) - 1, 1)), atol=1e-6)
    np.testing.assert_allclose(h[:, 3:], np.tile(h[0, 3:], (len(h), 1)), atol=1e-7)


def test_equation_of_motion_and_truth(b1_true, dense):
    robot = b1_true.robot
    assert not dense.tau[:, :6].any()
    np.testing.assert_allclose(b1_true.generalized_forces(dense.q, dense.v, dense.a), dense.tau, atol=1e-9)
    total = sum(dense.extras[k] for k in ("inertial", "coriolis", "gravity", "friction"))
    np.testing.assert_allclose(total, dense.tau, atol=1e-9)
    dense.check_robot(robot)
    assert np.ptp(dense.q[:, 2]) > 0.5 * 9.81 * 0.39 ** 2 * 0.9  # it falls


@pytest.mark.parametrize("controller", ["pd", "torque"])
def test_deterministic_and_integrators_agree(b1_true, controller):
    cfg = FreeFloatingConfig(duration=0.2, controller=controller, seed=3)
    one, two = simulate_free_floating(b1_true, cfg), simulate_free_floating(b1_true, cfg)
    assert one.equals(two)
    assert not np.array_equal(one.q, simulate_free_floating(b1_true, FreeFloatingConfig(
        duration=0.2, controller=controller, seed=4)).q)
    euler = simulate_free_floating(b1_true, FreeFloatingConfig(duration=0.2, controller=controller, seed=3,
                                                               integrator="semi_implicit_euler"))
    # first-order method against RK4 at 1 ms: close, not equal
    diff = np.abs(euler.v - one.v).max()
    assert 0 < diff < 0.05 * np.abs(one.v).max()


def test_errors(robots):
    with pytest.raises(SimulationError, match="fixed base"):
        simulate_free_floating(robots["panda"], FreeFloatingConfig(duration=0.01))
    with pytest.raises(ConfigError, match=r"unknown keys \[.gain.\] in FreeFloatingConfig; valid keys: "):
        FreeFloatingConfig.from_dict({"duration": 1.0, "gain": 3})
    with pytest.raises(ConfigError, match="integrator"):
        FreeFloatingConfig(integrator="euler")
    assert get_scenario("free_floating").config_class is FreeFloatingConfig
