"""The fault campaign's CAN share (issue 11): the CAN driver against the plant as a CAN node,
on the shared harness of fault_harness.py (``Tape``, ``analyse``, ``run_controller``).

Counterparts, all on 127.0.0.1 (python-can-remote bridges, loopback only):

* ``NodeProcess``: ``edge sim serve --protocol can --lockstep`` in its own process (down
  at start, killed by PID and restarted); ``BusTap`` then decodes the WB_Command frames the
  bus carried (the writes at the device);
* ``FaultNode``: the same ``PlantCanNode`` in this process (its bridge on an ephemeral
  port) with faults on its own frames: silent, its frames spaced out (slow), a bad CRC or
  a repeated / skipped alive counter for one sample, every lockstep answer sent late (each
  sample's frames, encoded as they were at the command, only ``late`` seconds after it:
  more than a period late, the previous command's sample arrives after the next command), values sent as given (outside the
  database's range, outside the tag's limits, a jump, frozen), the plant stalled (the node
  answers, K stops), one command corrupted on arrival. Its ``applied`` list holds every
  command the plant took (the writes at the device);
* a second writer: python-can's own ``can.player`` (an outside tool) replays one
  WB_Command frame, encoded by the database, onto the node's bus.

Two modes: ``lockstep`` (config/woodberry-can.yaml as shipped: the node advances per
command, the driver's ``sync`` waits for WB_Status.K, 80 ms) and ``real time`` (the node
advances every 0.2 s of wall time by itself, no ``sync``: a real bus, where only
``max_age`` tells a silent or slow node).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import yaml
from fault_harness import (
    PERIOD_WALL,
    ROOT,
    SIM_CFG,
    SPEED,
    LogTap,
    Outcome,
    Tape,
    _PeerProcess,
    analyse,
    campaign_clock,
    free_port,
    k_writes,
    kill_then_restart,
    limits_of,
    run_controller,
    servo_plant_yaml,
)

from drivers.can_e2e import crc8_sae_j1850
from edge.config import AppConfig, parse_config
from edge.snapshot import Snapshot
from sim.can_node import PlantCanNode
from sim.plant_host import Lockstep, PlantHost

CAN_CFG = ROOT / "config" / "woodberry-can.yaml"
WB_DBC = ROOT / "config" / "woodberry.dbc"
SYNC_TIMEOUT = 0.08  # s: the driver's sync wait (one sample's I/O fits the 200 ms period)
MAX_AGE_SAMPLES = 3  # max_age and frozen_after of the values, in samples

#: the faults; those ending "real time" run against the real-time node without sync
CAN_FAULTS = (
    "peer down at start",
    "peer killed, back after {outage:g} s",
    "peer silent {outage:g} s",
    "peer silent {outage:g} s, real time",
    "peer slow 0.8x max_age, real time",
    "peer slow 1.5x max_age, real time",
    "peer answers 1.5 samples late",
    "bad CRC on one read",
    "alive counter repeated on one read",
    "alive counter skipped on one read",
    "command refused by the node once",
    "bad value: raw out of range",
    "bad value: out of limits",
    "bad value: frozen y1",
    "bad value: K stops (plant stalled)",
    "bad value: jump +5",
    "a second writer",
    "a second writer, next counter",
    "a second writer, next counter, u1 outside the plant's limits",
)


# ---------------------------------------------------------------- configs


def can_config(url: str, clock: str, *, sync: bool = True, frozen: bool = False) -> AppConfig:
    """config/woodberry-can.yaml on the bridge at ``url``: wall clock at 200 ms or the
    simulated clock (1 min samples) at 300x; ``max_age`` (and k's ``frozen_after``) three
    samples; the outputs read back (a second writer raises the readback alarm); ``sync``
    80 ms, or none (then k, sent every 500 ms, gets five samples)."""
    return parse_config(can_config_data(url, clock, sync=sync, frozen=frozen), source=str(CAN_CFG))


def can_config_data(url: str, clock: str, *, sync: bool = True, frozen: bool = False) -> dict[str, Any]:
    """``can_config`` as YAML data (for `edge run` in a subprocess: tests/faults/proc_harness.py)."""
    data = yaml.safe_load(CAN_CFG.read_text(encoding="utf-8"))
    opts = data["drivers"]["plant"]["options"]
    opts.update(channel=url, database=str(WB_DBC), reconnect_min="0.05 s", reconnect_max="0.4 s")
    if sync:
        opts["sync"]["timeout"] = f"{SYNC_TIMEOUT * 1000:g} ms"
    else:
        del opts["sync"]
    period = campaign_clock(data, clock)
    for name, tag in data["tags"].items():
        n = MAX_AGE_SAMPLES if sync or name != "k" else 5
        if "max_age" in tag:
            tag["max_age"] = f"{n * period:g} s"
        if "frozen_after" in tag:
            tag["frozen_after"] = f"{n * period:g} s"
        if tag.get("writable"):
            tag["readback"] = True
    if frozen:
        data["tags"]["y1"]["frozen_after"] = f"{MAX_AGE_SAMPLES * period:g} s"
    return dict(data)


def _plant_host() -> PlantHost:
    """The plant of config/woodberry-sim.yaml with the servo scenario (outputs move from the start)."""
    from drivers.simulator import SimulatorOptions
    from edge.config import driver_options, load_config

    sim = load_config(SIM_CFG)
    opts = driver_options(sim)["plant"]
    assert isinstance(opts, SimulatorOptions)
    return PlantHost(opts.plant, "servo", sim.sample_period, setpoints=opts.setpoints, step=opts.step)


# ---------------------------------------------------------------- the node in its own process


class NodeProcess(_PeerProcess):
    """``edge sim serve --protocol can --lockstep`` (the plant node and its python-can-remote
    bridge) in its own process: started, waited for by its 'ready:' line, killed by PID."""

    def __init__(self, port: int = 0, config: Path = SIM_CFG) -> None:
        self.port, self.config = port, config
        self.url = ""
        self.proc: subprocess.Popen[str] | None = None

    def start(self, timeout: float = 30.0) -> None:
        cmd = [sys.executable, "-m", "edge.cli", "sim", "serve", "--protocol", "can", "--config", str(self.config)]
        cmd += ["--port", str(self.port), "--lockstep", "--idle-exit", "60"]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:  # bounded: the node prints 'ready:' or exits
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"plant node exited: rc {self.proc.wait(5)}")
            found = re.search(r"ws://127\.0\.0\.1:(\d+)/", line) if line.startswith("ready:") else None
            if found:
                self.url, self.port = found.group(0), int(found.group(1))
                return
        raise RuntimeError("plant node not ready in time")


class BusTap:
    """A second client on the node's bridge that decodes every WB_Command frame with
    cantools: the writes as the bus carried them, stamped with the monotonic clock."""

    def __init__(self) -> None:
        import cantools

        db = cantools.database.load_file(str(WB_DBC))
        assert isinstance(db, cantools.database.can.Database)
        self.command = db.get_message_by_name("WB_Command")
        self.writes: list[tuple[float, str, float]] = []
        self._bus: Any = None
        self._notifier: Any = None

    def attach(self, url: str) -> None:
        import can

        self.detach()
        self._bus = can.Bus(interface="remote", channel=url)
        self._notifier = can.Notifier(self._bus, [self._on], timeout=0.1)

    def _on(self, msg: Any) -> None:
        if msg.arbitration_id == self.command.frame_id:
            values: Any = self.command.decode(msg.data, decode_choices=False)
            now = time.monotonic()
            self.writes += [(now, "u1", float(values["U1"])), (now, "u2", float(values["U2"]))]

    def detach(self) -> None:
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
            self._notifier = None
        if self._bus is not None:
            with contextlib.suppress(Exception):
                self._bus.shutdown()
            self._bus = None


# ---------------------------------------------------------------- the node in this process, with faults


class CanTape(Tape):
    """The shared Tape, with the time each sample's read began: a fault in a node's frames
    is first visible to the first read after the node's first faulty frame."""

    def __init__(self, speed: float = 1.0) -> None:
        super().__init__()
        self.read_at: dict[int, float] = {}
        self.speed = speed  # the clock's: a sample's cycle_time is in its seconds

    def on_snapshot(self, snap: Snapshot) -> None:
        self.read_at[snap.k] = time.monotonic() - snap.health.cycle_time / self.speed
        super().on_snapshot(snap)

    def first_read_after(self, mono: float) -> int:
        return next((k for k, t in self.read_at.items() if t > mono), max(self.read_at, default=-1) + 1)


class _StallingLockstep(Lockstep):
    """Lockstep whose plant can stall: the node still answers each command, with the same sample."""

    stalled = False
    on_stall: Callable[[], None] | None = None

    def written(self, names: Iterable[str]) -> bool:
        if self.stalled:
            if self.on_stall is not None:
                self.on_stall()
            return True
        return super().written(names)


class FaultNode(PlantCanNode):
    """The plant node in this process with faults on its frames (see the module docstring).
    Faults change what the node sends from the moment they are set; ``applied`` records
    every command the plant took as (monotonic time, u1 / u2, value)."""

    def __init__(self, *, lockstep: bool = True) -> None:
        super().__init__(_plant_host(), str(WB_DBC), bridge=("127.0.0.1", 0), lockstep=lockstep, speed=SPEED)
        if lockstep:
            self.lockstep = _StallingLockstep(self.host)
            self.lockstep.on_stall = self._hit
        self.silent = False
        self.gap: float | None = None  # slow: the node's frames only every `gap` seconds
        self.late: float | None = None  # lockstep: each answer sent `late` seconds after its command, no repeats
        self._flushing = False
        self.faulty: dict[str, str] = {}  # message -> "crc" | "repeat" | "skip"
        self.forced: dict[str, float] = {}  # signal -> sent instead of the plant's value, unchecked
        self.corrupt_commands = 0  # the next n commands arrive with a wrong CRC
        self.after_command: Callable[[], None] | None = None  # called once, after the next accepted command
        self.applied: list[tuple[float, str, float]] = []
        self._gate_open = False
        self._answering = False  # in lockstep: sending the answer to a command
        self.hit: float | None = None  # monotonic time of the first frame a fault changed or withheld

    def _hit(self) -> None:
        if self.hit is None:
            self.hit = time.monotonic()

    @property
    def stalled(self) -> bool:
        return isinstance(self.lockstep, _StallingLockstep) and self.lockstep.stalled

    @stalled.setter
    def stalled(self, value: bool) -> None:
        assert isinstance(self.lockstep, _StallingLockstep)
        self.lockstep.stalled = value

    def slow(self, gap: float | None) -> None:
        """Space the node's frames ``gap`` seconds apart (None: back to normal)."""
        self.gap = gap
        if gap is not None:
            self._tasks.append(asyncio.get_running_loop().create_task(self._slow(gap)))

    async def _slow(self, gap: float) -> None:
        while self.gap == gap:
            await asyncio.sleep(gap)
            self._gate_open = True
            try:
                self.send_all()  # the latest values, late
            finally:
                self._gate_open = False

    def send_all(self) -> None:
        """With ``late``: an answer is taken as it is now (the sample, the echoed command) and
        sent ``late`` seconds later, in order; the repeats meanwhile are withheld (a slow node
        is slow in everything)."""
        if self.late is None or self._flushing:
            super().send_all()
            return
        if self._answering:
            self._hit()
            sample = [
                (codec, {s: self._value(s) for s in codec.signals if s not in (codec.counter, codec.crc)})
                for codec in self.tx
            ]
            asyncio.get_running_loop().call_later(self.late, self._send_late, sample)

    def _send_late(self, sample: list[tuple[Any, dict[str, float]]]) -> None:
        import can

        if self._bus is None:
            return
        for codec, values in sample:
            frame = can.Message(arbitration_id=codec.frame_id, data=codec.encode(values), is_extended_id=False)
            self._bus.send(frame)
            self.frames_sent += 1

    def _send(self, codec: Any) -> None:
        import can

        if self.silent or (self.gap is not None and not self._gate_open) or self._bus is None:
            if self.lockstep is None or self._answering:  # in lockstep a withheld repeat is not seen
                self._hit()
            return
        mode = self.faulty.get(codec.name)
        if mode is None and not self.forced.keys() & codec.signals.keys():
            super()._send(codec)
            return
        self._hit()
        values = {s: self.forced.get(s, self._value(s)) for s in codec.signals if s not in (codec.counter, codec.crc)}
        if mode == "repeat":  # the previous frame's counter again
            codec._next_count = (codec._next_count - 1) % codec.modulus
        elif mode == "skip":  # one counter value left out
            codec._next_count = (codec._next_count + 1) % codec.modulus
        data = bytearray(_encode_unchecked(codec, values))
        if mode == "crc":
            data[7] ^= 0x5A  # the CRC byte (WB_*: bits 56..63)
        msg = can.Message(arbitration_id=codec.frame_id, data=data, is_extended_id=codec.is_extended)
        self._bus.send(msg)
        self.frames_sent += 1

    def _on_frame(self, msg: Any) -> None:
        codec = self.rx.get(msg.arbitration_id)
        if codec is not None and msg.is_rx and self.corrupt_commands > 0:
            import can

            self.corrupt_commands -= 1
            self._hit()
            data = bytearray(msg.data)
            data[7] ^= 0x5A
            msg = can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=msg.is_extended_id)
        before = self.commands
        self._answering = True
        try:
            super()._on_frame(msg)
        finally:
            self._answering = False
        if codec is not None and self.commands > before:
            values = codec.decode(msg.data)
            now = time.monotonic()
            self.applied += [(now, "u1", values["U1"]), (now, "u2", values["U2"])]
            hook, self.after_command = self.after_command, None
            if hook is not None:
                hook()


