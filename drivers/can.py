"""CAN driver: python-can for the bus (any of its interfaces), cantools for the frames.

Tags address database signals (``{message: WB_Measurements, signal: Y1}``); see
``drivers.can_db`` for the configuration and docs/CAN.md for the user's view.

Receive: a python-can ``Notifier`` thread reads the bus and hands each frame to the
event loop (``call_soon_threadsafe``), where it is decoded into the last-value cache
with the runtime clock's time of receipt. A value older than its ``max_age`` (default
``stale_cycles`` x the message's ``GenMsgCycleTime``) is STALE, older than
``bad_cycles`` / ``stale_cycles`` x ``max_age`` BAD ('rx timeout ...'). A frame that
does not decode, a value outside its signal's range and a CRC mismatch make the
message's values BAD with the reason; an alive counter that repeats or jumps makes
them UNCERTAIN. With ``sync`` (a node that answers each command with a sample), a read
whose sync signal did not change within ``sync.timeout`` makes every received value
UNCERTAIN ('no new sample'): the node did not answer the last command (it refused it, is
silent or slow), so the cache holds the previous sample's values, however fresh its
repeated frames are.
With ``sync.echo`` (a signal in which the node echoes the alive counter of the command
it answers) a read waits for the sample that answers the command sent last: a changed
sync signal is not enough, since a node answering late changes it to an older sample.
One that echoes another command is UNCERTAIN ('late sample', counted ``late_samples``).

Second writer: CAN frames carry no sender, so the driver also receives its own transmit
ids; such a frame it did not send (not its own echo in a recording) is another node on
the bus sending this controller's command message. It is counted (``foreign_frames``),
logged once per episode,
the output tags read back the value that frame carried (``readback: true`` raises the
readback alarm), and the next write of that message is sent as usual but reported refused
('contested'), so ``max_failed_writes`` in a row fail the loop safe.

Transmit: the output signals of one message go out together in one frame; signals no
tag owns keep their database start values. ``tx: on_write`` sends a frame per write;
``tx: periodic`` runs a python-can periodic task at the message's cycle time, started
by the first write and re-encoded (alive counter, CRC, latest values) before every
frame. A send error is a refused write for the message's tags; a lost bus is reopened
in the background with backoff.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import random
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

from pydantic import BaseModel

from drivers.base import (
    ACCEPTED,
    Capabilities,
    PushedDriver,
    Quality,
    Reading,
    Resolution,
    TagBinding,
    WriteResult,
    bad,
    refused,
)
from drivers.can_db import CanAddress, CanOptions, MessageCodec, Plan, Recorder, resolve
from drivers.can_e2e import AliveCheck, AliveVerdict
from edge.clock import Clock
from edge.errors import ConfigError, DriverError

__all__ = ["CanAddress", "CanDriver", "CanOptions"]

#: consecutive send errors after which the bus is reopened
SEND_FAILURES_TO_REOPEN = 3
#: activate waits for a first frame of every cyclic receive message for this many of the longest cycle
FIRST_FRAMES_CYCLES = 2.0
FIRST_FRAMES_MAX = 2.0  # s, at most

log = logging.getLogger("edge.drivers.can")


class _Listener:
    """python-can listener that moves frames and errors to the event loop thread."""

    def __init__(self, loop: asyncio.AbstractEventLoop, driver: CanDriver, generation: int) -> None:
        self._loop = loop
        self._driver = driver
        self._generation = generation
        self._failed = False

    def __call__(self, msg: Any) -> None:  # Notifier calls listeners like functions
        self.on_message_received(msg)

    def on_message_received(self, msg: Any) -> None:
        try:
            self._loop.call_soon_threadsafe(self._driver._on_frame, msg, self._generation)
        except RuntimeError:  # loop closed during shutdown
            pass

    def on_error(self, exc: Exception) -> None:
        """Called in the Notifier thread, which keeps calling ``recv`` until the driver stops
        it: report the first error, then throttle the thread until it is stopped."""
        if self._failed:
            time.sleep(0.05)
            return
        self._failed = True
        try:
            self._loop.call_soon_threadsafe(self._driver._on_bus_error, exc, self._generation)
        except RuntimeError:
            pass

    def stop(self) -> None:
        pass


class _Tx:
    """One transmitted message: its current signal values and its periodic task."""

    def __init__(self, codec: MessageCodec) -> None:
        self.codec = codec
        self.values: dict[str, float] = dict(codec.start_values)
        self.task: Any = None
        self.lock = threading.Lock()
        #: payloads of the frames sent last: a recording's echo is told from another node's frame by them
        self.recent: collections.deque[bytes] = collections.deque(maxlen=64)
        self.last_count: int | None = None  # the alive counter of the frame encoded last

    def frame(self, can: Any, advance: bool = True) -> Any:
        with self.lock:
            self.last_count = self.codec.next_count
            data = self.codec.encode(self.values, advance)
        self.recent.append(data)
        return can.Message(
            arbitration_id=self.codec.frame_id, data=data, is_extended_id=self.codec.is_extended, is_fd=self.codec.is_fd
        )

    def refresh(self, msg: Any) -> None:
        """Periodic task's modifier: the latest values, next counter, new CRC, each frame."""
        with self.lock:
            self.last_count = self.codec.next_count
            data = self.codec.encode(self.values)
        msg.data[:] = data
        self.recent.append(data)

    def is_echo(self, data: bytes) -> bool:
        """A payload this driver sent (consumed: each echo matches one frame)."""
        try:
            self.recent.remove(data)
        except ValueError:
            return False
        return True


