"""argparse value types shared by every ``edge`` subcommand: one clear line per bad value."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

from edge.units import parse_duration


def int_in_range(lo: int, hi: int, what: str, hint: str = "") -> Callable[[str], int]:
    """An integer ``lo..hi``; ``what`` names it in the message."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be an integer, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{what} must be {lo}..{hi}{hint}, got {value}")
        return value

    return parse


def number(minimum: float, *, inclusive: bool, what: str = "value") -> Callable[[str], float]:
    """A finite number above (or at, with ``inclusive``) ``minimum``."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, got {text!r}") from None
        ok = value >= minimum if inclusive else value > minimum
        if not (math.isfinite(value) and ok):
            relation = ">=" if inclusive else ">"
            raise argparse.ArgumentTypeError(f"{what} must be a finite number {relation} {minimum:g}, got {text!r}")
        return value

    return parse


def duration(text: str) -> float:
    """A duration with its unit ('900 min', '60 s'), in seconds."""
    try:
        return parse_duration(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
