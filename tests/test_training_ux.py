"""``hybrid-felan train`` talks to its user and stops cleanly: progress on stderr, ``--resume``, Ctrl-C, optional
training keys, a cosine schedule that ends within the time cap, and a warning for a model worse than the mean."""

from __future__ import annotations

import json
import math
import re
import signal
from collections import ChainMap
from pathlib import Path

import numpy as np
import pytest
import torch

import hybrid_felan.models.registry as registry
from _model_data import LearnedFriction
from hybrid_felan.conventions import COULOMB_VELOCITY_SCALE
from hybrid_felan.data import CONTACT_FREE_KEY, TrajectoryDataset
from hybrid_felan.models.training import TrainingConfig, train
from hybrid_felan.robots import RobotModel
from hybrid_felan.tools.cli import main

ROBOT = "panda"
COULOMB = np.array([0.5, 0.4, 0.3, 0.3, 0.2, 0.2, 0.1])
VISCOUS = np.array([0.2, 0.2, 0.1, 0.1, 0.05, 0.05, 0.02])


class Friction(LearnedFriction):
    """The shared stand-in family under its own registry name."""

    family = "ux_friction"


@pytest.fixture(autouse=True)
def family(monkeypatch):
    """Only the train command, and the registry with the stand-in family added."""
    import hybrid_felan.tools.cli

    monkeypatch.setattr(hybrid_felan.tools.cli, "COMMANDS", {"train": hybrid_felan.tools.cli.COMMANDS["train"]})
    monkeypatch.setattr(registry, "MODELS", ChainMap({"ux_friction": Friction}, registry.MODELS))


@pytest.fixture(scope="module")
def panda():
    return RobotModel.from_name(ROBOT)


def write_data(path: Path, robot, n_traj: int, seed: int, n: int = 40) -> Path:
    """Random states; torques of CAD plus the friction above (the stand-in can recover it exactly)."""
    rng = np.random.default_rng(seed)
    q = robot.random_configurations(n * n_traj, rng)
    v = rng.uniform(-1, 1, (n * n_traj, robot.nv))
    a = rng.standard_normal((n * n_traj, robot.nv))
    tau = robot.rnea(q, v, a) + COULOMB * np.tanh(v / COULOMB_VELOCITY_SCALE) + VISCOUS * v
    return TrajectoryDataset(t=np.tile(np.arange(n) * 0.01, n_traj), q=q, v=v, a=a, tau=tau, robot=robot.name,
                             trajectory=np.repeat(np.arange(n_traj), n),
                             metadata={CONTACT_FREE_KEY: True}).save(path)


def config(tmp_path: Path, name: str = "cfg.json", output: str = "out", val: bool = True, **training) -> Path:
    cfg = {"model": {"family": "ux_friction", "settings": {}}, "robot": ROBOT,
           "data": {"train": "train.npz", "val": "val.npz" if val else None}, "training": training,
           "output": output}
    p = tmp_path / name
    p.write_text(json.dumps(cfg))
    return p


@pytest.fixture
def data(tmp_path, panda):
    write_data(tmp_path / "train.npz", panda, 2, seed=1)
    write_data(tmp_path / "val.npz", panda, 1, seed=2)
    return tmp_path


def weights(folder: Path) -> dict:
    return torch.load(folder / "model" / "weights.pt", weights_only=True)


FAST = dict(batch_size=16, lr=0.05, seed=0)  # 80 training rows: 5 batches per epoch


def test_progress_bar_by_default_on_stderr_and_off_with_flag(data, capsys):
    assert main(["train", "--config", str(config(data, epochs=3, **FAST))]) == 0
    out = capsys.readouterr()
    assert re.search(r"train: 100%.*3/3.*loss=.*val=", out.err), out.err
    assert "trained ux_friction" in out.out and "epoch" not in out.out
    assert main(["train", "--config", str(config(data, output="quiet", epochs=3, **FAST)), "--no-progress"]) == 0
    assert capsys.readouterr().err == ""
    # "progress": false in the file is respected too
    assert main(["train", "--config", str(config(data, output="quiet2", epochs=3, progress=False, **FAST))]) == 0
    assert capsys.readouterr().err == ""


