"""MuJoCo as an independent engine: model conversion, state conventions, the contact simulator and the
MuJoCo / Pinocchio cross-check of the equation of motion in contact.

Tolerances (relative to the largest |rnea| entry of the samples; measured values in brackets, b1_z1, 1 kHz):

- free motion, MuJoCo ``M a + bias`` vs Pinocchio ``rnea``: 1e-12 [5e-16];
- in contact, MuJoCo ``mj_inverse`` rigid-body forces vs ``rnea``: 1e-12 [5e-16];
- in contact, ``mj_inverse``'s ``qfrc_inverse`` vs the applied forces ``Sᵀτ − friction + push``: 1e-9 [3e-14]
  on samples where MuJoCo's forward solver converged (``extras['solver_gap'] < 1e-9``, > 95 % of them),
  1e-4 on all [up to 1.4e-5 seen at a contact change where a line search stopped early];
- in contact, ``rnea = Sᵀτ − friction + push + Σ (J_c,linᵀ f_c + J_c,angᵀ m_c)`` with MuJoCo's contact
  forces and Pinocchio's contact Jacobians: 1e-10 [1e-15].
"""

import numpy as np
import mujoco
import pinocchio as pin
import pytest

from hybrid_felan.errors import ConfigError, RobotModelError, SimulationError
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.true_robot import Payload, PerturbationBounds, make_true_robot
from hybrid_felan.sim.excitation import decomposition_truth
from hybrid_felan.sim.contact import ContactSimConfig, simulate_contact, stance_configuration
from hybrid_felan.sim.mujoco_model import MjcfOptions, build_mujoco_model, foot_geometries

SHORT = dict(duration=0.6, settle=0.2, ramp=0.1)


def _relative(err: np.ndarray, scale: np.ndarray) -> float:
    return float(np.abs(err).max() / np.abs(scale).max())


def _contact_balance(robot, ds):
    """``Sᵀτ − friction + push + Σ_c (J_linᵀ f_c + J_angᵀ m_c)`` and the point-force part alone."""
    applied = ds.tau - ds.extras["friction"] + ds.extras.get("push", 0.0)
    point = applied.copy()
    moment = np.zeros_like(applied)
    for k, frame in enumerate(robot.contact_frames):
        jac = robot.frame_jacobian(ds.q, frame)
        point += np.einsum("nki,nk->ni", jac[:, :3], ds.contact_forces[frame])
        moment += np.einsum("nki,nk->ni", jac[:, 3:], ds.extras["contact_moment"][:, k])
    return applied, point, point + moment


# ---------------------------------------------------------------------- model conversion
@pytest.mark.parametrize("name", ["b1_z1", "anymal_kinova", "panda"])
def test_free_motion_inverse_dynamics_matches_pinocchio(robots, rng, name):
    true = make_true_robot(robots[name], seed=5, armature=0.02,
                           payload=Payload(robots[name].model.frames[-1].name, 0.7, (0.01, 0.0, 0.02)))
    mjr = build_mujoco_model(true)
    q = true.robot.random_configurations(25, rng)
    if true.robot.floating_base:
        q[:, 2] += 10.0  # far above the floor: no contact
    v, a = rng.standard_normal((2, 25, true.robot.nv))
    out = mjr.inverse_dynamics(q, v, a)
    ref = true.robot.rnea(q, v, a)
    assert np.abs(out["constraint"]).max() == 0.0
    assert _relative(out["rigid_body"] - ref, ref) < 1e-12


@pytest.mark.parametrize("name", ["b1", "b1_z1", "anymal_kinova"])
def test_perturbed_masses_and_inertias_are_what_mujoco_simulates(robots, name):
    true = make_true_robot(robots[name], seed=9, bounds=PerturbationBounds(mass=0.2, com=0.02, inertia=0.2),
                           payload=Payload(robots[name].contact_frames[0], 0.5, (0.0, 0.0, 0.01)))
    mjr = build_mujoco_model(true)
    assert mjr.total_mass == pytest.approx(true.robot.total_mass, rel=1e-12)
    assert not np.isclose(mjr.total_mass, true.cad.total_mass, rtol=1e-3)
    model = true.robot.model
    for j in range(1, model.njoints):
        body = mjr.body_ids[j - 1]
        inertia = model.inertias[j]
        assert mjr.model.body_mass[body] == pytest.approx(inertia.mass, rel=1e-12)
        np.testing.assert_allclose(mjr.model.body_ipos[body], inertia.lever, atol=1e-12)
        np.testing.assert_allclose(np.sort(mjr.model.body_inertia[body]), np.linalg.eigvalsh(inertia.inertia),
                                   rtol=1e-9, atol=1e-14)
    arm = mjr.model.dof_armature[mjr.joint_qvel]
    np.testing.assert_allclose(arm, true.robot.armature, atol=0)


