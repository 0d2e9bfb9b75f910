"""Durations and rates: explicit units or a clear error."""

from __future__ import annotations

import pytest

from edge.units import format_duration, parse_duration, parse_rate


@pytest.mark.parametrize(
    "text, seconds",
    [("1 min", 60.0), ("60 s", 60.0), ("0.5h", 1800.0), ("250 ms", 0.25), ("4.44 min", 266.4), ("1e1 s", 10.0)],
)
def test_durations(text: str, seconds: float) -> None:
    assert parse_duration(text) == pytest.approx(seconds)


@pytest.mark.parametrize(
    "bad, fragment",
    [
        (5, "needs a unit"),
        ("5", "needs a unit"),
        ("5 parsecs", "unknown time unit"),
        ("min", "cannot read"),
        (None, "must be a string"),
        (True, "needs a unit"),
    ],
)
def test_bad_durations(bad: object, fragment: str) -> None:
    with pytest.raises(ValueError, match=fragment):
        parse_duration(bad)


def test_rates() -> None:
    assert parse_rate("0.06 /min") == pytest.approx(0.001)
    assert parse_rate("2 per s") == 2.0
    for bad in ("0.1", "x /min", "-1 /s", "1 /lightyear"):
        with pytest.raises(ValueError):
            parse_rate(bad)


def test_format_roundtrip() -> None:
    assert format_duration(180.0) == "3 min" and parse_duration(format_duration(42.0)) == 42.0
