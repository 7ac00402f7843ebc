"""``hybrid-felan train`` / ``evaluate``: configs, a stand-in learned family, metrics JSON next to the model."""

from __future__ import annotations

import json
import re
from collections import ChainMap
from pathlib import Path

import numpy as np
import pytest
import torch

import hybrid_felan.models.registry as registry
from _model_data import LearnedFriction
from hybrid_felan.data import CONTACT_FREE_KEY, TrajectoryDataset
from hybrid_felan.models import NominalModel, load
from hybrid_felan.models.training import TrainingConfig
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.true_robot import TrueRobotSpec, truth_metadata
from hybrid_felan.tools.cli import main

ROBOT = "panda"


@pytest.fixture(autouse=True)
def only_our_commands(monkeypatch):
    """The real ``hybrid-felan`` entry point with just these two subcommands (independent of the others')."""
    import hybrid_felan.tools.cli

    monkeypatch.setattr(hybrid_felan.tools.cli, "COMMANDS", {k: hybrid_felan.tools.cli.COMMANDS[k] for k in ("train", "evaluate")})


@pytest.fixture
def with_test_family(monkeypatch):
    """The registry with the stand-in family added (still lazy for the others)."""
    monkeypatch.setattr(registry, "MODELS", ChainMap({"test_friction": LearnedFriction}, registry.MODELS))


TRUE_SPEC = {"robot": ROBOT, "seed": 0, "bounds": {"mass": 0.0, "com": 0.0, "inertia": 0.0},
             "coulomb": [0.5, 0.4, 0.3, 0.3, 0.2, 0.2, 0.1], "viscous": [0.2, 0.2, 0.1, 0.1, 0.05, 0.05, 0.02]}


@pytest.fixture(scope="module")
def true_panda():
    # CAD bodies (zero perturbation): the only unknown is the friction, which the stand-in can recover
    return TrueRobotSpec.from_dict(TRUE_SPEC).build()


def write_data(path: Path, robot, n_traj: int, seed: int, n: int = 60) -> Path:
    """Random states; torques of the robot (a RobotModel or a TrueRobot with friction, recorded as the truth)."""
    rng = np.random.default_rng(seed)
    rm = getattr(robot, "robot", robot)
    q = rm.random_configurations(n * n_traj, rng)
    v = rng.uniform(-1, 1, (n * n_traj, rm.nv))
    a = rng.standard_normal((n * n_traj, rm.nv))
    tau = robot.generalized_forces(q, v, a) if hasattr(robot, "generalized_forces") else rm.rnea(q, v, a)
    t = np.tile(np.arange(n) * 0.01, n_traj)
    meta = {CONTACT_FREE_KEY: True, **(truth_metadata(robot) if hasattr(robot, "generalized_forces") else {})}
    return TrajectoryDataset(t=t, q=q, v=v, a=a, tau=tau, robot=rm.name, trajectory=np.repeat(np.arange(n_traj), n),
                             metadata=meta).save(path)


def training_dict(**over):
    d = TrainingConfig(epochs=150, batch_size=64, lr=0.05, seed=0).to_dict()
    d.update(over)
    return d


def write_config(tmp_path: Path, cfg: dict) -> Path:
    p = tmp_path / "cfg.json"
    p.write_text(json.dumps(cfg))
    return p


def test_nominal_family_train_and_evaluate(tmp_path, true_panda):
    train_file = write_data(tmp_path / "train.npz", true_panda, 2, seed=1)
    test_file = write_data(tmp_path / "test.npz", true_panda, 1, seed=2)
    cfg = {"model": {"family": "nominal", "settings": {}}, "robot": ROBOT,
           "data": {"train": ["train.npz"], "val": None}, "output": "out"}
    assert main(["train", "--config", str(write_config(tmp_path, cfg))]) == 0
    written = json.loads((tmp_path / "out" / "config.json").read_text())
    assert written["output"] == str(tmp_path / "out") and written["training"] is None
    assert written["model"]["settings"] == {"coulomb": None, "viscous": None, "fit_friction": False}
    assert main(["evaluate", "--model", str(tmp_path / "out"), "--data", str(test_file)]) == 0
    metrics = json.loads((tmp_path / "out" / "metrics_test.json").read_text())
    ds = TrajectoryDataset.load(test_file)
    pred = NominalModel(RobotModel.from_name(ROBOT)).fit(TrajectoryDataset.load(train_file)).predict(ds.q, ds.v, ds.a)
    manual = np.mean((ds.tau - pred) ** 2, axis=0) / np.var(ds.tau, axis=0)
    np.testing.assert_allclose(metrics["nmse_per_joint"], manual, rtol=1e-12)
    assert metrics["decomposition"] == {} and metrics["chain_mass"] is None
    assert isinstance(load(tmp_path / "out" / "model"), NominalModel)


