"""Modbus TCP driver on pymodbus's asyncio client.

What the control loop can rely on:

* ``read`` never raises for a device problem and never blocks longer than
  ``timeout`` (real seconds; the wire is real even in a simulated-time run): the
  whole cycle, including a reconnection attempt, shares one budget. A tag whose
  request timed out, got a Modbus exception response, or could not be sent is
  ``BAD`` with its last value kept for display; a decoded float that is NaN or
  infinite is ``BAD``.
* ``write`` refuses non-finite or unrepresentable values before anything is sent,
  and raises ``DriverError`` naming the tags that were not written.
* Reconnection: after a lost connection (or ``MAX_TIMEOUTS`` consecutive timeouts,
  which mean the peer is hung) the client is closed and a new connection is tried
  at the start of a later cycle, after an exponential backoff with jitter measured
  on the runtime clock (``reconnect_min`` doubling up to ``reconnect_max``, each
  delay shortened by a random fraction up to ``reconnect_jitter`` so a fleet of
  controllers does not reconnect in lockstep after a switch reboots). The control
  loop is never held up by the backoff: cycles in between return ``BAD`` at once.

pymodbus's own reconnect task and retries are switched off (``reconnect_delay=0``,
``retries=0``) so that these rules are the only ones in play.
"""

from __future__ import annotations

import asyncio
import logging
import math
import random
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from pydantic import Field, model_validator
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException

from drivers.base import Driver, Quality, Reading, StrictModel, TagBinding, bad
from drivers.modbus_map import (
    Block,
    EncodeError,
    ModbusAddress,
    check_layout,
    decode,
    encode,
    encode_bit,
    plan_reads,
    plan_writes,
    split_at_gaps,
)
from edge.clock import Clock
from edge.errors import DriverError
from edge.units import Duration

log = logging.getLogger("edge.drivers.modbus")

MAX_TIMEOUTS = 3  # consecutive request timeouts before the connection is dropped and rebuilt
ILLEGAL_ADDRESS = 2  # Modbus exception code


class ModbusOptions(StrictModel):
    """The ``options`` of a ``type: modbus`` driver block."""

    host: str = Field(min_length=1, description="device or gateway address")
    port: int = Field(default=502, ge=1, le=65535)
    device_id: int = Field(default=1, ge=0, le=255, description="unit id; a tag's address may override it")
    timeout: Duration = Field(default=1.0, description="budget of one read or write cycle, connect included")
    reconnect_min: Duration = 0.5
    reconnect_max: Duration = 30.0
    reconnect_jitter: float = Field(default=0.5, ge=0.0, le=1.0, description="each delay is cut by up to this fraction")
    max_gap: int = Field(default=8, ge=0, le=100, description="unused registers/bits a merged read may span")
    max_age: Duration | None = Field(default=None, description="an answer slower than this is STALE, not GOOD")
    seed: int | None = Field(default=None, description="seed of the jitter (tests); default: random")

    @model_validator(mode="after")
    def _times(self) -> ModbusOptions:
        if not self.timeout > 0:
            raise ValueError("timeout must be > 0")
        if not 0 < self.reconnect_min <= self.reconnect_max:
            raise ValueError("need 0 < reconnect_min <= reconnect_max")
        if self.max_age is not None and not self.max_age > 0:
            raise ValueError("max_age must be > 0")
        return self


@dataclass
class ModbusStatus:
    """Counters and state for diagnostics, benchmarks and tests."""

    connected: bool = False
    connects: int = 0
    failed_connects: int = 0
    requests: int = 0
    failed_requests: int = 0
    timeouts: int = 0
    exceptions: int = 0
    last_error: str | None = None
    next_attempt: float = field(default=-math.inf)


class _Lost(Exception):
    """Internal: the connection is gone; stop this cycle's remaining requests."""


async def _cancel(task: asyncio.Future) -> None:  # type: ignore[type-arg]
    """Cancel a request task and wait for it, so no orphan is left holding the client's lock."""
    task.cancel()
    try:
        await task
    except BaseException:
        pass


