"""from_mapping converts with msgspec and still refuses, by name and value, what msgspec lets through."""
import dataclasses
import math
from typing import Literal

import pytest

from tse_fb.config import ConfigError, field, from_mapping, positive


@dataclasses.dataclass(frozen=True)
class _Inner:
    port: int = field(1510, doc="a UDP port")
    gains: tuple[float, float] = field((1.0, 2.0), doc="two gains", check=lambda v: None if min(v) > 0 else "must be > 0")
    derived: float = dataclasses.field(default=0.0, init=False)

    def __post_init__(self):
        if not 0 < self.port <= 65535:
            raise ValueError(f"port = {self.port} is not a UDP port")
        if self.port == 1:
            raise ConfigError("port 1 is refused as it is")


@dataclasses.dataclass(frozen=True)
class _Outer:
    rate_hz: float = field(doc="a rate", check=positive)
    kind: Literal["a", "b"] = field("a", doc="a kind")
    hold_s: float | None = field(None, doc="optional")
    inner: _Inner = field(default_factory=_Inner, doc="nested")
    items: tuple[_Inner, ...] = field((), doc="a list of tables")


@pytest.mark.parametrize("table, message", [
    ({}, r"^missing key x\.rate_hz \(a rate\)$"),
    ({"rate_hz": 1.0, "rat": 2}, r"^unknown key x\.rat = 2 \(known: hold_s, inner, items, kind, rate_hz\)$"),
    ({"rate_hz": 1.0, "inner": {"derived": 3.0}}, r"^unknown key x\.inner\.derived = 3\.0"),  # msgspec would set it
    ({"rate_hz": "fast"}, r"^x\.rate_hz must be a number, got 'fast'$"),
    ({"rate_hz": 0}, r"^x\.rate_hz = 0 must be > 0$"),
    ({"rate_hz": math.nan}, r"^x\.rate_hz must be finite, got nan$"),               # msgspec takes nan
    ({"rate_hz": 1.0, "inner": {"gains": [1.0, math.inf]}}, r"^x\.inner\.gains\[1\] must be finite, got inf$"),
    ({"rate_hz": 1.0, "inner": {"gains": [1.0]}}, r"^x\.inner\.gains must have 2 elements, got 1: \[1\.0\]$"),
    ({"rate_hz": 1.0, "inner": {"port": True}}, r"^x\.inner\.port must be an integer, got True$"),
    ({"rate_hz": 1.0, "kind": "c"}, r"^x\.kind must be one of \['a', 'b'\], got 'c'$"),
    ({"rate_hz": 1.0, "hold_s": "long"}, r"^x\.hold_s must be a number, got 'long'$"),
    ({"rate_hz": 1.0, "inner": 3}, r"^x\.inner must be a table, got 3$"),
    ({"rate_hz": 1.0, "inner": {"port": 70000}}, r"^x\.inner: port = 70000 is not a UDP port$"),
    ({"rate_hz": 1.0, "inner": {"port": 1}}, r"^port 1 is refused as it is$"),
    ({"rate_hz": 1.0, "items": [{}, {"gains": [1.0, -1.0]}]}, r"^x\.items\[1\]\.gains = \[1\.0, -1\.0\] must be > 0$"),
    ({"rate_hz": 1.0, "items": [{"port": 0}]}, r"^x\.items\[0\]: port = 0 is not a UDP port$"),
])
def test_errors_name_the_field_and_the_value(table, message):
    with pytest.raises(ConfigError, match=message):
        from_mapping(_Outer, table, "x")


def test_values_convert_to_the_annotated_types():
    cfg = from_mapping(_Outer, {"rate_hz": 5, "hold_s": 2, "items": [{"gains": [3, 4]}]}, "x")
    assert cfg == _Outer(rate_hz=5.0, hold_s=2.0, items=(_Inner(gains=(3.0, 4.0)),))
    assert type(cfg.rate_hz) is float and type(cfg.items[0].gains[0]) is float and cfg.inner == _Inner()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.rate_hz = 1.0
