"""The simulated plant served over Modbus TCP, plus a plain register bank for tests.

``PlantModbusServer`` serves the shared plant host (``sim.plant_host.PlantHost``: the
plant model and scenario the in-process simulator driver also runs), so a closed loop
through Modbus can be compared with the in-process one. Register map (docs/MODBUS.md),
with ``w`` = 2 registers for float32 (default) or 4 for float64, big-endian words and
bytes:

* input registers from 0: the plant outputs Y, then the disturbances D, then the
  setpoints R, then the next setpoints R.next (name ``r1.next``), each ``w`` wide in
  that order, then the sample counter ``k`` (uint32, 2 registers: samples advanced; a
  hardware-in-the-loop config watches it to catch a stalled plant);
* holding registers from 0: the manipulated inputs U, each ``w`` wide.

The plant advances either in scaled real time (one sample every ``period / speed``
wall seconds, the inputs held as last written) or in **lockstep** (``sim.plant_host.
Lockstep``): one sample each time every U was written since the previous advance. The
advance happens before the write is acknowledged, so a client that reads after its
write is answered sees the next sample: closed-loop runs through Modbus are then
deterministic and independent of network timing.

What the server accepts (each refusal is a Modbus exception, logged, counted in
``refusals``; nothing of a refused request is applied):

* one writer: in lockstep (or whenever ``writer`` is given) only one client connection
  may write U: the one named by ``writer`` (``HOST`` or ``HOST:PORT``), else the first
  connection that writes; a write from any other connection answers ILLEGAL_FUNCTION
  (the server is "in the wrong state" for it). The first writer's claim ends when its
  connection closes (a controller that reconnects keeps working). Reads are open to all.
* a multi-register value only whole: a request that writes part of a value (one
  register of a float32) answers ILLEGAL_ADDRESS;
* U finite and within the plant's declared ``input_limits``, else ILLEGAL_VALUE;
* a request for another unit id answers GATEWAY_NO_RESPONSE (logged once per id),
  never a traceback;
* in lockstep, once the scenario is served (``max_samples``), every read answers
  DEVICE_FAILURE (counted in ``late_reads``, logged once per client): the plant will
  never advance again, and a controller that connects then must fail safe at its first
  sample rather than control a frozen plant. Writes are still taken (the safe outputs of
  the controller that ran the scenario). ``edge sim serve`` then exits ``--linger``
  seconds after the last sample.

The listener is asyncio's, so every request is served knowing its client (the writer rule
needs that, and pymodbus's server classes do not say it); everything on the wire is
pymodbus's public protocol API: its socket framer cuts and builds the frames, its request
PDUs answer themselves against our registers (``datastore_update``). No pymodbus internals,
so a pymodbus patch release cannot silently stop the server answering (3.16.3 did to the
earlier subclass of its private request handler).

``stop()`` closes the network side only; the plant and its registers are kept, so a
test can take the server away mid-run and bring it back on the same port.

``RegisterBank`` is a plain four-table server (no plant) with optional answer delay,
for the driver's data-type, exception, timeout and benchmark tests.

Both bind loopback addresses only: this is a simulator, never a network service.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import math
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol, cast

from pymodbus.client import ModbusBaseClient
from pymodbus.constants import ExcCodes
from pymodbus.datastore import ModbusServerContext
from pymodbus.exceptions import ModbusIOException
from pymodbus.framer import FramerSocket
from pymodbus.pdu import DecodePDU, ExceptionResponse, ModbusPDU

from edge.errors import ConfigError
from sim.plant_config import PlantOptions
from sim.plant_host import Lockstep, PlantHost
from sim.scenarios import ScenarioSpec

log = logging.getLogger("edge.sim.modbus")

FC_READ_HOLDING, FC_READ_INPUT = 3, 4
FC_WRITE_REGISTER, FC_WRITE_REGISTERS, FC_MASK_WRITE, FC_READ_WRITE = 6, 16, 22, 23
RegisterType = Literal["float32", "float64"]
Peer = tuple[str, int]
_DT = ModbusBaseClient.DATATYPE
#: more bytes than any Modbus TCP frame (260) without one decoded: the stream is not Modbus
_MAX_BUFFER = 4096


def check_loopback(host: str) -> str:
    """Accept only a literal loopback address (127.0.0.0/8 or ::1): the simulator is never
    reachable from another machine, whatever the command line says."""
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ConfigError(f"host {host!r}: give a literal loopback address such as 127.0.0.1") from None
    if not ip.is_loopback:
        raise ConfigError(f"host {host!r} is not a loopback address; the simulator serves 127.0.0.1 only")
    return str(ip)


@dataclass(frozen=True)
class WriterRule:
    """The one client allowed to write U: an address, and a source port if one is given."""

    host: str
    port: int | None = None

    @classmethod
    def parse(cls, text: str) -> WriterRule:
        """``127.0.0.2``, ``127.0.0.1:40001``, ``::1`` or ``[::1]:40001``."""
        text = text.strip()
        host, port = text, None
        if text.startswith("["):
            host, sep, rest = text[1:].partition("]")
            if not sep or (rest and not rest.startswith(":")):
                raise ConfigError(f"writer {text!r}: use HOST, HOST:PORT or [IPV6]:PORT")
            port = rest[1:] or None
        elif text.count(":") == 1:
            host, port = text.split(":")
        if port is not None and not (port.isdigit() and 1 <= int(port) <= 65535):
            raise ConfigError(f"writer {text!r}: port must be 1..65535")
        return cls(check_loopback(host), None if port is None else int(port))

    def matches(self, peer: Peer | None) -> bool:
        return peer is not None and peer[0] == self.host and (self.port is None or peer[1] == self.port)

    def __str__(self) -> str:
        return self.host if self.port is None else f"{self.host}:{self.port}"


@dataclass(frozen=True)
class MapEntry:
    """One served signal: name, table ('input' or 'holding'), first register, type."""

    name: str
    table: str
    address: int
    type: str

    @property
    def width(self) -> int:
        return {"float32": 2, "float64": 4, "uint32": 2}[self.type]

    @property
    def end(self) -> int:
        """Last register (inclusive)."""
        return self.address + self.width - 1


@dataclass(frozen=True)
class RegisterMap:
    entries: tuple[MapEntry, ...]

    @classmethod
    def build(
        cls,
        outputs: Sequence[str],
        manipulated: Sequence[str],
        disturbances: Sequence[str],
        setpoints: Sequence[str],
        dtype: RegisterType = "float32",
    ) -> RegisterMap:
        w = 2 if dtype == "float32" else 4
        entries: list[MapEntry] = []
        addr = 0
        for name in [*outputs, *disturbances, *setpoints, *(f"{s}.next" for s in setpoints)]:
            entries.append(MapEntry(name, "input", addr, dtype))
            addr += w
        entries.append(MapEntry("k", "input", addr, "uint32"))
        for j, name in enumerate(manipulated):
            entries.append(MapEntry(name, "holding", j * w, dtype))
        return cls(tuple(entries))

    def table(self, table: str) -> list[MapEntry]:
        return [e for e in self.entries if e.table == table]

    def size(self, table: str) -> int:
        return max((e.address + e.width for e in self.table(table)), default=0)

    def __getitem__(self, name: str) -> MapEntry:
        for e in self.entries:
            if e.name == name:
                return e
        raise KeyError(name)

    def describe(self) -> str:
        """A table for the console and the docs."""
        lines = ["table    address  type     signal"]
        for e in self.entries:
            lines.append(f"{e.table:<8} {e.address:>7}  {e.type:<8} {e.name}")
        return "\n".join(lines)


def _to_regs(value: float | int, dtype: str) -> list[int]:
    return ModbusBaseClient.convert_to_registers(
        value, {"float32": _DT.FLOAT32, "float64": _DT.FLOAT64, "uint32": _DT.UINT32}[dtype]
    )


def _from_regs(regs: Sequence[int], dtype: str) -> float:
    value = ModbusBaseClient.convert_from_registers(list(regs), {"float32": _DT.FLOAT32, "float64": _DT.FLOAT64}[dtype])
    assert isinstance(value, float)
    return value


class _Datastore(Protocol):
    """What pymodbus's request PDUs call to answer a request (``ModbusPDU.datastore_update``
    takes the server's datastore: ``pymodbus.datastore.ModbusServerContext`` has these two
    calls). Ours answers one client connection, so it knows who asks."""

    async def async_getValues(
        self, device_id: int, func_code: int, address: int, count: int = 1
    ) -> list[int] | list[bool] | ExcCodes: ...

    async def async_setValues(
        self, device_id: int, func_code: int, address: int, values: list[int] | list[bool]
    ) -> ExcCodes | None: ...


class _ClientView:
    """The server's registers as one client sees them: every access carries its address."""

    def __init__(self, server: _LoopbackServer, peer: Peer | None) -> None:
        self.server = server
        self.peer = peer

    async def async_getValues(
        self, device_id: int, func_code: int, address: int, count: int = 1
    ) -> list[int] | list[bool] | ExcCodes:
        return await self.server.read(func_code, address, count, self.peer)

    async def async_setValues(
        self, device_id: int, func_code: int, address: int, values: list[int] | list[bool]
    ) -> ExcCodes | None:
        return await self.server.write(func_code, address, values, self.peer)


