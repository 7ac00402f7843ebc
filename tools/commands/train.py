"""``hybrid-felan train --config cfg.json``: fit a registered model family on saved data sets.

The config is JSON with exactly these keys (unknown or missing keys are errors; relative paths are relative
to the config file)::

    {
      "model":    {"family": "<registered family>", "settings": {<keyword arguments of the family>}},
      "robot":    "b1_z1"  |  {"urdf": "...", "floating_base": true, "locked_joints": [...]}  |  [several],
      "data":     {"train": ["train.npz", ...], "val": ["val.npz", ...] or null},
      "training": {<every TrainingConfig field>} or null (families that learn nothing),
      "output":   "runs/my_model"
    }

Several robots (a list) make a multi-robot fit (the modular FeLaN's combined data): the training files are
then grouped into a ``DatasetCollection``. The output folder receives ``config.json`` (the resolved config),
the model (``model/``, written by the family's ``save``), ``history.json`` (the training history) and
``train.json`` (a summary).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import time
from collections import ChainMap
from pathlib import Path
from typing import Any, Mapping

from hybrid_felan.errors import ConfigError, DatasetError, unknown_name_error

HELP = "Train a model family from a JSON config (progress bar, early stopping, checkpoints, resume)."

CONFIG_KEYS = ("model", "robot", "data", "training", "output")
MODEL_KEYS = ("family", "settings")
DATA_KEYS = ("train", "val")
ROBOT_SPEC_KEYS = ("urdf", "floating_base", "locked_joints")

__all__ = ["HELP", "add_arguments", "run", "load_config", "model_families", "build_robot", "load_data",
           "build_model", "template", "CONFIG_KEYS"]


# ---------------------------------------------------------------------------------------------- config
def _exact_keys(d: Any, keys: tuple, where: str) -> dict:
    if not isinstance(d, Mapping):
        raise ConfigError(f"{where} must be a JSON object, got {type(d).__name__}")
    unknown = sorted(set(d) - set(keys))
    missing = [k for k in keys if k not in d]
    if unknown:
        raise ConfigError(f"unknown keys {unknown} in {where}; valid keys: {', '.join(keys)}")
    if missing:
        raise ConfigError(f"missing keys {missing} in {where} (every setting is explicit)")
    return dict(d)


def _resolve(path: str, base: Path) -> str:
    p = Path(path).expanduser()
    return str(p if p.is_absolute() else (base / p))


def load_config(path: str | Path) -> dict:
    """Read and check a training config; return it with absolute paths and a complete ``training`` dict.

    Raises
    ------
    ConfigError
        Unreadable JSON, unknown or missing keys, bad values (naming the field).
    """
    from hybrid_felan.models.training import TrainingConfig

    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError as err:
        raise ConfigError(f"config file {path} does not exist") from err
    except json.JSONDecodeError as err:
        raise ConfigError(f"config file {path} is not valid JSON: {err}") from err
    cfg = _exact_keys(raw, CONFIG_KEYS, f"config {path}")
    base = path.resolve().parent
    model = _exact_keys(cfg["model"], MODEL_KEYS, "'model'")
    if not isinstance(model["family"], str):
        raise ConfigError("'model.family' must be a string")
    if not isinstance(model["settings"], Mapping):
        raise ConfigError("'model.settings' must be a JSON object of keyword arguments")
    data = _exact_keys(cfg["data"], DATA_KEYS, "'data'")
    for key in DATA_KEYS:
        files = data[key]
        if key == "val" and files is None:
            continue
        if isinstance(files, str):
            files = [files]
        if not isinstance(files, list) or not files or not all(isinstance(f, str) for f in files):
            raise ConfigError(f"'data.{key}' must be a non-empty list of .npz paths" + (" or null" if key == "val" else ""))
        data[key] = [_resolve(f, base) for f in files]
    robots = cfg["robot"] if isinstance(cfg["robot"], list) else [cfg["robot"]]
    if not robots:
        raise ConfigError("'robot' must name at least one robot")
    for i, r in enumerate(robots):
        if isinstance(r, Mapping):
            r = _exact_keys(r, ROBOT_SPEC_KEYS, f"'robot' entry {i}")
            r["urdf"] = _resolve(r["urdf"], base)
            robots[i] = r
        elif not isinstance(r, str):
            raise ConfigError(f"'robot' entry {i} must be a catalogue name or an object with {ROBOT_SPEC_KEYS}")
    training = cfg["training"]
    if training is not None:
        fields = tuple(f.name for f in dataclasses.fields(TrainingConfig))
        training = _exact_keys(training, fields, "'training'")
        tc = TrainingConfig.from_dict(training)
        if tc.checkpoint_path is not None:
            tc = dataclasses.replace(tc, checkpoint_path=_resolve(tc.checkpoint_path, base))
        training = tc.to_dict()
    if not isinstance(cfg["output"], str):
        raise ConfigError("'output' must be a folder path")
    return {"model": model, "robot": robots if isinstance(cfg["robot"], list) else robots[0], "data": data,
            "training": training, "output": _resolve(cfg["output"], base)}


def template(family: str) -> dict:
    """A complete config for ``family`` with the default training settings (to edit)."""
    from hybrid_felan.models.training import TrainingConfig

    families = model_families()
    if family not in families:
        raise _unknown_family(family, families)
    cls = families[family]
    settings = {}
    for name, p in list(inspect.signature(cls.__init__).parameters.items())[2:]:
        if p.kind is p.KEYWORD_ONLY and name != "training" and p.default is not p.empty:
            d = p.default
            settings[name] = list(d) if isinstance(d, (tuple, list)) else (
                d if isinstance(d, (int, float, str, bool, type(None))) else None)
    return {"model": {"family": family, "settings": settings}, "robot": "b1_z1",
            "data": {"train": ["train.npz"], "val": None},
            "training": TrainingConfig().to_dict() if _takes(cls, "training") else None,
            "output": f"runs/{family}"}


# ---------------------------------------------------------------------------------------------- pieces
def model_families() -> dict:
    """The model registry ``hybrid_felan.models.MODELS`` (family name -> class); the nominal model at least."""
    import hybrid_felan.models as models

    # a ChainMap keeps the registry lazy: only the family asked for is imported
    return ChainMap(getattr(models, "MODELS", None) or {}, {"nominal": models.NominalModel})


def build_robot(spec):
    """A RobotModel from a catalogue name or ``{"urdf", "floating_base", "locked_joints"}``."""
    from hybrid_felan.robots import RobotModel

    if isinstance(spec, str):
        if spec not in RobotModel.available():
            raise unknown_name_error("robot", spec, RobotModel.available(), ConfigError)
        return RobotModel.from_name(spec)
    return RobotModel.from_urdf(spec["urdf"], floating_base=bool(spec["floating_base"]),
                                locked_joints=tuple(spec["locked_joints"] or ()))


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
    if len(robots) == 1:
        return parts[0] if len(parts) == 1 else concatenate(parts)
    return DatasetCollection(tuple(parts))


def _unknown_family(family: str, families) -> ConfigError:
    return ConfigError(f"unknown model family {family!r}; valid model families: {', '.join(sorted(families))}")


def _takes(cls, name: str) -> bool:
    return name in inspect.signature(cls.__init__).parameters


def build_model(cfg: dict):
    """Instantiate the configured family: ``cls(robot_or_robots, **settings[, training=TrainingConfig])``."""
    from hybrid_felan.models.training import TrainingConfig

    families = model_families()
    family = cfg["model"]["family"]
    if family not in families:
        raise _unknown_family(family, families)
    cls = families[family]
    specs = cfg["robot"] if isinstance(cfg["robot"], list) else [cfg["robot"]]
    robots = [build_robot(s) for s in specs]
    kwargs = dict(cfg["model"]["settings"])
    params = inspect.signature(cls.__init__).parameters
    unknown = sorted(set(kwargs) - set(params) - {"self"})
    if unknown:
        raise ConfigError(f"unknown settings {unknown} for model family {family!r}; valid: "
                          f"{', '.join(p for p in params if p not in ('self', 'robot', 'robots', 'training'))}")
    if cfg["training"] is not None:
        if "training" not in params:
            raise ConfigError(f"model family {family!r} learns nothing: set 'training' to null")
        kwargs["training"] = TrainingConfig.from_dict(cfg["training"])
    elif "training" in params and params["training"].default is inspect.Parameter.empty:
        raise ConfigError(f"model family {family!r} needs a 'training' config")
    first = robots if isinstance(cfg["robot"], list) else robots[0]
    try:
        model = cls(first, **kwargs)
    except TypeError as err:
        raise ConfigError(f"cannot build model family {family!r} from its settings: {err}") from err
    return model, robots


# ---------------------------------------------------------------------------------------------- command
def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--config", type=Path, help="JSON training config (see the module docstring)")
    group.add_argument("--template", metavar="FAMILY", help="print a complete config for a model family and exit")


def _jsonable(x):
    if dataclasses.is_dataclass(x):
        return x.to_dict() if hasattr(x, "to_dict") else dataclasses.asdict(x)
    return x


def run(args: argparse.Namespace) -> int:
    if args.template:
        print(json.dumps(template(args.template), indent=2))
        return 0
    cfg = load_config(args.config)
    model, robots = build_model(cfg)
    train_data = load_data(cfg["data"]["train"], robots)
    fit_params = inspect.signature(model.fit).parameters
    fit_kwargs = {}
    if cfg["data"]["val"] is not None:
        if "val_data" not in fit_params:
            raise ConfigError(f"model family {cfg['model']['family']!r} takes no validation data: set 'data.val' "
                              "to null (and use training.val_fraction)")
        fit_kwargs["val_data"] = load_data(cfg["data"]["val"], robots)
    out = Path(cfg["output"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(cfg, indent=2))
    t0 = time.perf_counter()
    model.fit(train_data, **fit_kwargs)
    wall = time.perf_counter() - t0
    saved = None
    if hasattr(model, "save"):
        saved = str(model.save(out / "model"))
    history = getattr(model, "history_", None)
    if history is not None:
        (out / "history.json").write_text(json.dumps(_jsonable(history), indent=2))
    from hybrid_felan.models.metrics import model_parameter_count

    summary = {"family": cfg["model"]["family"], "n_train": len(train_data), "wall_time_s": wall,
               "model_path": saved, "parameter_count": model_parameter_count(model),
               "stopped_reason": getattr(history, "stopped_reason", None),
               "best_epoch": getattr(history, "best_epoch", None)}
    (out / "train.json").write_text(json.dumps(summary, indent=2))
    print(f"trained {cfg['model']['family']} on {len(train_data)} samples in {wall:.1f} s -> {out}")
    return 0
