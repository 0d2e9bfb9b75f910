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
    """What the scheduler and drivers need: the time now and a way to wait for a deadline.

    ``waits_instantly`` says that ``sleep_until`` returns without waiting any real time
    (simulated time jumping to the deadline): there is nothing to interrupt, so the
    scheduler need not race the wait against its stop event (a task per sample, 12 us of
    a fast simulated sample's ~300). The scheduler asks the clock this, never its class.
    """

    @property
    def waits_instantly(self) -> bool: ...

    def now(self) -> float: ...

    async def sleep_until(self, deadline: float) -> None: ...


class WallClock:
    """Monotonic wall time in seconds; ``sleep_until`` waits for an absolute deadline."""

    @property
    def waits_instantly(self) -> bool:
        return False

    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, deadline: float) -> None:
        delay = deadline - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)


class SimClock:
    """Simulated seconds from ``start``.

    speed 0 (or None): as fast as possible; time stands still between jumps, so the
    work of a sample takes no simulated time. With a ``speed``, simulated time runs
    continuously at ``speed`` x the monotonic wall clock from the first wait on: a
    sample's I/O takes simulated time, deadlines are absolute on that scale (a slow
    sample is late, an overrun, never a drift), and a run at speed 600 keeps pace with a
    plant server running at 600 x real time.
    """

    def __init__(self, start: float = 0.0, speed: float | None = None) -> None:
        if speed is not None and speed < 0:
            raise ValueError("speed must be >= 0")
        self._now = float(start)
        self.speed = speed or None
        self._wall0: float | None = None  # wall time at which simulated time was _now (speed mode)

    @property
    def waits_instantly(self) -> bool:
        """As fast as possible (no ``speed``): a wait is a jump, no real time passes."""
        return not self.speed

    def now(self) -> float:
        if self.speed and self._wall0 is not None:
            return self._now + (time.monotonic() - self._wall0) * self.speed
        return self._now

    async def sleep_until(self, deadline: float) -> None:
        if self.speed:
            if self._wall0 is None:
                self._wall0 = time.monotonic()
            delay = (deadline - self.now()) / self.speed
            if delay > 0:
                await asyncio.sleep(delay)
            return
        if deadline <= self._now:
            await asyncio.sleep(0)  # let other tasks (servers, drivers) run
            return
        await asyncio.sleep(0)
        self._now = deadline
