"""Durations with explicit units.

Process engineers mix minutes and seconds freely; a bare number for a time is the
classic source of a 60x tuning error, so every duration in YAML must carry its unit.
Internally every duration is a float number of seconds.
"""

from __future__ import annotations

import math
import re
from typing import Annotated

from pydantic import BeforeValidator, PlainSerializer

_UNITS: dict[str, float] = {
    "ms": 1e-3,
    "s": 1.0,
    "sec": 1.0,
    "second": 1.0,
    "seconds": 1.0,
    "min": 60.0,
    "minute": 60.0,
    "minutes": 60.0,
    "h": 3600.0,
    "hr": 3600.0,
    "hour": 3600.0,
    "hours": 3600.0,
}

_PATTERN = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([A-Za-z]+)\s*$")


def parse_duration(text: object) -> float:
    """Parse '1 min', '60 s', '0.5h', '250 ms' into seconds.

    Raises ValueError (which pydantic turns into a located config error) for a bare
    number, an unknown unit, or a non-finite value.
    """
    if isinstance(text, (bool, int, float)):
        raise ValueError(f"a duration needs a unit, e.g. '{text} min' or '{text} s'")
    if not isinstance(text, str):
        raise ValueError("a duration must be a string such as '1 min' or '60 s'")
    match = _PATTERN.match(text)
    if not match:
        try:
            float(text)
        except ValueError:
            pass
        else:
            raise ValueError(f"a duration needs a unit, e.g. '{text.strip()} min' or '{text.strip()} s'")
        raise ValueError(f"cannot read duration {text!r}; write e.g. '1 min' or '60 s'")
    number, unit = match.groups()
    factor = _UNITS.get(unit.lower())
    if factor is None:
        known = ", ".join(sorted(set(_UNITS)))
        raise ValueError(f"unknown time unit {unit!r} in {text!r}; known units: {known}")
    value = float(number) * factor
    if not math.isfinite(value):
        raise ValueError(f"duration {text!r} is not finite")
    return value


def format_duration(seconds: float) -> str:
    """Inverse of parse_duration for messages and trend headers."""
    if seconds % 60 == 0:
        return f"{seconds / 60:g} min"
    return f"{seconds:g} s"


def _duration_validator(value: object) -> float:
    return parse_duration(value)


Duration = Annotated[float, BeforeValidator(_duration_validator), PlainSerializer(format_duration)]
"""A config field holding a duration with an explicit unit, stored as seconds."""


def parse_rate(text: object) -> float:
    """Parse a rate such as '0.05 /min' or '0.5 per s' into units per second."""
    if not isinstance(text, str) or ("/" not in text and " per " not in text):
        raise ValueError("a rate needs a time unit, e.g. '0.05 /min' or '0.001 /s'")
    amount, _, unit = text.replace(" per ", "/").partition("/")
    try:
        value = float(amount)
    except ValueError:
        raise ValueError(f"cannot read rate {text!r}; write e.g. '0.05 /min'") from None
    per = parse_duration("1 " + unit.strip())
    rate = value / per
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate {text!r} must be finite and > 0")
    return rate


Rate = Annotated[float, BeforeValidator(parse_rate)]
"""A config field holding a rate per unit time, stored as units per second."""
