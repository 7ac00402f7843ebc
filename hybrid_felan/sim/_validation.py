"""Field checks shared by the simulators' config dataclasses."""

from __future__ import annotations

from typing import Mapping

import numpy as np

from ..config import is_number
from ..errors import ConfigError

__all__ = ["check_fields", "positive_finite", "nonnegative_finite"]


def positive_finite(x) -> bool:
    """A real number, finite and > 0 (not a bool)."""
    return is_number(x) and bool(np.isfinite(x)) and x > 0


def nonnegative_finite(x) -> bool:
    """A real number, finite and >= 0 (not a bool)."""
    return is_number(x) and bool(np.isfinite(x)) and x >= 0


def check_fields(cls_name: str, checks: Mapping[str, bool], obj) -> None:
    """Raise a ConfigError naming the first field whose check is False, with its value."""
    for name, ok in checks.items():
        if not ok:
            raise ConfigError(f"{cls_name}.{name} has an invalid value {getattr(obj, name)!r}")
