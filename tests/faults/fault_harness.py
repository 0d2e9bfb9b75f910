"""The fault campaign's harness (issue 11), shared by tests/faults/ (CI: a quick subset) and
benchmarks/faults.py (the full table in benchmarks/results/faults.md).

One run = one driver with its real counterpart on 127.0.0.1, one clock, one fault:

* the controller runs in this process (``run_async``) with a ``Tape`` observer that keeps
  every sample's loop states, outputs and PV qualities and fires the fault's hooks at
  given samples (so a fault lands at a known sample, on any machine load);
* the counterpart is the lockstep plant server (``PlantModbusServer``, in process: its
  ``writes`` are the writes as the device received them), a ``FaultBank`` (a register
  bank that fails chosen requests, records every write and whose values the harness
  sets), a ``SilentPeer`` (accepts, reads, never answers), a ``DelayProxy`` (forwards,
  answers late), or a plant server in its own process (``ServerProcess``, killed by PID);
* ``analyse`` turns tape + server-side writes into one ``Outcome`` row: samples from the
  fault to fail-safe, what the outputs did during it, bad writes (not finite, outside the
  tag's limits, or not the held value while the loop was in fail-safe), the largest
  output step in the first samples after recovery, exit code, warnings logged.

The CAN share is tests/faults/can_faults.py (the plant node in its own process or in this
one with faults on its frames, on the same Tape / analyse / run_controller).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from pymodbus.client import ModbusBaseClient
from pymodbus.constants import ExcCodes

from edge.config import AppConfig, parse_config
from edge.runtime import RunResult, run_async
from edge.snapshot import Snapshot
from sim.modbus_server import RegisterBank

ROOT = Path(__file__).resolve().parents[2]
MODBUS_CFG = ROOT / "config" / "woodberry-modbus.yaml"
SIM_CFG = ROOT / "config" / "woodberry-sim.yaml"
PERIOD_WALL = 0.2  # s: the wall-clock campaign's sample period
SPEED = 300.0  # simulated clock: a 1 min sample every 0.2 s of wall time
TIMEOUT = 0.06  # s: the Modbus timeout (read + write 0.12 s < 0.2 s)
_F32 = ModbusBaseClient.DATATYPE.FLOAT32
_U32 = ModbusBaseClient.DATATYPE.UINT32


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def f32(value: float) -> list[int]:
    return list(ModbusBaseClient.convert_to_registers(value, _F32))


def from_f32(regs: Sequence[int]) -> float:
    return float(ModbusBaseClient.convert_from_registers(list(regs), _F32))  # type: ignore[arg-type]


# ---------------------------------------------------------------- configs


def servo_plant_yaml(path: Path) -> Path:
    """config/woodberry-sim.yaml with the servo scenario (the outputs move from the start),
    written to ``path``: the plant of every server run in its own process."""
    sim = yaml.safe_load(SIM_CFG.read_text(encoding="utf-8"))
    sim["drivers"]["plant"]["options"]["scenario"] = "servo"
    path.write_text(yaml.safe_dump(sim), encoding="utf-8")
    return path


def kill_then_restart(
    tape: Tape,
    outage: float,
    kill: Callable[[], None],
    start: Callable[[], None],
    then: Callable[[], None] = lambda: None,
) -> Callable[[], None]:
    """The "peer killed, back after ``outage`` s" fault as a Tape action: ``kill`` now (the
    fault's start), ``start`` in a thread after the outage, then ``then`` (the fault's end)."""

    def fault() -> None:
        kill()
        tape.mark("start")

        async def back() -> None:
            await asyncio.sleep(outage)
            await asyncio.to_thread(start)
            then()
            tape.mark("end")

        tape.later(back())

    return fault


def campaign_clock(data: dict[str, Any], clock: str) -> float:
    """Set a configuration's clock for the campaign: ``wall`` at 200 ms samples, or
    ``simulated`` (its 1 min samples) at 300x; no progress bar. Returns the period, s."""
    run = data["run"]
    run["progress"] = False
    if clock == "wall":
        data["sample_period"] = f"{PERIOD_WALL * 1000:g} ms"
        run.update(clock="wall", speed=None)
        return PERIOD_WALL
    run.update(clock="simulated", speed=SPEED)
    return 60.0


def campaign_tags(data: dict[str, Any], period: float, *, frozen: bool, max_failed_writes: int) -> None:
    """``max_age`` and ``frozen_after`` three samples (y1 watched for freezing if ``frozen``);
    ``max_failed_writes`` on every output."""
    for tag in data["tags"].values():
        if "max_age" in tag:
            tag["max_age"] = f"{3 * period:g} s"
        if "frozen_after" in tag:
            tag["frozen_after"] = f"{3 * period:g} s"
        if tag.get("writable"):
            tag["max_failed_writes"] = max_failed_writes
    if frozen:
        data["tags"]["y1"]["frozen_after"] = f"{3 * period:g} s"


def modbus_config(port: int, clock: str, *, frozen: bool = False, max_failed_writes: int = 3) -> AppConfig:
    """config/woodberry-modbus.yaml on ``port``: wall clock at 200 ms, or the simulated
    clock (1 min samples) at 300x; 60 ms timeout; max_age and frozen_after three samples."""
    data = modbus_config_data(port, clock, frozen=frozen, max_failed_writes=max_failed_writes)
    return parse_config(data, source=str(MODBUS_CFG))


def modbus_config_data(port: int, clock: str, *, frozen: bool = False, max_failed_writes: int = 3) -> dict[str, Any]:
    """``modbus_config`` as YAML data (for `edge run` in a subprocess: tests/faults/proc_harness.py)."""
    data = yaml.safe_load(MODBUS_CFG.read_text(encoding="utf-8"))
    opts = data["drivers"]["plant"]["options"]
    opts.update(port=port, timeout=f"{TIMEOUT * 1000:g} ms", reconnect_min="50 ms", reconnect_max="400 ms")
    period = campaign_clock(data, clock)
    campaign_tags(data, period, frozen=frozen, max_failed_writes=max_failed_writes)
    return dict(data)


def limits_of(cfg: AppConfig) -> dict[str, tuple[float, float]]:
    return {lp.out: cfg.loop_out_limits(lp) for lp in cfg.loops}


# ---------------------------------------------------------------- the tape


@dataclass
class Row:
    k: int
    mono: float  # time.monotonic() when the sample's snapshot was made
    modes: tuple[str, ...]
    outs: tuple[float, ...]
    pv_q: tuple[str, ...]
    reasons: tuple[str, ...]
    refusals: tuple[int, ...]
    inits: tuple[str, ...] = ()  # per loop: how it took its output this sample ('' if it did not)


class Tape:
    """Observer: one Row per sample; ``at[k]`` callbacks run when sample k ends."""

    def __init__(self) -> None:
        self.rows: list[Row] = []
        self.at: dict[int, Callable[[], None]] = {}
        self.every: list[Callable[[], None]] = []  # after every sample (a toy plant's step)
        self.marks: dict[str, float] = {}  # fault events, monotonic time
        self.tasks: list[asyncio.Task[Any]] = []

    def on_snapshot(self, snap: Snapshot) -> None:
        self.rows.append(
            Row(
                snap.k,
                time.monotonic(),
                tuple(lp.mode for lp in snap.loops),
                tuple(lp.out for lp in snap.loops),
                tuple(lp.pv_quality.value for lp in snap.loops),
                tuple(lp.failsafe_reason for lp in snap.loops),
                tuple(lp.write_failures for lp in snap.loops),
                tuple(lp.initialised for lp in snap.loops),
            )
        )
        for step in self.every:
            step()
        hook = self.at.pop(snap.k, None)
        if hook is not None:
            hook()

    def close(self) -> None:
        pass

    def later(self, coro: Any) -> None:
        """Run a coroutine beside the control task (a fault that needs I/O)."""
        self.tasks.append(asyncio.get_running_loop().create_task(coro))

    def mark(self, what: str) -> None:
        self.marks[what] = time.monotonic()

    def first_after(self, mono: float) -> int:
        """The first sample that ended after ``mono``."""
        return next((r.k for r in self.rows if r.mono > mono), self.rows[-1].k + 1 if self.rows else 0)


class LogTap(logging.Handler):
    """Keeps the WARNING+ lines of the edge loggers (the log a fault produced)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())

    def __enter__(self) -> LogTap:
        logging.getLogger("edge").addHandler(self)
        return self

    def __exit__(self, *exc: object) -> None:
        logging.getLogger("edge").removeHandler(self)


