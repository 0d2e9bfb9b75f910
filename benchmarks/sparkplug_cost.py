"""What the Sparkplug B edge node costs the control loop: 10 loops at 100 ms on the in-process simulator.

The control sample (``ControlApp.sample``: read, commands, frame, PID, write, alarms,
Snapshot, observers) is timed with no sparkplug block, with the edge node publishing to a
live Mosquitto on 127.0.0.1 (an independent subscriber receiving everything), with the broker
stopped (the node reconnecting and buffering), and with the broker frozen by SIGSTOP (a
slow broker: TCP accepts, nothing is read), all in one run of this script. The samples are
paced 10 ms apart on the wall clock so the publisher thread works as it would between samples.

    python benchmarks/sparkplug_cost.py [--samples 600]

Writes benchmarks/results/sparkplug_cost.md (medians of the one run and their ratios to
the run without sparkplug). Needs mosquitto (Debian's package) and the ``sparkplug`` extra.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime
import os
import signal
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from mqtt_broker import Broker, Subscriber, wait_for  # noqa: E402

from edge.build import build_drivers  # noqa: E402
from edge.clock import SimClock  # noqa: E402
from edge.config import parse_config  # noqa: E402
from edge.runtime import ControlApp  # noqa: E402
from edge.sparkplug.node import SparkplugNode, start_sparkplug  # noqa: E402

N_LOOPS = 10
PERIOD = 0.1
PACE = 0.01  # wall seconds between samples


def config(port: int | None) -> dict[str, Any]:
    n = N_LOOPS
    channels = [[{"gain": 1.0, "tau": "2 s", "delay": "0.2 s"} if i == j else None for j in range(n)] for i in range(n)]
    tags: dict[str, Any] = {}
    loops = []
    for i in range(1, n + 1):
        tags[f"y{i}"] = {"driver": "plant", "address": f"y{i}", "unit": "degC", "limits": [-50, 50]}
        tags[f"u{i}"] = {"driver": "plant", "address": f"u{i}", "writable": True, "unit": "%", "limits": [-10, 10]}
        loops.append({"name": f"loop{i}", "pv": f"y{i}", "sp": 1.0, "out": f"u{i}", "kc": 0.5, "ti": "2 s"})
    plant = {
        "model": None,
        "channels": channels,
        "outputs": [f"y{i}" for i in range(1, n + 1)],
        "manipulated": [f"u{i}" for i in range(1, n + 1)],
        "disturbances": [],
    }
    cfg: dict[str, Any] = {
        "sample_period": "100 ms",
        "drivers": {"plant": {"type": "simulator", "options": {"plant": plant, "scenario": "none"}}},
        "tags": tags,
        "loops": loops,
    }
    if port is not None:
        cfg["sparkplug"] = {"port": port, "group_id": "bench", "edge_node_id": "edge", "reconnect_max": "1 s"}
    return cfg


async def run(samples: int, port: int | None, before: Any = None) -> tuple[list[float], dict[str, Any]]:
    cfg = parse_config(config(port))
    clock = SimClock()
    app = ControlApp(cfg, clock, build_drivers(cfg, clock))
    node: SparkplugNode | None = start_sparkplug(app) if port is not None else None
    times: list[float] = []
    try:
        await app.io.activate()
        if node is not None and before is not None:
            before(node)
        for k in range(1, samples + 1):
            deadline = k * PERIOD
            await clock.sleep_until(deadline)
            t0 = time.perf_counter()
            await app.sample(k, deadline)
            times.append(time.perf_counter() - t0)
            await asyncio.sleep(PACE)
        status = vars(node.status()) if node is not None else {}
    finally:
        await app.shutdown()
        app.observers.close()
    return times[50:], status


def connected(node: SparkplugNode) -> None:
    wait_for(lambda: node.status().connected, 10, "the edge node connected")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=600)
    parser.add_argument("--rounds", type=int, default=3, help="each run this many times, interleaved")
    args = parser.parse_args()
    med = statistics.median
    runs: dict[str, list[float]] = {"base": [], "up": [], "frozen": [], "down": []}
    stats: dict[str, dict[str, Any]] = {}
    received = 0
    with tempfile.TemporaryDirectory() as tmp:
        broker = Broker(Path(tmp))
        try:
            for r in range(args.rounds):  # interleaved, each round in another order: drift hits every run alike
                broker.start()
                sub = Subscriber(broker.port)
                wait_for(sub.subscribed.is_set, 10, "the subscriber")
                pid = broker.proc.pid if broker.proc is not None else None
                assert pid is not None

                def freeze(node: SparkplugNode, pid: int = pid) -> None:
                    connected(node)
                    os.kill(pid, signal.SIGSTOP)  # a slow broker: the kernel takes bytes, nothing is read

                def frozen_run(port: int = broker.port, pid: int = pid) -> tuple[list[float], dict[str, Any]]:
                    try:
                        return asyncio.run(run(args.samples, port, freeze))
                    finally:
                        os.kill(pid, signal.SIGCONT)

                def base_run() -> tuple[list[float], dict[str, Any]]:
                    return asyncio.run(run(args.samples, None))

                def up_run(port: int = broker.port) -> tuple[list[float], dict[str, Any]]:
                    return asyncio.run(run(args.samples, port, connected))

                order: list[tuple[str, Callable[[], tuple[list[float], dict[str, Any]]]]] = [
                    ("base", base_run),
                    ("up", up_run),
                    ("frozen", frozen_run),
                ]
                order = order[r % 3 :] + order[: r % 3]
                for name, go in order:
                    times, stats[name] = go()
                    runs[name] += times
                received += len(sub.of("DDATA"))
                sub.close()
                broker.stop()
                times, stats["down"] = asyncio.run(run(args.samples, broker.port))  # the broker stopped
                runs["down"] += times
                times, _ = asyncio.run(run(args.samples, None))  # and a base run beside it
                runs["base"] += times
        finally:
            broker.stop()
    base, up, frozen, down = runs["base"], runs["up"], runs["frozen"], runs["down"]
    up_status, frozen_status, down_status = stats["up"], stats["frozen"], stats["down"]
    b = med(base)
    rows = [
        ("no sparkplug block", base, {}),
        ("broker up, a subscriber receiving", up, up_status),
        ("broker frozen (SIGSTOP)", frozen, frozen_status),
        ("broker stopped", down, down_status),
    ]
    lines = [
        "# What the Sparkplug B edge node costs a sample (benchmarks/sparkplug_cost.py)",
        "",
        f"{N_LOOPS} loops, {PERIOD * 1000:.0f} ms "
        f"sample period, in-process simulator on a SimClock, samples paced {PACE * 1000:.0f} ms apart on the wall "
        f"clock, {args.samples} samples per run (the first 50 dropped), each run {args.rounds} times interleaved in rotating order (and one more no-sparkplug run beside each broker-stopped run), "
        "medians over the rounds of one run of the script "
        f"({datetime.date.today().isoformat()}, a 2-core machine). The sample's time is `ControlApp.sample` "
        "from read to the observers, the edge node's `on_snapshot` included; the MQTT work runs on paho's "
        "thread and the publisher thread.",
        "",
        "| run | sample time (median) | ratio to no sparkplug | p95 | live DDATA, last round | buffered | dropped |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, times, st in rows:
        p95 = statistics.quantiles(times, n=20)[-1]
        lines.append(
            f"| {name} | {med(times) * 1e3:.3f} ms | **{med(times) / b:.2f}** | {p95 * 1e3:.3f} ms | "
            f"{st.get('published', '-')} | {st.get('buffered', '-')} | {st.get('dropped', '-')} |"
        )
    lines += [
        "",
        f"The subscriber received {received} DDATA in the broker-up and frozen runs (a frozen broker delivers "
        "what the kernel had taken from the edge once it resumes). With the broker stopped the samples go to "
        "the store-and-forward buffer (bounded by `buffer.max_messages` and `max_age`). A frozen broker's "
        "connection first takes every message into the kernel's socket buffers (buffered 0 above, in "
        f"{args.samples} samples); once those are full, paho's queue fills up to `sparkplug.queue` messages "
        "and then publish() refuses and the buffer takes the rest (not reached in this run).",
        "",
        f"Command: `python benchmarks/sparkplug_cost.py --samples {args.samples} --rounds {args.rounds}`",
    ]
    text = "\n".join(lines) + "\n"
    out = ROOT / "benchmarks" / "results" / "sparkplug_cost.md"
    out.write_text(text, encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