class _Connection(asyncio.Protocol):
    """One client connection: pymodbus's socket framer cuts the byte stream into frames and
    its PDU decoder makes requests of them, each request is answered by its own task (a slow answer does not hold the next one, as
    in pymodbus's server), and the answer is framed back by the same framer."""

    def __init__(self, server: _LoopbackServer) -> None:
        self.server = server
        self.decoder = DecodePDU(True)
        self.framer = FramerSocket(self.decoder)
        self.buffer = b""
        self.transport: asyncio.Transport | None = None
        self.peer: Peer | None = None
        self.view = _ClientView(server, None)
        self.tasks: set[asyncio.Task[None]] = set()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        name = transport.get_extra_info("peername")
        self.peer = (str(name[0]), int(name[1])) if name else None
        self.view.peer = self.peer
        self.server.connections.add(self)

    def connection_lost(self, exc: Exception | None) -> None:
        self.server.connections.discard(self)
        for task in self.tasks:
            task.cancel()
        if self.peer is not None:
            self.server.connection_closed(self.peer)

    def data_received(self, data: bytes) -> None:
        self.buffer += data
        while self.buffer:  # bounded: every pass consumes a frame or stops
            used, dev_id, tid, frame = self.framer.decode(self.buffer)
            if not used:
                break  # a frame not yet whole (or, pymodbus 3.16.1, a bad protocol id: see below)
            self.buffer = self.buffer[used:]
            if frame:
                self.request(dev_id, tid, frame)
        if len(self.buffer) > _MAX_BUFFER:  # no valid frame is this long: a garbage stream
            log.warning("dropping %d bytes from %s: not Modbus TCP frames", len(self.buffer), _peer_text(self.peer))
            self.buffer = b""

    def request(self, dev_id: int, tid: int, frame: bytes) -> None:
        """Decode one request and answer it in a task of its own; a function code pymodbus
        cannot decode answers ILLEGAL_FUNCTION (``DecodePDU.decode`` returns None for it in
        pymodbus 3.16.1 and raises ModbusIOException in 3.16.3)."""
        try:
            pdu = self.decoder.decode(frame)
        except ModbusIOException:
            pdu = None
        if pdu is None:
            self.send(ExceptionResponse(frame[0] & 0x7F, ExcCodes.ILLEGAL_FUNCTION), dev_id, tid)
            return
        pdu.dev_id, pdu.transaction_id = dev_id, tid
        task = asyncio.get_running_loop().create_task(self.answer(pdu))
        self.tasks.add(task)
        task.add_done_callback(self.tasks.discard)

    async def answer(self, pdu: ModbusPDU) -> None:
        self.send(await self.server.answer(pdu, self.view), pdu.dev_id, pdu.transaction_id)

    def send(self, response: ModbusPDU, dev_id: int, transaction_id: int) -> None:
        if self.transport is None or self.transport.is_closing():
            return
        response.dev_id, response.transaction_id = dev_id, transaction_id
        self.transport.write(self.framer.buildFrame(response))