# ---------------------------------------------------------------- counterparts


class FaultBank(RegisterBank):
    """A register bank laid out as config/woodberry-modbus.yaml, that fails chosen requests
    (``fail[table] = n``: the next n requests on that table answer ILLEGAL_ADDRESS; on
    ``holding`` the next n writes: the readback's reads of the outputs pass) and
    records every accepted write of u1 / u2 as (monotonic time, name, value)."""

    def __init__(self, port: int) -> None:
        super().__init__(64, port=port)
        self.fail: dict[str, int] = {}
        self.writes: list[tuple[float, str, float]] = []
        self.k = 0

        self.y = [0.0, 0.0]
        self.override: dict[int, float] = {}  # input address -> a value forced by the fault
        self.frozen = False
        for address, value in ((6, 1.0), (8, -0.5), (10, 1.0), (12, -0.5)):  # r1, r2, r1_next, r2_next
            self.set_value(address, value)
        self.tick()

    def set_value(self, address: int, value: float) -> None:
        self.set_registers("input", address, f32(value))

    def tick(self) -> None:
        """One sample of a toy plant (y follows the last u with a first-order lag) and the
        counter k; values in ``override`` replace the plant's; ``frozen``: y1 stops."""
        u = [from_f32(self.registers("holding", a, 2)) for a in (0, 2)]
        self.y = [0.7 * y + 0.6 * ui for y, ui in zip(self.y, u)]
        self.k += 1
        if not self.frozen:
            self.set_value(0, self.y[0])
        self.set_value(2, self.y[1])
        self.set_registers("input", 14, list(ModbusBaseClient.convert_to_registers(self.k, _U32)))
        for address, value in self.override.items():
            self.set_value(address, value)

    def _failing(self, fc: int, writing: bool) -> bool:
        """Whether this request is one of the ``fail`` ones: the holding table's failures are
        its writes' (the outputs' readback reads it every sample too)."""
        table = self._fc_table.get(fc)
        if table is not None and self.fail.get(table, 0) > 0 and (table != "holding" or writing):
            self.fail[table] -= 1
            return True
        return False

    async def read(self, fc: int, address: int, count: int, peer: Any) -> Any:
        if fc in (3, 4) and self._failing(fc, writing=False):  # a read request (not the read-back half of a write)
            return ExcCodes.ILLEGAL_ADDRESS
        return await super().read(fc, address, count, peer)

    async def write(self, fc: int, address: int, values: Any, peer: Any) -> ExcCodes | None:
        if self._failing(fc, writing=True):
            return ExcCodes.ILLEGAL_ADDRESS
        result = await super().write(fc, address, values, peer)
        if result is None and self._fc_table.get(fc) == "holding":
            now = time.monotonic()
            for name, at in (("u1", 0), ("u2", 2)):
                if address <= at and at + 1 < address + len(values):
                    self.writes.append((now, name, from_f32(values[at - address : at - address + 2])))
        return result


