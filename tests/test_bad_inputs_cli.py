"""A sweep of bad inputs across every command of ``hybrid-felan`` (issue 10).

Each case runs the real entry point in-process (``hybrid_felan.tools.cli.main``) and must end with exit code 2,
one line on stderr starting ``hybrid-felan CMD: error:`` (no traceback; the line names the bad input where the
case says which), and every file that existed before the run byte-identical after it. Damaged inputs are made
per case from valid files written once by the commands themselves: corrupted, truncated and empty npz and JSON,
missing files, folders where files are expected, outputs equal to inputs, existing outputs without ``--force``,
an unwritable output folder (skipped as root), NaN / negative numbers, unknown keys.

Commands absent from the entry point (``import``, ``split``, ``score`` while they are being written) are skipped.
The outcome of every case is collected into a table written to ``<pytest basetemp>/bad_inputs_cli_summary.md``
(and to ``$HYBRID_FELAN_BAD_INPUTS_SUMMARY`` when set): cases per command, failures, and for each failure the
exception class and the frame that raised it.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import json
import os
import shutil
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from _model_data import one_torch_thread  # noqa: F401 (autouse fixture)
import hybrid_felan.tools.cli as cli
from hybrid_felan.data import CONTACT_FREE_KEY, TrajectoryDataset
from hybrid_felan.robots import RobotModel

RESULTS: list[dict] = []


# ---------------------------------------------------------------------------------------------- cases
@dataclass(frozen=True)
class Case:
    """``argv`` with ``{B}`` (the shared valid inputs) and ``{C}`` (this case's folder); ``setup(C, B)`` makes
    the damaged input; ``names``: text the error line must contain (any case; ``{C}`` / ``{B}`` expanded)."""

    command: str
    id: str
    argv: tuple[str, ...]
    setup: Callable | None = None
    names: str | None = None
    needs_non_root: bool = False

    @property
    def key(self) -> str:
        return f"{self.command}:{self.id}"


def garbage(name: str, n: int = 2048):
    """Random bytes (not a zip, not JSON) at ``{C}/name``."""
    def make(c: Path, b: Path):
        (c / name).write_bytes(np.random.default_rng(0).integers(0, 256, n, dtype=np.uint8).tobytes())
    return make


def truncated(src: str, name: str, fraction: float = 0.5):
    """The first ``fraction`` of the valid file ``{B}/src`` at ``{C}/name``."""
    def make(c: Path, b: Path):
        data = (b / src).read_bytes()
        (c / name).write_bytes(data[: int(len(data) * fraction)])
    return make


def flipped(src: str, name: str):
    """``{B}/src`` with 64 bytes in its middle inverted (a zip whose member fails its CRC) at ``{C}/name``."""
    def make(c: Path, b: Path):
        data = bytearray((b / src).read_bytes())
        mid = len(data) // 2
        data[mid:mid + 64] = bytes(255 - x for x in data[mid:mid + 64])
        (c / name).write_bytes(bytes(data))
    return make


def text(name: str, content: str):
    def make(c: Path, b: Path):
        (c / name).parent.mkdir(parents=True, exist_ok=True)
        (c / name).write_text(content)
    return make


def folder(name: str):
    def make(c: Path, b: Path):
        (c / name).mkdir(parents=True)
    return make


def copy(src: str, name: str, edit: Callable | None = None):
    """``{B}/src`` (file or folder) at ``{C}/name``; ``edit(path)`` changes the copy."""
    def make(c: Path, b: Path):
        (shutil.copytree if (b / src).is_dir() else shutil.copy)(b / src, c / name)
        if edit is not None:
            edit(c / name)
    return make


def json_edit(change: Callable):
    """An edit for :func:`copy`: load the JSON file, ``change(obj)`` (returns the new object or None), write."""
    def edit(path: Path):
        obj = json.loads(path.read_text())
        new = change(obj)
        path.write_text(json.dumps(obj if new is None else new))
    return edit


def unwritable(name: str):
    def make(c: Path, b: Path):
        (c / name).mkdir()
        os.chmod(c / name, 0o555)
    return make


def both(*makers):
    def make(c: Path, b: Path):
        for m in makers:
            m(c, b)
    return make


def npz_variants(command: str, argv: Callable[[str], tuple], valid: str, flag: str) -> list[Case]:
    """The damaged-file cases of one npz input: ``argv(path)`` is the command line with the input at ``path``."""
    return [
        Case(command, f"{flag}-garbage-npz", argv("{C}/bad.npz"), garbage("bad.npz"), "bad.npz"),
        Case(command, f"{flag}-truncated-npz", argv("{C}/cut.npz"), truncated(valid, "cut.npz"), "cut.npz"),
        Case(command, f"{flag}-flipped-npz", argv("{C}/flip.npz"), flipped(valid, "flip.npz"), "flip.npz"),
        Case(command, f"{flag}-empty-npz", argv("{C}/empty.npz"), text("empty.npz", ""), "empty.npz"),
        Case(command, f"{flag}-missing-npz", argv("{C}/missing.npz"), None, "missing.npz"),
        Case(command, f"{flag}-folder-npz", argv("{C}/dir.npz"), folder("dir.npz"), "dir.npz"),
        Case(command, f"{flag}-json-as-npz", argv("{C}/json.npz"), text("json.npz", '{"q": [1, 2]}'), "json.npz"),
    ]


def json_variants(command: str, argv: Callable[[str], tuple], flag: str, *, wrong_type: str = "[1, 2]") -> list[Case]:
    """The damaged-file cases of one JSON input."""
    return [
        Case(command, f"{flag}-invalid-json", argv("{C}/bad.json"), text("bad.json", '{"a": '), "bad.json"),
        Case(command, f"{flag}-empty-json", argv("{C}/empty.json"), text("empty.json", ""), "empty.json"),
        Case(command, f"{flag}-wrong-type-json", argv("{C}/list.json"), text("list.json", wrong_type), "list.json"),
        Case(command, f"{flag}-binary-json", argv("{C}/bin.json"), garbage("bin.json", 300), "bin.json"),
        Case(command, f"{flag}-missing-json", argv("{C}/missing.json"), None, "missing.json"),
        Case(command, f"{flag}-folder-json", argv("{C}/dir.json"), folder("dir.json"), "dir.json"),
    ]


def _cases() -> list[Case]:
    cases: list[Case] = []
    add = cases.extend

    # info -------------------------------------------------------------------------------------------
    add([Case("info", "unknown-robot", ("info", "spot"), None, "spot"),
         Case("info", "missing-urdf", ("info", "{C}/arm.urdf"), None, "arm.urdf"),
         Case("info", "empty-urdf", ("info", "{C}/arm.urdf"), text("arm.urdf", ""), "arm.urdf"),
         Case("info", "garbage-urdf", ("info", "{C}/arm.urdf"), garbage("arm.urdf"), "arm.urdf"),
         Case("info", "not-xml-urdf", ("info", "{C}/arm.urdf"), text("arm.urdf", "<robot name='x'><link"), "arm.urdf"),
         Case("info", "folder-urdf", ("info", "{C}/arm.urdf"), folder("arm.urdf"), "arm.urdf"),
         Case("info", "lock-unknown-joint", ("info", "panda", "--lock", "elbow"), None, "elbow")])

    # simulate ---------------------------------------------------------------------------------------
    sim = ("simulate", "--robot", "panda", "--scenario", "excitation", "--samples", "50", "--trajectories", "1",
           "--no-progress")
    add([Case("simulate", "samples-negative", (*sim, "--samples", "-5", "--out", "{C}/o.npz"), None, "samples"),
         Case("simulate", "samples-zero", (*sim, "--samples", "0", "--out", "{C}/o.npz"), None, "samples"),
         Case("simulate", "trajectories-zero", (*sim, "--trajectories", "0", "--out", "{C}/o.npz"), None,
              "trajectories"),
         Case("simulate", "seed-negative", (*sim, "--seed", "-1", "--out", "{C}/o.npz"), None, "seed"),
         Case("simulate", "perturb-nan", (*sim, "--perturb", "nan", "--out", "{C}/o.npz"), None, "perturb"),
         Case("simulate", "perturb-5", (*sim, "--perturb", "5", "--out", "{C}/o.npz"), None, "perturb"),
         Case("simulate", "payload-mass-negative", (*sim, "--payload-mass", "-1", "--out", "{C}/o.npz"), None,
              "payload"),
         Case("simulate", "duration-nan", ("simulate", "--robot", "panda", "--scenario", "free_floating",
                                           "--duration", "nan", "--no-progress", "--out", "{C}/o.npz"), None,
              "duration"),
         Case("simulate", "dt-zero", (*sim, "--dt", "0", "--out", "{C}/o.npz"), None, "dt"),
         Case("simulate", "unknown-set-key", (*sim, "--set", "colour=1", "--out", "{C}/o.npz"), None, "colour"),
         Case("simulate", "set-without-equals", (*sim, "--set", "samples", "--out", "{C}/o.npz"), None, "--set"),
         Case("simulate", "unknown-robot", ("simulate", "--robot", "spot", "--scenario", "excitation",
                                            "--out", "{C}/o.npz"), None, "spot"),
         Case("simulate", "unknown-scenario", ("simulate", "--robot", "panda", "--scenario", "dance",
                                               "--out", "{C}/o.npz"), None, "dance"),
         Case("simulate", "out-exists", (*sim, "--out", "{C}/o.npz"), text("o.npz", "keep"), "o.npz"),
         Case("simulate", "out-is-folder", (*sim, "--out", "{C}/o.npz"), folder("o.npz"), "o.npz"),
         Case("simulate", "out-unwritable", (*sim, "--out", "{C}/ro/o.npz"), unwritable("ro"), "ro",
              needs_non_root=True),
         Case("simulate", "config-unknown-key", ("simulate", "--config", "{C}/s.json", "--out", "{C}/o.npz"),
              text("s.json", json.dumps({"robot": "panda", "scenario": "excitation", "colour": 1})), "colour")])
    add(json_variants("simulate", lambda p: ("simulate", "--config", p, "--out", "{C}/o.npz"), "config"))

    # train ------------------------------------------------------------------------------------------
    def train_cfg(**over):
        cfg = {"model": {"family": "delan", "settings": {"width": 4, "depth": 1}}, "robot": "panda",
               "data": {"train": ["{B}/data.npz"], "val": None}, "training": {"epochs": 1}, "output": "{C}/run"}
        cfg.update(over)
        return json.dumps(cfg)

    def cfg_case(cid, names=None, setup=None, needs_non_root=False, **over):
        make = text("cfg.json", train_cfg(**over).replace("{B}", "BASE").replace("{C}", "CASE"))

        def fill(c, b):
            make(c, b)
            (c / "cfg.json").write_text((c / "cfg.json").read_text().replace("BASE", str(b)).replace("CASE", str(c)))
            if setup is not None:
                setup(c, b)
        return Case("train", cid, ("train", "--config", "{C}/cfg.json", "--no-progress"), fill, names,
                    needs_non_root)

    add(json_variants("train", lambda p: ("train", "--config", p, "--no-progress"), "config"))
    add([cfg_case("unknown-top-key", "colour", colour=1),
         cfg_case("unknown-training-key", "epoch", training={"epoch": 3}),
         cfg_case("epochs-negative", "epochs", training={"epochs": -1}),
         cfg_case("lr-nan", "lr", training={"lr": float("nan")}),
         cfg_case("lr-negative", "lr", training={"lr": -0.1}),
         cfg_case("batch-size-zero", "batch_size", training={"batch_size": 0}),
         cfg_case("unknown-family", "felan_x", model={"family": "felan_x"}),
         cfg_case("unknown-setting", "colour", model={"family": "delan", "settings": {"colour": 1}}),
         cfg_case("width-negative", "width", model={"family": "delan", "settings": {"width": -4}}),
         cfg_case("unknown-robot", "spot", robot="spot"),
         cfg_case("robot-urdf-missing", "arm.urdf", robot={"urdf": "{C}/arm.urdf", "floating_base": False}),
         cfg_case("output-is-the-data", "data.npz", output="{B}/data.npz"),
         cfg_case("output-is-the-config", "cfg.json", output="{C}/cfg.json"),
         cfg_case("checkpoint-is-the-data", "data.npz", training={"epochs": 1, "checkpoint_path": "{B}/data.npz"}),
         cfg_case("output-exists", "run", setup=text("run/keep.txt", "keep")),
         cfg_case("output-unwritable", "ro", output="{C}/ro/run", setup=unwritable("ro"), needs_non_root=True),
         cfg_case("data-of-another-robot", "z1", robot="z1"),
         cfg_case("train-list-empty", "train", data={"train": [], "val": None})])
    for v in npz_variants("train", lambda p: (p,), "data.npz", "data"):
        def fill(c, b, v=v):
            v.setup(c, b) if v.setup else None
            (c / "cfg.json").write_text(train_cfg(data={"train": [v.argv[0].replace("{C}", str(c))], "val": None})
                                        .replace("{B}", str(b)).replace("{C}", str(c)))
        cases.append(Case("train", v.id, ("train", "--config", "{C}/cfg.json", "--no-progress"), fill, v.names))
    resume_cfg = json.dumps({"model": {"family": "delan"}, "robot": "panda", "data": {"train": "data.npz"},
                             "output": "run"})
    add([Case("train", "resume-without-checkpoint", ("train", "--config", "{C}/cfg.json", "--resume"),
              both(text("cfg.json", resume_cfg), copy("data.npz", "data.npz")), "nothing to resume")])

    # evaluate ---------------------------------------------------------------------------------------
    ev = ("evaluate", "--model", "{B}/run", "--data", "{B}/data.npz")
    add(npz_variants("evaluate", lambda p: ("evaluate", "--model", "{B}/run", "--data", p,
                                            "--output", "{C}/m.json"), "data.npz", "data"))
    add(npz_variants("evaluate", lambda p: (*ev, "--true", p, "--output", "{C}/m.json"), "data.npz", "true"))
    add(json_variants("evaluate", lambda p: (*ev, "--true", p, "--output", "{C}/m.json"), "true-json"))
    for cid, setup in [
            ("model-json-corrupt", both(folder("m"), text("m/model.json", '{"format": '))),
            ("model-json-empty", both(folder("m"), text("m/model.json", ""))),
            ("model-json-unknown-key", copy("run/model", "m", lambda p: json_edit(lambda d: d.update(x=1))(
                p / "model.json"))),
            ("model-json-unknown-family", copy("run/model", "m", lambda p: json_edit(
                lambda d: d.update(family="felan_x"))(p / "model.json"))),
            ("model-json-bad-settings", copy("run/model", "m", lambda p: json_edit(
                lambda d: d["settings"].update(width=-3))(p / "model.json"))),
            ("model-weights-missing", copy("run/model", "m", lambda p: (p / "weights.pt").unlink())),
            ("model-weights-garbage", both(copy("run/model", "m"), garbage("m/weights.pt"))),
            ("model-weights-truncated", both(copy("run/model", "m"), truncated("run/model/weights.pt",
                                                                               "m/weights.pt"))),
            ("model-weights-folder", copy("run/model", "m", lambda p: ((p / "weights.pt").unlink(),
                                                                         (p / "weights.pt").mkdir()))),
            ("model-empty-folder", folder("m"))]:
        cases.append(Case("evaluate", cid, ("evaluate", "--model", "{C}/m", "--data", "{B}/data.npz",
                                            "--output", "{C}/out.json"), setup, "m"))
    add([Case("evaluate", "model-missing", ("evaluate", "--model", "{C}/nothing", "--data", "{B}/data.npz"), None,
              "nothing"),
         Case("evaluate", "output-is-the-data", (*ev, "--output", "{B}/data.npz"), None, "data.npz"),
         Case("evaluate", "output-is-model-json", (*ev, "--output", "{B}/run/model/model.json"), None, "model.json"),
         Case("evaluate", "output-exists", (*ev, "--output", "{C}/m.json"), text("m.json", "{}"), "m.json"),
         Case("evaluate", "output-unwritable", (*ev, "--output", "{C}/ro/m.json"), unwritable("ro"), "ro",
              needs_non_root=True),
         Case("evaluate", "data-of-another-robot", ("evaluate", "--model", "{B}/run", "--data", "{B}/contact.npz",
                                                    "--output", "{C}/m.json"), None, "b1"),
         Case("evaluate", "motionless-data", ("evaluate", "--model", "{B}/run", "--data", "{B}/still.npz",
                                              "--output", "{C}/m.json"), None, "not computable"),
         Case("evaluate", "true-spec-unknown-key", (*ev, "--true", "{C}/t.json", "--output", "{C}/m.json"),
              text("t.json", json.dumps({"robot": "panda", "colour": 1})), "colour"),
         Case("evaluate", "true-spec-nan-bound", (*ev, "--true", "{C}/t.json", "--output", "{C}/m.json"),
              text("t.json", '{"robot": "panda", "bounds": {"mass": NaN}}'), "mass"),
         Case("evaluate", "true-of-another-robot", (*ev, "--true", "{B}/contact.npz", "--output", "{C}/m.json"),
              None, "b1")])

    # calibrate --------------------------------------------------------------------------------------
    cal = ("calibrate", "--robot", "panda", "--free", "payload")
    add(npz_variants("calibrate", lambda p: (*cal, "--data", p, "--out", "{C}/cal"), "data.npz", "data"))
    add(json_variants("calibrate", lambda p: (*cal, "--data", "{B}/data.npz", "--prior", p, "--out", "{C}/cal"),
                      "prior"))
    c0 = (*cal, "--data", "{B}/data.npz")
    add([Case("calibrate", "unknown-robot", ("calibrate", "--robot", "spot", "--data", "{B}/data.npz", "--free",
                                             "payload", "--out", "{C}/cal"), None, "spot"),
         Case("calibrate", "bad-free", ("calibrate", "--robot", "panda", "--data", "{B}/data.npz", "--free",
                                        "bodies:elbow", "--out", "{C}/cal"), None, "elbow"),
         Case("calibrate", "mass-bounds-negative", (*c0, "--mass-bounds", "-1", "2", "--out", "{C}/cal"), None,
              "mass-bounds"),
         Case("calibrate", "mass-bounds-nan", (*c0, "--mass-bounds", "nan", "2", "--out", "{C}/cal"), None,
              "mass-bounds"),
         Case("calibrate", "total-mass-negative", (*c0, "--total-mass", "-3", "--out", "{C}/cal"), None,
              "total-mass"),
         Case("calibrate", "box-margin-nan", (*c0, "--box-margin", "nan", "--out", "{C}/cal"), None, "box-margin"),
         Case("calibrate", "prior-weight-negative", (*c0, "--prior-weight", "-1", "--out", "{C}/cal"), None,
              "prior-weight"),
         Case("calibrate", "out-is-the-data", (*c0, "--out", "{B}/data.npz"), None, "data.npz"),
         Case("calibrate", "out-is-the-prior-folder", (*c0, "--prior", "{C}/cal/calibration.json", "--out",
                                                       "{C}/cal", "--force"), copy("cal", "cal"), "cal"),
         Case("calibrate", "out-exists", (*c0, "--out", "{C}/cal"), text("cal/keep.txt", "keep"), "cal"),
         Case("calibrate", "out-unwritable", (*c0, "--out", "{C}/ro/cal"), unwritable("ro"), "ro",
              needs_non_root=True),
         Case("calibrate", "data-of-another-robot", (*cal, "--data", "{B}/contact.npz", "--out", "{C}/cal"), None,
              "b1"),
         Case("calibrate", "motionless-data", ("calibrate", "--robot", "panda", "--free", "all", "--data",
                                               "{B}/still.npz", "--out", "{C}/cal"), None, "no generalised-force row")])

    # compare ----------------------------------------------------------------------------------------
    cmp0 = ("compare", "--robot", "panda", "--calibration", "{B}/cal/calibration.json")
    add(json_variants("compare", lambda p: ("compare", "--robot", "panda", "--calibration", p, "--out", "{C}/cmp"),
                      "calibration"))
    add([Case("compare", "calibration-unknown-key", ("compare", "--robot", "panda", "--calibration", "{C}/c.json",
                                                     "--out", "{C}/cmp"),
              copy("cal/calibration.json", "c.json", json_edit(lambda d: d.update(colour=1))), "c.json"),
         Case("compare", "calibration-missing-key", ("compare", "--robot", "panda", "--calibration", "{C}/c.json",
                                                     "--out", "{C}/cmp"),
              copy("cal/calibration.json", "c.json", json_edit(lambda d: d.pop(next(iter(d))))), "c.json"),
         Case("compare", "calibration-of-another-robot", ("compare", "--robot", "z1", "--calibration",
                                                          "{B}/cal/calibration.json", "--out", "{C}/cmp"), None,
              "z1")])
    add(npz_variants("compare", lambda p: (*cmp0, "--true", p, "--out", "{C}/cmp"), "data.npz", "true"))
    add(json_variants("compare", lambda p: (*cmp0, "--true", p, "--out", "{C}/cmp"), "true-json"))
    add([Case("compare", "model-missing", (*cmp0, "--model", "{C}/nothing", "--out", "{C}/cmp"), None, "nothing"),
         Case("compare", "model-unknown-family", (*cmp0, "--model", "felan_x:{B}/run", "--out", "{C}/cmp"), None,
              "felan_x"),
         Case("compare", "model-json-corrupt", (*cmp0, "--model", "{C}/m", "--out", "{C}/cmp"),
              both(folder("m"), text("m/model.json", "{")), "m"),
         Case("compare", "model-weights-garbage", (*cmp0, "--model", "{C}/m", "--out", "{C}/cmp"),
              both(copy("run/model", "m"), garbage("m/weights.pt")), "m"),
         Case("compare", "out-is-calibration-folder", (*cmp0, "--out", "{B}/cal", "--force"), None, "cal"),
         Case("compare", "out-exists", (*cmp0, "--out", "{C}/cmp"), text("cmp/keep.txt", "keep"), "cmp"),
         Case("compare", "out-is-a-file", (*cmp0, "--out", "{C}/cmp"), text("cmp", "keep"), "cmp"),
         Case("compare", "truth-of-another-robot", (*cmp0, "--true", "{B}/contact.npz", "--out", "{C}/cmp"), None,
              "b1")])

    # encode-can -------------------------------------------------------------------------------------
    add(npz_variants("encode-can", lambda p: ("encode-can", "--data", p, "--out", "{C}/r.log"), "contact.npz",
                     "data"))
    add(json_variants("encode-can", lambda p: ("encode-can", "--data", "{B}/contact.npz", "--mapping", p,
                                               "--out", "{C}/r.log"), "mapping"))
    enc = ("encode-can", "--data", "{B}/contact.npz")
    add([Case("encode-can", "out-is-the-data", (*enc, "--out", "{B}/contact.npz"), None, "contact.npz"),
         Case("encode-can", "out-exists", (*enc, "--out", "{C}/r.log"), text("r.log", "keep"), "r.log"),
         Case("encode-can", "seed-negative", (*enc, "--seed", "-1", "--out", "{C}/r.log"), None, "seed"),
         Case("encode-can", "trajectory-out-of-range", (*enc, "--trajectory", "99", "--out", "{C}/r.log"), None,
              "99"),
         Case("encode-can", "unknown-set-key", (*enc, "--set", "colour=1", "--out", "{C}/r.log"), None, "colour"),
         Case("encode-can", "mapping-unknown-key", (*enc, "--mapping", "{C}/m.json", "--out", "{C}/r.log"),
              copy("b1.mapping.json", "m.json", json_edit(lambda d: d.update(colour=1))), "colour")])

    # simulate-can -----------------------------------------------------------------------------------
    sc = ("simulate-can", "--robot", "b1", "--scenario", "stand", "--no-progress")
    add([Case("simulate-can", f"{flag.strip('-')}-{label}", (*sc, flag, value, "--out", "{C}/r.log"), None,
              flag.strip("-"))
         for flag, value, label in [("--duration", "nan", "nan"), ("--duration", "-1", "neg"),
                                    ("--duration", "0", "zero"), ("--perturb", "nan", "nan"),
                                    ("--perturb", "5", "5"), ("--payload-ratio", "-1", "neg"),
                                    ("--seed", "-1", "neg")]])
    add([Case("simulate-can", "unknown-robot", ("simulate-can", "--robot", "spot", "--out", "{C}/r.log"), None,
              "spot"),
         Case("simulate-can", "unknown-set-key", (*sc, "--set", "colour=1", "--out", "{C}/r.log"), None, "colour"),
         Case("simulate-can", "out-exists", (*sc, "--duration", "0.05", "--out", "{C}/r.log"), text("r.log", "keep"),
              "r.log"),
         Case("simulate-can", "out-is-a-folder", (*sc, "--duration", "0.05", "--out", "{C}/r.log"),
              folder("r.log"), "r.log")])

    # estimate ---------------------------------------------------------------------------------------
    def est_log(p):
        return ("estimate", "--log", p, "--mapping", "{B}/b1.mapping.json", "--no-progress", "--out", "{C}/est")

    add([Case("estimate", "log-garbage", est_log("{C}/r.log"), garbage("r.log"), "r.log"),
         Case("estimate", "log-empty", est_log("{C}/r.log"), text("r.log", ""), "r.log"),
         Case("estimate", "log-missing", est_log("{C}/r.log"), None, "r.log"),
         Case("estimate", "log-folder", est_log("{C}/r.log"), folder("r.log"), "r.log")])
    est = ("estimate", "--log", "{B}/b1.log", "--no-progress")
    add(json_variants("estimate", lambda p: (*est, "--mapping", p, "--out", "{C}/est"), "mapping"))
    add(npz_variants("estimate", lambda p: (*est, "--truth", p, "--out", "{C}/est"), "b1.truth.npz", "truth")[:5])
    add(json_variants("estimate", lambda p: (*est, "--config", p, "--out", "{C}/est"), "config")[:3])
    add([Case("estimate", "model-file-garbage", (*est, "--model", "{C}/m.npz", "--out", "{C}/est"),
              garbage("m.npz"), "m.npz"),
         Case("estimate", "model-missing", (*est, "--model", "{C}/m.npz", "--out", "{C}/est"), None, "m.npz"),
         Case("estimate", "unknown-estimator", (*est, "--estimators", "ekf,magic", "--out", "{C}/est"), None,
              "magic"),
         Case("estimate", "tick-zero", (*est, "--tick", "0", "--out", "{C}/est"), None, "tick"),
         Case("estimate", "tick-nan", (*est, "--tick", "nan", "--out", "{C}/est"), None, "tick"),
         Case("estimate", "unknown-set-key", (*est, "--set", "colour=1", "--out", "{C}/est"), None, "colour"),
         Case("estimate", "set-nan", (*est, "--set", "chi2_gate=NaN", "--out", "{C}/est"), None, "chi2_gate"),
         Case("estimate", "out-is-the-log", (*est, "--out", "{B}/b1.log", "--force"), None, "b1.log"),
         Case("estimate", "out-holds-the-log", ("estimate", "--log", "{C}/d/r.log", "--mapping",
                                                "{B}/b1.mapping.json", "--no-progress", "--out", "{C}/d", "--force"),
              both(folder("d"), copy("b1.log", "d/r.log")), "r.log"),
         Case("estimate", "out-exists", (*est, "--out", "{C}/est"), text("est/keep.txt", "keep"), "est")])

    # import / split / score (when present) ----------------------------------------------------------
    add([Case("import", "csv-missing", ("import", "--csv", "{C}/d.csv", "--robot", "panda", "--map",
                                        "q=q1..q7", "--map", "tau=t1..t7", "--out", "{C}/o.npz"), None, "d.csv"),
         Case("import", "csv-empty", ("import", "--csv", "{C}/d.csv", "--robot", "panda", "--map", "q=q1..q7",
                                      "--map", "tau=t1..t7", "--out", "{C}/o.npz"), text("d.csv", ""), "d.csv"),
         Case("import", "csv-garbage", ("import", "--csv", "{C}/d.csv", "--robot", "panda", "--map", "q=q1..q7",
                                        "--map", "tau=t1..t7", "--out", "{C}/o.npz"), garbage("d.csv"), "d.csv"),
         Case("import", "csv-folder", ("import", "--csv", "{C}/d.csv", "--robot", "panda", "--map", "q=q1..q7",
                                       "--map", "tau=t1..t7", "--out", "{C}/o.npz"), folder("d.csv"), "d.csv"),
         Case("import", "csv-unknown-column", ("import", "--csv", "{C}/d.csv", "--robot", "panda", "--map",
                                               "q=q1..q7", "--map", "tau=x1..x7", "--out", "{C}/o.npz"),
              text("d.csv", "t," + ",".join(f"q{i}" for i in range(1, 8)) + "\n0," + ",".join(["0"] * 7) + "\n"),
              "x1"),
         Case("import", "out-is-the-csv", ("import", "--csv", "{C}/d.csv", "--robot", "panda", "--map", "q=q1..q7",
                                           "--map", "tau=t1..t7", "--out", "{C}/d.csv", "--force"),
              text("d.csv", "t,q1\n0,0\n"), "d.csv"),
         Case("import", "candump-garbage", ("import", "--candump", "{C}/r.log", "--robot", "panda", "--out",
                                            "{C}/o.npz"), garbage("r.log"), "r.log")])
    add(npz_variants("split", lambda p: ("split", "--data", p, "--out-train", "{C}/a.npz", "--out-test",
                                         "{C}/b.npz"), "data.npz", "data")[:4])
    sp = ("split", "--data", "{B}/data.npz")
    add([Case("split", "fraction-nan", (*sp, "--train-fraction", "nan", "--out-train", "{C}/a.npz", "--out-test",
                                        "{C}/b.npz"), None, "train-fraction"),
         Case("split", "fraction-above-one", (*sp, "--train-fraction", "1.5", "--out-train", "{C}/a.npz",
                                              "--out-test", "{C}/b.npz"), None, "train-fraction"),
         Case("split", "every-zero", (*sp, "--every", "0", "--out-train", "{C}/a.npz", "--out-test", "{C}/b.npz"),
              None, "every"),
         Case("split", "out-is-the-data", (*sp, "--out-train", "{B}/data.npz", "--out-test", "{C}/b.npz",
                                           "--force"), None, "data.npz"),
         Case("split", "outs-equal", (*sp, "--out-train", "{C}/a.npz", "--out-test", "{C}/a.npz"), None, "a.npz")])
    sco = ("score", "--calibration", "{B}/cal/calibration.json")
    add(npz_variants("score", lambda p: (*sco, "--data", p, "--out", "{C}/s.json"), "data.npz", "data")[:4])
    add(json_variants("score", lambda p: ("score", "--calibration", p, "--data", "{B}/data.npz",
                                          "--out", "{C}/s.json"), "calibration")[:4])
    add([Case("score", "out-is-the-data", (*sco, "--data", "{B}/data.npz", "--out", "{B}/data.npz", "--force"),
              None, "data.npz"),
         Case("score", "motionless-data", (*sco, "--data", "{B}/still.npz", "--out", "{C}/s.json"), None,
              "motionless"),
         Case("score", "data-of-another-robot", (*sco, "--data", "{B}/contact.npz", "--out", "{C}/s.json"), None,
              "b1")])
    keys = [c.key for c in cases]
    assert len(keys) == len(set(keys)), sorted(k for k in keys if keys.count(k) > 1)
    return cases


CASES = _cases()

#: failures in files this sweep's author does not own, reported with their owners' fix; strict: a fix turns the
#: case into an XPASS failure, so the entry goes when the fix lands
KNOWN = {
}


# ---------------------------------------------------------------------------------------------- fixtures
def _present() -> dict:
    return {k: v for k, v in cli.COMMANDS.items() if importlib.util.find_spec(v) is not None}


@pytest.fixture(scope="module", autouse=True)
def present_commands():
    """The entry point with the subcommands whose modules exist (others are being written)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cli, "COMMANDS", _present())
        yield


