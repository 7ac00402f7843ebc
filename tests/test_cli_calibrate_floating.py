"""End to end, as a user types it: ``simulate --scenario contact`` on the B1 + Z1, then ``calibrate --free
chain:arm`` with the foot forces, and without them (only the arm's rows)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hybrid_felan.calibration import CalibrationResult, build_regressor
from hybrid_felan.calibration.identifiability import analyse
from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.true_robot import Payload, PerturbationBounds, make_true_robot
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
