"""The shared part of the NumPy evaluators: the ``Dynamics`` methods from batched hooks, and the one file format.

File format (every family): one ``.npz`` holding a ``header`` array (the UTF-8 bytes of a JSON object with
``format``, ``family`` and the family's own keys) and the family's named float64 arrays.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import ClassVar

import numpy as np

from ...data.batch import as_batch
from ...data.decomposition import TorqueDecomposition
from ...errors import ConfigError, DatasetError

__all__ = ["NumpyEvaluator", "FILE_FORMAT", "read_evaluator_file"]

#: version of the evaluator file format (1: the hybrid evaluator's first files, which name no family)
FILE_FORMAT = 2


def read_evaluator_file(path) -> tuple[dict, dict[str, np.ndarray]]:
    """``(header, arrays)`` of an evaluator file written by :meth:`NumpyEvaluator.save`."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"no evaluator file {path}")
    try:
        with np.load(path) as f:
            arrays = {k: f[k] for k in f.files}
    except (OSError, ValueError) as err:
        raise ConfigError(f"{path} is not an evaluator file (.npz): {err}") from err
    if "header" not in arrays:
        raise ConfigError(f"{path} has no 'header' entry: not an evaluator file")
    try:
        header = json.loads(bytes(arrays.pop("header")).decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"{path}: unreadable evaluator header: {err}") from err
    if header.get("format") == 1 and "family" not in header:  # the hybrid evaluator's first format
        header["family"] = "hybrid"
    if header.get("format") not in (1, FILE_FORMAT) or "family" not in header:
        raise ConfigError(f"{path}: evaluator file format {header.get('format')!r} with family "
                          f"{header.get('family')!r}; this version reads format {FILE_FORMAT}")
    return header, arrays


