"""Readings -> the controller's Frame: pure logic, no I/O, unit-tested on its own.

The rules that turn qualified readings into what each loop may act on:

* a GOOD finite value is used, and remembered as the tag's last good value;
* an UNCERTAIN value follows the tag's ``uncertain`` policy: ``use`` it as good,
  ``hold`` the last good value (while that is younger than the tag's ``max_age``), or
  ``failsafe`` (treat it as bad, the default);
* anything else is not usable. A loop whose PV or SP is not usable goes to fail-safe;
  its setpoint value shown is the last good one (hold-last-good), so the trend and the
  operator see what the loop last followed;
* a loop whose output writes were refused ``max_failed_writes`` times in a row goes to
  fail-safe too (the integrator must not run on an output the plant never got);
* the operator's requests (MAN/AUTO, manual output, local setpoint) come from the
  command inbox's state, not from readings: operator tags are one source of commands;
* an output read back (``readback: true``) with a GOOD finite value is the value the
  device holds (``Frame.out_held``), from which a loop starts at start and after a
  reconnect (edge.controller); anything else leaves it NaN: not known.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from drivers.base import Quality, Reading
from edge.controller import Frame


@dataclass(frozen=True)
class LoopSignals:
    """The tags one loop reads, and its configured constant setpoint (if any)."""

    name: str
    pv: str
    sp: str | float
    sp_next: str | None
    out: str


@dataclass(frozen=True)
class TagPolicy:
    uncertain: str = "failsafe"  # use | hold | failsafe
    max_age: float | None = None


@dataclass
class FrameExtras:
    """What the frame builder decided beside the Frame, for the snapshot and the log."""

    reasons: list[str]  # per loop: why it must fail safe ('' if it need not)
    pv_quality: list[Quality]
    sp_quality: list[Quality]


class FrameBuilder:
    def __init__(
        self, loops: Sequence[LoopSignals], disturbances: Sequence[str], policies: Mapping[str, TagPolicy]
    ) -> None:
        self.loops = list(loops)
        self.disturbances = list(disturbances)
        self.policies = dict(policies)
        self._last_good: dict[str, tuple[float, float]] = {}  # tag -> (value, timestamp)
        self._r_last = [loop.sp if isinstance(loop.sp, float) else 0.0 for loop in self.loops]

    def _usable(self, name: str, reading: Reading, now: float) -> float | None:
        """The value a loop may act on, or None."""
        if reading.usable:
            self._last_good[name] = (reading.value, reading.timestamp)
            return reading.value
        if reading.quality is Quality.UNCERTAIN and math.isfinite(reading.value):
            policy = self.policies.get(name, TagPolicy())
            if policy.uncertain == "use":
                return reading.value
            if policy.uncertain == "hold" and name in self._last_good:
                value, stamp = self._last_good[name]
                if policy.max_age is None or now - stamp <= policy.max_age:
                    return value
        return None

    def build(
        self,
        readings: Mapping[str, Reading],
        now: float,
        *,
        manual: Sequence[bool],
        manual_output: Sequence[float],
        local_sp: Sequence[float | None],
        writes_failing: Sequence[str],
    ) -> tuple[Frame, FrameExtras]:
        """``manual`` / ``manual_output`` / ``local_sp``: the operator state per loop;
        ``writes_failing``: per loop, '' or why its output writes are failing."""
        n = len(self.loops)
        y, r, r_next = np.zeros(n), np.zeros(n), np.zeros(n)
        y_good, r_good = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        reasons = [""] * n
        pv_q, sp_q = [Quality.GOOD] * n, [Quality.GOOD] * n
        for i, loop in enumerate(self.loops):
            pv = readings[loop.pv]
            pv_q[i] = pv.quality
            value = self._usable(loop.pv, pv, now)
            if value is not None:
                y[i], y_good[i] = value, True
            else:
                reasons[i] = _why("pv", loop.pv, pv)
            if local_sp[i] is not None:
                r[i], r_good[i] = float(local_sp[i]), True  # type: ignore[arg-type]
            elif isinstance(loop.sp, str):
                sp = readings[loop.sp]
                sp_q[i] = sp.quality
                value = self._usable(loop.sp, sp, now)
                if value is not None:
                    r[i], r_good[i] = value, True
                    self._r_last[i] = value
                else:
                    r[i] = self._r_last[i]
                    reasons[i] = reasons[i] or _why("sp", loop.sp, sp)
            else:
                r[i], r_good[i] = loop.sp, True
            r_next[i] = r[i]
            if loop.sp_next is not None and local_sp[i] is None:
                value = self._usable(loop.sp_next, readings[loop.sp_next], now)
                if value is not None:
                    r_next[i] = value
            if writes_failing[i]:
                reasons[i] = reasons[i] or writes_failing[i]
        d = np.zeros(len(self.disturbances))
        d_good = True
        for j, name in enumerate(self.disturbances):
            value = self._usable(name, readings[name], now)
            if value is None:
                d_good = False
            else:
                d[j] = value
        out_ok = np.array([not w for w in writes_failing], dtype=bool)
        held = [readings.get(loop.out) for loop in self.loops]
        out_held = np.array([rd.value if rd is not None and rd.usable else math.nan for rd in held])
        frame = Frame(
            y=y,
            r=r,
            r_next=r_next,
            d=d,
            y_good=y_good,
            r_good=r_good,
            d_good=d_good,
            manual=np.array(manual, dtype=bool),
            manual_output=np.array(manual_output, dtype=float),
            out_ok=out_ok,
            out_held=out_held,
        )
        return frame, FrameExtras(reasons, pv_q, sp_q)


def _why(role: str, tag: str, reading: Reading) -> str:
    detail = f": {reading.status}" if reading.status else ""
    if reading.quality is Quality.GOOD:  # good but not finite
        return f"{role} {tag} not a finite number"
    return f"{role} {tag} {reading.quality.value}{detail}"