def test_learned_family_recovers_friction_and_repeats_exactly(tmp_path, true_panda, with_test_family):
    write_data(tmp_path / "train.npz", true_panda, 4, seed=1)
    write_data(tmp_path / "val.npz", true_panda, 1, seed=3)
    test_file = write_data(tmp_path / "test.npz", true_panda, 1, seed=2)
    base = {"model": {"family": "test_friction", "settings": {"init": 0.0}}, "robot": ROBOT,
            "data": {"train": ["train.npz"], "val": ["val.npz"]}}
    for out in ("run_a", "run_b"):
        cfg = dict(base, training=training_dict(checkpoint_path=f"{out}/ckpt.pt", progress=True), output=out)
        assert main(["train", "--config", str(write_config(tmp_path, cfg))]) == 0
    wa = torch.load(tmp_path / "run_a" / "model" / "weights.pt", weights_only=True)
    wb = torch.load(tmp_path / "run_b" / "model" / "weights.pt", weights_only=True)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)  # same seed, same weights
    np.testing.assert_allclose(wa["coulomb"].numpy(), true_panda.coulomb, rtol=0.02, atol=2e-3)
    np.testing.assert_allclose(wa["viscous"].numpy(), true_panda.viscous, rtol=0.02, atol=2e-3)
    history = json.loads((tmp_path / "run_a" / "history.json").read_text())
    assert len(history["val_loss"]) == history["epochs_run"] and (tmp_path / "run_a" / "ckpt.pt").exists()
    # the truth as a spec file (perturbed, seed 0) and as the test data set itself (the old flag name too)
    spec = dict(TRUE_SPEC, bounds={"mass": 0.1, "com": 0.01, "inertia": 0.1})
    (tmp_path / "true.json").write_text(json.dumps(spec))
    assert main(["evaluate", "--model", str(tmp_path / "run_a"), "--data", str(test_file),
                 "--true-robot", str(tmp_path / "true.json"), "--output", str(tmp_path / "m.json")]) == 0
    assert main(["evaluate", "--model", str(tmp_path / "run_a"), "--data", str(test_file),
                 "--true", str(test_file), "--output", str(tmp_path / "m_data.json")]) == 0
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["parameter_count"] == 14 and m["family"] == "test_friction"
    test = TrajectoryDataset.load(test_file)
    cad_mse = np.mean((test.tau - true_panda.cad.rnea(test.q, test.v, test.a)) ** 2, axis=0)
    assert np.all(np.array(m["torque_mse_per_joint"]) < 1e-3 * cad_mse)
    # chain masses against the perturbed true robot of the spec: the model's are the CAD masses
    perturbed = TrueRobotSpec.from_dict(spec).build()
    assert m["chain_mass"]["per_chain"]["arm"] == pytest.approx(
        abs(perturbed.cad.total_mass - perturbed.robot.total_mass), rel=1e-9)
    # the data set's own truth is the unperturbed one: no mass error
    m_data = json.loads((tmp_path / "m_data.json").read_text())
    assert m_data["chain_mass"]["per_chain"]["arm"] == pytest.approx(0.0, abs=1e-12)
    assert m_data["true_robot"]["spec"]["coulomb"] == TRUE_SPEC["coulomb"]


def test_missing_training_keys_take_their_defaults(tmp_path, true_panda, with_test_family):
    write_data(tmp_path / "train.npz", true_panda, 1, seed=1, n=20)
    cfg = {"model": {"family": "test_friction"}, "robot": ROBOT, "data": {"train": "train.npz"},
           "training": {"epochs": 1}, "output": "out"}
    assert main(["train", "--config", str(write_config(tmp_path, cfg))]) == 0
    written = json.loads((tmp_path / "out" / "config.json").read_text())
    assert written["training"] == TrainingConfig(epochs=1).to_dict()
    assert written["model"]["settings"] == {"init": 0.0} and written["data"]["val"] is None


@pytest.mark.parametrize("mutate, message", [
    (lambda c: c.update(extra=1), r"unknown keys \['extra'\] in config .*; valid keys: model, robot, data"),
    (lambda c: c.pop("output"), r"missing keys \['output'\]"),
    (lambda c: c["training"].update(epoch=3), r"unknown keys \['epoch'\] in 'training'; valid keys: epochs"),
    (lambda c: c["model"]["settings"].update(width=3),
     r"unknown keys \['width'\] in 'model.settings' of family 'test_friction'; valid keys: init"),
    (lambda c: c["model"].update(family="felan_x"), r"unknown model family 'felan_x'; valid model families: .*nominal"),
    (lambda c: c.update(robot="spot"), r"unknown robot 'spot'"),
    (lambda c: c.update(robot={"urdf": "arm.urdf"}), r"'floating_base' must be true or false"),
    (lambda c: c["data"].update(train=["missing.npz"]), r"missing.npz does not exist"),
    (lambda c: c["training"].update(batch_size=0), r"batch_size"),
])
def test_bad_configs_are_rejected(tmp_path, true_panda, with_test_family, capsys, mutate, message):
    write_data(tmp_path / "train.npz", true_panda, 2, seed=1)
    cfg = {"model": {"family": "test_friction", "settings": {"init": 0.0}}, "robot": ROBOT,
           "data": {"train": ["train.npz"], "val": None}, "training": training_dict(epochs=1), "output": "out"}
    mutate(cfg)
    assert main(["train", "--config", str(write_config(tmp_path, cfg))]) == 2
    err = capsys.readouterr().err
    assert "hybrid-felan train: error:" in err
    assert re.search(message, err), err