class ModbusDriver(Driver):
    """Polls all input tags and writes all output tags in as few requests as the map allows."""

    options_model = ModbusOptions
    address_model = ModbusAddress

    options: ModbusOptions

    @classmethod
    def check_bindings(cls, options: StrictModel, tags: Sequence[TagBinding]) -> None:
        assert isinstance(options, ModbusOptions)
        check_layout([(t.name, t.address, t.writable) for t in tags], options.device_id)

    def __init__(self, name: str, options: ModbusOptions, tags: Sequence[TagBinding], clock: Clock) -> None:
        super().__init__(name, options, tags, clock)
        self.status = ModbusStatus()
        self._client: AsyncModbusTcpClient | None = None
        self._rng = random.Random(options.seed)
        self._backoff_step = 0
        self._consecutive_timeouts = 0
        self._last: dict[str, float] = {n: math.nan for n in self.tags}
        self._plans: dict[frozenset[str], list[Block]] = {}
        self._failing_blocks: set[str] = set()
        self._lost: asyncio.Future[bool] | None = None  # resolved by pymodbus when the peer goes away

    # ------------------------------------------------------------ connection

    async def connect(self) -> None:
        """First connection attempt. A device that is not there yet is not fatal: reads are BAD
        and later cycles retry (the controller must start beside a DCS that is still booting)."""
        if not await self._ensure_connected(time.monotonic() + self.options.timeout):
            log.warning(
                "modbus %s: %s:%d not reachable yet (%s); will retry",
                self.name,
                self.options.host,
                self.options.port,
                self.status.last_error,
            )

    def _backoff_delay(self) -> float:
        base = min(self.options.reconnect_max, self.options.reconnect_min * 2.0 ** min(self._backoff_step, 60))
        return base * (1.0 - self.options.reconnect_jitter * self._rng.random())

    def _drop(self, reason: str) -> None:
        """Close the connection. The first new attempt is made at the next cycle (a restarted
        device is back at once); only failed attempts back off."""
        was = self.status.connected
        if self._client is not None:
            self._client.close()
        self._client = None
        self.status.connected = False
        self.status.last_error = reason
        self._consecutive_timeouts = 0
        self._backoff_step = 0
        self.status.next_attempt = -math.inf
        if was:
            log.warning(
                "modbus %s: connection to %s:%d lost: %s", self.name, self.options.host, self.options.port, reason
            )

    async def _ensure_connected(self, deadline: float) -> bool:
        if self._client is not None and self._client.connected and self._lost is not None and not self._lost.done():
            return True
        if self._client is not None:  # closed under us (peer went away): rebuild now
            self._drop("connection closed by peer")
        if self.clock.now() < self.status.next_attempt:
            return False
        budget = deadline - time.monotonic()
        if budget <= 0:
            return False
        lost: asyncio.Future[bool] = asyncio.get_running_loop().create_future()

        def on_connection(up: bool) -> None:
            if not up and not lost.done():
                lost.set_result(True)

        client = AsyncModbusTcpClient(
            self.options.host,
            port=self.options.port,
            timeout=max(min(budget, self.options.timeout), 1e-3),
            retries=0,
            reconnect_delay=0,
            name=f"edge-{self.name}",
            trace_connect=on_connection,
        )
        try:
            ok = await asyncio.wait_for(client.connect(), timeout=budget)
        except (TimeoutError, OSError, ModbusException) as exc:
            ok, err = False, f"connect failed: {exc or type(exc).__name__}"
        else:
            err = "connect failed (refused or unreachable)"
        if not ok or not client.connected:
            client.close()
            self.status.failed_connects += 1
            self._client = None
            self.status.last_error = err
            self.status.next_attempt = self.clock.now() + self._backoff_delay()
            self._backoff_step += 1
            return False
        # pymodbus's own request timeout must never fire before our cycle budget does
        client.ctx.comm_params.timeout_connect = 2.0 * self.options.timeout + 1.0
        self._client = client
        self._lost = lost
        self.status.connected = True
        self.status.connects += 1
        self._backoff_step = 0
        self._consecutive_timeouts = 0
        log.info("modbus %s: connected to %s:%d", self.name, self.options.host, self.options.port)
        return True

    async def close(self) -> None:
        if self._client is not None:
            self._client.close()
        self._client = None
        self.status.connected = False

    # ------------------------------------------------------------ requests

    async def _request(self, block: Block, deadline: float, values: list[int] | list[bool] | None = None):  # type: ignore[no-untyped-def]
        """One request within the cycle budget. Returns the response, or None on a Modbus
        exception / timeout (recorded); raises _Lost when the connection is gone."""
        client = self._client
        if client is None or not client.connected or self._lost is None or self._lost.done():
            self._drop("connection closed by peer")
            raise _Lost("not connected")
        budget = deadline - time.monotonic()
        if budget <= 0:
            self._note_failure(block, "cycle timeout budget used up")
            return None
        kw = {"device_id": block.device_id}
        if values is None:
            call = {
                "holding": client.read_holding_registers,
                "input": client.read_input_registers,
                "coil": client.read_coils,
                "discrete": client.read_discrete_inputs,
            }[block.table](block.start, count=block.count, **kw)
        elif block.is_bits:
            call = (
                client.write_coil(block.start, bool(values[0]), **kw)
                if block.count == 1
                else client.write_coils(block.start, [bool(v) for v in values], **kw)
            )
        else:
            call = (
                client.write_register(block.start, int(values[0]), **kw)
                if block.count == 1
                else client.write_registers(block.start, [int(v) for v in values], **kw)
            )
        self.status.requests += 1
        task = asyncio.ensure_future(call)
        lost = self._lost
        try:
            done, _ = await asyncio.wait({task, lost}, timeout=budget, return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            await _cancel(task)
            raise
        if task not in done:
            await _cancel(task)
            if lost in done or not client.connected:
                self._drop("connection lost during a request")
                raise _Lost("connection lost")
            self.status.timeouts += 1
            self._consecutive_timeouts += 1
            self._note_failure(block, f"no answer within {self.options.timeout:g} s")
            if self._consecutive_timeouts >= MAX_TIMEOUTS:
                self._drop(f"{MAX_TIMEOUTS} consecutive timeouts")
                raise _Lost("timeouts")
            return None
        try:
            response = task.result()
        except Exception as exc:
            if self._client is None or not self._client.connected:
                self._drop(f"{type(exc).__name__}: {exc}")
                raise _Lost(str(exc)) from exc
            self._note_failure(block, f"{type(exc).__name__}: {exc}")
            return None
        self._consecutive_timeouts = 0
        if response.isError():
            self.status.exceptions += 1
            self._note_failure(block, f"Modbus exception code {getattr(response, 'exception_code', '?')}")
            return response
        if block.describe() in self._failing_blocks:
            self._failing_blocks.discard(block.describe())
            log.info("modbus %s: %s answers again", self.name, block.describe())
        return response

    def _note_failure(self, block: Block, reason: str) -> None:
        self.status.failed_requests += 1
        self.status.last_error = f"{block.describe()}: {reason}"
        key = block.describe()
        if key not in self._failing_blocks:  # log transitions, not every cycle
            self._failing_blocks.add(key)
            log.warning("modbus %s: %s failed: %s", self.name, key, reason)

    # ------------------------------------------------------------ read

    def _plan(self, names: frozenset[str]) -> list[Block]:
        plan = self._plans.get(names)
        if plan is None:
            if len(self._plans) >= 16:  # the runtime reads one fixed set; do not grow without bound
                self._plans.clear()
            plan = plan_reads(
                ((n, self.tags[n].address) for n in sorted(names)), self.options.device_id, self.options.max_gap
            )
            self._plans[names] = plan
        return plan

    def _decode_block(self, block: Block, response, started: float, out: dict[str, Reading]) -> None:  # type: ignore[no-untyped-def]
        now = self.clock.now()
        stale = self.options.max_age is not None and now - started > self.options.max_age
        quality = Quality.STALE if stale else Quality.GOOD
        data = response.bits if block.is_bits else response.registers
        if len(data) < block.count:
            for slot in block.slots:
                out[slot.name] = bad(started, self._last[slot.name])
            self._note_failure(block, f"short answer: {len(data)} of {block.count}")
            return
        for slot in block.slots:
            if block.is_bits:
                value = 1.0 if data[slot.offset] else 0.0
            else:
                value = decode(data[slot.offset : slot.offset + slot.addr.width], slot.addr)
            if math.isfinite(value):
                self._last[slot.name] = value
                out[slot.name] = Reading(value, quality, started)
            else:
                out[slot.name] = bad(started, self._last[slot.name])

    async def read(self, tags: Sequence[str]) -> dict[str, Reading]:
        unknown = [n for n in tags if n not in self.tags]
        if unknown:
            raise DriverError(f"modbus {self.name!r}: tags {unknown} are not bound to this driver")
        started = self.clock.now()
        deadline = time.monotonic() + self.options.timeout
        out: dict[str, Reading] = {}
        names = frozenset(tags)
        if await self._ensure_connected(deadline):
            plan = self._plan(names)
            try:
                i = 0
                while i < len(plan):  # bounded: a block is split at most once (split blocks have no gaps)
                    block = plan[i]
                    response = await self._request(block, deadline)
                    if (
                        response is not None
                        and response.isError()
                        and block.has_gaps
                        and getattr(response, "exception_code", None) == ILLEGAL_ADDRESS
                    ):
                        # the device refuses the unmapped registers we spanned: read the tags without gaps
                        parts = split_at_gaps(block)
                        log.info(
                            "modbus %s: %s refused (illegal address); splitting into %d gap-free reads",
                            self.name,
                            block.describe(),
                            len(parts),
                        )
                        plan[i : i + 1] = parts
                        continue
                    if response is not None and not response.isError():
                        self._decode_block(block, response, started, out)
                    i += 1
            except _Lost:
                pass
        return {n: out.get(n) or bad(started, self._last[n]) for n in tags}

    # ------------------------------------------------------------ write

    async def write(self, values: Mapping[str, float]) -> None:
        encoded: dict[str, list[int] | list[bool]] = {}
        problems: list[str] = []
        for name, value in values.items():
            tag = self.tags.get(name)
            if tag is None or not tag.writable:
                problems.append(f"{name!r} is not a writable tag of this driver")
                continue
            try:
                encoded[name] = [encode_bit(value)] if tag.address.is_bits else encode(float(value), tag.address)
            except (EncodeError, TypeError, ValueError) as exc:
                problems.append(f"{name!r}: {exc}")
        if problems:  # nothing is sent when any value is unusable
            raise DriverError(f"modbus {self.name!r}: write refused: " + "; ".join(problems))
        if not encoded:
            return
        deadline = time.monotonic() + self.options.timeout
        if not await self._ensure_connected(deadline):
            raise DriverError(
                f"modbus {self.name!r}: not connected ({self.status.last_error}); not written: {', '.join(encoded)}"
            )
        failed: list[str] = []
        blocks = plan_writes(((n, self.tags[n].address) for n in sorted(encoded)), self.options.device_id)
        lost = False
        for block in blocks:
            names = [s.name for s in block.slots]
            if lost:
                failed += names
                continue
            payload: list = []
            for slot in block.slots:
                payload += encoded[slot.name]
            try:
                response = await self._request(block, deadline, payload)
            except _Lost:
                lost = True
                failed += names
                continue
            if response is None or response.isError():
                failed += names
        if failed:
            raise DriverError(f"modbus {self.name!r}: not written: {', '.join(failed)} ({self.status.last_error})")
