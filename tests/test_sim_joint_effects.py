"""Joint effects in the true robot and both simulators, against independent computations."""

import mujoco
import numpy as np
import pytest

from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.contact import ContactSimConfig, simulate_contact
from hybrid_felan.sim.excitation import ExcitationConfig, simulate_excitation
from hybrid_felan.sim.joint_effects import JointEffects
from hybrid_felan.sim.mujoco_model import build_mujoco_model
from hybrid_felan.sim.true_robot import TrueRobotSpec, true_robot_from_dataset

EFFECTS = JointEffects(spring=(4.0, 6.0, 2.0, 5.0, 1.0, 1.0, 0.5), spring_rest=0.3, cable=0.5, ripple=0.2,
                       stribeck=0.4, position_friction=0.3, seed=2)


@pytest.fixture(scope="module")
def panda():
    return RobotModel.from_name("panda")


def test_excitation_torques_are_rigid_body_plus_friction_plus_the_effects_by_hand(panda, tmp_path):
    """tau − rnea_true − Coulomb/viscous friction is the spring k(q − q_rest) plus the cable, ripple, Stribeck and
    position-dependent terms written out here (to 1e-9 N·m); the four truth terms still sum to the noiseless torque,
    with the conservative part in gravity; the spec travels in the data set and rebuilds the same truth."""
    spec = TrueRobotSpec(robot="panda", seed=1, coulomb=0.2, viscous=0.1, effects=EFFECTS)
    true = spec.build(panda)
    data = simulate_excitation(true, ExcitationConfig(n_samples=200, n_trajectories=2, noise_std=0.0, seed=4))
    q, v = data.q, data.v
    rigid = true.robot.rnea(q, v, data.a) + true.friction(v)
    fx = true.effects
    vc = 0.01  # the project's Coulomb velocity scale (conventions.COULOMB_VELOCITY_SCALE)
    spring = np.asarray(EFFECTS.spring) * (q - 0.3)
    cable = sum(fx.cable[:, h] * np.sin((h + 1) * q + fx.cable_phase[:, h]) for h in range(fx.cable.shape[1]))
    ripple = 0.2 * np.sin(6 * q + fx.ripple_phase)
    stribeck = 0.4 * np.exp(-(v / 0.05) ** 2) * np.tanh(v / vc)
    position = 0.3 * np.sin(2 * q + fx.friction_phase) * np.tanh(v / vc)
    by_hand = spring + cable + ripple + stribeck + position
    np.testing.assert_allclose(data.tau - rigid, by_hand, rtol=0, atol=1e-9)
    assert np.abs(by_hand).max() > 1.0
    x = data.extras
    np.testing.assert_allclose(x["inertial"] + x["coriolis"] + x["gravity"] + x["friction"], x["tau_noiseless"],
                               atol=1e-9)
    np.testing.assert_allclose(x["gravity"] - true.robot.gravity(q), spring + cable + ripple, atol=1e-9)
    np.testing.assert_allclose(x["joint_effects"], by_hand, atol=1e-9)
    saved = TrajectoryDataset.load(data.save(tmp_path / "d.npz"))
    again = true_robot_from_dataset(saved)
    np.testing.assert_array_equal(again.effects.cable_phase, fx.cable_phase)


