"""The simulated plant served over Modbus TCP, plus a plain register bank for tests.

``PlantModbusServer`` serves the same plant model as the in-process simulator driver
(``sim.plant_config.PlantOptions`` + a scenario spec), so a closed loop through
Modbus can be compared with the in-process one. Register map (docs/MODBUS.md), with
``w`` = 2 registers for float32 (default) or 4 for float64, big-endian words and bytes:

* input registers from 0: the plant outputs Y, then the disturbances D, then the
  setpoints R, then the next setpoints R.next (name ``r1.next``), each ``w`` wide in
  that order, then the sample counter ``k`` (uint32, 2 registers);
* holding registers from 0: the manipulated inputs U, each ``w`` wide.

The plant advances either in scaled real time (one sample every ``period / speed``
wall seconds, the inputs held as last written) or in **lockstep**: one sample each
time the client has written every U register since the previous advance. The
advance happens before the write is acknowledged, so a client that reads after its
write is answered sees the next sample: closed-loop runs through Modbus are then
deterministic and independent of network timing.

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
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pymodbus.client.mixin import ModbusClientMixin
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from edge.errors import ConfigError
from sim.plant import FOPDTMatrix
from sim.plant_config import PlantOptions
from sim.scenarios import Scenario, parse_scenario_spec

log = logging.getLogger("edge.sim.modbus")

FC_READ_HOLDING, FC_READ_INPUT = 3, 4
FC_WRITE_REGISTER, FC_WRITE_REGISTERS, FC_READ_WRITE = 6, 16, 23
RegisterType = Literal["float32", "float64"]
_DT = ModbusClientMixin.DATATYPE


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
class MapEntry:
    """One served signal: name, table ('input' or 'holding'), first register, type."""

    name: str
    table: str
    address: int
    type: str

    @property
    def width(self) -> int:
        return {"float32": 2, "float64": 4, "uint32": 2}[self.type]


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
    return ModbusClientMixin.convert_to_registers(
        value, {"float32": _DT.FLOAT32, "float64": _DT.FLOAT64, "uint32": _DT.UINT32}[dtype]
    )


def _from_regs(regs: Sequence[int], dtype: str) -> float:
    return float(
        ModbusClientMixin.convert_from_registers(list(regs), {"float32": _DT.FLOAT32, "float64": _DT.FLOAT64}[dtype])
    )  # type: ignore[arg-type]


class _LoopbackServer:
    """Start/stop of one pymodbus TCP listener on a loopback address; remembers its port."""

    def __init__(self, host: str, port: int, device_id: int) -> None:
        self.host = check_loopback(host)
        if not 0 <= port <= 65535:
            raise ConfigError(f"port {port} is out of range 0..65535")
        if not 0 <= device_id <= 255:
            raise ConfigError(f"device id {device_id} is out of range 0..255")
        self.port = port
        self.device_id = device_id
        self._server: ModbusTcpServer | None = None

    def _device(self) -> SimDevice:
        raise NotImplementedError

    @property
    def running(self) -> bool:
        return self._server is not None

    async def start(self) -> int:
        """Listen (port 0: an ephemeral port, reused by later restarts). Returns the port."""
        if self._server is not None:
            return self.port
        server = ModbusTcpServer(self._device(), address=(self.host, self.port))
        try:
            await server.serve_forever(background=True)
        except RuntimeError as exc:
            await server.shutdown()
            raise ConfigError(f"cannot listen on {self.host}:{self.port}: {exc}") from exc
        self.port = server.transport.sockets[0].getsockname()[1]  # type: ignore[union-attr]
        self._server = server
        return self.port

    async def stop(self) -> None:
        """Stop listening and drop every client connection (the data is kept)."""
        if self._server is not None:
            server, self._server = self._server, None
            await server.shutdown()


class PlantModbusServer(_LoopbackServer):
    """A plant + scenario served as input/holding registers (see the module docstring)."""

    def __init__(
        self,
        plant: PlantOptions,
        scenario: str,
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
    ) -> None:
        super().__init__(host, port, device_id)
        if not sample_period > 0:
            raise ConfigError("sample period must be > 0")
        if not lockstep and not (math.isfinite(speed) and speed > 0):
            raise ConfigError(f"speed must be a finite number > 0, got {speed!r}")
        self.period = float(sample_period)
        step = float(step or sample_period)
        ratio = self.period / step
        if not (step > 0 and abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1):
            raise ConfigError(f"plant step {step:g} s must divide the sample period {self.period:g} s")
        self.steps_per_sample = int(round(ratio))
        self.lockstep = lockstep
        self.speed = speed
        self.dtype: RegisterType = dtype
        self.max_samples = max_samples
        outs, mvs, dists = plant.signal_names()
        sps = list(setpoints or [f"r{i + 1}" for i in range(len(outs))])
        self.names = (outs, mvs, dists, sps)
        self.map = RegisterMap.build(outs, mvs, dists, sps, dtype)
        try:
            self.plant: FOPDTMatrix = plant.build(step)
        except ValueError as exc:
            raise ConfigError(f"cannot build plant: {exc}") from exc
        self.scenario: Scenario = parse_scenario_spec(scenario, sps, dists, dt=self.period)
        self.k = 0  # samples advanced
        self.u = np.zeros(len(mvs))
        self._inputs = [0] * self.map.size("input")
        self._holding = [0] * self.map.size("holding")
        self._pending: set[int] = set()  # holding registers written since the last advance
        self.writes: deque[tuple[int, str, float]] = deque(maxlen=100_000)  # (k, name, value) as written
        self.rejected_writes = 0
        self.advanced = asyncio.Event()  # set on every advance (for waiting clients in tests / CLI)
        self._ticker: asyncio.Task[None] | None = None
        self.last_request = time.monotonic()  # of the last client request (idle detection)
        self._publish()

    # -------------------------------------------------------------- plant side

    @property
    def time(self) -> float:
        return self.k * self.period

    @property
    def finished(self) -> bool:
        return self.max_samples is not None and self.k >= self.max_samples

    def _publish(self) -> None:
        outs, _, dists, sps = self.names
        t = self.time
        y = self.plant.outputs
        d = self.scenario.disturbances(t)
        r = self.scenario.setpoints(t)
        r_next = self.scenario.setpoints(t + self.period)
        values = {
            **dict(zip(outs, y)),
            **dict(zip(dists, d)),
            **dict(zip(sps, r)),
            **{f"{s}.next": v for s, v in zip(sps, r_next)},
        }
        for e in self.map.table("input"):
            regs = _to_regs(self.k, "uint32") if e.name == "k" else _to_regs(float(values[e.name]), e.type)
            self._inputs[e.address : e.address + e.width] = regs

    def advance(self) -> None:
        """One sample: hold the last written U and the scenario's D over the period."""
        if self.finished:
            return
        for _ in range(self.steps_per_sample):
            d = self.scenario.disturbances(self.plant.time)
            self.plant.step(np.concatenate([self.u, d]))
        self.k += 1
        self._pending.clear()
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

    def _device(self) -> SimDevice:
        n_in, n_hold = max(self.map.size("input"), 1), max(self.map.size("holding"), 1)
        return SimDevice(
            id=self.device_id,
            simdata=(
                [SimData(0, count=16, values=False, datatype=DataType.BITS)],
                [SimData(0, count=16, values=False, datatype=DataType.BITS)],
                [SimData(0, count=n_hold, values=0, datatype=DataType.REGISTERS)],
                [SimData(0, count=n_in, values=0, datatype=DataType.REGISTERS)],
            ),
            action=self._action,
        )

    async def _action(
        self, fc: int, start: int, address: int, count: int, registers: list[int], values: list[int] | list[bool] | None
    ) -> ExcCodes | None:
        """pymodbus calls this on every access, before it answers: serve our registers and
        take the client's writes."""
        self.last_request = time.monotonic()
        if fc == FC_READ_INPUT and values is None:
            registers[0 : len(self._inputs)] = self._inputs
        elif fc == FC_READ_HOLDING and values is None:
            registers[0 : len(self._holding)] = self._holding
        elif fc in (FC_WRITE_REGISTER, FC_WRITE_REGISTERS, FC_READ_WRITE) and values is not None:
            return self._take_write(address, [int(v) for v in values])
        return None

    def _take_write(self, address: int, values: list[int]) -> ExcCodes | None:
        shadow = list(self._holding)
        shadow[address : address + len(values)] = values
        _, mvs, _, _ = self.names
        new_u = self.u.copy()
        touched: list[tuple[str, float]] = []
        for e in self.map.table("holding"):
            if address <= e.address + e.width - 1 and e.address <= address + len(values) - 1:
                value = _from_regs(shadow[e.address : e.address + e.width], e.type)
                if not math.isfinite(value):
                    self.rejected_writes += 1
                    log.error("refused non-finite write %s = %r", e.name, value)
                    return ExcCodes.ILLEGAL_VALUE
                new_u[mvs.index(e.name)] = value
                touched.append((e.name, value))
        self._holding = shadow
        self.u = new_u
        self._pending.update(range(address, address + len(values)))
        for name, value in touched:
            self.writes.append((self.k, name, value))
        if self.lockstep and self._pending.issuperset(range(len(self._holding))):
            self.advance()
        return None

    async def start(self) -> int:
        port = await super().start()
        if not self.lockstep and self._ticker is None:
            self._ticker = asyncio.create_task(self._tick(), name="plant-modbus-ticker")
        return port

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

    def _device(self) -> SimDevice:
        return SimDevice(
            id=self.device_id,
            simdata=(
                [SimData(0, count=self.size, values=False, datatype=DataType.BITS)],
                [SimData(0, count=self.size, values=False, datatype=DataType.BITS)],
                [SimData(0, count=self.size, values=0, datatype=DataType.REGISTERS)],
                [SimData(0, count=self.size, values=0, datatype=DataType.REGISTERS)],
            ),
            action=self._action,
        )

    async def _action(
        self, fc: int, start: int, address: int, count: int, registers: list[int], values: list[int] | list[bool] | None
    ) -> ExcCodes | None:
        self.requests += 1
        if self.delay > 0:
            await asyncio.sleep(self.delay)
        table = self._fc_table.get(fc)
        if table is None:
            return ExcCodes.ILLEGAL_FUNCTION
        if table in ("holding", "input") and self.holes.intersection(range(address, address + count)):
            return ExcCodes.ILLEGAL_ADDRESS
        store = self.tables[table]
        # serve our copy of just the requested range (bit tables: the 16-bit words holding it)
        lo = address // 16 if table in ("coil", "discrete") else address
        hi = min(lo + count, len(store))
        registers[lo:hi] = store[lo:hi]
        if values is not None:  # a write: pymodbus applies it to `registers` after we return; mirror it
            if table == "coil":
                self.set_bits(table, address, [bool(v) for v in values])
            else:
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
