"""Modbus TCP driver on pymodbus's asyncio client.

What the control loop can rely on:

* ``read`` never raises for a device problem and never blocks longer than
  ``timeout`` (real seconds; the wire is real even in a simulated-time run): the
  whole cycle, including a reconnection attempt, shares one budget. A tag whose
  request timed out, got a Modbus exception response, or could not be sent is
  ``BAD`` with its last value kept for display and a status detail saying why
  (the exception's pymodbus name such as ``ILLEGAL_ADDRESS``, ``timeout 1 s``,
  ``not connected: ...``); a decoded float that is NaN or infinite is ``BAD``.
* ``write`` returns one ``WriteResult`` per tag: accepted, or refused with the same
  kind of reason. A value that cannot be encoded (non-finite, out of the type's
  range) is refused before anything is sent; the other tags are still written.
  ``write`` raises ``DriverError`` only for a programming error (a tag that is not a
  writable tag of this driver), before any I/O.
* Reconnection: after a lost connection (or ``MAX_TIMEOUTS`` consecutive timeouts,
  which mean the peer is hung) the client is closed and a new connection is tried
  at the start of a later cycle, after an exponential backoff with jitter measured
  on the runtime clock (``reconnect_min`` doubling up to ``reconnect_max``, each
  delay shortened by a random fraction up to ``reconnect_jitter`` so a fleet of
  controllers does not reconnect in lockstep after a switch reboots). The control
  loop is never held up by the backoff: cycles in between return ``BAD`` at once.
* A host name that does not resolve is reported as a DNS failure (the driver looks
  the name up itself, within the cycle budget, before pymodbus connects), not as a
  refused connection.

pymodbus's own reconnect task and retries are switched off (``reconnect_delay=0``,
``retries=0``) so that these rules are the only ones in play.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import math
import os
import random
import socket
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from pydantic import BaseModel, Field, model_validator
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import ModbusException

from drivers.base import (
    ACCEPTED,
    Driver,
    DriverHealth,
    Quality,
    Reading,
    Resolution,
    StrictModel,
    TagBinding,
    WriteResult,
    bad,
    refused,
)
from drivers.modbus_map import (
    FLOAT_BITS,
    INT_RANGE,
    Block,
    EncodeError,
    ModbusAddress,
    check_layout,
    decode_block,
    encode_block,
    plan_reads,
    plan_writes,
    split_at_gaps,
    value_check,
)
from edge.clock import Clock
from edge.errors import ConfigError, DriverError
from edge.units import Duration

log = logging.getLogger("edge.drivers.modbus")

MAX_TIMEOUTS = 3  # consecutive request timeouts before the connection is dropped and rebuilt
COUNTERS = ("connects", "failed_connects", "requests", "timeouts", "exceptions", "refused_writes")


def exception_name(code: int | None) -> str:
    """A Modbus exception code as pymodbus names it (``ILLEGAL_ADDRESS``); unknown codes by number."""
    try:
        return ExcCodes(code).name  # type: ignore[arg-type]
    except ValueError:
        return f"exception code {code}"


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


class _Lost(Exception):
    """Internal: the connection is gone; stop this cycle's remaining requests."""


#: pymodbus's request method per table (read requests)
_READERS = {
    "holding": "read_holding_registers",
    "input": "read_input_registers",
    "coil": "read_coils",
    "discrete": "read_discrete_inputs",
}


