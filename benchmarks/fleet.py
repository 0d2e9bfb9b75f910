"""A fleet on one broker: N ``edge run`` processes publishing Sparkplug B to one local Mosquitto.

Each process runs ``config/woodberry-sparkplug.yaml`` (the Wood-Berry 2x2, two PI loops on
the in-process simulator, one sample a minute at ``speed: 60``: one sample a wall second)
with its own ``edge_node_id`` (``fleet-01`` ...) and its own output folder. One subscriber
(paho, its own network thread) on ``spBv1.0/#`` decodes every payload with the generated
protobuf module; for each DDATA the end-to-end latency is the receive wall time minus the
payload's ``timestamp`` (UTC ms, set from ``Snapshot.wall_time`` when the sample's snapshot
is made), so it covers frame -> publisher thread -> TCP -> broker -> subscriber.

CPU is read from ``/proc/PID/stat`` (utime + stime) once a second; the figures are over the
window that opens 5 s after the last node's birth and closes when a node has sent no
DDATA for 3 s or has exited (the interpreters' start-up and the trend plots at exit are
outside it), as % of one core. Overruns and lateness come
from each node's ``summary.json`` (its lateness is on the simulated clock, 60 x wall time:
shown divided by 60). DDATA latency is also given over the whole run, start-up included. Everything is on 127.0.0.1, every wait is bounded, and
every process started here is stopped by its PID (also on Ctrl-C or an error).

    python benchmarks/fleet.py [--nodes 20] [--samples 120] [--out benchmarks/results/fleet.md]

Prints a Markdown section and appends it to ``--out`` (``--replace`` to start the file anew).
Needs mosquitto (Debian's package) and the ``sparkplug`` extra.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from mqtt_broker import MOSQUITTO, Broker  # noqa: E402
from procs import stop_process  # noqa: E402

BASE = ROOT / "config" / "woodberry-sparkplug.yaml"
TICK = os.sysconf("SC_CLK_TCK")
SETTLE = 5.0  # s after the last birth before the window opens (first samples' warm-up)
SPEED = 60.0  # the base config's run.speed: summary.json's lateness is on the simulated clock


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of a live process in seconds; None once it has gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / TICK  # fields 14 and 15 of proc(5)


def node_config(folder: Path, port: int, node: str, samples: int) -> Path:
    cfg = yaml.safe_load(BASE.read_text(encoding="utf-8"))
    cfg["sparkplug"]["port"] = port
    cfg["sparkplug"]["edge_node_id"] = node
    cfg["run"]["duration"] = f"{samples} min"
    cfg["run"]["out_dir"] = str(folder / node)
    path = folder / f"{node}.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False), encoding="utf-8")
    return path


class Listener:
    """spBv1.0/# on its own paho thread: births per node, each DDATA's latency and receive time."""

    def __init__(self, port: int) -> None:
        import paho.mqtt.client as mqtt

        self.lock = threading.Lock()
        self.born: set[str] = set()
        self.ddata: list[tuple[float, float, str]] = []  # (receive wall time, latency s, node)
        self.kinds: dict[str, int] = {}
        self.last: dict[str, float] = {}  # node -> receive wall time of its latest DDATA
        self.bytes: dict[str, int] = {}  # kind -> payload bytes received
        self.subscribed = threading.Event()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"fleet-host-{port}")
        self.client.on_connect = lambda c, *_: c.subscribe("spBv1.0/#", qos=0)
        self.client.on_subscribe = lambda *_: self.subscribed.set()
        self.client.on_message = self._on_message
        self.client.connect("127.0.0.1", port, keepalive=30)
        self.client.loop_start()

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        now = time.time()
        from edge.sparkplug.sparkplug_b_pb2 import Payload

        parts = msg.topic.split("/")
        if len(parts) < 4 or parts[1] == "STATE":
            return
        kind, node = parts[2], parts[3]
        p = Payload.FromString(bytes(msg.payload))
        with self.lock:
            self.kinds[kind] = self.kinds.get(kind, 0) + 1
            self.bytes[kind] = self.bytes.get(kind, 0) + len(msg.payload)
            if kind == "DBIRTH":
                self.born.add(node)
            elif kind == "DDATA":
                self.ddata.append((now, now - p.timestamp / 1000.0, node))
                self.last[node] = now

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