def _encode_unchecked(codec: Any, values: dict[str, float]) -> bytes:
    """A frame with the next alive counter and a correct CRC whatever the values (cantools
    without its range check): a node that sends what its database forbids."""
    data: dict[str, float] = dict(values)
    data[codec.counter] = codec._next_count
    codec._next_count = (codec._next_count + 1) % codec.modulus
    data[codec.crc] = 0
    data[codec.crc] = crc8_sae_j1850(codec.message.encode(data, strict=False))
    return bytes(codec.message.encode(data, strict=False))


# ---------------------------------------------------------------- a second writer: can.player


class Intruder:
    """Another node on the bus: python-can's own ``can.player`` (an outside tool) in its own
    process, joined to the node's bridge, replaying a candump-style file that is a FIFO, so
    each WB_Command frame written to it (encoded by the database, valid CRC) goes on the
    bus within milliseconds of the moment the fault asks for it."""

    def __init__(self, tmp: Path) -> None:
        import cantools

        db = cantools.database.load_file(str(WB_DBC))
        assert isinstance(db, cantools.database.can.Database)
        self.msg = db.get_message_by_name("WB_Command")
        self.fifo = tmp / "intruder.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self._writer: Any = None
        self.sent: list[tuple[float, float, int]] = []  # (monotonic time, u1, counter)

    def start(self, node: FaultNode, timeout: float = 30.0) -> None:
        """Start the player and wait (bounded) until the node's bridge has it as a client."""
        assert node.url is not None and node._server is not None
        os.mkfifo(self.fifo)
        clients = len(node._server.clients)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "can.player", "-i", "remote", "-c", node.url, str(self.fifo)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT,
        )  # fmt: skip
        deadline = time.monotonic() + timeout
        while len(node._server.clients) <= clients:  # a bridge client more: the player's bus is open
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"can.player did not join the bus (rc {self.proc.poll()})")
            time.sleep(0.01)

    def send(self, u1: float, u2: float, counter: int) -> None:
        """One frame, now (blocks until the player has the FIFO open: bounded by its start)."""
        import can

        fields: dict[str, float] = {"U1": u1, "U2": u2, "Alive": counter, "Mode": 1, "CRC": 0}
        fields["CRC"] = crc8_sae_j1850(self.msg.encode(fields))
        if self._writer is None:
            self._writer = can.CanutilsLogWriter(str(self.fifo))
        frame = can.Message(
            timestamp=time.time(), arbitration_id=self.msg.frame_id, data=self.msg.encode(fields), is_extended_id=False
        )
        self._writer.on_message_received(frame)
        self._writer.file.flush()
        self.sent.append((time.monotonic(), u1, counter))

    def stop(self) -> int | None:
        """Close the FIFO (the player replays to its end and exits); its exit code."""
        if self._writer is not None:
            self._writer.stop()
            self._writer = None
        elif self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(OSError):  # never written: open it once so the player sees the end
                os.close(os.open(self.fifo, os.O_WRONLY | os.O_NONBLOCK))
        if self.proc is None:
            return None
        try:
            return self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
            return None


