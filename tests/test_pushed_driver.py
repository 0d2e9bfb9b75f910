"""The pushed-input base class: a background receiver fills the cache; read() answers
from it without I/O, STALE past max_age, BAD before the first value and after a loss."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Mapping

from drivers.base import ACCEPTED, PushedDriver, Quality, TagBinding, WriteResult
from edge.clock import SimClock


class QueueDriver(PushedDriver):
    """A minimal pushed driver: its 'device' is an asyncio queue of (tag, value) pairs."""

    def __init__(self, clock: SimClock) -> None:
        super().__init__(
            "q", self.options_model(), [TagBinding("a", "a", max_age=10.0), TagBinding("b", "b")], clock, 1.0
        )
        self.feed: asyncio.Queue[tuple[str, float]] = asyncio.Queue()
        self._task: asyncio.Task[None] | None = None

    async def _receive(self) -> None:
        while True:  # ends when cancelled by close()
            tag, value = await self.feed.get()
            self.publish(tag, value, status="ok", source_time=1.7e9)

    async def activate(self) -> None:
        self._task = asyncio.create_task(self._receive())

    async def write(self, values: Mapping[str, float]) -> dict[str, WriteResult]:
        return {n: ACCEPTED for n in values}

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None


async def test_cache_answers_reads_with_receipt_time_and_staleness() -> None:
    clock = SimClock()
    drv = QueueDriver(clock)
    await drv.activate()
    first = await drv.read(["a", "b"])
    assert first["a"].quality is Quality.BAD and first["a"].status == "no data yet"
    await clock.sleep_until(5.0)
    await drv.feed.put(("a", 1.5))
    await asyncio.wait_for(_until(lambda: drv.cached("a") is not None), 5.0)
    got = (await drv.read(["a"]))["a"]
    assert got.usable and got.value == 1.5 and got.timestamp == 5.0 and got.source_time == 1.7e9
    await clock.sleep_until(15.5)  # 10.5 s after receipt: older than max_age 10 s
    stale = (await drv.read(["a"]))["a"]
    assert stale.quality is Quality.STALE and stale.value == 1.5 and "no update" in stale.status
    drv.invalidate(None, "connection lost")
    lost = await drv.read(["a", "b"])
    assert lost["a"].quality is Quality.BAD and lost["a"].value == 1.5 and lost["a"].status == "connection lost"
    assert math.isnan(lost["b"].value)
    await drv.close()
    await drv.close()


async def _until(cond) -> None:  # type: ignore[no-untyped-def]
    while not cond():  # bounded by the caller's wait_for
        await asyncio.sleep(0)
