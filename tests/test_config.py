"""Strict TOML config loading into frozen dataclasses."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import pytest

from protocol.config import config_from_dict, config_to_dict, load_config, parse_literal, require, with_overrides
from protocol.errors import ConfigError


class Color(enum.Enum):
    RED = "red"
    BLUE = "blue"


@dataclass(frozen=True)
class Inner:
    rate_hz: float = 10.0
    names: tuple[str, ...] = ("a",)

    def __post_init__(self):
        require(self.rate_hz > 0, "rate_hz", "must be positive")


@dataclass(frozen=True)
class Outer:
    count: int = 3
    color: Color = Color.RED
    span_m: tuple[float, float] = (1.0, 6.0)
    limit: float | None = None
    inner: Inner = field(default_factory=Inner)


def test_defaults_and_round_trip():
    cfg = config_from_dict(Outer, {})
    assert cfg == Outer()
    assert config_from_dict(Outer, config_to_dict(cfg)) == cfg


def test_values_are_converted():
    cfg = config_from_dict(Outer, {"count": 5, "color": "blue", "span_m": [2, 3], "inner": {"rate_hz": 5}})
    assert cfg.color is Color.BLUE and cfg.span_m == (2.0, 3.0) and cfg.inner.rate_hz == 5.0
    assert isinstance(cfg.span_m[0], float)


@pytest.mark.parametrize(
    ("data", "field_name"),
    [
        ({"cont": 1}, "cont"),
        ({"count": 1.5}, "count"),
        ({"count": True}, "count"),
        ({"color": "green"}, "color"),
        ({"span_m": [1.0]}, "span_m"),
        ({"span_m": [1.0, "x"]}, "span_m[1]"),
        ({"inner": {"rate_hz": -1.0}}, "inner.rate_hz"),
        ({"inner": {"bogus": 1}}, "inner.bogus"),
        ({"inner": 3}, "inner"),
        ({"limit": float("nan")}, "limit"),
    ],
)
def test_bad_values_name_the_field(data, field_name):
    with pytest.raises(ConfigError) as info:
        config_from_dict(Outer, data)
    assert info.value.field == field_name
    assert str(info.value).startswith(field_name)


def test_load_from_toml_with_section_and_overrides(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[outer]\ncount = 7\n[outer.inner]\nrate_hz = 2.5\n')
    cfg = load_config(Outer, path, section="outer", overrides={"inner.names": '["x", "y"]', "color": "blue"})
    assert cfg.count == 7 and cfg.inner.rate_hz == 2.5 and cfg.inner.names == ("x", "y")
    assert cfg.color is Color.BLUE


def test_load_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(Outer, tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("count = = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(Outer, bad)


def test_with_overrides_revalidates():
    cfg = with_overrides(Outer(), {"inner.rate_hz": "20"})
    assert cfg.inner.rate_hz == 20.0
    with pytest.raises(ConfigError):
        with_overrides(Outer(), {"inner.rate_hz": "0"})
    assert parse_literal("true") is True and parse_literal("abc") == "abc"
