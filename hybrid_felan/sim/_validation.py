"""Field checks shared by the simulators' config dataclasses."""

from __future__ import annotations

from typing import Mapping

from ..errors import ConfigError

__all__ = ["check_fields"]


def check_fields(cls_name: str, checks: Mapping[str, bool], obj) -> None:
    """Raise a ConfigError naming the first field whose check is False, with its value."""
    for name, ok in checks.items():
        if not ok:
            raise ConfigError(f"{cls_name}.{name} has an invalid value {getattr(obj, name)!r}")
