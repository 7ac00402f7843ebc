"""End to end, as a user types it: ``simulate --scenario contact`` on the B1 + Z1, then ``calibrate --free
chain:arm`` with the foot forces, and without them (only the arm's rows); a ``b1`` calibration of the legs as the
prior of the ``b1_z1`` one (``--prior``, the shared bodies transferred), the truth perturbed only where asked
(``simulate --perturb-only``)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re

import numpy as np
import pytest

from hybrid_felan.calibration import CalibrationResult, build_regressor
from hybrid_felan.calibration.identifiability import analyse
from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.true_robot import Payload, PerturbationBounds, make_true_robot, true_robot_from_dataset
from hybrid_felan.tools.cli import main

# the only departure from CAD: a 1 kg payload on the gripper (the arm's last body); legs and trunk stay CAD
PAYLOAD = Payload("gripperStator", 1.0, (0.02, 0.0, 0.05))
SIMULATE = ["simulate", "--robot", "b1_z1", "--scenario", "contact", "--duration", "2", "--seed", "0",
            "--perturb", "0", "--perturb-com", "0", "--payload-mass", "1.0", "--payload-frame", "gripperStator",
            "--payload-com", "0.02", "0", "0.05", "--no-progress"]
ARM_ROWS = np.arange(18, 24)


@pytest.fixture(scope="module")
def cad():
    return RobotModel.from_name("b1_z1")


@pytest.fixture(scope="module")
def truth(cad):
    """The true robot built independently of the simulator's record of it."""
    return make_true_robot(cad, seed=0, bounds=PerturbationBounds(0, 0, 0), payload=PAYLOAD)


@pytest.fixture(scope="module")
def contact_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "b1_z1_contact.npz"
    assert main([*SIMULATE, "--out", str(path)]) == 0
    return path


def _calibrate(data: str, out, capsys, *free) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(["calibrate", "--robot", "b1_z1", "--data", str(data), *[f"--free={f}" for f in free],
               "--out", str(out)])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def _base_parameter_error(cad, truth, result, data) -> float:
    """Relative error of the identified inertial base parameters, the truth regrouped the same way."""
    reg = build_regressor(cad, data, result.free, result.prior)
    ident = analyse(reg.A, reg.names)
    theta_true = result.layout.full_vector(truth.true_parameters(), None, truth.coulomb, truth.viscous)
    inertial = np.array([not n.startswith(("coulomb", "viscous", "offset")) for n in ident.base.names])
    beta_true = ident.base(theta_true[result.free_indices])[inertial]
    beta = ident.base(result.theta[result.free_indices])[inertial]
    return float(np.linalg.norm(beta - beta_true) / np.linalg.norm(beta_true))


def test_contact_data_calibrates_the_arm_chain(contact_data, cad, truth, tmp_path, capsys):
    rc, out, err = _calibrate(contact_data, tmp_path / "cal", capsys, "chain:arm")
    assert rc == 0, err
    assert "all 24 rows used" in out and "Σ J_cᵀ f_c (4 contact frames" in out
    result = CalibrationResult.load(tmp_path / "cal" / "calibration.json")
    assert result.certificate.consistent and result.rows_used == tuple(range(24))
    # with the base rows, the arm chain's mass and first moment are identified (flags) and recovered
    assert result.flag("chain:arm.mass").identified and result.flag("chain:arm.first_moment").identified
    q0 = cad.neutral()
    true_arm, arm, cad_arm = (m.chain_inertia(q0)["arm"] for m in (truth.robot, result, cad))
    assert abs(float(arm.mass) - float(true_arm.mass)) < 1e-3  # kg, of 5.75 (CAD is off by the 1 kg payload)
    # the printed and saved chain mass is that sum (Pinocchio's composite inertia), with its std
    (saved,) = [c for c in json.loads((tmp_path / "cal" / "calibration.json").read_text())["chains"]
                if c["chain"] == "arm"]
    assert saved["mass"] == pytest.approx(float(arm.mass), rel=1e-9) and saved["mass_identified"]
    assert 0 < saved["mass_std"] < 1e-3 and re.search(rf"arm +{saved['mass']:.4f} ± ", out)
    np.testing.assert_allclose(arm.first_moment, true_arm.first_moment, atol=1e-3)  # kg·m
    assert np.abs(cad_arm.first_moment - true_arm.first_moment).max() > 0.1
    data = TrajectoryDataset.load(contact_data)
    assert _base_parameter_error(cad, truth, result, data) < 1e-2


