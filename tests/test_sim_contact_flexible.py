"""Flexible joints (a rotor behind a spring) in the MuJoCo contact simulation of the standing b1.

Each check reads what MuJoCo recorded and tests it against something computed here: Pinocchio's RNEA of the true
robot with the spring torque ``K (θ − q)`` as the drive's (link side), finite differences of the recorded motor
positions (motor side), the rigid simulation (the limit ``K → ∞``) and the stance. Measured values in brackets.
"""

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.data import generalized_force_target
from hybrid_felan.errors import ConfigError, RobotModelError
from hybrid_felan.sim.contact import ContactSimConfig, simulate_contact, stance_configuration
from hybrid_felan.sim.joint_effects import JointEffects
from hybrid_felan.sim.true_robot import TrueRobotSpec

K, B = 1000.0, 0.05  # N·m/rad, kg·m²: a harmonic drive's stiffness, a reflected rotor inertia
LEG_K = (0.0, K, K) * 4  # thighs and calves flexible, hips rigid
FRICTION = dict(seed=2, coulomb=0.3, viscous=0.05)


def _true(b1, flexibility=LEG_K, motor_inertia=B, **effects):
    fx = JointEffects(flexibility=flexibility, motor_inertia=motor_inertia, **effects)
    return TrueRobotSpec(robot="b1", effects=fx, **FRICTION).build(b1)


@pytest.fixture(scope="module")
def flexible(b1):
    """0.6 s of the excited, pushed b1 with flexible thighs and calves and a joint spring (link side)."""
    true = _true(b1, spring=3.0, spring_rest=0.0)
    config = ContactSimConfig(duration=0.6, settle=0.2, ramp=0.2, push_rate=3.0, seed=3)
    return true, simulate_contact(true, config), config


def _spring(data, stiffness=np.array(LEG_K)):
    """K (θ − q) from the recorded motor and link positions (0 on rigid joints), N·m, (N, 12)."""
    return stiffness * (data.extras["motor_position"] - data.q[:, 7:])


def test_links_obey_their_equation_of_motion_with_the_spring_torque(flexible, b1):
    """rnea_true(q, v, a) + friction + joint effects = Sᵀτ_link + push + Σ J_cᵀ [f_c; m_c] with τ_link = K (θ − q)
    on the flexible joints (the recorded τ on the rigid hips): residual [9.3e-8 N, the rotor bodies' 1e-9 kg
    each, on the base rows; RNEA up to 630 N] below 1e-6; with the recorded motor torque τ_m instead the residual
    is B θ̈ [1.7 N·m], above 0.1. The recorded spring_torque and the metadata say the same."""
    true, data, _ = flexible
    x, act = data.extras, b1.actuated_v_slice
    flex = np.array(LEG_K) > 0
    tau_link = np.where(flex, _spring(data), data.tau[:, act])
    target = generalized_force_target(data, b1).values  # Sᵀτ + push + contacts, τ the recorded motor torque
    link_side = target.copy()
    link_side[:, act] += tau_link - data.tau[:, act]
    lhs = true.robot.rnea(data.q, data.v, data.a)
    lhs[:, act] += true.friction(data.v) + true.effects.torque(data.q[:, 7:], data.v[:, act])
    assert np.abs(lhs - link_side).max() < 1e-6, np.abs(lhs - link_side).max()
    assert np.abs(lhs - target).max() > 0.1
    np.testing.assert_allclose(x["spring_torque"], tau_link, rtol=0, atol=1e-12)
    parts = x["inertial"] + x["coriolis"] + x["gravity"] + x["friction"]  # the truth terms are the links'
    assert np.abs(parts - link_side).max() < 1e-6
    assert np.abs(data.tau[:, act] - tau_link).max() == pytest.approx(np.abs(x["motor_inertial"]).max())
    assert data.metadata["flexible_joint_names"] == [n for n, f in zip(b1.joint_names, flex) if f]
    np.testing.assert_array_equal(x["motor_position"][:, ~flex], data.q[:, 7:][:, ~flex])
    assert np.abs(x["motor_position"] - data.q[:, 7:])[:, flex].max() > 0.01  # the springs deflect [0.047 rad]


def test_rotors_obey_their_equation_of_motion(flexible, b1):
    """B θ̈ = τ_m − K (θ − q) (no rotor friction) with θ̈ the central second difference of the recorded θ (exact
    for semi-implicit Euler recorded every step): residual [5e-11 N·m] below 1e-8, for |B θ̈| up to [1.7 N·m];
    the recorded motor_acceleration and motor_velocity are the differences' [2.2e-10 rad/s², 1.1e-13 rad/s]."""
    _, data, config = flexible
    x, h = data.extras, config.timestep
    flex = np.array(LEG_K) > 0
    theta = x["motor_position"][:, flex]
    accel = (theta[2:] - 2.0 * theta[1:-1] + theta[:-2]) / h ** 2
    drive = data.tau[1:-1, 6:][:, flex] - _spring(data)[1:-1, flex]
    assert np.abs(B * accel - drive).max() < 1e-8, np.abs(B * accel - drive).max()
    assert np.abs(B * accel).max() > 0.3
    np.testing.assert_allclose(x["motor_acceleration"][1:-1, flex], accel, rtol=0, atol=1e-8)
    np.testing.assert_allclose(x["motor_velocity"][1:, flex], np.diff(theta, axis=0) / h, rtol=0, atol=1e-9)


