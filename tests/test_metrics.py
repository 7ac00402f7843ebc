"""Model scores: nMSE, torque MSE, the contact generalised force, decomposition and chain-mass errors."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.errors import DatasetError
from hybrid_felan.models import NominalModel
from hybrid_felan.models.metrics import (
    chain_groups,
    chain_mass_errors,
    evaluate_model,
    generalized_force_target,
    nmse_per_joint,
    torque_mse,
)
from hybrid_felan.robots.true_robot import PerturbationBounds, make_true_robot


def test_nmse_analytic_cases(rng):
    tau = rng.standard_normal((1000, 3)) * [1.0, 2.0, 5.0]
    np.testing.assert_array_equal(nmse_per_joint(tau, tau), 0.0)
    # predicting the mean gives exactly 1 (population variance)
    np.testing.assert_allclose(nmse_per_joint(tau, np.broadcast_to(tau.mean(0), tau.shape)), 1.0, rtol=1e-12)
    # a constant offset c adds c² / var
    np.testing.assert_allclose(nmse_per_joint(tau, tau + 0.5), 0.25 / tau.var(0), rtol=1e-12)
    const = np.c_[tau[:, 0], np.zeros(1000)]
    assert np.isnan(nmse_per_joint(const, const + 1)[1])
    assert torque_mse(tau, tau + 2.0) == pytest.approx(4.0)
    np.testing.assert_allclose(torque_mse(tau, tau + [1.0, 2.0, 3.0], per_joint=True), [1, 4, 9])
    with pytest.raises(DatasetError, match="same shape"):
        nmse_per_joint(tau, tau[:, :2])


def test_contact_target_matches_virtual_work(robots, rng):
    """(Σ J_cᵀ f_c)·ν equals Σ f_c · ṗ_c, ṗ_c by finite differences of the foot positions along ν."""
    robot = robots["b1"]
    n = 4
    q = robot.random_configurations(n, rng)
    v = rng.standard_normal((n, robot.nv))
    forces = {f: rng.standard_normal((n, 3)) * 50 for f in robot.contact_frames}
    tau = np.zeros((n, robot.nv))
    tau[:, robot.actuated_v_slice] = rng.standard_normal((n, robot.n_actuated))
    ds = TrajectoryDataset(t=np.arange(n, dtype=float), q=q, v=v, a=np.zeros_like(v), tau=tau, robot=robot.name,
                           contact_forces=forces)
    target = generalized_force_target(ds, robot)
    eps = 1e-6
    for i in range(n):
        power = 0.0
        for f, force in forces.items():
            qp = pin.integrate(robot.model, q[i], v[i] * eps)
            qm = pin.integrate(robot.model, q[i], -v[i] * eps)
            pdot = (robot.frame_position(qp, f) - robot.frame_position(qm, f)) / (2 * eps)
            power += force[i] @ pdot
        assert (target[i] - tau[i]) @ v[i] == pytest.approx(power, rel=1e-6, abs=1e-6)
    with pytest.raises(DatasetError, match="pass its robot"):
        generalized_force_target(ds)


def test_chain_groups(robots):
    groups = chain_groups(robots["b1_z1"])
    assert groups == {"base": ("base",), "legs": ("FL", "FR", "RL", "RR"), "arm": ("arm",)}
    assert chain_groups(robots["b1"])["arm"] == ()


def test_chain_mass_errors_of_cad_against_true_robot(robots):
    cad = robots["b1_z1"]
    true = make_true_robot(cad, seed=3, bounds=PerturbationBounds(mass=0.2))
    est = {k: float(np.ravel(ci.mass)[0]) for k, ci in NominalModel(cad).chain_inertia(cad.neutral()).items()}
    err = chain_mass_errors(est, true)
    cad_p, true_p = cad.inertial_parameters(), true.robot.inertial_parameters()
    for chain in cad.all_chains:
        idx = list(chain.body_indices)
        assert err.per_chain[chain.name] == pytest.approx(abs(cad_p[idx, 0].sum() - true_p[idx, 0].sum()), rel=1e-12)
    assert err.total == pytest.approx(abs(cad.total_mass - true.robot.total_mass), rel=1e-12)
    assert err.legs == pytest.approx(sum(err.per_chain[k] for k in ("FL", "FR", "RL", "RR")), rel=1e-12)
    assert err.arm == pytest.approx(err.per_chain["arm"]) and err.base == pytest.approx(err.per_chain["base"])
    with pytest.raises(DatasetError, match="differ"):
        chain_mass_errors({"base": 1.0}, true)


def test_evaluate_true_model_scores_zero_and_cad_model_does_not(robots, rng):
    cad = robots["panda"]
    true = make_true_robot(cad, seed=1, coulomb=0.3, viscous=0.1)
    n = 200
    q = cad.random_configurations(n, rng)
    v, a = rng.standard_normal((n, cad.nv)), rng.standard_normal((n, cad.nv))
    tau = true.generalized_forces(q, v, a)
    # truth terms straight from Pinocchio's CRBA / nonLinearEffects / gravity of the true model
    model, data = true.robot.model, true.robot.model.createData()
    inertial, coriolis, gravity = (np.empty_like(tau) for _ in range(3))
    for i in range(n):
        inertial[i] = pin.crba(model, data, q[i]) @ a[i]
        g = pin.computeGeneralizedGravity(model, data, q[i])
        coriolis[i] = pin.nonLinearEffects(model, data, q[i], v[i]) - g
        gravity[i] = g
    friction = tau - inertial - coriolis - gravity
    ds = TrajectoryDataset(t=np.arange(n, dtype=float), q=q, v=v, a=a, tau=tau, robot=cad.name,
                           extras={"tau_inertial": inertial, "tau_coriolis": coriolis, "gravity": gravity,
                                   "friction": friction})
    perfect = evaluate_model(NominalModel(true.robot, coulomb=true.coulomb, viscous=true.viscous), ds,
                             true_robot=true)
    assert perfect.nmse_mean < 1e-20 and perfect.torque_mse < 1e-18
    assert set(perfect.decomposition) == {"inertial", "coriolis", "gravity", "friction"}
    assert all(d["mse"] < 1e-18 for d in perfect.decomposition.values())
    assert perfect.chain_mass.total < 1e-12
    cad_report = evaluate_model(NominalModel(cad), ds, true_robot=true)
    assert cad_report.nmse_mean > 1e-6
    manual = np.mean((tau - NominalModel(cad).predict(q, v, a)) ** 2, 0) / tau.var(0)
    np.testing.assert_allclose(cad_report.nmse_per_joint, manual, rtol=1e-12)
    assert cad_report.decomposition["friction"]["relative_rms"] == pytest.approx(1.0)
    d = cad_report.to_dict()
    assert d["row_names"] == list(cad.joint_names) and d["parameter_count"] is None


def test_contact_target_closes_the_mujoco_equation_of_motion(robots):
    """On MuJoCo contact data of a true robot: rnea_true(q, v, a) + friction = the generalised-force target."""
    from hybrid_felan.sim.contact import ContactSimConfig, simulate_contact

    true = make_true_robot(robots["b1"], seed=1, coulomb=0.2, viscous=0.05, armature=0.01)
    ds = simulate_contact(true, ContactSimConfig(duration=0.3, settle=0.2, decimation=10, push_rate=5.0, seed=0))
    target = generalized_force_target(ds, robots["b1"])
    lhs = true.robot.rnea(ds.q, ds.v, ds.a) + ds.extras["friction"]
    np.testing.assert_allclose(target, lhs, atol=1e-8 * np.abs(lhs).max())
    # the point-force part alone does not close it (the foot spheres' moments matter)
    no_moment = generalized_force_target(
        TrajectoryDataset(t=ds.t, q=ds.q, v=ds.v, a=ds.a, tau=ds.tau, robot=ds.robot,
                          contact_forces=ds.contact_forces, extras={"push": ds.extras["push"]}), robots["b1"])
    assert np.abs(no_moment - lhs).max() > 1e-6