def run(nodes: int, samples: int) -> dict[str, Any]:
    assert MOSQUITTO is not None, "mosquitto is not installed (apt-get install mosquitto)"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    names = [f"fleet-{i:02d}" for i in range(1, nodes + 1)]
    procs: dict[str, subprocess.Popen[str]] = {}
    listener: Listener | None = None
    with tempfile.TemporaryDirectory(prefix="fleet-") as tmp:
        folder = Path(tmp)
        broker = Broker(folder)
        try:
            broker.start()
            assert broker.proc is not None
            listener = Listener(broker.port)
            if not listener.subscribed.wait(10):
                raise RuntimeError("the subscriber did not subscribe within 10 s")
            started = time.monotonic()
            for name in names:
                cfg = node_config(folder, broker.port, name, samples)
                with (folder / f"{name}.log").open("w") as log:
                    procs[name] = subprocess.Popen(
                        [sys.executable, "-m", "edge.cli", "run", str(cfg), "--no-progress"],
                        cwd=ROOT,
                        env=env,
                        stdout=log,
                        stderr=subprocess.STDOUT,
                        text=True,
                    )
            pids = {name: p.pid for name, p in procs.items()}
            pids["broker"] = broker.proc.pid
            window: dict[str, Any] = {}  # start/end: (wall time, {name: cpu s})
            all_born_at: float | None = None
            deadline = started + samples + 120.0  # start-up on a busy machine + the run + exit
            while time.monotonic() < deadline:
                reading = {name: cpu_seconds(pid) for name, pid in pids.items()}
                now = time.time()
                alive = all(v is not None for v in reading.values())
                with listener.lock:
                    all_born = len(listener.born) == nodes
                    all_live = len(listener.last) == nodes and min(listener.last.values()) > now - 3.0
                if all_born and all_born_at is None:
                    all_born_at = now
                settled = all_born_at is not None and now >= all_born_at + SETTLE
                if alive and settled and all_live:
                    window.setdefault("start", (now, reading))
                    window["end"] = (now, reading)
                if all(p.poll() is not None for p in procs.values()):
                    break
                time.sleep(1.0)
            else:
                raise RuntimeError(f"the nodes did not finish within {samples + 120} s")
            codes = {name: p.returncode for name, p in procs.items()}
            summaries = {}
            for name in names:
                path = folder / name / "summary.json"
                summaries[name] = json.loads(path.read_text()) if path.exists() else None
            if "start" not in window:
                raise RuntimeError("no moment with every node born and alive")
            with listener.lock:
                ddata = list(listener.ddata)
                kinds = dict(listener.kinds)
                sizes = {k: listener.bytes[k] / c for k, c in kinds.items()}
        finally:
            for p in procs.values():
                stop_process(p)
            if listener is not None:
                listener.close()
            broker.stop()
            logs = {name: (folder / f"{name}.log").read_text()[-1500:] for name in procs}
    (t0, c0), (t1, c1) = window["start"], window["end"]
    span = t1 - t0
    if span < 10:
        raise RuntimeError(f"the all-alive window is only {span:.1f} s (samples too few for {nodes} nodes?)")
    node_cpu = [100.0 * (c1[n] - c0[n]) / span for n in names]
    inside = [lat for (rx, lat, _) in ddata if t0 <= rx <= t1]
    return {
        "nodes": nodes,
        "samples": samples,
        "codes": codes,
        "logs": logs,
        "window_s": span,
        "ddata_window": len(inside),
        "ddata_total": len(ddata),
        "kinds": kinds,
        "sizes": sizes,
        "rate": len(inside) / span,
        "lat_all": [lat for (_, lat, _) in ddata],
        "lat": inside,
        "broker_cpu": 100.0 * (c1["broker"] - c0["broker"]) / span,
        "node_cpu": node_cpu,
        "summaries": summaries,
    }


def machine() -> str:
    model = "?"
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            model = line.split(":", 1)[1].strip()
            break
    mosq = subprocess.run([MOSQUITTO or "mosquitto", "-h"], capture_output=True, text=True, timeout=10).stdout
    version = mosq.splitlines()[0] if mosq else "mosquitto ?"
    return f"{os.cpu_count()} CPUs ({model}), {platform.platform()}, Python {platform.python_version()}, {version}"