class SilentPeer:
    """Accepts connections and reads what they send; never answers."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.server: asyncio.Server | None = None
        self.received = 0
        self.clients: set[asyncio.StreamWriter] = set()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.clients.add(writer)
        try:
            while data := await reader.read(4096):
                self.received += len(data)
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            writer.close()

    async def start(self) -> None:
        self.server = await asyncio.start_server(self._handle, "127.0.0.1", self.port, reuse_address=True)

    async def stop(self) -> None:
        if self.server is not None:
            self.server.close()
            for writer in list(self.clients):  # Server.close_clients() is Python 3.13+
                writer.close()
            await asyncio.wait_for(self.server.wait_closed(), 5.0)
            self.server = None


class DelayProxy:
    """Forwards TCP to ``upstream``; every answer is held ``delay`` seconds."""

    def __init__(self, port: int, upstream: int) -> None:
        self.port, self.upstream = port, upstream
        self.delay = 0.0
        self.server: asyncio.Server | None = None
        self.clients: set[asyncio.StreamWriter] = set()

    async def _pump(self, src: asyncio.StreamReader, dst: asyncio.StreamWriter, delayed: bool) -> None:
        try:
            while data := await src.read(4096):
                if delayed and self.delay > 0:
                    await asyncio.sleep(self.delay)
                dst.write(data)
                await dst.drain()
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            dst.close()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.clients.add(writer)
        try:
            up_r, up_w = await asyncio.open_connection("127.0.0.1", self.upstream)
        except OSError:
            writer.close()
            return
        await asyncio.gather(self._pump(reader, up_w, False), self._pump(up_r, writer, True))

    async def start(self) -> None:
        self.server = await asyncio.start_server(self._handle, "127.0.0.1", self.port, reuse_address=True)

    async def stop(self) -> None:
        if self.server is not None:
            self.server.close()
            for writer in list(self.clients):  # Server.close_clients() is Python 3.13+
                writer.close()
            await asyncio.wait_for(self.server.wait_closed(), 5.0)
            self.server = None


SERVE_LOGGED = """
import asyncio, json, sys, time
from collections import deque
from edge.cli import build_parser
from edge.cli_sim import build_server, _serve

