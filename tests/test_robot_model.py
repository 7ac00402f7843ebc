"""The robot layer against Pinocchio itself and analytic facts."""

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.errors import RobotModelError
from hybrid_felan.robots import RobotModel

EXPECTED_CHAINS = {
    "panda": ["arm"], "z1": ["arm"],
    "b1": ["FL", "FR", "RL", "RR"], "b1_z1": ["FL", "FR", "RL", "RR", "arm"],
    "go2": ["FL", "FR", "RL", "RR"], "anymal": ["LF", "LH", "RF", "RH"],
    "anymal_kinova": ["LF", "LH", "RF", "RH", "arm"], "solo12": ["FL", "FR", "HL", "HR"],
}
EXPECTED_NV = {"panda": 7, "z1": 6, "b1": 18, "b1_z1": 24, "go2": 18, "anymal": 18, "anymal_kinova": 24,
               "solo12": 18}


def _samples(robot, rng, n=8):
    q = robot.random_configurations(n, rng)
    return q, rng.standard_normal((n, robot.nv)), rng.standard_normal((n, robot.nv))


@pytest.mark.parametrize("name", sorted(EXPECTED_CHAINS))
def test_chain_detection(robots, name):
    robot = robots[name]
    assert [c.name for c in robot.chains] == EXPECTED_CHAINS[name]
    assert robot.nv == EXPECTED_NV[name]
    covered = sorted(k for c in robot.all_chains for k in range(c.v_slice.start, c.v_slice.stop))
    assert covered == list(range(robot.nv)), "chains and base partition the velocity vector"
    bodies = sorted(b for c in robot.all_chains for b in c.body_indices)
    assert bodies == list(range(robot.n_bodies))
    for chain in robot.chains:
        # every joint of a chain descends from the chain's first joint in Pinocchio's tree
        root = chain.joint_ids[0]
        for j in chain.joint_ids:
            while j not in (root, 0):
                j = robot.model.parents[j]
            assert j == root
    assert robot.floating_base == (robot.base is not None)


@pytest.mark.parametrize("name", ["panda", "b1", "b1_z1", "anymal_kinova", "solo12"])
def test_regressor_times_cad_parameters_equals_rnea(robots, rng, name):
    robot = robots[name]
    q, v, a = _samples(robot, rng)
    y = robot.regressor(q, v, a)
    pi = robot.inertial_parameters().ravel()
    np.testing.assert_allclose(y @ pi, robot.rnea(q, v, a), atol=1e-9, rtol=0)


