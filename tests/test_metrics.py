"""Model scores: nMSE, torque MSE, decomposition and chain-mass errors (the target: test_generalized_force.py)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.errors import DatasetError
from hybrid_felan.models import NominalModel, NominalSettings
from hybrid_felan.models.metrics import (
    chain_groups,
    chain_mass_errors,
    evaluate_model,
    nmse_per_joint,
    torque_mse,
)
from hybrid_felan.sim.true_robot import PerturbationBounds, make_true_robot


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


def test_chain_groups(robots):
    groups = chain_groups(robots["b1_z1"])
    assert groups == {"base": ("base",), "legs": ("FL", "FR", "RL", "RR"), "arm": ("arm",)}
    assert chain_groups(robots["b1"])["arm"] == ()


def test_chain_mass_errors_of_cad_against_true_robot(robots):
    cad = robots["b1_z1"]
    true = make_true_robot(cad, seed=3, bounds=PerturbationBounds(mass=0.2))
    est = {k: float(np.ravel(ci.mass)[0]) for k, ci in cad.chain_inertia(cad.neutral()).items()}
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
    settings = NominalSettings(coulomb=tuple(true.coulomb), viscous=tuple(true.viscous))
    perfect = evaluate_model(NominalModel(true.robot, settings).fit(ds), ds,
                             true_robot=true)
    assert perfect.nmse_mean < 1e-20 and perfect.torque_mse < 1e-18
    assert set(perfect.decomposition) == {"inertial", "coriolis", "gravity", "friction"}
    assert all(d["mse"] < 1e-18 for d in perfect.decomposition.values())
    assert perfect.chain_mass.total < 1e-12
    cad_model = NominalModel(cad).fit(ds)
    cad_report = evaluate_model(cad_model, ds, true_robot=true)
    assert cad_report.nmse_mean > 1e-6
    manual = np.mean((tau - cad_model.predict(q, v, a)) ** 2, 0) / tau.var(0)
    np.testing.assert_allclose(cad_report.nmse_per_joint, manual, rtol=1e-12)
    assert cad_report.decomposition["friction"]["relative_rms"] == pytest.approx(1.0)
    d = cad_report.to_dict()
    assert d["row_names"] == list(cad.joint_names) and d["parameter_count"] is None