def _run(argv) -> tuple[int | None, str, str, BaseException | None]:
    out, err = io.StringIO(), io.StringIO()
    rc, exc = None, None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = cli.main([str(a) for a in argv])
        except SystemExit as e:  # argparse
            rc = e.code if isinstance(e.code, int) else 2
        except Exception as e:  # noqa: BLE001 - what the sweep is looking for
            exc = e
    return rc, out.getvalue(), err.getvalue(), exc


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """Valid inputs, written by the commands: a Panda excitation run, a nominal model trained on it, a
    calibration, a motionless Panda data set, a B1 contact run and a B1 CAN log with its truth and mapping."""
    b = tmp_path_factory.mktemp("bad_inputs_base")
    steps = [
        ("simulate", "--robot", "panda", "--scenario", "excitation", "--samples", "150", "--trajectories", "1",
         "--payload-mass", "1.0", "--no-progress", "--out", b / "data.npz"),
        ("simulate", "--robot", "b1", "--scenario", "contact", "--duration", "0.1", "--no-progress",
         "--out", b / "contact.npz"),
        ("calibrate", "--robot", "panda", "--data", b / "data.npz", "--free", "payload", "--out", b / "cal"),
        ("simulate-can", "--robot", "b1", "--scenario", "stand", "--duration", "0.1", "--no-progress",
         "--out", b / "b1.log"),
    ]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cli, "COMMANDS", _present())
        for argv in steps:
            rc, out, err, exc = _run(argv)
            assert rc == 0 and exc is None, (argv, err, exc)
        (b / "cfg.json").write_text(json.dumps({"model": {"family": "delan", "settings": {"width": 4, "depth": 1}},
                                                "robot": "panda", "data": {"train": "data.npz"},
                                                "training": {"epochs": 1}, "output": "run"}))
        rc, out, err, exc = _run(("train", "--config", b / "cfg.json", "--no-progress"))
        assert rc == 0 and exc is None, (err, exc)
    panda = RobotModel.from_name("panda")
    n = 40
    q = np.repeat(panda.neutral()[None] + 0.3, n, axis=0)
    zeros = np.zeros((n, panda.nv))
    TrajectoryDataset(t=0.01 * np.arange(n), q=q, v=zeros, a=zeros, tau=panda.gravity(q), robot="panda",
                      metadata={CONTACT_FREE_KEY: True}).save(b / "still.npz")
    return b