@pytest.mark.parametrize("name", ["panda", "b1_z1", "anymal_kinova"])
def test_batched_methods_equal_single_pinocchio_calls(robots, rng, name):
    robot = robots[name]
    model, data = robot.model, robot.model.createData()
    q, v, a = _samples(robot, rng, n=4)
    tau = rng.standard_normal((4, robot.nv))
    mass, nle, grav = robot.mass_matrix(q), robot.nonlinear_effects(q, v), robot.gravity(q)
    cor, tau_id, acc = robot.coriolis_matrix(q, v), robot.rnea(q, v, a), robot.aba(q, v, tau)
    foot = (robot.contact_frames or (robot.end_effector,))[0]
    jac = robot.frame_jacobian(q, foot)
    for i in range(4):
        m = pin.crba(model, data, q[i])
        m = np.triu(m) + np.triu(m, 1).T
        np.testing.assert_allclose(mass[i], m, atol=1e-12)
        np.testing.assert_allclose(nle[i], pin.nonLinearEffects(model, data, q[i], v[i]), atol=1e-12)
        np.testing.assert_allclose(grav[i], pin.computeGeneralizedGravity(model, data, q[i]), atol=1e-12)
        np.testing.assert_allclose(cor[i] @ v[i] + grav[i], nle[i], atol=1e-9)
        np.testing.assert_allclose(tau_id[i], mass[i] @ a[i] + nle[i], atol=1e-9)
        np.testing.assert_allclose(mass[i] @ acc[i] + nle[i], tau[i], atol=1e-8)
        fid = robot.frame_id(foot)
        ref = pin.computeFrameJacobian(model, data, q[i], fid, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(jac[i], ref, atol=1e-12)
    single = robot.rnea(q[0], v[0], a[0])
    assert single.shape == (robot.nv,)
    np.testing.assert_array_equal(single, tau_id[0])


def test_coriolis_matrix_skew_property(robots, rng):
    """Ḣ − 2C is skew-symmetric; Ḣ from finite differences of H along ν."""
    robot = robots["b1_z1"]
    q = robot.random_configurations(1, rng)[0]
    v = rng.standard_normal(robot.nv)
    eps = 1e-6
    h_dot = (robot.mass_matrix(pin.integrate(robot.model, q, eps * v))
             - robot.mass_matrix(pin.integrate(robot.model, q, -eps * v))) / (2 * eps)
    skew = h_dot - 2 * robot.coriolis_matrix(q, v)
    np.testing.assert_allclose(skew + skew.T, 0.0, atol=1e-6)


@pytest.mark.parametrize("name", ["b1_z1", "anymal_kinova", "b1"])
def test_mass_matrix_spd_and_branch_sparse(robots, rng, name):
    robot = robots[name]
    q = robot.random_configurations(200, rng)
    mass = robot.mass_matrix(q)
    np.testing.assert_array_equal(mass, np.swapaxes(mass, 1, 2))
    assert np.linalg.eigvalsh(mass).min() > 0
    for i, ci in enumerate(robot.chains):
        for cj in robot.chains[i + 1:]:
            assert np.all(mass[:, ci.v_slice, cj.v_slice] == 0.0), (ci.name, cj.name)
            assert np.all(mass[:, cj.v_slice, ci.v_slice] == 0.0)
        assert np.abs(mass[:, robot.base.v_slice, ci.v_slice]).max() > 0, "chains couple through the base"


def test_chain_inertia_sums_to_pinocchio_composite(robots, rng):
    """m = m_b + Σ m_k, h = h_b + Σ h_k, I_B = I_b + Σ I_k equal Pinocchio's composite inertia at the base."""
    robot = robots["b1_z1"]
    q = robot.random_configurations(5, rng)
    parts = robot.chain_inertia(q)
    data = robot.new_data()
    for i in range(5):
        qi = q[i].copy()
        qi[:7] = [0, 0, 0, 0, 0, 0, 1]
        pin.crba(robot.model, data, qi)
        composite = data.Ycrb[1]  # the whole robot's spatial inertia in the base frame
        m = sum(p.mass[i] for p in parts.values())
        h = sum(p.first_moment[i] for p in parts.values())
        rot = sum(p.rotational_inertia[i] for p in parts.values())
        assert np.isclose(m, composite.mass, rtol=1e-12)
        np.testing.assert_allclose(h, composite.mass * composite.lever, atol=1e-10)
        np.testing.assert_allclose(rot, composite.matrix()[3:, 3:], atol=1e-10)
    legs = [parts[c.name].mass for c in robot.chains]
    assert np.allclose(np.std(legs[:4], axis=0), 0.0), "B1's four legs weigh the same"
    assert np.isclose(parts["base"].mass[0] + sum(m[0] for m in legs), robot.total_mass)


def test_parameter_round_trip_and_immutability(robots, rng):
    robot = robots["panda"]
    params = robot.inertial_parameters()
    changed = params.copy()
    changed[2, 0] *= 1.5
    new = robot.with_inertial_parameters(changed)
    np.testing.assert_allclose(new.inertial_parameters(), changed, rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(robot.inertial_parameters(), params)
    q, v, a = _samples(robot, rng)
    np.testing.assert_allclose(new.regressor(q, v, a) @ changed.ravel(), new.rnea(q, v, a), atol=1e-9)
    with pytest.raises(RobotModelError, match=r"\(9, 10\)|\(7, 10\)"):
        robot.with_inertial_parameters(params[:-1])
    arm = robot.with_armature(np.full(7, 0.1))
    np.testing.assert_allclose(arm.mass_matrix(q[0]) - robot.mass_matrix(q[0]), 0.1 * np.eye(7), atol=1e-12)


def test_bad_inputs_raise_clear_errors(tmp_path, robots):
    with pytest.raises(RobotModelError, match="unknown robot 'spot'.*b1_z1"):
        RobotModel.from_name("spot")
    with pytest.raises(RobotModelError, match="not found"):
        RobotModel.from_urdf(tmp_path / "missing.urdf", floating_base=False)
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot")
    with pytest.raises(RobotModelError, match="malformed URDF"):
        RobotModel.from_urdf(bad, floating_base=False)
    with pytest.raises(RobotModelError, match="unknown joint 'elbow'.*panda_joint1"):
        RobotModel.from_name("panda", locked_joints=["elbow"])
    with pytest.raises(RobotModelError, match="unknown frame 'nose'"):
        robots["b1"].frame_jacobian(robots["b1"].neutral(), "nose")
    with pytest.raises(RobotModelError, match=r"q must have shape \(19,\)"):
        robots["b1"].rnea(np.zeros(7), np.zeros(18), np.zeros(18))
    with pytest.raises(RobotModelError, match="unknown chain"):
        robots["b1"].chain("arm")


def test_locking_joints(robots):
    full = RobotModel.from_name("b1_z1", locked_joints=())
    assert full.nv == 25 and robots["b1_z1"].nv == 24
    assert np.isclose(full.total_mass, robots["b1_z1"].total_mass), "locking keeps the gripper's mass"
    assert robots["panda"].nv == 7 and "panda_finger_joint1" in robots["panda"].locked_joints


def test_random_configurations_are_finite_and_in_limits(robots, rng):
    robot = robots["b1_z1"]
    q = robot.random_configurations(100, rng)
    assert np.all(np.isfinite(q))
    np.testing.assert_allclose(np.linalg.norm(q[:, 3:7], axis=1), 1.0)
    lo, hi = robot.model.lowerPositionLimit[7:], robot.model.upperPositionLimit[7:]
    assert np.all(q[:, 7:] >= lo) and np.all(q[:, 7:] <= hi)


def test_massless_body_parameters_stay_finite(robots, rng):
    robot = robots["panda"]
    params = robot.inertial_parameters()
    params[-1] = 0.0
    light = robot.with_inertial_parameters(params)
    np.testing.assert_array_equal(light.inertial_parameters()[-1], 0.0)
    q = robot.random_configurations(2, rng)
    assert np.all(np.isfinite(light.rnea(q, np.ones((2, 7)), np.ones((2, 7)))))


def test_unknown_name_error_plural():
    from hybrid_felan.errors import unknown_name_error

    assert "valid families: a, b" in str(unknown_name_error("family", "x", ["b", "a"]))
    assert "valid robots:" in str(unknown_name_error("robot", "x", ["a"]))
