"""Clocks, injected into the scheduler and drivers so nothing reads time on its own.

``WallClock`` is the monotonic clock of a deployment. ``SimClock`` is simulated time:
``sleep_until`` jumps straight to the deadline (as fast as possible) or, with a
``speed`` factor, sleeps the scaled real interval first, so a 900-minute simulated
run takes milliseconds in CI and a watchable minute at ``--speed 900``.
"""

from __future__ import annotations

import asyncio
import time
from typing import Protocol


class Clock(Protocol):
    """What the scheduler and drivers need: the time now and a way to wait for a deadline."""

    def now(self) -> float: ...

    async def sleep_until(self, deadline: float) -> None: ...


class WallClock:
    """Monotonic wall time in seconds; ``sleep_until`` waits for an absolute deadline."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, deadline: float) -> None:
        delay = deadline - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)


class SimClock:
    """Simulated seconds from 0. speed 0 (or None): as fast as possible; else real time x speed."""

    def __init__(self, start: float = 0.0, speed: float | None = None) -> None:
        if speed is not None and speed < 0:
            raise ValueError("speed must be >= 0")
        self._now = float(start)
        self.speed = speed or None

    def now(self) -> float:
        return self._now

    async def sleep_until(self, deadline: float) -> None:
        if deadline <= self._now:
            return
        if self.speed:
            await asyncio.sleep((deadline - self._now) / self.speed)
        else:
            await asyncio.sleep(0)  # let other tasks (servers, drivers) run
        self._now = deadline
