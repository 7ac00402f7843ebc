"""One home for configuration: frozen settings dataclasses that build from and write to plain dicts.

Every settings and config class of the toolkit (model settings, training, true-robot and robot specs, CLI
configs) derives from :class:`Config`: ``from_dict`` rejects unknown keys (listing the valid ones), fills
nested ``Config`` fields from nested dicts and turns JSON lists into tuples where the field is a tuple;
``to_dict`` gives JSON-able values that ``from_dict`` reads back to an equal object. Validation belongs in
``__post_init__`` (raise :class:`hybrid_felan.errors.ConfigError` there).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import ConfigError

__all__ = ["Config", "check_keys", "read_json", "to_jsonable", "is_integer", "is_number"]


def is_integer(x) -> bool:
    """An int or numpy integer, not a bool."""
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def is_number(x) -> bool:
    """A real int / float (numpy included), not a bool."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def check_keys(d: Any, valid, where: str, *, required=()) -> dict:
    """``dict(d)`` after checking it is a mapping with only ``valid`` keys and every ``required`` one.

    Raises
    ------
    ConfigError
        Not a mapping, an unknown key (the message lists the valid ones) or a missing required key.
    """
    if not isinstance(d, Mapping):
        raise ConfigError(f"{where} must be a JSON object (mapping), got {type(d).__name__}")
    valid = tuple(valid)
    unknown = sorted(str(k) for k in set(d) - set(valid))
    if unknown:
        raise ConfigError(f"unknown keys {unknown} in {where}; valid keys: {', '.join(valid)}")
    missing = [k for k in required if k not in d]
    if missing:
        raise ConfigError(f"missing keys {missing} in {where}")
    return dict(d)


_JSON_TYPES = {dict: "a JSON object", list: "a JSON array", str: "a JSON string", float: "a JSON number",
               int: "a JSON integer", bool: "a JSON boolean"}


def _json_kind(value: Any) -> str:
    if value is None:
        return "null"
    for tp in (bool, dict, list, str, int, float):  # bool before int: True is an int
        if isinstance(value, tp):
            return _JSON_TYPES[tp]
    return type(value).__name__


def read_json(path, what: str, *, expect: type | tuple[type, ...] | None = None) -> Any:
    """The JSON content of ``path``; a one-line ConfigError naming the file (and ``what`` it should be) otherwise.

    Parameters
    ----------
    path : str or Path
        The file (UTF-8, a leading byte-order mark accepted).
    what : str
        What the file should hold, for the messages ("truth file", "config file", ...).
    expect : type or tuple of types, optional
        The type the top-level value must have (``dict`` for an object, ``list`` for an array); any when None.

    Raises
    ------
    ConfigError
        Missing, a directory, unreadable, not UTF-8, empty, not valid JSON, nested too deeply, or its top
        level not of type ``expect``.
    """
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"cannot read {what} {path}: it is a directory, not a file")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ConfigError(f"cannot read {what} {path}: {err}") from err
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise ConfigError(f"cannot read {what} {path}: not UTF-8 text (byte {err.start}: {err.reason})") from err
    if not text.strip():
        raise ConfigError(f"{what} {path} is empty: expected JSON")
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"{what} {path} is not valid JSON: {err}") from err
    except RecursionError as err:
        raise ConfigError(f"{what} {path} is not valid JSON: nested too deeply") from err
    if expect is not None:
        kinds = expect if isinstance(expect, tuple) else (expect,)
        # a JSON integer where a number is expected is fine; a bool is never a number
        ok = isinstance(value, kinds) and not (isinstance(value, bool) and bool not in kinds)
        ok |= float in kinds and isinstance(value, int) and not isinstance(value, bool)
        if not ok:
            wanted = " or ".join(_JSON_TYPES.get(k, k.__name__) for k in kinds)
            raise ConfigError(f"{what} {path} must hold {wanted} at its top level, got {_json_kind(value)}")
    return value


def to_jsonable(value: Any) -> Any:
    """Plain JSON types of a value: Config -> dict, tuples / arrays -> lists, numpy scalars -> Python."""
    if isinstance(value, Config):
        return value.to_dict()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def _alternatives(tp) -> tuple:
    """The members of a union annotation (``X | None``, ``Optional[X]``; typing flattens nested unions), or ``(tp,)``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return typing.get_args(tp)
    return (tp,)


def _config_type(tp) -> type | None:
    """The Config subclass named by an annotation (``X``, ``X | None``, ``Optional[X]``), else None."""
    return next((a for a in _alternatives(tp) if isinstance(a, type) and issubclass(a, Config)), None)


def _tuple_item_config(tp) -> type | None:
    """The Config subclass of a ``tuple[X, ...]`` annotation's items, else None."""
    for a in _alternatives(tp):
        args = [x for x in typing.get_args(a) if x is not Ellipsis] if typing.get_origin(a) is tuple else []
        if len(args) == 1 and _config_type(args[0]) is not None:
            return _config_type(args[0])
    return None


def _is_tuple(tp) -> bool:
    return any(a is tuple or typing.get_origin(a) is tuple for a in _alternatives(tp))


class Config:
    """Mixin of frozen dataclasses: ``from_dict`` / ``to_dict`` / ``replace`` with strict keys.

    A subclass is declared ``@dataclass(frozen=True) class S(Config): ...``. The name used in error messages
    is the class's ``config_name`` (default: the class name).
    """

    config_name: typing.ClassVar[str | None] = None

    @classmethod
    def _where(cls) -> str:
        return cls.config_name or cls.__name__

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None, *, where: str | None = None):
        """Build from a mapping (None: the defaults); unknown keys raise a ConfigError listing the valid ones.

        Nested Config fields accept a mapping; tuple fields accept lists.
        """
        where = where or cls._where()
        if d is None:
            d = {}
        if isinstance(d, cls):
            return d
        required = [f.name for f in dataclasses.fields(cls)
                    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
        d = check_keys(d, cls.field_names(), where, required=required)
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for name, value in d.items():
            tp = hints.get(name)
            sub, item = _config_type(tp), _tuple_item_config(tp)
            if sub is not None and isinstance(value, Mapping):
                value = sub.from_dict(value, where=f"{where}.{name}")
            elif item is not None and isinstance(value, (list, tuple)):
                value = tuple(item.from_dict(v, where=f"{where}.{name}[{i}]") if isinstance(v, Mapping) else v
                              for i, v in enumerate(value))
            elif _is_tuple(tp) and isinstance(value, list):
                value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
            kwargs[name] = value
        try:
            return cls(**kwargs)
        except TypeError as err:  # a wrong value type the dataclass itself rejected
            raise ConfigError(f"{where}: {err}") from err

    def to_dict(self) -> dict:
        """JSON-able dict that :meth:`from_dict` reads back to an equal object."""
        return {f.name: to_jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def require(self, ok: bool, field: str, what: str) -> None:
        """For ``__post_init__``: raise a ConfigError ``"<Class>.<field> must be <what>, got <value>"`` unless ok."""
        if not ok:
            raise ConfigError(f"{self._where()}.{field} must be {what}, got {getattr(self, field)!r}")

    def replace(self, **changes):
        """A copy with ``changes`` (validated again); unknown names raise a ConfigError."""
        check_keys(changes, self.field_names(), self._where())
        return dataclasses.replace(self, **changes)
