"""Helpers of the CAN tests: drivers on a fresh python-can virtual channel, a raw peer
on the same channel (the "device"), a settable clock, and bounded waits."""

from __future__ import annotations

import asyncio
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import cantools

from drivers.base import TagBinding
from drivers.can import CanDriver, CanOptions

ROOT = Path(__file__).resolve().parents[1]
TYPES_DBC = ROOT / "tests" / "data" / "can_types.dbc"
WB_DBC = ROOT / "config" / "woodberry.dbc"


class ManualClock:
    """The runtime clock, set by the test (the driver stamps receipts with it)."""

    waits_instantly = True  # sleep_until only moves the time the test set

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    async def sleep_until(self, deadline: float) -> None:
        self.t = max(self.t, deadline)


def channel() -> str:
    return f"test-{uuid.uuid4().hex[:8]}"


def tag(name: str, message: str, signal: str, **kw: Any) -> TagBinding:
    return TagBinding(name, {"message": message, "signal": signal}, **kw)


def make_driver(tags: list[TagBinding], clock: Any = None, sample_period: float = 0.1, **options: Any) -> CanDriver:
    options.setdefault("database", str(TYPES_DBC))
    opts = CanOptions.model_validate(options)
    driver = CanDriver("bus", opts, tags, clock or ManualClock(), sample_period)
    driver.configure()
    return driver


async def wait_for(cond: Callable[[], bool], timeout: float = 5.0, what: str = "condition") -> None:
    """Poll ``cond`` on the event loop until true; fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.002)


class Peer:
    """A raw python-can node on the channel, with cantools for the payloads: what a
    device on the bus would be. Received frames are collected by a Notifier thread."""

    def __init__(self, chan: str, dbc: Path = TYPES_DBC) -> None:
        self.db = cantools.database.load_file(str(dbc))
        self.bus = can.Bus(interface="virtual", channel=chan)
        self.frames: list[can.Message] = []
        self.arrivals: list[float] = []
        self.notifier = can.Notifier(self.bus, [self._on], timeout=0.1)

    def _on(self, msg: can.Message) -> None:
        self.arrivals.append(time.perf_counter())
        self.frames.append(msg)

    def send(self, message: str, values: dict[str, float], **kw: Any) -> bytes:
        m = self.db.get_message_by_name(message)
        data = m.encode(values, **kw)
        self.send_raw(m.frame_id, data, extended=m.is_extended_frame)
        return bytes(data)

    def send_raw(self, frame_id: int, data: bytes, extended: bool = False) -> None:
        self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=extended))

    def of(self, message: str) -> list[can.Message]:
        fid = self.db.get_message_by_name(message).frame_id
        return [f for f in self.frames if f.arbitration_id == fid]

    def decoded(self, message: str) -> list[dict[str, float]]:
        m = self.db.get_message_by_name(message)
        return [m.decode(f.data, decode_choices=False) for f in self.of(message)]  # type: ignore[misc]

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()
