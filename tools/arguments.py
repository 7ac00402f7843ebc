"""Command-line argument helpers shared by the ``hybrid-felan`` subcommands."""

from __future__ import annotations

import json

from hybrid_felan.errors import ConfigError

__all__ = ["parse_assignments"]


def parse_assignments(items: list[str], *, flag: str = "--set") -> dict:
    """``KEY=VALUE`` strings (a repeatable flag) as a dict; VALUE is parsed as JSON when it can be (numbers, lists,
    true / false / null), else kept as a string.

    Raises
    ------
    ConfigError
        An item without ``=`` (the message names the flag and the item).
    """
    out = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"{flag} expects KEY=VALUE, got {item!r}")
        key, raw = item.split("=", 1)
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip()] = raw
    return out