def test_sensor_delay_shifts_the_states_against_the_torques(panda):
    """A delay of two samples: the recorded states at sample i are the true states of sample i − 2 (the analytic
    trajectory at t − delay, to 1e-12), while the torques stay those of the true states."""
    cfg = ExcitationConfig(n_samples=100, dt=0.01, noise_std=0.0, seed=5)
    true = TrueRobotSpec(robot="panda", effects=JointEffects(delay=0.02)).build(panda)
    data = simulate_excitation(true, cfg)
    x = data.extras
    np.testing.assert_allclose(data.q[2:], x["q_true"][:-2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(data.v[2:], x["v_true"][:-2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(data.tau, true.generalized_forces(x["q_true"], x["v_true"], x["a_true"]), atol=1e-9)
    assert np.abs(data.q - x["q_true"]).max() > 1e-4
    no_delay = simulate_excitation(TrueRobotSpec(robot="panda").build(panda), cfg)
    np.testing.assert_array_equal(no_delay.q, x["q_true"])  # the same motion, recorded on time


def test_mujoco_applies_the_spring_as_its_own_joint_stiffness_would(panda):
    """MuJoCo's native joint springs (stiffness, springref) and the effects' spring applied by the contact simulator
    as a joint torque give the same motion: 300 steps of the fixed-base Panda falling under gravity, with no control,
    agree to 1e-9 rad; without the spring the motion differs by more than 1e-3 rad (so the check can fail)."""
    k, rest = np.array(EFFECTS.spring), 0.3
    fx = JointEffects(spring=tuple(k), spring_rest=rest).bind(7)

    def run(native: bool, spring: bool) -> np.ndarray:
        mjr = build_mujoco_model(panda)
        m = mjr.model
        if native:
            for j, jid in enumerate(mjr.joint_ids if hasattr(mjr, "joint_ids") else range(7)):
                m.jnt_stiffness[jid] = k[j]
                m.qpos_spring[m.jnt_qposadr[jid]] = rest
        d = mjr.new_data()
        mjr.set_state(d, panda.neutral())
        for _ in range(300):
            d.qfrc_applied[:] = 0.0
            if spring and not native:
                qj, vj = d.qpos[mjr.joint_qpos], d.qvel[mjr.joint_qvel]
                d.qfrc_applied[mjr.joint_qvel] = -fx.torque(qj, vj)
            mujoco.mj_step(m, d)
        return d.qpos[mjr.joint_qpos].copy()

    ours, native, free = run(False, True), run(True, True), run(False, False)
    np.testing.assert_allclose(ours, native, rtol=0, atol=1e-9)
    assert np.abs(ours - free).max() > 1e-3


def test_contact_simulation_records_the_effects_in_its_truth():
    """b1 standing with springs and Stribeck friction in MuJoCo: the recorded equation of motion still closes,
    rnea_true(q, v, a) + friction + joint effects = Sᵀτ + Σ J_cᵀ f_c (3e-13 measured, 1e-9 required; 4.8 without
    the effects' conservative part), and the
    recorded joint-effect torque is the effects' formula at the recorded states (1e-9)."""
    b1 = RobotModel.from_name("b1")
    fx = JointEffects(spring=3.0, spring_rest=0.0, stribeck=0.5, seed=1)
    true = TrueRobotSpec(robot="b1", seed=2, coulomb=0.3, viscous=0.05, effects=fx).build(b1)
    data = simulate_contact(true, ContactSimConfig(duration=0.3, push_rate=0.0, seed=3))
    x = data.extras
    act = b1.actuated_v_slice
    qj, vj = data.q[:, 7:], data.v[:, act]
    np.testing.assert_allclose(x["joint_effects"][:, act], true.effects.torque(qj, vj), rtol=0, atol=1e-9)
    np.testing.assert_allclose(x["gravity"] - true.robot.gravity(data.q),
                               np.pad(true.effects.position_torque(qj), ((0, 0), (6, 0))), atol=1e-9)
    from hybrid_felan.data import generalized_force_target

    target = generalized_force_target(data, b1).values  # Sᵀτ + Σ_c J_cᵀ [f_c; m_c], the calibration's target
    lhs = true.robot.rnea(data.q, data.v, data.a) + x["friction"] + (x["gravity"] - true.robot.gravity(data.q))
    assert np.abs(lhs - target).max() < 1e-9 and np.abs(x["joint_effects"]).max() > 0.5


def test_simulators_without_an_effect_refuse_it():
    """The free-floating simulation has no joint effects: it says so."""
    from hybrid_felan.errors import SimulationError
    from hybrid_felan.sim.free_floating import simulate_free_floating

    b1 = RobotModel.from_name("b1")
    spring = TrueRobotSpec(robot="b1", effects=JointEffects(spring=1.0)).build(b1)
    with pytest.raises(SimulationError, match="the free-floating simulation has no joint effects"):
        simulate_free_floating(spring)