def report(r: dict[str, Any], command: str) -> str:
    ms = [1000.0 * x for x in r["lat"]]
    ms_all = [1000.0 * x for x in r["lat_all"]]
    s = [v for v in r["summaries"].values() if v is not None]
    overruns = sum(v["overruns"] for v in s)
    skipped = sum(v["skipped_samples"] for v in s)
    late_med = statistics.median(v["median_lateness_s"] for v in s) * 1000.0 if s else float("nan")
    late_max = max(v["max_lateness_s"] for v in s) * 1000.0 if s else float("nan")
    n = r["nodes"]
    bad = {k: c for k, c in r["codes"].items() if c != 0}
    lines = [
        f"## {n} nodes x {r['samples']} samples ({datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC)",
        "",
        f"    {command}",
        "",
        f"Machine: {machine()}.",
        "",
        "| figure | value |",
        "|---|---|",
        f"| nodes (processes), loops each | {n}, 2 (Wood-Berry 2x2, 1 sample/s wall) |",
        f"| window (from 5 s after the last birth to the first node's end) | {r['window_s']:.0f} s |",
        f"| DDATA in the window / total received | {r['ddata_window']} / {r['ddata_total']} |",
        f"| messages by kind (whole run) | {', '.join(f'{k} {v}' for k, v in sorted(r['kinds'].items()))} |",
        f"| payload bytes per message: DDATA / DBIRTH / NBIRTH (mean) | {r['sizes'].get('DDATA', 0):.0f} / "
        f"{r['sizes'].get('DBIRTH', 0):.0f} / {r['sizes'].get('NBIRTH', 0):.0f} |",
        f"| DDATA per second (window) | {r['rate']:.1f} ({r['rate'] / n:.2f} per node) |",
        f"| latency sample -> subscriber, median | {statistics.median(ms):.1f} ms |",
        f"| latency p99 | {pct(ms, 0.99):.1f} ms |",
        f"| latency max | {max(ms):.1f} ms |",
        f"| latency over the whole run (start-up included): median / p99 / max | "
        f"{statistics.median(ms_all):.1f} / {pct(ms_all, 0.99):.1f} / {max(ms_all):.1f} ms |",
        f"| broker CPU (mosquitto) | {r['broker_cpu']:.2f} % of one core |",
        f"| controllers' CPU, sum | {sum(r['node_cpu']):.1f} % of one core |",
        f"| controllers' CPU, per process median (min-max) | {statistics.median(r['node_cpu']):.2f} % "
        f"({min(r['node_cpu']):.2f}-{max(r['node_cpu']):.2f}) |",
        f"| overruns / skipped samples (sum of summary.json) | {overruns} / {skipped} |",
        f"| sample lateness, wall clock (summary.json / {SPEED:g}): median of the nodes' medians / max of "
        f"maxima (start-up included) | {late_med / SPEED:.2f} ms / {late_max / SPEED:.1f} ms |",
        f"| summaries read / exit codes not 0 | {len(s)} of {n} / {bad or 'none'} |",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=20)
    ap.add_argument("--samples", type=int, default=120, help="samples per node (one a wall second)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "fleet.md")
    ap.add_argument("--replace", action="store_true", help="write --out anew instead of appending")
    args = ap.parse_args()
    if not 1 <= args.nodes <= 200 or not 20 <= args.samples <= 3600:
        ap.error("--nodes 1..200, --samples 20..3600")
    command = f"python benchmarks/fleet.py --nodes {args.nodes} --samples {args.samples}"
    r = run(args.nodes, args.samples)
    text = report(r, command)
    print(text)
    bad = {k: c for k, c in r["codes"].items() if c != 0}
    for name in list(bad)[:3]:
        print(f"--- {name} exited {bad[name]}:\n{r['logs'][name]}", file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.replace or not args.out.exists():
        head = "# Fleet on one broker: benchmarks/fleet.py\n\n" + (__doc__ or "").split("\n\n", 1)[1] + "\n"
        args.out.write_text(head + text, encoding="utf-8")
    else:
        with args.out.open("a", encoding="utf-8") as f:
            f.write(text)


if __name__ == "__main__":
    main()
