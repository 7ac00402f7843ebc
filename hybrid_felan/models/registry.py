"""The model families by name: ``MODELS`` (family name -> class) and :func:`model_family`.

Each class is imported on first access, so that looking a family up (or importing ``hybrid_felan.models``)
imports torch only for the torch families.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping

from ..errors import ConfigError

__all__ = ["MODELS", "model_family", "FAMILIES"]

#: family name -> "module:Class" (relative to ``hybrid_felan.models``), imported on first use
FAMILIES = {
    "nominal": ".nominal:NominalModel",
    "delan": ".delan:DeLaN",
    "felan": ".felan:FeLaN",
    "modular_felan": ".felan:ModularFeLaN",
    "hybrid": ".hybrid:HybridModel",
    "gip": ".gp:GIPModel",
    "rbf_gp": ".gp:RBFGPModel",
    "dnn": ".dnn:DNN",
}


class _Registry(Mapping):
    """Read-only mapping family name -> model class, importing each class when first asked for."""

    def __init__(self, families: dict[str, str]):
        self._targets = dict(families)
        self._cache: dict[str, type] = {}

    def __getitem__(self, name: str) -> type:
        if name not in self._targets:
            raise KeyError(name)
        if name not in self._cache:
            module, attr = self._targets[name].split(":")
            self._cache[name] = getattr(importlib.import_module(module, __package__), attr)
        return self._cache[name]

    def __iter__(self):
        return iter(self._targets)

    def __len__(self) -> int:
        return len(self._targets)

    def __repr__(self) -> str:
        return f"MODELS({', '.join(self._targets)})"


MODELS = _Registry(FAMILIES)


def model_family(name: str) -> type:
    """The model class registered under ``name``; ConfigError listing the valid names otherwise."""
    if not isinstance(name, str) or name not in MODELS:
        raise ConfigError(f"unknown model family {name!r}; valid model families: {', '.join(sorted(MODELS))}")
    return MODELS[name]
