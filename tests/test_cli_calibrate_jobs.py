"""The Panda payload job as a user types it (``simulate`` -> ``calibrate --free payload``), data that cannot
identify what was asked for (refused, or written with ``--allow-unidentified``), and the robot fingerprint a
calibration carries (checked when it is loaded for a robot, by ``--prior`` too)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import warnings

import numpy as np
import pytest

from hybrid_felan.calibration import CalibrationResult
from hybrid_felan.calibration.identification import UnfingerprintedWarning
from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.errors import ConfigError
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.true_robot import true_robot_from_dataset
from hybrid_felan.tools.cli import main

# the README's payload run, shorter (4 x 1000 samples instead of 4 x 2000)
SIMULATE = ["simulate", "--robot", "panda", "--scenario", "excitation", "--samples", "1000", "--trajectories", "4",
            "--perturb", "0", "--perturb-com", "0", "--payload-mass", "1.5", "--payload-com", "0.01", "0.02", "0.05",
            "--no-progress"]


@pytest.fixture(scope="module")
def moving(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "panda_payload.npz"
    assert main([*SIMULATE, "--out", str(path)]) == 0
    return path


@pytest.fixture(scope="module")
def motionless(moving):
    """The same true robot held still at the first pose: v = a = 0, the true gravity torque plus 0.01 N·m noise."""
    data = TrajectoryDataset.load(moving)
    true = true_robot_from_dataset(data)
    q = np.repeat(data.q[:1], len(data), axis=0)
    zero = np.zeros_like(data.v)
    tau = true.generalized_forces(q, zero, zero) + np.random.default_rng(0).normal(0.0, 0.01, data.tau.shape)
    return dataclasses.replace(data, q=q, v=zero, a=zero, tau=tau).save(moving.parent / "still.npz")


@pytest.fixture(scope="module")
def payload_cal(moving, tmp_path_factory):
    out = tmp_path_factory.mktemp("cal") / "panda_cal"
    assert main(["calibrate", "--robot", "panda", "--data", str(moving), "--free", "payload", "--out", str(out)]) == 0
    return out / "calibration.json"


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_payload_mass_and_com_from_the_cli(moving, payload_cal):
    truth = true_robot_from_dataset(moving).payload  # the data set's own record of its truth
    result = json.loads(payload_cal.read_text())
    p = result["payload"]
    # measured: 1.4995 kg, CoM within 0.1 mm (noise 0.01 N·m, 4000 samples)
    assert abs(p["mass"] - truth.mass) < 2e-3 * truth.mass
    assert np.abs(np.asarray(p["com"]) - truth.com).max() < 5e-4  # m
    # the payload was asked for and the data identify it: nothing unidentified, full structural rank
    assert result["unidentified_requested"] == []
    assert result["identifiability"]["rank"] == result["structure"]["rank"] == 31
    assert result["robot_fingerprint"] == RobotModel.from_name("panda").fingerprint()


def test_motionless_data_are_refused(motionless, tmp_path, capsys):
    before = _digest(motionless)
    out = tmp_path / "cal"
    capsys.readouterr()
    rc = main(["calibrate", "--robot", "panda", "--data", str(motionless), "--free", "payload", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    line = [x for x in err.splitlines() if x.startswith("hybrid-felan calibrate: error:")]
    assert len(line) == 1, err
    assert "the data do not identify the base parameters (rank 7 of the 31" in line[0]
    assert "payload.mass, payload.com, payload.inertia" in line[0]
    assert "the joints barely move (fastest joint speed 0 rad/s" in line[0] and "nothing written" in line[0]
    assert not out.exists() and _digest(motionless) == before


def test_motionless_data_with_allow_unidentified_write_and_warn(motionless, tmp_path, capsys):
    out = tmp_path / "cal"
    with pytest.warns(UserWarning, match=r"do NOT identify .*payload\.mass.*come from the prior \(CAD\)"):
        rc = main(["calibrate", "--robot", "panda", "--data", str(motionless), "--free", "payload",
                   "--allow-unidentified", "--out", str(out)])
    assert rc == 0
    saved = json.loads((out / "calibration.json").read_text())
    assert {"payload.mass", "payload.com", "payload.inertia"} <= set(saved["unidentified_requested"])
    flags = {q["name"]: q for q in saved["identifiability"]["quantities"]}
    assert flags["payload.mass"]["source"] == "prior"


def test_free_all_asks_for_the_base_parameters(moving, tmp_path, capsys):
    """--free all on a well-excited Panda passes although no single link mass is identifiable (the structure
    forbids it); a run where only joints 1-2 move is refused (rank 54 of 65 measured)."""
    data = TrajectoryDataset.load(moving)
    data = data.select(np.flatnonzero(data.trajectory == 0))  # one trajectory of 1000 samples: faster
    path = data.save(tmp_path / "one.npz")
    # log-Cholesky: 2 s; the LMI solver needs ~1e6 QP iterations (4 min) on this set with one BLAS thread
    fast = ["--method", "log_cholesky"]
    assert main(["calibrate", "--robot", "panda", "--data", str(path), "--free", "all", *fast, "--out",
                 str(tmp_path / "all")]) == 0
    result = CalibrationResult.load(tmp_path / "all" / "calibration.json")
    assert result.identifiability.rank == result.structural_rank == 65
    assert not result.flag("panda_joint2.mass").identified and "panda_joint2.mass" not in result.identifiable
    held = data.q.copy()
    held[:, 2:] = data.q[0, 2:]  # joints 3-7 held still: their v = a = 0; tau recomputed from the truth
    v, a = data.v.copy(), data.a.copy()
    v[:, 2:] = a[:, 2:] = 0.0
    tau = true_robot_from_dataset(data).generalized_forces(held, v, a)
    two = dataclasses.replace(data, q=held, v=v, a=a, tau=tau).save(tmp_path / "two.npz")
    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # CAD's inconsistent boxes
        rc = main(["calibrate", "--robot", "panda", "--data", str(two), "--free", "all", *fast, "--out",
                   str(tmp_path / "x")])
    assert rc == 2 and not (tmp_path / "x").exists()
    rank = re.search(r"do not identify the base parameters \(rank (\d+) of the 65 ", capsys.readouterr().err)
    assert rank and int(rank.group(1)) < 0.9 * 65


def test_calibration_records_and_checks_the_fingerprint(payload_cal, tmp_path):
    z1 = RobotModel.from_name("z1")
    with pytest.raises(ConfigError, match=r"calibration .*of robot 'panda'\) was recorded on a robot with kinematic "
                                          r"fingerprint [0-9a-f]{16}; robot 'z1' .* has "):
        CalibrationResult.load(payload_cal, robot=z1)
    # a file written before fingerprints: loads, with a warning
    old = json.loads(payload_cal.read_text())
    del old["robot_fingerprint"]
    (tmp_path / "old.json").write_text(json.dumps(old))
    with pytest.warns(UnfingerprintedWarning, match="records no kinematic fingerprint"):
        result = CalibrationResult.load(tmp_path / "old.json", robot=RobotModel.from_name("panda"))
    assert result.payload[0] == pytest.approx(old["payload"]["mass"], rel=1e-12)


def test_prior_of_another_tree_is_refused(moving, payload_cal, tmp_path, capsys):
    """A panda calibration whose recorded fingerprint is not the panda's (a renamed robot): --prior refuses it."""
    edited = json.loads(payload_cal.read_text())
    edited["robot_fingerprint"] = "0" * 16
    prior = tmp_path / "prior.json"
    prior.write_text(json.dumps(edited))
    before = _digest(prior), _digest(moving)
    capsys.readouterr()
    rc = main(["calibrate", "--robot", "panda", "--data", str(moving), "--free", "payload", "--prior", str(prior),
               "--out", str(tmp_path / "cal")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "error: calibration" in err and "was recorded on a robot with kinematic fingerprint 0000000000000000; robot 'panda'" in err
    assert not (tmp_path / "cal").exists() and (_digest(prior), _digest(moving)) == before