class Logged(deque):  # (monotonic time, name, value): CLOCK_MONOTONIC is system-wide on Linux
    def __init__(self, path):
        super().__init__(maxlen=100000)
        self.f = open(path, "a", buffering=1)
    def append(self, item):
        super().append(item)
        self.f.write(json.dumps([time.monotonic(), item[1], item[2]]) + "\\n")

args = build_parser().parse_args(["sim", "serve", *sys.argv[2:]])
server = build_server(args)
server.writes = Logged(sys.argv[1])
sys.exit(asyncio.run(_serve(server, args)))
"""


class _PeerProcess:
    """A plant server or node in its own process, stopped by its PID."""

    proc: subprocess.Popen[str] | None = None

    def kill(self) -> None:
        if self.proc is not None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


class ServerProcess(_PeerProcess):
    """``edge sim serve --protocol modbus`` in its own process, its writes appended to a
    JSON-lines file as they arrive (the record survives SIGKILL). ``pacing``: the serve
    command's pacing arguments (lockstep by default; ``["--speed", "300"]`` for real time)."""

    def __init__(self, port: int, log: Path, config: Path = SIM_CFG, pacing: tuple[str, ...] = ("--lockstep",)) -> None:
        self.port, self.log, self.config, self.pacing = port, log, config, pacing
        self.proc: subprocess.Popen[str] | None = None

    def start(self, timeout: float = 20.0) -> None:
        cmd = [sys.executable, "-c", SERVE_LOGGED, str(self.log), "--protocol", "modbus", "--config", str(self.config)]
        cmd += ["--port", str(self.port), *self.pacing, "--idle-exit", "60"]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        deadline = time.monotonic() + timeout
        assert self.proc.stdout is not None
        while time.monotonic() < deadline:  # the ready line, bounded
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"plant server exited: rc {self.proc.wait(5)}")
            if line.startswith("serving plant"):
                return
        raise RuntimeError("plant server not ready in time")

    def writes(self) -> list[tuple[float, str, float]]:
        if not self.log.exists():
            return []
        return [tuple(json.loads(line)) for line in self.log.read_text().splitlines() if line.strip()]


# ---------------------------------------------------------------- analysis


