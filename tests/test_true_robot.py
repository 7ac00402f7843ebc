"""The "true robot" maker: consistent, bounded, seeded perturbations; payloads; friction; armature."""

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.conventions import mass_com_inertia_from_parameters, pseudo_inertia
from hybrid_felan.errors import RobotModelError
from hybrid_felan.robots import Payload, PerturbationBounds, friction_torque, make_true_robot


@pytest.mark.parametrize("name", ["panda", "b1_z1", "anymal_kinova"])
def test_perturbation_keeps_every_body_consistent_and_bounded(robots, name):
    cad = robots[name]
    bounds = PerturbationBounds(mass=0.2, com=0.02, inertia=0.2)
    true = make_true_robot(cad, seed=3, bounds=bounds)
    cad_p, true_p = cad.inertial_parameters(), true.true_parameters()
    heavy = cad_p[:, 0] > 1e-3
    assert np.linalg.eigvalsh(pseudo_inertia(true_p[heavy])).min() > 0
    ratio = true_p[heavy, 0] / cad_p[heavy, 0]
    assert np.all(np.abs(ratio - 1) <= 0.2 + 1e-12) and np.abs(ratio - 1).max() > 0.05
    for k in np.flatnonzero(heavy):
        _, c_cad, _ = mass_com_inertia_from_parameters(cad_p[k])
        _, c_true, _ = mass_com_inertia_from_parameters(true_p[k])
        assert np.all(np.abs(c_true - c_cad) <= 0.02 + 1e-12)
    # the same seed gives the same robot, another seed another one
    np.testing.assert_array_equal(make_true_robot(cad, seed=3, bounds=bounds).true_parameters(), true_p)
    assert not np.allclose(make_true_robot(cad, seed=4, bounds=bounds).true_parameters(), true_p)


def test_zero_bounds_reproduce_cad(robots):
    cad = robots["b1"]
    true = make_true_robot(cad, seed=0, bounds=PerturbationBounds(0, 0, 0))
    np.testing.assert_allclose(true.true_parameters(), cad.inertial_parameters(), rtol=1e-12, atol=1e-14)


def test_payload_merges_exactly(robots, rng):
    """The payload's effect equals Pinocchio's own: the same inertia appended to the flange joint."""
    cad = robots["panda"]
    payload = Payload("panda_link8", 1.5, (0.01, -0.02, 0.04), ((2e-3, 0, 0), (0, 3e-3, 0), (0, 0, 4e-3)))
    true = make_true_robot(cad, seed=0, bounds=PerturbationBounds(0, 0, 0), payload=payload)
    assert np.isclose(true.robot.total_mass, cad.total_mass + 1.5)
    model = cad.model.copy()
    frame = model.frames[cad.frame_id("panda_link8")]
    model.appendBodyToJoint(
        frame.parentJoint, pin.Inertia(1.5, np.array(payload.com), np.diag([2e-3, 3e-3, 4e-3])), frame.placement
    )
    data = model.createData()
    q = cad.random_configurations(3, rng)
    v, a = rng.standard_normal((3, 7)), rng.standard_normal((3, 7))
    for i in range(3):
        np.testing.assert_allclose(true.robot.rnea(q[i], v[i], a[i]), pin.rnea(model, data, q[i], v[i], a[i]),
                                   atol=1e-10)
    # the payload frame sits at the payload's CoM
    pos = true.robot.frame_position(q[0], "payload")
    data2 = true.robot.new_data()
    pin.framesForwardKinematics(true.robot.model, data2, q[0])
    expected = data2.oMf[true.robot.frame_id("panda_link8")].act(np.array(payload.com))
    np.testing.assert_allclose(pos, expected, atol=1e-12)


def test_payload_validation():
    with pytest.raises(RobotModelError, match="mass"):
        Payload("x", -1.0, (0, 0, 0))
    with pytest.raises(RobotModelError, match="triangle"):
        Payload("x", 1.0, (0, 0, 0), ((1e-3, 0, 0), (0, 1e-3, 0), (0, 0, 5e-3)))


