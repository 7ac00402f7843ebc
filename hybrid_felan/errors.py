"""One exception tree for the toolkit.

Every error raised at a boundary (a file, a robot name, a joint, a data-set field, a config key) is a
:class:`HybridFelanError`; third-party errors are re-raised from it with ``raise ... from err`` and a
message in the user's words.
"""

from __future__ import annotations

__all__ = [
    "HybridFelanError",
    "RobotModelError",
    "DatasetError",
    "ConfigError",
    "NotFittedError",
    "SimulationError",
    "unknown_name_error",
]


class HybridFelanError(Exception):
    """Base class of every error the toolkit raises on purpose."""


class RobotModelError(HybridFelanError, ValueError):
    """A robot description, name, joint or frame is missing or malformed."""


class DatasetError(HybridFelanError, ValueError):
    """A data set has a wrong shape, a non-finite value, a bad time axis or does not fit its robot."""


class ConfigError(HybridFelanError, ValueError):
    """A configuration has an unknown key, a missing key or a value of the wrong type."""


class NotFittedError(HybridFelanError, RuntimeError):
    """A model was used (predict, decompose, export) before ``fit``."""


class SimulationError(HybridFelanError, RuntimeError):
    """A simulator diverged or was given an impossible request."""


def unknown_name_error(kind: str, name: str, valid, cls: type[HybridFelanError] = RobotModelError):
    """Build the error for an unknown name that lists the valid ones.

    Parameters
    ----------
    kind : str
        What the name names ("robot", "joint", "frame", ...).
    name : str
        The name that was asked for.
    valid : iterable of str
        The names that exist.
    cls : type
        The exception class to instantiate.
    """
    listed = ", ".join(sorted(str(v) for v in valid))
    plural = kind[:-1] + "ies" if kind.endswith("y") and kind[-2:-1] not in "aeiou" else kind + "s"
    return cls(f"unknown {kind} {name!r}; valid {plural}: {listed}")