@pytest.fixture(scope="module", autouse=True)
def summary(tmp_path_factory):
    """After the module: the table of outcomes (cases per command, failures with their exception classes)."""
    yield
    if not RESULTS:
        return
    per: dict[str, list[dict]] = {}
    for r in RESULTS:
        per.setdefault(r["command"], []).append(r)
    lines = ["# hybrid-felan bad-input sweep", "", "| command | cases | pass | fail | skipped |",
             "|---|---|---|---|---|"]
    for cmd, rs in per.items():
        lines.append(f"| {cmd} | {len(rs)} | {sum(r['status'] == 'pass' for r in rs)} | "
                     f"{sum(r['status'] == 'fail' for r in rs)} | {sum(r['status'] == 'skip' for r in rs)} |")
    fails = [r for r in RESULTS if r["status"] == "fail"]
    lines += ["", f"total {len(RESULTS)} cases, {len(fails)} failing", "", "## Failures", ""]
    for r in fails:
        lines.append(f"- `{r['case']}`: {r['problem']}")
        if r.get("traceback"):
            lines += ["", "```", r["traceback"].rstrip(), "```", ""]
    text_out = "\n".join(lines) + "\n"
    targets = [tmp_path_factory.getbasetemp() / "bad_inputs_cli_summary.md"]
    if os.environ.get("HYBRID_FELAN_BAD_INPUTS_SUMMARY"):
        targets.append(Path(os.environ["HYBRID_FELAN_BAD_INPUTS_SUMMARY"]))
    for t in targets:
        t.write_text(text_out)
    sys.__stderr__.write(f"\nbad-input sweep: {len(RESULTS)} cases, {len(fails)} failing; table in {targets[-1]}\n")