def test_without_foot_forces_only_the_arm_rows_are_used(contact_data, cad, truth, tmp_path, capsys):
    data = TrajectoryDataset.load(contact_data)
    drop = ("contact_moment", "contact_point", "contact_state", "push", "push_force")
    blind = dataclasses.replace(data, contact_forces={}, extras={k: v for k, v in data.extras.items() if k not in drop})
    path = blind.save(tmp_path / "no_forces.npz")
    rc, out, err = _calibrate(path, tmp_path / "cal", capsys, "chain:arm")
    assert rc == 0, err
    assert "rows 18-23 of 24 used" in out
    assert "no contact forces in the data set: only rows 18-23 (chain 'arm') that no contact reaches" in out
    result = CalibrationResult.load(tmp_path / "cal" / "calibration.json")
    assert result.rows_used == tuple(ARM_ROWS) and result.certificate.consistent
    assert np.isnan(result.fit_rmse[:18]).all() and np.isfinite(result.fit_rmse[18:]).all()
    # only the arm joints' friction is freed: the legs' torques are not in the equations
    assert all(n.split(".")[1] in cad.chain("arm").joint_names for n in np.array(result.layout.names)[
        result.free_indices] if n.startswith(("coulomb", "viscous", "offset")))
    # the arm's rows alone cannot weigh the chain (its first body's mass sits on joint 1's axis): flagged so
    assert not result.flag("chain:arm.mass").identified and "chain:arm.mass" in out
    # what they can identify, they recover: the base parameters, hence the arm's torques (looser: 1e-2 relative)
    assert _base_parameter_error(cad, truth, result, blind) < 1e-2
    torque_true = truth.generalized_forces(data.q, data.v, data.a)[:, ARM_ROWS]
    rms = np.sqrt(np.mean((result.inverse_dynamics(data.q, data.v, data.a)[:, ARM_ROWS] - torque_true) ** 2))
    rms_cad = np.sqrt(np.mean((cad.rnea(data.q, data.v, data.a)[:, ARM_ROWS] - torque_true) ** 2))
    assert rms < 1e-2 and rms_cad > 1.0  # N·m


def test_freeing_what_no_known_row_sees_is_an_error(contact_data, tmp_path, capsys):
    data = TrajectoryDataset.load(contact_data)
    blind = dataclasses.replace(data, contact_forces={}, extras={})
    path = blind.save(tmp_path / "no_forces.npz")
    rc, _, err = _calibrate(path, tmp_path / "cal", capsys, "chain:arm", "bodies:root_joint")
    assert rc == 2
    assert "root_joint (chain 'base')" in err and "only rows 18-23 (chain 'arm')" in err


# ---------------------------------------------------------------------- from a b1 calibration to a b1_z1 one
# The legs are one design: the same robot seed draws the same leg perturbation on both robots (their bodies come
# first, in the same order); the b1_z1 also has its arm perturbed; both trunks stay CAD.
LEGS = "chain:FL,FR,RL,RR"
TRUTH = ["--scenario", "contact", "--duration", "2", "--robot-seed", "3", "--perturb", "0.2", "--perturb-com", "0.01",
         "--no-progress"]


@pytest.fixture(scope="module")
def b1_run(tmp_path_factory):
    """``simulate`` a b1 and a b1_z1, then calibrate the b1's legs from its contact data (with foot forces)."""
    d = tmp_path_factory.mktemp("b1_run")
    assert main(["simulate", "--robot", "b1", *TRUTH, "--seed", "1", "--perturb-only", LEGS,
                 "--out", str(d / "b1.npz")]) == 0
    assert main(["simulate", "--robot", "b1_z1", *TRUTH, "--seed", "2", "--perturb-only", LEGS,
                 "--perturb-only", "chain:arm", "--out", str(d / "b1_z1.npz")]) == 0
    assert main(["calibrate", "--robot", "b1", "--data", str(d / "b1.npz"), "--free", LEGS,
                 "--out", str(d / "b1_cal")]) == 0
    return d


def test_perturb_only_is_recorded_in_the_truth(b1_run, cad):
    true = true_robot_from_dataset(b1_run / "b1_z1.npz")
    arm = cad.chain("arm").joint_names
    legs = tuple(n for c in ("FL", "FR", "RL", "RR") for n in cad.chain(c).joint_names)
    assert true.spec.perturb_bodies == legs + arm
    changed = ~np.all(np.isclose(true.true_parameters(), cad.inertial_parameters(), rtol=0, atol=1e-12), axis=1)
    assert dict(zip(cad.body_names, changed)) == {b: b != "root_joint" for b in cad.body_names}
    b1 = true_robot_from_dataset(b1_run / "b1.npz")
    np.testing.assert_allclose(b1.true_parameters()[1:], true.true_parameters()[1:13], rtol=1e-12, atol=1e-15)  # same legs
    rc = main(["simulate", "--robot", "b1", *TRUTH, "--perturb-only", "payload", "--out", str(b1_run / "x.npz")])
    assert rc == 2 and not (b1_run / "x.npz").exists()


def _arm_truth(path) -> float:
    true = true_robot_from_dataset(path)  # the truth as the data set records it
    return float(true.true_parameters()[list(true.robot.chain("arm").body_indices), 0].sum())


