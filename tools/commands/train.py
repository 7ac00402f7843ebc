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
``DatasetCollection``. The output folder receives ``config.json`` (the resolved config), the model
(``model/``, readable by ``hybrid_felan.models.load``), ``history.json`` (the training history) and
``train.json`` (a summary).
"""

from __future__ import annotations

import argparse
import json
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

__all__ = ["HELP", "add_arguments", "run", "load_config", "load_data", "build_model", "check_outputs", "template",
           "CONFIG_KEYS"]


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


def template(family: str) -> dict:
    """A complete config for ``family`` with its default settings and training (to edit)."""
    from hybrid_felan.models import model_family

    cls = model_family(family)
    training = None
    if cls.trains:
        from hybrid_felan.models.training import TrainingConfig

        training = TrainingConfig().to_dict()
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


def run(args: argparse.Namespace) -> int:
    if args.template:
        print(json.dumps(template(args.template), indent=2))
        return 0
    cfg = load_config(args.config)
    out = check_outputs(cfg, args.config, force=args.force)
    model, robots = build_model(cfg)
    train_data = load_data(cfg["data"]["train"], robots)
    val_data = None if cfg["data"]["val"] is None else load_data(cfg["data"]["val"], robots)
    t0 = time.perf_counter()
    model.fit(train_data, val_data=val_data)
    wall = time.perf_counter() - t0
    history = getattr(model, "history_", None)
    from hybrid_felan.models.metrics import model_parameter_count

    summary = {"family": cfg["model"]["family"], "n_train": len(train_data), "wall_time_s": wall,
               "model_path": str(out / "model"), "parameter_count": model_parameter_count(model),
               "stopped_reason": getattr(history, "stopped_reason", None),
               "best_epoch": getattr(history, "best_epoch", None)}
    with staged_folder(out, last=("train.json",)) as staged:  # every file or none (a checkpoint is apart)
        atomic_write_text(staged / "config.json", json.dumps(cfg, indent=2))
        model.save(staged / "model")
        if history is not None:
            atomic_write_text(staged / "history.json", json.dumps(to_jsonable(history.to_dict()), indent=2))
        atomic_write_text(staged / "train.json", json.dumps(summary, indent=2))
    print(f"trained {cfg['model']['family']} on {len(train_data)} samples in {wall:.1f} s -> {out}")
    return 0