# ---------------------------------------------------------------- one fault


async def can_fault(
    fault: str, clock: str, tmp: Path, *, outage: float = 5.0, fault_at: int = 10, tail: int = 15
) -> Outcome:
    """Run one fault of CAN_FAULTS (its name with ``outage`` filled in) on ``clock``."""
    name = fault.format(outage=outage)
    if fault.startswith(("peer down", "peer killed")):
        return await _process_fault(fault, name, clock, tmp, outage=outage, fault_at=fault_at, tail=tail)
    return await _node_fault(fault, name, clock, tmp, outage=outage, fault_at=fault_at, tail=tail)


async def _process_fault(
    fault: str, name: str, clock: str, tmp: Path, *, outage: float, fault_at: int, tail: int
) -> Outcome:
    """Down at start, or killed by PID and restarted: the node in its own process."""
    n_out = max(3, int(round(outage / PERIOD_WALL)))
    tape = Tape()
    tap = BusTap()
    with LogTap() as logs:
        if fault.startswith("peer down"):
            cfg = can_config(f"ws://127.0.0.1:{free_port()}/", clock)
            result = await run_controller(cfg, tape, 10)
            return analyse("can", clock, name, tape, result, [], limits_of(cfg), 0, None, logs.lines)
        node = NodeProcess(config=servo_plant_yaml(tmp / "plant.yaml"))
        await asyncio.to_thread(node.start)
        cfg = can_config(node.url, clock)
        tap.attach(node.url)

        def kill() -> None:
            tap.detach()
            node.kill()

        tape.at[fault_at] = kill_then_restart(tape, outage, kill, node.start, lambda: tap.attach(node.url))
        try:
            result = await run_controller(cfg, tape, fault_at + n_out + tail + 10)
        finally:
            tap.detach()
            node.stop()
    fault_k = tape.first_after(tape.marks["start"])
    end_k = tape.first_after(tape.marks["end"]) if "end" in tape.marks else None
    return analyse(
        "can",
        clock,
        name,
        tape,
        result,
        k_writes(tape, tap.writes),
        limits_of(cfg),
        fault_k,
        end_k,
        logs.lines,
        note="writes seen on the bus by a second client; restarted plant starts from its initial state",
    )


