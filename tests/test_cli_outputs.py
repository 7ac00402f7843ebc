"""Every writer of the command line: one ``--force`` rule, no command destroys its own input, atomic writes.

``hybrid_felan.io.check_output`` is the rule (an existing output needs ``--force``; an output that is, holds or
lies in an input is refused even with it; an unwritable folder is a clear error); ``atomic_*`` and
``staged_folder`` make a failure part-way leave the previous files intact and no temporary file behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import pytest

from hybrid_felan.errors import ConfigError
from hybrid_felan.io import atomic_file, atomic_write_text, check_output, staged_folder
from hybrid_felan.tools.cli import main

PAYLOAD_MASS = 1.5


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def hashes(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` (inputs and earlier outputs alike)."""
    return {str(p.relative_to(root)): sha(p) for p in sorted(root.rglob("*")) if p.is_file()}


def leftovers(folder: Path) -> list[str]:
    """Temporary files or folders (``.NAME.XXXX.tmp``) anywhere under ``folder``."""
    return [str(p) for p in Path(folder).rglob(".*.tmp")]


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A Panda payload data set (600 samples), its calibration ``cal/``, a nominal model ``run/`` (about 4 s)."""
    tmp = tmp_path_factory.mktemp("cli_outputs")
    assert main(["simulate", "--robot", "panda", "--scenario", "excitation", "--samples", "300", "--trajectories",
                 "2", "--perturb", "0", "--perturb-com", "0", "--payload-mass", str(PAYLOAD_MASS),
                 "--payload-com", "0.01", "0.02", "0.05", "--no-progress", "--out", str(tmp / "data.npz")]) == 0
    assert main(["calibrate", "--robot", "panda", "--data", str(tmp / "data.npz"), "--free", "payload",
                 "--out", str(tmp / "cal")]) == 0
    (tmp / "train.json").write_text(json.dumps({"model": {"family": "nominal"}, "robot": "panda",
                                                "data": {"train": ["data.npz"]}, "output": "run"}))
    assert main(["train", "--config", str(tmp / "train.json")]) == 0
    return tmp


def calibrate(work, out, *extra):
    return ["calibrate", "--robot", "panda", "--data", str(work / "data.npz"), "--free", "payload",
            "--out", str(out), *extra]


def evaluate(work, out, *extra):
    return ["evaluate", "--model", str(work / "run"), "--data", str(work / "data.npz"), "--output", str(out),
            *extra]


def compare(work, out, *extra):
    return ["compare", "--robot", "panda", "--calibration", str(work / "cal" / "calibration.json"),
            "--model", str(work / "run"), "--true", str(work / "data.npz"), "--out", str(out), *extra]


def train(work, tmp_path, output, **training):
    """A ``train`` command line whose config (in ``tmp_path``) reads ``work``'s data set."""
    family = "delan" if training else "nominal"
    cfg = {"model": {"family": family}, "robot": "panda", "data": {"train": [str(work / "data.npz")]},
           "output": str(output)}
    if training:
        cfg["training"] = training
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps(cfg))
    return ["train", "--config", str(path)]


# ---------------------------------------------------------------------------------------------- input = output
@pytest.mark.parametrize("case, message", [
    ("evaluate_output_is_data", "metrics file .*data.npz would overwrite its input .*data.npz"),
    ("evaluate_output_is_model_json", "would overwrite its input .*model.json"),
    ("evaluate_output_is_truth", "would overwrite its input"),
    ("calibrate_out_is_prior_folder", "output folder .*cal would overwrite its input .*calibration.json, which is "
                                      "inside it"),
    ("calibrate_out_is_data", "output folder .*data.npz would overwrite its input .*data.npz"),
    ("compare_out_is_calibration_folder", "would overwrite its input .*calibration.json, which is inside it"),
    ("compare_out_is_model_folder", "would overwrite its input .*model.json, which is inside it"),
    ("train_output_holds_its_data", "output folder .* would overwrite its input .*data.npz, which is inside it"),
    ("train_checkpoint_is_its_data", "checkpoint .*data.npz would overwrite its input .*data.npz"),
])
@pytest.mark.parametrize("force", [False, True])
def test_an_output_that_is_an_input_is_refused_even_with_force(work, tmp_path, capsys, case, message, force):
    """Before: evaluate, calibrate and train overwrote these inputs and exited 0. Now: exit 2, one line naming
    the input, and every file of the work folder (inputs and earlier outputs) byte for byte unchanged."""
    data = work / "data.npz"
    argv = {
        "evaluate_output_is_data": lambda: evaluate(work, data),
        "evaluate_output_is_model_json": lambda: evaluate(work, work / "run" / "model" / "model.json"),
        "evaluate_output_is_truth": lambda: evaluate(work, data, "--true", str(data)),
        "calibrate_out_is_prior_folder": lambda: calibrate(work, work / "cal", "--prior",
                                                           str(work / "cal" / "calibration.json")),
        "calibrate_out_is_data": lambda: calibrate(work, data),
        "compare_out_is_calibration_folder": lambda: compare(work, work / "cal"),
        "compare_out_is_model_folder": lambda: compare(work, work / "run"),
        "train_output_holds_its_data": lambda: train(work, tmp_path, work),
        "train_checkpoint_is_its_data": lambda: train(work, tmp_path, tmp_path / "new_run", epochs=1,
                                                      checkpoint_path=str(data)),
    }[case]()
    before = hashes(work)
    capsys.readouterr()
    assert main(argv + (["--force"] if force else [])) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and " error: " in err
    assert re.search(message, err), err
    assert hashes(work) == before and not leftovers(work)


