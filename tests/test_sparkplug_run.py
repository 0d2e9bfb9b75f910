"""config/woodberry-sparkplug.yaml run by ``edge run`` on the simulator against a real Mosquitto,
then killed with SIGKILL: the broker publishes the will, an NDEATH with the NBIRTH's bdSeq."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytest.importorskip("paho.mqtt.client")

from mqtt_broker import Broker, Subscriber, needs_mosquitto, wait_for
from procs import stop_process

ROOT = Path(__file__).resolve().parents[1]
pytestmark = needs_mosquitto


def test_edge_run_publishes_and_kill_9_leaves_the_ndeath(tmp_path: Path) -> None:
    broker = Broker(tmp_path)
    broker.start()
    sub = Subscriber(broker.port)
    data = yaml.safe_load((ROOT / "config" / "woodberry-sparkplug.yaml").read_text())
    data["sparkplug"]["port"] = broker.port
    data["run"]["speed"] = 600  # ten simulated minutes per second
    cfg = tmp_path / "spb.yaml"
    cfg.write_text(yaml.safe_dump(data), encoding="utf-8")
    proc = None
    try:
        wait_for(sub.subscribed.is_set, 10, "the subscriber")
        proc = subprocess.Popen(
            [sys.executable, "-m", "edge.cli", "run", str(cfg), "--out", str(tmp_path / "run")],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        wait_for(lambda: len(sub.of("DDATA")) >= 20 or proc.poll() is not None, 60, "20 DDATA from edge run")
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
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
    aliases = {m.alias: m.name for m in sub.of("DBIRTH")[0].payload.metrics}
    samples = [m.long_value for d in sub.of("DDATA") for m in d.payload.metrics if aliases[m.alias] == "Health/Sample"]
    assert samples == list(range(samples[0], samples[0] + len(samples)))  # every sample, in order
    assert not sub.of("DDEATH")  # killed: no clean goodbye, only the will
