"""Fixed-period execution at absolute deadlines (read -> update -> write, ros2_control style).

Deadline k is ``t0 + k * period`` on the injected clock, never "now + period", so
the loop does not drift however long each sample takes. A sample that finishes after
its successor's deadline is an overrun: it is counted, and the missed deadlines are
skipped (the next sample runs at the next future deadline) rather than run in a burst,
which would hammer the field bus and act on stale data.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from edge.clock import Clock


@dataclass
class SchedulerStats:
    """Counts and lateness of a run, constant in size however long the run goes.

    Lateness (start of a sample minus its deadline, seconds) keeps its maximum and count
    over the whole run and the last ``window`` values for the median: a run of months at
    100 ms holds the same few hundred kilobytes as a run of minutes.
    """

    samples: int = 0
    overruns: int = 0
    skipped: int = 0
    window: int = 10_000
    lateness_count: int = 0
    _max_lateness: float = field(default=0.0, init=False, repr=False)
    _recent: deque[float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError("window must be >= 1")
        self._recent = deque(maxlen=self.window)

    def record_lateness(self, lateness: float) -> None:
        if self.lateness_count == 0 or lateness > self._max_lateness:
            self._max_lateness = lateness
        self.lateness_count += 1
        self._recent.append(lateness)

    @property
    def max_lateness(self) -> float:
        """The largest lateness of the whole run (0 before the first sample)."""
        return self._max_lateness

    @property
    def median_lateness(self) -> float:
        """The median over the last ``window`` samples (the upper median for an even count)."""
        if not self._recent:
            return 0.0
        ordered = sorted(self._recent)
        return ordered[len(ordered) // 2]


StepFn = Callable[[int, float], Awaitable[None]]


class Scheduler:
    """Calls ``step(k, deadline)`` at deadlines ``0 .. periods - 1`` until the last or ``stop``.

    ``periods`` is the run's length on its clock (a duration divided by the period), not a
    count of samples run: a run stopped for a while (SIGSTOP, a hung driver) skips the
    deadlines it missed and still ends at ``t0 + periods * period``, so "run for 6 s" ends
    after 6 s. ``stats.samples`` counts the samples that ran, ``stats.skipped`` the rest.
    Waking a period or more after a deadline, it runs the latest one due instead (once, so
    no catch-up burst, and stamped with the time its values are read); ``stop`` ends the
    wait for a deadline at once.
    """

    def __init__(
        self,
        clock: Clock,
        period: float,
        step: StepFn,
        *,
        periods: int | None = None,
        stop: asyncio.Event | None = None,
        lateness_window: int = 10_000,
    ) -> None:
        if not period > 0:
            raise ValueError("period must be > 0")
        self.clock = clock
        self.period = float(period)
        self.step = step
        self.periods = periods
        self.stop = stop or asyncio.Event()
        self.stats = SchedulerStats(window=lateness_window)

    async def run(self) -> SchedulerStats:
        stopped = asyncio.ensure_future(self.stop.wait())
        try:
            return await self._run(stopped)
        finally:
            stopped.cancel()

    async def _wait(self, deadline: float, stopped: asyncio.Future[Any]) -> None:
        """Until ``deadline`` or ``stop``, whichever comes first: a SIGTERM between samples
        ends the run at once (its safe outputs written then), not up to a period later. A
        deadline already due, or a clock whose waits take no real time (``waits_instantly``:
        the simulated clock as fast as possible), does not wait: nothing to interrupt (and
        no task per sample: 12 us of its ~300)."""
        if self.clock.waits_instantly or self.clock.now() >= deadline:
            await self.clock.sleep_until(deadline)
            return
        sleep = asyncio.ensure_future(self.clock.sleep_until(deadline))
        try:
            await asyncio.wait((sleep, stopped), return_when=asyncio.FIRST_COMPLETED)
        finally:
            if not sleep.done():
                sleep.cancel()
        if sleep.done() and not sleep.cancelled():
            sleep.result()  # an error of the clock's wait is the run's

    async def _run(self, stopped: asyncio.Future[Any]) -> SchedulerStats:
        t0 = self.clock.now()
        k = 0
        while not self.stop.is_set() and (self.periods is None or k < self.periods):
            deadline = t0 + k * self.period
            await self._wait(deadline, stopped)
            if self.stop.is_set():
                break
            start = self.clock.now()
            if start - deadline >= self.period:  # woken periods late (the process was stopped)
                due = int(math.floor((start - t0) / self.period))  # run the latest deadline due, once
                if self.periods is not None and due >= self.periods:
                    self.stats.skipped += self.periods - k
                    break
                self.stats.skipped += due - k
                k, deadline = due, t0 + due * self.period
            self.stats.record_lateness(start - deadline)
            await self.step(k, deadline)
            self.stats.samples += 1
            finished = self.clock.now()
            next_k = k + 1
            if finished > t0 + next_k * self.period:
                self.stats.overruns += 1
                catch_up = int(math.floor((finished - t0) / self.period)) + 1
                if self.periods is not None:  # deadlines past the end are not skipped: the run is over
                    catch_up = min(catch_up, self.periods)
                self.stats.skipped += catch_up - next_k
                next_k = catch_up
            k = next_k
        return self.stats