# ---------------------------------------------------------------------------------------------- existing outputs
def _prepare_existing(kind: str, target: Path) -> Path:
    """An earlier output at ``target``: a file with the bytes ``old`` (the file a rerun writes), plus for a
    folder an unrelated ``notes.txt``; return the file a rerun replaces."""
    name = {"evaluate": None, "calibrate": "calibration.json", "compare": "comparison.json",
            "train": "train.json"}[kind]
    if name is None:
        target.write_bytes(b"old")
        return target
    target.mkdir()
    (target / name).write_bytes(b"old")
    (target / "notes.txt").write_bytes(b"mine")
    return target / name


@pytest.mark.parametrize("kind", ["evaluate", "calibrate", "compare", "train"])
def test_an_existing_output_is_replaced_only_with_force(work, tmp_path, capsys, kind):
    """Before: calibrate / compare / train / evaluate rewrote an existing output silently. Now: exit 2 and
    the old bytes kept; with --force the command's files are replaced (valid JSON) and other files kept."""
    target = tmp_path / ("out.json" if kind == "evaluate" else "out")
    replaced = _prepare_existing(kind, target)
    argv = {"evaluate": lambda: evaluate(work, target), "calibrate": lambda: calibrate(work, target),
            "compare": lambda: compare(work, target), "train": lambda: train(work, tmp_path, target)}[kind]()
    before_work = hashes(work)
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"{target} exists: choose another" in err and "pass --force" in err
    assert replaced.read_bytes() == b"old"
    assert main(argv + ["--force"]) == 0
    assert json.loads(replaced.read_text())  # the new output, complete
    if target.is_dir():
        assert (target / "notes.txt").read_bytes() == b"mine"
    assert hashes(work) == before_work and not leftovers(tmp_path) and not leftovers(work)


def test_an_existing_empty_folder_is_a_free_output(work, tmp_path):
    (tmp_path / "cal").mkdir()
    assert main(calibrate(work, tmp_path / "cal")) == 0
    assert sorted(p.name for p in (tmp_path / "cal").iterdir()) == [
        "calibration.json", "panda_calibrated.urdf", "urdf_report.json"]
    report = json.loads((tmp_path / "cal" / "urdf_report.json").read_text())
    assert report["path"] == str(tmp_path / "cal" / "panda_calibrated.urdf")  # the final path, not the staged one


def test_a_rerun_with_a_checkpoint_needs_force_or_resume(work, tmp_path, capsys):
    """An existing checkpoint of a run that does not resume would be overwritten: refused without --force."""
    (tmp_path / "ckpt.pt").write_bytes(b"old")
    argv = train(work, tmp_path, tmp_path / "run", epochs=1, checkpoint_path=str(tmp_path / "ckpt.pt"))
    assert main(argv) == 2
    assert "checkpoint" in capsys.readouterr().err and (tmp_path / "ckpt.pt").read_bytes() == b"old"
    with pytest.raises(ConfigError, match="checkpoint .*ckpt.pt exists"):
        from hybrid_felan.tools.commands.train import check_outputs, load_config

        check_outputs(load_config(tmp_path / "cfg.json"), tmp_path / "cfg.json", force=False)
    cfg = json.loads((tmp_path / "cfg.json").read_text())
    cfg["training"]["resume"] = True
    (tmp_path / "cfg.json").write_text(json.dumps(cfg))
    from hybrid_felan.tools.commands.train import check_outputs, load_config

    assert check_outputs(load_config(tmp_path / "cfg.json"), tmp_path / "cfg.json", force=False) == tmp_path / "run"


