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

Per configuration: warm-up cycles, then ``--cycles`` timed cycles per client; median and
p99 of each, and the driver's ratio to each raw client (median / median, p99 / p99).
Results: benchmarks/results/modbus_cycle.md.

    python benchmarks/modbus_cycle.py [--cycles 2000] [--warmup 100]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymodbus.client import AsyncModbusTcpClient  # noqa: E402
from pymodbus.client.mixin import ModbusClientMixin  # noqa: E402

from drivers.base import Quality, TagBinding  # noqa: E402
from drivers.modbus import ModbusDriver, ModbusOptions  # noqa: E402
from drivers.modbus_map import ModbusAddress, plan_reads, plan_writes  # noqa: E402
from edge.clock import WallClock  # noqa: E402

F32 = ModbusClientMixin.DATATYPE.FLOAT32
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
    payloads = [ModbusClientMixin.convert_to_registers([0.25] * (count // 2), F32) for _, count in writes]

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
            ModbusClientMixin.convert_from_registers(response.registers, F32)
        for start, count in writes:
            regs = ModbusClientMixin.convert_to_registers([0.25] * (count // 2), F32)
            bad += (await client.write_registers(start, regs, device_id=dev)).isError()
        return bad

    return raw, raw_codec


async def measure(port: int, n: int, layout: str, cycles: int, warmup: int) -> dict[str, dict[str, float]]:
    tags = tags_for(n, layout)
    opts = ModbusOptions.model_validate({"host": "127.0.0.1", "port": port, "timeout": "2 s"})
    driver = ModbusDriver("bench", opts, tags, WallClock(), 1.0)
    driver.configure()
    await driver.activate()
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0, reconnect_delay=0)
    if not await client.connect():
        raise SystemExit(f"raw client: no connection to 127.0.0.1:{port}")
    inputs = [t.name for t in tags if not t.writable]
    outputs = {t.name: 0.25 for t in tags if t.writable}

    async def driver_cycle() -> int:
        readings = await driver.read(inputs)
        results = await driver.write(outputs)
        return sum(r.quality is not Quality.GOOD for r in readings.values()) + sum(
            not r.accepted for r in results.values()
        )

    raw, raw_codec = raw_cycles(client, tags, opts)
    clients: dict[str, Callable[[], Awaitable[int]]] = {"driver": driver_cycle, "raw": raw, "raw+codec": raw_codec}
    times: dict[str, list[float]] = {name: [] for name in clients}
    bad = dict.fromkeys(clients, 0)
    try:
        names = list(clients)
        for k in range(warmup + cycles):  # bounded by count; each cycle bounded by the timeouts
            # each client goes first in every third round: whatever the server still does after
            # the previous answer is paid by all three alike
            for name in names[k % 3 :] + names[: k % 3]:
                t0 = time.perf_counter_ns()
                failures = await clients[name]()
                dt = (time.perf_counter_ns() - t0) / 1e6
                if k >= warmup:
                    times[name].append(dt)
                    bad[name] += failures
        requests = driver.health().counters["requests"] / (warmup + cycles)
    finally:
        await driver.close()
        client.close()
    out: dict[str, dict[str, float]] = {}
    for name, values in times.items():
        values.sort()
        out[name] = {"median": statistics.median(values), "p99": percentile(values, 0.99), "bad": bad[name]}
    out["driver"]["requests"] = requests
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cycles", type=int, default=2000)
    parser.add_argument("--warmup", type=int, default=100)
    args = parser.parse_args()
    if args.cycles < 1 or args.warmup < 0:
        parser.error("--cycles must be >= 1 and --warmup >= 0")
    server = subprocess.Popen(
        [sys.executable, "-m", "sim.modbus_server", "--size", "30000", "--max-seconds", "1800"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    rows = []
    try:
        line = server.stdout.readline() if server.stdout else ""  # the "ready" line, printed once listening
        if "127.0.0.1:" not in line:
            raise SystemExit(f"register bank did not start: {line!r}")
        port = int(line.rsplit(":", 1)[1])
        for n, layout in CONFIGS:
            r = asyncio.run(measure(port, n, layout, args.cycles, args.warmup))
            rows.append((n, layout, r))
            d, raw, codec = r["driver"], r["raw"], r["raw+codec"]
            print(
                f"{n:5d} tags {layout:9s} {d['requests']:.0f} req: driver {d['median']:.3f} ms (p99 {d['p99']:.3f}), "
                f"raw {raw['median']:.3f} ms, raw+codec {codec['median']:.3f} ms; ratio {d['median'] / raw['median']:.2f}x"
                f" / {d['median'] / codec['median']:.2f}x; bad {d['bad']:.0f}/{raw['bad']:.0f}/{codec['bad']:.0f}",
                flush=True,
            )
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(timeout=10)
    write_results(rows, args)


def write_results(rows: list[tuple[int, str, dict[str, dict[str, float]]]], args: argparse.Namespace) -> None:
    import pymodbus

    lines = [
        "# Modbus TCP cycle over loopback: the driver against a raw pymodbus client, same run",
        "",
        f"Command: `python benchmarks/modbus_cycle.py --cycles {args.cycles} --warmup {args.warmup}`.",
        f"Machine: {os.cpu_count()} CPUs (shared), {platform.platform()}, Python {platform.python_version()}, "
        f"pymodbus {pymodbus.__version__}. Server: pymodbus register bank in a separate process on 127.0.0.1.",
        "",
        "One cycle = read all inputs + write all outputs. N tags = N/2 float32 inputs (input registers) +",
        "N/2 float32 outputs (holding registers). packed: contiguous (merged into requests of <= 124 / 122",
        "registers); scattered: 20 unused registers between tags (> max_gap 8), one request per tag.",
        "The three clients take turns cycle by cycle on their own connections to the same server;",
        "raw sends the driver's own request plan with plain pymodbus calls; raw+codec also converts the",
        "floats with pymodbus's convert_from_registers / convert_to_registers (one call per request).",
        "",
        "| tags | layout | requests | driver median | driver p99 | raw median | raw p99 | raw+codec median "
        "| ratio to raw (median / p99) | ratio to raw+codec (median / p99) | bad |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n, layout, r in rows:
        d, raw, codec = r["driver"], r["raw"], r["raw+codec"]
        lines.append(
            f"| {n} | {layout} | {d['requests']:.0f} | {d['median']:.3f} ms | {d['p99']:.3f} ms | "
            f"{raw['median']:.3f} ms | {raw['p99']:.3f} ms | {codec['median']:.3f} ms | "
            f"{d['median'] / raw['median']:.2f}x / {d['p99'] / raw['p99']:.2f}x | "
            f"{d['median'] / codec['median']:.2f}x / {d['p99'] / codec['p99']:.2f}x | "
            f"{d['bad'] + raw['bad'] + codec['bad']:.0f} |"
        )
    lines += [
        "",
        f"Load average when written: {', '.join(f'{x:.2f}' for x in os.getloadavg())}. On this shared machine",
        "the p99 column is dominated by other processes' scheduling; the medians (and their ratio, taken",
        "from interleaved cycles) are the stable figures.",
    ]
    out = ROOT / "benchmarks" / "results" / "modbus_cycle.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