def test_generated_model_has_no_meshes_no_self_collision_and_urdf_feet(robots):
    robot = robots["anymal_kinova"]
    mjr = build_mujoco_model(robot)
    m = mjr.model
    assert m.nmesh == 0 and m.ngeom == len(robot.contact_frames) + 1
    robot_geoms = [g for g in range(m.ngeom) if g != mjr.floor_geom_id]
    for g1 in robot_geoms:
        for g2 in robot_geoms:
            if g1 != g2:
                assert not (m.geom_contype[g1] & m.geom_conaffinity[g2])
        assert m.geom_contype[g1] & m.geom_conaffinity[mjr.floor_geom_id]
    # ANYmal's URDF foot sphere: radius 0.031, centred 0.02325 above the foot frame
    foot = foot_geometries(robot)[0]
    assert foot.radius == pytest.approx(0.031)
    np.testing.assert_allclose(foot.center, [0.1, -0.02, -0.32125 + 0.02325], atol=1e-12)
    assert foot_geometries(robot, foot_radius=0.02)[0].radius == 0.02


def test_state_conversions_round_trip_and_match_mujoco_kinematics(robots, rng):
    robot = robots["b1_z1"]
    mjr = build_mujoco_model(robot)
    n = 10
    q = robot.random_configurations(n, rng)
    v, a = rng.standard_normal((2, n, robot.nv))
    np.testing.assert_array_equal(mjr.q_from_qpos(mjr.qpos_from_q(q)), q)
    np.testing.assert_allclose(mjr.v_from_qvel(q, mjr.qvel_from_v(q, v)), v, atol=1e-14)
    np.testing.assert_allclose(mjr.a_from_qacc(q, v, mjr.qacc_from_a(q, v, a)), a, atol=1e-13)
    f = rng.standard_normal((n, robot.nv))
    np.testing.assert_allclose(mjr.force_from_qfrc(q, mjr.qfrc_from_force(q, f)), f, atol=1e-14)
    # power is convention-independent
    np.testing.assert_allclose(np.sum(mjr.qfrc_from_force(q, f) * mjr.qvel_from_v(q, v), axis=1),
                               np.sum(f * v, axis=1), rtol=1e-12)
    m, data, pdata = mjr.model, mjr.new_data(), robot.new_data()
    base_fid = robot.frame_id(robot.model.frames[2].name)
    vel6, acc6 = np.zeros(6), np.zeros(6)
    for i in range(n):
        data.qpos[:], data.qvel[:] = mjr.qpos_from_q(q[i]), mjr.qvel_from_v(q[i], v[i])
        mujoco.mj_forward(m, data)
        data.qacc[:] = mjr.qacc_from_a(q[i], v[i], a[i])
        mujoco.mj_rnePostConstraint(m, data)  # body accelerations (cacc) from this qacc
        pin.forwardKinematics(robot.model, pdata, q[i], v[i], a[i])
        pin.updateFramePlacements(robot.model, pdata)
        for foot in mjr.feet:  # foot sphere centres
            gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, foot.frame)
            np.testing.assert_allclose(data.geom_xpos[gid], pdata.oMi[foot.joint_id].act(np.array(foot.center)),
                                       atol=1e-12)
        body = mjr.base_body_id
        mujoco.mj_objectVelocity(m, data, mujoco.mjtObj.mjOBJ_XBODY, body, vel6, 0)
        mujoco.mj_objectAcceleration(m, data, mujoco.mjtObj.mjOBJ_XBODY, body, acc6, 0)
        lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        pvel = pin.getFrameVelocity(robot.model, pdata, base_fid, lwa)
        pacc = pin.getFrameClassicalAcceleration(robot.model, pdata, base_fid, lwa)
        np.testing.assert_allclose(vel6[3:], pvel.linear, atol=1e-12)
        np.testing.assert_allclose(vel6[:3], pvel.angular, atol=1e-12)
        # MuJoCo's object acceleration includes gravity (-g as a fictitious upward acceleration)
        np.testing.assert_allclose(acc6[3:], pacc.linear - robot.model.gravity.linear, atol=1e-10)
        for name in robot.joint_names[:3]:
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            np.testing.assert_allclose(data.xpos[jid], pdata.oMi[robot.joint_id(name)].translation, atol=1e-12)


