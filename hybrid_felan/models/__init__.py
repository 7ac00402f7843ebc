"""Inverse-dynamics models behind one contract (see ``base``)."""

from .base import InverseDynamicsModel, TorqueDecomposition, as_batch
from .nominal import NominalModel

__all__ = ["InverseDynamicsModel", "TorqueDecomposition", "as_batch", "NominalModel"]
