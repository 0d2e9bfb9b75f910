"""Heartbeats both ways: the edge's counter each sample; the DCS's counter (a face node
written by a client, or a tag) that stops -> the loops shed; it resumes -> they restore."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
from asyncua import ua
from face_fixtures import client_for, face_rig, node

from edge.build import build_drivers
from edge.clock import SimClock
from edge.config import load_config
from edge.face.server import start_face
from edge.runtime import ControlApp

SHED = """
heartbeat: {source: node, shed_after: 3 min}
shed:
  bottom: {on_shed: value, value: 0.5, on_restore: wait}
"""


async def test_dcs_heartbeat_stops_loops_shed_then_restore(tmp_path: Path) -> None:
    async with face_rig(tmp_path, SHED) as rig, client_for(rig, "otto") as dcs:
        hb = await node(dcs, "Edge.Health.DcsHeartbeat")
        edge_hb = await node(dcs, "Edge.Health.Heartbeat")
        await (await node(dcs, "Edge.Loops.top.SP")).write_value(ua.Variant(1.0, ua.VariantType.Double))
        for count in range(1, 7):  # the DCS counts: no shed
            await hb.write_value(ua.Variant(count, ua.VariantType.UInt32))
            await rig.step(1)
            assert await edge_hb.read_value() == rig.k  # and the edge's own counter moves every sample
        snap = rig.app.last_snapshot
        assert snap is not None and [lp.mode for lp in snap.loops] == ["AUTO", "AUTO"]
        assert await hb.read_value() == 6  # what the DCS wrote, read back
        assert rig.face.shed is not None and not rig.face.shed.shed
        # the DCS stops: after shed_after (3 samples) the loops shed, applied at the next sample
        await rig.step(3)
        assert rig.face.shed.shed and await (await node(dcs, "Edge.Health.Shed")).read_value() is True
        held = rig.app.last_snapshot.loops[0].out
        await rig.step(1)
        top, bottom = rig.app.last_snapshot.loops
        assert top.mode == "MAN" and top.out == pytest.approx(held)  # hold: MAN at the last output
        assert bottom.mode == "MAN" and bottom.out == pytest.approx(0.5)  # value: MAN at the safe value
        await rig.step(2)
        # the DCS is back: top (auto) returns to AUTO bumplessly, bottom (wait) stays in MAN
        await hb.write_value(ua.Variant(99, ua.VariantType.UInt32))
        await rig.step(1)
        assert not rig.face.shed.shed
        await rig.step(1)
        top, bottom = rig.app.last_snapshot.loops
        assert top.mode == "AUTO" and abs(top.out - held) < 0.06
        assert bottom.mode == "MAN" and bottom.out == pytest.approx(0.5)
        shed_lines = [(r["target"], r["new"]) for r in rig.audit() if r["source"] == "face shed"]
        assert shed_lines == [("top", "MAN"), ("bottom", "MAN"), ("bottom", 0.5), ("top", "AUTO")]


async def test_hand_back_stops_writing_the_output(tmp_path: Path) -> None:
    # the DCS heartbeat is tag d, which never changes here: the loops shed after 2 samples
    extra = """
    heartbeat: {source: tag, tag: d, shed_after: 2 min}
    shed:
      top: {on_shed: handback}
    """
    async with face_rig(tmp_path, extra) as rig, client_for(rig, "otto") as client:
        plant = rig.app.drivers["plant"].host  # type: ignore[attr-defined]
        await rig.step(4)
        assert rig.face.shed is not None and rig.face.shed.shed
        assert rig.app.handed_back == {"u1"}
        written = float(plant.u[0])
        await (await node(client, "Edge.Loops.top.OUT")).write_value(ua.Variant(0.7, ua.VariantType.Double))
        await rig.step(2)
        top = rig.app.last_snapshot.loops[0]  # type: ignore[union-attr]
        assert top.mode == "MAN" and top.out == pytest.approx(0.7)  # the edge's view moves
        assert float(plant.u[0]) == written  # but the output is the DCS's: not written


async def test_the_edge_writes_its_counter_to_a_dcs_tag(tmp_path: Path) -> None:
    """``heartbeat.write_tag``: the sample counter goes out through a driver with the outputs."""
    text = """
    sample_period: 1 min
    drivers:
      plant:
        type: simulator
        options:
          scenario: none
          plant:
            model: null
            outputs: [y1]
            manipulated: [u1, hb]
            disturbances: []
            channels: [[{gain: 1.0, tau: 5 min, delay: 1 min}, null]]
    tags:
      y1: {driver: plant, address: y1, limits: [-20, 20]}
      u1: {driver: plant, address: u1, writable: true, readback: true, limits: [-5, 5]}
      hb: {driver: plant, address: hb, writable: true, limits: [0, 9]}
    loops:
      - {name: top, pv: y1, sp: 0.0, out: u1, kc: 0.2, ti: 4 min}
    face:
      port: 0
      security: [none]
      heartbeat: {write_tag: hb, shed_after: 60 min}
    """
    (tmp_path / "cfg.yaml").write_text(textwrap.dedent(text), encoding="utf-8")
    cfg = load_config(tmp_path / "cfg.yaml")
    clock = SimClock()
    app = ControlApp(cfg, clock, build_drivers(cfg, clock))
    face = await start_face(app)
    plant = app.drivers["plant"].host  # type: ignore[attr-defined]
    seen = []
    try:
        await app.io.activate()
        for k in range(1, 13):
            await clock.sleep_until(k * 60.0)
            await app.sample(k, k * 60.0)
            seen.append(float(plant.u[1]))
    finally:
        await app.shutdown()
        app.observers.close()
        await face.stop()
    # sample 1 writes nothing yet; then the counter, wrapping below the tag's upper limit 9
    assert seen == [0.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 0.0, 1.0, 2.0]