async def _node_fault(
    fault: str, name: str, clock: str, tmp: Path, *, outage: float, fault_at: int, tail: int
) -> Outcome:
    """Every other fault: the FaultNode in this process."""
    real_time = fault.endswith("real time")
    n_out = max(3, int(round(outage / PERIOD_WALL)))  # samples a timed fault lasts
    one = "one read" in fault or "once" in fault
    node = FaultNode(lockstep=not real_time)
    await node.start()
    assert node.url is not None
    period = PERIOD_WALL if clock == "wall" else 60.0
    cfg = can_config(node.url, clock, sync=not real_time, frozen="frozen y1" in fault)
    max_age_wall = MAX_AGE_SAMPLES * PERIOD_WALL  # 0.6 s of wall time on either clock
    tape = CanTape(1.0 if clock == "wall" else SPEED)
    K = fault_at
    intruder = Intruder(tmp) if fault.startswith("a second writer") else None
    u_intruder = 4.0 if "outside" in fault else 1.234  # the plant's u1 limits are [-1.95, 1.95]

    def intrude(counter: int) -> None:
        async def send() -> None:
            assert intruder is not None
            await asyncio.wait_for(asyncio.to_thread(intruder.send, u_intruder, 0.0, counter), 20.0)
            tape.mark("end")

        tape.later(send())

    def inject() -> None:
        tape.mark("start")
        seq = next(iter(node._alive.values()))  # WB_Command's counter as the node accepts it
        if fault.startswith("peer silent"):
            node.silent = True
        elif fault.startswith("peer answers"):
            node.late = 1.5 * PERIOD_WALL
        elif fault.startswith("peer slow"):
            node.slow((0.8 if "0.8x" in fault else 1.5) * max_age_wall)
        elif fault.startswith("bad CRC"):
            node.faulty["WB_Measurements"] = "crc"
        elif fault.startswith("alive counter"):
            node.faulty["WB_Measurements"] = "repeat" if "repeated" in fault else "skip"
        elif fault.startswith("command refused"):
            node.corrupt_commands = 1
        elif "raw out of range" in fault:
            node.forced["Y1"] = 83.0  # the 24-bit signal holds +-83.9; the database says [-80, 80]
        elif "out of limits" in fault:
            node.forced["Y1"] = 50.0  # inside the database's range, outside the tag's [-20, 20]
        elif "frozen y1" in fault:
            node.forced["Y1"] = node.host.value("y1")
        elif "K stops" in fault:
            node.stalled = True
        elif "jump" in fault:
            node.forced["Y1"] = node.host.value("y1") + 5.0
        elif "next counter" in fault:  # right after the controller's next command: its successor
            node.after_command = lambda: intrude(((seq.last or 0) + 1) % seq.modulus)
        elif intruder is not None:  # well out of the controller's sequence
            intrude(((seq.last or 0) + 8) % seq.modulus)

    def clear() -> None:
        node.silent = False
        node.slow(None)
        node.late = None
        node.faulty.clear()
        node.forced.clear()
        if node.lockstep is not None:
            node.stalled = False
        tape.mark("end")

    tape.at[K] = inject
    if intruder is None:
        tape.at[K + (1 if one else n_out)] = clear
    rc: int | None = None
    with LogTap() as logs:
        try:
            if intruder is not None:
                await asyncio.to_thread(intruder.start, node)
            result = await run_controller(cfg, tape, K + n_out + tail)
        finally:
            if intruder is not None:
                rc = await asyncio.to_thread(intruder.stop)
            await node.close()
    writes = list(node.applied)
    notes: list[str] = []
    counters = result.drivers.get("plant", {})
    if intruder is not None:  # the intruder's command, if the plant took it, is a bad write
        took = [w for w in writes if w[1] == "u1" and abs(w[2] - u_intruder) < 1e-4]
        writes = [w for w in writes if w not in took] + [(t, n, math.nan) for t, n, _ in took]
        how = "its successor" if "next counter" in fault else "out of sequence"
        notes.append(
            f"can.player (rc {rc}) sent u1 = {u_intruder:g}, alive counter {how}: "
            f"{'TAKEN by the plant' if took else 'refused by the node'}; "
            f"controller: {counters.get('foreign_frames', '?')} foreign frame(s)"
        )
    if "raw out of range" in fault:
        notes.append("no NaN/invalid encoding on this bus: the database has no float signal")
    if "jump" in fault:
        notes.append("a jump inside the limits is a valid value: used")
    if fault.startswith("command refused"):
        notes.append("CAN has no application-level acknowledgment: only the missing answer (sync) shows it")
    if real_time:
        notes.append(f"real-time node, no sync; max_age {MAX_AGE_SAMPLES * period:g} s")
    if counters.get("sync_timeouts"):
        notes.append(f"{counters['sync_timeouts']} sync timeouts")
    if counters.get("late_samples"):
        notes.append(f"{counters['late_samples']} late samples")
    hit = node.hit if intruder is None else (intruder.sent[0][0] if intruder.sent else None)
    fault_k = tape.first_read_after(hit) if hit is not None else K + 1
    end_k = tape.first_after(tape.marks["end"]) if "end" in tape.marks else None
    if end_k is not None and end_k <= fault_k:  # a one-sample fault seen after it was cleared (lockstep)
        end_k = fault_k + 1
    return analyse(
        "can",
        clock,
        name,
        tape,
        result,
        k_writes(tape, writes),
        limits_of(cfg),
        fault_k,
        end_k,
        logs.lines,
        note="; ".join(notes),
    )
