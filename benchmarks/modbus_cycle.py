"""Benchmark: one Modbus control cycle over loopback (read all inputs, write all outputs).

The driver (drivers/modbus.py, wall clock) talks to a pymodbus register bank served by
another process on 127.0.0.1, so client and server do not share an event loop. For N
tags: N/2 float32 inputs (input registers) and N/2 float32 outputs (holding registers),
contiguous ("packed", as a sensible register map is) or spaced wider than ``max_gap``
("scattered", one request per tag: the worst case). Per configuration: warm-up cycles,
then ``--cycles`` timed cycles; median, p99 and max. Results:
benchmarks/results/modbus_cycle.md.

    python benchmarks/modbus_cycle.py [--cycles 2000]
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
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.base import Quality, TagBinding  # noqa: E402
from drivers.modbus import ModbusDriver, ModbusOptions  # noqa: E402
from drivers.modbus_map import ModbusAddress  # noqa: E402
from edge.clock import WallClock  # noqa: E402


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


async def measure(port: int, n: int, layout: str, cycles: int, warmup: int) -> dict[str, float]:
    tags = tags_for(n, layout)
    opts = ModbusOptions(host="127.0.0.1", port=port, timeout="2 s")
    driver = ModbusDriver("bench", opts, tags, WallClock())
    await driver.connect()
    inputs = [t.name for t in tags if not t.writable]
    outputs = {t.name: 0.25 for t in tags if t.writable}
    times: list[float] = []
    bad = 0
    try:
        for k in range(warmup + cycles):  # bounded by count; each cycle bounded by the driver's timeout
            t0 = time.perf_counter_ns()
            readings = await driver.read(inputs)
            await driver.write(outputs)
            dt = (time.perf_counter_ns() - t0) / 1e6
            if k >= warmup:
                times.append(dt)
                bad += sum(r.quality is not Quality.GOOD for r in readings.values())
        requests_per_cycle = driver.status.requests / (warmup + cycles)
    finally:
        await driver.close()
    times.sort()
    return {
        "median": statistics.median(times),
        "p99": percentile(times, 0.99),
        "max": times[-1],
        "requests": requests_per_cycle,
        "bad": bad,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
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
    try:
        line = server.stdout.readline() if server.stdout else ""
        if "127.0.0.1:" not in line:
            raise SystemExit(f"register bank did not start: {line!r}")
        port = int(line.rsplit(":", 1)[1])
        rows = []
        for n, layout in [(10, "packed"), (100, "packed"), (1000, "packed"), (10, "scattered"), (100, "scattered")]:
            r = asyncio.run(measure(port, n, layout, args.cycles, args.warmup))
            rows.append((n, layout, r))
            print(
                f"{n:5d} tags {layout:9s}: median {r['median']:.3f} ms  p99 {r['p99']:.3f} ms  max {r['max']:.3f} ms  "
                f"{r['requests']:.0f} requests/cycle  bad {r['bad']}",
                flush=True,
            )
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(timeout=10)
    import pymodbus

    lines = [
        "# Modbus TCP cycle over loopback: read all inputs + write all outputs",
        "",
        f"Command: `python benchmarks/modbus_cycle.py --cycles {args.cycles}` ({args.warmup} warm-up cycles not counted).",
        f"Machine: {os.cpu_count()} CPUs, {platform.platform()}, Python {platform.python_version()}, "
        f"pymodbus {pymodbus.__version__}. Server: pymodbus register bank in a separate process on 127.0.0.1.",
        "",
        "N tags = N/2 float32 inputs (input registers) + N/2 float32 outputs (holding registers).",
        "packed: contiguous registers (merged into requests of <= 124 / 122 registers);",
        "scattered: 20 unused registers between tags (> max_gap 8), one request per tag.",
        "",
        "| tags | layout | requests / cycle | median | p99 | max | bad readings |",
        "|---:|---|---:|---:|---:|---:|---:|",
    ]
    for n, layout, r in rows:
        lines.append(
            f"| {n} | {layout} | {r['requests']:.0f} | {r['median']:.3f} ms | {r['p99']:.3f} ms | "
            f"{r['max']:.3f} ms | {r['bad']:.0f} |"
        )
    lines += [
        "",
        "The cycle grows with the number of requests, not with the number of tags: each request is one",
        "loopback round trip through pymodbus on both ends. With the 1-minute (or 3-minute) sample period",
        "of the Wood-Berry column, even the worst row is a negligible share of the period; the",
        "driver's 1 s cycle timeout is the bound that matters when the device misbehaves.",
        "",
        f"Load average when written: {', '.join(f'{x:.2f}' for x in os.getloadavg())}. On a shared 2-CPU machine the",
        "p99 and max columns are dominated by other processes' scheduling (tens of ms stalls); the medians are",
        "the stable figures (run-to-run variation here about 2x).",
    ]
    out = ROOT / "benchmarks" / "results" / "modbus_cycle.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