def _is_ip_literal(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


class ModbusDriver(Driver):
    """Polls the input tags and writes the output tags in as few requests as the map allows."""

    options_model = ModbusOptions
    address_model = ModbusAddress

    options: ModbusOptions

    @classmethod
    def check_bindings(cls, options: BaseModel, tags: Sequence[TagBinding]) -> None:
        assert isinstance(options, ModbusOptions)
        check_layout([(t.name, t.address, t.writable) for t in tags], options.device_id)

    @classmethod
    def default_limits(cls, options: BaseModel, tags: Sequence[TagBinding]) -> dict[str, tuple[float, float]]:
        """The range each integer register holds (int16: -32768..32767) and 0..1 for bits;
        floats declare none."""
        out: dict[str, tuple[float, float]] = {}
        for tag in tags:
            addr: ModbusAddress = tag.address
            if addr.is_bits:
                out[tag.name] = (0.0, 1.0)
            elif addr.type in INT_RANGE:
                lo, hi = INT_RANGE[addr.type]
                out[tag.name] = (float(lo), float(hi))
        return out

    @classmethod
    def resolution(cls, options: BaseModel, tags: Sequence[TagBinding]) -> dict[str, Resolution]:
        """An integer register or a bit holds whole counts (the driver rounds to the nearest);
        float32 and float64 hold 24 and 53 bits of the value."""
        out: dict[str, Resolution] = {}
        for tag in tags:
            addr: ModbusAddress = tag.address
            if addr.is_bits or addr.type in INT_RANGE:
                out[tag.name] = Resolution(step=1.0)
            elif addr.type in FLOAT_BITS:
                out[tag.name] = Resolution(relative=2.0 ** -FLOAT_BITS[addr.type])
        return out

    @classmethod
    def cycle_budget(cls, options: BaseModel) -> float:
        """A read cycle and a write cycle, each bounded by ``timeout`` (connect attempt included)."""
        assert isinstance(options, ModbusOptions)
        return 2.0 * options.timeout

    def __init__(
        self, name: str, options: ModbusOptions, tags: Sequence[TagBinding], clock: Clock, sample_period: float
    ) -> None:
        super().__init__(name, options, tags, clock, sample_period)
        self._health = DriverHealth(counters=dict.fromkeys(COUNTERS, 0))
        self._counters = self._health.counters
        self._client: AsyncModbusTcpClient | None = None
        self._lost: asyncio.Future[bool] | None = None  # resolved by pymodbus when the peer goes away
        #: the task awaiting a request's answer, and why it was interrupted ("timeout": the
        #: cycle's budget ran out; "lost": the connection went down), if it was
        self._in_flight: asyncio.Task[Any] | None = None
        self._interrupt: str | None = None
        self._rng = random.Random(options.seed)
        self._backoff_step = 0
        self._consecutive_timeouts = 0
        #: runtime-clock time before which no new connection is attempted
        self.next_attempt = -math.inf
        self._last: dict[str, float] = dict.fromkeys(self.tags, math.nan)
        #: per output tag, the check and conversion of a value to write
        self._checks: dict[str, Callable[[float], int | float | bool]] = {
            t.name: value_check(t.address) for t in tags if t.writable
        }
        #: request plans by the names asked for, as a tuple (cheaper to build and hash each cycle
        #: than a frozenset; the runtime asks for the same names in the same order every sample)
        self._plans: dict[tuple[str, ...], list[Block]] = {}
        self._write_plans: dict[tuple[str, ...], list[Block]] = {}
        self._failing_blocks: set[str] = set()
        #: the current cycle's deadline (time.monotonic; None between cycles) and its watchdog
        self._deadline: float | None = None
        self._watchdog: asyncio.TimerHandle | None = None
        self._watchdog_loop: asyncio.AbstractEventLoop | None = None

    def configure(self) -> None:
        try:
            self.check_bindings(self.options, list(self.tags.values()))
        except ValueError as exc:
            raise ConfigError(f"driver {self.name!r}: {exc}") from exc

    # ------------------------------------------------------------ connection

    async def activate(self) -> None:
        """First connection attempt. A device that is not there yet is not fatal: reads are BAD
        and later cycles retry (the controller must start beside a DCS that is still booting)."""
        if not await self._ensure_connected(time.monotonic() + self.options.timeout):
            log.warning(
                "modbus %s: %s:%d not reachable yet (%s); will retry",
                self.name,
                self.options.host,
                self.options.port,
                self._health.last_error,
            )

    def _backoff_delay(self) -> float:
        base = min(self.options.reconnect_max, self.options.reconnect_min * 2.0 ** min(self._backoff_step, 60))
        return base * (1.0 - self.options.reconnect_jitter * self._rng.random())

    def _drop(self, reason: str) -> None:
        """Close the connection. The first new attempt is made at the next cycle (a restarted
        device is back at once); only failed attempts back off."""
        was = self._health.state == "connected"
        if self._client is not None:
            self._client.close()
        self._client = None
        self._health.state = "disconnected"
        self._health.last_error = reason
        self._consecutive_timeouts = 0
        self._backoff_step = 0
        self.next_attempt = -math.inf
        if was:
            log.warning(
                "modbus %s: connection to %s:%d lost: %s", self.name, self.options.host, self.options.port, reason
            )

    def _connected(self) -> bool:
        client, lost = self._client, self._lost
        return client is not None and client.connected and lost is not None and not lost.done()

    async def _resolve(self, budget: float) -> str | None:
        """Look a host name up (an address literal needs none); the reason if it fails."""
        host = self.options.host
        if _is_ip_literal(host):
            return None
        loop = asyncio.get_running_loop()
        try:
            await asyncio.wait_for(loop.getaddrinfo(host, self.options.port, type=socket.SOCK_STREAM), budget)
        except socket.gaierror as exc:
            return f"DNS lookup of {host!r} failed: {exc.strerror or exc}"
        except TimeoutError:
            return f"DNS lookup of {host!r} timed out after {budget:.3g} s"
        return None

    async def _why_not_connected(self, deadline: float) -> str:
        """The operating system's reason a connect failed. pymodbus only answers "not
        connected", so one plain TCP connect (bounded by the sample's deadline) asks the OS:
        "Connection refused" (nothing listening) and "No route to host" need different
        fixes on site."""
        budget = deadline - time.monotonic()
        if budget <= 0:
            return "(refused or unreachable; no time left in the sample to ask why)"
        try:
            _, writer = await asyncio.wait_for(asyncio.open_connection(self.options.host, self.options.port), budget)
        except TimeoutError:
            return f"(no answer within {budget:.3g} s: unreachable or filtered)"
        except OSError as exc:
            return f": {os.strerror(exc.errno) if exc.errno else exc}"  # asyncio's strerror holds the address
        writer.close()
        return "(the port accepted a plain connection just after: the device is starting or busy)"

    async def _ensure_connected(self, deadline: float) -> bool:
        if self._connected():
            return True
        if self._client is not None:  # closed under us (peer went away): rebuild now
            self._drop("connection closed by peer")
        if self.clock.now() < self.next_attempt:
            return False
        budget = deadline - time.monotonic()
        if budget <= 0:
            return False
        where = f"{self.options.host}:{self.options.port}"
        err = await self._resolve(budget)
        client = None
        lost: asyncio.Future[bool] = asyncio.get_running_loop().create_future()
        if err is None:

            def on_connection(up: bool) -> None:
                """pymodbus: the connection went down. Note it, and fail the request in flight at
                once (pymodbus itself would let it wait for its timeout)."""
                if up or lost.done():
                    return
                lost.set_result(True)
                if self._client is client:
                    self._interrupt_request("lost")

            budget = max(deadline - time.monotonic(), 1e-3)
            client = AsyncModbusTcpClient(
                self.options.host,
                port=self.options.port,
                # pymodbus's own request timeout must never fire before our cycle budget does
                # (the connect is bounded by the budget below)
                timeout=2.0 * self.options.timeout + 1.0,
                retries=0,
                reconnect_delay=0,
                name=f"edge-{self.name}",
                trace_connect=on_connection,
            )
            try:
                if not await asyncio.wait_for(client.connect(), timeout=budget) or not client.connected:
                    err = f"connect to {where} failed" + await self._why_not_connected(deadline)
            except TimeoutError:
                err = f"connect to {where} timed out after {budget:.3g} s"
            except (OSError, ModbusException) as exc:
                err = f"connect to {where} failed: {exc or type(exc).__name__}"
        if err is not None:
            if client is not None:
                client.close()
            self._counters["failed_connects"] += 1
            self._client = None
            if err != self._health.last_error:  # log changes, not every attempt
                log.warning("modbus %s: %s", self.name, err)
            self._health.state = "disconnected"
            self._health.last_error = err
            self.next_attempt = self.clock.now() + self._backoff_delay()
            self._backoff_step += 1
            return False
        assert client is not None
        self._client = client
        self._lost = lost
        self._health.state = "connected"
        self._counters["connects"] += 1
        self._backoff_step = 0
        self._consecutive_timeouts = 0
        log.info("modbus %s: connected to %s", self.name, where)
        return True

    async def close(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None
        if self._client is not None:
            self._client.close()
        self._client = None
        self._health.state = "closed"

    # ------------------------------------------------------------ requests

    def _call(self, client: AsyncModbusTcpClient, block: Block, values: list[int] | list[bool] | None) -> Any:
        """The pymodbus coroutine for one block: a read, or a write of ``values`` (``encode_block``'s
        payload: ints for registers, bools for coils)."""
        device = block.device_id
        if values is None:
            return getattr(client, _READERS[block.table])(block.start, count=block.count, device_id=device)
        if block.is_bits:
            if block.count == 1:
                return client.write_coil(block.start, bool(values[0]), device_id=device)
            return client.write_coils(block.start, values, device_id=device)  # type: ignore[arg-type]
        if block.count == 1:
            return client.write_register(block.start, int(values[0]), device_id=device)
        return client.write_registers(block.start, values, device_id=device)

    def _arm(self, deadline: float) -> None:
        """Bound this cycle's requests by ``deadline`` (time.monotonic) until ``_disarm``.

        One watchdog timer per driver, not one per cycle or per request: it stays scheduled
        between cycles and, when it fires, either fails the request in flight (the budget is
        spent: as a lost connection does in ``on_connection``) or moves itself on to the
        current cycle's deadline. Deadlines only grow (a later cycle's start plus ``timeout``),
        so it never fires after the deadline it guards, and it fires about once per ``timeout``
        instead of once per cycle. (An ``asyncio.timeout`` per request, a Timeout object, a
        timer and a task cancellation, cost about 8 us each here, with 18 requests per cycle at
        1000 tags; a timer per cycle still added about 7 us to a 10-tag cycle, measured beside
        the requests in one run: asyncio keeps its timers in a heap ordered by Python code.)"""
        self._deadline = deadline
        loop = asyncio.get_running_loop()
        if self._watchdog is None or self._watchdog_loop is not loop:
            self._watchdog = loop.call_later(max(deadline - time.monotonic(), 0.0), self._watch)
            self._watchdog_loop = loop

    def _disarm(self, deadline: float) -> None:
        """The cycle that armed ``deadline`` is over. (The runtime runs one cycle at a time per
        driver; cycles run concurrently would share the latest deadline.)"""
        if self._deadline == deadline:
            self._deadline = None  # the watchdog, if it fires now, just goes away

    def _watch(self) -> None:
        self._watchdog = None
        if self._deadline is None:
            return  # between cycles: the next cycle arms it again
        left = self._deadline - time.monotonic()
        if left > 0:
            self._watchdog = asyncio.get_running_loop().call_later(left, self._watch)
            return
        self._interrupt_request("timeout")

    def _interrupt_request(self, why: str) -> None:
        """Cancel the task awaiting a request's answer, saying why (``_request`` turns the
        cancellation back into a timeout or a lost connection). pymodbus supports a request
        cancelled mid-flight: a late answer to it is discarded by its transaction id."""
        task = self._in_flight
        if task is not None and self._interrupt is None and not task.done():
            self._interrupt = why
            task.cancel()

    async def _request(
        self, block: Block, deadline: float, values: list[int] | list[bool] | None = None
    ) -> tuple[Any, str]:
        """One request within the cycle budget (the caller has armed ``_arm(deadline)``):
        (response, '') or (None, why not); a Modbus exception response is returned as it is.
        Raises _Lost when the connection is gone."""
        client, lost = self._client, self._lost
        if client is None or lost is None or not self._connected():
            self._drop("connection closed by peer")
            raise _Lost("connection closed by peer")
        budget = deadline - time.monotonic()
        if budget <= 0:
            return None, self._note_failure(block, f"timeout {self.options.timeout:g} s")
        self._counters["requests"] += 1
        task = asyncio.current_task()
        self._in_flight = task
        try:
            response = await self._call(client, block, values)
        except asyncio.CancelledError:
            why, self._interrupt = self._interrupt, None
            if why is None or task is None:
                raise  # cancelled from outside (the run is stopping): not ours to absorb
            task.uncancel()
            if why == "lost":
                self._drop("connection lost during a request")
                raise _Lost("connection lost") from None
            if not self._connected():
                self._drop("connection lost during a request")
                raise _Lost("connection lost during a request") from None
            self._counters["timeouts"] += 1
            self._consecutive_timeouts += 1
            status = self._note_failure(block, f"timeout {self.options.timeout:g} s")
            if self._consecutive_timeouts >= MAX_TIMEOUTS:
                self._drop(f"{MAX_TIMEOUTS} consecutive timeouts")
            return None, status
        except Exception as exc:  # ConnectionException when the peer went away, ModbusIOException
            if not self._connected():
                self._drop("connection lost during a request")
                raise _Lost(str(exc)) from exc
            return None, self._note_failure(block, f"{type(exc).__name__}: {exc}")
        finally:
            self._in_flight = None
        if self._interrupt is not None and task is not None:
            # interrupted just as the answer came: the answer won (asyncio.wait_for returned it
            # and consumed the cancellation), so balance the task's cancel count again
            self._interrupt = None
            task.uncancel()
        self._consecutive_timeouts = 0
        if response.isError():
            self._counters["exceptions"] += 1
            self._note_failure(block, exception_name(getattr(response, "exception_code", None)))
            return response, ""
        if self._failing_blocks and block.describe() in self._failing_blocks:
            self._failing_blocks.discard(block.describe())
            log.info("modbus %s: %s answers again", self.name, block.describe())
        return response, ""

    def _note_failure(self, block: Block, status: str) -> str:
        """Record a failed request (logged on change, not every cycle); returns the status."""
        key = block.describe()
        self._health.last_error = f"{key}: {status}"
        if key not in self._failing_blocks:
            self._failing_blocks.add(key)
            log.warning("modbus %s: %s failed: %s", self.name, key, status)
        return status

    def _not_connected(self) -> str:
        return f"not connected: {self._health.last_error or 'no connection yet'}"

    # ------------------------------------------------------------ read

    def _plan(self, names: tuple[str, ...]) -> list[Block]:
        """The read requests for these tags, planned once per list of names (the runtime reads one
        fixed list). Raises DriverError, before any I/O, for a tag not bound to this driver."""
        plan = self._plans.get(names)
        if plan is None:
            unknown = sorted(set(names) - self.tags.keys())
            if unknown:
                raise DriverError(f"modbus {self.name!r}: tags {unknown} are not bound to this driver")
            if len(self._plans) >= 16:  # the runtime reads one fixed list; do not grow without bound
                self._plans.clear()
            plan = plan_reads(
                ((n, self.tags[n].address) for n in sorted(set(names))), self.options.device_id, self.options.max_gap
            )
            self._plans[names] = plan
        return plan

    def _decode(self, block: Block, response: Any, started_wall: float, out: dict[str, Reading]) -> None:
        now = self.clock.now()
        slow = self.options.max_age is not None and time.monotonic() - started_wall > self.options.max_age
        quality = Quality.STALE if slow else Quality.GOOD
        status = f"answer took over {self.options.max_age:g} s" if slow else ""
        data = response.bits if block.is_bits else response.registers
        if len(data) < block.count:
            reason = self._note_failure(block, f"short answer: {len(data)} of {block.count}")
            for slot in block.slots:
                out[slot.name] = bad(now, self._last[slot.name], reason)
            return
        last = self._last
        for name, value in zip(block.names, decode_block(block, data)):
            if math.isfinite(value):
                last[name] = value
                out[name] = Reading(value, quality, now, status)
            else:
                out[name] = bad(now, last[name], f"non-finite value {value!r}")

    async def read(self, tags: Sequence[str]) -> dict[str, Reading]:
        plan = self._plan(tuple(tags))  # checks the names, before any I/O
        started_wall = time.monotonic()
        deadline = started_wall + self.options.timeout
        out: dict[str, Reading] = {}
        status = ""
        if not (self._connected() or await self._ensure_connected(deadline)):
            status = self._not_connected()
        else:
            self._arm(deadline)
            try:
                i = 0
                while i < len(plan):  # bounded: a block is split at most once (split blocks have no gaps)
                    block = plan[i]
                    response, why = await self._request(block, deadline)
                    if response is None:
                        self._mark(block, why, out)
                    elif response.isError():
                        code = getattr(response, "exception_code", None)
                        if block.has_gaps and code == ExcCodes.ILLEGAL_ADDRESS:
                            # the device refuses the unmapped registers we spanned: read the tags without gaps
                            parts = split_at_gaps(block)
                            log.info(
                                "modbus %s: %s refused (ILLEGAL_ADDRESS); splitting into %d gap-free reads",
                                self.name,
                                block.describe(),
                                len(parts),
                            )
                            plan[i : i + 1] = parts
                            continue
                        self._mark(block, exception_name(code), out)
                    else:
                        self._decode(block, response, started_wall, out)
                    i += 1
            except _Lost:
                status = self._not_connected()
            finally:
                self._disarm(deadline)
        if len(out) == len(tags):
            return out
        now = self.clock.now()
        return {n: out.get(n) or bad(now, self._last[n], status) for n in tags}

    def _mark(self, block: Block, status: str, out: dict[str, Reading]) -> None:
        now = self.clock.now()
        for slot in block.slots:
            out[slot.name] = bad(now, self._last[slot.name], status)

    # ------------------------------------------------------------ write

    def _write_plan(self, names: tuple[str, ...]) -> list[Block]:
        plan = self._write_plans.get(names)
        if plan is None:
            if len(self._write_plans) >= 16:
                self._write_plans.clear()
            plan = plan_writes(((n, self.tags[n].address) for n in sorted(names)), self.options.device_id)
            self._write_plans[names] = plan
        return plan

    async def write(self, values: Mapping[str, float]) -> dict[str, WriteResult]:
        checks = self._checks
        results = dict.fromkeys(values, ACCEPTED)  # in the order given; refusals overwrite
        checked: dict[str, int | float | bool] = {}
        for name, value in values.items():
            check = checks.get(name)
            if check is None:  # a programming error: raised before anything is sent
                raise DriverError(f"modbus {self.name!r}: {name!r} is not a writable tag of this driver")
            try:
                checked[name] = check(value)
            except (EncodeError, TypeError, ValueError) as exc:
                results[name] = refused(str(exc))
        n_refused = len(values) - len(checked)
        if checked:
            n_refused += await self._send(checked, results)
        if n_refused:
            self._counters["refused_writes"] += n_refused
        return results

    async def _send(self, checked: dict[str, int | float | bool], results: dict[str, WriteResult]) -> int:
        """Write the checked values in as few requests as the map allows; enter the refusals in
        ``results`` and return how many there were."""
        deadline = time.monotonic() + self.options.timeout
        if not (self._connected() or await self._ensure_connected(deadline)):
            results.update(dict.fromkeys(checked, refused(self._not_connected())))
            return len(checked)
        n_refused = 0
        lost: WriteResult | None = None
        self._arm(deadline)
        try:
            for block in self._write_plan(tuple(checked)):
                if lost is None:
                    try:
                        response, why = await self._request(block, deadline, encode_block(block, checked))
                    except _Lost:
                        lost = refused(self._not_connected())
                if lost is not None:
                    result = lost
                elif response is None:
                    result = refused(why)
                elif response.isError():
                    result = refused(exception_name(getattr(response, "exception_code", None)))
                else:
                    continue  # accepted
                results.update(dict.fromkeys(block.names, result))
                n_refused += len(block.names)
        finally:
            self._disarm(deadline)
        return n_refused
