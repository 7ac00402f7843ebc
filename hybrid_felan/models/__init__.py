"""Inverse-dynamics models behind one contract (see ``base``), registered by family name.

``MODELS`` maps a family name to its class; :func:`model_family` looks one up (an unknown name raises a
ConfigError that lists the valid ones). The torch models are imported lazily, on first access: importing
this package (or ``hybrid_felan.models.export``, the NumPy evaluator of the online path) never imports torch.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping

from ..errors import ConfigError
from .base import InverseDynamicsModel, TorqueDecomposition, as_batch
from .nominal import NominalModel

__all__ = [
    "InverseDynamicsModel", "TorqueDecomposition", "as_batch", "NominalModel", "MODELS", "model_family",
    "DeLaN", "FeLaN", "ModularFeLaN", "HybridModel", "HybridEvaluator",
]

#: family name -> "module:Class" (relative to this package), imported on first use
_FAMILIES = {
    "nominal": ".nominal:NominalModel",
    "delan": ".delan:DeLaN",
    "felan": ".felan:FeLaN",
    "modular_felan": ".felan:ModularFeLaN",
    "hybrid": ".hybrid:HybridModel",
}
_LAZY = {"DeLaN": ".delan", "FeLaN": ".felan", "ModularFeLaN": ".felan", "HybridModel": ".hybrid",
         "HybridEvaluator": ".export"}


def _load(target: str):
    module, name = target.split(":")
    return getattr(importlib.import_module(module, __name__), name)


class _Registry(Mapping):
    """Read-only mapping family name -> model class, importing each class when first asked for."""

    def __init__(self, families: dict[str, str]):
        self._targets = dict(families)
        self._cache: dict[str, type] = {}

    def __getitem__(self, name: str) -> type:
        if name not in self._targets:
            raise KeyError(name)
        if name not in self._cache:
            self._cache[name] = _load(self._targets[name])
        return self._cache[name]

    def __iter__(self):
        return iter(self._targets)

    def __len__(self) -> int:
        return len(self._targets)

    def __repr__(self) -> str:
        return f"MODELS({', '.join(self._targets)})"


MODELS = _Registry(_FAMILIES)


def model_family(name: str) -> type:
    """The model class registered under ``name``; ConfigError listing the valid names otherwise."""
    if name not in MODELS:
        raise ConfigError(f"unknown model family {name!r}; valid model families: {', '.join(sorted(MODELS))}")
    return MODELS[name]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
