"""Benchmark: one Modbus control cycle over loopback (read all inputs, write all outputs),
the driver against a raw pymodbus client doing the same requests, in the same run.

The server is a pymodbus register bank in another process on 127.0.0.1, so the clients'
measurements do not share an event loop with it. For N tags: N/2 float32 inputs (input
registers) and N/2 float32 outputs (holding registers), contiguous ("packed", as a
sensible register map is) or spaced wider than ``max_gap`` ("scattered", one request
per tag: the worst case).

Three clients, each on its own connection to the same server, take turns cycle by cycle
(the one that goes first rotating) so that load on the machine hits all three alike:

* driver: ``ModbusDriver.read`` of the inputs + ``ModbusDriver.write`` of the outputs
  (wall clock), i.e. everything the runtime pays for;
* raw: ``AsyncModbusTcpClient`` sending the very same requests (the driver's own plan:
  same start addresses and counts), registers in, registers out, nothing decoded;
* raw+codec: the same, plus pymodbus's ``convert_from_registers`` / ``convert_to_registers``
  on each request's floats (one call per request): the least a client that delivers floats
  must do.

The goal (issue 11): the driver <= 1.2x raw+codec, the fair baseline (the driver must deliver
floats); the ratio to raw is recorded too. Machine noise: the clients alternate cycle by
cycle, so a burst hits all three; ``--repeats`` repetitions of the whole set of
configurations (each: warm-up, then ``--cycles`` timed cycles per client) give one ratio
each (median / median, within the repetition); the table reports the median of the
repetitions with their range, and the CPU that other work used meanwhile. ``--before REV``
adds the driver as it was at git revision REV as a fourth client in the same rounds, so that
before and after are measured under the same load.
Results: benchmarks/results/modbus_cycle.md.

    python benchmarks/modbus_cycle.py [--cycles 500] [--warmup 50] [--repeats 5] [--before REV]
                                      [--configs 10p,100p,1000p,10s,100s]
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymodbus.client import AsyncModbusTcpClient, ModbusBaseClient  # noqa: E402

from drivers.base import Quality, TagBinding  # noqa: E402
from drivers.modbus import ModbusDriver, ModbusOptions  # noqa: E402
from drivers.modbus_map import ModbusAddress, plan_reads, plan_writes  # noqa: E402
from edge.clock import WallClock  # noqa: E402

F32 = ModbusBaseClient.DATATYPE.FLOAT32
GOAL = 1.2  # issue 11: the driver <= 1.2x the raw client with float conversion
CONFIGS = [(10, "packed"), (100, "packed"), (1000, "packed"), (10, "scattered"), (100, "scattered")]


def tags_for(n: int, layout: str) -> list[TagBinding]:
    half = n // 2
    step = 2 if layout == "packed" else 2 + 20  # scattered: gaps of 20 > max_gap 8
    ins = [
        TagBinding(f"y{i}", ModbusAddress(table="input", address=i * step, type="float32"), False) for i in range(half)
    ]
    outs = [
        TagBinding(f"u{i}", ModbusAddress(table="holding", address=i * step, type="float32"), True) for i in range(half)
    ]
    return ins + outs


def percentile(sorted_values: list[float], q: float) -> float:
    i = min(len(sorted_values) - 1, max(0, int(round(q * (len(sorted_values) - 1)))))
    return sorted_values[i]


def raw_cycles(
    client: AsyncModbusTcpClient, tags: list[TagBinding], opts: ModbusOptions
) -> tuple[Callable[[], Awaitable[int]], Callable[[], Awaitable[int]]]:
    """The raw clients' cycles: the driver's own request plan, sent with plain pymodbus calls."""
    reads = [
        (b.start, b.count)
        for b in plan_reads(((t.name, t.address) for t in tags if not t.writable), opts.device_id, opts.max_gap)
    ]
    writes = [(b.start, b.count) for b in plan_writes(((t.name, t.address) for t in tags if t.writable), 1)]
    dev = opts.device_id
    payloads = [ModbusBaseClient.convert_to_registers([0.25] * (count // 2), F32) for _, count in writes]

    async def raw() -> int:
        bad = 0
        for start, count in reads:
            bad += (await client.read_input_registers(start, count=count, device_id=dev)).isError()
        for (start, _), regs in zip(writes, payloads):
            bad += (await client.write_registers(start, regs, device_id=dev)).isError()
        return bad

    async def raw_codec() -> int:
        bad = 0
        for start, count in reads:
            response = await client.read_input_registers(start, count=count, device_id=dev)
            bad += response.isError()
            ModbusBaseClient.convert_from_registers(response.registers, F32)
        for start, count in writes:
            regs = ModbusBaseClient.convert_to_registers([0.25] * (count // 2), F32)
            bad += (await client.write_registers(start, regs, device_id=dev)).isError()
        return bad

    return raw, raw_codec


def driver_at(rev: str) -> tuple[type[ModbusDriver], type[ModbusOptions]]:
    """The driver as it was at git revision ``rev``: its drivers/base.py, modbus_map.py and
    modbus.py taken with ``git show`` into a scratch package, so that the same run measures
    before and after under the same load (``--before``)."""
    pkg = "drivers_at_" + re.sub(r"\W", "_", rev)
    scratch = Path(tempfile.mkdtemp(prefix="modbus_cycle_")) / pkg
    scratch.mkdir()
    (scratch / "__init__.py").write_text("", encoding="utf-8")
    for name in ("base", "modbus_map", "modbus"):
        source = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{rev}:drivers/{name}.py"], capture_output=True, text=True, check=True
        ).stdout
        source = re.sub(r"\bdrivers\.(base|modbus_map)\b", rf"{pkg}.\1", source)
        (scratch / f"{name}.py").write_text(source, encoding="utf-8")
    sys.path.insert(0, str(scratch.parent))
    module = importlib.import_module(f"{pkg}.modbus")
    return module.ModbusDriver, module.ModbusOptions


async def measure(
    port: int, n: int, layout: str, cycles: int, warmup: int, drivers: dict[str, tuple[type[ModbusDriver], Any]]
) -> dict[str, dict[str, float]]:
    """One repetition of one configuration: the clients take turns for ``warmup + cycles``
    rounds; per client the median and p99 of the timed cycles (ms) and the failures."""
    tags = tags_for(n, layout)
    inputs = [t.name for t in tags if not t.writable]
    outputs = {t.name: 0.25 for t in tags if t.writable}
    clients: dict[str, Callable[[], Awaitable[int]]] = {}
    opened: list[ModbusDriver] = []

    def driver_cycle(driver: ModbusDriver) -> Callable[[], Awaitable[int]]:
        async def cycle() -> int:
            readings = await driver.read(inputs)
            results = await driver.write(outputs)
            # Quality is a str enum: compared by value, so that an earlier revision's enum counts too
            return sum(r.quality != Quality.GOOD.value for r in readings.values()) + sum(
                not r.accepted for r in results.values()
            )

        return cycle

    for name, (cls, options_model) in drivers.items():
        opts = options_model.model_validate({"host": "127.0.0.1", "port": port, "timeout": "2 s"})
        driver = cls("bench", opts, tags, WallClock(), 1.0)
        driver.configure()
        await driver.activate()
        opened.append(driver)
        clients[name] = driver_cycle(driver)
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0, reconnect_delay=0)
    if not await client.connect():
        raise SystemExit(f"raw client: no connection to 127.0.0.1:{port}")
    clients["raw"], clients["raw+codec"] = raw_cycles(client, tags, opened[0].options)
    times: dict[str, list[float]] = {name: [] for name in clients}
    bad = dict.fromkeys(clients, 0)
    try:
        names = list(clients)
        for k in range(warmup + cycles):  # bounded by count; each cycle bounded by the timeouts
            # each client goes first in turn: whatever the server still does after the previous
            # answer is paid by all alike
            turn = k % len(names)
            for name in names[turn:] + names[:turn]:
                t0 = time.perf_counter_ns()
                failures = await clients[name]()
                dt = (time.perf_counter_ns() - t0) / 1e6
                if k >= warmup:
                    times[name].append(dt)
                    bad[name] += failures
        requests = opened[0].health().counters["requests"] / (warmup + cycles)
    finally:
        for driver in opened:
            await driver.close()
        client.close()
    out: dict[str, dict[str, float]] = {}
    for name, values in times.items():
        values.sort()
        out[name] = {"median": statistics.median(values), "p99": percentile(values, 0.99), "bad": bad[name]}
    out["driver"]["requests"] = requests
    return out


class CpuMeter:
    """The machine's CPU use over an interval (Linux /proc), split into this benchmark's two
    processes (client and server) and everything else: the load other work put beside it."""

    def __init__(self, server_pid: int) -> None:
        self.server_pid = server_pid
        self._start = self._sample()

    @staticmethod
    def _machine() -> tuple[float, float]:
        """(busy, total) jiffies of all CPUs since boot."""
        with open("/proc/stat", encoding="ascii") as f:
            fields = [float(x) for x in f.readline().split()[1:]]
        idle = fields[3] + fields[4]  # idle + iowait
        return sum(fields) - idle, sum(fields)

    def _ours(self) -> float:
        """Jiffies used so far by this process and the server process."""
        ticks = os.sysconf("SC_CLK_TCK")
        with open(f"/proc/{self.server_pid}/stat", encoding="ascii") as f:
            server = f.read().rsplit(")", 1)[1].split()
        mine = os.times()
        return (mine.user + mine.system) * ticks + float(server[11]) + float(server[12])  # utime, stime

    def _sample(self) -> tuple[float, float, float] | None:
        try:
            return (*self._machine(), self._ours())
        except (OSError, ValueError, IndexError):
            return None  # not Linux: the load average alone is reported

    def share(self) -> tuple[float, float] | None:
        """(CPUs busy with this benchmark, CPUs busy with everything else) since the start,
        in CPUs (0..os.cpu_count())."""
        end = self._sample()
        if self._start is None or end is None:
            return None
        busy, total, ours = (b - a for a, b in zip(self._start, end))
        if total <= 0:
            return None
        cpus = os.cpu_count() or 1
        return ours / total * cpus, max(0.0, busy - ours) / total * cpus


Result = dict[str, dict[str, float]]


def summarize(reps: list[Result]) -> dict[str, float]:
    """Medians over the repetitions: each client's median cycle, the driver's p99 (median of the
    repetitions' p99), and each driver's ratio to each raw client (median, min, max of the
    repetitions' ratios; each ratio is taken within one repetition, from interleaved cycles)."""
    med = statistics.median
    out = {f"{name} median": med(r[name]["median"] for r in reps) for name in reps[0]}
    out["driver p99"] = med(r["driver"]["p99"] for r in reps)
    for drv in [name for name in reps[0] if name.startswith("driver")]:
        for base in ("raw", "raw+codec"):
            ratios = [r[drv]["median"] / r[base]["median"] for r in reps]
            key = f"{drv} / {base}"
            out[key], out[f"{key} min"], out[f"{key} max"] = med(ratios), min(ratios), max(ratios)
    out["requests"] = reps[0]["driver"]["requests"]
    out["bad"] = sum(r[name]["bad"] for r in reps for name in r)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cycles", type=int, default=500, help="timed cycles per client per repetition")
    parser.add_argument("--warmup", type=int, default=50, help="untimed cycles per client per repetition")
    parser.add_argument("--repeats", type=int, default=5, help="repetitions of the whole set of configurations")
    parser.add_argument("--before", metavar="REV", help="also measure the driver as it was at this git revision")
    parser.add_argument(
        "--configs",
        default=",".join(f"{n}{layout[0]}" for n, layout in CONFIGS),
        help="which configurations, e.g. 10p,100p (p: packed, s: scattered); default: all",
    )
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "modbus_cycle.md")
    args = parser.parse_args()
    if args.cycles < 1 or args.warmup < 0 or args.repeats < 1:
        parser.error("--cycles and --repeats must be >= 1, --warmup >= 0")
    names = {f"{n}{layout[0]}": (n, layout) for n, layout in CONFIGS}
    unknown = [c for c in args.configs.split(",") if c not in names]
    if unknown:
        parser.error(f"--configs: unknown {', '.join(unknown)} (choose from {', '.join(names)})")
    configs = [names[c] for c in args.configs.split(",")]
    drivers: dict[str, tuple[type[ModbusDriver], Any]] = {"driver": (ModbusDriver, ModbusOptions)}
    if args.before:
        try:
            drivers[f"driver@{args.before}"] = driver_at(args.before)
        except subprocess.CalledProcessError as exc:
            parser.error(f"--before {args.before}: {exc.stderr.strip() or exc}")
    server = subprocess.Popen(
        [sys.executable, "-m", "sim.modbus_server", "--size", "30000", "--max-seconds", "3600"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    reps: dict[tuple[int, str], list[Result]] = {config: [] for config in configs}
    try:
        line = server.stdout.readline() if server.stdout else ""  # the "ready" line, printed once listening
        if "127.0.0.1:" not in line:
            raise SystemExit(f"register bank did not start: {line!r}")
        port = int(line.rsplit(":", 1)[1])
        load = {"start": os.getloadavg()}
        meter = CpuMeter(server.pid)
        # repetitions of the whole set, so that a burst of load from elsewhere lands in one
        # repetition of every configuration rather than in all repetitions of one
        for rep in range(args.repeats):
            for n, layout in configs:
                r = asyncio.run(measure(port, n, layout, args.cycles, args.warmup, drivers))
                reps[(n, layout)].append(r)
                codec = r["raw+codec"]["median"]
                print(
                    f"rep {rep + 1}/{args.repeats} {n:5d} tags {layout:9s}: "
                    + ", ".join(f"{name} {v['median']:.3f} ms" for name, v in r.items())
                    + "; / raw+codec: "
                    + ", ".join(f"{name} {r[name]['median'] / codec:.2f}x" for name in drivers),
                    flush=True,
                )
        cpu = meter.share()
        load["end"] = os.getloadavg()
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(timeout=10)
    rows = [(n, layout, summarize(reps[(n, layout)])) for n, layout in configs]
    for n, layout, s in rows:
        print(
            f"{n:5d} tags {layout:9s}: driver {s['driver median']:.3f} ms; ratio to raw {s['driver / raw']:.2f}x, "
            f"to raw+codec {s['driver / raw+codec']:.2f}x (goal <= {GOAL}x)"
        )
    write_results(rows, args, load, cpu)


def ratio(s: dict[str, float], key: str) -> str:
    return f"{s[key]:.2f}x ({s[key + ' min']:.2f}-{s[key + ' max']:.2f})"


def write_results(
    rows: list[tuple[int, str, dict[str, float]]],
    args: argparse.Namespace,
    load: dict[str, tuple[float, float, float]],
    cpu: tuple[float, float] | None,
) -> None:
    import pymodbus

    before = f"driver@{args.before}" if args.before else None
    command = (
        f"python benchmarks/modbus_cycle.py --cycles {args.cycles} --warmup {args.warmup} --repeats {args.repeats}"
    )
    if before:
        command += f" --before {args.before}"
    if args.configs != ",".join(f"{n}{layout[0]}" for n, layout in CONFIGS):
        command += f" --configs {args.configs}"
    lines = [
        "# Modbus TCP cycle over loopback: the driver against a raw pymodbus client, same run",
        "",
        f"Command: `{command}`.",
        f"Machine: {os.cpu_count()} CPUs (shared), {platform.platform()}, Python {platform.python_version()}, "
        f"pymodbus {pymodbus.__version__}. Server: pymodbus register bank in a separate process on 127.0.0.1.",
        "",
        "One cycle = read all inputs + write all outputs. N tags = N/2 float32 inputs (input registers) +",
        "N/2 float32 outputs (holding registers). packed: contiguous (merged into requests of <= 124 / 122",
        "registers); scattered: 20 unused registers between tags (> max_gap 8), one request per tag.",
        "The clients take turns cycle by cycle on their own connections to the same server (the one",
        "going first rotating); raw sends the driver's own request plan with plain pymodbus calls and",
        "decodes nothing; raw+codec also converts the floats with pymodbus's convert_from_registers /",
        "convert_to_registers (one call per request). The goal (issue 11) is measured against",
        "**raw+codec**: the driver must deliver floats, so a client that does not decode them is not doing",
        f"the same work. Goal: driver <= {GOAL}x raw+codec (median).",
    ]
    if before:
        lines += [
            f"`{before}` is the driver as it was at that revision (drivers/base.py, modbus_map.py, modbus.py",
            "from git), measured in the same rounds: before and after under the same load.",
        ]
    lines += [
        "",
        f"Each of {args.repeats} repetitions runs every configuration ({args.warmup} warm-up + {args.cycles} timed "
        "cycles per client); a ratio is taken",
        "within one repetition (median / median of interleaved cycles); the table gives the median of the",
        "repetitions and, in brackets, the lowest and highest repetition.",
        "",
    ]
    head = "| tags | layout | requests | driver median | driver p99 | raw median | raw+codec median "
    head += "| driver / raw | driver / raw+codec | goal |"
    rule = "|---:|---|---:|---:|---:|---:|---:|---:|---:|---|"
    if before:
        head += f" {before} median | {before} / raw | {before} / raw+codec |"
        rule += "---:|---:|---:|"
    lines += [head + " bad |", rule + "---:|"]
    for n, layout, s in rows:
        row = (
            f"| {n} | {layout} | {s['requests']:.0f} | {s['driver median']:.3f} ms | {s['driver p99']:.3f} ms | "
            f"{s['raw median']:.3f} ms | {s['raw+codec median']:.3f} ms | {ratio(s, 'driver / raw')} | "
            f"{ratio(s, 'driver / raw+codec')} | {'met' if s['driver / raw+codec'] <= GOAL else 'missed'} |"
        )
        if before:
            row += (
                f" {s[before + ' median']:.3f} ms | {ratio(s, before + ' / raw')} | "
                f"{ratio(s, before + ' / raw+codec')} |"
            )
        lines.append(row + f" {s['bad']:.0f} |")
    avg = ", ".join(f"{x:.2f}" for x in load["start"]), ", ".join(f"{x:.2f}" for x in load["end"])
    load_text = f"Load average (1, 5, 15 min) at the start: {avg[0]}; at the end: {avg[1]}."
    if cpu is not None:
        load_text += (
            f" CPU use during the run: this benchmark (client + server) {cpu[0]:.2f} CPUs, other work on the "
            f"machine {cpu[1]:.2f} CPUs, of {os.cpu_count()}."
        )
    lines += [
        "",
        load_text,
        "On this shared machine the p99 column is dominated by other processes' scheduling; the",
        "medians and their ratios (taken from interleaved cycles) are the stable figures.",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