class _LoopbackServer:
    """One Modbus TCP listener on a loopback address; remembers its port.

    pymodbus's server classes do not tell a request's handler which client sent it (its
    ``action`` and datastore calls carry no address, and its per-connection handler is not
    public API), and the plant's one-writer rule needs exactly that. So asyncio accepts the
    connections and pymodbus's public protocol classes do the rest: ``FramerSocket`` and
    ``DecodePDU`` decode each request, the request PDU's own ``datastore_update`` answers it
    against our registers (``read`` / ``write``), ``ExceptionResponse`` carries refusals.
    """

    #: function codes served: the register and bit tables; anything else is ILLEGAL_FUNCTION
    FUNCTIONS = frozenset({1, 2, 3, 4, 5, 6, 15, 16, 22, 23})

    def __init__(self, host: str, port: int, device_id: int) -> None:
        self.host = check_loopback(host)
        if not 0 <= port <= 65535:
            raise ConfigError(f"port {port} is out of range 0..65535")
        if not 0 <= device_id <= 255:
            raise ConfigError(f"device id {device_id} is out of range 0..255")
        self.port = port
        self.device_id = device_id
        self.connections: set[_Connection] = set()
        self._server: asyncio.Server | None = None
        self._unknown_units: set[int] = set()

    async def read(self, fc: int, address: int, count: int, peer: Peer | None) -> list[int] | list[bool] | ExcCodes:
        """The values of ``count`` registers (or bits) from ``address``, or the refusal."""
        raise NotImplementedError

    async def write(self, fc: int, address: int, values: list[int] | list[bool], peer: Peer | None) -> ExcCodes | None:
        """Apply a write whole, or refuse it with an exception code (nothing applied)."""
        raise NotImplementedError

    async def answer(self, pdu: ModbusPDU, view: _Datastore) -> ModbusPDU:
        """The response to one request from the client ``view`` stands for."""
        if pdu.dev_id != self.device_id:
            self._unknown_unit(pdu.dev_id, getattr(view, "peer", None))
            return ExceptionResponse(pdu.function_code, ExcCodes.GATEWAY_NO_RESPONSE)
        if pdu.function_code not in self.FUNCTIONS:
            return ExceptionResponse(pdu.function_code, ExcCodes.ILLEGAL_FUNCTION)
        try:
            return await pdu.datastore_update(cast(ModbusServerContext, view), pdu.dev_id)
        except Exception:  # a server answers DEVICE_FAILURE rather than dropping the client
            log.exception("request %s failed", type(pdu).__name__)
            return ExceptionResponse(pdu.function_code, ExcCodes.DEVICE_FAILURE)

    def _unknown_unit(self, unit: int, peer: Peer | None) -> None:
        if unit not in self._unknown_units:  # once per id: a misconfigured client asks every sample
            self._unknown_units.add(unit)
            log.warning(
                "request for unit id %d from %s answered GATEWAY_NO_RESPONSE (this server is unit %d)",
                unit,
                _peer_text(peer),
                self.device_id,
            )

    def connection_closed(self, peer: Peer) -> None:
        """A client connection closed (hook for subclasses)."""

    @property
    def running(self) -> bool:
        return self._server is not None

    async def start(self) -> int:
        """Listen (port 0: an ephemeral port, reused by later restarts). Returns the port."""
        if self._server is not None:
            return self.port
        loop = asyncio.get_running_loop()
        try:
            server = await loop.create_server(lambda: _Connection(self), self.host, self.port)
        except OSError as exc:
            raise ConfigError(f"cannot listen on {self.host}:{self.port}: {exc.strerror or exc}") from exc
        self.port = server.sockets[0].getsockname()[1]
        self._server = server
        return self.port

    async def stop(self) -> None:
        """Stop listening and drop every client connection (the data is kept)."""
        if self._server is not None:
            server, self._server = self._server, None
            server.close()
            for conn in list(self.connections):
                if conn.transport is not None:
                    conn.transport.abort()
            await server.wait_closed()