# ---------------------------------------------------------------------- the cross-check in contact
def test_contact_cross_check_mujoco_and_pinocchio_agree(robots):
    cad = robots["b1_z1"]
    true = make_true_robot(cad, seed=0, bounds=PerturbationBounds(0.0, 0.0, 0.0))
    config = ContactSimConfig(duration=1.0, settle=0.3, ramp=0.2, push_rate=4.0, push_force_ratio=0.15, seed=3)
    ds = simulate_contact(true, config)
    assert np.abs(ds.extras["push"]).max() > 0 and ds.extras["contact_state"].mean() > 0.5
    rnea = cad.rnea(ds.q, ds.v, ds.a)
    applied, point, full = _contact_balance(cad, ds)
    # Pinocchio rnea = Sᵀτ − friction + push + Σ Jᵀ(contact wrench) from MuJoCo's contact forces
    assert _relative(rnea - full, rnea) < 1e-10
    # MuJoCo's inverse dynamics at the recorded states
    mjr = build_mujoco_model(true, MjcfOptions(timestep=config.timestep, solver_tolerance=config.solver_tolerance))
    inverse = mjr.inverse_dynamics(ds.q, ds.v, ds.a)
    assert _relative(inverse["rigid_body"] - rnea, rnea) < 1e-12
    # forward (iterative solver) and inverse (analytic soft contacts) agree where the solver converged; the
    # solver sometimes stops early at a contact change, and the recorded a keeps the forces' balance exact
    converged = ds.extras["solver_gap"] < 1e-9
    assert converged.mean() > 0.95
    assert _relative((inverse["inverse"] - applied)[converged], rnea) < 1e-9
    assert _relative((inverse["constraint"] - (full - applied))[converged], rnea) < 1e-9
    assert _relative(inverse["inverse"] - applied, rnea) < 1e-4
    # the point-force model misses the moments of forces acting on the sphere surface (r·|f_t|)
    moment_part = full - point
    assert np.abs(moment_part).max() > 1e-3
    # contact forces: inside the (pyramidal) friction cone, carrying the weight on average
    for frame in cad.contact_frames:
        f = ds.contact_forces[frame]
        assert np.all(f[:, 2] >= -1e-9)
        assert np.all(np.abs(f[:, 0]) + np.abs(f[:, 1]) <= config.floor_friction * f[:, 2] + 1e-8)
    total_fz = sum(ds.contact_forces[f][:, 2] for f in cad.contact_frames)
    weight = cad.total_mass * 9.81
    assert np.mean(total_fz) == pytest.approx(weight, rel=0.05)


def test_recorded_acceleration_imu_and_friction_are_consistent(robots):
    """Semi-implicit Euler: ``v_{k+1} = v_k + dt·a_k`` exactly in MuJoCo's velocity coordinates."""
    cad = robots["b1"]
    true = make_true_robot(cad, seed=4, coulomb=0.3, viscous=0.05, armature=0.01)
    config = ContactSimConfig(**SHORT, seed=1)
    ds = simulate_contact(true, config)
    mjr = build_mujoco_model(true)
    qvel = mjr.qvel_from_v(ds.q, ds.v)
    qacc = mjr.qacc_from_a(ds.q, ds.v, ds.a)
    euler = np.abs(np.diff(qvel, axis=0) / config.timestep - qacc[:-1]).max(axis=1)
    assert np.all(euler <= ds.extras["solver_gap"][:-1] + 1e-7)
    assert ds.metadata["solver_acceleration_gap"] == ds.extras["solver_gap"].max()
    rot = np.array([pin.Quaternion(*x[[6, 3, 4, 5]]).toRotationMatrix() for x in ds.q])
    base_acc_world = np.diff(np.einsum("nij,nj->ni", rot, ds.v[:, :3]), axis=0) / config.timestep
    specific = np.einsum("nji,nj->ni", rot[:-1], base_acc_world - cad.model.gravity.linear)
    np.testing.assert_allclose(ds.extras["imu_acc"][:-1], specific, atol=1e-7 + ds.extras["solver_gap"].max())
    np.testing.assert_array_equal(ds.extras["imu_gyro"], ds.v[:, 3:6])
    np.testing.assert_allclose(ds.extras["friction"][:, 6:], true.friction(ds.v), rtol=1e-12, atol=1e-15)
    assert np.all(ds.extras["friction"][:, :6] == 0) and np.all(ds.tau[:, :6] == 0)
    rnea = true.robot.rnea(ds.q, ds.v, ds.a)
    _, _, full = _contact_balance(true.robot, ds)
    assert _relative(rnea - full, rnea) < 1e-10
    parts = ds.extras["inertial"] + ds.extras["coriolis"] + ds.extras["gravity"]
    assert _relative(parts - rnea, rnea) < 1e-12
    truth = decomposition_truth(true, ds.q, ds.v, ds.a)  # CRBA and the Coriolis matrix
    for key in ("inertial", "coriolis", "gravity", "friction"):
        assert _relative(ds.extras[key] - truth[key], rnea) < 1e-12, key
    # metadata carry the config and seeds, and survive a save / load
    assert ds.metadata["config"] == config.to_dict() and ds.metadata["true_robot_seed"] == 4


