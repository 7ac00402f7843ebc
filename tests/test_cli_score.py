"""``hybrid-felan score``: a calibration on test data beside CAD, from a CSV through import, split and calibrate;
the worse-than-the-mean warning; a floating base scored on the rows its calibration used; bad input."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.true_robot import Payload, PerturbationBounds, make_true_robot
from hybrid_felan.tools.cli import main

from conftest import digest_files as _digest, run_cli as _run

SIM = ["simulate", "--robot", "panda", "--scenario", "excitation", "--trajectories", "1", "--samples", "3000",
       "--dt", "0.01", "--perturb", "0", "--perturb-com", "0", "--no-progress"]
PAYLOAD = ["--payload-mass", "1.5", "--payload-com", "0.01", "0.02", "0.05"]


def _nmse(tau, pred):
    return np.mean((tau - pred) ** 2, axis=0) / np.var(tau, axis=0)


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """simulate (1.5 kg payload, noisy torques) → CSV (columns by name, a column of something else) → import →
    split → calibrate --free payload; returns the folder."""
    d = tmp_path_factory.mktemp("chain")
    assert main([*SIM, *PAYLOAD, "--out", str(d / "sim.npz")]) == 0
    data = TrajectoryDataset.load(d / "sim.npz")
    names = ["stamp", "temperature", *[f"torque{j}" for j in range(1, 8)], *[f"angle{j}" for j in range(1, 8)]]
    with open(d / "log.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for i in range(len(data)):
            w.writerow([repr(float(data.t[i])), "21.5", *map(repr, data.tau[i].tolist()), *map(repr, data.q[i].tolist())])
    steps = [
        ["import", "--csv", d / "log.csv", "--robot", "panda", "--map", "q=angle1..angle7", "--map",
         "tau=torque1..torque7", "--time-column", "stamp", "--cutoff-hz", "1", "--out", d / "imported.npz"],
        ["split", "--data", d / "imported.npz", "--train-fraction", "0.6", "--out-train", d / "train.npz",
         "--out-test", d / "test.npz"],
        ["calibrate", "--robot", "panda", "--data", d / "train.npz", "--free", "payload", "--out", d / "cal"],
    ]
    for step in steps:
        assert main([str(a) for a in step]) == 0, step[0]
    return d


def test_score_payload_from_csv(chain, capsys):
    """Calibrated far below CAD (measured mean nMSE 0.036 against CAD's 683: on this slow excitation the payload's
    gravity dwarfs the torques' variation, and the 0.01 N·m torque noise is the floor on joints 1 and 7, 0.09 and
    0.14); CAD's column equals nMSE computed with Pinocchio's own ``rnea``."""
    cal = chain / "cal" / "calibration.json"
    before = _digest([cal, chain / "test.npz"])
    rc, stdout, err = _run(["score", "--calibration", cal, "--data", chain / "test.npz"], capsys)
    assert rc == 0, err
    assert "WARNING" not in err and "panda_joint7" in stdout and "mean (joints)" in stdout
    scores = json.loads((chain / "cal" / "scores_test.json").read_text())
    assert scores["rows"] == list(range(7)) and scores["row_names"][0] == "panda_joint1"
    assert scores["calibrated"]["nmse_mean"] < 0.05
    assert scores["calibrated"]["nmse_mean"] < 1e-3 * scores["cad"]["nmse_mean"]
    test = TrajectoryDataset.load(chain / "test.npz")
    model = RobotModel.from_name("panda").model
    rnea = np.stack([pin.rnea(model, model.createData(), q, v, a) for q, v, a in zip(test.q, test.v, test.a)])
    np.testing.assert_allclose(scores["cad"]["nmse_per_joint"], _nmse(test.tau, rnea), rtol=1e-9)
    np.testing.assert_allclose(scores["cad"]["rmse_per_joint"], np.sqrt(np.mean((test.tau - rnea) ** 2, axis=0)),
                               rtol=1e-9)
    assert json.loads(cal.read_text())["payload"]["mass"] == pytest.approx(1.5, abs=0.02)
    assert _digest([cal, chain / "test.npz"]) == before
    rc, _, err = _run(["score", "--calibration", cal, "--data", chain / "test.npz"], capsys)
    assert rc == 2 and "exists: choose another --out or pass --force" in err


def test_worse_than_mean_warns_and_strict_exits_2(chain, tmp_path, capsys):
    """The payload calibration on a run without the payload predicts worse than the mean: a warning, the JSON
    says so, exit 0; with --strict exit 2 (train's convention)."""
    assert main([*SIM, "--out", str(tmp_path / "bare.npz")]) == 0
    cal = chain / "cal" / "calibration.json"
    out = tmp_path / "s.json"
    rc, _, err = _run(["score", "--calibration", cal, "--data", tmp_path / "bare.npz", "--out", out], capsys)
    assert rc == 0
    assert re.search(r"hybrid-felan score: WARNING: the calibration predicts worse than the mean torque: mean "
                     r"nMSE [\d.e+]+ >= 1", err), err
    report = json.loads(out.read_text())
    assert report["worse_than_mean"] is True and report["calibrated"]["nmse_mean"] >= 1
    rc, _, err = _run(["score", "--calibration", cal, "--data", tmp_path / "bare.npz", "--out", out, "--force",
                       "--strict"], capsys)
    assert rc == 2 and "WARNING" in err


def test_floating_base_scores_the_rows_the_calibration_used(tmp_path, capsys):
    """b1_z1 without foot forces: calibrate fits the arm's rows 18-23 only, and score scores those rows only."""
    cad = RobotModel.from_name("b1_z1")
    true = make_true_robot(cad, seed=0, bounds=PerturbationBounds(0, 0, 0),
                           payload=Payload("gripperStator", 1.0, (0.02, 0.0, 0.05)))
    rng = np.random.default_rng(0)
    n = 400
    q = np.tile(pin.neutral(cad.model), (n, 1))
    q[:, 7:] += 0.3 * rng.standard_normal((n, cad.nv - 6))
    quat = rng.standard_normal((n, 4)) * [0.1, 0.1, 0.1, 1.0]
    q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    v, a = rng.standard_normal((n, cad.nv)), rng.standard_normal((n, cad.nv))
    tau = true.robot.rnea(q, v, a)
    for k, (lo, hi) in enumerate(((0, 300), (300, 400))):
        TrajectoryDataset(t=np.arange(hi - lo) * 0.01, q=q[lo:hi], v=v[lo:hi], a=a[lo:hi], tau=tau[lo:hi],
                          robot="b1_z1").save(tmp_path / f"{('train', 'test')[k]}.npz")
    assert main(["calibrate", "--robot", "b1_z1", "--data", str(tmp_path / "train.npz"), "--free", "payload",
                 "--payload-frame", "gripperStator", "--out", str(tmp_path / "cal")]) == 0
    rc, stdout, err = _run(["score", "--calibration", tmp_path / "cal" / "calibration.json", "--data",
                            tmp_path / "test.npz"], capsys)
    assert rc == 0, err
    scores = json.loads((tmp_path / "cal" / "scores_test.json").read_text())
    assert scores["rows"] == list(range(18, 24))
    assert scores["row_names"] == list(cad.joint_names[12:])
    assert "base_fx" not in stdout and "FL_hip_joint" not in stdout
    assert scores["calibrated"]["nmse_mean"] < 1e-6 < scores["cad"]["nmse_mean"]


def _bad_inputs(chain: Path, tmp: Path) -> dict:
    test = TrajectoryDataset.load(chain / "test.npz")
    z1 = RobotModel.from_name("z1")
    m = 50
    TrajectoryDataset(t=np.arange(m) * 0.01, q=np.zeros((m, z1.nq)), v=np.zeros((m, z1.nv)), a=np.zeros((m, z1.nv)),
                      tau=np.zeros((m, z1.nv)), robot="z1").save(tmp / "z1.npz")
    import dataclasses
    dataclasses.replace(test, metadata={**test.metadata, "robot_fingerprint": "0123456789abcdef"}).save(tmp / "fp.npz")
    dataclasses.replace(test, tau=np.ones_like(test.tau)).save(tmp / "still.npz")
    (tmp / "broken.json").write_text("{not json")
    (tmp / "other.json").write_text(json.dumps({"format": "something else"}))
    cal = chain / "cal" / "calibration.json"
    return {
        "other-robot": ([cal, tmp / "z1.npz"], r"data set .*z1\.npz is of robot 'z1'; the calibration .* is of 'panda'"),
        "fingerprint": ([cal, tmp / "fp.npz"], r"fp\.npz was recorded on a robot with kinematic fingerprint "
                                                r"0123456789abcdef; robot 'panda'"),
        "constant-torque": ([cal, tmp / "still.npz"], r"does not vary on any scored row .*: the nMSE is undefined"),
        "not-json": ([tmp / "broken.json", chain / "test.npz"], r"broken\.json"),
        "not-a-calibration": ([tmp / "other.json", chain / "test.npz"], r"not a calibration result"),
        "missing-calibration": ([tmp / "none.json", chain / "test.npz"], r"calibration result not found: .*none\.json"),
        "missing-data": ([cal, tmp / "none.npz"], r"data file .*none\.npz does not exist"),
    }


def test_score_bad_input(chain, tmp_path, capsys):
    """One line naming the problem, exit 2, inputs byte-identical, no scores file written."""
    for case, ((cal, data), message) in _bad_inputs(chain, tmp_path).items():
        out = tmp_path / f"{case}.json"
        before = _digest([cal, data])
        rc, _, err = _run(["score", "--calibration", cal, "--data", data, "--out", out], capsys)
        assert rc == 2, case
        assert err.startswith("hybrid-felan score: error: ") and err.count("\n") == 1, (case, err)
        assert re.search(message, err), (case, err)
        assert _digest([cal, data]) == before and not out.exists(), case
    rc, _, err = _run(["score", "--calibration", chain / "cal" / "calibration.json", "--data", chain / "test.npz",
                       "--out", chain / "test.npz", "--force"], capsys)
    assert rc == 2 and "would overwrite its input" in err
