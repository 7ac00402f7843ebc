"""``hybrid-felan train --config cfg.json``: fit a registered model family on saved data sets.

The config is JSON with these keys (unknown keys are errors, missing optional ones take their defaults;
relative paths are relative to the config file)::

    {
      "model":    {"family": "<registered family>", "settings": {<fields of the family's Settings>}},
      "robot":    "b1_z1"  |  {"urdf": "...", "floating_base": true, "locked_joints": [...]}  |  [several],
      "data":     {"train": ["train.npz", ...], "val": ["val.npz", ...] or null},
      "training": {<TrainingConfig fields>} or null,      (optional; null for a family that does not train)
      "output":   "runs/my_model"
    }

A robot is a catalogue name or a ``RobotSource`` (``hybrid_felan.robots.source``). Several robots (a list)
make a multi-robot fit (the modular FeLaN's combined data): the training files are then grouped into a
``DatasetCollection``. Every ``training`` key is optional (missing ones take the ``TrainingConfig``
defaults; unknown ones are errors). The output folder receives ``config.json`` (the resolved config), the
model (``model/``, readable by ``hybrid_felan.models.load``), ``history.json`` (the training history),
``train.json`` (a summary) and, for a family that trains, the checkpoint (``checkpoint.pt`` unless
``training.checkpoint_path`` names another file).

The command talks to its user on stderr: a progress bar per epoch with the training and validation losses
(``--no-progress``, or ``"progress": false`` in the config, turns it off) and the hybrid's warm-start lines.

* ``--resume`` continues the run from its checkpoint (the config may change only ``epochs`` and
  ``max_seconds``; an error when there is no checkpoint, other settings changed, or the training or
  validation data differ from the ones the checkpoint recorded by sha256, even in the same files). It writes
  into the run's own output folder without ``--force``.
* Ctrl-C stops after the current batch, writes the checkpoint and the best model so far into the output
  folder, prints one line saying how to resume and exits with 130.
* After training, the mean over joints of the nMSE on the validation files (the training files without
  them) is checked: at 1 or more the model predicts worse than the mean torque; a warning on stderr and
  ``"worse_than_mean": true`` in ``train.json``; with ``--strict`` the exit code is 2 (also when the nMSE
  cannot be computed: the data's torques do not vary).
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
import time
from pathlib import Path

from hybrid_felan.config import check_keys, read_json, to_jsonable
from hybrid_felan.errors import ConfigError, DatasetError
from hybrid_felan.io import atomic_write_text, check_output, staged_folder
from hybrid_felan.robots.source import check_fingerprint

HELP = "Train a model family from a JSON config (progress bar, early stopping, checkpoints, resume)."

CONFIG_KEYS = ("model", "robot", "data", "training", "output")
REQUIRED_KEYS = ("model", "robot", "data", "output")
MODEL_KEYS = ("family", "settings")
DATA_KEYS = ("train", "val")
#: settings fields that hold paths (resolved against the config file's folder)
PATH_SETTINGS = ("chains_from",)
#: the checkpoint in the output folder when the config names none
CHECKPOINT_FILE = "checkpoint.pt"
#: exit code of a run stopped by Ctrl-C (128 + SIGINT, the shell's convention)
EXIT_INTERRUPTED = 130
#: the logger whose INFO lines (the hybrid's warm start) the command shows while it shows progress
WARM_START_LOGGER = "hybrid_felan.models._hybrid_warm_start"
#: why a fit has no score
UNSCORABLE = ("the mean nMSE is not computable (the torques do not vary, as on motionless data, or the prediction "
              "is not finite)")

__all__ = ["HELP", "add_arguments", "run", "load_config", "load_data", "build_model", "check_outputs", "template",
           "run_training", "fit_score", "worse_than_mean_message", "CONFIG_KEYS", "CHECKPOINT_FILE",
           "EXIT_INTERRUPTED"]


# ---------------------------------------------------------------------------------------------- config
def _resolve(path: str, base: Path) -> str:
    p = Path(path).expanduser()
    return str(p if p.is_absolute() else (base / p))


def _files(value, key: str, base: Path, *, optional: bool) -> list[str] | None:
    if value is None and optional:
        return None
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(f, str) for f in value):
        raise ConfigError(f"'data.{key}' must be a non-empty list of .npz paths" + (" or null" if optional else ""))
    return [_resolve(f, base) for f in value]


def load_config(path: str | Path) -> dict:
    """Read and check a training config; return it with absolute paths, the family's complete settings and
    (for a family that trains) a complete ``training`` dict.

    Raises
    ------
    ConfigError
        Unreadable JSON, unknown or missing keys, bad values (naming the field).
    """
    from hybrid_felan.models import model_family
    from hybrid_felan.robots.source import RobotSource

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    cfg = check_keys(read_json(path, "config file", expect=dict), CONFIG_KEYS, f"config {path}",
                     required=REQUIRED_KEYS)
    base = path.resolve().parent
    model = check_keys(cfg["model"], MODEL_KEYS, "'model'", required=("family",))
    cls = model_family(model["family"])
    settings = dict(model.get("settings") or {})
    for key in PATH_SETTINGS:
        if isinstance(settings.get(key), str):
            settings[key] = _resolve(settings[key], base)
    settings = cls.Settings.from_dict(settings, where=f"'model.settings' of family {model['family']!r}")
    data = check_keys(cfg["data"], DATA_KEYS, "'data'", required=("train",))
    data = {"train": _files(data["train"], "train", base, optional=False),
            "val": _files(data.get("val"), "val", base, optional=True)}
    robots = cfg["robot"] if isinstance(cfg["robot"], list) else [cfg["robot"]]
    if not robots:
        raise ConfigError("'robot' must name at least one robot")
    sources = [RobotSource.parse(r, base=base) for r in robots]
    training = cfg.get("training")
    if not cls.trains:
        if training is not None:
            raise ConfigError(f"model family {model['family']!r} learns nothing by training: set 'training' to "
                              "null or leave it out")
    else:
        from hybrid_felan.models.training import TrainingConfig

        tc = TrainingConfig.from_dict(training, where="'training'")
        if tc.checkpoint_path is not None:
            tc = tc.replace(checkpoint_path=_resolve(tc.checkpoint_path, base))
        training = tc.to_dict()
    if not isinstance(cfg["output"], str):
        raise ConfigError("'output' must be a folder path")
    robot = [s.to_json() for s in sources] if isinstance(cfg["robot"], list) else sources[0].to_json()
    return {"model": {"family": model["family"], "settings": settings.to_dict()}, "robot": robot, "data": data,
            "training": training, "output": _resolve(cfg["output"], base)}


TEMPLATE_TRAINING = {"delan": {"epochs": 2000, "lr": 1e-2, "lr_schedule": "cosine", "lr_min": 1e-5}}
"""Training settings of a family's template beside ``TrainingConfig``'s defaults, where measured better: DeLaN
at 100 epochs / lr 1e-3, or 600 full-batch steps at 3e-3, stops far from convergence on a 7-DOF arm (training nMSE
0.24 on the simulated Panda at 600 steps, 0.004 with this cosine schedule from 1e-2; ``tools/benchmarks/delan_panda.py``)."""


def template(family: str) -> dict:
    """A complete config for ``family`` with its default settings and training (to edit)."""
    from hybrid_felan.models import model_family

    cls = model_family(family)
    training = None
    if cls.trains:
        from hybrid_felan.models.training import TrainingConfig

        training = TrainingConfig(**TEMPLATE_TRAINING.get(family, {})).to_dict()
    return {"model": {"family": family, "settings": cls.Settings().to_dict()}, "robot": "b1_z1",
            "data": {"train": ["train.npz"], "val": None}, "training": training, "output": f"runs/{family}"}


# ---------------------------------------------------------------------------------------------- pieces
def load_data(files: list[str], robots: list):
    """One TrajectoryDataset (one robot; files concatenated) or a DatasetCollection (several robots)."""
    from hybrid_felan.data import DatasetCollection, TrajectoryDataset, concatenate

    parts = []
    for f in files:
        if not Path(f).exists():
            raise DatasetError(f"data file {f} does not exist")
        parts.append(TrajectoryDataset.load(f))
    by_name = {r.name: r for r in robots}
    for f, p in zip(files, parts):
        if p.robot not in by_name:
            raise DatasetError(f"data file {f} is of robot {p.robot!r}, not of the configured {sorted(by_name)}")
        p.check_robot(by_name[p.robot])
        check_fingerprint(by_name[p.robot], p.metadata, f"data file {f}")
    if len(robots) == 1:
        return parts[0] if len(parts) == 1 else concatenate(parts)
    return DatasetCollection(tuple(parts))


def run_training(cfg: dict, *, progress: bool | None = None, resume: bool = False) -> dict | None:
    """The ``training`` dict this invocation runs with: the config's, with the checkpoint in the output folder
    when it names none, ``progress`` set unless None, and ``resume``; None for a family that does not train."""
    if cfg["training"] is None:
        return None
    training = dict(cfg["training"])
    if training.get("checkpoint_path") is None:
        training["checkpoint_path"] = str(Path(cfg["output"]) / CHECKPOINT_FILE)
    if progress is not None:
        training["progress"] = progress
    training["resume"] = bool(resume)
    return training


def build_model(cfg: dict):
    """The configured model (not fitted) and its robots, from a config returned by :func:`load_config`."""
    from hybrid_felan.models import build_robot, model_family

    cls = model_family(cfg["model"]["family"])
    specs = cfg["robot"] if isinstance(cfg["robot"], list) else [cfg["robot"]]
    robots = [build_robot(s) for s in specs]
    if len(robots) > 1 and not cls.multi_robot:
        raise ConfigError(f"model family {cfg['model']['family']!r} fits one robot; the config names {len(robots)}")
    first = tuple(robots) if cls.multi_robot and isinstance(cfg["robot"], list) else robots[0]
    settings = cls.Settings.from_dict(cfg["model"]["settings"])
    training = None
    if cfg["training"] is not None:
        from hybrid_felan.models.training import TrainingConfig

        training = TrainingConfig.from_dict(cfg["training"])
    return cls(first, settings, training=training), robots


def check_outputs(cfg: dict, config_path: Path, *, force: bool) -> Path:
    """Check the output folder and the checkpoint of a config returned by :func:`load_config` against the
    one ``--force`` rule (:func:`hybrid_felan.io.check_output`); return the output folder.

    Raises
    ------
    ConfigError
        The output folder exists (without ``force``), is or holds an input (the config, a data file, a robot
        URDF), or cannot be written; the checkpoint is an input file or holds one, or exists for a run that
        does not resume (without ``force``), or cannot be written.
    """
    specs = cfg["robot"] if isinstance(cfg["robot"], list) else [cfg["robot"]]
    inputs = [config_path, *cfg["data"]["train"], *(cfg["data"]["val"] or ()),
              *(s["urdf"] for s in specs if isinstance(s, dict) and s.get("urdf")),
              *(v for v in (cfg["model"]["settings"].get(k) for k in PATH_SETTINGS) if isinstance(v, str))]
    out = check_output(cfg["output"], force=force, inputs=inputs, folder=True, what="output folder",
                       flag="'output' in the config")
    training = cfg["training"] or {}
    if training.get("checkpoint_path") is not None:
        check_output(training["checkpoint_path"], force=force or bool(training.get("resume")), inputs=inputs,
                     what="checkpoint", flag="'training.checkpoint_path' in the config")
    return out


# ---------------------------------------------------------------------------------------------- command
def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--config", type=Path, help="JSON training config (see the module docstring)")
    group.add_argument("--template", metavar="FAMILY", help="print a complete config for a model family and exit")
    parser.add_argument("--force", action="store_true",
                        help="write into an existing output folder (replacing the files this command writes) and "
                             "over an existing checkpoint of a run that does not resume")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run from its checkpoint (the output folder's checkpoint.pt or "
                             "'training.checkpoint_path'); the config may change only epochs and max_seconds")
    parser.add_argument("--no-progress", dest="progress", action="store_false",
                        help="no progress bar and no warm-start lines on stderr")
    parser.add_argument("--strict", action="store_true",
                        help="exit with 2 when the trained model predicts worse than the mean (mean nMSE >= 1) "
                             "or its nMSE cannot be computed")


def run(args: argparse.Namespace) -> int:
    if args.template:
        print(json.dumps(template(args.template), indent=2))
        return 0
    cfg = load_config(args.config)
    raw_training = read_json(args.config, "config file", expect=dict).get("training") or {}
    # the command line shows progress unless told not to (--no-progress, or "progress": false in the file)
    progress = bool(args.progress and raw_training.get("progress", True))
    training = run_training(cfg, progress=progress, resume=args.resume)
    if args.resume:
        if training is None:
            raise ConfigError(f"--resume: model family {cfg['model']['family']!r} does not train, there is "
                              "nothing to resume")
        from hybrid_felan.models.training import TrainingConfig, check_checkpoint

        done = check_checkpoint(training["checkpoint_path"], TrainingConfig.from_dict(training))
        _check_same_run(cfg)
        if progress:
            print(f"resuming from {training['checkpoint_path']} after {done} epochs", file=sys.stderr)
    out = check_outputs(cfg, args.config, force=args.force or args.resume)
    model, robots = build_model(dict(cfg, training=training))
    train_data = load_data(cfg["data"]["train"], robots)
    val_data = None if cfg["data"]["val"] is None else load_data(cfg["data"]["val"], robots)
    t0 = time.perf_counter()
    try:
        with _warm_start_lines(progress):
            model.fit(train_data, val_data=val_data)
    except KeyboardInterrupt:  # before the training loop (which stops cleanly by itself): nothing to keep
        print(f"hybrid-felan train: interrupted before training began; nothing written to {out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    wall = time.perf_counter() - t0
    history = getattr(model, "history_", None)
    interrupted = getattr(history, "stopped_reason", None) == "interrupted"
    from hybrid_felan.models.metrics import NOT_COMPUTABLE, is_worse_than_mean, model_parameter_count

    score_on = "val" if val_data is not None else "train"
    nmse = fit_score(model, val_data if val_data is not None else train_data)
    worse = is_worse_than_mean(nmse)
    summary = {"family": cfg["model"]["family"], "n_train": len(train_data), "wall_time_s": wall,
               "model_path": str(out / "model"), "parameter_count": model_parameter_count(model),
               "stopped_reason": getattr(history, "stopped_reason", None),
               "best_epoch": getattr(history, "best_epoch", None),
               "epochs_run": getattr(history, "epochs_run", None),
               "checkpoint": None if training is None else training["checkpoint_path"],
               f"nmse_mean_{score_on}": nmse if nmse is not None else {NOT_COMPUTABLE: UNSCORABLE},
               "worse_than_mean": worse}
    if training is not None:  # the model file keeps the config's training, not this invocation's
        from hybrid_felan.models.training import TrainingConfig

        model.training = TrainingConfig.from_dict(cfg["training"])
    with staged_folder(out, last=("train.json",)) as staged:  # every file or none (a checkpoint is apart)
        atomic_write_text(staged / "config.json", json.dumps(cfg, indent=2))
        model.save(staged / "model")
        if history is not None:
            atomic_write_text(staged / "history.json", json.dumps(to_jsonable(history.to_dict()), indent=2))
        atomic_write_text(staged / "train.json", json.dumps(summary, indent=2, allow_nan=False))
    if interrupted:
        resume = f"hybrid-felan train --config {shlex.quote(str(args.config))} --resume"
        print(f"hybrid-felan train: interrupted after {history.epochs_run} epochs; checkpoint "
              f"{training['checkpoint_path']} and the best model so far saved in {out}; resume with: {resume}",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    print(f"trained {cfg['model']['family']} on {len(train_data)} samples in {wall:.1f} s -> {out}")
    scored_on = "validation" if score_on == "val" else "training"
    if worse:
        print(f"hybrid-felan train: WARNING: {worse_than_mean_message(nmse, scored_on)}; train.json says "
              "worse_than_mean", file=sys.stderr)
        if args.strict:
            return 2
    elif nmse is None:
        print(f"hybrid-felan train: WARNING: the fit cannot be scored on the {scored_on} data: {UNSCORABLE}; "
              f"train.json says nmse_mean_{score_on} not computable", file=sys.stderr)
        if args.strict:
            return 2
    return 0


def worse_than_mean_message(nmse: float, data: str) -> str:
    """The warning for a model that predicts worse than the mean torque, scored on ``data`` ("validation",
    "test", ...)."""
    return (f"the model predicts worse than the mean torque: mean nMSE {nmse:.3g} >= 1 on the {data} data (train "
            "longer, lower lr, or check the data)")


def _check_same_run(cfg: dict) -> None:
    """A resume continues the run of its output folder: the same model, robots and data files."""
    previous = Path(cfg["output"]) / "config.json"
    if not previous.is_file():
        return
    before = read_json(previous, "config of the run to resume", expect=dict)
    changed = [k for k in ("model", "robot", "data") if json.loads(json.dumps(cfg[k])) != before.get(k)]
    if changed:
        raise ConfigError(f"--resume: the run in {cfg['output']} was trained with another {' / '.join(changed)} "
                          f"(see {previous}); resume with its config or start a new run")


def fit_score(model, data) -> float | None:
    """Mean over joints (actuated rows) of the nMSE of ``model`` on ``data`` (a TrajectoryDataset or a
    DatasetCollection: the mean over its data sets); None when it is not finite (e.g. constant targets)."""
    import math

    from hybrid_felan.models.metrics import evaluate_model

    parts = getattr(data, "parts", None) or (data,)
    scores = [evaluate_model(model, part).nmse_mean for part in parts]
    score = float(sum(scores) / len(scores))
    return score if math.isfinite(score) else None


class _warm_start_lines:
    """Show the warm start's INFO lines on stderr while the command shows progress."""

    def __init__(self, on: bool):
        self.on = on
        self.handler = None

    def __enter__(self):
        if self.on:
            log = logging.getLogger(WARM_START_LOGGER)
            self.handler = logging.StreamHandler(sys.stderr)
            self.handler.setFormatter(logging.Formatter("%(message)s"))
            self.level = log.level
            log.addHandler(self.handler)
            log.setLevel(logging.INFO)
        return self

    def __exit__(self, *exc) -> bool:
        if self.handler is not None:
            log = logging.getLogger(WARM_START_LOGGER)
            log.removeHandler(self.handler)
            log.setLevel(self.level)
        return False