class CanDriver(PushedDriver):
    """A CAN bus with a signal database (see the module docstring)."""

    options_model: ClassVar[type[BaseModel]] = CanOptions
    address_model: ClassVar[type[BaseModel] | None] = CanAddress
    capabilities: ClassVar[Capabilities] = Capabilities(pushes=True)

    def __init__(
        self, name: str, options: BaseModel, tags: Sequence[TagBinding], clock: Clock, sample_period: float
    ) -> None:
        super().__init__(name, options, tags, clock, sample_period)
        assert isinstance(options, CanOptions)
        self.opts: CanOptions = options
        self._plan: Plan | None = None
        self._bus: Any = None
        self._notifier: Any = None
        self._writer: Recorder | None = None
        self._generation = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._supervisor: asyncio.Task[None] | None = None
        self._bus_ok = asyncio.Event()
        self._attempt_done = asyncio.Event()  # set after each reopen attempt of the supervisor
        self._next_open_at: float | None = None  # loop time of the supervisor's next attempt
        self._closing = False
        self._tx: dict[str, _Tx] = {}
        self._tx_tag: dict[str, str] = {}
        self._tx_ids: set[int] = set()
        self._echoed = 0  # own frames seen again (recording only)
        self._send_failures = 0
        self._tasks: set[asyncio.Task[None]] = set()
        self._alive: dict[int, AliveCheck] = {}
        self._stale_after: dict[str, float | None] = {}
        self._bad_after: dict[str, float | None] = {}
        self._sync_value: float | None = None
        self._sync_consumed: float | None = None
        self._sync_echo: float | None = None  # the echo signal of the latest sync frame
        # the alive counter of our last command (None: not sent since the bus opened)
        self._expect_echo: int | None = None
        self._sync_good: float | None = None  # the sync value of the last sample that answered our command
        self._commands_since = 0  # commands sent since that sample
        self._sync_event = asyncio.Event()
        self._sent: dict[str, float] = {}
        self._sent_at: dict[str, float] = {}  # message -> monotonic time of our last frame
        self._foreign: dict[str, int] = {}  # message -> frames another node sent since our last write
        self._foreign_values: dict[str, tuple[float, float]] = {}  # output tag -> (value, monotonic time)
        self._contested: set[str] = set()  # messages whose second-writer episode was logged and goes on
        self._seen: set[int] = set()  # receive frame ids seen since the bus opened
        self._awaited: set[int] = set()
        self._all_seen = asyncio.Event()
        self._health.counters = {
            "frames_rx": 0,
            "frames_tx": 0,
            "decode_errors": 0,
            "crc_errors": 0,
            "alive_errors": 0,
            "sync_timeouts": 0,
            "late_samples": 0,
            "foreign_frames": 0,
            "send_errors": 0,
            "bus_errors": 0,
            "connects": 0,
            "refused_writes": 0,
        }

    # ------------------------------------------------------------ config time

    @classmethod
    def check_bindings(cls, options: BaseModel, tags: Sequence[TagBinding]) -> None:
        assert isinstance(options, CanOptions)
        _check_interface(options)
        resolve(options, tags)

    @classmethod
    def default_limits(cls, options: BaseModel, tags: Sequence[TagBinding]) -> dict[str, tuple[float, float]]:
        """Each signal's minimum and maximum from the database, where both are declared."""
        assert isinstance(options, CanOptions)
        plan = resolve(options, tags)
        out: dict[str, tuple[float, float]] = {}
        for name, addr in plan.address.items():
            signal = plan.database.get_message_by_name(addr.message).get_signal_by_name(addr.signal)
            lo, hi = signal.minimum, signal.maximum
            if lo is not None and hi is not None and float(lo) < float(hi):
                out[name] = (float(lo), float(hi))
        return out

    @classmethod
    def resolution(cls, options: BaseModel, tags: Sequence[TagBinding]) -> dict[str, Resolution]:
        """A scaled integer signal holds whole steps of its factor; a float signal 24 (32-bit)
        or 53 (64-bit) significant bits."""
        assert isinstance(options, CanOptions)
        plan = resolve(options, tags)
        out: dict[str, Resolution] = {}
        for name, addr in plan.address.items():
            signal = plan.database.get_message_by_name(addr.message).get_signal_by_name(addr.signal)
            if signal.is_float:
                out[name] = Resolution(relative=2.0 ** -(24 if signal.length == 32 else 53))
            else:
                out[name] = Resolution(step=abs(float(signal.scale)))
        return out

    @classmethod
    def cycle_budget(cls, options: BaseModel) -> float | None:
        assert isinstance(options, CanOptions)
        return options.send_timeout + (options.sync.timeout if options.sync else 0.0)

    def configure(self) -> None:
        try:
            _check_interface(self.opts)
            plan = resolve(self.opts, list(self.tags.values()))
        except ValueError as exc:
            raise ConfigError(f"driver {self.name!r}: {exc}") from exc
        self._plan = plan
        self._tx = {name: _Tx(codec) for name, codec in plan.tx.items()}
        self._tx_tag = {tag: msg for msg, sigs in plan.tx_tags.items() for tag in sigs.values()}
        self._tx_ids = {codec.frame_id for codec in plan.tx.values()}
        self._alive = {fid: AliveCheck(c.modulus) for fid, c in plan.rx.items() if c.counter is not None}
        ratio = self.opts.bad_cycles / self.opts.stale_cycles
        for name, tag in self.tags.items():
            addr = plan.address[name]
            codec = plan.rx.get(plan.database.get_message_by_name(addr.message).frame_id)
            stale = tag.max_age
            if stale is None and codec is not None and codec.cycle_time:
                stale = self.opts.stale_cycles * codec.cycle_time
            self._stale_after[name] = stale
            self._bad_after[name] = None if stale is None else stale * ratio

    @property
    def plan(self) -> Plan:
        if self._plan is None:
            self.configure()
        assert self._plan is not None
        return self._plan

    # ------------------------------------------------------------ bus lifecycle

    async def activate(self) -> None:
        _ = self.plan  # configured (the interface name and the database checked)
        self._loop = asyncio.get_running_loop()
        self._closing = False
        self._health.state = "connecting"
        if await self._open():
            await self._first_frames()
        self._supervisor = asyncio.create_task(self._supervise(), name=f"can-{self.name}-supervisor")

    async def _first_frames(self) -> None:
        """Wait (at most ``FIRST_FRAMES_CYCLES`` of the longest cycle time, and
        ``FIRST_FRAMES_MAX``) for one frame of every receive message that has a cycle time:
        the first sample then reads values, not 'no data yet' (a fail-safe and an alarm at
        every start, for a node that sent its frames before this controller joined)."""
        cyclic = {fid: c.cycle_time for fid, c in self.plan.rx.items() if c.cycle_time}
        if not cyclic:
            return
        bound = min(FIRST_FRAMES_MAX, FIRST_FRAMES_CYCLES * max(cyclic.values()))
        self._awaited = set(cyclic) - self._seen
        if not self._awaited:
            return
        self._all_seen.clear()
        try:
            await asyncio.wait_for(self._all_seen.wait(), timeout=bound)
        except TimeoutError:
            missing = ", ".join(self.plan.rx[fid].name for fid in sorted(self._awaited))
            log.info("can %s: no frame of %s within %s of joining the bus", self.name, missing, _ms(bound))

    async def _open(self) -> bool:
        """Open the bus, its filters, notifier and recorder. False (state disconnected) on failure."""
        import can

        assert self._loop is not None
        kwargs = self.opts.bus_kwargs()
        if self.opts.record:
            kwargs["receive_own_messages"] = True  # the recording shows both directions
        try:
            bus = await asyncio.to_thread(can.Bus, **kwargs)
        except Exception as exc:
            self._lost(f"cannot open {self.opts.interface} bus: {exc}")
            return False
        if not self.opts.record:  # only the receive messages pass (a recording keeps everything)
            # ... and the transmit ones: another node sending them is a second writer
            mask_std, mask_ext = 0x7FF, 0x1FFFFFFF
            bus.set_filters(
                [
                    {
                        "can_id": c.frame_id,
                        "can_mask": mask_ext if c.is_extended else mask_std,
                        "extended": c.is_extended,
                    }
                    for c in [*self.plan.rx.values(), *self.plan.tx.values()]
                ]
                or [{"can_id": 0, "can_mask": 0x1FFFFFFF, "extended": True}]
            )
        self._generation += 1
        listeners: list[Any] = [_Listener(self._loop, self, self._generation)]
        if self.opts.record and self._writer is None:
            try:
                self._writer = Recorder(self.opts.record)
            except Exception as exc:
                await asyncio.to_thread(bus.shutdown)
                raise DriverError(f"driver {self.name!r}: cannot record to {self.opts.record!r}: {exc}") from exc
        if self._writer is not None:
            listeners.append(self._writer)
        self._bus = bus
        self._notifier = can.Notifier(bus, listeners, timeout=0.2)  # thread based; the listener hops to the loop
        self._seen.clear()
        for alive in self._alive.values():
            alive.reset()
        # after a (re)connect the first sync frame counts, whatever command it answers (logged when read)
        self._sync_value = self._sync_consumed = self._sync_echo = self._sync_good = None
        self._expect_echo = None
        self._commands_since = 0
        for tx in self._tx.values():
            if tx.task is not None:  # restart periodic transmission after a reconnect
                tx.task = None
                self._start_periodic(tx)
        self._health.state = "connected"
        self._health.counters["connects"] += 1
        self._bus_ok.set()
        return True

    def _lost(self, reason: str) -> None:
        self._health.state = "disconnected"
        self._health.last_error = reason
        self._bus_ok.clear()
        self.invalidate(None, reason)

    async def _drop_bus(self) -> None:
        notifier, bus = self._notifier, self._bus
        tasks = [tx.task for tx in self._tx.values() if tx.task is not None]  # this bus's, not a reopened one's
        self._notifier = self._bus = None
        self._generation += 1  # frames still queued from the old bus are ignored
        for task in tasks:
            await _stop_task(task)
        if notifier is not None:
            await asyncio.to_thread(notifier.stop, 1.0)
        if bus is not None:
            try:
                await asyncio.wait_for(asyncio.to_thread(_shutdown, bus), timeout=3.0)
            except TimeoutError:
                self._health.last_error = "bus shutdown did not finish in 3 s"

    async def _supervise(self) -> None:
        """Reopen a lost bus with doubling backoff and jitter, while active."""
        delay = self.opts.reconnect_min
        while not self._closing:
            if self._bus is not None:
                delay = self.opts.reconnect_min
                await asyncio.sleep(0.05)
                continue
            wait = delay * random.uniform(0.8, 1.2)
            self._next_open_at = asyncio.get_running_loop().time() + wait
            await asyncio.sleep(wait)
            if self._closing:
                break
            opened = await self._open()
            self._next_open_at = None
            self._attempt_done.set()
            if not opened:
                delay = min(delay * 2, self.opts.reconnect_max)

    def _background(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)  # keep a reference until it is done
        task.add_done_callback(self._tasks.discard)

    def _on_bus_error(self, exc: Exception, generation: int) -> None:
        if generation != self._generation or self._closing:
            return
        self._health.counters["bus_errors"] += 1
        self._lost(f"bus lost: {exc or type(exc).__name__}")
        self._background(self._drop_bus())

    # ------------------------------------------------------------ receive

    def _on_frame(self, msg: Any, generation: int) -> None:
        if generation != self._generation or msg.is_error_frame or msg.is_remote_frame:
            return
        plan = self.plan
        if msg.arbitration_id in self._tx_ids:
            if self._is_echo(msg):  # our own frame, echoed for the recording
                self._echoed += 1
            else:  # another node sends our message
                self._on_foreign(msg)
            return
        codec = plan.rx.get(msg.arbitration_id)
        if codec is None or msg.is_extended_id != codec.is_extended or not msg.is_rx:
            return  # not a receive message of ours
        self._health.counters["frames_rx"] += 1
        self._seen.add(msg.arbitration_id)
        if self._awaited:
            self._awaited.discard(msg.arbitration_id)
            if not self._awaited:
                self._all_seen.set()
        tags = plan.rx_tags[msg.arbitration_id]
        try:
            values = codec.decode(msg.data)
        except ValueError as exc:
            key = "crc_errors" if "CRC" in str(exc) else "decode_errors"
            self._health.counters[key] += 1
            status = f"{codec.name}: {exc}"
            now = self.clock.now()
            for names in tags.values():
                for name in names:
                    last = self._cache.get(name)
                    self._cache[name] = bad(now, math.nan if last is None else last.value, status)
            return
        quality, status = Quality.GOOD, ""
        alive = self._alive.get(msg.arbitration_id)
        if alive is not None and codec.counter is not None:
            verdict, detail = alive.check(int(values[codec.counter]))
            if verdict in (AliveVerdict.REPEAT, AliveVerdict.JUMP):
                self._health.counters["alive_errors"] += 1
                quality, status = Quality.UNCERTAIN, f"{codec.name}: {detail}"
        for signal, names in tags.items():
            if signal in values:  # a multiplexed frame carries only its mux group
                for name in names:
                    self.publish(name, values[signal], quality, status)
        if plan.sync is not None and plan.sync[0] == msg.arbitration_id and plan.sync[1] in values:
            self._sync_value = values[plan.sync[1]]
            if plan.sync_echo is not None:
                self._sync_echo = values.get(plan.sync_echo[0])
            if self._sync_ready():
                self._sync_event.set()

    def _is_echo(self, msg: Any) -> bool:
        """Only a recording receives its own frames: python-can marks them ``is_rx`` False,
        but python-can-remote does not carry the flag, so a frame is also ours if its
        payload is one we sent (the alive counter and CRC make each one distinct)."""
        if not self.opts.record:
            return False
        if not msg.is_rx:
            return True
        tx = next((t for t in self._tx.values() if t.codec.frame_id == msg.arbitration_id), None)
        return tx is not None and tx.is_echo(bytes(msg.data))

    def _on_foreign(self, msg: Any) -> None:
        """A frame with one of our transmit ids that this driver did not send."""
        tx = next((t for t in self._tx.values() if t.codec.frame_id == msg.arbitration_id), None)
        if tx is None or msg.is_extended_id != tx.codec.is_extended:
            return
        self._health.counters["foreign_frames"] += 1
        name = tx.codec.name
        first = name not in self._contested
        self._contested.add(name)
        self._foreign[name] = self._foreign.get(name, 0) + 1
        try:
            values = tx.codec.decode(msg.data)
        except ValueError as exc:
            values, detail = {}, f"undecodable: {exc}"
        else:
            detail = ", ".join(f"{s}={values[s]:g}" for s in self.plan.tx_tags.get(name, {}))
        now = time.monotonic()
        for signal, tag in self.plan.tx_tags.get(name, {}).items():
            if signal in values:
                self._foreign_values[tag] = (values[signal], now)
        if first:  # logged once per episode (it ends with a write that saw no foreign frame)
            log.warning(
                "can %s: %s (0x%X) sent by another node (%s): a second writer on the bus",
                self.name,
                name,
                msg.arbitration_id,
                detail,
            )

    async def read(self, tags: Sequence[str]) -> dict[str, Reading]:
        missed = ""
        if self._plan is not None and self._plan.sync is not None and self.opts.sync is not None:
            had_sample = self._sync_value is not None
            missed = await self._wait_sync(self.opts.sync.timeout)
            if missed and not (had_sample and self._bus is not None):
                missed = ""  # nothing received yet, or the bus is down: those readings say so themselves
            elif missed.startswith("late"):
                self._health.counters["late_samples"] += 1
            elif missed:
                self._health.counters["sync_timeouts"] += 1
        now = self.clock.now()
        out: dict[str, Reading] = {}
        for name in tags:
            reading = self._cache.get(name)
            if name in self._tx_tag:
                out[name] = self._as_sent(name, now)
                continue
            if reading is None:
                out[name] = bad(now, status="no data yet")
                continue
            if reading.quality in (Quality.GOOD, Quality.UNCERTAIN):
                age = now - reading.timestamp
                bad_after, stale_after = self._bad_after.get(name), self._stale_after.get(name)
                if bad_after is not None and age > bad_after:
                    reading = bad(reading.timestamp, reading.value, f"rx timeout {_ms(age)}")
                elif stale_after is not None and age > stale_after:
                    reading = Reading(reading.value, Quality.STALE, reading.timestamp, f"no update for {_ms(age)}")
                elif missed:  # the previous sample's values: not this one's
                    reading = Reading(reading.value, Quality.UNCERTAIN, reading.timestamp, missed)
            out[name] = reading
        return out

    def _sync_ready(self) -> bool:
        """The latest sync frame is a new sample and, with ``echo``, the answer to our last
        command (before the first command since the bus opened, any new sample: the anchor)."""
        if self._sync_value is None or self._sync_value == self._sync_consumed:
            return False
        return self._expect_echo is None or self._sync_echo == self._expect_echo

    async def _wait_sync(self, timeout: float) -> str:
        """Wait (at most ``timeout`` in all) for the sample that answers the last command: the
        sync signal changed since the previous read and, with ``echo``, it echoes our last
        command's alive counter. '' if it came, else why not ('no new sample: ...', 'late
        sample: ...'). A bus that is down is waited for only if the supervisor's next reopen
        attempt falls within the timeout (a node restarted in lockstep is then back in this
        very sample); otherwise its reads are BAD at once (waiting the whole timeout every
        sample made a 900-sample simulated run with the node down last 30 min)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        try:
            if self._bus is None:
                due = self._next_open_at
                if due is None or due > deadline:
                    return self._sync_verdict(timeout)
                self._attempt_done.clear()
                await asyncio.wait_for(self._attempt_done.wait(), timeout=timeout)
                if self._bus is None:
                    return self._sync_verdict(timeout)
            while not self._sync_ready() and loop.time() < deadline:  # bounded by the deadline
                self._sync_event.clear()
                await asyncio.wait_for(self._sync_event.wait(), timeout=max(0.0, deadline - loop.time()))
        except TimeoutError:
            pass
        return self._sync_verdict(timeout)

    def _sync_verdict(self, timeout: float) -> str:
        """Consume the latest sync frame; '' if it is the sample awaited, else the reason."""
        sync = self.opts.sync
        assert sync is not None
        where = f"{sync.message}.{sync.signal}"
        ready, value = self._sync_ready(), self._sync_value
        changed = value is not None and value != self._sync_consumed
        self._sync_consumed = value
        if ready:
            if self._sync_good is None and value is not None:
                log.info("can %s: lockstep anchored at %s %g", self.name, where, value)
            elif self._sync_good is not None and value is not None and value < self._sync_good:
                log.warning(
                    "can %s: %s went back %g -> %g (the node restarted?): re-anchored",
                    self.name,
                    where,
                    self._sync_good,
                    value,
                )
            self._sync_good, self._commands_since = value, 0
            return ""
        if not changed:
            return f"no new sample: {where} unchanged after {_ms(timeout)}"
        expected = "" if self._sync_good is None else f", expected {self._sync_good + self._commands_since:g}"
        assert self.plan.sync_echo is not None  # without echo a changed value is always ready
        echo, command = self.plan.sync_echo
        return (
            f"late sample: {where} {value:g}{expected} ({sync.message}.{echo} "
            f"{_fmt(self._sync_echo)}, not {command}'s last alive counter {self._expect_echo})"
        )

    def _as_sent(self, name: str, now: float) -> Reading:
        """An output read back: CAN has no read of a sent frame, so this is the value as sent."""
        foreign = self._foreign_values.get(name)
        message = self.plan.address[name].message
        if foreign is not None and foreign[1] > self._sent_at.get(message, -math.inf):
            return Reading(foreign[0], Quality.GOOD, now, "as sent by another node")
        if name not in self._sent:
            return bad(now, status="not sent yet")
        return Reading(self._sent[name], Quality.GOOD, now, "as sent")

    # ------------------------------------------------------------ transmit

    async def write(self, values: Mapping[str, float]) -> dict[str, WriteResult]:
        import can

        plan = self.plan
        results: dict[str, WriteResult] = {}
        touched: dict[str, list[str]] = {}
        for tag, value in values.items():
            if tag not in self.tags or not self.tags[tag].writable:
                raise KeyError(f"driver {self.name!r}: tag {tag!r} is not a writable tag of this driver")
            addr = plan.address[tag]
            tx = self._tx[addr.message]
            sig = tx.codec.signals[addr.signal]
            if not math.isfinite(value):
                results[tag] = refused("not finite")
                continue
            if (sig.minimum is not None and value < sig.minimum) or (sig.maximum is not None and value > sig.maximum):
                results[tag] = refused(f"{value:g} outside {addr.signal}'s range [{sig.minimum:g}, {sig.maximum:g}]")
                continue
            with tx.lock:
                tx.values[addr.signal] = float(value)
            touched.setdefault(addr.message, []).append(tag)
        for message, tags in touched.items():
            tx = self._tx[message]
            reason = self._send(can, tx)
            sent = reason is None
            contested = self._foreign.pop(message, 0)
            if not contested:
                self._contested.discard(message)
            if sent:
                self._sent_at[message] = time.monotonic()
                if plan.sync_echo is not None and plan.sync_echo[1] == message:
                    self._expect_echo = tx.last_count  # the next read waits for the sample answering it
                    self._commands_since += 1
                if contested:  # sent, but another node sends this message too
                    reason = (
                        f"contested: {message} also sent by another node "
                        f"({contested} frame{'s' if contested > 1 else ''} since the last write)"
                    )
            for tag in tags:
                results[tag] = ACCEPTED if reason is None else refused(reason)
                if sent:
                    self._sent[tag] = tx.values[plan.address[tag].signal]
        self._health.counters["refused_writes"] += sum(1 for r in results.values() if not r.accepted)
        return results

    def _send(self, can: Any, tx: _Tx) -> str | None:
        """Send (or hand to the periodic task) one message; the refusal reason or None."""
        if self._bus is None:
            return f"bus down: {self._health.last_error or 'not connected'}"
        if self.opts.tx == "periodic" and tx.codec.cycle_time:
            if tx.task is None:
                return self._start_periodic(tx)
            if getattr(tx.task, "stopped", False):  # the task died on a send error: a new one
                self._health.counters["send_errors"] += 1
                tx.task = None
                return self._start_periodic(tx)
            return None  # the task's modifier picks up the new values before its next frame
        return self._send_now(can, tx)

    def _start_periodic(self, tx: _Tx) -> str | None:
        """A python-can periodic task at the message's cycle time (re-encoded every frame)."""
        import can

        if self._bus is None or not tx.codec.cycle_time:
            return "bus down"
        try:
            frame = tx.frame(can, advance=False)  # the modifier encodes each frame before it goes out
            if _is_remote(self._bus):
                # python-can-remote's own periodic task runs on the server and cannot re-encode
                # each frame (no modifier callback); python-can's thread-based task can.
                tx.task = can.broadcastmanager.ThreadBasedCyclicSendTask(
                    self._bus, threading.Lock(), frame, tx.codec.cycle_time, modifier_callback=tx.refresh
                )
            else:
                tx.task = self._bus.send_periodic(frame, tx.codec.cycle_time, modifier_callback=tx.refresh)
        except Exception as exc:
            self._health.counters["send_errors"] += 1
            return f"cannot start periodic {tx.codec.name}: {exc}"
        return None

    async def deactivate(self, safe_outputs: Mapping[str, float]) -> dict[str, WriteResult]:
        """Send the safe outputs as one frame per message (also for periodic messages, whose
        task carries them until it stops), then stop every periodic task."""
        import can

        results: dict[str, WriteResult] = {}
        if safe_outputs:
            results = await self.write(safe_outputs)
            if self.opts.tx == "periodic":
                for message in {self.plan.address[t].message for t in safe_outputs}:
                    tx = self._tx[message]
                    if tx.task is not None and self._bus is not None:
                        await _stop_task(tx.task)
                        tx.task = None
                        reason = self._send_now(can, tx)
                        if reason is not None:
                            for t in safe_outputs:
                                if self.plan.address[t].message == message:
                                    results[t] = refused(reason)
        for tx in self._tx.values():
            if tx.task is not None:
                await _stop_task(tx.task)
                tx.task = None
        return results

    def _send_now(self, can: Any, tx: _Tx) -> str | None:
        """One frame now; the refusal reason or None. ``SEND_FAILURES_TO_REOPEN`` failures
        in a row (a bus-off that does not clear, a dead adapter or bridge) drop the bus,
        and the supervisor reopens it."""
        if self._bus is None:
            return f"bus down: {self._health.last_error or 'not connected'}"
        try:
            self._bus.send(tx.frame(can), timeout=self.opts.send_timeout)
        except Exception as exc:  # CanOperationError, bus off, a closed bridge socket
            self._health.counters["send_errors"] += 1
            self._health.last_error = f"send {tx.codec.name}: {exc}"
            self._send_failures += 1
            if self._send_failures >= SEND_FAILURES_TO_REOPEN and not self._closing:
                self._lost(f"bus lost: {self._send_failures} sends failed, last: {exc}")
                self._background(self._drop_bus())
            return f"send error: {exc}"
        self._send_failures = 0
        self._health.counters["frames_tx"] += 1
        return None

    async def close(self) -> None:
        if self._closing and self._bus is None and self._supervisor is None:
            return
        if self._writer is not None and self._bus is not None and self.opts.tx == "on_write":
            # let the echoes of the last frames reach the recording (bounded)
            deadline = time.monotonic() + 1.0
            while self._echoed < self._health.counters["frames_tx"] and time.monotonic() < deadline:
                await asyncio.sleep(0.005)
        self._closing = True
        if self._supervisor is not None:
            self._supervisor.cancel()
            try:
                await self._supervisor
            except (asyncio.CancelledError, Exception):
                pass
            self._supervisor = None
        await self._drop_bus()
        if self._writer is not None:
            writer, self._writer = self._writer, None
            await asyncio.to_thread(writer.close)
        self._health.state = "closed"