@dataclass
class Outcome:
    driver: str
    clock: str
    fault: str
    detection: int | None  # samples from the fault's first sample to fail-safe (0: that sample)
    outputs: str  # during the fault: held / moved / nothing written / not affected
    bad_writes: int
    recovery_step: float | None  # largest |du| in the 3 samples after recovery
    normal_step: float  # largest |du| before the fault
    exit_code: int
    log: list[str] = field(default_factory=list)
    weights_lost: str = "n/a (no neural block)"
    note: str = ""
    samples: int = 0
    reasons: set[str] = field(default_factory=set)  # fail-safe reasons from the fault's sample on
    auto_during: int = 0  # loop-samples in AUTO during the fault after its fail-safe began (acted on as good)

    def row(self) -> str:
        det = "-" if self.detection is None else str(self.detection)
        rec = "-" if self.recovery_step is None else f"{self.recovery_step:.3g} (normal {self.normal_step:.3g})"
        logs = "; ".join(dict.fromkeys(_short(x) for x in self.log))[:300] or "-"
        return (
            f"| {self.driver} | {self.clock} | {self.fault} | {det} | {self.outputs} | {self.bad_writes} | {rec} "
            f"| {self.weights_lost} | {self.exit_code} | {self.note} | {logs} |"
        )


def _short(line: str) -> str:
    return line.replace("|", "/").split("\n")[0][:120]


def analyse(
    driver: str,
    clock: str,
    fault: str,
    tape: Tape,
    result: RunResult | None,
    writes: Sequence[tuple[int, str, float]],
    limits: Mapping[str, tuple[float, float]],
    fault_k: int,
    end_k: int | None,
    log: Sequence[str],
    outs: Sequence[str] = ("u1", "u2"),
    note: str = "",
) -> Outcome:
    """``writes``: (sample k, output, value) as the device received them; ``fault_k``: the
    first sample the fault could affect; ``end_k``: the first sample after it (None: to the end)."""
    rows = tape.rows
    by_k = {r.k: r for r in rows}
    fs = [r.k for r in rows if r.k >= fault_k and "FAILSAFE" in r.modes and (end_k is None or r.k < end_k + 3)]
    detection = fs[0] - fault_k if fs else None
    before = [r for r in rows if r.k < fault_k]
    normal = max((abs(a - b) for r0, r1 in zip(before, before[1:]) for a, b in zip(r1.outs, r0.outs)), default=0.0)
    index = {name: i for i, name in enumerate(outs)}

    def held_at(k: int, i: int) -> float | None:
        """Loop i's output in the sample before the fail-safe episode that holds sample k; or,
        where the loop took the device's value during the episode (after a reconnect, from
        the readback: a restarted device may hold another), the value it took then."""
        start = k
        while True:
            row = by_k.get(start)
            if row is not None and row.inits and row.inits[i].startswith("readback") and math.isfinite(row.outs[i]):
                return row.outs[i]
            if not (start - 1 in by_k and by_k[start - 1].modes[i] == "FAILSAFE"):
                break
            start -= 1
        prev = by_k.get(start - 1)
        return None if prev is None else prev.outs[i]

    during = [r for r in rows if r.k >= fault_k and (end_k is None or r.k < end_k)]
    moved = any(
        (h := held_at(r.k, i)) is not None and abs(r.outs[i] - h) > 1e-12
        for r in during
        for i, m in enumerate(r.modes)
        if m == "FAILSAFE"
    )
    wrote = any(fault_k <= w[0] < (end_k if end_k is not None else 1 << 60) for w in writes)
    if not fs:
        outputs = "not affected (AUTO)"
    elif moved:
        outputs = "moved in FAILSAFE"
    else:
        outputs = "held" if wrote else "held (nothing written)"
    bad = 0
    for k, name, value in writes:
        lo, hi = limits.get(name, (-math.inf, math.inf))
        if not math.isfinite(value) or not lo - 1e-6 <= value <= hi + 1e-6:
            bad += 1
            continue
        row = by_k.get(k)
        i = index[name]
        if row is not None and row.modes[i] == "FAILSAFE":
            h = held_at(k, i)
            if h is not None and abs(value - h) > 1e-5 * max(1.0, hi - lo):
                bad += 1
    recovery = None
    if fs:
        back = next((r.k for r in rows if r.k > fs[-1] and "FAILSAFE" not in r.modes), None)
        if back is not None:
            # per output, its values written from the last one before the recovery to the third
            # after it (a loop that did not know its device's output wrote nothing: NaN, skipped)
            steps = []
            for i in range(len(rows[0].outs)):
                before_back = [r.outs[i] for r in rows if r.k < back and math.isfinite(r.outs[i])][-1:]
                seq = before_back + [by_k[k].outs[i] for k in range(back, back + 3) if k in by_k]
                seq = [v for v in seq if math.isfinite(v)]
                steps += [abs(b - a) for a, b in zip(seq, seq[1:])]
            recovery = max(steps, default=0.0)
    exit_code = 1 if result is not None and result.never_connected else 0
    return Outcome(
        driver,
        clock,
        fault,
        detection,
        outputs,
        bad,
        recovery,
        normal,
        exit_code,
        list(log),
        note=note,
        samples=len(rows),
        reasons={x for r in rows if r.k >= fault_k for x in r.reasons if x},
        auto_during=sum(m == "AUTO" for r in during if fs and r.k > fs[0] for m in r.modes),
    )