def test_nominal_rejects_a_training_section(tmp_path, true_panda, capsys):
    write_data(tmp_path / "train.npz", true_panda, 2, seed=1)
    cfg = {"model": {"family": "nominal", "settings": {}}, "robot": ROBOT,
           "data": {"train": ["train.npz"], "val": None}, "training": training_dict(), "output": "out"}
    assert main(["train", "--config", str(write_config(tmp_path, cfg))]) == 2
    assert "learns nothing by training" in capsys.readouterr().err


def test_template_is_a_complete_config(tmp_path, with_test_family, capsys):
    assert main(["train", "--template", "test_friction"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["model"] == {"family": "test_friction", "settings": {"init": 0.0}}
    assert cfg["training"] == TrainingConfig().to_dict()
    assert main(["train", "--template", "nominal"]) == 0
    assert json.loads(capsys.readouterr().out)["training"] is None


def test_registered_delan_family_round_trip(tmp_path, true_panda):
    """The real DeLaN family: train via the CLI, reload from the folder, evaluate; reload predicts the same."""
    write_data(tmp_path / "train.npz", true_panda, 2, seed=1, n=40)
    test_file = write_data(tmp_path / "test.npz", true_panda, 1, seed=2, n=40)
    cfg = {"model": {"family": "delan", "settings": {"width": 8, "depth": 1, "seed": 0}}, "robot": ROBOT,
           "data": {"train": ["train.npz"], "val": None}, "training": training_dict(epochs=2, lr=1e-3),
           "output": "delan"}
    assert main(["train", "--config", str(write_config(tmp_path, cfg))]) == 0
    assert main(["evaluate", "--model", str(tmp_path / "delan"), "--data", str(test_file)]) == 0
    metrics = json.loads((tmp_path / "delan" / "metrics_test.json").read_text())
    from hybrid_felan.tools.commands.evaluate import load_model

    model = load_model(tmp_path / "delan")
    assert model.settings.width == 8 and model.training.epochs == 2
    ds = TrajectoryDataset.load(test_file)
    pred = model.predict(ds.q, ds.v, ds.a)
    manual = np.mean((ds.tau - pred) ** 2, axis=0) / np.var(ds.tau, axis=0)
    np.testing.assert_allclose(metrics["nmse_per_joint"], manual, rtol=1e-10)
    assert metrics["parameter_count"] == sum(p.numel() for p in model.module_.parameters())


def strict_json(path: Path):
    """The file parsed as strict JSON: NaN, Infinity and -Infinity are errors (json.dumps(allow_nan=False))."""
    def refuse(name):
        raise ValueError(f"{path} holds {name}: not strict JSON")

    return json.loads(Path(path).read_text(), parse_constant=refuse)


def motionless(path: Path, robot, n: int = 50) -> Path:
    """A robot held still at one configuration: q constant, v = a = 0, τ = g(q) exactly (var(τ) = 0)."""
    q = np.repeat(robot.neutral()[None] + 0.3, n, axis=0)
    zeros = np.zeros((n, robot.nv))
    return TrajectoryDataset(t=0.01 * np.arange(n), q=q, v=zeros, a=zeros, tau=robot.gravity(q), robot=robot.name,
                             metadata={CONTACT_FREE_KEY: True}).save(path)


def test_evaluate_refuses_motionless_data_and_marks_metrics_not_computable(tmp_path, true_panda, capsys):
    """var(τ) = 0 on every joint: nMSE is 0/0. Before: exit 0 and ``null`` / ``Infinity`` in the JSON. Now: exit 2
    naming the metrics and the reason, nothing written; --allow-not-computable writes strict JSON."""
    write_data(tmp_path / "train.npz", true_panda, 2, seed=1)
    cfg = {"model": {"family": "nominal", "settings": {}}, "robot": ROBOT,
           "data": {"train": ["train.npz"], "val": None}, "output": "out"}
    assert main(["train", "--config", str(write_config(tmp_path, cfg))]) == 0
    still = motionless(tmp_path / "still.npz", true_panda.cad)
    before = {p: p.read_bytes() for p in (still, *(tmp_path / "out" / "model").iterdir())}
    capsys.readouterr()
    assert main(["evaluate", "--model", str(tmp_path / "out"), "--data", str(still)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("hybrid-felan evaluate: error: cannot score the model on")
    assert re.search(r"nmse_per_joint\.panda_joint1, .*nmse_mean not computable: the true generalised force of "
                     r"row panda_joint1 does not vary over the 50 samples \(variance 0 <= 1e-12\)", err), err
    assert "--allow-not-computable" in err and not (tmp_path / "out" / "metrics_still.json").exists()
    assert all(p.read_bytes() == b for p, b in before.items())
    assert main(["evaluate", "--model", str(tmp_path / "out"), "--data", str(still), "--allow-not-computable"]) == 0
    assert "WARNING: nmse_per_joint.panda_joint1" in capsys.readouterr().err
    m = strict_json(tmp_path / "out" / "metrics_still.json")
    assert m["nmse_mean"] == {"not_computable": m["not_computable"]["nmse_mean"]}
    assert "motionless" in m["nmse_mean"]["not_computable"]
    assert all(set(x) == {"not_computable"} for x in m["nmse_per_joint"])
    assert m["torque_mse"] == pytest.approx(0.0, abs=1e-20)  # CAD's gravity is this data set's torque
    assert m["worse_than_mean"] is False


def test_evaluate_warns_worse_than_mean_and_strict_fails(tmp_path, true_panda, capsys, with_test_family):
    """init=50 N·m friction, no training (lr 1e-9): mean nMSE ≫ 1 on the test data (measured ~1e3): a warning and
    ``worse_than_mean`` in the file; --strict exits 2 (the file is written, as train does)."""
    write_data(tmp_path / "train.npz", true_panda, 2, seed=1, n=20)
    test_file = write_data(tmp_path / "test.npz", true_panda, 1, seed=2, n=40)
    cfg = {"model": {"family": "test_friction", "settings": {"init": 50.0}}, "robot": ROBOT,
           "data": {"train": ["train.npz"], "val": None}, "training": training_dict(epochs=1, lr=1e-9),
           "output": "out"}
    assert main(["train", "--config", str(write_config(tmp_path, cfg)), "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--model", str(tmp_path / "out"), "--data", str(test_file)]) == 0
    err = capsys.readouterr().err
    assert re.search(r"hybrid-felan evaluate: WARNING: the model predicts worse than the mean torque: mean nMSE "
                     r"[\d.e+]+ >= 1 on the test data", err), err
    m = strict_json(tmp_path / "out" / "metrics_test.json")
    ds = TrajectoryDataset.load(test_file)
    pred = load(tmp_path / "out" / "model").predict(ds.q, ds.v, ds.a)
    manual = np.mean(np.mean((ds.tau - pred) ** 2, axis=0) / np.var(ds.tau, axis=0))
    assert m["nmse_mean"] == pytest.approx(manual, rel=1e-9) and manual > 1
    assert m["worse_than_mean"] is True and m["not_computable"] == {}
    assert main(["evaluate", "--model", str(tmp_path / "out"), "--data", str(test_file), "--strict",
                 "--force"]) == 2


def test_gip_family_through_the_cli_says_its_search_did_not_converge(tmp_path, true_panda, capsys):
    """The GIP GP from ``train`` to ``evaluate``: a search cut at 3 L-BFGS iterations warns on stderr and the record
    is saved with the model; the evaluation equals the reloaded model's own score."""
    write_data(tmp_path / "train.npz", true_panda, 2, seed=1, n=40)
    test_file = write_data(tmp_path / "test.npz", true_panda, 1, seed=2, n=40)
    cfg = {"model": {"family": "gip", "settings": {"friction": True, "iterations": 3}}, "robot": ROBOT,
           "data": {"train": ["train.npz"], "val": None}, "output": "gip"}
    with pytest.warns(UserWarning, match=r"GIP GP: the marginal-likelihood search did not converge on \d of 7 joints"):
        assert main(["train", "--config", str(write_config(tmp_path, cfg)), "--no-progress"]) == 0
    assert main(["evaluate", "--model", str(tmp_path / "gip"), "--data", str(test_file)]) == 0
    from hybrid_felan.tools.commands.evaluate import load_model

    model = load_model(tmp_path / "gip")
    assert len(model.optimiser_) == 7 and any(r["stopped"] == "iteration_limit" for r in model.optimiser_)
    metrics = json.loads((tmp_path / "gip" / "metrics_test.json").read_text())
    ds = TrajectoryDataset.load(test_file)
    pred = model.predict(ds.q, ds.v, ds.a)
    manual = np.mean((ds.tau - pred) ** 2, axis=0) / np.var(ds.tau, axis=0)
    np.testing.assert_allclose(metrics["nmse_per_joint"], manual, rtol=1e-10)
