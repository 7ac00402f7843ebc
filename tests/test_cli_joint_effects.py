"""Joint effects from the command line: simulate a truth outside the rigid-body class, train the hybrid with its
per-joint heads on it, evaluate on an unseen motion; bad effects refused."""

import json

import numpy as np
import pytest

from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.sim.true_robot import true_robot_from_dataset
from hybrid_felan.tools.cli import main

from _model_data import one_torch_thread  # noqa: F401  (autouse fixture)


def _simulate(tmp, name, seed, n, k, *extra):
    return main(["simulate", "--robot", "panda", "--scenario", "excitation", "--samples", str(n), "--trajectories",
                 str(k), "--seed", str(seed), "--robot-seed", "3", "--dt", "0.06", "--set", "omega_f=0.2",
                 "--effect", "spring=[0, 12, 0, 6, 0, 0, 0]", "--effect", "cable=0.5", "--effect", "seed=4",
                 "--no-progress", "--out", str(tmp / f"{name}.npz"), *extra])


def test_simulate_train_evaluate_a_truth_with_springs(tmp_path):
    """The spec travels in the data set (the truth rebuilt has the same effects and reproduces the recorded torque
    term); a hybrid with the potential head, trained from the CLI on four trajectories, keeps the head and evaluates on
    an unseen motion at a test nMSE below 0.05 (measured 0.030), where its rigid part alone (the same config with the
    heads off) reaches 0.156 (measured); required: heads below a third of the rigid part's."""
    assert _simulate(tmp_path, "train", 1, 400, 4) == 0
    assert _simulate(tmp_path, "test", 2, 400, 1) == 0
    data = TrajectoryDataset.load(tmp_path / "train.npz")
    true = true_robot_from_dataset(data)
    assert true.effects.effects.spring == (0.0, 12.0, 0.0, 6.0, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(data.extras["joint_effects"], true.effects.torque(data.q, data.v), atol=1e-12)
    scores = {}
    for name, heads in (("heads", ["potential"]), ("rigid", [])):
        (tmp_path / f"{name}.json").write_text(json.dumps({
            "model": {"family": "hybrid", "settings": {"residual": False, "joint_heads": heads, "lm_iterations": 25, "parameter_prior": 0.1,
                                                        "com_lo": None, "com_hi": None}},
            "robot": "panda", "data": {"train": ["train.npz"], "val": None},
            "training": {"epochs": 1, "batch_size": 400}, "output": name}))
        assert main(["train", "--config", str(tmp_path / f"{name}.json"), "--no-progress"]) == 0
        assert main(["evaluate", "--model", str(tmp_path / name), "--data", str(tmp_path / "test.npz")]) == 0
        scores[name] = json.loads((tmp_path / name / "metrics_test.json").read_text())["nmse_mean"]
    state = json.loads((tmp_path / "heads" / "model" / "model.json").read_text())["state"]["selection"]
    assert state["selected"] and state["terms"]["potential"]["kept"]
    print(scores)
    assert scores["heads"] < 0.05 and scores["heads"] < scores["rigid"] / 3


@pytest.mark.parametrize("effect, match", [
    ("sprng=3", r"unknown keys \['sprng'\] in true_robot.effects; valid keys: spring"),
    ("spring=-3", "joint effect 'spring' must be finite and >= 0"),
    ("spring=[1, 2]", "'spring' has 2 values for a robot of 7 actuated joints"),
    ("delay", "--effect expects KEY=VALUE"),
])
def test_bad_effects_exit_2_and_write_nothing(tmp_path, capsys, effect, match):
    code = main(["simulate", "--robot", "panda", "--scenario", "excitation", "--samples", "20", "--effect", effect,
                 "--no-progress", "--out", str(tmp_path / "d.npz")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert __import__("re").search(match, err), err
    assert not list(tmp_path.iterdir())