# ---------------------------------------------------------------------------------------------- unwritable
@pytest.mark.parametrize("kind", ["evaluate", "calibrate", "compare", "train"])
def test_an_output_under_a_file_is_a_clear_error(work, tmp_path, capsys, kind):
    """Before: NotADirectoryError / FileExistsError tracebacks. Now: exit 2 naming the file in the way."""
    (tmp_path / "blocker").write_bytes(b"x")
    target = tmp_path / "blocker" / "sub" / ("m.json" if kind == "evaluate" else "out")
    argv = {"evaluate": lambda: evaluate(work, target), "calibrate": lambda: calibrate(work, target),
            "compare": lambda: compare(work, target), "train": lambda: train(work, tmp_path, target)}[kind]()
    assert main(argv) == 2
    assert f"{tmp_path / 'blocker'} is not a folder" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["evaluate", "calibrate", "compare", "train"])
def test_an_unwritable_folder_is_a_clear_error(work, tmp_path, capsys, kind):
    """chmod 0o500 on the output's folder (skipped where it has no effect, e.g. as root): before a
    PermissionError traceback, now exit 2 naming the folder, before any work."""
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("chmod does not restrict this user (root)")
        target = locked / ("m.json" if kind == "evaluate" else "out")
        argv = {"evaluate": lambda: evaluate(work, target), "calibrate": lambda: calibrate(work, target),
                "compare": lambda: compare(work, target), "train": lambda: train(work, tmp_path, target)}[kind]()
        assert main(argv) == 2
        assert f"folder {locked} is not writable" in capsys.readouterr().err
        assert not list(locked.iterdir())
    finally:
        locked.chmod(0o700)


def test_an_unwritable_folder_as_os_access_reports_it(work, tmp_path, capsys, monkeypatch):
    """The same check where chmod cannot show it: ``os.access`` is what it asks (here told the folder is
    read-only); the command stops before loading anything."""
    import hybrid_felan.io as hio

    real = os.access
    monkeypatch.setattr(hio.os, "access", lambda p, mode: False if Path(p) == tmp_path else real(p, mode))
    assert main(calibrate(work, tmp_path / "cal")) == 2
    assert f"folder {tmp_path} is not writable" in capsys.readouterr().err
    assert not (tmp_path / "cal").exists()


