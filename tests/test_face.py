"""The face over the loopback with asyncua's client: browse, read values and qualities,
operator commands applied bumplessly at the next sample, role and range refusals, an
untrusted client certificate, the audit file."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from asyncua import Client, ua
from face_fixtures import MIN, client_for, config_text, face_rig, node, until
from prometheus_client.parser import text_string_to_metric_families

from edge.build import build_drivers
from edge.clock import SimClock
from edge.config import load_config
from edge.face.server import MODES, start_face
from edge.metrics import RECOMMISSION_PHASES, Metrics
from edge.neural.config import RecommissionConfig
from edge.recommission import Recommissioner
from edge.runtime import ControlApp
from edge.training import adapt_responses, pi_step_responses, wood_berry_loops
from sim.plant_config import PlantOptions
from sim.scenarios import training_pattern


def _metric(text: str, sample: str) -> float:
    """The value of one exposition line, e.g. ``edge_network_recommission_phase{phase="idle"}``."""
    match = re.search(rf"^{re.escape(sample)} (\S+)$", text, re.MULTILINE)
    assert match, f"{sample} not in the metrics"
    return float(match.group(1))


LOOP_CHILDREN = {
    "PV", "SP", "OUT", "OUT_P", "OUT_I", "OUT_D", "OUT_N", "MODE", "RequestedMode", "FailsafeReason",
    "PVQuality", "SPQuality", "OutLow", "OutHigh", "Kc", "Ti", "Td", "Shed",
}  # fmt: skip


async def test_browse_and_read_every_loop(tmp_path: Path) -> None:
    # y2 (bottom's PV) is BAD from the start: a Bad StatusCode, not a number
    faults = "[{tag: y2, start: 0 min, end: 1000 min, kind: bad}]"
    async with face_rig(tmp_path, faults=faults) as rig, client_for(rig, "vera") as client:
        await rig.step(2)
        snap = rig.app.last_snapshot
        assert snap is not None
        ns = await client.get_namespace_index("urn:edge-controller:face")
        edge = await client.nodes.objects.get_child(ua.QualifiedName("Edge", ns))
        names = {(await n.read_browse_name()).Name for n in await edge.get_children()}
        assert {"Loops", "Network", "Health"} <= names
        loops = await edge.get_child(ua.QualifiedName("Loops", ns))
        assert {(await n.read_browse_name()).Name for n in await loops.get_children()} == {"top", "bottom"}
        for i, name in enumerate(("top", "bottom")):
            obj = await loops.get_child(ua.QualifiedName(name, ns))
            assert {(await n.read_browse_name()).Name for n in await obj.get_children()} == LOOP_CHILDREN
            lp = snap.loops[i]
            out = await (await node(client, f"Edge.Loops.{name}.OUT")).read_data_value()
            assert out.Value.Value == pytest.approx(lp.out)
            assert out.SourceTimestamp.timestamp() <= snap.wall_time + 1e-3  # when the edge saw it change
            mode = await (await node(client, f"Edge.Loops.{name}.MODE")).read_value()
            assert MODES[mode] == lp.mode
            assert await (await node(client, f"Edge.Loops.{name}.Kc")).read_value() == pytest.approx(lp.kc)
            assert await (await node(client, f"Edge.Loops.{name}.Ti")).read_value() == pytest.approx(lp.ti)
            rng = await (await node(client, f"Edge.Loops.{name}.PV")).get_child(ua.QualifiedName("EURange", 0))
            assert (await rng.read_value()).High == 20.0
            eu = await (await node(client, f"Edge.Loops.{name}.PV")).get_child(ua.QualifiedName("EngineeringUnits", 0))
            assert (await eu.read_value()).DisplayName.Text == "mol%"
        top_pv = await (await node(client, "Edge.Loops.top.PV")).read_data_value()
        assert top_pv.StatusCode.is_good() and top_pv.Value.Value == pytest.approx(snap.loops[0].pv)
        bottom_pv = await (await node(client, "Edge.Loops.bottom.PV")).read_data_value(raise_on_bad_status=False)
        assert bottom_pv.StatusCode.is_bad()
        assert await (await node(client, "Edge.Loops.bottom.PVQuality")).read_value() == "BAD"
        assert MODES[await (await node(client, "Edge.Loops.bottom.MODE")).read_value()] == "FAILSAFE"
        assert "y2" in await (await node(client, "Edge.Loops.bottom.FailsafeReason")).read_value()
        # the enumeration carries its EnumStrings
        dtype = client.get_node(await (await node(client, "Edge.Loops.top.MODE")).read_data_type())
        strings = await (await dtype.get_child(ua.QualifiedName("EnumStrings", 0))).read_value()
        assert [s.Text for s in strings] == list(MODES)
        # health and network
        assert await (await node(client, "Edge.Health.Sample")).read_value() == 2
        heartbeat = await (await node(client, "Edge.Health.Heartbeat")).read_data_value()
        assert heartbeat.Value.Value == 2  # changes every sample, stamped with the sample's time
        assert heartbeat.SourceTimestamp.timestamp() == pytest.approx(snap.wall_time, abs=1e-3)
        alarms = await (await node(client, "Edge.Health.Alarms")).read_value()
        assert any("bottom" in a for a in alarms)
        assert (
            await (await node(client, "Edge.Health.Drivers.plant.State")).read_value()
            == snap.health.drivers["plant"].state
        )
        assert await (await node(client, "Edge.Network.State")).read_value() == 0  # NONE: not configured


async def test_operator_changes_sp_and_mode_bumplessly(tmp_path: Path) -> None:
    async with face_rig(tmp_path) as rig, client_for(rig, "otto") as client:
        await rig.step(1)
        await (await node(client, "Edge.Loops.top.SP")).write_value(ua.Variant(1.0, ua.VariantType.Double))
        await rig.step(1)
        assert rig.app.last_snapshot is not None and rig.app.last_snapshot.loops[0].sp == 1.0
        await rig.step(5)
        held = rig.app.last_snapshot.loops[0].out
        await (await node(client, "Edge.Loops.top.MODE")).write_value(ua.Variant(1, ua.VariantType.Int32))
        await rig.step(1)
        lp = rig.app.last_snapshot.loops[0]
        assert lp.mode == "MAN" and lp.out == pytest.approx(held)  # bumpless: MAN starts at the held output
        assert MODES[await (await node(client, "Edge.Loops.top.MODE")).read_value()] == "MAN"
        await (await node(client, "Edge.Loops.top.OUT")).write_value(ua.Variant(0.3, ua.VariantType.Double))
        await rig.step(1)
        assert rig.app.last_snapshot.loops[0].out == pytest.approx(0.3)
        await (await node(client, "Edge.Loops.top.MODE")).write_value(ua.Variant(0, ua.VariantType.Int32))
        await rig.step(1)
        lp = rig.app.last_snapshot.loops[0]
        # back in AUTO from 0.3: one PI increment, not a jump to kc * e + integral (e ~ 1, kc 0.2)
        assert lp.mode == "AUTO" and abs(lp.out - 0.3) < 0.06
        records = [r for r in rig.audit() if r["user"] == "otto"]
        assert [(r["node"], r["new"], r["accepted"]) for r in records] == [
            ("Edge.Loops.top.SP", 1.0, True),
            ("Edge.Loops.top.MODE", "MAN", True),
            ("Edge.Loops.top.OUT", 0.3, True),
            ("Edge.Loops.top.MODE", "AUTO", True),
        ]
        assert records[1]["old"] == "AUTO" and all(r["source"] == "face" and r["time"] > 0 for r in records)


async def test_viewer_write_is_refused_and_audited(tmp_path: Path) -> None:
    async with face_rig(tmp_path) as rig, client_for(rig, "vera") as client:
        await rig.step(1)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await (await node(client, "Edge.Loops.top.SP")).write_value(ua.Variant(2.0, ua.VariantType.Double))
        await rig.step(1)
        assert rig.app.last_snapshot is not None and rig.app.last_snapshot.loops[0].sp == 0.0
        (record,) = rig.audit()
        assert record["user"] == "vera" and record["node"] == "Edge.Loops.top.SP" and record["new"] == 2.0
        assert not record["accepted"] and record["reason"].startswith("BadUserAccessDenied")


async def test_operator_may_not_switch_learning_or_call_checkpoint(tmp_path: Path) -> None:
    async with face_rig(tmp_path) as rig, client_for(rig, "otto") as client:
        await rig.step(1)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await (await node(client, "Edge.Network.Learning")).write_value(ua.Variant(True, ua.VariantType.Boolean))
        net = await node(client, "Edge.Network")
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await net.call_method(await node(client, "Edge.Network.SaveCheckpoint"))
        reasons = [(r["node"], r["accepted"], r["reason"].split(":")[0]) for r in rig.audit()]
        assert reasons == [
            ("Edge.Network.Learning", False, "BadUserAccessDenied"),
            ("Edge.Network.SaveCheckpoint", False, "BadUserAccessDenied"),
        ]


async def test_engineer_checkpoint_without_a_network_is_not_supported(tmp_path: Path) -> None:
    async with face_rig(tmp_path) as rig, client_for(rig, "erin") as client:
        await rig.step(1)
        net = await node(client, "Edge.Network")
        with pytest.raises(ua.uaerrors.BadNotSupported):
            await net.call_method(await node(client, "Edge.Network.SaveCheckpoint"))
        (record,) = rig.audit()
        assert record["user"] == "erin" and record["reason"].startswith("BadNotSupported")


async def test_writes_outside_limits_are_refused(tmp_path: Path) -> None:
    async with face_rig(tmp_path) as rig, client_for(rig, "otto") as client:
        await rig.step(1)
        with pytest.raises(ua.uaerrors.BadOutOfRange):
            await (await node(client, "Edge.Loops.top.OUT")).write_value(ua.Variant(5.0, ua.VariantType.Double))
        with pytest.raises(ua.uaerrors.BadOutOfRange):
            await (await node(client, "Edge.Loops.top.SP")).write_value(ua.Variant(25.0, ua.VariantType.Double))
        with pytest.raises(ua.uaerrors.BadOutOfRange):  # FAILSAFE is a state, not a command
            await (await node(client, "Edge.Loops.top.MODE")).write_value(ua.Variant(2, ua.VariantType.Int32))
        with pytest.raises(ua.uaerrors.BadTypeMismatch):
            await (await node(client, "Edge.Loops.top.SP")).write_value(ua.Variant("1", ua.VariantType.String))
        await rig.step(1)
        lp = rig.app.last_snapshot.loops[0]  # type: ignore[union-attr]
        assert lp.sp == 0.0 and lp.mode == "AUTO"
        records = rig.audit()
        assert [(r["node"], r["accepted"], r["reason"].split(":")[0]) for r in records] == [
            ("Edge.Loops.top.OUT", False, "BadOutOfRange"),
            ("Edge.Loops.top.SP", False, "BadOutOfRange"),
            ("Edge.Loops.top.MODE", False, "BadOutOfRange"),
            ("Edge.Loops.top.SP", False, "BadTypeMismatch"),
        ]
        assert records[0]["new"] == 5.0 and records[0]["old"] == pytest.approx(lp.out, abs=1.0)


async def test_untrusted_client_certificate_is_refused_and_lands_in_rejected(tmp_path: Path) -> None:
    async with face_rig(tmp_path, trust=False) as rig:
        with pytest.raises(Exception):  # noqa: B017  asyncua closes the channel: the exact error varies
            async with client_for(rig, "otto"):
                pass
        rejected = list(rig.face.pki.rejected.glob("*.der"))
        assert [p.name.split(" ")[0] for p in rejected] == ["dcs"]
        # the operator trusts it by moving the file: the next connection is accepted
        rejected[0].replace(rig.face.pki.trusted / rejected[0].name)
        async with client_for(rig, "otto") as client:
            await rig.step(1)
            assert await (await node(client, "Edge.Health.Sample")).read_value() == 1


async def test_wrong_password_is_refused(tmp_path: Path) -> None:
    async with face_rig(tmp_path) as rig:
        from face_fixtures import PASSWORDS

        PASSWORDS["mallory"] = "x"
        try:
            with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                async with client_for(rig, "mallory"):
                    pass
        finally:
            del PASSWORDS["mallory"]


class _Changes:
    def __init__(self) -> None:
        self.seen: list[tuple[str, object, float]] = []

    def datachange_notification(self, n: object, val: object, data: object) -> None:
        dv = data.monitored_item.Value  # type: ignore[attr-defined]
        self.seen.append((str(n), val, dv.SourceTimestamp.timestamp()))

    def has(self, name: str, value: object) -> bool:
        return any(n == name and v == value for n, v, _ in self.seen)


async def test_subscription_is_notified_each_sample_with_the_sample_time(tmp_path: Path) -> None:
    async with face_rig(tmp_path) as rig, client_for(rig, "otto") as client:
        await rig.step(1)
        changes = _Changes()
        sub = await client.create_subscription(20, changes)
        heartbeat = await node(client, "Edge.Health.Heartbeat")
        sp = await node(client, "Edge.Loops.top.SP")
        await sub.subscribe_data_change([heartbeat, sp])
        await until(lambda: len(changes.seen) >= 2, "the initial values")
        await (await node(client, "Edge.Loops.top.SP")).write_value(ua.Variant(1.5, ua.VariantType.Double))
        for _ in range(3):
            await rig.step(1)
            await until(lambda: changes.has(str(heartbeat), rig.k), "the heartbeat")
        values = [v for n, v, _ in changes.seen if n == str(heartbeat)]
        assert values == [1, 2, 3, 4]
        assert [v for n, v, _ in changes.seen if n == str(sp)] == [0.0, 1.5]  # unchanged values are not re-sent
        stamp = next(t for n, v, t in changes.seen if n == str(heartbeat) and v == 4)
        assert stamp == pytest.approx(rig.app.last_snapshot.wall_time, abs=1e-3)  # type: ignore[union-attr]
        await sub.delete()
        await rig.step(1)  # no longer monitored: reads are answered from the newest snapshot
        assert await heartbeat.read_value() == 5


async def test_engineer_changes_a_tuning_bumplessly_operator_may_not(tmp_path: Path) -> None:
    async with face_rig(tmp_path) as rig, client_for(rig, "erin") as erin, client_for(rig, "otto") as otto:
        await rig.step(1)
        await (await node(erin, "Edge.Loops.top.SP")).write_value(ua.Variant(1.0, ua.VariantType.Double))
        await rig.step(4)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await (await node(otto, "Edge.Loops.top.Kc")).write_value(ua.Variant(0.4, ua.VariantType.Double))
        with pytest.raises(ua.uaerrors.BadOutOfRange):  # the sign of kc sets the action: not from the face
            await (await node(erin, "Edge.Loops.top.Kc")).write_value(ua.Variant(-0.2, ua.VariantType.Double))
        with pytest.raises(ua.uaerrors.BadOutOfRange):
            await (await node(erin, "Edge.Loops.top.Ti")).write_value(ua.Variant(0.0, ua.VariantType.Double))
        before = rig.app.last_snapshot
        assert before is not None
        await (await node(erin, "Edge.Loops.top.Kc")).write_value(ua.Variant(0.4, ua.VariantType.Double))
        await rig.step(1)
        lp = rig.app.last_snapshot.loops[0]  # type: ignore[union-attr]
        assert lp.kc == 0.4 and await (await node(erin, "Edge.Loops.top.Kc")).read_value() == 0.4
        # bumpless: the integral absorbs the change of Up, so the output moves by the velocity-form PI
        # increment with the new kc, not by that plus (kc_new - kc_old) * e (the bump, ~0.12 here)
        e0, e1 = before.loops[0].sp - before.loops[0].pv, lp.sp - lp.pv
        increment = 0.4 * (e1 - e0) + 0.4 * 60.0 / lp.ti * e1
        assert lp.out - before.loops[0].out == pytest.approx(increment, abs=0.01)
        assert abs((0.4 - 0.2) * e0) > 0.1
        tuning = [
            (r["user"], r["new"], r["accepted"], r["reason"].split(":")[0])
            for r in rig.audit()
            if r["what"] == "tuning"
        ]
        assert tuning == [
            ("otto", 0.4, False, "BadUserAccessDenied"),
            ("erin", -0.2, False, "BadOutOfRange"),
            ("erin", 0.0, False, "BadOutOfRange"),
            ("erin", 0.4, True, ""),
        ]


async def test_network_switches_and_checkpoint_from_the_face(tmp_path: Path) -> None:
    checkpoint = tmp_path / "net.npz"
    neural = f"neural: {{preset: lee-park-2000-ff2, checkpoint: {checkpoint}, checkpoint_interval: 600 min}}"
    async with (
        face_rig(tmp_path, top_extra=neural) as rig,
        client_for(rig, "otto") as otto,
        client_for(rig, "erin") as erin,
    ):
        await rig.step(1)
        state = await node(otto, "Edge.Network.State")
        from edge.face.server import NETWORK_STATES

        await (await node(otto, "Edge.Network.Enable")).write_value(ua.Variant(False, ua.VariantType.Boolean))
        await rig.step(1)
        assert NETWORK_STATES[await state.read_value()] == "OFF"
        assert await (await node(otto, "Edge.Network.Enable")).read_value() is False
        await (await node(otto, "Edge.Network.Enable")).write_value(ua.Variant(True, ua.VariantType.Boolean))
        await rig.step(1)
        assert NETWORK_STATES[await state.read_value()] == "LEARNING"
        await (await node(erin, "Edge.Network.Learning")).write_value(ua.Variant(False, ua.VariantType.Boolean))
        await rig.step(1)
        assert NETWORK_STATES[await state.read_value()] == "FROZEN"
        assert "erin" in await (await node(otto, "Edge.Network.Reason")).read_value()
        assert len(await (await node(otto, "Edge.Network.Share")).read_value()) == 2
        assert not checkpoint.exists()
        net = await node(erin, "Edge.Network")
        saved = await net.call_method(await node(erin, "Edge.Network.SaveCheckpoint"))
        assert saved == str(checkpoint) and checkpoint.exists()
        await rig.step(1)
        assert await (await node(otto, "Edge.Network.LastCheckpoint")).read_value() == 3 * 60.0
        records = [(r["user"], r["node"], r["new"], r["accepted"]) for r in rig.audit() if r["source"] == "face"]
        assert records == [
            ("otto", "Edge.Network.Enable", "OFF", True),
            ("otto", "Edge.Network.Enable", "LEARNING", True),
            ("erin", "Edge.Network.Learning", "FROZEN", True),
            ("erin", "Edge.Network.SaveCheckpoint", "save checkpoint", True),
        ]


async def test_security_none_only_by_name_with_a_warning_and_anonymous_reads_only(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    text = config_text(tmp_path).replace(f"  users_file: {tmp_path / 'users.txt'}\n", "  security: [none]\n")
    (tmp_path / "cfg.yaml").write_text(text, encoding="utf-8")
    cfg = load_config(tmp_path / "cfg.yaml")
    clock = SimClock()
    app = ControlApp(cfg, clock, build_drivers(cfg, clock))
    with caplog.at_level("WARNING", logger="edge.face"):
        face = await start_face(app)
    try:
        assert any("security 'none'" in r.getMessage() for r in caplog.records)
        assert not (tmp_path / "face-pki").exists()  # no certificate needed, none made
        client = Client(face.endpoint, timeout=5)
        await client.connect()
        try:
            ns = await client.get_namespace_index("urn:edge-controller:face")
            sp = client.get_node(ua.NodeId("Edge.Loops.top.SP", ns))  # type: ignore[arg-type]
            with pytest.raises(ua.uaerrors.BadUserAccessDenied):  # anonymous: a viewer
                await sp.write_value(ua.Variant(1.0, ua.VariantType.Double))
        finally:
            await client.disconnect()
    finally:
        await face.stop()


def test_published_values_are_not_deep_copied_and_encode_as_plain_datavalues() -> None:
    """asyncua deep-copies every notified DataValue in case its writer changes it later;
    the face's values are built afresh per write and never changed, so they answer
    deepcopy with themselves (~70 % of the face's publishing time before,
    benchmarks/results/face_cost.md), and a notification carrying one is the same bytes
    as with a plain DataValue (a Bad one too: null value, the StatusCode kept)."""
    import copy
    from datetime import UTC, datetime

    from asyncua.common.utils import Buffer
    from asyncua.ua.ua_binary import struct_from_binary, struct_to_binary

    from edge.face.server import _datavalue

    when = datetime(2026, 12, 14, 9, 0, 0, 250000, tzinfo=UTC)
    for value, vtype, status in (
        (1.5, ua.VariantType.Double, None),
        ([0.25, 0.5], ua.VariantType.Double, None),
        (2.0, ua.VariantType.Double, ua.StatusCode(ua.UInt32(ua.StatusCodes.Bad))),
    ):
        published = _datavalue(value, vtype, status, when)
        assert copy.deepcopy(published) is published
        bad = status is not None
        plain = ua.DataValue(
            ua.Variant(None, ua.VariantType.Null) if bad else ua.Variant(value, vtype),
            status or ua.StatusCode(),
            when,  # type: ignore[arg-type]
            when,  # type: ignore[arg-type]
        )
        wire = struct_to_binary(ua.MonitoredItemNotification(ClientHandle=7, Value=published))
        assert wire == struct_to_binary(ua.MonitoredItemNotification(ClientHandle=7, Value=plain))
        back = struct_from_binary(ua.MonitoredItemNotification, Buffer(wire)).Value
        assert back.SourceTimestamp == when and back.StatusCode.is_bad() == bad
        assert back.Value.Value == (None if bad else value)


async def test_a_node_is_written_at_its_fastest_subscribers_interval(tmp_path: Path) -> None:
    """A faceplate subscribed at 3 min over 1-min samples needs the heartbeat written every
    third sample, the newest value each time (asyncua notifies on each write, delivers at
    the interval); a second client at 20 ms on the same node makes it every sample again,
    and that client is notified of each sample."""
    async with face_rig(tmp_path) as rig, client_for(rig, "vera") as slow, client_for(rig, "otto") as fast:
        aspace = rig.face._srv().iserver.aspace
        nodeid = ua.NodeId("Edge.Health.Heartbeat", rig.face.ns)  # type: ignore[arg-type]

        def held() -> int:
            return aspace.read_attribute_value(nodeid, ua.AttributeIds.Value).Value.Value  # type: ignore[no-any-return]

        await rig.step(1)
        sub = await slow.create_subscription(180_000, _Changes())
        await sub.subscribe_data_change([await node(slow, "Edge.Health.Heartbeat")])
        assert rig.face.intervals.interval(nodeid) == 180.0
        seen = []
        for _ in range(7):
            await rig.step(1)
            seen.append(held())
        assert seen == [2, 2, 2, 5, 5, 5, 8], seen  # samples 2..8: written at 2 (new item), 5, 8

        changes = _Changes()
        sub2 = await fast.create_subscription(20, changes)
        heartbeat = await node(fast, "Edge.Health.Heartbeat")
        await sub2.subscribe_data_change([heartbeat])
        assert rig.face.intervals.interval(nodeid) == pytest.approx(0.02)
        for _ in range(3):
            await rig.step(1)
            assert held() == rig.k
            await until(lambda: changes.has(str(heartbeat), rig.k), f"heartbeat {rig.k} at the fast client")
        await sub2.delete()  # a whole subscription: asyncua sends no item Delete; the next sample notices
        await rig.step(1)
        assert rig.face.intervals.interval(nodeid) == 180.0  # the slow one again
        written = held()
        await rig.step(1)
        assert held() == written  # not due yet


async def test_the_guards_ratio_and_level_per_loop_beside_the_ise_ratio(tmp_path: Path) -> None:
    """The performance guard on the face, from the runtime's Snapshot: active once it has
    recorded responses, NaN per loop before its first check, then the guard's own ratio and
    level (read lazily, and notified once to a subscriber: NaN that stays NaN is not re-sent);
    the metrics of the same run show the same numbers."""
    async with face_rig(tmp_path, top_extra="neural: {preset: lee-park-2000-ff2}") as rig, client_for(rig, "otto") as c:
        assert rig.app.wiring is not None
        guard = rig.app.wiring.controller.perf_guard
        assert guard is not None
        guard.set_responses(pi_step_responses(PlantOptions(), wood_berry_loops(MIN), dt=MIN), "test")
        metrics = Metrics()
        rig.app.observers.add(metrics)
        await rig.step(1)
        active, ratio, level = [await node(c, f"Edge.Network.{n}") for n in ("GuardActive", "GuardRatio", "GuardLevel")]
        assert await active.read_value() is True
        assert all(math.isnan(v) for v in await ratio.read_value() + await level.read_value())
        changes = _Changes()
        sub = await c.create_subscription(20, changes)
        heartbeat = await node(c, "Edge.Health.Heartbeat")  # every sample: all of a sample's changes are in
        await sub.subscribe_data_change([level, heartbeat])
        await until(lambda: changes.has(str(heartbeat), rig.k), "the initial values")
        await (await node(c, "Edge.Loops.top.SP")).write_value(ua.Variant(1.0, ua.VariantType.Double))
        for _ in range(30):  # the guard checks every 10 samples; the step makes it judge
            await rig.step(1)
            if guard.last_ratio is not None:
                break
        assert guard.last_ratio is not None and guard.last_level is not None
        np.testing.assert_allclose(await ratio.read_value(), guard.last_ratio)
        np.testing.assert_allclose(await level.read_value(), guard.last_level)
        assert np.all(np.isfinite(guard.last_level))  # both loops judged (the plant is coupled)
        await rig.step(2)
        await until(lambda: changes.has(str(heartbeat), rig.k), "the last sample's changes")
        seen = [v for n, v, _ in changes.seen if n == str(level)]
        assert len(seen) == 2  # the initial NaN, the check's values: nothing re-sent
        assert all(math.isnan(v) for v in seen[0])  # type: ignore[attr-defined]
        assert seen[1] == pytest.approx(list(guard.last_level))
        await sub.delete()
        text = metrics.text()
        families = {f.name: f for f in text_string_to_metric_families(text)}
        for name, values in (
            ("edge_network_guard_ratio", guard.last_ratio),
            ("edge_network_guard_level", guard.last_level),
        ):
            shown = {s.labels["loop"]: s.value for s in families[name].samples}
            assert shown == {"top": pytest.approx(values[0]), "bottom": pytest.approx(values[1])}
        assert "edge_network_guard_active 1.0" in text


async def test_the_re_commissioning_phase_adoptions_and_last_result(tmp_path: Path) -> None:
    """Re-commissioning on the face, from the runtime's Snapshot: "" / 0 / "" while none is
    attached; with a real Recommissioner its phase through a detection (recording) and a
    dropped record (idle, the reason in RecommissionLast), and its adoptions; a subscriber is
    notified of each change once (changed-only publishing); the metrics of the same run agree."""
    async with face_rig(tmp_path, top_extra="neural: {preset: lee-park-2000-ff2}") as rig, client_for(rig, "otto") as c:
        assert rig.app.wiring is not None
        ctl = rig.app.wiring.controller
        assert ctl.recommission is None and ctl.adapt is not None  # not configured in this YAML
        metrics = Metrics()
        rig.app.observers.add(metrics)
        await rig.step(1)
        phase, adoptions, last = [
            await node(c, f"Edge.Network.Recommission{n}") for n in ("Phase", "Adoptions", "Last")
        ]
        assert [await n.read_value() for n in (phase, adoptions, last)] == ["", 0, ""]
        assert (await adoptions.read_data_value()).Value.VariantType == ua.VariantType.UInt64  # a counter
        text = metrics.text()
        assert all(_metric(text, f'edge_network_recommission_phase{{phase="{p}"}}') == 0.0 for p in RECOMMISSION_PHASES)
        assert _metric(text, "edge_network_recommission_adoptions") == 0.0
        changes = _Changes()
        sub = await c.create_subscription(20, changes)
        heartbeat = await node(c, "Edge.Health.Heartbeat")  # every sample: all of a sample's changes are in
        await sub.subscribe_data_change([phase, adoptions, last, heartbeat])
        await until(lambda: changes.has(str(heartbeat), rig.k), "the initial values")

        rc = Recommissioner(
            RecommissionConfig.model_validate({"enabled": True, "record": "60 min"}),
            PlantOptions().build(MIN),
            wood_berry_loops(MIN),
            lambda k: training_pattern(["r_y1", "r_y2"], ["d"], seed=77, index=k, dt=MIN),
        )
        ctl.recommission = rc
        # the detector's responses, as `edge train` records them (the re-commissioning watches only then)
        responses = adapt_responses(PlantOptions(), wood_berry_loops(MIN), dt=MIN, duration=ctl.adapt.cfg.response_time)
        ctl.set_adapt_responses(responses, "test")

        async def shown() -> list[object]:
            await until(lambda: changes.has(str(heartbeat), rig.k), f"sample {rig.k}'s changes")
            return [await n.read_value() for n in (phase, adoptions, last)]

        await rig.step(2)
        assert await shown() == ["idle", 0, ""]
        ctl.adapt.detections += 1  # as the detector does when it fires
        await rig.step(3)
        assert await shown() == ["recording", 0, ""] and rc.phase == "recording"
        ctl.freeze("operator")  # a record must be one unbroken stretch of learning: dropped
        await rig.step(1)
        assert rc.last.startswith("record dropped: the network is FROZEN"), rc.last
        assert await shown() == ["idle", 0, rc.last]
        rc.adoptions += 1  # as the job does when it adopts a copy (the full job: tests/test_recommission.py)
        await rig.step(2)
        assert await shown() == ["idle", 1, rc.last]
        await sub.delete()

        def seen(n: object) -> list[object]:
            return [v for name, v, _ in changes.seen if name == str(n)]

        assert seen(phase) == ["", "idle", "recording", "idle"]  # each change once, nothing re-sent
        assert seen(adoptions) == [0, 1]
        assert seen(last) == ["", rc.last]
        text = metrics.text()
        for p in RECOMMISSION_PHASES:
            assert _metric(text, f'edge_network_recommission_phase{{phase="{p}"}}') == (1.0 if p == "idle" else 0.0)
        assert _metric(text, "edge_network_recommission_adoptions") == 1.0


async def test_a_loop_holding_at_start_is_init_on_the_face(tmp_path: Path) -> None:
    """A loop that cannot read its output back starts in INIT (writing nothing): the face
    publishes it as LoopMode INIT, every sample, without an error; MAN with an output
    written releases it."""

    def no_readback(text: str) -> str:
        return text.replace("readback: true, unit: lb/min, limits: [-1.9, 1.9]", "unit: lb/min, limits: [-1.9, 1.9]")

    async with face_rig(tmp_path, edit=no_readback) as rig, client_for(rig, "otto") as client:
        await rig.step(2)
        assert rig.app.last_snapshot is not None and rig.app.last_snapshot.loops[0].mode == "INIT"
        assert MODES[await (await node(client, "Edge.Loops.top.MODE")).read_value()] == "INIT"
        assert MODES[await (await node(client, "Edge.Loops.bottom.MODE")).read_value()] == "AUTO"
        strings = await (
            await client.get_node(await (await node(client, "Edge.Loops.top.MODE")).read_data_type()).get_child(
                ua.QualifiedName("EnumStrings", 0)
            )
        ).read_value()
        assert [t.Text for t in strings] == list(MODES)
        await (await node(client, "Edge.Loops.top.MODE")).write_value(ua.Variant(1, ua.VariantType.Int32))
        await (await node(client, "Edge.Loops.top.OUT")).write_value(ua.Variant(0.3, ua.VariantType.Double))
        await rig.step(1)
        assert MODES[await (await node(client, "Edge.Loops.top.MODE")).read_value()] == "MAN"
        assert await (await node(client, "Edge.Loops.top.OUT")).read_value() == pytest.approx(0.3)
