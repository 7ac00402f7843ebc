"""Batch shapes: one sample ``(width,)`` or a batch ``(N, width)``, as every dynamics method takes them."""

from __future__ import annotations

import numpy as np

from ..errors import DatasetError

__all__ = ["as_batch"]


def as_batch(x: np.ndarray, width: int, name: str) -> np.ndarray:
    """(N, width) float64 view of a (width,) or (N, width) input; raise a DatasetError naming ``name`` otherwise."""
    arr = np.asarray(x, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != width:
        raise DatasetError(f"{name} must have shape (N, {width}) or ({width},), got {np.shape(x)}")
    return arr
