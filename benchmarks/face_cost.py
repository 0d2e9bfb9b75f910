"""What the face costs a sample: 10 loops at 100 ms on the in-process simulator.

The control sample (``ControlApp.sample``: read, commands, frame, PID, write, alarms,
Snapshot, observers) is timed without a face and with one; with the face, the time its
own task spends publishing the Snapshot (every node, each sample) is timed too, because
it runs on the same event loop and core as the control task. A client subscribed to
every loop's values (100 ms publishing interval, as a DCS faceplate would) is connected
during the face run, so the server's notification work is in the measurement.

    python benchmarks/face_cost.py [--samples 600]

Writes benchmarks/results/face_cost.md (medians of one run; the ratio is publish + on_snapshot
over the sample's work without a face).
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any
from unittest import mock

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from asyncua import Client, ua  # noqa: E402

from edge.build import build_drivers  # noqa: E402
from edge.clock import SimClock  # noqa: E402
from edge.config import parse_config  # noqa: E402
from edge.face import server as face_server  # noqa: E402
from edge.face.server import NAMESPACE_URI, FaceServer, start_face  # noqa: E402
from edge.runtime import ControlApp  # noqa: E402

N_LOOPS = 10
PERIOD = 0.1


def config(tmp: Path, face: bool) -> dict[str, Any]:
    n = N_LOOPS
    channels = [[{"gain": 1.0, "tau": "2 s", "delay": "0.2 s"} if i == j else None for j in range(n)] for i in range(n)]
    tags: dict[str, Any] = {}
    loops = []
    for i in range(1, n + 1):
        tags[f"y{i}"] = {"driver": "plant", "address": f"y{i}", "unit": "degC", "limits": [-50, 50]}
        tags[f"u{i}"] = {"driver": "plant", "address": f"u{i}", "writable": True, "unit": "%", "limits": [-10, 10]}
        loops.append({"name": f"loop{i}", "pv": f"y{i}", "sp": 1.0, "out": f"u{i}", "kc": 0.5, "ti": "2 s"})
    cfg: dict[str, Any] = {
        "sample_period": "100 ms",
        "drivers": {
            "plant": {
                "type": "simulator",
                "options": {
                    "plant": {
                        "model": None,
                        "channels": channels,
                        "outputs": [f"y{i}" for i in range(1, n + 1)],
                        "manipulated": [f"u{i}" for i in range(1, n + 1)],
                        "disturbances": [],
                    },
                    "scenario": "none",
                },
            }
        },
        "tags": tags,
        "loops": loops,
    }
    if face:
        cfg["face"] = {"port": 0, "pki": str(tmp / "pki"), "security": ["none"]}
    return cfg


async def run(
    samples: int, face_on: bool, tmp: Path, subscribe: bool = True, interval_ms: float = 100.0
) -> dict[str, list[float]]:
    cfg = parse_config(config(tmp, face_on))
    tmp.mkdir(parents=True, exist_ok=True)
    clock = SimClock()
    app = ControlApp(cfg, clock, build_drivers(cfg, clock))
    face: FaceServer | None = await start_face(app) if face_on else None
    client: Client | None = None
    times: dict[str, list[float]] = {"sample": [], "publish": []}
    try:
        await app.io.activate()
        if face is not None and subscribe:
            client = Client(face.endpoint, timeout=5)
            await client.connect()
            ns = await client.get_namespace_index(NAMESPACE_URI)
            sub = await client.create_subscription(interval_ms, _Counter())
            nodes = [
                client.get_node(ua.NodeId(f"Edge.Loops.loop{i}.{v}", ns))  # type: ignore[arg-type]
                for i in range(1, N_LOOPS + 1)
                for v in ("PV", "SP", "OUT", "MODE")
            ]
            await sub.subscribe_data_change(nodes, sampling_interval=ua.Double(interval_ms))
        for k in range(1, samples + 1):
            deadline = k * PERIOD
            await clock.sleep_until(deadline)
            t0 = time.perf_counter()
            await app.sample(k, deadline)
            times["sample"].append(time.perf_counter() - t0)
            if face is not None:
                before = face.publish_seconds
                # the face's task publishes on the same loop: let it run, bounded
                for _ in range(1000):
                    if face.published_k >= k:
                        break
                    await asyncio.sleep(0)
                times["publish"].append(face.publish_seconds - before)
            await asyncio.sleep(0.002)  # every run alike: the server answers its client meanwhile
    finally:
        if client is not None:
            await client.disconnect()
        await app.shutdown()
        app.observers.close()
        if face is not None:
            await face.stop()
    return times


class _Counter:
    def __init__(self) -> None:
        self.n = 0

    def datachange_notification(self, node: Any, val: Any, data: Any) -> None:
        self.n += 1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=600)
    args = parser.parse_args()
    med = statistics.median
    with tempfile.TemporaryDirectory() as tmp:
        base = asyncio.run(run(args.samples, False, Path(tmp)))
        idle = asyncio.run(run(args.samples, True, Path(tmp) / "idle", subscribe=False))
        with mock.patch.object(face_server, "PublishedValue", ua.DataValue):  # before: asyncua deep-copies each
            copied = asyncio.run(run(args.samples, True, Path(tmp) / "copied", subscribe=True))
        watched = asyncio.run(run(args.samples, True, Path(tmp) / "watched", subscribe=True))
        faceplate = asyncio.run(run(args.samples, True, Path(tmp) / "faceplate", subscribe=True, interval_ms=1000))
    work = med(base["sample"][50:])
    rows = []
    runs = (
        ("face, no client", idle),
        ("face, a client subscribed to 40 values, each notified value deep-copied by asyncua (before)", copied),
        ("face, a client subscribed to 40 values (PublishedValue: no copy)", watched),
        ("face, a client subscribed to the 40 values at 1 s (a faceplate): written at that interval", faceplate),
    )
    for name, times in runs:
        extra = med(times["sample"][50:]) - work
        publish = med(times["publish"][50:])
        publish_mean = statistics.fmean(times["publish"][50:])  # a write at the interval comes in bursts
        cost = extra + publish
        rows.append(
            f"| {name} | {extra * 1e3:.3f} ms | {publish * 1e3:.3f} ms ({publish_mean * 1e3:.3f} ms) | "
            f"{cost * 1e3:.3f} ms | **{cost / work * 100:.0f} %** | {cost / PERIOD * 100:.2f} % |"
        )
    lines = [
        "# What the face costs a sample (benchmarks/face_cost.py)",
        "",
        f"{N_LOOPS} loops, {PERIOD * 1000:.0f} ms sample period, in-process simulator on a SimClock, "
        f"{args.samples} samples per run (the first 50 dropped), medians of one run. The subscribed client "
        "monitors PV, SP, OUT and MODE of every loop (40 values, 100 ms unless said). The face writes only "
        "monitored values that changed, at most once per the fastest interval of their subscribers (each "
        "write is a notification); other values are answered from the newest Snapshot when read.",
        "",
        f"Sample's work without a face (median): **{work * 1e3:.3f} ms**.",
        "",
        "| run | extra sample work | face task publishing (mean) | face cost | cost / sample's work | cost / period |",
        "|---|---|---|---|---|---|",
        *rows,
        "",
        "The extra sample work is the server's own tasks (the client's requests, the publish responses) and "
        "the in-process client's decoding, running in the awaits of the sample. Before (the second row, the "
        "same run with plain DataValues), publishing was dominated by asyncua's deepcopy of each notified "
        "DataValue (asyncua/server/monitored_item_service.py `set_current_datavalue`); the face now publishes "
        "`PublishedValue`s (edge/face/server.py), built afresh per write and never changed, which answer "
        "deepcopy with themselves. What remains (cProfile of `publish`): about 20 notified values per sample "
        "(PV and OUT of every loop change every sample), each through asyncua's write path "
        "(`write_attribute_value` -> `datachange_callback`, about 70 % of publishing; a third of publishing is "
        "asyncua building each `MonitoredItemNotification`, whose default DataValue guesses its Variant's "
        "type through a failing enum lookup), the rest the face's pass over its nodes and its values. "
        "The goal (< 10 % of the sample's work) is out of reach while a subscriber wants 20 changed values "
        "every sample: asyncua's per-notification path alone is about 70 % of the sample's work. A subscriber "
        "at 1 s over 100 ms samples gets each node written every tenth sample (last row).",
        "",
        f"Command: `python benchmarks/face_cost.py --samples {args.samples}`",
    ]
    text = "\n".join(lines) + "\n"
    out = ROOT / "benchmarks" / "results" / "face_cost.md"
    out.write_text(text, encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
