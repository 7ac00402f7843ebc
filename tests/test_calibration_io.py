"""Calibration: URDF round trip through Pinocchio, the comparison report, the calibrate / compare commands."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hybrid_felan.calibration import (
    compare, design_excitation, identify, load_learned_model, parse_free, sample_dataset,
    write_calibrated_urdf,
)
from hybrid_felan.errors import ConfigError
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.true_robot import Payload, PerturbationBounds, make_true_robot
from hybrid_felan.tools.cli import main

PAYLOAD = Payload("panda_link8", 1.2, (0.01, 0.02, 0.05))


@pytest.fixture(scope="module")
def panda_case():
    panda = RobotModel.from_name("panda")
    true = make_true_robot(panda, seed=7, bounds=PerturbationBounds(0, 0, 0), payload=PAYLOAD, coulomb=0.1, viscous=0.05)
    free = parse_free(panda, "payload", payload_frame="panda_link8")
    traj, _ = design_excitation(panda, free, seed=3, n_candidates=2)
    data = sample_dataset(true, traj, duration=8.0, rate=25.0, noise=0.01, seed=1)
    return panda, true, free, data


@pytest.mark.parametrize("payload_as", ["link", "merge"])
def test_urdf_round_trip_payload(panda_case, tmp_path, payload_as):
    panda, _, free, data = panda_case
    res = identify(panda, data, free)
    out = tmp_path / "panda_cal.urdf"
    write_calibrated_urdf(res, panda, out, payload_as=payload_as)
    back = RobotModel.from_urdf(out, floating_base=False, locked_joints=panda.locked_joints)
    np.testing.assert_allclose(back.inertial_parameters(), res.merged_parameters(), atol=1e-9, rtol=0)
    with pytest.raises(ConfigError, match="overwrite"):
        write_calibrated_urdf(res, panda, panda.urdf_path)


def test_urdf_round_trip_floating_base_bodies(tmp_path):
    b1 = RobotModel.from_name("b1")
    true = make_true_robot(b1, seed=2)
    free = parse_free(b1, ["chain:FL", "bodies:root_joint"], friction=False, offsets=False)
    traj, _ = design_excitation(b1, free, seed=0, n_candidates=1)
    data = sample_dataset(true, traj, duration=3.0, rate=20.0, noise=0.01, seed=0)
    res = identify(b1, data, free)
    out = tmp_path / "b1_cal.urdf"
    write_calibrated_urdf(res, b1, out)
    back = RobotModel.from_urdf(out, floating_base=True)
    np.testing.assert_allclose(back.inertial_parameters(), res.merged_parameters(), atol=1e-9, rtol=0)


def test_compare_report_with_truth_and_learned_stand_in(panda_case, tmp_path):
    panda, true, free, data = panda_case
    res = identify(panda, data, free)
    learned = make_true_robot(panda, seed=9).robot  # any Dynamics with chain_inertia stands in for a model
    rep = compare(panda, res, truth=true.true_parameters(), learned=learned, out=tmp_path)
    arm = rep.chains[0]
    # the independent composite mass: sum of the truth's body masses
    assert arm.value("truth").mass == pytest.approx(true.true_parameters()[:, 0].sum(), rel=1e-12)
    assert arm.errors["identified"].mass < 5e-3
    assert arm.value("learned").mass == pytest.approx(learned.total_mass, rel=1e-12)
    # the payload's carrier is not "frozen" alone: the data fixed its payload part
    assert res.payload is not None
    assert rep.bodies[res.payload_body].mass_source.endswith("+ payload (data)")
    assert arm.mass_source.endswith("+ payload (data)")
    for name in ("comparison.md", "comparison.json", "bodies.png", "chains.png"):
        assert (tmp_path / name).stat().st_size > 0


def test_calibrate_and_compare_commands(panda_case, tmp_path, capsys):
    panda, true, _, data = panda_case
    path = data.save(tmp_path / "data.npz")
    rc = main(["calibrate", "--robot", "panda", "--data", str(path), "--free", "payload",
               "--payload-frame", "panda_link8", "--out", str(tmp_path / "cal")])
    assert rc == 0
    result = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    assert result["certificate"]["consistent"]
    assert abs(result["payload"]["mass"] - PAYLOAD.mass) < 0.01 * PAYLOAD.mass
    assert (tmp_path / "cal" / "panda_calibrated.urdf").is_file()
    (tmp_path / "truth.json").write_text(json.dumps({"parameters": true.true_parameters().tolist()}))
    from hybrid_felan.models import NominalModel

    NominalModel(panda).fit(data).save(tmp_path / "learned")
    rc = main(["compare", "--robot", "panda", "--calibration", str(tmp_path / "cal" / "calibration.json"),
               "--true", str(tmp_path / "truth.json"), "--model", f"nominal:{tmp_path / 'learned'}",
               "--out", str(tmp_path / "cmp")])
    assert rc == 0
    assert (tmp_path / "cmp" / "chains.png").is_file()
    # bad inputs: data of another robot, unknown learned family
    rc = main(["calibrate", "--robot", "z1", "--data", str(path), "--free", "chain:arm", "--out", str(tmp_path / "x")])
    assert rc == 2
    assert "robot 'panda'" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="family"):
        load_learned_model(f"delan:{tmp_path / 'learned'}", panda)


def test_arm_on_quadruped_with_legs_from_b1_calibration():
    from hybrid_felan.calibration import calibrate_arm_on_quadruped, transfer_bodies

    b1, b1_z1 = RobotModel.from_name("b1"), RobotModel.from_name("b1_z1")
    true_b1 = make_true_robot(b1, seed=11, coulomb=0.1, viscous=0.02)
    free_b1 = parse_free(b1, "all")
    traj, _ = design_excitation(b1, free_b1, seed=2, n_candidates=1, base_frequency=0.2)
    legs = identify(b1, sample_dataset(true_b1, traj, duration=4.0, rate=25.0, noise=0.0, seed=0), free_b1)
    prior = transfer_bodies(legs, b1_z1)
    leg_rows = [b1_z1.body_names.index(n) for n in b1.body_names[1:]]
    np.testing.assert_array_equal(prior[leg_rows], legs.merged_parameters()[1:])
    np.testing.assert_array_equal(prior[0], b1_z1.inertial_parameters()[0])  # trunk stays CAD (mount differs)
    true = make_true_robot(b1_z1, seed=12, perturb_bodies=("root_joint",) + b1_z1.chain("arm").joint_names)
    traj2, _ = design_excitation(b1_z1, parse_free(b1_z1, "chain:arm"), seed=3, n_candidates=1, base_frequency=0.2)
    data = sample_dataset(true, traj2, duration=3.0, rate=25.0, noise=0.01, seed=1)
    res = calibrate_arm_on_quadruped(b1_z1, data, legs_from=legs)
    assert np.array_equal(res.parameters[leg_rows], prior[leg_rows])  # legs held bit-exactly
    assert res.certificate.consistent and not res.flag("chain:arm.mass").identified


def test_inconsistent_prior_warns(panda_case):
    from hybrid_felan.calibration import InconsistentPriorWarning

    panda, _, free, data = panda_case
    with pytest.warns(InconsistentPriorWarning, match="panda_joint1"):
        identify(panda, data, free)


def test_auto_weights_and_fit_rmse_match_the_noise():
    b1 = RobotModel.from_name("b1")
    payload = Payload("trunk", 4.0, (0.0, 0.02, 0.1))
    true = make_true_robot(b1, seed=5, bounds=PerturbationBounds(0, 0, 0), payload=payload)
    free = parse_free(b1, "payload", payload_frame="trunk")
    traj, _ = design_excitation(b1, free, seed=5, n_candidates=2, base_frequency=0.2)
    noise = np.r_[np.full(3, 0.5), np.full(3, 0.1), np.full(12, 0.01)]
    data = sample_dataset(true, traj, duration=8.0, rate=50.0, noise=noise, seed=5)
    res = identify(b1, data, free, weights="auto")
    np.testing.assert_allclose(res.fit_rmse, noise, rtol=0.2)  # the residual is the injected noise
    assert abs(res.payload[0] - payload.mass) < 0.01 * payload.mass
    assert res.flag("payload.mass").identified and res.certificate.consistent


def test_calibrate_command_with_an_earlier_calibration_as_prior(panda_case, tmp_path):
    panda, _, _, data = panda_case
    path = data.save(tmp_path / "data.npz")
    assert main(["calibrate", "--robot", "panda", "--data", str(path), "--free", "payload",
                 "--out", str(tmp_path / "first")]) == 0
    assert main(["calibrate", "--robot", "panda", "--data", str(path), "--free", "bodies:panda_joint6",
                 "--prior", str(tmp_path / "first" / "calibration.json"), "--out", str(tmp_path / "second")]) == 0
    second = json.loads((tmp_path / "second" / "calibration.json").read_text())
    first = json.loads((tmp_path / "first" / "calibration.json").read_text())
    # the payload of the first calibration is merged into the prior of body 7, held exactly
    assert second["bodies"][6]["parameters"] == first["bodies"][6]["merged_parameters"]


def test_an_unconverged_identification_is_not_certified_and_writes_nothing(panda_case, tmp_path, capsys,
                                                                           monkeypatch):
    """proxsuite capped at one iteration: the CLI says why, exits 2 and leaves no calibration behind; with
    --allow-unconverged it writes the result marked uncertified, with a warning."""
    from hybrid_felan.calibration import SolverSettings
    from hybrid_felan.qp import QPSettings

    monkeypatch.setattr(SolverSettings, "qp_settings", lambda self: QPSettings(max_iter=1, max_iter_in=1))
    _, _, _, data = panda_case
    path = data.save(tmp_path / "data.npz")
    before = path.read_bytes()
    args = ["calibrate", "--robot", "panda", "--data", str(path), "--free", "payload", "--payload-frame",
            "panda_link8", "--out", str(tmp_path / "cal")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "not certified (not converged" in err and "nothing written" in err
    assert not (tmp_path / "cal").exists() and path.read_bytes() == before
    with pytest.warns(UserWarning, match="UNCERTIFIED calibration"):
        assert main(args + ["--allow-unconverged"]) == 0
    cert = json.loads((tmp_path / "cal" / "calibration.json").read_text())["certificate"]
    assert cert["certified"] is False and cert["converged"] is False
