"""The "true robot" maker: consistent, bounded, seeded perturbations; payloads; friction; armature."""

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.conventions import mass_com_inertia_from_parameters, pseudo_inertia
from hybrid_felan.errors import RobotModelError
from hybrid_felan.conventions import friction_torque
from hybrid_felan.sim.true_robot import Payload, PerturbationBounds, as_true_robot, make_true_robot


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


# ----------------------------------------------------------------------------- the spec
def _full_spec():
    from hybrid_felan.sim.true_robot import TrueRobotSpec

    return TrueRobotSpec(
        robot="b1_z1", seed=3, bounds=PerturbationBounds(mass=0.05, com=0.005, inertia=0.05),
        payload=Payload("gripperStator", 0.7, (0.0, 0.01, 0.05)), armature=0.01, coulomb=tuple([0.1] * 18),
        viscous=0.02, perturb_bodies=("root_joint", "joint1"), design_seed=7,
        unit_bounds=PerturbationBounds(0.01, 0.001, 0.01),
    )


def test_true_robot_spec_round_trips_through_json(robots):
    import json

    from hybrid_felan.sim.true_robot import TrueRobotSpec

    spec = _full_spec()
    back = TrueRobotSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert back == spec
    a, b = spec.build(robots["b1_z1"]), back.build()
    assert b.spec == spec and b.payload == spec.payload
    np.testing.assert_array_equal(a.true_parameters(), b.true_parameters())
    np.testing.assert_array_equal(a.coulomb, np.full(18, 0.1))
    # the same draws as make_true_robot with the same arguments
    direct = make_true_robot(robots["b1_z1"], seed=3, bounds=spec.bounds, payload=spec.payload, armature=0.01,
                             coulomb=0.1, viscous=0.02, perturb_bodies=("root_joint", "joint1"), design_seed=7,
                             unit_bounds=spec.unit_bounds)
    np.testing.assert_array_equal(direct.true_parameters(), a.true_parameters())
    # a robot given by its URDF round-trips too
    urdf = TrueRobotSpec(robot={"urdf": str(robots["z1"].urdf_path), "floating_base": False,
                                "locked_joints": ["jointGripper"], "name": "z1"}, seed=1)
    again = TrueRobotSpec.from_dict(json.loads(json.dumps(urdf.to_dict())))
    assert again == urdf and again.build().robot.nv == robots["z1"].nv
    assert spec.to_dict()["robot"] == "b1_z1"  # a catalogue robot is written by its name


def test_true_robot_spec_errors(robots):
    from hybrid_felan.errors import ConfigError
    from hybrid_felan.sim.true_robot import TrueRobotSpec

    with pytest.raises(ConfigError, match=r"unknown keys \['mass'\] in true_robot"):
        TrueRobotSpec.from_dict({"robot": "panda", "mass": 1.0})
    with pytest.raises(ConfigError, match=r"unknown keys \['radius'\] in true_robot.payload"):
        TrueRobotSpec.from_dict({"robot": "panda", "payload": {"frame": "panda_link8", "mass": 1.0,
                                                               "com": [0, 0, 0], "radius": 1}})
    with pytest.raises(ConfigError, match="missing keys"):
        TrueRobotSpec.from_dict({"seed": 1})
    with pytest.raises(ConfigError, match="floating_base"):
        TrueRobotSpec.from_dict({"robot": {"urdf": "x.urdf"}})
    with pytest.raises(ConfigError, match="true_robot.robot"):
        TrueRobotSpec(robot=3)
    with pytest.raises(RobotModelError, match="of robot 'panda', not of 'z1'"):
        TrueRobotSpec(robot="panda").build(robots["z1"])


