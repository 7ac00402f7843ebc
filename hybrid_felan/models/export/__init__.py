"""Torch-free NumPy evaluators of every model family, for the online path.

Each evaluator meets :class:`hybrid_felan.dynamics.Dynamics` plus ``decompose`` (one sample or a batch), owns
its work arrays and Pinocchio data (one instance per thread), and is saved in one format (``.npz`` with a JSON
header naming the family) that :func:`load_evaluator` reads back. Importing this package never imports torch;
the ``export_*`` functions read a torch module's tensors without importing torch themselves.

* :func:`export_delan` (``DeLaNNetwork``) -> :class:`DeLaNEvaluator`
* :func:`export_felan` (``FeLaNNetwork``, FeLaN or modular FeLaN, one robot) -> :class:`FeLaNEvaluator`
* ``HybridModel.export()`` -> :class:`HybridEvaluator`
* ``GIPModel.export()`` -> :class:`GIPEvaluator`
"""

from __future__ import annotations

from ...errors import ConfigError
from ._base import FILE_FORMAT, NumpyEvaluator, read_evaluator_file
from ._network import NUMPY_ACTIVATIONS
from .delan import DeLaNEvaluator, export_delan
from .felan import FeLaNEvaluator, export_felan
from .gp import GIPEvaluator
from .hybrid import HybridEvaluator

__all__ = ["NumpyEvaluator", "DeLaNEvaluator", "FeLaNEvaluator", "HybridEvaluator", "GIPEvaluator", "export_delan", "export_felan",
           "load_evaluator", "EVALUATORS", "FILE_FORMAT", "NUMPY_ACTIVATIONS"]

#: family name -> evaluator class
EVALUATORS: dict[str, type[NumpyEvaluator]] = {
    family: cls for cls in (DeLaNEvaluator, FeLaNEvaluator, HybridEvaluator, GIPEvaluator) for family in cls.families}


def load_evaluator(path) -> NumpyEvaluator:
    """The evaluator saved at ``path`` (any family: the file's header names it)."""
    header, _ = read_evaluator_file(path)
    family = header["family"]
    if family not in EVALUATORS:
        raise ConfigError(f"{path} holds an evaluator of unknown family {family!r}; valid evaluator families: "
                          f"{', '.join(sorted(EVALUATORS))}")
    return EVALUATORS[family].load(path)
