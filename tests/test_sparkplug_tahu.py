"""An independent decoder of another code base: Eclipse Tahu's JavaScript ``sparkplug-payload``
(tests/js, ``npm ci --prefix tests/js``; skipped without node or the package) decodes every
payload ``edge run config/woodberry-sparkplug.yaml`` publishes to a real Mosquitto: NBIRTH,
DBIRTH, DDATA every sample, a rebirth on NCMD, and the NDEATH after ``kill -9`` with the
NBIRTH's bdSeq."""

from __future__ import annotations

import base64
import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

pytest.importorskip("paho.mqtt.client")

from mqtt_broker import Broker, Subscriber, needs_mosquitto, wait_for
from procs import stop_process

from edge.sparkplug import sparkplug_b_pb2 as pb

ROOT = Path(__file__).resolve().parents[1]
JS = ROOT / "tests" / "js"
NODE = shutil.which("node")
pytestmark = [
    needs_mosquitto,
    pytest.mark.skipif(
        NODE is None or not (JS / "node_modules" / "sparkplug-payload").exists(),
        reason="node or tests/js/node_modules missing (npm ci --prefix tests/js; .ci/run does it)",
    ),
]


def tahu_decode(messages: list[tuple[str, bytes]]) -> list[dict[str, Any]]:
    """Each payload decoded by Tahu's decodePayload in a node process (bounded: 60 s)."""
    lines = "".join(json.dumps({"topic": t, "b64": base64.b64encode(b).decode()}) + "\n" for t, b in messages)
    assert NODE is not None
    done = subprocess.run(
        [NODE, str(JS / "decode.js")], input=lines, capture_output=True, text=True, timeout=60, check=True
    )
    return [json.loads(line) for line in done.stdout.splitlines()]


def test_tahu_decodes_births_every_sample_rebirth_and_the_ndeath(tmp_path: Path) -> None:
    broker = Broker(tmp_path)
    broker.start()
    sub = Subscriber(broker.port)
    data = yaml.safe_load((ROOT / "config" / "woodberry-sparkplug.yaml").read_text())
    data["sparkplug"]["port"] = broker.port
    data["run"]["speed"] = 300
    cfg = tmp_path / "spb.yaml"
    cfg.write_text(yaml.safe_dump(data), encoding="utf-8")
    proc = None
    try:
        wait_for(sub.subscribed.is_set, 10, "the subscriber")
        proc = subprocess.Popen(
            [sys.executable, "-m", "edge.cli", "run", str(cfg), "--out", str(tmp_path / "run")],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        wait_for(lambda: len(sub.of("DDATA")) >= 10 or proc.poll() is not None, 60, "10 DDATA")
        assert proc.poll() is None
        rebirth = pb.Payload(timestamp=1)
        rebirth.metrics.add(name="Node Control/Rebirth", datatype=pb.Boolean, boolean_value=True)
        sub.publish("spBv1.0/plant/NCMD/woodberry-edge", rebirth.SerializeToString())
        wait_for(lambda: len(sub.of("NBIRTH")) == 2, 30, "the rebirth")
        n = len(sub.of("DDATA"))
        wait_for(lambda: len(sub.of("DDATA")) >= n + 10, 30, "10 DDATA after the rebirth")
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        wait_for(lambda: len(sub.of("NDEATH")) == 1, 30, "the NDEATH after kill -9")
    finally:
        if proc is not None:
            stop_process(proc)
        sub.close()
        broker.stop()
    raw = [(m.topic, m.raw) for m in sub.messages if m.kind in ("NBIRTH", "DBIRTH", "DDATA", "NDATA", "NDEATH")]
    decoded = tahu_decode(raw)
    assert len(decoded) == len(raw)
    kinds = [d["topic"].split("/")[2] for d in decoded]
    assert kinds[:2] == ["NBIRTH", "DBIRTH"] and kinds[-1] == "NDEATH" and kinds.count("NBIRTH") == 2
    births = [d for d in decoded if d["topic"].endswith("NBIRTH/woodberry-edge")]
    bd = {m["name"]: m["value"] for m in births[0]["metrics"]}["bdSeq"]
    assert [{m["name"]: m["value"] for m in b["metrics"]}["bdSeq"] for b in births] == [bd, bd]
    assert [m["value"] for m in decoded[-1]["metrics"] if m["name"] == "bdSeq"] == [bd]
    dbirth = decoded[1]
    by_name = {m["name"]: m for m in dbirth["metrics"]}
    assert by_name["Loops/top/PV"]["type"] == "Double"
    assert by_name["Loops/top/MODE"] == {**by_name["Loops/top/MODE"], "type": "String", "value": "AUTO"}
    props = by_name["Loops/top/OUT"]["properties"]
    assert props["engUnit"]["value"] == "lb/min" and props["engHigh"]["value"] == 1.9
    assert by_name["Health/Sample"]["type"] == "UInt64"
    aliases = {m["alias"]: m["name"] for m in dbirth["metrics"]}
    samples = [
        m["value"]
        for d in decoded
        if "/DDATA/" in d["topic"]
        for m in d["metrics"]
        if aliases[m["alias"]] == "Health/Sample"
    ]
    # every sample from the run's first, in order: those taken before the connection was up
    # replayed (is_historical) after the DBIRTH, then the live ones, across the rebirth
    assert samples == list(range(len(samples)))
    seqs = [d.get("seq") for d in decoded if "NDEATH" not in d["topic"]]
    second = kinds.index("NBIRTH", 1)
    assert seqs[:second] == [i % 256 for i in range(second)] and seqs[second] == 0