# ---------------------------------------------------------------------------------------------- atomic writes
def test_a_failing_rename_keeps_the_previous_file_and_no_temp(tmp_path, monkeypatch):
    path = atomic_write_text(tmp_path / "calibration.json", '{"v": 1}')

    def broken(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(ConfigError, match=r"cannot write .*calibration.json: No space left on device"):
        atomic_write_text(path, '{"v": 2}')
    assert path.read_text() == '{"v": 1}' and os.listdir(tmp_path) == ["calibration.json"]


def test_a_writer_failing_midway_keeps_the_previous_file_and_no_temp(tmp_path):
    path = atomic_write_text(tmp_path / "r.urdf", "<robot/>")
    with pytest.raises(RuntimeError, match="crash"):
        with atomic_file(path, "wb") as fh:
            fh.write(b"<robot name='half")
            raise RuntimeError("crash")
    assert path.read_text() == "<robot/>" and os.listdir(tmp_path) == ["r.urdf"]


def test_a_new_file_gets_the_umask_mode_and_a_replaced_one_keeps_its_mode(tmp_path):
    mask = os.umask(0o022)
    try:
        new = atomic_write_text(tmp_path / "a.json", "{}")
        assert new.stat().st_mode & 0o777 == 0o644  # not mkstemp's 0o600
        new.chmod(0o640)
        atomic_write_text(new, "[]")
        assert new.stat().st_mode & 0o777 == 0o640 and new.read_text() == "[]"
    finally:
        os.umask(mask)


def test_calibration_result_save_is_atomic(work, tmp_path, monkeypatch):
    from hybrid_felan.calibration import CalibrationResult

    result = CalibrationResult.load(work / "cal" / "calibration.json")
    path = result.save(tmp_path / "calibration.json")
    before = path.read_bytes()
    monkeypatch.setattr(os, "replace", lambda src, dst: (_ for _ in ()).throw(OSError(5, "I/O error")))
    with pytest.raises(ConfigError, match="cannot write .*calibration.json: I/O error"):
        result.save(path)
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["calibration.json"]


def test_a_calibrate_failing_while_writing_leaves_the_previous_folder(work, tmp_path, capsys, monkeypatch):
    """Before: calibration.json was written, then the URDF writer failed (the Panda's 'would get mass -0.76')
    and the new calibration.json was left behind. Now: the URDF failure leaves the earlier folder as it was."""
    import hybrid_felan.calibration as calib

    out = tmp_path / "cal"
    assert main(calibrate(work, out)) == 0
    before = hashes(out)

    def failing_urdf(result, robot, path, **kw):
        Path(path).write_text("<robot name='half")
        raise ConfigError("cannot write body 'panda_joint7': link 'panda_link7' would get mass -0.76 <= 0")

    monkeypatch.setattr(calib, "write_calibrated_urdf", failing_urdf)
    assert main(calibrate(work, out, "--force")) == 2
    assert "would get mass -0.76" in capsys.readouterr().err
    assert hashes(out) == before and not leftovers(tmp_path)
    assert main(calibrate(work, tmp_path / "new")) == 2
    assert not (tmp_path / "new").exists() and not leftovers(tmp_path)


def test_a_compare_failing_in_a_plot_writes_no_folder(work, tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    def broken(self, *a, **kw):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", broken)
    assert main(compare(work, tmp_path / "cmp")) == 2
    assert os.listdir(tmp_path) == []


def test_a_train_failing_while_saving_leaves_no_output(work, tmp_path, monkeypatch):
    from hybrid_felan.models import nominal

    def broken(self, folder):
        (Path(folder)).mkdir(parents=True, exist_ok=True)
        (Path(folder) / "weights.pt").write_bytes(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(nominal.NominalModel, "_write_state", broken, raising=False)
    assert main(train(work, tmp_path, tmp_path / "run")) == 2
    assert sorted(os.listdir(tmp_path)) == ["cfg.json"]


def test_model_save_failing_midway_keeps_the_previous_model(work, tmp_path, monkeypatch):
    from hybrid_felan.models import load
    from hybrid_felan.models.persistence import save

    model = load(work / "run" / "model")
    folder = save(model, tmp_path / "model")
    before = hashes(folder)

    def broken(folder):
        (Path(folder) / "weights.pt").write_bytes(b"half")
        raise RuntimeError("killed")

    monkeypatch.setattr(model, "_write_state", broken)
    with pytest.raises(RuntimeError, match="killed"):
        save(model, folder)
    assert hashes(folder) == before and os.listdir(tmp_path) == ["model"]


# ---------------------------------------------------------------------------------------------- the rule itself
def test_check_output_cases(tmp_path):
    data = tmp_path / "data.npz"
    data.write_bytes(b"d")
    (tmp_path / "link.npz").symlink_to(data)
    with pytest.raises(ConfigError, match="link.npz would overwrite its input .*data.npz"):
        check_output(tmp_path / "link.npz", force=True, inputs=[data])
    with pytest.raises(ConfigError, match="would overwrite its input .*data.npz, which is inside it"):
        check_output(tmp_path, force=True, inputs=[None, data], folder=True)
    with pytest.raises(ConfigError, match="is a folder, not a file"):
        check_output(tmp_path, force=True)
    with pytest.raises(ConfigError, match="is a file, not a folder"):
        check_output(data, force=True, folder=True)
    with pytest.raises(ConfigError, match="m.json exists: choose another --output or pass --force"):
        (tmp_path / "m.json").write_text("{}")
        check_output(tmp_path / "m.json", force=False, flag="--output")
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "a.json").write_text("{}")
    with pytest.raises(ConfigError, match="would overwrite part of its input"):
        check_output(tmp_path / "in" / "a.json", force=True, inputs=[tmp_path / "in"])
    assert check_output(tmp_path / "in" / "new.json", force=False, inputs=[tmp_path / "in"]).name == "new.json"
    assert check_output(tmp_path / "a" / "b" / "c", force=False, folder=True) == tmp_path / "a" / "b" / "c"


def test_staged_folder_moves_everything_or_nothing(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with staged_folder(out) as staged:
            (staged / "a.txt").write_text("a")
            raise RuntimeError("stop")
    assert os.listdir(tmp_path) == []
    with staged_folder(out) as staged:
        (staged / "sub").mkdir()
        (staged / "sub" / "b.txt").write_text("b")
    assert (out / "sub" / "b.txt").read_text() == "b" and not leftovers(tmp_path)
