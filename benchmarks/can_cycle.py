"""Benchmark: one control sample's I/O over CAN, the driver against raw python-can.

One sample = send the commands, wait until the answer of that sample has arrived, decode
it. Two workloads:

* ``woodberry``: config/woodberry.dbc against the lockstep plant node (``sim.can_node``):
  one WB_Command frame out (alive counter + CRC), five frames back (CRC checked),
  ``WB_Status.K`` last; 7 input and 2 output signals.
* ``100 signals``: a generated database of 20 messages x 5 signals (12-bit scaled): 10
  command messages out, 10 answer messages back from a responder that answers the
  10th command, the last answer carrying a sequence counter.

Each on the in-process ``virtual`` bus (the peer in this process) and across processes
over the python-can-remote bridge (the peer in a subprocess, 127.0.0.1). The raw client
does the same I/O with python-can and cantools directly (a Notifier thread and a listener
that hops to the event loop, as the driver does; encode, send, wait for the sequence
signal, decode and check), in alternating blocks in the same run; the ratio compares the
medians. Also: the periodic task's cycle (``tx: periodic`` at 10 ms and 100 ms), as the
intervals between frame arrivals at the peer.

    python benchmarks/can_cycle.py [--samples 600]      # results: benchmarks/results/can_cycle.md
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402
import cantools  # noqa: E402

from drivers.base import TagBinding  # noqa: E402
from drivers.can import CanDriver, CanOptions  # noqa: E402
from drivers.can_e2e import crc8_sae_j1850  # noqa: E402
from edge.clock import WallClock  # noqa: E402

WB_DBC = ROOT / "config" / "woodberry.dbc"
WB_IN = {
    "y1": ("WB_Measurements", "Y1"),
    "y2": ("WB_Measurements", "Y2"),
    "d": ("WB_Disturbance", "D"),
    "r1": ("WB_Setpoints", "R1"),
    "r2": ("WB_Setpoints", "R2"),
    "r1n": ("WB_SetpointsNext", "R1_Next"),
    "r2n": ("WB_SetpointsNext", "R2_Next"),
}
WB_E2E = ["WB_Measurements", "WB_Disturbance", "WB_Setpoints", "WB_SetpointsNext", "WB_Status", "WB_Command"]


# ------------------------------------------------------------------ the 100-signal database


def generated_dbc() -> str:
    """20 messages x 5 signals: Cmd0..9 from Ctrl, Ans0..9 from Dev (Ans9 has Seq),
    plus Fast (10 ms) for the periodic measurement."""
    lines = ['VERSION ""', "", "NS_ :", "", "BS_:", "", "BU_: Ctrl Dev", ""]
    for prefix, base, sender, receiver in (("Cmd", 0x400, "Ctrl", "Dev"), ("Ans", 0x500, "Dev", "Ctrl")):
        for m in range(10):
            lines.append(f"BO_ {base + m} {prefix}{m}: 8 {sender}")
            for s in range(5):
                lines.append(f' SG_ {prefix}{m}_S{s} : {s * 12}|12@1- (0.01,0) [-20.48|20.47] "" {receiver}')
            if prefix == "Ans" and m == 9:
                lines.append(f' SG_ Seq : 60|4@1+ (1,0) [0|15] "" {receiver}')
            lines.append("")
    lines += ["BO_ 1536 Fast: 8 Ctrl", ' SG_ F : 0|16@1+ (1,0) [0|65535] "" Dev', ""]
    lines += ['BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;', 'BA_DEF_DEF_ "GenMsgCycleTime" 0;']
    lines += ['BA_ "GenMsgCycleTime" BO_ 1536 10;', 'BA_ "GenMsgCycleTime" BO_ 1024 100;']
    return "\n".join(lines) + "\n"


def responder(bus: can.BusABC, dbc: str, stop: threading.Event) -> None:
    """Answer every Cmd9 with Ans0..9 (pre-encoded; Seq advances): the far end of the
    100-signal workload, in a thread of this process or of the subprocess."""
    db: Any = cantools.database.load_file(dbc)
    answers = [db.get_message_by_name(f"Ans{m}") for m in range(10)]
    payloads = [a.encode({s.name: 0.25 for s in a.signals}) for a in answers[:9]]
    seq = 0
    while not stop.is_set():
        msg = bus.recv(0.2)
        if msg is None or msg.arbitration_id != 0x409:
            continue
        seq = (seq + 1) % 16
        for a, p in zip(answers, payloads):
            bus.send(can.Message(arbitration_id=a.frame_id, data=p, is_extended_id=False))
        last = answers[9]
        bus.send(
            can.Message(
                arbitration_id=last.frame_id,
                data=last.encode({**{s.name: 0.25 for s in last.signals}, "Seq": seq}),
                is_extended_id=False,
            )
        )


def serve_responder(dbc: str) -> None:
    """Subprocess entry: the responder on a virtual channel bridged on 127.0.0.1."""
    from can_remote import RemoteServer

    channel = f"bench-{os.getpid()}"
    server = RemoteServer("127.0.0.1", 0, interface="virtual", channel=channel)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    bus = can.Bus(interface="virtual", channel=channel)
    print(f"ready ws://127.0.0.1:{server.server_port}/", flush=True)
    stop = threading.Event()
    threading.Thread(target=responder, args=(bus, dbc, stop), daemon=True).start()
    try:
        sys.stdin.read()  # until the parent closes our stdin
    finally:
        stop.set()
        server.shutdown()


# ------------------------------------------------------------------ peers


class Peer:
    """Where the other end lives: in this process on a virtual channel, or a subprocess
    behind the bridge. ``bus_kwargs`` is how a client joins it."""

    def __init__(self, kind: str, workload: str, dbc: str) -> None:
        self.kind, self.workload, self.dbc = kind, workload, dbc
        self.proc: subprocess.Popen[str] | None = None
        self.stop = threading.Event()
        self.node: Any = None
        self.bus: Any = None

    async def start(self) -> dict[str, Any]:
        if self.kind == "virtual":
            channel = f"bench-{id(self):x}"
            if self.workload == "woodberry":
                self.node = wood_berry_node(channel=channel)
                await self.node.start()
            else:
                self.bus = can.Bus(interface="virtual", channel=channel)
                threading.Thread(target=responder, args=(self.bus, self.dbc, self.stop), daemon=True).start()
            return {"interface": "virtual", "channel": channel}
        if self.workload == "woodberry":
            cmd = [sys.executable, "-m", "edge.cli", "sim", "serve", "--protocol", "can", "--lockstep", "--port", "0"]
            cmd += ["--config", str(ROOT / "config" / "woodberry-sim.yaml"), "--duration", "100000 min"]
        else:
            cmd = [sys.executable, __file__, "--responder", self.dbc]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        deadline = time.monotonic() + 30
        for line in self.proc.stdout:  # bounded: the subprocess prints 'ready' or exits
            found = re.search(r"ws://127\.0\.0\.1:\d+/", line)
            if line.startswith("ready") and found:
                return {"interface": "remote", "channel": found.group(0)}
            if time.monotonic() > deadline:
                break
        raise RuntimeError("peer did not get ready")

    async def close(self) -> None:
        self.stop.set()
        if self.node is not None:
            await self.node.close()
        if self.bus is not None:
            time.sleep(0.3)
            self.bus.shutdown()
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)


def wood_berry_node(channel: str) -> Any:
    from drivers.simulator import SimulatorOptions
    from sim.can_node import PlantCanNode
    from sim.plant_host import PlantHost

    plant = SimulatorOptions.model_validate({"scenario": "training:1"}).plant
    host = PlantHost(plant, "training:1", 60.0)
    return PlantCanNode(host, str(WB_DBC), interface="virtual", channel=channel, lockstep=True)


# ------------------------------------------------------------------ the two clients


def driver_for(
    workload: str, dbc: str, bus: dict[str, Any], tx: str = "on_write"
) -> tuple[CanDriver, list[str], dict[str, float]]:
    if workload == "woodberry":
        tags = [TagBinding(n, {"message": m, "signal": s}) for n, (m, s) in WB_IN.items()]
        tags += [
            TagBinding(n, {"message": "WB_Command", "signal": s}, True, False) for n, s in (("u1", "U1"), ("u2", "U2"))
        ]
        opts = {
            "database": str(WB_DBC),
            "e2e": {m: {"counter": "Alive", "crc": "CRC"} for m in WB_E2E},
            "sync": {"message": "WB_Status", "signal": "K"},
        }
        outputs = {"u1": 0.0, "u2": 0.0}
    else:
        tags = [
            TagBinding(f"a{m}_{s}", {"message": f"Ans{m}", "signal": f"Ans{m}_S{s}"})
            for m in range(10)
            for s in range(5)
        ]
        tags += [
            TagBinding(f"c{m}_{s}", {"message": f"Cmd{m}", "signal": f"Cmd{m}_S{s}"}, True, False)
            for m in range(10)
            for s in range(5)
        ]
        opts = {"database": dbc, "sync": {"message": "Ans9", "signal": "Seq"}}
        outputs = {t.name: 0.5 for t in tags if t.writable}
    driver = CanDriver("bench", CanOptions.model_validate({**opts, **bus, "tx": tx}), tags, WallClock(), 1.0)
    driver.configure()
    return driver, [t.name for t in tags if not t.writable], outputs


class RawClient:
    """The same sample with python-can and cantools only."""

    def __init__(self, workload: str, dbc: str, bus: dict[str, Any]) -> None:
        self.workload = workload
        db: Any = cantools.database.load_file(str(WB_DBC) if workload == "woodberry" else dbc)
        self.db = db
        self.bus = can.Bus(**bus)
        self.loop = asyncio.get_running_loop()
        self.queue: asyncio.Queue[can.Message] = asyncio.Queue()
        self.notifier = can.Notifier(self.bus, [self._on_frame], timeout=0.2)
        if workload == "woodberry":
            self.tx = [self.db.get_message_by_name("WB_Command")]
            self.seq_id, self.seq_signal = 0x300, "K"
        else:
            self.tx = [self.db.get_message_by_name(f"Cmd{m}") for m in range(10)]
            self.seq_id, self.seq_signal = 0x509, "Seq"
        self.counter = 0
        self.last_seq: float | None = None
        self.values: dict[str, float] = {}

    def _on_frame(self, msg: can.Message) -> None:
        self.loop.call_soon_threadsafe(self.queue.put_nowait, msg)

    def _crc(self, message: Any, data: dict[str, float]) -> int:
        return crc8_sae_j1850(message.encode({**data, "CRC": 0}))

    async def sample(self) -> None:
        for m in self.tx:
            if self.workload == "woodberry":
                data = {"U1": 0.0, "U2": 0.0, "Mode": 1, "Alive": self.counter}
                data["CRC"] = self._crc(m, data)
                self.counter = (self.counter + 1) % 16
            else:
                data = {s.name: 0.5 for s in m.signals}
            self.bus.send(can.Message(arbitration_id=m.frame_id, data=m.encode(data), is_extended_id=False))
        deadline = self.loop.time() + 2.0
        while True:
            msg = await asyncio.wait_for(self.queue.get(), timeout=max(0.001, deadline - self.loop.time()))
            try:
                message = self.db.get_message_by_frame_id(msg.arbitration_id)
            except KeyError:
                continue
            decoded = message.decode(msg.data, decode_choices=False)
            if "CRC" in decoded and decoded["CRC"] != self._crc(message, decoded):
                raise RuntimeError("CRC")
            self.values.update(decoded)
            if msg.arbitration_id == self.seq_id and decoded[self.seq_signal] != self.last_seq:
                self.last_seq = decoded[self.seq_signal]
                return

    def drain(self) -> None:
        """Forget frames queued while the driver had the bus (their K changes are not ours)."""
        while not self.queue.empty():
            msg = self.queue.get_nowait()
            if msg.arbitration_id == self.seq_id:
                decoded = self.db.get_message_by_frame_id(self.seq_id).decode(msg.data, decode_choices=False)
                self.last_seq = decoded[self.seq_signal]

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()


# ------------------------------------------------------------------ measurement


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, max(0, int(round(q * (len(s) - 1)))))]


async def timed(step: Callable[[], Awaitable[None]], n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        await step()
        out.append(time.perf_counter() - t0)
    return out


async def cycle(kind: str, workload: str, dbc: str, samples: int, blocks: int = 4) -> dict[str, float]:
    peer = Peer(kind, workload, dbc)
    bus = await peer.start()
    driver, inputs, outputs = driver_for(workload, dbc, bus)
    await driver.activate()
    raw = RawClient(workload, dbc, bus)
    bad = 0

    async def driver_sample() -> None:
        nonlocal bad
        await driver.write(outputs)
        readings = await driver.read(inputs)
        bad += sum(1 for r in readings.values() if not r.usable)

    try:
        await driver.read(inputs)  # first sample: wait for the peer
        await timed(driver_sample, 20)
        await timed(raw.sample, 20)
        d_times: list[float] = []
        r_times: list[float] = []
        per = max(1, samples // blocks)
        for _ in range(blocks):  # alternate, so drift and neighbours' load hit both alike
            await driver_sample()  # untimed: its read may return on the raw block's last answer
            d_times += await timed(driver_sample, per)
            await asyncio.sleep(0.05)  # let the last answers arrive, then forget them
            raw.drain()
            r_times += await timed(raw.sample, per)
            await asyncio.sleep(0.05)
    finally:
        await driver.close()
        raw.close()
        await peer.close()
    d50, r50 = statistics.median(d_times), statistics.median(r_times)
    return {
        "d50": d50,
        "d99": pct(d_times, 0.99),
        "r50": r50,
        "r99": pct(r_times, 0.99),
        "ratio": d50 / r50,
        "bad": bad,
        "n": len(d_times),
    }


async def periodic(kind: str, dbc: str, seconds: float) -> list[dict[str, float]]:
    """tx: periodic on Fast (10 ms) and Cmd0 (100 ms): intervals between arrivals at a
    raw listener (in this process; over the bridge it listens through the bridge too)."""
    peer = Peer(kind, "100", dbc)
    bus = await peer.start()
    tags = [
        TagBinding("f", {"message": "Fast", "signal": "F"}, True, False),
        TagBinding("c", {"message": "Cmd0", "signal": "Cmd0_S0"}, True, False),
    ]
    driver = CanDriver(
        "bench", CanOptions.model_validate({"database": dbc, "tx": "periodic", **bus}), tags, WallClock(), 1.0
    )
    driver.configure()
    listener = can.Bus(**bus)
    arrivals: dict[int, list[float]] = {0x600: [], 0x400: []}
    notifier = can.Notifier(
        listener, [lambda m: arrivals.get(m.arbitration_id, []).append(time.perf_counter())], timeout=0.1
    )
    await driver.activate()
    try:
        await driver.write({"f": 1.0, "c": 0.5})
        await asyncio.sleep(seconds)
        await driver.deactivate({"f": 0.0, "c": 0.0})
    finally:
        await driver.close()
        notifier.stop()
        listener.shutdown()
        await peer.close()
    out = []
    for fid, cyc in ((0x600, 0.010), (0x400, 0.100)):
        t = arrivals[fid]
        iv = [b - a for a, b in zip(t, t[1:])]
        dev = [abs(x - cyc) for x in iv]
        out.append(
            {
                "cycle": cyc,
                "n": len(iv),
                "mean": statistics.mean(iv),
                "p50": pct(dev, 0.5),
                "p99": pct(dev, 0.99),
                "max": max(dev),
            }
        )
    return out


def ms(x: float) -> str:
    return f"{x * 1000:.3f} ms"


async def main_async(args: argparse.Namespace) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        dbc = str(Path(tmp) / "bench100.dbc")
        Path(dbc).write_text(generated_dbc(), encoding="ascii")
        rows = []
        for kind in ("virtual", "bridge"):
            for workload in ("woodberry", "100"):
                r = await cycle(kind, workload, dbc, args.samples)
                rows.append((kind, workload, r))
                print(kind, workload, {k: round(v, 6) for k, v in r.items()}, flush=True)
        jitter = []
        for kind in ("virtual", "bridge"):
            for j in await periodic(kind, dbc, args.periodic_seconds):
                jitter.append((kind, j))
                print(kind, j, flush=True)
    load = os.getloadavg()
    lines = [
        "# CAN: one sample's I/O, the driver against raw python-can + cantools",
        "",
        f"Command: `python benchmarks/can_cycle.py --samples {args.samples} --periodic-seconds {args.periodic_seconds:g}`"
        " (40 warm-up samples not counted; driver and raw client in alternating blocks of the same run).",
        f"Machine: {os.cpu_count()} CPUs, {platform.platform()}, Python {platform.python_version()}, "
        f"python-can {can.__version__}, cantools {cantools.__version__}.",
        "",
        "One sample = send the commands, wait for that sample's answer (the sequence signal), decode it.",
        "woodberry: config/woodberry.dbc against the lockstep plant node: 1 frame out, 5 back, alive counter and CRC-8 on all, 7 inputs + 2 outputs.",
        "100 signals: 20 messages x 5 signals (12-bit scaled), 10 frames out, 10 back, no end-to-end signals.",
        "virtual: the peer in this process on python-can's virtual bus (its work is in the figures);",
        "bridge: the peer in another process behind python-can-remote on 127.0.0.1.",
        "",
        "| bus | workload | driver p50 | driver p99 | raw p50 | raw p99 | ratio (p50) | samples | bad readings |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for kind, workload, r in rows:
        name = "woodberry (9 signals)" if workload == "woodberry" else "100 signals, 20 messages"
        lines.append(
            f"| {kind} | {name} | {ms(r['d50'])} | {ms(r['d99'])} | {ms(r['r50'])} | {ms(r['r99'])} | {r['ratio']:.2f}x | {int(r['n'])} | {int(r['bad'])} |"
        )
    lines += [
        "",
        f"Periodic transmission (`tx: periodic`, {args.periodic_seconds:g} s): intervals between frame arrivals at a raw listener;"
        " deviation from the cycle.",
        "",
        "| bus | cycle | intervals | mean interval | deviation p50 | deviation p99 | deviation max |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for kind, j in jitter:
        lines.append(
            f"| {kind} | {ms(j['cycle'])} | {int(j['n'])} | {ms(j['mean'])} | {ms(j['p50'])} | {ms(j['p99'])} | {ms(j['max'])} |"
        )
    lines += [
        "",
        f"Load average when written: {load[0]:.2f}, {load[1]:.2f}, {load[2]:.2f} (a shared 2-CPU machine: the p99 columns carry other processes' scheduling).",
    ]
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--samples", type=int, default=600)
    parser.add_argument("--periodic-seconds", type=float, default=5.0)
    parser.add_argument("--responder", help=argparse.SUPPRESS)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "can_cycle.md"))
    args = parser.parse_args()
    if args.responder:
        serve_responder(args.responder)
        return 0
    text = asyncio.run(main_async(args))
    Path(args.out).write_text(text, encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