def _registers(table: list[int], address: int, count: int) -> list[int] | ExcCodes:
    """``count`` registers of ``table`` from ``address``, or ILLEGAL_ADDRESS past its end."""
    if address < 0 or count < 0 or address + count > len(table):
        return ExcCodes.ILLEGAL_ADDRESS
    return table[address : address + count]


def _peer_text(peer: Peer | None) -> str:
    return "an unknown client" if peer is None else f"{peer[0]}:{peer[1]}"


class PlantModbusServer(_LoopbackServer):
    """A plant host served as input/holding registers (see the module docstring)."""

    def __init__(
        self,
        plant: PlantOptions,
        scenario: str | ScenarioSpec,
        sample_period: float,
        *,
        setpoints: Sequence[str] | None = None,
        step: float | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        device_id: int = 1,
        lockstep: bool = False,
        speed: float = 1.0,
        dtype: RegisterType = "float32",
        max_samples: int | None = None,
        writer: str | None = None,
    ) -> None:
        super().__init__(host, port, device_id)
        if not lockstep and not (math.isfinite(speed) and speed > 0):
            raise ConfigError(f"speed must be a finite number > 0, got {speed!r}")
        self.plant_host = PlantHost(
            plant, scenario, sample_period, setpoints=setpoints, step=step, max_samples=max_samples
        )
        self.period = self.plant_host.period
        self.lockstep = lockstep
        self._lockstep = Lockstep(self.plant_host) if lockstep else None
        self.speed = speed
        self.dtype: RegisterType = dtype
        self.max_samples = max_samples
        ph = self.plant_host
        self.map = RegisterMap.build(ph.outputs, ph.manipulated, ph.disturbances, ph.setpoints, dtype)
        self._holding_entries = self.map.table("holding")
        #: the one client allowed to write U, if ``writer`` was given
        self.writer_rule = None if writer is None else WriterRule.parse(writer)
        #: the connection that holds the right to write U (the rule's, or the first writer's)
        self.writer: Peer | None = None
        self._inputs = [0] * self.map.size("input")
        self._holding = [0] * self.map.size("holding")
        self.writes: deque[tuple[int, str, float]] = deque(maxlen=100_000)  # (k, name, value) as written
        self.refusals: Counter[str] = Counter()  # refused write requests by exception name
        self.late_reads = 0  # reads refused because the scenario was served (lockstep)
        self._refused_peers: set[tuple[Peer | None, ExcCodes | str]] = set()
        self.advanced = asyncio.Event()  # set on every advance (for waiting clients in tests / CLI)
        self._ticker: asyncio.Task[None] | None = None
        self.last_request = time.monotonic()  # of the last client request (idle detection)
        self._publish()

    # -------------------------------------------------------------- plant side

    @property
    def k(self) -> int:
        """Samples advanced (also served as input register ``k``)."""
        return self.plant_host.k

    @property
    def u(self) -> Any:
        """The manipulated inputs as held by the plant."""
        return self.plant_host.u

    @property
    def time(self) -> float:
        return self.plant_host.time

    @property
    def finished(self) -> bool:
        return self.plant_host.finished

    @property
    def rejected_writes(self) -> int:
        """Write requests refused (any reason)."""
        return sum(self.refusals.values())

    def _publish(self) -> None:
        for e in self.map.table("input"):
            value: float | int = self.k if e.name == "k" else self.plant_host.value(e.name)
            self._inputs[e.address : e.end + 1] = _to_regs(value, e.type)

    def advance(self) -> None:
        """One sample: the inputs as last written and the scenario's D held over it."""
        self.plant_host.advance()
        self._advanced()

    def _advanced(self) -> None:
        self._publish()
        self.advanced.set()
        self.advanced = asyncio.Event()

    async def _tick(self) -> None:
        """Real-time mode: advance at absolute deadlines every period / speed wall seconds."""
        loop = asyncio.get_running_loop()
        interval = self.period / self.speed
        t0 = loop.time()
        while not self.finished:  # bounded by max_samples, or cancelled by close()
            await asyncio.sleep(max(0.0, t0 + (self.k + 1) * interval - loop.time()))
            self.advance()

    # -------------------------------------------------------------- Modbus side

    async def read(self, fc: int, address: int, count: int, peer: Peer | None) -> list[int] | list[bool] | ExcCodes:
        """Serve our registers: Y, D, R, R.next and k as input registers, U as holding
        registers (also the read half of a write request); the plant has no bits."""
        self.last_request = time.monotonic()
        if self.lockstep and self.finished and fc in (FC_READ_INPUT, FC_READ_HOLDING):
            return self._refuse_read_finished(peer)
        if fc == FC_READ_INPUT:
            return _registers(self._inputs, address, count)
        if fc in (FC_READ_HOLDING, FC_WRITE_REGISTER, FC_WRITE_REGISTERS, FC_READ_WRITE, FC_MASK_WRITE):
            return _registers(self._holding, address, count)
        return ExcCodes.ILLEGAL_ADDRESS

    async def write(self, fc: int, address: int, values: list[int] | list[bool], peer: Peer | None) -> ExcCodes | None:
        """Take a client's write of U (holding registers), whole or not at all."""
        self.last_request = time.monotonic()
        if fc not in (FC_WRITE_REGISTER, FC_WRITE_REGISTERS, FC_READ_WRITE, FC_MASK_WRITE):
            return ExcCodes.ILLEGAL_ADDRESS
        if isinstance(_registers(self._holding, address, len(values)), ExcCodes):
            return ExcCodes.ILLEGAL_ADDRESS
        return self._take_write(address, [int(v) for v in values], peer)

    def _refuse_read_finished(self, peer: Peer | None) -> ExcCodes:
        """A lockstep plant that has served its scenario never advances again: a read then
        answers DEVICE_FAILURE (the plant is out of service), so a controller that comes
        late fails safe at its first sample with that reason instead of controlling a
        frozen plant (logged once per client). Writes are still taken: the controller that
        ran the scenario writes its safe outputs after the last sample."""
        if (peer, "finished") not in self._refused_peers:
            self._refused_peers.add((peer, "finished"))
            log.warning(
                "read from %s refused with DEVICE_FAILURE: the scenario is served (%d samples); "
                "start a new server for another run",
                _peer_text(peer),
                self.k,
            )
        self.late_reads += 1
        return ExcCodes.DEVICE_FAILURE

    def _refuse(self, code: ExcCodes, peer: Peer | None, why: str) -> ExcCodes:
        """Count and log a refused write (a client refused for the first time: WARNING, then DEBUG)."""
        self.refusals[code.name] += 1
        first = (peer, code) not in self._refused_peers
        self._refused_peers.add((peer, code))
        log.log(
            logging.WARNING if first else logging.DEBUG,
            "write from %s refused with %s: %s",
            _peer_text(peer),
            code.name,
            why,
        )
        return code

    def _may_write(self, peer: Peer | None) -> str | None:
        """None if this connection may write U, else why not."""
        if self.writer_rule is not None:
            if self.writer_rule.matches(peer):
                return None
            return f"only {self.writer_rule} may write the outputs"
        if not self.lockstep:
            return None
        if self.writer is None:
            self.writer = peer
            log.info("writer of the outputs: %s (first client to write)", _peer_text(peer))
            return None
        if peer == self.writer:
            return None
        return f"the outputs are written by {_peer_text(self.writer)}"

    def connection_closed(self, peer: Peer) -> None:
        if self.writer_rule is None and peer == self.writer:
            self.writer = None
            log.info("writer %s disconnected; the next client to write becomes the writer", _peer_text(peer))

    def _take_write(self, address: int, values: list[int], peer: Peer | None) -> ExcCodes | None:
        """Apply one write request to U whole, or refuse all of it with an exception."""
        last = address + len(values) - 1
        touched = [e for e in self._holding_entries if e.address <= last and address <= e.end]
        for e in touched:
            if e.address < address or e.end > last:
                return self._refuse(
                    ExcCodes.ILLEGAL_ADDRESS,
                    peer,
                    f"registers {address}..{last} write part of {e.name} ({e.type} at {e.address}..{e.end}); "
                    "write all of its registers in one request",
                )
        why_not = self._may_write(peer)
        if why_not is not None:
            return self._refuse(ExcCodes.ILLEGAL_FUNCTION, peer, why_not)
        new: list[tuple[str, float]] = []
        for e in touched:
            value = _from_regs(values[e.address - address : e.end - address + 1], e.type)
            try:
                self.plant_host.check_input(e.name, value)
            except ValueError as exc:
                return self._refuse(ExcCodes.ILLEGAL_VALUE, peer, str(exc))
            new.append((e.name, value))
        self._holding[address : last + 1] = values
        for name, value in new:
            self.plant_host.set_input(name, value)
            self.writes.append((self.k, name, value))
        if self._lockstep is not None and self._lockstep.written(name for name, _ in new):
            self._advanced()
        return None

    async def start(self) -> int:
        port = await super().start()
        if not self.lockstep and self._ticker is None:
            self._ticker = asyncio.create_task(self._tick(), name="plant-modbus-ticker")
        return port

    async def stop(self) -> None:
        await super().stop()
        if self.writer_rule is None:
            self.writer = None  # every connection is gone

    async def close(self) -> None:
        """Stop the network side and the real-time ticker."""
        if self._ticker is not None:
            self._ticker.cancel()
            try:
                await self._ticker
            except asyncio.CancelledError:
                pass
            self._ticker = None
        await self.stop()