def test_stiff_springs_converge_to_the_rigid_simulation(b1):
    """K = 1e3, 1e4, 1e5 N·m/rad on every joint against the rigid robot with armature B (0.3 s, 0.5 ms steps, a
    0.03 rad leg excitation): the largest gap of the base and joint positions falls as 1/K [1.1e-2, 1.26e-3,
    1.27e-4 rad], at least 5× per decade, to below 3e-4 at 1e5. (With the default 0.15 rad excitation and pushes
    the feet shuffle, stick-slip amplifies the differences and the gap stops at 4e-3 rad from K = 1e4 on.)"""
    config = ContactSimConfig(duration=0.3, settle=0.1, ramp=0.1, timestep=5e-4, leg_amplitude=0.03,
                              push_rate=0.0, seed=5)
    rigid = simulate_contact(TrueRobotSpec(robot="b1", armature=B, **FRICTION).build(b1), config)
    gaps = [np.abs(simulate_contact(_true(b1, flexibility=k), config).q - rigid.q).max() for k in (1e3, 1e4, 1e5)]
    assert gaps[0] / gaps[1] > 5 and gaps[1] / gaps[2] > 5 and gaps[2] < 3e-4, gaps


@pytest.mark.parametrize("stiffness, inertia, timestep", [(500.0, 0.05, 1e-3), (2000.0, 0.01, 2.5e-4)])
def test_the_robot_stands_on_flexible_legs(b1, stiffness, inertia, timestep):
    """1.5 s of excitation and pushes with every leg joint flexible (K, B, timestep as parametrised): base height
    within 4 cm of the stance [2.5 / 2.3 cm; rigid 2.5 cm], tilt below 12° [4.8° / 7.0°; rigid 7.6°], the feet in
    contact > 85 % of the time [99.8 % / 95 %; rigid 94 %]; the springs deflect [0.13 / 0.04 rad]."""
    true = _true(b1, flexibility=stiffness, motor_inertia=inertia)
    config = ContactSimConfig(duration=1.5, timestep=timestep, decimation=int(round(4e-3 / timestep)), push_rate=2.0,
                              seed=2)
    data = simulate_contact(true, config)
    stance = stance_configuration(b1, margin=0.0)
    assert np.abs(data.q[:, 2] - stance[2]).max() < 0.04, np.abs(data.q[:, 2] - stance[2]).max()
    up = np.array([pin.Quaternion(*x[[6, 3, 4, 5]]).toRotationMatrix()[2, 2] for x in data.q])
    assert np.degrees(np.arccos(up.min())) < 12.0
    assert data.extras["contact_state"].mean() > 0.85
    assert np.abs(data.extras["motor_position"] - data.q[:, 7:]).max() > 0.02


def test_bad_flexible_joints_are_refused(b1):
    """A flexible joint without motor inertia is refused by the effects (ConfigError) and, on a bound true robot
    built around that check, by the MuJoCo model (RobotModelError naming the joint); a timestep too coarse for a
    light rotor's explicit PD is a ConfigError naming the joint and the largest timestep, which then runs."""
    with pytest.raises(ConfigError, match="'motor_inertia' must be > 0 .* joint index 1 has flexibility 1000.0"):
        _true(b1, motor_inertia=0.0)
    true = _true(b1)
    bad = dataclasses.replace(true, effects=dataclasses.replace(true.effects, motor_inertia=np.zeros(12)))
    with pytest.raises(RobotModelError, match="flexible joint 'FL_thigh_joint' needs a motor inertia > 0"):
        simulate_contact(bad, ContactSimConfig(duration=0.05))
    light = _true(b1, motor_inertia=0.01)
    with pytest.raises(ConfigError, match=r"timestep 0.001 s is too coarse for the rotor of flexible joint "
                                          r"'FL_thigh_joint' .* a timestep <= (\S+) s") as err:
        simulate_contact(light, ContactSimConfig(duration=0.05))
    largest = float(str(err.value).split("timestep <= ")[1].split(" s")[0])
    data = simulate_contact(light, ContactSimConfig(duration=0.1, settle=0.05, timestep=largest, push_rate=0.0))
    assert np.isfinite(data.extras["motor_position"]).all() and 2e-4 < largest < 1e-3, largest