def test_friction_and_armature(robots, rng):
    cad = robots["panda"]
    true = make_true_robot(cad, seed=0, bounds=PerturbationBounds(0, 0, 0), armature=0.05, coulomb=0.3,
                           viscous=np.linspace(0.1, 0.7, 7))
    q = cad.random_configurations(4, rng)
    v, a = rng.standard_normal((4, 7)), rng.standard_normal((4, 7))
    expected = cad.rnea(q, v, a) + 0.05 * a + 0.3 * np.tanh(v / 1e-2) + np.linspace(0.1, 0.7, 7) * v
    np.testing.assert_allclose(true.generalized_forces(q, v, a), expected, atol=1e-10)
    np.testing.assert_allclose(friction_torque(np.array([1.0, -1.0]), np.ones(2), np.zeros(2)),
                               [np.tanh(100.0), -np.tanh(100.0)])
    with pytest.raises(RobotModelError, match="armature"):
        make_true_robot(cad, seed=0, armature=-1.0)


def test_floating_base_friction_only_on_joints(robots, rng):
    cad = robots["b1"]
    true = make_true_robot(cad, seed=1, coulomb=0.5, viscous=0.2)
    q = cad.random_configurations(2, rng)
    v, a = rng.standard_normal((2, 18)), rng.standard_normal((2, 18))
    diff = true.generalized_forces(q, v, a) - true.robot.rnea(q, v, a)
    np.testing.assert_array_equal(diff[:, :6], 0.0)
    np.testing.assert_allclose(diff[:, 6:], 0.5 * np.tanh(v[:, 6:] / 1e-2) + 0.2 * v[:, 6:])


def test_as_true_robot(robots):
    from hybrid_felan.robots import as_true_robot

    cad = robots["go2"]
    exact = as_true_robot(cad)
    np.testing.assert_allclose(exact.true_parameters(), cad.inertial_parameters(), rtol=1e-12, atol=1e-14)
    assert not exact.coulomb.any() and not exact.robot.armature.any()
    assert as_true_robot(exact) is exact
    with pytest.raises(RobotModelError, match="expected a TrueRobot or RobotModel"):
        as_true_robot("go2")


def test_design_and_unit_error_shared_by_sibling_robots(robots):
    """Two units of one design (b1 and b1_z1): the shared bodies get the same design error, each unit a
    small error of its own within ``unit_bounds``; the arm (only on b1_z1) gets a design error."""
    bounds, unit = PerturbationBounds(0.15, 0.01, 0.1), PerturbationBounds(0.02, 0.002, 0.02)
    b1 = make_true_robot(robots["b1"], seed=1, design_seed=7, bounds=bounds, unit_bounds=unit)
    b1z1 = make_true_robot(robots["b1_z1"], seed=2, design_seed=7, bounds=bounds, unit_bounds=unit)
    assert b1z1.design_seed == 7
    p1, p2 = dict(zip(b1.robot.body_names, b1.true_parameters())), dict(zip(b1z1.robot.body_names,
                                                                           b1z1.true_parameters()))
    cad1 = dict(zip(robots["b1"].body_names, robots["b1"].inertial_parameters()))
    cad2 = dict(zip(robots["b1_z1"].body_names, robots["b1_z1"].inertial_parameters()))
    design_share, unit_share = [], []
    for name in robots["b1"].body_names:
        r1, r2 = p1[name][0] / cad1[name][0], p2[name][0] / cad2[name][0]
        # mass ratios: design ±15 %, then unit ±2 % of that, so the units differ by at most ~4.3 %
        assert abs(r1 / r2 - 1) <= (1.02 / 0.98 - 1) + 1e-12
        design_share.append(abs(r1 - 1))
        unit_share.append(abs(r1 / r2 - 1))
        _, c1, _ = mass_com_inertia_from_parameters(p1[name])
        _, c2, _ = mass_com_inertia_from_parameters(p2[name])
        if np.allclose(cad1[name], cad2[name]):  # same CAD body: CoMs within two unit errors of each other
            assert np.all(np.abs(c1 - c2) <= 2 * 0.002 + 1e-12)
    assert max(design_share) > 0.05 and max(unit_share) > 0.002
    for name in robots["b1_z1"].body_names:
        if name not in cad1 and cad2[name][0] > 1e-3:
            assert np.linalg.eigvalsh(pseudo_inertia(p2[name][None])).min() > 0
    # the design draw is keyed by body name, not by order: the same seeds repeat exactly
    again = make_true_robot(robots["b1"], seed=1, design_seed=7, bounds=bounds, unit_bounds=unit)
    np.testing.assert_array_equal(again.true_parameters(), b1.true_parameters())
    with pytest.raises(RobotModelError, match="design_seed"):
        make_true_robot(robots["b1"], seed=1, unit_bounds=unit)