class RegisterBank(_LoopbackServer):
    """``size`` registers / bits in each of the four tables, from address 0, no plant.

    ``set_registers`` / ``set_bits`` fill the read-only tables from the server side;
    ``delay`` (seconds) postpones every answer, to exercise client timeouts. Addresses
    at or past ``size``, and register addresses listed in ``holes`` (an unmapped gap in a
    device's register list), answer with Modbus exception 2 (illegal address).
    """

    def __init__(self, size: int = 1024, *, host: str = "127.0.0.1", port: int = 0, device_id: int = 1) -> None:
        super().__init__(host, port, device_id)
        if not 1 <= size <= 65535:
            raise ConfigError("size must be 1..65535")
        self.size = size
        self.delay = 0.0
        self.requests = 0
        self.delayed_done = 0  # delayed requests whose delay is over (answered, or dropped with the server)
        self.holes: set[int] = set()
        self.tables: dict[str, list[int]] = {
            "holding": [0] * size,
            "input": [0] * size,
            "coil": [0] * ((size + 15) // 16),
            "discrete": [0] * ((size + 15) // 16),
        }
        self._fc_table = {
            1: "coil",
            5: "coil",
            15: "coil",
            2: "discrete",
            3: "holding",
            6: "holding",
            16: "holding",
            22: "holding",
            23: "holding",
            4: "input",
        }

    def set_registers(self, table: str, address: int, registers: Sequence[int]) -> None:
        self.tables[table][address : address + len(registers)] = [int(r) & 0xFFFF for r in registers]

    def set_bits(self, table: str, address: int, bits: Sequence[bool]) -> None:
        words = self.tables[table]
        for i, bit in enumerate(bits):
            a = address + i
            if bit:
                words[a // 16] |= 1 << (a % 16)
            else:
                words[a // 16] &= ~(1 << (a % 16))

    def registers(self, table: str, address: int, count: int) -> list[int]:
        return list(self.tables[table][address : address + count])

    def bits(self, table: str, address: int, count: int) -> list[bool]:
        words = self.tables[table]
        return [bool(words[(address + i) // 16] >> ((address + i) % 16) & 1) for i in range(count)]

    async def answer(self, pdu: ModbusPDU, view: _Datastore) -> ModbusPDU:
        if pdu.dev_id == self.device_id:
            self.requests += 1
            if self.delay > 0:
                try:
                    await asyncio.sleep(self.delay)
                finally:
                    self.delayed_done += 1
        return await super().answer(pdu, view)

    async def read(self, fc: int, address: int, count: int, peer: Peer | None) -> list[int] | list[bool] | ExcCodes:
        table = self._fc_table[fc]
        if address + count > self.size:
            return ExcCodes.ILLEGAL_ADDRESS
        if table in ("coil", "discrete"):
            return self.bits(table, address, count)
        if self.holes.intersection(range(address, address + count)):
            return ExcCodes.ILLEGAL_ADDRESS
        return self.registers(table, address, count)

    async def write(self, fc: int, address: int, values: list[int] | list[bool], peer: Peer | None) -> ExcCodes | None:
        table = self._fc_table[fc]
        if address + len(values) > self.size:
            return ExcCodes.ILLEGAL_ADDRESS
        if table == "coil":
            self.set_bits(table, address, [bool(v) for v in values])
            return None
        if self.holes.intersection(range(address, address + len(values))):
            return ExcCodes.ILLEGAL_ADDRESS
        self.set_registers(table, address, [int(v) for v in values])
        return None


async def _serve_bank(size: int, port: int, max_seconds: float) -> None:
    """Serve a RegisterBank until SIGTERM / SIGINT or ``max_seconds`` (benchmarks run it in
    its own process so the client's measurements do not share an event loop with it)."""
    import signal

    bank = RegisterBank(size, port=port)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    bound = await bank.start()
    print(f"register bank on 127.0.0.1:{bound}", flush=True)
    try:
        await asyncio.wait_for(stop.wait(), timeout=max_seconds)
    except TimeoutError:
        pass
    finally:
        await bank.stop()


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="serve a plain Modbus register bank on 127.0.0.1 (benchmarks)")
    parser.add_argument("--size", type=int, default=4096)
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--max-seconds", type=float, default=600.0)
    ns = parser.parse_args()
    try:
        asyncio.run(_serve_bank(ns.size, ns.port, ns.max_seconds))
    except ConfigError as exc:
        raise SystemExit(f"error: {exc}") from None
