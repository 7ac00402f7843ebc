"""The ``hybrid-felan`` command line: ``simulate`` and ``info``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.true_robot import PerturbationBounds, make_true_robot
from hybrid_felan.tools.cli import main

CHAIN_COUNTS = {"panda": 1, "z1": 1, "b1": 4, "b1_z1": 5, "go2": 4, "anymal": 4, "anymal_kinova": 5, "solo12": 4}


def test_simulate_excitation_panda(tmp_path, robots, capsys):
    out = tmp_path / "panda.npz"
    code = main(["simulate", "--robot", "panda", "--scenario", "excitation", "--samples", "60", "--seed", "4",
                 "--coulomb", "0.2", "--viscous", "0.05", "--set", "active_joints=3", "--no-progress",
                 "--out", str(out)])
    assert code == 0 and "wrote 60 samples" in capsys.readouterr().out
    data = TrajectoryDataset.load(out)
    data.check_robot(robots["panda"])
    meta = data.metadata["simulate"]
    assert meta["simulation"]["n_samples"] == 60 and meta["simulation"]["active_joints"] == 3
    assert meta["true_robot"]["coulomb"] == [0.2] * 7 and meta["true_robot"]["seed"] == 4
    # the recorded truth is what an independently built true robot of the same seed produces
    true = make_true_robot(robots["panda"], seed=4, bounds=PerturbationBounds(), coulomb=0.2, viscous=0.05)
    np.testing.assert_allclose(np.array(meta["true_robot"]["parameters"]), true.true_parameters(), rtol=0, atol=0)
    np.testing.assert_allclose(data.extras["tau_noiseless"], true.generalized_forces(data.q, data.v, data.a),
                               atol=1e-10)
    assert not data.v[:, 3:].any()


def test_simulate_free_floating_b1_with_config_file(tmp_path, robots):
    config = tmp_path / "cfg.json"
    config.write_text(json.dumps({
        "robot": "b1", "scenario": "free_floating",
        "true_robot": {"bounds": {"mass": 0.0, "inertia": 0.0}, "payload": {"frame": "trunk", "mass": 2.0, "com": [0.0, 0.0, 0.05]}},
        "simulation": {"duration": 0.5, "record_every": 5},
    }))
    out = tmp_path / "b1.npz"
    code = main(["simulate", "--config", str(config), "--duration", "0.1", "--perturb-com", "0.0",
                 "--no-progress", "--out", str(out)])
    assert code == 0
    data = TrajectoryDataset.load(out)
    data.check_robot(robots["b1"])
    assert len(data) == 20  # the flag's 0.1 s overrides the file's 0.5 s, recorded every 5 ms
    true = data.metadata["simulate"]["true_robot"]
    np.testing.assert_allclose(true["total_mass"], robots["b1"].total_mass + 2.0)
    assert not data.tau[:, :6].any()


@pytest.mark.parametrize("scenario, robot, flags, expected", [
    ("excitation", "panda", ["--duration", "2.0", "--dt", "0.05"], 40),
    ("free_floating", "b1", ["--samples", "7", "--set", "record_every=4"], 7),
])
def test_samples_and_duration_convert(tmp_path, scenario, robot, flags, expected):
    out = tmp_path / "s.npz"
    assert main(["simulate", "--robot", robot, "--scenario", scenario, *flags, "--no-progress", "--out", str(out)]) == 0
    assert len(TrajectoryDataset.load(out)) == expected


def test_simulate_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "x.npz"
    args = ["simulate", "--robot", "panda", "--scenario", "excitation", "--samples", "5", "--no-progress",
            "--out", str(out)]
    assert main(args) == 0
    first = TrajectoryDataset.load(out)
    assert main(args) == 2 and "--force" in capsys.readouterr().err
    assert main(args + ["--force", "--seed", "9"]) == 0
    assert not TrajectoryDataset.load(out).equals(first)


@pytest.mark.parametrize("argv, message", [
    (["--robot", "nobot", "--scenario", "excitation"], "valid robots: anymal, anymal_kinova, b1, b1_z1"),
    (["--robot", "panda", "--scenario", "walk"], "valid scenarios: contact, excitation, free_floating"),
    (["--robot", "panda", "--scenario", "free_floating"], "needs a floating-base robot"),
    (["--robot", "b1", "--scenario", "free_floating", "--samples", "3", "--duration", "1"], "not both"),
    (["--robot", "b1", "--scenario", "free_floating", "--set", "controller=walk"], "controller"),
    (["--robot", "panda", "--scenario", "excitation", "--set", "wobble=1"], "unknown keys ['wobble'] in ExcitationConfig"),
])
def test_simulate_errors(tmp_path, capsys, argv, message):
    assert main(["simulate", *argv, "--no-progress", "--out", str(tmp_path / "e.npz")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "e.npz").exists()


def test_simulate_unknown_config_key(tmp_path, capsys):
    config = tmp_path / "cfg.json"
    config.write_text(json.dumps({"robot": "panda", "scenario": "excitation", "true_robot": {"mass": 1}}))
    assert main(["simulate", "--config", str(config), "--out", str(tmp_path / "e.npz")]) == 2
    assert "unknown keys ['mass'] in true_robot" in capsys.readouterr().err
    config.write_text(json.dumps({"robots": "panda"}))
    assert main(["simulate", "--config", str(config), "--out", str(tmp_path / "e.npz")]) == 2
    assert "unknown keys ['robots'] in config" in capsys.readouterr().err


@pytest.mark.parametrize("name", sorted(CHAIN_COUNTS))
def test_info_every_catalogue_robot(name, robots, capsys):
    assert main(["info", name, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    chains = [c for c in info["chains"] if c["name"] != "base"]
    assert len(chains) == CHAIN_COUNTS[name]
    robot = robots[name]
    assert info["nv"] == robot.nv and info["n_actuated"] == sum(c["nv"] for c in chains)
    np.testing.assert_allclose(sum(c["mass"] for c in info["chains"]), robot.total_mass)
    assert set(RobotModel.available()) == set(CHAIN_COUNTS)