def _shutdown(bus: Any) -> None:
    """Shut a bus down; one whose link is already gone (a closed bridge socket) raises in
    its own shutdown, so the base class's bookkeeping is done anyway (no second try at
    garbage collection)."""
    import can

    try:
        bus.shutdown()
    except Exception:
        can.BusABC.shutdown(bus)


async def _stop_task(task: Any) -> None:
    """Stop a periodic task and wait (bounded) for its thread, so no frame of it follows."""
    try:
        task.stop()
    except Exception:
        return
    thread = getattr(task, "thread", None)
    if thread is not None and thread is not threading.current_thread():
        await asyncio.to_thread(thread.join, 2.0)


def _fmt(value: float | None) -> str:
    return "none" if value is None else f"{value:g}"


def _ms(seconds: float) -> str:
    return f"{seconds * 1000:.0f} ms" if seconds < 10 else f"{seconds:.3g} s"


def _is_remote(bus: Any) -> bool:
    """A python-can-remote bus (its public ``can_remote.RemoteBus``)."""
    try:
        from can_remote import RemoteBus
    except ImportError:  # not installed: no bus can be one
        return False
    return isinstance(bus, RemoteBus)


def _check_interface(options: CanOptions) -> None:
    if options.interface not in _interfaces():
        raise ValueError(
            f"interface: {options.interface!r} is not a python-can interface "
            f"(installed: {', '.join(sorted(_interfaces()))})"
        )


def _interfaces() -> set[str]:
    import can

    return set(can.VALID_INTERFACES)
