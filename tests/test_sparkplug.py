"""The Sparkplug B edge node against a real Mosquitto on 127.0.0.1, every payload decoded
by an independent paho subscriber: births, data by exception, seq and bdSeq, store-and-forward
across a broker kill and restart, rebirth on NCMD, DCMD through the command inbox."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("paho.mqtt.client")
pytest.importorskip("google.protobuf")

from mqtt_broker import Broker, Subscriber, needs_mosquitto, wait_for
from snapshots import make_snapshot

from edge.clock import SimClock
from edge.config import load_config, parse_config
from edge.runtime import ControlApp, build_drivers
from edge.sparkplug import sparkplug_b_pb2 as pb
from edge.sparkplug.node import SparkplugNode

ROOT = Path(__file__).resolve().parents[1]
pytestmark = needs_mosquitto
SIM = ROOT / "config" / "woodberry-sim.yaml"


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Broker]:
    b = Broker(tmp_path)
    b.start()
    yield b
    b.stop()


def app_for(port: int, tmp_path: Path, **spb: Any) -> ControlApp:
    """A ControlApp of the Wood-Berry config with a sparkplug block (not run: the test feeds Snapshots)."""
    import yaml

    data = yaml.safe_load(SIM.read_text())
    data["sparkplug"] = {"port": port, "group_id": "plant", "edge_node_id": "edge1", "reconnect_max": "1 s", **spb}
    data["run"]["audit_file"] = str(tmp_path / "audit.jsonl")
    cfg = parse_config(data, source="test.yaml")
    return ControlApp(cfg, SimClock(), build_drivers(cfg, SimClock()))


def names_of(birth: Any) -> dict[int, str]:
    return {m.alias: m.name for m in birth.metrics}


def value(metric: Any) -> Any:
    return None if metric.is_null else getattr(metric, metric.WhichOneof("value"))


def metric(payload: Any, name: str, aliases: dict[int, str] | None = None) -> Any:
    for m in payload.metrics:
        if m.name == name or (aliases is not None and aliases.get(m.alias) == name):
            return m
    raise KeyError(name)


def test_births_data_by_exception_and_close(broker: Broker, tmp_path: Path) -> None:
    sub = Subscriber(broker.port)
    wait_for(sub.subscribed.is_set, 10, "the subscriber")
    app = app_for(broker.port, tmp_path, deadbands={"y1": 0.5})
    node = SparkplugNode(app, app.cfg.sparkplug)  # type: ignore[arg-type]
    node.start()
    try:
        wait_for(lambda: node.status().connected, 10, "the edge node's connection")
        for k in range(7):  # y1 moves 0.1 per sample: inside its 0.5 deadband until k=6
            node.on_snapshot(make_snapshot(k, pv=(0.5 + 0.1 * k, -0.25 - 0.1 * k)))
        wait_for(lambda: len(sub.of("DDATA")) == 6, 10, "6 DDATA")
    finally:
        node.close()
    wait_for(lambda: len(sub.of("NDEATH")) == 1, 10, "the NDEATH of a clean stop")
    sub.close()
    kinds = [m.kind for m in sub.messages]
    assert kinds == ["NBIRTH", "DBIRTH", *["DDATA"] * 6, "DDEATH", "NDEATH"]
    nbirth, dbirth = sub.of("NBIRTH")[0].payload, sub.of("DBIRTH")[0].payload
    assert [p.payload.seq for p in sub.messages[:9]] == list(range(9))
    assert value(metric(nbirth, "bdSeq")) == 0 and value(metric(nbirth, "Node Control/Rebirth")) is False
    assert value(metric(sub.of("NDEATH")[0].payload, "bdSeq")) == 0
    assert sub.messages[0].topic == "spBv1.0/plant/NBIRTH/edge1"
    assert sub.messages[1].topic == "spBv1.0/plant/DBIRTH/edge1/unit"
    pv = metric(dbirth, "Loops/top/PV")
    assert pv.datatype == pb.Double and value(pv) == 0.5
    props = dict(zip(pv.properties.keys, [value_of(v) for v in pv.properties.values]))
    assert props == {"engUnit": "mol%", "engLow": -20.0, "engHigh": 20.0}
    out = metric(dbirth, "Loops/top/OUT")
    assert dict(zip(out.properties.keys, [value_of(v) for v in out.properties.values])) == {
        "engUnit": "lb/min",
        "engLow": -1.9,
        "engHigh": 1.9,
    }
    assert metric(dbirth, "Loops/top/MODE").datatype == pb.String and value(metric(dbirth, "Loops/top/MODE")) == "AUTO"
    assert metric(dbirth, "Network/State").datatype == pb.String
    assert metric(dbirth, "Health/Drivers/plant/Connected").datatype == pb.Boolean
    aliases = names_of(dbirth)
    assert len(set(aliases)) == len(dbirth.metrics) and not set(aliases) & set(names_of(nbirth))
    ddata = [m.payload for m in sub.of("DDATA")]
    # names never in DDATA (aliases only); every sample carries its number
    assert all(not m.name for d in ddata for m in d.metrics)
    assert [value(metric(d, "Health/Sample", aliases)) for d in ddata] == [1, 2, 3, 4, 5, 6]
    bottom = [value(metric(d, "Loops/bottom/PV", aliases)) for d in ddata]  # default deadband 0: every change
    assert bottom == pytest.approx([-0.35, -0.45, -0.55, -0.65, -0.75, -0.85])
    top_pv = [m for d in ddata for m in d.metrics if aliases[m.alias] == "Loops/top/PV"]
    assert [value(m) for m in top_pv] == [pytest.approx(1.1)]  # 0.6 ... 1.0 within 0.5 of 0.5, 1.1 beyond


def value_of(prop: Any) -> Any:
    return getattr(prop, prop.WhichOneof("value"))


def test_broker_killed_and_restarted_replays_in_order(broker: Broker, tmp_path: Path) -> None:
    sub = Subscriber(broker.port, primary_host="scada")
    wait_for(sub.subscribed.is_set, 10, "the subscriber")
    app = app_for(broker.port, tmp_path, primary_host="scada", buffer={"max_messages": 400, "max_age": "1 h"})
    node = SparkplugNode(app, app.cfg.sparkplug)  # type: ignore[arg-type]
    node.start()
    k = 0
    try:
        wait_for(lambda: node.status().connected and node.status().host_online, 10, "the host's STATE online")
        for _ in range(300):  # seq wraps past 255 during the run
            node.on_snapshot(make_snapshot(k, pv=(0.001 * k, 0.0)))
            k += 1
        wait_for(lambda: len(sub.of("DDATA")) == 299, 10, "299 live DDATA")
        broker.stop(kill=True)
        wait_for(lambda: not node.status().connected, 10, "the edge node to see the broker gone")
        outage = list(range(k, k + 300))
        for k in outage:
            node.on_snapshot(make_snapshot(k, pv=(0.001 * k, 0.0)))
        k += 1
        wait_for(lambda: node.status().buffered == 300, 10, "300 samples buffered")
        broker.start()
        wait_for(lambda: node.status().replayed == 300, 20, "the buffer replayed")
        node.on_snapshot(make_snapshot(k, pv=(0.001 * k, 0.0)))
        wait_for(lambda: node.status().published == 300, 10, "a live DDATA after the replay")
        wait_for(lambda: len(sub.of("DDATA")) == 299 + 300 + 1, 10, "the subscriber to see them all")
    finally:
        node.close()
        sub.close()
    msgs = [m for m in sub.messages if m.kind != "STATE"]
    kinds = [m.kind for m in msgs]
    second = kinds.index("NBIRTH", 1)
    assert kinds[:2] == ["NBIRTH", "DBIRTH"] and kinds[second : second + 2] == ["NBIRTH", "DBIRTH"]
    assert set(kinds[2:second]) == {"DDATA"} and "NDATA" not in kinds[:second]
    # seq: 0 at each NBIRTH, +1 mod 256 on every message after it
    for start, end in ((0, second), (second, len(msgs))):
        seqs = [m.payload.seq for m in msgs[start:end] if m.kind not in ("NDEATH",)]
        assert seqs == [i % 256 for i in range(len(seqs))], (start, seqs[:5])
    assert len(msgs[:second]) > 256  # the first session's seq wrapped
    bd = [value(metric(m.payload, "bdSeq")) for m in msgs if m.kind == "NBIRTH"]
    assert bd == [0, 1]
    aliases = names_of(msgs[1].payload)
    after = msgs[second + 2 :]
    historical = [m for m in after if m.kind == "DDATA" and all(x.is_historical for x in m.payload.metrics)]
    samples = [value(metric(m.payload, "Health/Sample", aliases)) for m in historical]
    assert samples == outage  # nothing lost inside the bound, oldest first
    times = [m.payload.timestamp for m in historical]
    assert times == sorted(times)
    live = [m for m in after if m.kind == "DDATA" and m not in historical]
    assert [value(metric(m.payload, "Health/Sample", aliases)) for m in live] == [k]
    assert not any(x.is_historical for m in live for x in m.payload.metrics)
    assert node.status().dropped == 0


def test_buffer_bound_drops_oldest_and_counts(broker: Broker, tmp_path: Path) -> None:
    app = app_for(broker.port, tmp_path, buffer={"max_messages": 10, "max_age": "1 h"})
    broker.stop()
    node = SparkplugNode(app, app.cfg.sparkplug)  # type: ignore[arg-type]
    node.start()
    try:
        for k in range(25):
            node.on_snapshot(make_snapshot(k))
        wait_for(lambda: node.status().buffered == 10, 10, "10 buffered")
        assert node.status().dropped == 15 and node.status().connects == 0
        broker.start()  # the broker comes back: the 10 newest are replayed
        wait_for(lambda: node.status().replayed == 10, 20, "10 replayed")
        assert node.status().dropped == 15 and node.status().buffered == 0
    finally:
        node.close()


def test_buffered_samples_older_than_max_age_are_dropped_at_replay(broker: Broker, tmp_path: Path) -> None:
    app = app_for(broker.port, tmp_path, buffer={"max_messages": 100, "max_age": "1 h"})
    broker.stop()
    node = SparkplugNode(app, app.cfg.sparkplug)  # type: ignore[arg-type]
    node.start()
    now = time.time()
    try:
        for k in range(6):  # taken 2 h ago (older than max_age), then now
            node.on_snapshot(replace(make_snapshot(k), wall_time=now - 7200 if k < 4 else now))
        wait_for(lambda: node.status().buffered == 6, 10, "6 buffered")
        broker.start()
        wait_for(lambda: node.status().replayed == 2, 20, "the 2 recent samples replayed")
        assert node.status().dropped == 4
    finally:
        node.close()


def test_primary_host_offline_holds_data_until_online(broker: Broker, tmp_path: Path) -> None:
    sub = Subscriber(broker.port)
    wait_for(sub.subscribed.is_set, 10, "the subscriber")
    app = app_for(broker.port, tmp_path, primary_host="scada")
    node = SparkplugNode(app, app.cfg.sparkplug)  # type: ignore[arg-type]
    node.start()
    state = "spBv1.0/STATE/scada"
    try:
        wait_for(lambda: node.status().connected, 10, "connection")
        node.on_snapshot(make_snapshot(0))
        wait_for(lambda: node.status().buffered == 1, 10, "the first sample held: no host yet")
        assert not sub.of("NBIRTH")
        sub.client.publish(state, b'{"online": true, "timestamp": 1}', qos=1, retain=True).wait_for_publish(5)
        wait_for(lambda: len(sub.of("DBIRTH")) == 1, 10, "births once the host is online")
        wait_for(lambda: len(sub.of("DDATA")) == 1, 10, "the held sample 0 replayed after them")
        sub.client.publish(state, b'{"online": false, "timestamp": 2}', qos=1, retain=True).wait_for_publish(5)
        wait_for(lambda: not node.status().born, 10, "the edge to see the host offline")
        for k in (1, 2, 3):
            node.on_snapshot(make_snapshot(k))
        wait_for(lambda: node.status().buffered == 3, 10, "3 samples held")
        assert len(sub.of("DDATA")) == 1
        sub.client.publish(state, b'{"online": true, "timestamp": 3}', qos=1, retain=True).wait_for_publish(5)
        wait_for(lambda: node.status().replayed == 4, 10, "the held samples replayed")
        wait_for(lambda: len(sub.of("DDATA")) == 4, 10, "the subscriber to see them")
    finally:
        node.close()
        sub.close()
    assert [m.kind for m in sub.messages if m.kind in ("NBIRTH", "DBIRTH")] == ["NBIRTH", "DBIRTH"] * 2
    aliases = names_of(sub.of("DBIRTH")[0].payload)
    held = [value(metric(m.payload, "Health/Sample", aliases)) for m in sub.of("DDATA")]
    assert held == [0, 1, 2, 3] and all(x.is_historical for m in sub.of("DDATA") for x in m.payload.metrics)


def test_rebirth_on_ncmd(broker: Broker, tmp_path: Path) -> None:
    sub = Subscriber(broker.port)
    wait_for(sub.subscribed.is_set, 10, "the subscriber")
    app = app_for(broker.port, tmp_path)
    node = SparkplugNode(app, app.cfg.sparkplug)  # type: ignore[arg-type]
    node.start()
    try:
        wait_for(lambda: node.status().connected, 10, "connection")
        node.on_snapshot(make_snapshot(0))
        node.on_snapshot(make_snapshot(1))
        wait_for(lambda: len(sub.of("DDATA")) == 1, 10, "a DDATA")
        cmd = pb.Payload(timestamp=1)
        cmd.metrics.add(name="Node Control/Rebirth", datatype=pb.Boolean, boolean_value=True)
        sub.publish("spBv1.0/plant/NCMD/edge1", cmd.SerializeToString())
        wait_for(lambda: node.status().births == 2, 10, "the rebirth")
        node.on_snapshot(make_snapshot(2))
        wait_for(lambda: len(sub.of("DDATA")) == 2, 10, "a DDATA after the rebirth")
    finally:
        node.close()
        sub.close()
    msgs = [m for m in sub.messages if m.kind != "NCMD"]
    assert [m.kind for m in msgs[:6]] == ["NBIRTH", "DBIRTH", "DDATA", "NBIRTH", "DBIRTH", "DDATA"]
    assert [m.payload.seq for m in msgs[3:6]] == [0, 1, 2]
    assert value(metric(msgs[3].payload, "bdSeq")) == 0  # the same session: the same bdSeq
    assert value(metric(msgs[4].payload, "Health/Sample")) == 1


def _dcmd(name: str, **field: Any) -> bytes:
    p = pb.Payload(timestamp=1)
    p.metrics.add(name=name, **field)
    return p.SerializeToString()


def test_dcmd_refused_unless_enabled_then_applied_and_audited(broker: Broker, tmp_path: Path) -> None:
    sub = Subscriber(broker.port)
    wait_for(sub.subscribed.is_set, 10, "the subscriber")
    app = app_for(broker.port, tmp_path, commands=["Loops/top/MODE", "Loops/top/SP"])
    node = SparkplugNode(app, app.cfg.sparkplug)  # type: ignore[arg-type]
    node.start()
    topic = "spBv1.0/plant/DCMD/edge1/unit"
    try:
        wait_for(lambda: node.status().connected, 10, "connection")
        node.on_snapshot(make_snapshot(0))
        wait_for(lambda: len(sub.of("DBIRTH")) == 1, 10, "DBIRTH")
        aliases = {n: a for a, n in names_of(sub.of("DBIRTH")[0].payload).items()}
        sub.publish(topic, _dcmd("Loops/bottom/MODE", datatype=pb.String, string_value="MAN"))  # not enabled
        sub.publish(topic, _dcmd("", alias=aliases["Loops/top/MODE"], datatype=pb.String, string_value="MAN"))
        sub.publish(topic, _dcmd("Loops/top/SP", datatype=pb.Double, double_value=1.0))  # remote SP: refused
        k = 1

        def audited() -> bool:
            nonlocal k
            node.on_snapshot(make_snapshot(k))  # the control task applies DCMDs at each sample
            k += 1
            return len(app.operator.history) == 1 and len(app.inbox._queue) == 2

        wait_for(audited, 10, "the DCMDs taken")
        outcomes = app.operator.apply(app.inbox.drain(), 60.0)  # what the runtime does at the next sample
    finally:
        node.close()
        sub.close()
    assert [(o.command.node, o.accepted) for o in outcomes] == [("Loops/top/MODE", True), ("Loops/top/SP", False)]
    assert app.operator.manual == [True, False]
    lines = [json.loads(line) for line in (tmp_path / "audit.jsonl").read_text().splitlines()]
    assert [(r["source"], r["node"], r["what"], r["new"], r["accepted"]) for r in lines] == [
        ("sparkplug", "Loops/bottom/MODE", "mode", "MAN", False),
        ("sparkplug", "Loops/top/MODE", "mode", "MAN", True),
        ("sparkplug", "Loops/top/SP", "setpoint", 1.0, False),
    ]
    assert "not enabled" in lines[0]["reason"] and "remote" in lines[2]["reason"]


def test_config_errors_name_key_and_line(write_config: Any) -> None:
    from edge.errors import ConfigError

    text = SIM.read_text() + (
        "sparkplug:\n  group_id: a/b\n  edge_node_id: e\n  commands: [Loops/top/PVX]\n"
        "  deadbands: {nope: 1.0}\n  colour: red\n"
    )
    path = write_config(text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    n = len(SIM.read_text().splitlines())
    assert f"cfg.yaml:{n + 2}: sparkplug.group_id: " in msg and "topic level" in msg
    assert f"cfg.yaml:{n + 6}: sparkplug.colour: unknown key" in msg
    ok = write_config(
        SIM.read_text() + "sparkplug:\n  group_id: g\n  edge_node_id: e\n  commands: [Loops/top/PVX]\n"
        "  deadbands: {nope: 1.0}\n",
        "b.yaml",
    )
    with pytest.raises(ConfigError) as err:
        load_config(ok)
    msg = str(err.value)
    assert f"b.yaml:{n + 4}: sparkplug.commands[0]: 'Loops/top/PVX' is not a writable metric" in msg
    assert f"b.yaml:{n + 5}: sparkplug.deadbands.nope: 'nope' is neither a tag nor a metric name" in msg


def test_shipped_config_validates() -> None:
    cfg = load_config(ROOT / "config" / "woodberry-sparkplug.yaml")
    assert cfg.sparkplug is not None and cfg.sparkplug.port == 1883
