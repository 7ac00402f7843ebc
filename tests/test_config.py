"""The one config home: strict keys, nested configs, JSON round trips, readable errors."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from hybrid_felan.config import Config, check_keys, read_json, to_jsonable
from hybrid_felan.errors import ConfigError


@dataclass(frozen=True)
class Inner(Config):
    name: str
    gain: float = 1.0

    def __post_init__(self):
        if not self.gain > 0:
            raise ConfigError(f"gain must be > 0, got {self.gain!r}")


@dataclass(frozen=True)
class Outer(Config):
    inner: Inner | None = None
    items: tuple[Inner, ...] = ()
    bounds: tuple[float, ...] = (0.0, 1.0)
    label: str = "x"


def test_round_trip_through_json_gives_an_equal_object():
    cfg = Outer(inner=Inner("a", 2.0), items=(Inner("b"), Inner("c", 3.0)), bounds=(-1.0, 2.0), label="y")
    back = Outer.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    assert isinstance(back.items[1], Inner) and back.bounds == (-1.0, 2.0)


def test_unknown_keys_are_named_with_the_valid_ones():
    with pytest.raises(ConfigError, match=r"unknown keys \['colour'\] in Outer; valid keys: inner, items, bounds, label"):
        Outer.from_dict({"colour": 1})
    with pytest.raises(ConfigError, match=r"unknown keys \['gian'\] in Outer.items\[1\]"):
        Outer.from_dict({"items": [{"name": "a"}, {"name": "b", "gian": 2}]})


def test_missing_required_keys_and_bad_values_raise_config_errors():
    with pytest.raises(ConfigError, match=r"missing keys \['name'\] in Outer.inner"):
        Outer.from_dict({"inner": {"gain": 2.0}})
    with pytest.raises(ConfigError, match="gain must be > 0"):
        Outer.from_dict({"inner": {"name": "a", "gain": -1}})
    with pytest.raises(ConfigError, match="must be a JSON object"):
        Outer.from_dict([1, 2])


def test_defaults_from_none_and_replace_checks_names():
    assert Outer.from_dict(None) == Outer()
    assert Outer().replace(label="z").label == "z"
    with pytest.raises(ConfigError, match=r"unknown keys \['lable'\]"):
        Outer().replace(lable="z")


def test_check_keys_and_read_json(tmp_path):
    assert check_keys({"a": 1}, ("a", "b"), "thing", required=("a",)) == {"a": 1}
    with pytest.raises(ConfigError, match=r"missing keys \['b'\] in thing"):
        check_keys({"a": 1}, ("a", "b"), "thing", required=("b",))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match=r"training config .*bad.json is not valid JSON"):
        read_json(bad, "training config")
    with pytest.raises(ConfigError, match=r"cannot read training config .*missing.json"):
        read_json(tmp_path / "missing.json", "training config")


def test_to_jsonable_turns_numpy_and_tuples_into_plain_types():
    out = to_jsonable({"a": np.arange(3), "b": (np.float64(1.5), np.int64(2)), "c": Inner("n")})
    assert out == {"a": [0, 1, 2], "b": [1.5, 2], "c": {"name": "n", "gain": 1.0}}
    assert type(out["b"][1]) is int
