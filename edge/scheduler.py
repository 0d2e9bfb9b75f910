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
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

from edge.clock import Clock


@dataclass
class SchedulerStats:
    samples: int = 0
    overruns: int = 0
    skipped: int = 0
    lateness: list[float] = field(default_factory=list)  # start of sample minus its deadline, s

    @property
    def max_lateness(self) -> float:
        return max(self.lateness, default=0.0)

    @property
    def median_lateness(self) -> float:
        if not self.lateness:
            return 0.0
        ordered = sorted(self.lateness)
        return ordered[len(ordered) // 2]


StepFn = Callable[[int, float], Awaitable[None]]


class Scheduler:
    """Calls ``step(k, deadline)`` once per period until ``max_samples`` or ``stop`` is set."""

    def __init__(
        self,
        clock: Clock,
        period: float,
        step: StepFn,
        *,
        max_samples: int | None = None,
        stop: asyncio.Event | None = None,
        keep_lateness: int = 100_000,
    ) -> None:
        if not period > 0:
            raise ValueError("period must be > 0")
        self.clock = clock
        self.period = float(period)
        self.step = step
        self.max_samples = max_samples
        self.stop = stop or asyncio.Event()
        self.stats = SchedulerStats()
        self._keep = keep_lateness

    async def run(self) -> SchedulerStats:
        t0 = self.clock.now()
        k = 0
        while not self.stop.is_set() and (self.max_samples is None or self.stats.samples < self.max_samples):
            deadline = t0 + k * self.period
            await self.clock.sleep_until(deadline)
            if self.stop.is_set():
                break
            start = self.clock.now()
            if len(self.stats.lateness) < self._keep:
                self.stats.lateness.append(start - deadline)
            await self.step(k, deadline)
            self.stats.samples += 1
            finished = self.clock.now()
            next_k = k + 1
            if finished > t0 + next_k * self.period:
                self.stats.overruns += 1
                catch_up = int(math.floor((finished - t0) / self.period)) + 1
                self.stats.skipped += catch_up - next_k
                next_k = catch_up
            k = next_k
        return self.stats
