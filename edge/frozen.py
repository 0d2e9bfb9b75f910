"""Frozen values: a reading that stops changing while the controller moves its output.

A transmitter that hangs, a gateway that keeps serving its last buffer or a plant
simulator that stalled all still answer GOOD; only the value shows it, and only while the
process is being pushed. A tag with ``frozen_after: DURATION`` is watched:

* the clock starts at the first output move after the value last changed (a steady
  output on a steady process is no evidence of anything);
* unchanged for ``frozen_after`` since then: UNCERTAIN, status ``frozen for N s``;
  unchanged for twice as long: BAD;
* any change of the value ends it at once (the reading is passed through).

"The output" is the loop's output for a loop's PV; for any other tag (a plant's sample
counter, a disturbance) any loop's output. Only GOOD finite readings are judged; a
reading that is already bad is passed through and leaves the watch as it was.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

from drivers.base import Quality, Reading


@dataclass
class _Watch:
    limit: float  # frozen_after, seconds
    outputs: tuple[str, ...]  # the output tags whose moves count
    value: float | None = None  # the last GOOD value seen
    since: float | None = None  # when the frozen clock started (None: not running)


class FrozenWatch:
    """Marks watched readings UNCERTAIN / BAD; ``apply`` after each read, ``note_outputs``
    after each write."""

    def __init__(self, frozen_after: Mapping[str, float], outputs_of: Mapping[str, Sequence[str]]) -> None:
        """``frozen_after``: tag -> seconds; ``outputs_of``: tag -> the output tags that
        must move for its stillness to count."""
        self._watch = {name: _Watch(limit, tuple(outputs_of[name])) for name, limit in frozen_after.items()}
        self._last_out: dict[str, float] = {}

    @classmethod
    def for_loops(cls, frozen_after: Mapping[str, float], loops: Sequence[tuple[str, str]]) -> FrozenWatch:
        """``loops``: (pv, out) per loop. A loop's PV watches its own output; other tags all outputs."""
        own = {pv: [out] for pv, out in loops}
        every = [out for _, out in loops]
        return cls(frozen_after, {name: own.get(name, every) for name in frozen_after})

    def apply(self, readings: Mapping[str, Reading], now: float) -> dict[str, Reading]:
        """``now``: the sample's time (its deadline: the same reference as ``note_outputs``)."""
        out = dict(readings)
        for name, w in self._watch.items():
            rd = readings.get(name)
            if rd is None or not rd.usable:
                continue
            if w.value is None or rd.value != w.value:
                w.value, w.since = rd.value, None
                continue
            if w.since is None:
                continue
            still = now - w.since
            if still >= w.limit * (1 - 1e-9):  # whole periods may sum a rounding below the limit
                quality = Quality.BAD if still >= 2.0 * w.limit * (1 - 1e-9) else Quality.UNCERTAIN
                out[name] = replace(rd, quality=quality, status=f"frozen for {still:.4g} s")
        return out

    def note_outputs(self, outputs: Mapping[str, float], now: float) -> None:
        """The outputs just written: a move starts the clock of every tag that watches it."""
        moved = {
            name
            for name, value in outputs.items()
            if math.isfinite(value) and name in self._last_out and value != self._last_out[name]
        }
        self._last_out.update({n: v for n, v in outputs.items() if math.isfinite(v)})
        if not moved:
            return
        for w in self._watch.values():
            if w.since is None and w.value is not None and moved.intersection(w.outputs):
                w.since = now