def test_simulated_data_set_rebuilds_its_true_robot(tmp_path, robots):
    """simulate -> true_robot_from_dataset: the rebuilt truth gives the data set's torques (rnea + friction)."""
    import dataclasses

    from hybrid_felan.data import TrajectoryDataset
    from hybrid_felan.errors import DatasetError
    from hybrid_felan.sim.true_robot import true_robot_from_dataset
    from hybrid_felan.tools.cli import main

    out = tmp_path / "panda.npz"
    assert main(["simulate", "--robot", "panda", "--scenario", "excitation", "--samples", "80", "--seed", "5",
                 "--coulomb", "0.2", "--viscous", "0.05", "--armature", "0.01", "--payload-mass", "0.8",
                 "--no-progress", "--out", str(out)]) == 0
    data = TrajectoryDataset.load(out)
    true = true_robot_from_dataset(out)
    assert true_robot_from_dataset(data).spec == true.spec and true.payload.mass == 0.8
    robot, va = true.robot, true.robot.actuated_v_slice
    target = robot.rnea(data.q, data.v, data.a)
    target[:, va] += true.friction(data.v)
    np.testing.assert_allclose(target, data.extras["tau_noiseless"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(true.true_parameters(), data.metadata["simulate"]["true_robot"]["parameters"],
                               rtol=0, atol=0)
    # an independent check of the friction part: the law with the spec's own numbers
    tau_rigid = robot.rnea(data.q, data.v, data.a)[:, va]
    np.testing.assert_allclose(data.extras["tau_noiseless"][:, va] - tau_rigid,
                               0.2 * np.tanh(data.v[:, va] / 1e-2) + 0.05 * data.v[:, va], atol=1e-9)
    with pytest.raises(DatasetError, match="records no true-robot spec"):
        true_robot_from_dataset(dataclasses.replace(data, metadata={}))
    other = {**data.metadata, "true_robot_spec": {**data.metadata["true_robot_spec"], "robot": "z1"}}
    with pytest.raises(DatasetError, match="of robot 'panda' but its true-robot spec builds 'z1'"):
        true_robot_from_dataset(dataclasses.replace(data, metadata=other))


def test_free_floating_data_set_records_its_spec(robots):
    from hybrid_felan.sim import FreeFloatingConfig, simulate_free_floating
    from hybrid_felan.sim.true_robot import TrueRobotSpec, true_robot_from_dataset

    spec = TrueRobotSpec(robot="b1", seed=2, coulomb=0.1, viscous=0.05)
    data = simulate_free_floating(spec.build(robots["b1"]), FreeFloatingConfig(duration=0.05, seed=1), progress=False)
    assert data.metadata["true_robot_spec"] == spec.to_dict()
    true = true_robot_from_dataset(data)
    np.testing.assert_allclose(true.generalized_forces(data.q, data.v, data.a),
                               spec.build(robots["b1"]).generalized_forces(data.q, data.v, data.a), rtol=0, atol=0)


def test_contact_data_set_rebuilds_its_true_robot(robots):
    """MuJoCo contact data: the rebuilt truth has the simulated bodies and friction (the recorded extras)."""
    pytest.importorskip("mujoco")
    from hybrid_felan.sim.contact import ContactSimConfig, simulate_contact
    from hybrid_felan.sim.true_robot import TrueRobotSpec, true_robot_from_dataset

    spec = TrueRobotSpec(robot="b1", seed=4, bounds=PerturbationBounds(0, 0, 0),
                         payload=Payload("trunk", 1.5, (0.0, 0.0, 0.05)), coulomb=0.1, viscous=0.02)
    data = simulate_contact(spec.build(robots["b1"]), ContactSimConfig(duration=0.1, settle=0.1, seed=1))
    true = true_robot_from_dataset(data)
    np.testing.assert_array_equal(true.true_parameters(), spec.build(robots["b1"]).true_parameters())
    np.testing.assert_allclose(data.extras["friction"][:, 6:], true.friction(data.v), rtol=0, atol=1e-15)
    np.testing.assert_allclose(true.robot.total_mass, robots["b1"].total_mass + 1.5, rtol=1e-12)