@pytest.mark.parametrize("name", ["b1", "b1_z1", "anymal_kinova"])
def test_robots_stand_for_two_seconds_under_excitation_and_pushes(robots, name):
    cad = robots[name]
    true = make_true_robot(cad, seed=1, coulomb=0.1, viscous=0.02)
    config = ContactSimConfig(duration=2.0, decimation=5, push_rate=1.0, seed=2)
    ds = simulate_contact(true, config)
    ds.check_robot(true.robot)
    assert len(ds) == 400 and ds.t[1] == pytest.approx(0.005)
    stance = stance_configuration(cad, margin=0.0)
    height = ds.q[:, 2]
    assert np.all(np.abs(height - stance[2]) < 0.06)
    up = np.array([pin.Quaternion(*x[[6, 3, 4, 5]]).toRotationMatrix()[2, 2] for x in ds.q])
    assert up.min() > np.cos(np.radians(15))
    assert ds.extras["contact_state"].mean() > 0.8
    # every joint (legs and arm) is excited
    joints = ds.q[:, 7:]
    assert np.all(joints.std(axis=0) > 1e-3)


def test_same_seed_same_dataset_other_seed_other_dataset(robots, tmp_path):
    true = make_true_robot(robots["b1"], seed=2, coulomb=0.1)
    config = ContactSimConfig(**SHORT, push_rate=3.0, seed=7)
    first = simulate_contact(true, config)
    assert simulate_contact(true, config).equals(first)
    assert not simulate_contact(true, ContactSimConfig(**SHORT, push_rate=3.0, seed=8)).equals(first)
    path = first.save(tmp_path / "contact.npz")
    assert type(first).load(path).equals(first)


def test_stance_puts_the_feet_on_the_floor(robots):
    for name in ("b1", "go2", "anymal_kinova", "solo12"):
        robot = robots[name]
        q = stance_configuration(robot)
        data = robot.new_data()
        pin.forwardKinematics(robot.model, data, q)
        lowest = [data.oMi[f.joint_id].act(np.array(f.center))[2] - f.radius for f in foot_geometries(robot)]
        assert min(lowest) == pytest.approx(0.0, abs=1e-12)
        assert max(lowest) < 0.01, name  # all four feet touch (within 1 cm)
    with pytest.raises(RobotModelError, match="standing"):
        stance_configuration(robots["b1"], state="no_such_state")


def test_fixed_base_arm_is_simulated_without_floor(robots):
    true = make_true_robot(robots["panda"], seed=3, coulomb=0.2, viscous=0.1, armature=0.05)
    ds = simulate_contact(true, ContactSimConfig(duration=0.5, settle=0.1, ramp=0.1), progress=True)
    assert ds.contact_forces == {} and "push" not in ds.extras
    rnea = true.robot.rnea(ds.q, ds.v, ds.a)
    assert _relative(rnea - (ds.tau - ds.extras["friction"]), rnea) < 1e-10
    assert np.all(ds.q.std(axis=0) > 1e-3)


def test_floating_base_without_feet_is_refused(robots):
    b1 = robots["b1"]
    footless = RobotModel.from_urdf(b1.urdf_path, floating_base=True, name="b1_footless")
    with pytest.raises(SimulationError, match="contact frames"):
        simulate_contact(footless, ContactSimConfig(duration=0.1))


def test_config_rejects_unknown_keys_and_bad_values():
    config = ContactSimConfig(duration=3.0, frequency_band=(0.5, 3.0), seed=4)
    assert ContactSimConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ConfigError, match="durration"):
        ContactSimConfig.from_dict({"durration": 1.0})
    for bad in ({"duration": 0.0}, {"decimation": 0}, {"frequency_band": (2.0, 1.0)}, {"pd_frequency": 200.0},
                {"foot_radius": -0.01}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            ContactSimConfig(**bad)


def test_mjcf_options_are_checked():
    with pytest.raises(ConfigError, match=r"MjcfOptions.timestep must be a number > 0"):
        MjcfOptions(timestep=0.0)
    with pytest.raises(ConfigError, match=r"unknown keys \['time_step'\] in MjcfOptions"):
        MjcfOptions.from_dict({"time_step": 1e-3})
