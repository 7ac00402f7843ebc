"""One save format and one loader for every model family.

A saved model is a folder with ``model.json`` and, for the torch families, ``weights.pt`` (the module's
``state_dict``, read back with ``torch.load(..., weights_only=True)``). ``model.json`` holds::

    {"format": "hybrid_felan.model", "version": 2, "family": "<registered family>",
     "robots": [<robot source>, ...], "settings": {<Settings.to_dict()>}, "training": {...} or null,
     "state": {<family state kept in JSON>}, "weights": "weights.pt" or null}

Each robot is written as its :class:`hybrid_felan.robots.source.RobotSource` (a catalogue name such as
``"b1_z1"``, or a URDF path with its base and locked joints, plus the inertial parameters / armature where
they differ from the file's, so an identified or perturbed robot round-trips). :func:`load` reads the family from the file and rebuilds the model.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..config import check_keys, read_json, to_jsonable
from ..errors import ConfigError, NotFittedError
from ..robots.source import RobotSource, build_robot, robot_source
from .registry import model_family

__all__ = ["FORMAT", "FORMAT_VERSION", "MODEL_FILE", "RobotSource", "robot_source", "build_robot", "save",
           "load"]

FORMAT = "hybrid_felan.model"
FORMAT_VERSION = 2
MODEL_FILE = "model.json"
_MODEL_KEYS = ("format", "version", "family", "robots", "settings", "training", "state", "weights")


def save(model, folder) -> Path:
    """Write a fitted model into ``folder`` (created): ``model.json`` and the family's files; return the folder.

    Raises
    ------
    NotFittedError
        The model was not fitted.
    """
    if not model.is_fitted:
        raise NotFittedError(f"{type(model).__name__} is not fitted: there is nothing to save")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    weights = getattr(model, "weights_file", None)
    meta = {
        "format": FORMAT, "version": FORMAT_VERSION, "family": model.family,
        "robots": [robot_source(r).to_json() for r in model.robots],
        "settings": model.settings.to_dict(),
        "training": None if model.training is None else model.training.to_dict(),
        "state": to_jsonable(model._json_state()),
        "weights": weights,
    }
    model._write_state(folder)
    tmp = folder / (MODEL_FILE + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2, sort_keys=True))
    tmp.replace(folder / MODEL_FILE)
    return folder


def load(path):
    """The model saved in the folder ``path`` (any family: the family is read from ``model.json``), or the NumPy
    evaluator saved in the file ``path`` (``.npz``, any family: :func:`hybrid_felan.models.export.load_evaluator`).

    Raises
    ------
    ConfigError
        No ``model.json``, another format or version, an unknown family, settings or weights that do not fit;
        an evaluator file that is not one.
    """
    folder = Path(path)
    if folder.is_file():
        from .export import load_evaluator  # torch-free

        return load_evaluator(folder)
    path = folder / MODEL_FILE
    if not path.is_file():
        raise ConfigError(f"no saved model in {folder}: {MODEL_FILE} is missing")
    meta = check_keys(read_json(path, "model file"), _MODEL_KEYS, str(path), required=_MODEL_KEYS)
    if meta["format"] != FORMAT or meta["version"] != FORMAT_VERSION:
        raise ConfigError(f"{path} is format {meta['format']!r} version {meta['version']!r}; this toolkit reads "
                          f"{FORMAT!r} version {FORMAT_VERSION}")
    cls = model_family(meta["family"])
    robots = tuple(build_robot(s) for s in meta["robots"])
    if cls.multi_robot:
        robot = robots
    elif len(robots) > 1:
        raise ConfigError(f"{path}: a {meta['family']!r} model has one robot, the file names {len(robots)}")
    else:
        robot = robots[0] if robots else None
    settings = cls.Settings.from_dict(meta["settings"], where=f"{path} settings")
    training = None
    if meta["training"] is not None:
        from .training import TrainingConfig

        training = TrainingConfig.from_dict(meta["training"], where=f"{path} training")
    model = cls(robot, settings, training=training)
    model._read_state(folder, meta)
    model.fitted_ = True
    return model