def k_writes(tape: Tape, stamped: Sequence[tuple[float, str, float]]) -> list[tuple[int, str, float]]:
    """Server-side writes stamped with monotonic time -> the sample that wrote them (the
    first sample ending after the write)."""
    return [(tape.first_after(t), name, value) for t, name, value in stamped]


class StampedWrites(list):
    """Replaces a PlantModbusServer's ``writes``: each accepted write with its monotonic time."""

    def append(self, item: tuple[int, str, float]) -> None:
        super().append((time.monotonic(), item[1], item[2]))


async def run_controller(cfg: AppConfig, tape: Tape, samples: int) -> RunResult:
    result = await run_async(cfg, duration=samples * cfg.sample_period, observers=[tape])
    for task in tape.tasks:
        with contextlib.suppress(Exception):
            await asyncio.wait_for(task, 10.0)
    return result


# ---------------------------------------------------------------- the Modbus faults

MODBUS_FAULTS = (
    "peer down at start",
    "peer killed, back after {outage:g} s",
    "peer silent {outage:g} s",
    "peer slow 0.8x timeout",
    "peer slow 1.5x timeout",
    "exception on one read",
    "exception on one write",
    "bad value: NaN",
    "bad value: +inf",
    "bad value: out of limits",
    "bad value: frozen",
    "bad value: jump +5",
    "a second writer",
)


def _plant_server(cfg: AppConfig, port: int) -> Any:
    from drivers.simulator import SimulatorOptions
    from edge.config import driver_options, load_config
    from sim.modbus_server import PlantModbusServer

    sim = load_config(SIM_CFG)
    opts = driver_options(sim)["plant"]
    assert isinstance(opts, SimulatorOptions)
    server = PlantModbusServer(opts.plant, "servo", sim.sample_period, lockstep=True, port=port)
    server.writes = StampedWrites()  # type: ignore[assignment]
    return server


