"""The learned-versus-CAD job end to end, as a user types it (issue 10): ``simulate`` a perturbed Panda (train and
test runs of one true robot) -> ``train`` a tiny hybrid -> ``evaluate`` it on the test run against the test run's
own truth -> ``calibrate --free all`` -> ``compare`` CAD, identified, truth and learned.

Each command reads what the one before wrote; the values are checked against what the test rebuilds itself: the
true robot from the spec the data set carries (``TrueRobotSpec.build``), the model loaded back by
``hybrid_felan.models.load``, the identified robot's torques, CAD from the catalogue.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from _model_data import one_torch_thread  # noqa: F401 (autouse fixture)
from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.robots import RobotModel
from hybrid_felan.tools.cli import main

ROBOT_SEED = 7  # one true robot (CAD ± 10 %) for the train and the test run


@pytest.fixture(scope="module", autouse=True)
def present_commands():
    """The entry point with the subcommands this job uses (independent of others being written)."""
    import hybrid_felan.tools.cli as cli

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cli, "COMMANDS", {k: cli.COMMANDS[k] for k in
                                     ("simulate", "train", "evaluate", "calibrate", "compare")})
        yield


def digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    """Run the five commands once; return the folder and the input hashes taken before each reader ran."""
    tmp = tmp_path_factory.mktemp("learned_vs_cad")
    for name, seed, n, k in (("train", 1, 400, 2), ("test", 2, 200, 1)):
        assert main(["simulate", "--robot", "panda", "--scenario", "excitation", "--samples", str(n),
                     "--trajectories", str(k), "--seed", str(seed), "--robot-seed", str(ROBOT_SEED),
                     "--no-progress", "--out", str(tmp / f"{name}.npz")]) == 0
    hashes = {p: digest(tmp / p) for p in ("train.npz", "test.npz")}
    (tmp / "cfg.json").write_text(json.dumps({
        # two trajectories: the default holdout (a quarter) keeps both for training
        "model": {"family": "hybrid", "settings": {"width": 8, "lm_iterations": 8}},
        "robot": "panda",
        "data": {"train": ["train.npz"], "val": None}, "training": {"epochs": 3, "batch_size": 200, "lr": 1e-2},
        "output": "run"}))
    assert main(["train", "--config", str(tmp / "cfg.json"), "--no-progress"]) == 0
    model_hashes = {p.name: digest(p) for p in (tmp / "run" / "model").iterdir()}
    assert main(["evaluate", "--model", str(tmp / "run"), "--data", str(tmp / "test.npz"),
                 "--true", str(tmp / "test.npz")]) == 0
    assert main(["calibrate", "--robot", "panda", "--data", str(tmp / "train.npz"), "--free", "all",
                 "--out", str(tmp / "cal")]) == 0
    cal_hash = digest(tmp / "cal" / "calibration.json")
    assert main(["compare", "--robot", "panda", "--calibration", str(tmp / "cal" / "calibration.json"),
                 "--model", str(tmp / "run"), "--true", str(tmp / "test.npz"), "--out", str(tmp / "cmp")]) == 0
    return {"dir": tmp, "hashes": hashes, "model_hashes": model_hashes, "cal_hash": cal_hash}


@pytest.fixture(scope="module")
def truth(job):
    """The true robot rebuilt here from the spec the test run carries (not by the commands' loaders)."""
    from hybrid_felan.sim.true_robot import TrueRobotSpec

    spec = TrajectoryDataset.load(job["dir"] / "test.npz").metadata["true_robot_spec"]
    assert spec["seed"] == ROBOT_SEED and spec["bounds"]["mass"] == pytest.approx(0.1)
    return TrueRobotSpec.from_dict(spec).build()


def test_every_command_reads_what_the_previous_one_wrote_and_leaves_it_alone(job):
    d = job["dir"]
    assert {p: digest(d / p) for p in job["hashes"]} == job["hashes"]  # read by train, evaluate, calibrate, compare
    assert {p.name: digest(p) for p in (d / "run" / "model").iterdir()} == job["model_hashes"]
    assert digest(d / "cal" / "calibration.json") == job["cal_hash"]
    metrics = json.loads((d / "run" / "metrics_test.json").read_text())
    assert metrics["data"] == str(d / "test.npz") and metrics["true_robot"]["source"] == str(d / "test.npz")
    report = json.loads((d / "cmp" / "comparison.json").read_text())
    assert report["columns"] == ["cad", "identified", "truth", "learned"] and report["learned_model"] == "hybrid"
    for name in ("comparison.md", "bodies.png", "chains.png"):
        assert (d / "cmp" / name).stat().st_size > 0


def test_the_four_columns_hold_sensible_values(job, truth):
    """Measured (seed 7): CAD arm mass 16.822 kg, truth 16.496 kg (CAD +1.98 %), learned 16.876 kg (+2.3 %),
    identified 15.02 kg (-8.9 %: with every body free a fixed-base arm's total mass is not identifiable, and
    the report says so). Asserted: CAD and truth exactly, the learned mass within 6 %, the identified masses
    inside the default bounds, and the identified robot predicting the unseen test run's noiseless torques
    better than CAD on every joint (measured mean nMSE 0.0146, worst joint 7 at 0.099; CAD's 8.8 and 56)."""
    d = job["dir"]
    from hybrid_felan.models import load

    report = json.loads((d / "cmp" / "comparison.json").read_text())
    (arm,) = report["chains"]
    values = {k: v["mass"] for k, v in arm["values"].items()}
    cad = RobotModel.from_name("panda")
    assert values["cad"] == pytest.approx(cad.total_mass, rel=1e-12)
    assert values["truth"] == pytest.approx(truth.robot.total_mass, rel=1e-12)
    assert abs(values["truth"] / values["cad"] - 1) > 0.005  # the truth is perturbed: the comparison can tell
    model = load(d / "run" / "model")
    learned_mass = float(np.ravel(model.chain_inertia(cad.neutral())["arm"].mass)[0])
    assert values["learned"] == pytest.approx(learned_mass, rel=1e-12)
    assert abs(values["learned"] / values["truth"] - 1) < 0.06
    assert arm["error_reference"] == "truth"
    assert arm["errors"]["cad"]["mass"] == pytest.approx(abs(values["cad"] / values["truth"] - 1), rel=1e-9)
    # the identified robot: masses inside the default bounds (0.5-2x CAD), torques that fit the unseen test run
    cal = json.loads((d / "cal" / "calibration.json").read_text())
    assert cal["certificate"]["certified"] is True
    from hybrid_felan.calibration import CalibrationResult

    result = CalibrationResult.load(d / "cal" / "calibration.json", robot=cad)
    masses = result.robot_model(cad).inertial_parameters()[:, 0]
    ratio = masses / cad.inertial_parameters()[:, 0]
    assert np.all((ratio > 0.5 - 1e-6) & (ratio < 2 + 1e-6)), ratio
    assert values["identified"] == pytest.approx(masses.sum(), rel=1e-9)
    test = TrajectoryDataset.load(d / "test.npz")
    clean = test.extras["tau_noiseless"]

    def nmse(tau_hat):
        return np.mean((clean - tau_hat) ** 2, axis=0) / np.var(clean, axis=0)

    identified, nominal = nmse(result.predict(cad, test.q, test.v, test.a)), nmse(cad.rnea(test.q, test.v, test.a))
    assert np.all(identified < nominal) and identified.mean() < 0.05 and identified.mean() < 0.01 * nominal.mean(), \
        (identified, nominal)
    assert "not identified" in (d / "cmp" / "comparison.md").read_text()


def test_evaluate_metrics_agree_with_the_model_and_the_comparison(job, truth):
    """evaluate's nMSE is numpy's on the loaded model's predictions; its chain masses are compare's."""
    d = job["dir"]
    from hybrid_felan.models import load

    metrics = json.loads((d / "run" / "metrics_test.json").read_text())
    test = TrajectoryDataset.load(d / "test.npz")
    pred = load(d / "run" / "model").predict(test.q, test.v, test.a)
    manual = np.mean((test.tau - pred) ** 2, axis=0) / np.var(test.tau, axis=0)
    np.testing.assert_allclose(metrics["nmse_per_joint"], manual, rtol=1e-9)
    assert metrics["nmse_mean"] == pytest.approx(manual.mean(), rel=1e-9) and metrics["nmse_mean"] < 1
    assert metrics["worse_than_mean"] is False
    report = json.loads((d / "cmp" / "comparison.json").read_text())
    (arm,) = report["chains"]
    assert metrics["chain_mass"]["true"]["arm"] == pytest.approx(arm["values"]["truth"]["mass"], rel=1e-12)
    assert metrics["chain_mass"]["estimated"]["arm"] == pytest.approx(arm["values"]["learned"]["mass"], rel=1e-12)
    assert metrics["chain_mass"]["arm"] == pytest.approx(abs(arm["values"]["learned"]["mass"]
                                                             - truth.robot.total_mass), rel=1e-9)
    # the truth carries no friction: the friction terms' nMSE is reported as not computable, with the reason
    reason = metrics["not_computable"]["decomposition.friction.nmse_per_joint.panda_joint1"]
    assert "does not vary over the 200 samples" in reason
    assert metrics["decomposition"]["friction"]["nmse_per_joint"][0] == {"not_computable": reason}
