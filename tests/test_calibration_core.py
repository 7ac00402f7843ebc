"""Calibration: regressor, constraints, solver, identifiability, excitation — against Pinocchio and analytic cases."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.calibration import (
    Box, CalibrationResult, FreeSpec, SolverSettings, check_parameters, collision_boxes, design_excitation, identify,
    parse_free, payload_map, predict_torque, sample_dataset, trajectory_states,
)
from hybrid_felan.calibration.identifiability import IdentifiabilityReport, analyse, flag_quantity
from hybrid_felan.calibration.regressor import ParameterLayout
from hybrid_felan.calibration.solver import diagonally_dominant_rows
from hybrid_felan.conventions import log_cholesky_from_parameters, pseudo_inertia
from hybrid_felan.dynamics import is_dynamics
from hybrid_felan.errors import ConfigError, DatasetError
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.true_robot import Payload, PerturbationBounds, make_true_robot

PAYLOAD = Payload("panda_link8", 1.5, (0.02, -0.01, 0.04), ((2e-3, 0, 0), (0, 3e-3, 0), (0, 0, 2.5e-3)))
EXACT = SolverSettings(regularization=1e-12)


@pytest.fixture(scope="module")
def b1_z1():
    return RobotModel.from_name("b1_z1")


@pytest.fixture(scope="module")
def panda_payload_case(panda):
    true = make_true_robot(panda, seed=1, bounds=PerturbationBounds(0, 0, 0), payload=PAYLOAD, coulomb=0.3, viscous=0.1)
    free = parse_free(panda, "payload", payload_frame="panda_link8")
    traj, _ = design_excitation(panda, free, seed=0, n_candidates=4)
    data = sample_dataset(true, traj, duration=10.0, rate=30.0, noise=0.0, seed=0)
    return true, free, traj, data


@pytest.fixture(scope="module")
def arm_case(b1_z1):
    arm = b1_z1.chain("arm").joint_names
    true = make_true_robot(b1_z1, seed=4, perturb_bodies=("root_joint",) + arm, coulomb=0.2, viscous=0.05)
    free = parse_free(b1_z1, ["chain:arm", "bodies:root_joint"])
    traj, _ = design_excitation(b1_z1, free, seed=1, n_candidates=3, base_frequency=0.2)
    data = sample_dataset(true, traj, duration=5.0, rate=40.0, noise=0.0, seed=0)
    return true, free, data


def test_regressor_reproduces_true_generalized_forces(panda_payload_case, panda):
    true, free, _, data = panda_payload_case
    layout = ParameterLayout(panda.name, panda.body_names, panda.joint_names, "panda_link8")
    theta = layout.full_vector(panda.inertial_parameters(), PAYLOAD.parameters(), true.coulomb, true.viscous)
    tau = predict_torque(panda, layout, theta, data.q, data.v, data.a)
    np.testing.assert_allclose(tau, data.extras["tau_true"], atol=1e-9, rtol=0)


def test_payload_map_matches_pinocchio_se3_action(rng):
    placement = pin.SE3.Random()
    pi = PAYLOAD.parameters()
    expected = placement.act(pin.Inertia.FromDynamicParameters(pi)).toDynamicParameters()
    np.testing.assert_allclose(payload_map(placement) @ pi, expected, atol=1e-12)


def test_noiseless_payload_recovered_exactly(panda_payload_case, panda):
    true, free, _, data = panda_payload_case
    for method in ("lmi", "log_cholesky"):
        res = identify(panda, data, free, settings=SolverSettings(method=method, regularization=1e-12))
        np.testing.assert_allclose(res.payload, PAYLOAD.parameters(), rtol=0, atol=1e-7)
        np.testing.assert_allclose(res.coulomb, true.coulomb, atol=1e-7)
        np.testing.assert_allclose(res.viscous, true.viscous, atol=1e-7)
        assert res.certificate.consistent
        assert res.flag("payload.mass").identified and res.flag("payload.inertia").identified


def test_mask_keeps_frozen_parameters_bit_exactly(panda_payload_case, panda):
    _, free, _, data = panda_payload_case
    res = identify(panda, data, free, settings=EXACT)
    frozen = np.setdiff1d(np.arange(res.layout.size), res.free_indices)
    assert np.array_equal(res.theta[frozen], res.prior[frozen])
    assert np.array_equal(res.parameters, panda.inertial_parameters())


def test_floating_base_arm_base_parameters_exact_and_mass_split_flagged(arm_case, b1_z1):
    true, free, data = arm_case
    res = identify(b1_z1, data, free, settings=EXACT)
    layout = res.layout
    theta_true = layout.full_vector(true.true_parameters(), None, true.coulomb, true.viscous)
    # base parameters of the truth through the same regrouping
    from hybrid_felan.calibration.regressor import build_regressor
    reg = build_regressor(b1_z1, data, free, res.prior)
    ident = analyse(reg.A, reg.names)
    beta_true = ident.base(theta_true[res.free_indices])
    beta_id = ident.base(res.theta[res.free_indices])
    np.testing.assert_allclose(beta_id, beta_true, rtol=0, atol=1e-6 * np.abs(beta_true).max())
    assert res.flag("total_mass").identified
    assert not res.flag("chain:arm.mass").identified
    assert not res.flag("root_joint.mass").identified
    assert res.certificate.consistent
    np.testing.assert_allclose(res.coulomb[-6:], true.coulomb[-6:], atol=1e-5)  # QP tolerance 1e-8


def test_every_solution_consistent_under_heavy_noise(panda):
    true = make_true_robot(panda, seed=2, coulomb=0.2, viscous=0.05)
    free = parse_free(panda, "all")
    traj, _ = design_excitation(panda, free, seed=2, n_candidates=2)
    data = sample_dataset(true, traj, duration=6.0, rate=30.0, noise=2.0, seed=3)
    boxes = collision_boxes(panda, margin=0.02)
    for method in ("lmi", "log_cholesky"):
        res = identify(panda, data, free, boxes=boxes, settings=SolverSettings(method=method))
        cert = res.certificate
        assert cert.consistent, cert.status
        eig = np.linalg.eigvalsh(pseudo_inertia(res.parameters)).min(axis=1)
        assert eig.min() >= -1e-10
        report = check_parameters(panda.body_names, res.parameters, boxes, tol=1e-7)
        assert report.consistent, report.summary()
        assert set(cert.min_eigenvalues) == set(panda.body_names)


def test_inconsistent_cad_is_reported(panda, panda_payload_case):
    boxes = collision_boxes(panda)
    report = check_parameters(panda.body_names, panda.inertial_parameters(), boxes)
    assert {"panda_joint1", "panda_joint2"} <= set(report.inconsistent_bodies)
    _, free, _, data = panda_payload_case
    res = identify(panda, data, free, settings=EXACT)
    assert {"panda_joint1", "panda_joint2"} <= set(res.cad_consistency.inconsistent_bodies)


def test_collision_box_contains_geometry_of_b1_thigh(b1_z1):
    boxes = collision_boxes(b1_z1)
    thigh = boxes["FL_thigh_joint"]
    # URDF: thigh box 0.35 long along z centred at -0.175, plus the calf rotor cylinder
    assert thigh.lower[2] == pytest.approx(-0.35, abs=1e-9)
    assert "joint1" not in boxes or isinstance(boxes["joint1"], Box)


def test_dd_rows_are_an_inner_approximation(rng):
    centre = PAYLOAD.parameters()
    rows = diagonally_dominant_rows(centre)
    hits = 0
    for _ in range(2000):
        pi = centre + rng.normal(scale=np.abs(centre) + 1e-3)
        if np.all(rows @ pi <= 0):
            hits += 1
            assert np.linalg.eigvalsh(pseudo_inertia(pi)).min() >= -1e-12
    assert np.all(rows @ centre <= 1e-12) and hits > 0


def test_log_cholesky_inverse_matches_pinocchio():
    pi = PAYLOAD.parameters()
    theta = log_cholesky_from_parameters(pi)
    np.testing.assert_allclose(pin.LogCholeskyParameters(theta).toDynamicParameters(), pi, atol=1e-13)


def test_identifiability_analytic_duplicate_columns(rng):
    a = rng.standard_normal((50, 3))
    A = np.column_stack([a, a[:, 0] * 2.0])  # column 3 = 2 × column 0
    ident = analyse(A, ["a", "b", "c", "d"])
    assert ident.base.rank == 3
    assert not flag_quantity(ident, "a", [np.array([1.0, 0, 0, 0])]).identified
    assert flag_quantity(ident, "a+2d", [np.array([1.0, 0, 0, 2.0])]).identified
    assert flag_quantity(ident, "b", [np.array([0, 1.0, 0, 0])]).identified


def test_excitation_floating_base_states_match_finite_differences(b1_z1):
    free = parse_free(b1_z1, "chain:arm")
    traj, cond = design_excitation(b1_z1, free, seed=0, n_candidates=1)
    t, h = np.array([0.7, 2.3]), 1e-6
    q, v, a = trajectory_states(b1_z1, traj, t)
    qp, vp, _ = trajectory_states(b1_z1, traj, t + h)
    qm, vm, _ = trajectory_states(b1_z1, traj, t - h)
    for i in range(t.size):
        v_fd = pin.difference(b1_z1.model, qm[i], qp[i]) / (2 * h)
        np.testing.assert_allclose(v_fd, v[i], atol=1e-6)
    np.testing.assert_allclose((vp - vm) / (2 * h), a, atol=1e-5)
    # limits: joints inside their URDF range
    tt = np.linspace(0, traj.period, 400)
    qq, vv, aa = trajectory_states(b1_z1, traj, tt)
    lo = b1_z1.model.lowerPositionLimit[7:]
    hi = b1_z1.model.upperPositionLimit[7:]
    assert np.all(qq[:, 7:] >= lo - 1e-9) and np.all(qq[:, 7:] <= hi + 1e-9)
    assert np.isfinite(cond)


def test_bad_inputs_raise(panda, b1_z1, panda_payload_case):
    _, free, traj, data = panda_payload_case
    with pytest.raises(DatasetError, match="robot 'panda'"):
        identify(b1_z1, data, parse_free(b1_z1, "chain:arm"))
    few = data.select(np.arange(3))
    with pytest.raises(DatasetError, match="samples"):
        identify(panda, few, free)
    bad = data.q.copy()
    bad[2, 1] = np.nan
    from hybrid_felan.data import TrajectoryDataset
    with pytest.raises(DatasetError, match="non-finite"):
        TrajectoryDataset(t=data.t, q=bad, v=data.v, a=data.a, tau=data.tau, robot="panda")
    with pytest.raises(ConfigError):
        parse_free(panda, "chain:legs")
    with pytest.raises(ConfigError):
        parse_free(panda, "wings")
    with pytest.raises(ConfigError):
        SolverSettings(method="sdp")


def test_result_json_round_trip(panda_payload_case, panda, tmp_path):
    _, free, _, data = panda_payload_case
    res = identify(panda, data, free, settings=EXACT)
    back = CalibrationResult.load(res.save(tmp_path / "r.json"))
    assert np.array_equal(back.theta, res.theta)
    np.testing.assert_array_equal(back.merged_parameters(), res.merged_parameters())
    assert back.certificate.consistent == res.certificate.consistent
    np.testing.assert_allclose(back.predict(panda, data.q[:5], data.v[:5], data.a[:5]),
                               res.predict(panda, data.q[:5], data.v[:5], data.a[:5]), atol=0)


def test_known_total_mass_is_enforced(panda):
    true = make_true_robot(panda, seed=5, coulomb=0.0, viscous=0.0)
    free = FreeSpec(bodies=("panda_joint6", "panda_joint7"), friction=False, offsets=False)
    traj, _ = design_excitation(panda, free, seed=5, n_candidates=2)
    data = sample_dataset(true, traj, duration=5.0, rate=20.0, noise=0.05, seed=5)
    total = float(true.true_parameters()[:, 0].sum())
    res = identify(panda, data, free, prior=true.true_parameters(), total_mass=total)
    assert res.merged_parameters()[:, 0].sum() == pytest.approx(total, abs=1e-7)
    assert res.certificate.consistent


def test_calibration_result_is_the_dynamics_of_its_calibrated_robot(panda_payload_case, panda, tmp_path):
    true, free, _, data = panda_payload_case
    res = identify(panda, data, free, settings=EXACT)
    assert is_dynamics(res) and (res.nq, res.nv) == (panda.nq, panda.nv)
    q, v, a = data.q[:7], data.v[:7], data.a[:7]
    calibrated = panda.with_inertial_parameters(res.merged_parameters())
    vj = v[:, panda.actuated_v_slice]
    friction = res.coulomb * np.tanh(vj / 1e-2) + res.viscous * vj  # the friction law, written out
    np.testing.assert_allclose(res.inverse_dynamics(q, v, a), calibrated.rnea(q, v, a) + friction, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.inverse_dynamics(q, v, a), true.generalized_forces(q, v, a), atol=1e-6)
    np.testing.assert_allclose(res.mass_matrix(q), calibrated.mass_matrix(q), atol=1e-14)
    assert res.inverse_dynamics(q[0], v[0], a[0]).shape == (panda.nv,) and res.friction(v[0]).shape == (panda.nv,)
    # the sensor model adds the identified torque offsets, the dynamics do not
    np.testing.assert_allclose(res.predict(panda, q, v, a) - res.inverse_dynamics(q, v, a),
                               np.broadcast_to(res.offset, q.shape), atol=1e-10)
    masses = {k: float(ci.mass) for k, ci in res.chain_inertia(panda.neutral()).items()}
    assert sum(masses.values()) == pytest.approx(res.merged_parameters()[:, 0].sum(), rel=1e-12)
    # saved and loaded: the catalogue robot is attached again; the reports come back as dataclasses
    back = CalibrationResult.load(res.save(tmp_path / "r.json"))
    np.testing.assert_array_equal(back.inverse_dynamics(q, v, a), res.inverse_dynamics(q, v, a))
    assert back.identifiability.to_dict() == res.identifiability.to_dict()
    assert back.flag("payload.mass") == res.flag("payload.mass") and back.flag("payload.mass").identified
    assert back.cad_consistency.inconsistent_bodies == res.cad_consistency.inconsistent_bodies
    assert back.rows_used == tuple(range(panda.nv)) and "fixed base" in back.target_source
    detached = dataclasses.replace(res, cad=None)
    assert is_dynamics(detached)
    with pytest.raises(ConfigError, match="no robot attached"):
        detached.mass_matrix(q)
    with pytest.raises(ConfigError, match="not 'z1'"):
        res.with_robot(RobotModel.from_name("z1"))


def test_identifiability_report_round_trips_and_names_missing_flags(rng):
    a = rng.standard_normal((40, 3))
    ident = analyse(np.column_stack([a, a[:, 0]]), ["a", "b", "c", "d"], rss=1.0, n_rows=40)
    ident = ident.with_flags([flag_quantity(ident, "a", [np.array([1.0, 0, 0, 0])])])
    report = ident.report()
    assert IdentifiabilityReport.from_dict(report.to_dict()) == report
    assert report.rank == 3 and report.unidentifiable_directions == 1 and report.unidentified == ("a",)
    with pytest.raises(KeyError, match="flags: a"):
        report.flag("b")


def test_floating_base_without_contact_forces_fits_only_the_arm_rows(arm_case, b1_z1):
    true, free, data = arm_case
    blind = dataclasses.replace(data, contact_forces={})
    with pytest.raises(DatasetError, match=r"root_joint \(chain 'base'\).*only rows 18-23 \(chain 'arm'\)"):
        identify(b1_z1, blind, free, settings=EXACT)
    res = identify(b1_z1, blind, parse_free(b1_z1, "chain:arm"), settings=EXACT)
    assert res.rows_used == tuple(range(18, 24)) and "no contact forces" in res.target_source
    # noiseless: the arm rows of the true robot are reproduced (to the re-centred LMI's tolerance: 6.7e-5 to 1.0e-4
    # N·m measured across BLAS builds and QP iteration caps) although the trunk is perturbed and frozen at CAD; the
    # CAD arm misses them by more than 0.1
    arm = slice(18, 24)
    truth = true.generalized_forces(data.q, data.v, data.a)[:, arm]
    np.testing.assert_allclose(res.inverse_dynamics(data.q, data.v, data.a)[:, arm], truth, atol=3e-4)
    assert np.abs(b1_z1.rnea(data.q, data.v, data.a)[:, arm] - truth).max() > 0.1
    b1 = RobotModel.from_name("b1")
    legs = make_true_robot(b1, seed=0)
    traj, _ = design_excitation(b1, parse_free(b1, "chain:FL"), seed=0, n_candidates=1)
    no_rows = dataclasses.replace(sample_dataset(legs, traj, duration=1.0, rate=20.0, noise=0.0, seed=0),
                                  contact_forces={})
    with pytest.raises(DatasetError, match="no generalised-force row to fit.*a contact can reach every row"):
        identify(b1, no_rows, parse_free(b1, "chain:FL"))
