"""One save format and one loader for every model family.

A saved model is a folder with ``model.json`` and, for the torch families, ``weights.pt`` (the module's
``state_dict``, read back with ``torch.load(..., weights_only=True)``). ``model.json`` holds::

    {"format": "hybrid_felan.model", "version": 2, "family": "<registered family>",
     "robots": [<robot source>, ...], "settings": {<Settings.to_dict()>}, "training": {...} or null,
     "state": {<family state kept in JSON>}, "weights": "weights.pt" or null}

Each robot is written as its :class:`hybrid_felan.robots.source.RobotSource` (a catalogue name such as
``"b1_z1"``, or a URDF path with its base and locked joints, plus the inertial parameters / armature where
they differ from the file's, so an identified or perturbed robot round-trips). :func:`hybrid_felan.models.loader.load`
reads the family from the file and rebuilds the model.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..config import to_jsonable
from ..errors import NotFittedError
from ..io import atomic_write_text, staged_folder
from ..robots.source import RobotSource, build_robot, robot_source

__all__ = ["FORMAT", "FORMAT_VERSION", "MODEL_FILE", "MODEL_KEYS", "RobotSource", "robot_source", "build_robot", "save"]

FORMAT = "hybrid_felan.model"
FORMAT_VERSION = 2
MODEL_FILE = "model.json"
MODEL_KEYS = ("format", "version", "family", "robots", "settings", "training", "state", "weights")


def save(model, folder) -> Path:
    """Write a fitted model into ``folder`` (created): ``model.json`` and the family's files; return the folder.

    The files are staged in a temporary folder beside ``folder`` and moved in (``model.json`` last), so a
    failure part-way leaves the previous content of ``folder`` intact and no temporary files.

    Raises
    ------
    NotFittedError
        The model was not fitted.
    ConfigError
        ``folder`` cannot be written (naming it).
    """
    if not model.is_fitted:
        raise NotFittedError(f"{type(model).__name__} is not fitted: there is nothing to save")
    folder = Path(folder)
    weights = getattr(model, "weights_file", None)
    meta = {
        "format": FORMAT, "version": FORMAT_VERSION, "family": model.family,
        "robots": [robot_source(r).to_json() for r in model.robots],
        "settings": model.settings.to_dict(),
        "training": None if model.training is None else model.training.to_dict(),
        "state": to_jsonable(model._json_state()),
        "weights": weights,
    }
    # the state files are written into a folder beside, then moved in one rename each, model.json last: a
    # failure leaves the previous model (or no folder) behind, never a model.json without its weights
    with staged_folder(folder, last=(MODEL_FILE,)) as staged:
        model._write_state(staged)
        atomic_write_text(staged / MODEL_FILE, json.dumps(meta, indent=2, sort_keys=True))
    return folder