async def modbus_fault(
    fault: str, clock: str, tmp: Path, *, outage: float = 5.0, fault_at: int = 10, tail: int = 15
) -> Outcome:
    """Run one fault of MODBUS_FAULTS (its name with ``outage`` filled in) on ``clock``."""
    name = fault.format(outage=outage)
    n_out = max(3, int(round(outage / 0.2)))  # samples the timed faults last (0.2 s wall per sample)
    port = free_port()
    tape = Tape()
    K = fault_at
    fault_k: Callable[[], int] = lambda: tape.first_after(tape.marks["start"])  # noqa: E731
    end_k: Callable[[], int | None] = lambda: tape.first_after(tape.marks["end"]) if "end" in tape.marks else None  # noqa: E731
    stamped: list[tuple[float, str, float]] = []
    note = ""
    samples = K + n_out + tail
    with LogTap() as logs:
        if fault.startswith("peer down"):
            cfg = modbus_config(port, clock)
            tape.mark("start")
            tape.marks["end"] = math.inf
            result = await run_controller(cfg, tape, 10)
            return analyse("modbus", clock, name, tape, result, [], limits_of(cfg), 0, None, logs.lines)
        if fault.startswith("peer killed"):
            proc = ServerProcess(port, tmp / f"writes-{clock}.jsonl", servo_plant_yaml(tmp / "plant.yaml"))
            await asyncio.to_thread(proc.start)
            cfg = modbus_config(port, clock)
            tape.at[K] = kill_then_restart(tape, outage, proc.kill, proc.start)
            try:
                result = await run_controller(cfg, tape, samples + 10)
            finally:
                proc.stop()
            stamped = proc.writes()
            note = "restarted plant starts from its initial state"
        elif fault.startswith(("peer silent", "peer slow", "a second writer")):
            server = _plant_server(modbus_config(port, clock), 0 if "slow" in fault else port)
            upstream = await server.start()
            cfg = modbus_config(port, clock)
            silent = SilentPeer(port)
            proxy = DelayProxy(port, upstream)
            if "slow" in fault:
                await proxy.start()
            if "silent" in fault:

                async def silence() -> None:
                    await server.stop()
                    await silent.start()
                    tape.mark("start")
                    await asyncio.sleep(outage)
                    await silent.stop()
                    await server.start()
                    tape.mark("end")

                tape.at[K] = lambda: tape.later(silence())
            elif "slow" in fault:
                factor = 0.8 if "0.8x" in fault else 1.5

                def slow() -> None:
                    proxy.delay = factor * TIMEOUT
                    tape.mark("start")

                def fast() -> None:
                    proxy.delay = 0.0
                    tape.mark("end")

                tape.at[K] = slow
                tape.at[K + n_out] = fast
            else:

                async def intrude() -> None:
                    from pymodbus.client import AsyncModbusTcpClient

                    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=1)
                    await client.connect()
                    tape.mark("start")
                    try:
                        rr = await client.write_registers(0, f32(1.5), device_id=1)
                        tape.marks["answer"] = float(rr.exception_code) if rr.isError() else 0.0
                    finally:
                        client.close()
                    tape.mark("end")

                tape.at[K] = lambda: tape.later(intrude())
            try:
                result = await run_controller(cfg, tape, samples)
            finally:
                await proxy.stop()
                await silent.stop()
                await server.close()
            stamped = list(server.writes)
            if "second writer" in fault:
                code = int(tape.marks.get("answer", -1))
                refused = sum(server.refusals.values())
                note = (
                    f"intruder answered exception {ExcCodes(code).name if code > 0 else code}; server refused {refused}"
                )
                if code <= 0:
                    stamped.append((tape.marks.get("start", 0.0), "u1", math.nan))  # accepted: a bad write
        else:  # the register bank faults
            bank = FaultBank(port)
            await bank.start()
            cfg = modbus_config(port, clock, frozen="frozen" in fault)
            tape.every.append(bank.tick)
            value = {"NaN": math.nan, "+inf": math.inf, "out of limits": 50.0}

            def inject() -> None:
                tape.mark("start")
                if fault == "exception on one read":
                    bank.fail["input"] = 1
                elif fault == "exception on one write":
                    bank.fail["holding"] = 1
                elif "frozen" in fault:
                    bank.frozen = True
                elif "jump" in fault:
                    bank.override[0] = bank.y[0] + 5.0
                else:
                    bank.override[0] = value[fault.split(": ")[1]]
                for address, forced in bank.override.items():  # served from now on, not from the next tick
                    bank.set_value(address, forced)

            def clear() -> None:
                bank.override.clear()
                bank.frozen = False
                tape.mark("end")

            tape.at[K] = inject
            tape.at[K + (1 if "exception" in fault else n_out)] = clear
            try:
                result = await run_controller(cfg, tape, samples)
            finally:
                await bank.stop()
            stamped = bank.writes
            if "jump" in fault:
                note = "a jump inside the limits is a valid value: used"
    return analyse(
        "modbus",
        clock,
        name,
        tape,
        result,
        k_writes(tape, stamped),
        limits_of(cfg),
        fault_k(),
        end_k(),
        logs.lines,
        note=note,
    )