def test_b1_z1_arm_from_a_b1_calibration(b1_run, tmp_path, capsys):
    data = b1_run / "b1_z1.npz"
    prior = b1_run / "b1_cal" / "calibration.json"
    before = hashlib.sha256(prior.read_bytes()).hexdigest()
    capsys.readouterr()
    rc = main(["calibrate", "--robot", "b1_z1", "--data", str(data), "--prior", str(prior), "--free", "chain:arm",
               "--out", str(tmp_path / "cal")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "prior: 12 bodies from the calibration of 'b1'" in out
    assert re.search(r"arm +\d+\.\d+ ± [0-9.e-]+ +identified", out)
    assert "only the sum: joint1, joint2, joint3, joint4, joint5, joint6 not separately identified" in out
    saved = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    (arm,) = [c for c in saved["chains"] if c["chain"] == "arm"]
    truth = _arm_truth(data)
    # measured: 4.606227 ± 1.6e-6 kg against the truth's 4.606228 (CAD 4.7485); the legs came from the b1
    assert arm["mass_identified"] and abs(arm["mass"] - truth) < 1e-3 and arm["mass_std"] < 1e-3
    assert saved["prior_source"].startswith("12 bodies from the calibration of 'b1'")
    assert hashlib.sha256(prior.read_bytes()).hexdigest() == before
    # the same run on CAD legs: the legs' mass error lands on the arm (measured 3.2009 ± 0.0047 kg)
    assert main(["calibrate", "--robot", "b1_z1", "--data", str(data), "--free", "chain:arm",
                 "--out", str(tmp_path / "cad")]) == 0
    (cad_arm,) = [c for c in json.loads((tmp_path / "cad" / "calibration.json").read_text())["chains"]
                  if c["chain"] == "arm"]
    assert abs(cad_arm["mass"] - truth) > 0.3


def test_b1_z1_arm_without_foot_forces_says_the_mass_is_not_identified(b1_run, cad, tmp_path, capsys):
    data = TrajectoryDataset.load(b1_run / "b1_z1.npz")
    drop = ("contact_moment", "contact_point", "contact_state", "push", "push_force")
    blind = dataclasses.replace(data, contact_forces={}, extras={k: v for k, v in data.extras.items() if k not in drop})
    path = blind.save(tmp_path / "no_forces.npz")
    capsys.readouterr()
    rc = main(["calibrate", "--robot", "b1_z1", "--data", str(path), "--prior",
               str(b1_run / "b1_cal" / "calibration.json"), "--free", "chain:arm", "--out", str(tmp_path / "cal")])
    out = capsys.readouterr().out
    assert rc == 0  # the arm's rows cannot weigh the arm at all: not asked of these data, but said plainly
    assert "rows 18-23 of 24 used" in out and re.search(r"arm +\d+\.\d+ +NOT identified", out)
    (arm,) = json.loads((tmp_path / "cal" / "calibration.json").read_text())["chains"]
    assert not arm["mass_identified"] and arm["mass_std"] is None and len(arm["not_separately_identified"]) == 6
    # what the arm's rows do identify they recover: the arm's torques
    true = true_robot_from_dataset(data)
    result = CalibrationResult.load(tmp_path / "cal" / "calibration.json", robot=cad)
    torque_true = true.generalized_forces(data.q, data.v, data.a)[:, ARM_ROWS]
    rms = np.sqrt(np.mean((result.inverse_dynamics(data.q, data.v, data.a)[:, ARM_ROWS] - torque_true) ** 2))
    assert rms < 1e-2  # N·m (measured below 1e-3)


def test_a_prior_that_shares_nothing_or_moved_joints_is_refused(b1_run, tmp_path, capsys):
    data = b1_run / "b1_z1.npz"
    cal = json.loads((b1_run / "b1_cal" / "calibration.json").read_text())
    moved = dict(cal, joint_fingerprints={**cal["joint_fingerprints"], "FL_thigh_joint": "0" * 16})
    (tmp_path / "moved.json").write_text(json.dumps(moved))
    renamed = dict(cal, layout={**cal["layout"], "body_names": [f"x_{b}" for b in cal["layout"]["body_names"]]})
    (tmp_path / "renamed.json").write_text(json.dumps(renamed))
    for prior, message in (("moved.json", "both have bodies FL_thigh_joint but at another place in their kinematic "
                                          "trees"),
                           ("renamed.json", "calibration of 'b1' shares no body (joint name) with robot 'b1_z1'")):
        capsys.readouterr()
        rc = main(["calibrate", "--robot", "b1_z1", "--data", str(data), "--prior", str(tmp_path / prior),
                   "--free", "chain:arm", "--out", str(tmp_path / "cal")])
        err = capsys.readouterr().err
        assert rc == 2 and message in err, err
        assert not (tmp_path / "cal").exists()