def test_hybrid_warm_start_says_what_it_does(tmp_path, panda, capsys):
    write_data(tmp_path / "train.npz", panda, 2, seed=1)
    cfg = {"model": {"family": "hybrid", "settings": {"width": 4, "depth": 1, "lm_iterations": 3,
                                                      "lm_samples": 40}},
           "robot": ROBOT, "data": {"train": "train.npz"}, "training": {"epochs": 1}, "output": "out"}
    (tmp_path / "cfg.json").write_text(json.dumps(cfg))
    assert main(["train", "--config", str(tmp_path / "cfg.json")]) == 0
    err = capsys.readouterr().err
    assert re.search(r"warm start: Levenberg-Marquardt fit of \d+ rigid-body variables on 40 samples", err), err
    assert re.search(r"warm start: Jacobian 1/3, loss [\d.e+-]+", err) and "warm start: done in" in err
    assert err.index("warm start: done") < err.index("train: ")  # the bar follows the warm start


def test_resume_continues_exactly_without_editing_json(data, capsys):
    """3 epochs, then the same config with 6 epochs and --resume == 6 epochs straight (bit-exact on CPU)."""
    assert main(["train", "--config", str(config(data, output="straight", epochs=6, **FAST))]) == 0
    assert main(["train", "--config", str(config(data, epochs=3, **FAST))]) == 0
    assert (data / "out" / "checkpoint.pt").is_file()
    # without --resume the run's folder is protected; with it the run continues
    assert main(["train", "--config", str(config(data, epochs=6, **FAST))]) == 2
    assert "pass --force" in capsys.readouterr().err
    assert main(["train", "--config", str(config(data, epochs=6, **FAST)), "--resume"]) == 0
    assert "resuming from" in capsys.readouterr().err
    a, b = weights(data / "straight"), weights(data / "out")
    assert all(torch.equal(a[k], b[k]) for k in a)
    history = json.loads((data / "out" / "history.json").read_text())
    assert history["epochs_run"] == 6 and history["resumed_from_epoch"] == 3
    assert history["train_loss"] == json.loads((data / "straight" / "history.json").read_text())["train_loss"]


def test_resume_errors_name_the_problem(data, capsys):
    assert main(["train", "--config", str(config(data, epochs=2, **FAST)), "--resume"]) == 2
    assert re.search(r"nothing to resume: no checkpoint .*out/checkpoint.pt", capsys.readouterr().err)
    assert main(["train", "--config", str(config(data, epochs=2, **FAST))]) == 0
    changed = dict(FAST, lr=0.1)
    assert main(["train", "--config", str(config(data, epochs=4, **changed)), "--resume"]) == 2
    err = capsys.readouterr().err
    assert re.search(r"different training settings \(lr 0.05 -> 0.1\); a resume may change only epochs", err), err
    # the same training settings on other data: refused too
    write_data(data / "other.npz", RobotModel.from_name(ROBOT), 2, seed=9)
    cfg = json.loads(config(data, epochs=4, **FAST).read_text())
    cfg["data"]["train"] = "other.npz"
    (data / "other.json").write_text(json.dumps(cfg))
    assert main(["train", "--config", str(data / "other.json"), "--resume"]) == 2
    assert "was trained with another data" in capsys.readouterr().err


