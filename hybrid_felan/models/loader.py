"""The one loader: :func:`load` rebuilds a saved model of any family (or an exported NumPy evaluator).

It reads the family from the file (``persistence`` writes the format) and looks it up in the registry; it is
kept apart from ``persistence`` so that the base class can save without importing the families.
"""

from __future__ import annotations

from pathlib import Path

from ..config import check_keys, read_json
from ..errors import ConfigError
from ..robots.source import build_robot
from .persistence import FORMAT, FORMAT_VERSION, MODEL_FILE, MODEL_KEYS
from .registry import model_family

__all__ = ["load"]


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
    meta = check_keys(read_json(path, "model file", expect=dict), MODEL_KEYS, str(path), required=MODEL_KEYS)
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
