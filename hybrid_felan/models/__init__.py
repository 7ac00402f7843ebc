"""Inverse-dynamics models behind one contract (see ``base``), registered by family name, saved in one format.

``MODELS`` maps a family name to its class and :func:`model_family` looks one up (``registry``); :func:`save`
and :func:`load` write and read every family (``persistence``, ``loader``). The torch families are imported lazily, on
first access: importing this package (or ``hybrid_felan.models.export``, the NumPy evaluators of the online
path) never imports torch.
"""

from __future__ import annotations

import importlib

from .base import InverseDynamicsModel, RobotView, TorqueDecomposition, as_batch
from .nominal import NominalModel, NominalSettings
from .loader import load
from .persistence import RobotSource, build_robot, robot_source, save
from .registry import MODELS, model_family

__all__ = [
    "InverseDynamicsModel", "RobotView", "TorqueDecomposition", "as_batch", "NominalModel", "NominalSettings",
    "MODELS", "model_family", "save", "load", "RobotSource", "robot_source", "build_robot",
    "DeLaN", "DeLaNSettings", "FeLaN", "FeLaNSettings", "ModularFeLaN", "ModularFeLaNSettings", "HybridModel",
    "HybridSettings", "GIPModel", "GIPSettings", "RBFGPModel", "RBFGPSettings", "DNN", "DNNSettings",
    "GIPEvaluator",
    "HybridEvaluator", "DeLaNEvaluator", "FeLaNEvaluator", "load_evaluator",
]

_LAZY = {"DeLaN": ".delan", "DeLaNSettings": ".delan", "FeLaN": ".felan", "FeLaNSettings": ".felan",
         "ModularFeLaN": ".felan", "ModularFeLaNSettings": ".felan", "HybridModel": ".hybrid",
         "HybridSettings": ".hybrid", "GIPModel": ".gp", "GIPSettings": ".gp",
         "RBFGPModel": ".gp", "RBFGPSettings": ".gp", "DNN": ".dnn", "DNNSettings": ".dnn", "GIPEvaluator": ".export",
         "HybridEvaluator": ".export", "DeLaNEvaluator": ".export", "FeLaNEvaluator": ".export",
         "load_evaluator": ".export"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
