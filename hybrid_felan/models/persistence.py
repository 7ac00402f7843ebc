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
from ..errors import ConfigError, NotFittedError
from ..io import atomic_path, atomic_write_text, staged_folder
from ..robots.source import RobotSource, build_robot, robot_source

__all__ = ["FORMAT", "FORMAT_VERSION", "MODEL_FILE", "MODEL_KEYS", "RobotSource", "robot_source", "build_robot", "save",
           "save_weights", "load_weights", "read_torch_file"]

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


def save_weights(state_dict, path) -> Path:
    """Write a torch ``state_dict`` (a dict of tensors) to ``path`` atomically (temporary file, fsync, rename:
    :func:`hybrid_felan.io.atomic_path`); return the path. The one writer of ``weights.pt``.

    Raises
    ------
    ConfigError
        The file cannot be written (naming it); the previous file is then intact.
    """
    import torch

    with atomic_path(path) as tmp:
        torch.save(state_dict, tmp)
    return Path(path)


def read_torch_file(path, *, what: str):
    """The content of a file written by ``torch.save``, read with ``torch.load(..., weights_only=True)``
    (tensors and plain containers only: a file can never run code), onto the CPU.

    Raises
    ------
    ConfigError
        No such file, a folder, or a file torch cannot read (truncated, corrupted, not a torch file, or holding
        other objects), naming it in one line.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{what} {path} " + ("is a folder, not a file" if path.is_dir() else "does not exist"))
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - truncated, corrupted or foreign files all fail here
        detail = next((line.strip() for line in str(err).splitlines() if line.strip()), "")
        raise ConfigError(f"cannot read {what} {path}: {type(err).__name__}"
                          + (f": {detail}" if detail else "")) from err


def load_weights(path, *, what: str = "weights file") -> dict:
    """The ``state_dict`` saved at ``path`` by :func:`save_weights` (:func:`read_torch_file`).

    Raises
    ------
    ConfigError
        No such file, an unreadable one, or one that holds no dict of tensors (naming it).
    """
    import torch

    state = read_torch_file(path, what=what)
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ConfigError(f"{what} {path} holds no state dict (a dict of tensors)")
    return state