def _interrupt_step(monkeypatch, at: int, *, signal_after: bool):
    """Make Adam's ``at``-th step raise KeyboardInterrupt before updating (or send SIGINT after updating)."""
    calls = {"n": 0}
    step = torch.optim.Adam.step

    def patched(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == at and not signal_after:
            raise KeyboardInterrupt
        out = step(self, *args, **kwargs)
        if calls["n"] == at and signal_after:
            signal.raise_signal(signal.SIGINT)  # the real Ctrl-C: the handler lets this batch finish
        return out

    monkeypatch.setattr(torch.optim.Adam, "step", patched)
    return calls, step


@pytest.mark.parametrize("signal_after", [False, True], ids=["KeyboardInterrupt", "SIGINT"])
def test_ctrl_c_keeps_checkpoint_and_best_model_then_resumes(data, capsys, monkeypatch, signal_after):
    """Interrupted in epoch 3 (batch 13 of 5 per epoch), exit 130, one line; --resume == straight run."""
    assert main(["train", "--config", str(config(data, output="straight", epochs=5, **FAST))]) == 0
    capsys.readouterr()
    calls, step = _interrupt_step(monkeypatch, 13, signal_after=signal_after)
    assert main(["train", "--config", str(config(data, epochs=5, **FAST))]) == 130
    assert calls["n"] == 13  # stopped after the current batch: no further step
    err = [line for line in capsys.readouterr().err.splitlines() if "interrupted" in line]
    assert len(err) == 1 and re.search(r"interrupted after 2 epochs; checkpoint .*checkpoint.pt and the best model "
                                       r"so far saved in .*; resume with: hybrid-felan train --config .* --resume",
                                       err[0]), err
    summary = json.loads((data / "out" / "train.json").read_text())
    assert summary["stopped_reason"] == "interrupted" and summary["epochs_run"] == 2
    assert (data / "out" / "model" / "weights.pt").is_file() and signal.getsignal(signal.SIGINT) is \
        signal.default_int_handler  # the handler is put back
    monkeypatch.setattr(torch.optim.Adam, "step", step)
    assert main(["train", "--config", str(config(data, epochs=5, **FAST)), "--resume"]) == 0
    a, b = weights(data / "straight"), weights(data / "out")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_ctrl_c_before_training_writes_nothing(data, capsys, monkeypatch):
    def interrupted_fit(self, data, val_data):
        raise KeyboardInterrupt

    monkeypatch.setattr(Friction, "_fit", interrupted_fit)
    assert main(["train", "--config", str(config(data, epochs=2, **FAST))]) == 130
    assert "interrupted before training began; nothing written" in capsys.readouterr().err
    assert not (data / "out").exists()


def test_every_training_key_is_optional_and_unknown_ones_fail(data, capsys):
    cfg = json.loads(config(data).read_text())
    del cfg["training"]
    (data / "none.json").write_text(json.dumps(cfg))
    assert main(["train", "--config", str(data / "none.json"), "--no-progress"]) == 0
    written = json.loads((data / "out" / "config.json").read_text())
    assert written["training"] == TrainingConfig().to_dict()
    assert json.loads((data / "out" / "history.json").read_text())["epochs_run"] == TrainingConfig().epochs
    assert main(["train", "--config", str(config(data, output="o2", lr=0.01, epochs=1)), "--no-progress"]) == 0
    assert json.loads((data / "o2" / "config.json").read_text())["training"] == \
        TrainingConfig(lr=0.01, epochs=1).to_dict()
    assert main(["train", "--config", str(config(data, output="o3", learning_rate=0.01))]) == 2
    assert re.search(r"unknown keys \['learning_rate'\] in 'training'; valid keys: epochs", capsys.readouterr().err)


def test_cosine_schedule_ends_within_the_time_cap(data):
    """With max_seconds ending the run long before ``epochs``, the cosine rate still reaches ~lr_min.

    Measured: 600-1000 epochs in 0.6 s, last rate 0 (the progress reaches 1; before the change it was 0.999998 of
    lr: the schedule spanned the 10**6 epochs). Asserted: the last rate below 2 % of lr, non-increasing, the
    first one lr (to 1e-3); an epoch-limited run keeps the closed form exactly."""
    cfg = config(data, epochs=10 ** 6, batch_size=512, lr=0.05, lr_schedule="cosine", max_seconds=0.6)
    assert main(["train", "--config", str(cfg), "--no-progress"]) == 0
    h = json.loads((data / "out" / "history.json").read_text())
    lr = np.array(h["lr"])
    assert h["stopped_reason"] == "max_seconds" and 10 < h["epochs_run"] < 10 ** 6
    assert lr[0] == pytest.approx(0.05, rel=1e-3) and np.all(np.diff(lr) <= 0)
    print(f"{h['epochs_run']} epochs, last rate {lr[-1] / 0.05:.2e} of lr")
    assert lr[-1] < 0.02 * 0.05, lr[-5:]
    # an epoch-limited cosine run is unchanged: lr_min at the last epoch, the closed form in between
    def loss_fn(module, batch):
        return ((module(batch["x"]) - batch["y"]) ** 2).mean(), {}

    h = train(torch.nn.Linear(1, 1), loss_fn, {"x": torch.ones(4, 1), "y": torch.zeros(4, 1)}, None,
              TrainingConfig(epochs=5, lr=0.1, lr_min=0.01, lr_schedule="cosine"))
    expected = [0.01 + 0.045 * (1 + math.cos(math.pi * e / 4)) for e in range(5)]
    np.testing.assert_allclose(h.lr, expected, rtol=1e-15)


def test_worse_than_mean_warns_and_strict_fails(data, panda, capsys):
    """init=50 N·m friction and no training (lr 1e-9): nMSE ≫ 1; the good fit (measured ~1e-5) stays quiet."""
    cfg = json.loads(config(data, epochs=1, lr=1e-9).read_text())
    cfg["model"]["settings"] = {"init": 50.0}
    (data / "bad.json").write_text(json.dumps(cfg))
    assert main(["train", "--config", str(data / "bad.json"), "--no-progress"]) == 0
    summary = json.loads((data / "out" / "train.json").read_text())
    assert summary["worse_than_mean"] is True and summary["nmse_mean_val"] > 1
    err = capsys.readouterr().err
    assert re.search(r"WARNING: the model predicts worse than the mean torque: mean nMSE [\d.e+]+ >= 1 on the "
                     r"validation data", err), err
    assert main(["train", "--config", str(data / "bad.json"), "--no-progress", "--strict", "--force"]) == 2
    # a good fit, scored on the training data when there is no validation file: checked against numpy
    assert main(["train", "--config", str(config(data, output="good", val=False, epochs=60, **FAST)),
                 "--no-progress", "--strict"]) == 0
    summary = json.loads((data / "good" / "train.json").read_text())
    assert summary["worse_than_mean"] is False and "nmse_mean_val" not in summary
    ds = TrajectoryDataset.load(data / "train.npz")
    w = weights(data / "good")
    pred = panda.rnea(ds.q, ds.v, ds.a) + w["coulomb"].numpy() * np.tanh(ds.v / COULOMB_VELOCITY_SCALE) \
        + w["viscous"].numpy() * ds.v
    manual = np.mean(np.mean((ds.tau - pred) ** 2, axis=0) / np.var(ds.tau, axis=0))
    assert summary["nmse_mean_train"] == pytest.approx(manual, rel=1e-9) and manual < 1e-2


def test_a_hybrid_resume_skips_its_warm_start_and_continues_exactly(tmp_path, panda, capsys):
    """The checkpoint holds the warm-started state: a resumed hybrid does not run Levenberg-Marquardt again, and
    2 + 2 epochs equal 4 straight (bit-exact on CPU)."""
    write_data(tmp_path / "train.npz", panda, 2, seed=1)

    def cfg(output, epochs):
        path = tmp_path / f"{output}_{epochs}.json"
        path.write_text(json.dumps({
            "model": {"family": "hybrid", "settings": {"width": 4, "depth": 1, "lm_iterations": 3, "lm_samples": 40}},
            "robot": ROBOT, "data": {"train": "train.npz"}, "training": {"epochs": epochs}, "output": output}))
        return str(path)

    assert main(["train", "--config", cfg("straight", 4)]) == 0
    assert main(["train", "--config", cfg("out", 2)]) == 0
    capsys.readouterr()
    assert main(["train", "--config", cfg("out", 4), "--resume"]) == 0
    err = capsys.readouterr().err
    # no Levenberg-Marquardt before the epochs (the hybrid's term selection may refit after them)
    assert "resuming from" in err and "warm start:" not in err.split("train:")[0], err
    a, b = weights(tmp_path / "straight"), weights(tmp_path / "out")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_refuses_other_data_in_the_same_files(data, panda, capsys):
    """The checkpoint records the sha256 of its training and validation tensors: new content in the same file
    (which the config check cannot see) is refused with exit 2, and the checkpoint and the run stay as they were."""
    assert main(["train", "--config", str(config(data, epochs=2, **FAST)), "--no-progress"]) == 0
    ckpt = data / "out" / "checkpoint.pt"
    kept = {p: p.read_bytes() for p in (data / "out").rglob("*") if p.is_file()}
    for name, what in (("train.npz", "training"), ("val.npz", "validation")):
        original = (data / name).read_bytes()
        write_data(data / name, panda, 2 if name == "train.npz" else 1, seed=9)
        capsys.readouterr()
        assert main(["train", "--config", str(config(data, epochs=4, **FAST)), "--resume", "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        rows = 80 if name == "train.npz" else 40
        assert re.fullmatch(rf"hybrid-felan train: error: checkpoint .*checkpoint.pt was trained on other {what} data "
                            rf"\({rows} rows, sha256 [0-9a-f]{{12}}\) than this run's \({rows} rows, sha256 "
                            r"[0-9a-f]{12}\); resume with the data it was trained on or start a new run", err), err
        assert {p: p.read_bytes() for p in kept} == kept
        (data / name).write_bytes(original)
    # the same data again: the resume goes through
    assert main(["train", "--config", str(config(data, epochs=4, **FAST)), "--resume", "--no-progress"]) == 0
    assert json.loads((data / "out" / "history.json").read_text())["resumed_from_epoch"] == 2
    assert ckpt.read_bytes() != kept[ckpt]


def test_train_refuses_a_resume_on_other_tensors():
    """The same rule in the library: ``train(resume=True)`` on other rows raises ConfigError; on the same rows
    it continues."""
    from hybrid_felan.errors import ConfigError
    from hybrid_felan.models.training import data_fingerprint

    def loss_fn(module, batch):
        return ((module(batch["x"]) - batch["y"]) ** 2).mean(), {}

    x = torch.linspace(0, 1, 8)[:, None]
    d1, d2 = {"x": x, "y": 2 * x}, {"x": x, "y": 2 * x + 1e-12}
    assert data_fingerprint(d1) == data_fingerprint({"y": 2 * x, "x": x.clone()})
    assert data_fingerprint(d1)["sha256"] != data_fingerprint(d2)["sha256"]
    assert data_fingerprint({"x": x.double(), "y": (2 * x).double()})["sha256"] != data_fingerprint(d1)["sha256"]
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainingConfig(epochs=2, checkpoint_path=f"{tmp}/c.pt")
        train(torch.nn.Linear(1, 1), loss_fn, d1, None, cfg)
        resumed = cfg.replace(epochs=3, resume=True)
        with pytest.raises(ConfigError, match=r"c.pt was trained on other training data \(8 rows"):
            train(torch.nn.Linear(1, 1), loss_fn, d2, None, resumed)
        assert train(torch.nn.Linear(1, 1), loss_fn, d1, None, resumed).resumed_from_epoch == 2


def test_checkpoint_write_is_atomic(data, monkeypatch, capsys):
    """A crash while the checkpoint is written (torch.save fails half-way) leaves the previous checkpoint byte for
    byte and no temporary file (before: ``checkpoint.pt.tmp`` stayed behind), and the command exits 2."""
    assert main(["train", "--config", str(config(data, epochs=2, **FAST)), "--no-progress"]) == 0
    ckpt = data / "out" / "checkpoint.pt"
    before = ckpt.read_bytes()
    save = torch.save

    def torn(obj, f, *args, **kwargs):
        Path(f).write_bytes(before[: len(before) // 2])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", torn)
    capsys.readouterr()
    assert main(["train", "--config", str(config(data, epochs=3, **FAST)), "--resume", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert re.fullmatch(r"hybrid-felan train: error: cannot write .*checkpoint.pt: No space left on device", err), err
    monkeypatch.setattr(torch, "save", save)
    assert ckpt.read_bytes() == before
    assert sorted(p.name for p in (data / "out").iterdir()) == ["checkpoint.pt", "config.json", "history.json",
                                                                 "model", "train.json"]


def test_weights_files_never_unpickle_objects(tmp_path):
    """``load_weights`` (torch.load with weights_only=True) refuses a pickle that would run code, a truncated file
    and a file of other objects, each with one line naming the file; a state dict round-trips atomically."""
    from hybrid_felan.errors import ConfigError
    from hybrid_felan.models.persistence import load_weights, save_weights

    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (Path.touch, (marker,))

    torch.save({"w": Payload()}, tmp_path / "evil.pt", _use_new_zipfile_serialization=True)
    with pytest.raises(ConfigError, match=r"cannot read weights file .*evil.pt: UnpicklingError") as err:
        load_weights(tmp_path / "evil.pt")
    assert "\n" not in str(err.value) and not marker.exists()
    state = {"a": torch.arange(3.0), "b": torch.eye(2)}
    save_weights(state, tmp_path / "w.pt")
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    back = load_weights(tmp_path / "w.pt")
    assert all(torch.equal(back[k], state[k]) for k in state)
    (tmp_path / "cut.pt").write_bytes((tmp_path / "w.pt").read_bytes()[:100])
    with pytest.raises(ConfigError, match=r"cannot read weights file .*cut.pt: "):
        load_weights(tmp_path / "cut.pt")
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(ConfigError, match=r"list.pt holds no state dict"):
        load_weights(tmp_path / "list.pt")
    with pytest.raises(ConfigError, match=r"is a folder, not a file"):
        load_weights(tmp_path)
