"""Flexible joints (a motor inertia behind a spring) in the excitation, against MuJoCo's two-body model, Pinocchio's
analytic RNEA derivatives and the rigid limit."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.errors import ConfigError, SimulationError
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.excitation import ExcitationConfig, draw_multisine, simulate_excitation
from hybrid_felan.sim.joint_effects import JointEffects
from hybrid_felan.sim.mujoco_model import MjcfOptions, build_mujoco_model
from hybrid_felan.sim.true_robot import TrueRobotSpec, true_robot_from_dataset

K, B = 300.0, 0.05  # N·m/rad, kg·m²: a 12 Hz joint mode
FLEX = JointEffects(flexibility=K, motor_inertia=B, spring=2.0, spring_rest=0.3)
FAST = dict(omega_f=0.5, n_sinusoids=10, seed=3, noise_std=0.0)  # up to 5 rad/s: the rotor's B θ̈ matters
SAMPLE = 2.5e-4  # s, a quarter of MuJoCo's coarser step: its step midpoints are samples


@pytest.fixture(scope="module")
def panda():
    return RobotModel.from_name("panda")


@pytest.fixture(scope="module")
def flexible(panda):
    """1 s of excitation of the flexible Panda (viscous friction and a joint spring on the link side)."""
    true = TrueRobotSpec(robot="panda", seed=1, viscous=0.1, effects=FLEX).build(panda)
    return true, simulate_excitation(true, ExcitationConfig(n_samples=4001, dt=SAMPLE, **FAST))


def _mujoco_links(true, data, tau, timestep):
    """MuJoCo's link positions (n_steps + 1, 7) and final rotor positions, driving the rotors with ``tau`` held
    over each step at its midpoint sample; viscous friction and the spring as MuJoCo's own joint damping and
    stiffness (so RK4 sees them inside the step)."""
    mjr = build_mujoco_model(true, MjcfOptions(timestep=timestep, integrator="RK4", flexible_joints=True))
    m = mjr.model
    m.dof_damping[mjr.joint_qvel] = 0.1
    m.jnt_stiffness[m.dof_jntid[mjr.joint_qvel]] = 2.0
    m.qpos_spring[mjr.joint_qpos] = 0.3
    x, stride = data.extras, int(round(timestep / SAMPLE))
    d = mjr.new_data()
    mjr.set_state(d, data.q[0], data.v[0], motor_position=x["motor_position"][0],
                  motor_velocity=x["motor_velocity"][0])
    links, rotors = [d.qpos[mjr.joint_qpos].copy()], [d.qpos[mjr.rotor_qpos].copy()]
    for k in range((len(data.t) - 1) // stride):
        d.ctrl[mjr.actuator_ids] = tau[stride * k + stride // 2]
        mujoco.mj_step(m, d)
        links.append(d.qpos[mjr.joint_qpos].copy())
        rotors.append(d.qpos[mjr.rotor_qpos].copy())
    return np.array(links), np.array(rotors), stride


def test_mujoco_two_body_model_follows_the_planned_links_with_the_drive_torques(flexible):
    """MuJoCo's rotor + tendon-spring Panda, started at the motors' (θ0, θ̇0) and driven open loop with the recorded
    τ_m for 1 s (RK4, 0.5 ms): its links follow the planned q(t) to 1.3e-6 rad (5e-6 required), the rotors the
    recorded θ(t) likewise; at 1 ms the gap is 5.2e-6 rad, second order in the step (integration error, not a model
    mismatch). Driving with τ_link (no flexibility correction) the links miss by 0.084 rad, and with the rigid
    limit τ_link + B q̈ (the τ̈_link / K term dropped) by 2.7e-3 rad."""
    true, data = flexible
    x = data.extras
    tau_link = data.tau - x["motor_inertial"]
    gaps = {}
    for timestep in (5e-4, 1e-3):
        links, rotors, stride = _mujoco_links(true, data, data.tau, timestep)
        gaps[timestep] = np.abs(links - data.q[::stride]).max()
        if timestep == 5e-4:
            assert np.abs(rotors - x["motor_position"][::stride]).max() < 5e-6
    assert gaps[5e-4] < 5e-6, gaps
    assert 3.0 < gaps[1e-3] / gaps[5e-4] < 5.0, gaps  # second order: the gap is the integrator's
    uncorrected = np.abs(_mujoco_links(true, data, tau_link, 5e-4)[0] - data.q[::2]).max()
    rigid_limit = np.abs(_mujoco_links(true, data, tau_link + B * data.a, 5e-4)[0] - data.q[::2]).max()
    assert uncorrected > 0.05 and rigid_limit > 1e-3, (uncorrected, rigid_limit)
    assert np.abs(x["motor_position"] - data.q).max() > 0.1  # the springs do deflect (0.129 rad)


def test_motor_velocity_is_the_link_torque_rate_by_pinocchio_derivatives(flexible, panda):
    """θ̇ − q̇ = τ̇_link / K with τ̇_link = ∂τ/∂q q̇ + ∂τ/∂q̇ q̈ + M q⃛ + (viscous + spring) terms, from Pinocchio's
    analytic RNEA derivatives and the multisine's analytic jerk: the stencil's θ̇ agrees to 6e-13 rad/s (1e-10
    required), the recorded torque is τ_link + B θ̈ and the five truth terms sum to it."""
    true, data = flexible
    cfg = ExcitationConfig(n_samples=4001, dt=SAMPLE, **FAST)
    meta = data.metadata
    traj, _ = draw_multisine(np.random.default_rng(cfg.seed), np.array(meta["rest_position"]),
                             *(np.array(meta[k]) for k in ("position_bound", "velocity_bound", "acceleration_bound")),
                             n_sinusoids=cfg.n_sinusoids, omega_f=cfg.omega_f)
    rows = np.arange(0, len(data.t), 97)
    t = data.t[rows]
    np.testing.assert_allclose(traj.evaluate(t)[0], data.q[rows], rtol=0, atol=1e-14)  # the same plan
    w = traj.omegas
    phase = t[:, None] * w
    jerk = -(np.cos(phase) @ (traj.a * w ** 2).T + np.sin(phase) @ (traj.b * w ** 2).T)
    model, pdata = true.robot.model, true.robot.model.createData()
    rate = np.empty((rows.size, 7))
    for i, r in enumerate(rows):
        q, v, a = data.q[r], data.v[r], data.a[r]
        pin.computeRNEADerivatives(model, pdata, q, v, a)
        mass = pin.crba(model, pdata, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        rate[i] = pdata.dtau_dq @ v + pdata.dtau_dv @ a + mass @ jerk[i] + 0.1 * a + 2.0 * v
    x = data.extras
    np.testing.assert_allclose(x["motor_velocity"][rows] - data.v[rows], rate / K, rtol=0, atol=1e-10)
    assert np.abs(rate).max() > 5.0  # 8.8 N·m/s: not a comparison of zeros
    tau_link = true.generalized_forces(data.q, data.v, data.a)
    np.testing.assert_allclose(data.tau, tau_link + B * x["motor_acceleration"], rtol=0, atol=1e-12)
    parts = x["inertial"] + x["coriolis"] + x["gravity"] + x["friction"] + x["motor_inertial"]
    np.testing.assert_allclose(parts, x["tau_noiseless"], rtol=0, atol=1e-9)
    assert true_robot_from_dataset(data).effects.flexibility.tolist() == [K] * 7


def test_stiff_joints_are_rigid_joints_with_the_rotor_as_armature(panda):
    """K = 1e8 N·m/rad: the drive torque is the rigid true robot's with armature B (to 2e-7 N·m, measured 4.7e-8),
    the gap B τ̈_link / K falling as 1/K (4.7e-6 at 1e6, ratio 100 to 1e-6), and 1.6e-2 N·m at K = 300; joints left
    rigid (K = 0) keep the rigid torque and θ = q exactly."""
    cfg = ExcitationConfig(n_samples=400, dt=0.01, **FAST)
    rigid = simulate_excitation(TrueRobotSpec(robot="panda", seed=1, viscous=0.1, armature=B).build(panda), cfg)
    gaps = []
    for stiffness in (1e8, 1e6):
        fx = JointEffects(flexibility=stiffness, motor_inertia=B)
        data = simulate_excitation(TrueRobotSpec(robot="panda", seed=1, viscous=0.1, effects=fx).build(panda), cfg)
        gaps.append(np.abs(data.tau - rigid.tau).max())
    assert gaps[0] < 2e-7 and gaps[1] / gaps[0] == pytest.approx(100.0, rel=1e-6), gaps
    soft = simulate_excitation(TrueRobotSpec(robot="panda", seed=1, viscous=0.1,
                                             effects=JointEffects(flexibility=K, motor_inertia=B)).build(panda), cfg)
    assert np.abs(soft.tau - rigid.tau).max() > 2e-3
    some = JointEffects(flexibility=(K, 0, K, 0, K, 0, 0), motor_inertia=B)
    mixed = simulate_excitation(TrueRobotSpec(robot="panda", seed=1, viscous=0.1, effects=some).build(panda), cfg)
    plain = simulate_excitation(TrueRobotSpec(robot="panda", seed=1, viscous=0.1).build(panda), cfg)
    rigid_joints = [1, 3, 5, 6]
    np.testing.assert_array_equal(mixed.tau[:, rigid_joints], plain.tau[:, rigid_joints])
    np.testing.assert_array_equal(mixed.extras["motor_position"][:, rigid_joints], mixed.q[:, rigid_joints])
    assert np.abs(mixed.tau[:, [0, 2, 4]] - plain.tau[:, [0, 2, 4]]).max() > 1e-3


def test_the_mujoco_model_needs_the_option_and_is_two_bodies(panda):
    true = TrueRobotSpec(robot="panda", effects=JointEffects(flexibility=(K, 0, 0, 0, 0, 0, K), motor_inertia=B)
                         ).build(panda)
    with pytest.raises(SimulationError, match=r"has flexible joints .*MjcfOptions\(flexible_joints=True\)"):
        build_mujoco_model(true)
    mjr = build_mujoco_model(true, MjcfOptions(flexible_joints=True))
    m = mjr.model
    assert (m.nq, m.nv, m.nu, m.ntendon) == (9, 9, 7, 2)
    assert mjr.flexible.tolist() == [True, False, False, False, False, False, True]
    rotor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "panda_joint7_rotor")
    assert m.dof_armature[m.jnt_dofadr[rotor]] == B
    np.testing.assert_array_equal(m.jnt_axis[rotor], m.jnt_axis[m.dof_jntid[mjr.joint_qvel[6]]])
    d = mjr.new_data()
    mjr.set_state(d, panda.neutral(), motor_position=np.full(7, 0.01))
    mujoco.mj_forward(m, d)  # spring torque K (θ − q) on the link, its opposite on the rotor
    np.testing.assert_allclose(d.qfrc_passive[mjr.joint_qvel[[0, 6]]], K * (0.01 - panda.neutral()[[0, 6]]))
    np.testing.assert_allclose(d.qfrc_passive[mjr.rotor_qvel], -K * (0.01 - panda.neutral()[[0, 6]]))
    with pytest.raises(SimulationError, match="inverse dynamics of a model with flexible joints"):
        mjr.inverse_dynamics(panda.neutral(), np.zeros(7), np.zeros(7))
    with pytest.raises(ConfigError, match="integrator"):
        MjcfOptions(integrator="RK5")
