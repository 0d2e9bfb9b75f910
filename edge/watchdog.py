"""The watchdog tags (``run.watchdog``): a device's heartbeat whose loss stops its loops.

A plant server's sample counter (Modbus input register ``k``, CAN ``WB_Status.K``) read
with ``frozen_after`` turns BAD when the plant stalls (edge.frozen), and BAD when the
device is unreachable. A watchdog tag that is BAD or STALE (or not a finite number) puts
every loop whose PV or output lives on the same driver in fail-safe, with the watchdog's
reason; UNCERTAIN (frozen for less than twice ``frozen_after``) is a warning only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from drivers.base import Quality, Reading


class Watchdog:
    def __init__(self, tags: Mapping[str, str], loops: Sequence[tuple[str, str]]) -> None:
        """``tags``: watchdog tag -> its driver; ``loops``: per loop, the drivers of its PV and output."""
        self.tags = dict(tags)
        self.loops = [set(drivers) for drivers in loops]

    def reasons(self, readings: Mapping[str, Reading]) -> list[str]:
        """Per loop: '' or why its driver's watchdog stops it."""
        out = [""] * len(self.loops)
        for name, driver in self.tags.items():
            rd = readings.get(name)
            if rd is None or (rd.quality not in (Quality.BAD, Quality.STALE) and math.isfinite(rd.value)):
                continue
            detail = f": {rd.status}" if rd.status else ""
            why = f"watchdog {name} {rd.quality.value}{detail}"
            for i, drivers in enumerate(self.loops):
                if driver in drivers and not out[i]:
                    out[i] = why
        return out

    def merge(self, failing: Sequence[str], readings: Mapping[str, Reading]) -> list[str]:
        """``failing`` (the loops' refused-write reasons) with the watchdog's added where empty."""
        return [f or w for f, w in zip(failing, self.reasons(readings))]
