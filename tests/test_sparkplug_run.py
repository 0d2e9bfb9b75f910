"""config/woodberry-sparkplug.yaml run by ``edge run`` on the simulator against a real Mosquitto,
a DCMD puts a loop in MAN (applied by the run, audited), then the run is killed with SIGKILL:
the broker publishes the will, an NDEATH with the NBIRTH's bdSeq."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytest.importorskip("paho.mqtt.client")

from mqtt_broker import Broker, Subscriber, needs_mosquitto, wait_for
from procs import stop_process

from edge.sparkplug import sparkplug_b_pb2 as pb

ROOT = Path(__file__).resolve().parents[1]
pytestmark = needs_mosquitto


def test_edge_run_publishes_and_kill_9_leaves_the_ndeath(tmp_path: Path) -> None:
    broker = Broker(tmp_path)
    broker.start()
    sub = Subscriber(broker.port)
    data = yaml.safe_load((ROOT / "config" / "woodberry-sparkplug.yaml").read_text())
    data["sparkplug"]["port"] = broker.port
    data["run"]["speed"] = 600  # ten simulated minutes per second
    data["run"]["audit_file"] = str(tmp_path / "audit.jsonl")
    cfg = tmp_path / "spb.yaml"
    cfg.write_text(yaml.safe_dump(data), encoding="utf-8")
    proc = None
    try:
        wait_for(sub.subscribed.is_set, 10, "the subscriber")
        err = (tmp_path / "stderr.txt").open("w")
        proc = subprocess.Popen(
            [sys.executable, "-m", "edge.cli", "--log-level", "INFO", "run", str(cfg), "--out", str(tmp_path / "run")],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
        wait_for(lambda: len(sub.of("DDATA")) >= 20 or proc.poll() is not None, 60, "20 DDATA from edge run")
        assert proc.poll() is None, (tmp_path / "stderr.txt").read_text()
        aliases = {m.alias: m.name for m in sub.of("DBIRTH")[0].payload.metrics}
        mode = next(a for a, n in aliases.items() if n == "Loops/top/MODE")
        dcmd = pb.Payload(timestamp=1)
        dcmd.metrics.add(alias=mode, datatype=pb.String, string_value="MAN")  # enabled in the shipped config
        sub.publish("spBv1.0/plant/DCMD/woodberry-edge/column", dcmd.SerializeToString())

        def top_mode() -> list[str]:
            return [
                m.string_value
                for d in sub.of("DDATA")
                for m in d.payload.metrics
                if m.alias == mode and not m.is_historical
            ]

        wait_for(lambda: "MAN" in top_mode(), 30, "the run's next samples to put the top loop in MAN")
        assert top_mode() == ["MAN"], (top_mode(), (tmp_path / "stderr.txt").read_text()[-3000:])
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        wait_for(lambda: len(sub.of("NDEATH")) == 1, 30, "the NDEATH (the will) after kill -9")
    finally:
        if proc is not None:
            stop_process(proc)
        sub.close()
        broker.stop()
    nbirth = sub.of("NBIRTH")[0].payload
    ndeath = sub.of("NDEATH")[0].payload
    bd = {m.name: m.long_value for m in nbirth.metrics if m.name == "bdSeq"}
    assert [m.long_value for m in ndeath.metrics if m.name == "bdSeq"] == [bd["bdSeq"]]
    samples = [m.long_value for d in sub.of("DDATA") for m in d.payload.metrics if aliases[m.alias] == "Health/Sample"]
    assert samples == list(range(samples[0], samples[0] + len(samples)))  # every sample, in order
    assert not sub.of("DDEATH")  # killed: no clean goodbye, only the will
    audit = [json.loads(line) for line in (tmp_path / "audit.jsonl").read_text().splitlines()]
    assert [(r["source"], r["node"], r["target"], r["new"], r["accepted"]) for r in audit] == [
        ("sparkplug", "Loops/top/MODE", "top", "MAN", True)
    ]
