"""The generalised-force target of a data set: values against MuJoCo and virtual work, known rows against the
foot Jacobians."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.calibration import design_excitation, parse_free, sample_dataset
from hybrid_felan.data import (
    CONTACT_FREE_KEY, TrajectoryDataset, concatenate, contact_reachable_rows, generalized_force_target,
    is_contact_free,
)
from hybrid_felan.errors import DatasetError
from hybrid_felan.sim.true_robot import PerturbationBounds, make_true_robot


def _random_data(robot, rng, n=4, **fields):
    q = robot.random_configurations(n, rng)
    v = rng.standard_normal((n, robot.nv))
    tau = np.zeros((n, robot.nv))
    tau[:, robot.actuated_v_slice] = rng.standard_normal((n, robot.n_actuated))
    return TrajectoryDataset(t=np.arange(n, dtype=float), q=q, v=v, a=np.zeros_like(v), tau=tau, robot=robot.name,
                             **fields)


def test_contact_target_matches_virtual_work(robots, rng):
    """(Σ J_cᵀ f_c)·ν equals Σ f_c · ṗ_c, ṗ_c by finite differences of the foot positions along ν."""
    robot = robots["b1"]
    forces = {f: rng.standard_normal((4, 3)) * 50 for f in robot.contact_frames}
    ds = _random_data(robot, rng, contact_forces=forces)
    target = generalized_force_target(ds, robot)
    eps = 1e-6
    for i in range(len(ds)):
        power = 0.0
        for f, force in forces.items():
            qp = pin.integrate(robot.model, ds.q[i], ds.v[i] * eps)
            qm = pin.integrate(robot.model, ds.q[i], -ds.v[i] * eps)
            pdot = (robot.frame_position(qp, f) - robot.frame_position(qm, f)) / (2 * eps)
            power += force[i] @ pdot
        assert (target.values[i] - ds.tau[i]) @ ds.v[i] == pytest.approx(power, rel=1e-6, abs=1e-6)
    assert target.all_known and "4 contact frames" in target.source
    with pytest.raises(DatasetError, match="pass its robot"):
        generalized_force_target(ds, None)


def test_contact_target_closes_the_mujoco_equation_of_motion(robots):
    """On MuJoCo contact data of a true robot: rnea_true(q, v, a) + friction = the target, on every row."""
    from hybrid_felan.sim.contact import ContactSimConfig, simulate_contact

    true = make_true_robot(robots["b1"], seed=1, coulomb=0.2, viscous=0.05, armature=0.01)
    ds = simulate_contact(true, ContactSimConfig(duration=0.3, settle=0.2, decimation=10, push_rate=5.0, seed=0))
    target = generalized_force_target(ds, robots["b1"])
    lhs = true.robot.rnea(ds.q, ds.v, ds.a) + ds.extras["friction"]
    np.testing.assert_allclose(target.values, lhs, atol=1e-7 * np.abs(lhs).max())
    assert target.all_known and target.source.startswith("Sᵀτ + push + Σ J_cᵀ f_c")
    # the point-force part alone does not close it (the foot spheres' moments matter)
    no_moment = generalized_force_target(
        TrajectoryDataset(t=ds.t, q=ds.q, v=ds.v, a=ds.a, tau=ds.tau, robot=ds.robot,
                          contact_forces=ds.contact_forces, extras={"push": ds.extras["push"]}), robots["b1"])
    assert np.abs(no_moment.values - lhs).max() > 1e-6


def test_without_contact_forces_only_rows_no_foot_reaches_are_known(robots, rng):
    robot = robots["b1_z1"]
    ds = _random_data(robot, rng, n=6)
    target = generalized_force_target(ds, robot)
    # independent: the columns where some foot Jacobian is nonzero at random configurations, plus the base
    jac = np.stack([robot.frame_jacobian(ds.q, f) for f in robot.contact_frames])
    reached = np.abs(jac).sum(axis=(0, 1, 2)) > 0
    assert reached[:6].all()
    np.testing.assert_array_equal(target.known_rows, ~reached)
    np.testing.assert_array_equal(target.known_indices, np.arange(18, 24))
    assert "only rows 18-23 (chain 'arm') that no contact reaches" in target.source
    np.testing.assert_array_equal(target.values, ds.tau)
    np.testing.assert_array_equal(contact_reachable_rows(robot), reached)
    # a quadruped without an arm has no row that no foot reaches
    legs_only = generalized_force_target(_random_data(robots["b1"], rng), robots["b1"])
    assert not legs_only.known_rows.any() and "a contact can reach every row" in legs_only.source


def test_every_row_known_on_a_fixed_base_and_on_contact_free_data(robots, rng):
    panda = robots["panda"]
    assert generalized_force_target(_random_data(panda, rng), panda).all_known
    b1 = robots["b1"]
    free = _random_data(b1, rng, metadata={CONTACT_FREE_KEY: True})
    assert is_contact_free(free) and generalized_force_target(free, b1).all_known
    both = concatenate([free, free])
    assert is_contact_free(both) and generalized_force_target(both, b1).all_known
    assert not is_contact_free(concatenate([free, _random_data(b1, rng)]))


def test_free_floating_simulation_is_contact_free(robots):
    from hybrid_felan.sim import FreeFloatingConfig, simulate_free_floating

    true = make_true_robot(robots["b1"], seed=0, bounds=PerturbationBounds(0, 0, 0))
    ds = simulate_free_floating(true, FreeFloatingConfig(duration=0.05, record_every=5))
    target = generalized_force_target(ds, robots["b1"])
    assert target.all_known and "contact-free" in target.source
    np.testing.assert_allclose(target.values, true.robot.rnea(ds.q, ds.v, ds.a), atol=1e-6)


def test_bad_push_and_moment_shapes_raise(robots, rng):
    b1 = robots["b1"]
    ds = _random_data(b1, rng)
    with pytest.raises(DatasetError, match=r"extras\['push'\]"):
        generalized_force_target(dataclasses.replace(ds, extras={"push": np.zeros((4, 3))}), b1)
    forces = {f: np.zeros((4, 3)) for f in b1.contact_frames}
    bad = dataclasses.replace(ds, contact_forces=forces, extras={"contact_moment": np.zeros((4, 2, 3))})
    with pytest.raises(DatasetError, match="contact_moment"):
        generalized_force_target(bad, b1)
    with pytest.raises(DatasetError, match="nv=18"):
        generalized_force_target(ds, robots["b1_z1"])


def test_excitation_samples_carry_the_base_wrench_as_a_contact_wrench(robots):
    """sample_dataset keeps tau = Sᵀτ; its base wrench (world frame) rebuilds the true generalised forces."""
    robot = robots["b1_z1"]
    true = make_true_robot(robot, seed=4, coulomb=0.2, viscous=0.05)
    traj, _ = design_excitation(robot, parse_free(robot, "chain:arm"), seed=1, n_candidates=1, base_frequency=0.2)
    ds = sample_dataset(true, traj, duration=1.0, rate=20.0, noise=0.0, seed=0)
    assert not ds.tau[:, :6].any() and list(ds.contact_forces) == ["root_joint"]
    target = generalized_force_target(ds, robot)
    truth = true.generalized_forces(ds.q, ds.v, ds.a)
    np.testing.assert_allclose(target.values, truth, rtol=0, atol=1e-10 * np.abs(truth).max())
    assert target.all_known