class NumpyEvaluator:
    """Base of the torch-free evaluators: meets :class:`hybrid_felan.dynamics.Dynamics` plus ``decompose``.

    Every method takes one sample (``q`` (nq,), ``v``, ``a`` (nv,)) or a batch ((N, nq), (N, nv)) and returns
    the matching shape. A subclass sets ``nq``, ``nv``, ``family`` and fills the hooks ``_terms``,
    ``_mass_matrix``, ``_friction`` (each takes one sample or a batch: the online path skips the batch axis),
    ``_chain_inertia`` (batched) and ``_header``, ``_arrays``, ``_from_file`` for files.
    Work arrays and Pinocchio data belong to the instance: use one instance per thread.
    """

    #: families this class reads from files
    families: ClassVar[tuple[str, ...]] = ()
    family: str = ""
    nq: int
    nv: int

    # ------------------------------------------------------------------------------------------ hooks
    def _terms(self, q, v, a) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(inertial, coriolis, gravity, friction), each (nv,) or (N, nv), of one sample or a batch."""
        raise NotImplementedError

    def _mass_matrix(self, q) -> np.ndarray:
        raise NotImplementedError

    def _friction(self, v) -> np.ndarray:
        raise NotImplementedError

    def _chain_inertia(self, q) -> dict:
        raise NotImplementedError

    def _inverse_dynamics(self, q, v, a) -> np.ndarray:
        i, c, g, f = self._terms(q, v, a)
        return i + c + g + f

    def _nonlinear_effects(self, q, v) -> np.ndarray:
        _, c, g, _ = self._terms(q, v, np.zeros_like(v))
        return c + g

    def _gravity(self, q) -> np.ndarray:
        zero = np.zeros(q.shape[:-1] + (self.nv,))
        return self._terms(q, zero, zero)[2]

    # ------------------------------------------------------------------------------------------ inputs
    @staticmethod
    def _array(x, width: int, name: str) -> np.ndarray:
        """``x`` as a float64 (width,) sample or (N, width) batch (the hooks take both)."""
        arr = x if type(x) is np.ndarray and x.dtype == np.float64 else np.asarray(x, dtype=float)
        shape = arr.shape
        if not shape or shape[-1] != width or len(shape) > 2:
            as_batch(arr, width, name)  # raises the error that names the expected shapes
        return arr

    def _qva(self, q, v, a=None):
        q, v = self._array(q, self.nq, "q"), self._array(v, self.nv, "v")
        if a is not None:
            a = self._array(a, self.nv, "a")
        n = q.shape[:-1]
        if v.shape[:-1] != n or (a is not None and a.shape[:-1] != n):
            raise DatasetError(f"q, v, a must be one sample each or batches of one size, got shapes {q.shape}, "
                               f"{v.shape}, {None if a is None else a.shape}")
        return q, v, a

    # ------------------------------------------------------------------------------------------ Dynamics
    def decompose(self, q, v, a) -> TorqueDecomposition:
        """Inertial ``H a``, Coriolis ``C ν``, gravity ``g`` and friction generalised forces, (nv,) or (N, nv)."""
        return TorqueDecomposition(*self._terms(*self._qva(q, v, a)))

    def inverse_dynamics(self, q, v, a) -> np.ndarray:
        """``H a + C ν + g + friction``, (nv,) or (N, nv): the prediction of ``Sᵀτ + Σ J_cᵀ f_c``."""
        return self._inverse_dynamics(*self._qva(q, v, a))

    def predict(self, q, v, a) -> np.ndarray:
        """Same as :meth:`inverse_dynamics` (the models' name)."""
        return self.inverse_dynamics(q, v, a)

    def mass_matrix(self, q) -> np.ndarray:
        """``H(q)``, (nv, nv) or (N, nv, nv)."""
        return self._mass_matrix(self._array(q, self.nq, "q"))

    def nonlinear_effects(self, q, v) -> np.ndarray:
        """``C(q, ν)ν + g(q)`` (friction excluded), (nv,) or (N, nv)."""
        return self._nonlinear_effects(*self._qva(q, v)[:2])

    def gravity(self, q) -> np.ndarray:
        """``g(q)``, (nv,) or (N, nv)."""
        return self._gravity(self._array(q, self.nq, "q"))

    def friction(self, v) -> np.ndarray:
        """Joint friction as a generalised force (zero on base rows), (nv,) or (N, nv)."""
        return self._friction(self._array(v, self.nv, "v"))

    def chain_inertia(self, q) -> dict:
        """Composite inertia per chain name (``"base"`` first; ``"total"`` without chain structure), as
        :class:`hybrid_felan.robots.ChainInertia` in the base frame, arrays (N, ...) for a batch."""
        out = self._chain_inertia(as_batch(q, self.nq, "q"))
        if np.ndim(q) != 1:
            return out
        from ...robots.robot_model import ChainInertia

        return {k: ChainInertia(c.mass[0], c.first_moment[0], c.rotational_inertia[0]) for k, c in out.items()}

    # ------------------------------------------------------------------------------------------ files
    def _header(self) -> dict:
        raise NotImplementedError

    def _arrays(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    @classmethod
    def _from_file(cls, header: dict, arrays: dict[str, np.ndarray], path: Path) -> "NumpyEvaluator":
        raise NotImplementedError

    def save(self, path) -> Path:
        """Write the evaluator to one ``.npz`` file (JSON header naming the family + arrays); returns the path."""
        path = Path(path)
        header = {"format": FILE_FORMAT, "family": self.family, **self._header()}
        arrays = {"header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8), **self._arrays()}
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path) -> "NumpyEvaluator":
        """Rebuild an evaluator of this class from a file written by :meth:`save`."""
        header, arrays = read_evaluator_file(path)
        if header["family"] not in cls.families:
            raise ConfigError(f"{path} holds a {header['family']!r} evaluator, not a {cls.__name__} "
                              f"(families {', '.join(cls.families)}); use load_evaluator(path)")
        try:
            return cls._from_file(header, arrays, Path(path))
        except KeyError as err:
            raise ConfigError(f"{path}: evaluator file lacks {err}") from err