def _snapshot(*folders: Path) -> dict[Path, str]:
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for f in folders for p in sorted(f.rglob("*"))
            if p.is_file()}


def _short_traceback(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if "/work/" in f.filename or "hybrid_felan" in f.filename] or frames
    last = ours[-3:]
    body = "".join(traceback.format_list(last))
    return body + f"{type(exc).__module__}.{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"


# ---------------------------------------------------------------------------------------------- the sweep
@pytest.mark.parametrize("case", CASES, ids=[c.key for c in CASES])
def test_bad_input_exits_2_with_one_line_and_leaves_inputs_alone(case, base, tmp_path, request):
    record = {"command": case.command, "case": case.key, "status": "pass"}
    RESULTS.append(record)
    if case.key in KNOWN:
        request.applymarker(pytest.mark.xfail(strict=True, reason=KNOWN[case.key]))
    if case.command not in cli.COMMANDS:
        record["status"] = "skip"
        pytest.skip(f"command {case.command!r} is not in this build of the entry point")
    if case.needs_non_root and os.geteuid() == 0:
        record["status"] = "skip"
        pytest.skip("root writes into read-only folders: the unwritable-folder case needs another user")
    c = tmp_path
    if case.setup is not None:
        case.setup(c, base)
    argv = [a.replace("{B}", str(base)).replace("{C}", str(c)) for a in case.argv]
    before = _snapshot(base, c)
    try:
        rc, out, err, exc = _run(argv)
        after = _snapshot(base, c)
    finally:
        for p in c.rglob("*"):  # let pytest clean up after the unwritable cases
            if p.is_dir():
                os.chmod(p, 0o755)
    problems = []
    if exc is not None:
        record["traceback"] = _short_traceback(exc)
        problems.append(f"traceback {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"[:300])
    else:
        lines = err.strip().splitlines()
        prefix = f"hybrid-felan {case.command}: error:"
        if rc != 2:
            problems.append(f"exit code {rc} (stderr: {err.strip()[-200:]!r})")
        elif "Traceback" in err:
            problems.append("a traceback on stderr")
        else:
            errors = [line for line in lines if line.startswith(prefix)]
            if len(errors) != 1 or any(line.startswith("usage:") for line in lines):
                problems.append(f"stderr is not one '{prefix}' line: {err.strip()[-300:]!r}")
            elif case.names and case.names.replace("{C}", str(c)).replace("{B}", str(base)).lower() \
                    not in errors[0].lower():
                problems.append(f"the message does not name {case.names!r}: {errors[0][:300]!r}")
    changed = sorted(str(p.relative_to(base if base in p.parents else c)) for p in before
                     if after.get(p) != before[p])
    if changed:
        problems.append(f"inputs changed: {changed}")
    if problems:
        record["status"] = "fail"
        record["problem"] = "; ".join(problems) + (f" [known: {KNOWN[case.key]}]" if case.key in KNOWN else "")
    assert not problems, record["problem"] + ("\n" + record.get("traceback", ""))
