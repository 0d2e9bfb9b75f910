"""The CAN driver on a real python-can bus (interface ``virtual``, in-process) against a
raw python-can peer: signal types and byte orders through cantools, multiplexing,
receive timeouts, end-to-end checks, periodic transmission, config errors."""

from __future__ import annotations

import asyncio
import logging
import math
import statistics

import cantools
import pytest
from can_helpers import ROOT, TYPES_DBC, WB_DBC, ManualClock, Peer, channel, make_driver, tag, wait_for

from drivers import load_driver_class
from drivers.base import Quality
from drivers.can import CanDriver
from drivers.can_e2e import crc8_sae_j1850
from edge.clock import WallClock
from edge.errors import ConfigError

TX_SIGNALS = {
    "T_Integers": ["U8", "S8", "U12M", "S12M", "Bit", "S7", "S8M"],
    "T_Motorola": ["U32M", "S16M", "U16I"],
    "T_Float": ["F32", "F32M"],
    "T_Double": ["F64"],
    "T_Extended": ["S32", "U32"],
    "T_FD": ["FD_U16", "FD_F64", "FD_S32M", "FD_Last"],  # CAN FD, 64 bytes
}


def test_registered_as_can() -> None:
    assert load_driver_class("can") is CanDriver


def test_crc8_sae_j1850_check_value() -> None:
    assert crc8_sae_j1850(b"123456789") == 0x4B  # the catalogue check value of CRC-8/SAE-J1850
    assert crc8_sae_j1850(b"") == 0x00


def _values(db: cantools.database.Database, message: str, pick: int) -> dict[str, float]:
    """Per signal: its minimum, maximum, or an odd value in between (pick 0, 1, 2)."""
    out = {}
    for s in db.get_message_by_name(message).signals:
        lo, hi = float(s.minimum), float(s.maximum)
        out[s.name] = [lo, hi, lo + (hi - lo) * 0.3141592653589793][pick]
    return out


@pytest.mark.parametrize("pick", [0, 1, 2])
async def test_every_signal_type_and_byte_order_round_trips(pick: int) -> None:
    """Driver A sends every signal (Intel and Motorola, signed and unsigned, 1..64 bits,
    scaled with offsets, float32 both orders, float64, an extended id, a 64-byte CAN FD
    frame); driver B reads
    them. Both must equal cantools' own round trip, and A's frames cantools' encoding."""
    chan = channel()
    db = cantools.database.load_file(str(TYPES_DBC))
    tx_tags = [tag(f"w_{s}", m, s, writable=True, readable=False) for m, sigs in TX_SIGNALS.items() for s in sigs]
    rx_tags = [tag(f"r_{s}", m, s) for m, sigs in TX_SIGNALS.items() for s in sigs]
    a = make_driver(tx_tags, interface="virtual", channel=chan)
    b = make_driver(rx_tags, interface="virtual", channel=chan)
    peer = Peer(chan)
    await a.activate()
    await b.activate()
    try:
        values = {m: _values(db, m, pick) for m in TX_SIGNALS}
        results = await a.write({f"w_{s}": v for m in TX_SIGNALS for s, v in values[m].items()})
        assert all(r.accepted for r in results.values()), results
        await wait_for(lambda: all(b.cached(t.name) is not None for t in rx_tags), what="every signal received")
        await wait_for(lambda: all(peer.of(m) for m in TX_SIGNALS), what="every frame seen by the peer")
        got = await b.read([t.name for t in rx_tags])
        for m, sigs in TX_SIGNALS.items():
            msg = db.get_message_by_name(m)
            expected_bytes = msg.encode(values[m])
            expected = msg.decode(expected_bytes, decode_choices=False)
            assert [bytes(f.data) for f in peer.of(m)] == [bytes(expected_bytes)], m  # one frame, cantools' bytes
            assert [f.is_fd for f in peer.of(m)] == [msg.is_fd], m
            for s in sigs:
                assert got[f"r_{s}"].quality is Quality.GOOD, (s, got[f"r_{s}"])
                assert got[f"r_{s}"].value == pytest.approx(float(expected[s]), rel=1e-12, abs=0), s
                assert got[f"r_{s}"].value == pytest.approx(
                    values[m][s], rel=1e-6, abs=abs(msg.get_signal_by_name(s).scale)
                )
    finally:
        await a.close()
        await b.close()
        peer.close()


async def test_multiplexed_message_updates_only_the_frame_s_mux_group() -> None:
    chan = channel()
    tags = [
        tag("a0", "T_Mux", "A0"),
        tag("b0", "T_Mux", "B0"),
        tag("a1", "T_Mux", "A1"),
        tag("common", "T_Mux", "Common"),
    ]
    clock = ManualClock(10.0)
    d = make_driver(tags, clock, interface="virtual", channel=chan)
    peer = Peer(chan)
    await d.activate()
    try:
        first = await d.read(["a0", "a1"])
        assert first["a0"].quality is Quality.BAD and first["a0"].status == "no data yet"
        peer.send("T_Mux", {"Sel": 0, "A0": -12.3, "B0": 4000, "Common": 7})
        await wait_for(lambda: d.cached("a0") is not None, what="mux 0")
        clock.t = 10.02
        peer.send("T_Mux", {"Sel": 1, "A1": 1234.567, "Common": 9})
        await wait_for(lambda: d.cached("a1") is not None, what="mux 1")
        got = await d.read(["a0", "b0", "a1", "common"])
        assert got["a0"].value == pytest.approx(-12.3) and got["a0"].timestamp == 10.0
        assert got["b0"].value == 4000
        assert got["a1"].value == pytest.approx(1234.567) and got["a1"].timestamp == 10.02
        assert got["common"].value == 9  # in every frame: the latest
        assert all(r.quality is Quality.GOOD for r in got.values())
        peer.send_raw(0x190, bytes([5, 0, 0, 0, 0, 0, 0, 0]))  # a multiplexer value the database lacks
        await wait_for(lambda: d.cached("common").quality is Quality.BAD, what="bad mux")  # type: ignore[union-attr]
        assert "multiplexer" in d.cached("a0").status  # type: ignore[union-attr]
    finally:
        await d.close()
        peer.close()


async def test_silent_message_goes_stale_after_three_cycles_then_bad() -> None:
    """GenMsgCycleTime of T_Short is 100 ms: STALE after 300 ms, BAD ('rx timeout') after
    1 s (bad_cycles 10); a new frame makes it GOOD again."""
    chan = channel()
    clock = ManualClock(0.0)
    d = make_driver([tag("v", "T_Short", "V")], clock, interface="virtual", channel=chan)
    peer = Peer(chan)
    await d.activate()
    try:
        peer.send("T_Short", {"V": 500, "Cnt": 0})
        await wait_for(lambda: d.cached("v") is not None, what="first frame")
        for t, quality in [(0.29, Quality.GOOD), (0.31, Quality.STALE), (0.99, Quality.STALE), (1.01, Quality.BAD)]:
            clock.t = t
            r = (await d.read(["v"]))["v"]
            assert r.quality is quality, (t, r)
            assert r.value == 500
        assert r.status == "rx timeout 1010 ms"
        peer.send("T_Short", {"V": 501, "Cnt": 1})
        await wait_for(lambda: d.cached("v").value == 501, what="next frame")  # type: ignore[union-attr]
        assert (await d.read(["v"]))["v"].quality is Quality.GOOD
    finally:
        await d.close()
        peer.close()


async def test_tag_max_age_overrides_the_database_cycle() -> None:
    clock = ManualClock(0.0)
    chan = channel()
    d = make_driver([tag("v", "T_Short", "V", max_age=2.0)], clock, interface="virtual", channel=chan)
    peer = Peer(chan)
    await d.activate()
    try:
        peer.send("T_Short", {"V": 1, "Cnt": 0})
        await wait_for(lambda: d.cached("v") is not None)
        clock.t = 1.9
        assert (await d.read(["v"]))["v"].quality is Quality.GOOD
        clock.t = 2.1
        assert (await d.read(["v"]))["v"].quality is Quality.STALE
        clock.t = 6.7  # 2 s x 10/3
        assert (await d.read(["v"]))["v"].quality is Quality.BAD
    finally:
        await d.close()
        peer.close()


async def test_wrong_length_and_out_of_range_frames_are_bad_with_the_reason() -> None:
    chan = channel()
    d = make_driver([tag("v", "T_Short", "V")], ManualClock(), interface="virtual", channel=chan)
    peer = Peer(chan)
    await d.activate()
    try:
        peer.send_raw(0x191, bytes([1, 0]))
        await wait_for(lambda: d.cached("v") is not None)
        r = (await d.read(["v"]))["v"]
        assert r.quality is Quality.BAD and "length 2, expected 3" in r.status
        peer.send_raw(0x191, (2000).to_bytes(2, "little") + b"\x00")  # raw 2000 > maximum 1000
        await wait_for(lambda: "outside" in d.cached("v").status)  # type: ignore[union-attr]
        assert (await d.read(["v"]))["v"].quality is Quality.BAD
        assert d.health().counters["decode_errors"] == 2
    finally:
        await d.close()
        peer.close()


async def test_alive_counter_repeat_and_jump_are_uncertain_crc_mismatch_is_bad() -> None:
    chan = channel()
    peer = Peer(chan, WB_DBC)
    d = make_driver(
        [tag("y1", "WB_Measurements", "Y1"), tag("y2", "WB_Measurements", "Y2")],
        ManualClock(),
        database=str(WB_DBC),
        interface="virtual",
        channel=chan,
        e2e={"WB_Measurements": {"counter": "Alive", "crc": "CRC"}},
    )
    m = peer.db.get_message_by_name("WB_Measurements")

    def frame(y1: float, alive: int, crc_delta: int = 0) -> bytes:
        data = m.encode({"Y1": y1, "Y2": -y1, "Alive": alive, "CRC": 0})
        return m.encode({"Y1": y1, "Y2": -y1, "Alive": alive, "CRC": crc8_sae_j1850(data) ^ crc_delta})

    async def send(data: bytes) -> dict:
        n = d.health().counters["frames_rx"]
        peer.send_raw(m.frame_id, data)
        await wait_for(lambda: d.health().counters["frames_rx"] > n)
        return await d.read(["y1", "y2"])

    await d.activate()
    try:
        assert (await send(frame(1.5, 14)))["y1"].quality is Quality.GOOD
        r = await send(frame(1.6, 15))
        assert r["y1"].quality is Quality.GOOD and r["y1"].value == pytest.approx(1.6)
        assert (await send(frame(1.7, 0)))["y1"].quality is Quality.GOOD  # wraps at 16
        r = await send(frame(1.8, 0))
        assert r["y1"].quality is Quality.UNCERTAIN and r["y2"].status == "WB_Measurements: alive counter repeated (0)"
        r = await send(frame(1.9, 3))
        assert r["y1"].quality is Quality.UNCERTAIN and "jumped 0 -> 3 (2 frames lost)" in r["y1"].status
        assert (await send(frame(2.0, 4)))["y1"].quality is Quality.GOOD
        r = await send(frame(2.1, 5, crc_delta=0x01))
        assert r["y1"].quality is Quality.BAD and "CRC mismatch" in r["y1"].status
        assert r["y1"].value == pytest.approx(2.0)  # the last good value is kept for display
        r = await send(frame(2.2, 6))  # the corrupt frame's counter is not trusted: 4 -> 6 is a jump
        assert r["y1"].quality is Quality.UNCERTAIN and "jumped 4 -> 6" in r["y1"].status
        assert (await send(frame(2.3, 7)))["y1"].quality is Quality.GOOD
        c = d.health().counters
        assert (c["alive_errors"], c["crc_errors"]) == (3, 1)
    finally:
        await d.close()
        peer.close()


async def test_outputs_go_out_together_with_start_values_counter_and_crc() -> None:
    chan = channel()
    peer = Peer(chan, WB_DBC)
    tags = [
        tag("u1", "WB_Command", "U1", writable=True, readable=False),
        tag("u2", "WB_Command", "U2", writable=True, readable=False),
    ]
    d = make_driver(
        tags, database=str(WB_DBC), interface="virtual", channel=chan, node="Controller",
        e2e={"WB_Command": {"counter": "Alive", "crc": "CRC"}},
    )  # fmt: skip
    await d.activate()
    try:
        for k in range(3):
            res = await d.write({"u1": 0.5 + k, "u2": -1.25})
            assert res == {"u1": res["u1"], "u2": res["u2"]} and all(r.accepted for r in res.values())
        await wait_for(lambda: len(peer.of("WB_Command")) == 3)
        frames = peer.decoded("WB_Command")
        assert [f["U1"] for f in frames] == pytest.approx([0.5, 1.5, 2.5])
        assert all(f["U2"] == pytest.approx(-1.25) and f["Mode"] == 1 for f in frames)  # Mode: GenSigStartValue
        assert [f["Alive"] for f in frames] == [0, 1, 2]
        m = peer.db.get_message_by_name("WB_Command")
        for raw in peer.of("WB_Command"):
            zeroed = m.encode({**m.decode(raw.data, decode_choices=False), "CRC": 0})
            assert raw.data[7] == crc8_sae_j1850(zeroed)
        res = await d.write({"u1": 7.0, "u2": 1.0})  # U1's range is [-5, 5]
        assert not res["u1"].accepted and "outside U1's range" in res["u1"].reason
        assert res["u2"].accepted
        res = await d.write({"u1": math.nan})
        assert not res["u1"].accepted
    finally:
        await d.close()
        peer.close()
    res = await d.write({"u1": 1.0})
    assert not res["u1"].accepted and "bus down" in res["u1"].reason
    await d.close()  # idempotent


async def test_periodic_transmission_keeps_its_cycle_and_stops_after_the_safe_outputs() -> None:
    """tx: periodic at WB_Command's 100 ms: the mean interval within 10 %, every frame
    re-encoded (alive counter advancing); deactivate sends the safe outputs, then the
    task stops: nothing follows the safe frame."""
    chan = channel()
    peer = Peer(chan, WB_DBC)
    tags = [
        tag("u1", "WB_Command", "U1", writable=True, readable=False),
        tag("u2", "WB_Command", "U2", writable=True, readable=False),
    ]
    d = make_driver(
        tags, WallClock(), database=str(WB_DBC), interface="virtual", channel=chan, tx="periodic",
        e2e={"WB_Command": {"counter": "Alive", "crc": "CRC"}},
    )  # fmt: skip
    await d.activate()
    try:
        assert all(r.accepted for r in (await d.write({"u1": 1.0, "u2": 2.0})).values())
        await wait_for(lambda: len(peer.of("WB_Command")) >= 6, timeout=10, what="6 periodic frames")
        await d.write({"u1": -1.0, "u2": 2.0})  # the next frames carry the new value
        await wait_for(lambda: len(peer.of("WB_Command")) >= 12, timeout=10, what="12 periodic frames")
        stamps = [f.timestamp for f in peer.of("WB_Command")]
        intervals = [b - a for a, b in zip(stamps, stamps[1:])]
        assert statistics.mean(intervals) == pytest.approx(0.1, rel=0.10), intervals
        frames = peer.decoded("WB_Command")
        assert [f["Alive"] for f in frames] == [k % 16 for k in range(len(frames))]
        assert frames[-1]["U1"] == pytest.approx(-1.0) and frames[0]["U1"] == pytest.approx(1.0)
        results = await d.deactivate({"u1": 0.0, "u2": 0.0})
        assert all(r.accepted for r in results.values())
        await wait_for(lambda: peer.decoded("WB_Command")[-1]["U1"] == 0.0, what="the safe frame")
        n = len(peer.of("WB_Command"))
        assert peer.decoded("WB_Command")[-1]["U2"] == 0.0
        await asyncio.sleep(0.35)  # three and a half cycles: a running task would have sent 3 frames
        assert len(peer.of("WB_Command")) == n
    finally:
        await d.close()
        peer.close()


async def test_send_errors_are_refused_per_tag_and_the_bus_comes_back() -> None:
    """The driver's bus object dies under it (as a USB adapter unplugged: python-can raises
    on every call): writes are refused per tag with the reason, the bus is reopened in the
    background, and writes reach the peer again."""
    chan = channel()
    peer = Peer(chan, WB_DBC)
    tags = [tag("u1", "WB_Command", "U1", writable=True, readable=False), tag("y1", "WB_Measurements", "Y1")]
    d = make_driver(tags, WallClock(), database=str(WB_DBC), interface="virtual", channel=chan, reconnect_min="0.02 s")
    await d.activate()
    try:
        assert (await d.write({"u1": 1.0}))["u1"].accepted
        d._bus.shutdown()  # the real bus object closed from under the driver
        res = await d.write({"u1": 2.0})
        assert not res["u1"].accepted and ("send error" in res["u1"].reason or "bus down" in res["u1"].reason)
        await wait_for(lambda: d.health().counters["connects"] == 2, what="the bus reopened")
        assert d.health().state == "connected"
        assert (await d.write({"u1": 3.0}))["u1"].accepted
        await wait_for(
            lambda: any(abs(f["U1"] - 3.0) < 1e-9 for f in peer.decoded("WB_Command")), what="the frame after recovery"
        )
        peer.send("WB_Measurements", {"Y1": 1.25, "Y2": 0, "Alive": 0, "CRC": 0})
        await wait_for(
            lambda: d.cached("y1") is not None and abs(d.cached("y1").value - 1.25) < 1e-9,
            what="receive after recovery",
        )  # type: ignore[union-attr]
    finally:
        await d.close()
        peer.close()


async def test_a_frame_the_recorder_cannot_store_does_not_stop_receiving(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """BLF stores a channel number, taken from the channel name's trailing digits; a
    name ending in 13 digits does not fit. The recording counts it; the driver still
    receives every frame (the writer runs in the Notifier thread, which must not die)."""
    chan = f"bad-{10**12}"
    d = make_driver([tag("v", "T_Short", "V")], interface="virtual", channel=chan, record=str(tmp_path / "t.blf"))
    peer = Peer(chan)
    await d.activate()
    try:
        for k in range(3):
            peer.send("T_Short", {"V": 10 + k, "Cnt": k})
        await wait_for(lambda: d.cached("v") is not None and d.cached("v").value == 12, what="all three frames")  # type: ignore[union-attr]
        assert d._writer is not None and d._writer.errors >= 3
    finally:
        await d.close()
        peer.close()


def _err(tags: list, **options) -> str:  # type: ignore[no-untyped-def]
    with pytest.raises(ConfigError) as info:
        make_driver(tags, **options)
    return str(info.value)


def test_config_errors_name_the_tag() -> None:
    msg = _err([tag("y", "T_Integer", "U8")])
    assert "tag 'y'" in msg and "message 'T_Integer'" in msg and "did you mean T_Integers" in msg
    msg = _err([tag("y", "T_Integers", "U9")])
    assert "tag 'y'" in msg and "signal 'U9'" in msg and "U8" in msg
    msg = _err([tag("a", "T_Mux", "A0"), tag("b", "T_Mux", "B0", writable=True)])
    assert "tag 'b'" in msg and "both sent" in msg
    msg = _err([tag("u", "WB_Measurements", "Y1", writable=True)], database=str(WB_DBC), node="Controller")
    assert "tag 'u'" in msg and "sent by Plant" in msg
    msg = _err(
        [tag("a", "WB_Measurements", "Alive")], database=str(WB_DBC), e2e={"WB_Measurements": {"counter": "Alive"}}
    )
    assert "tag 'a'" in msg and "end-to-end" in msg
    msg = _err([tag("a", "T_Short", "V")], interface="vcan")
    assert "'vcan' is not a python-can interface" in msg and "socketcan" in msg
    msg = _err([tag("a", "T_Short", "V")], database="nowhere.dbc")
    assert "nowhere.dbc" in msg and "no such file" in msg


def test_colliding_frame_ids_are_a_config_error(tmp_path) -> None:  # type: ignore[no-untyped-def]
    text = TYPES_DBC.read_text().replace("BO_ 401 T_Short: 3 Device", "BO_ 400 T_Short: 3 Device")
    (tmp_path / "dup.dbc").write_text(text)
    msg = _err([tag("v", "T_Short", "V")], database=str(tmp_path / "dup.dbc"))
    assert "0x190" in msg and "T_Mux" in msg


def test_options_are_validated() -> None:
    from pydantic import ValidationError

    from drivers.can import CanOptions

    with pytest.raises(ValidationError, match="bad_cycles"):
        CanOptions.model_validate({"database": "x.dbc", "stale_cycles": 5, "bad_cycles": 2})
    with pytest.raises(ValidationError, match="duration needs a unit"):
        CanOptions.model_validate({"database": "x.dbc", "send_timeout": 1})
    with pytest.raises(ValidationError, match="Extra inputs"):
        CanOptions.model_validate({"database": "x.dbc", "bitrat": 500000})
    with pytest.raises(ValidationError, match="counter"):
        CanOptions.model_validate({"database": "x.dbc", "e2e": {"M": {}}})


def test_tag_limits_default_to_the_signal_range_from_the_database() -> None:
    """A tag without `limits` takes the signal's [min, max] (through its scale); given ones win."""
    import yaml

    from edge.config import parse_config

    data = yaml.safe_load((ROOT / "config" / "woodberry-can.yaml").read_text())
    data["drivers"]["plant"]["options"]["database"] = str(WB_DBC)
    del data["tags"]["y1"]["limits"]
    data["tags"]["y2"].pop("limits")
    data["tags"]["y2"]["scale"] = {"gain": 2.0, "offset": 1.0}
    cfg = parse_config(data, source="test")
    assert cfg.tags["y1"].limits == (-80.0, 80.0)
    assert cfg.tags["y2"].limits == (-159.0, 161.0)
    assert cfg.tags["u1"].limits == (-1.9, 1.9)


# ---------------------------------------------------------------- lockstep: the sample that answers the command

E2E = {"counter": "Alive", "crc": "CRC"}


def _echo_driver(chan: str, **sync: object) -> CanDriver:
    return make_driver(
        [
            tag("y1", "WB_Measurements", "Y1", max_age=10.0),
            tag("k", "WB_Status", "K", max_age=10.0),
            tag("u1", "WB_Command", "U1", writable=True),
            tag("u2", "WB_Command", "U2", writable=True),
        ],
        ManualClock(0.0),
        database=str(WB_DBC),
        channel=chan,
        e2e={"WB_Command": E2E},
        sync={"message": "WB_Status", "signal": "K", "echo": "CmdAlive", "timeout": "500 ms", **sync},
    )


async def test_sync_echo_takes_only_the_sample_that_answers_the_last_command(caplog: pytest.LogCaptureFixture) -> None:
    """K changing is not enough: a node that answers late changes K to the previous command's
    sample. With ``echo`` a read waits (within the timeout) for the sample whose CmdAlive is
    the alive counter of the command sent last; a changed K with another CmdAlive is
    UNCERTAIN 'late sample' (late_samples), and the right one arriving later in the same
    wait is taken. A node that restarted (K back to 0) or skipped a sample answers our
    command all the same: GOOD."""
    chan = channel()
    d = _echo_driver(chan)
    peer = Peer(chan, WB_DBC)
    alive = iter(range(1000))

    def sample(k: int, echo: int) -> None:  # the node's answer: its values, then K (last)
        peer.send("WB_Measurements", {"Y1": k / 10, "Y2": 0, "Alive": 0, "CRC": 0})
        peer.send("WB_Status", {"K": k, "State": 1, "CmdAlive": echo, "Alive": next(alive) % 16, "CRC": 0})

    async def command() -> int:  # one write; the alive counter its frame carried
        before = len(peer.of("WB_Command"))
        assert all(r.accepted for r in (await d.write({"u1": 0.5, "u2": 0.25})).values())
        await wait_for(lambda: len(peer.of("WB_Command")) > before, what="the command frame")
        return int(peer.decoded("WB_Command")[-1]["Alive"])

    caplog.set_level(logging.INFO, logger="edge.drivers.can")
    await d.activate()
    try:
        sample(5, 0)  # before the first command: any new K anchors
        r = await d.read(["y1", "k"])
        assert r["k"].quality is Quality.GOOD and r["k"].value == 5, r
        assert "lockstep anchored at WB_Status.K 5" in caplog.text
        a0 = await command()
        sample(6, a0)  # answered at once
        r = await d.read(["y1", "k"])
        assert r["y1"].quality is Quality.GOOD and r["y1"].value == pytest.approx(0.6), r
        a1 = await command()  # this answer is late: nothing within the timeout
        r = await d.read(["y1", "k"])
        assert r["y1"].quality is Quality.UNCERTAIN and r["y1"].status.startswith("no new sample"), r
        a2 = await command()
        sample(7, a1)  # the previous command's sample, after the next command: K changed
        r = await d.read(["y1", "k"])
        assert r["y1"].quality is Quality.UNCERTAIN, r
        assert r["y1"].status == (
            f"late sample: WB_Status.K 7, expected 8 (WB_Status.CmdAlive {a1}, not WB_Command's last alive counter {a2})"
        ), r
        assert d.health().counters["late_samples"] == 1 and d.health().counters["sync_timeouts"] == 1
        a3 = await command()
        sample(8, a2)  # late again, and then the right one within the same wait
        asyncio.get_running_loop().call_later(0.02, sample, 9, a3)
        r = await d.read(["y1", "k"])
        assert r["y1"].quality is Quality.GOOD and r["y1"].value == pytest.approx(0.9) and r["k"].value == 9, r
        a4 = await command()
        sample(0, a4)  # the node restarted (K back to 0) and answered our command
        r = await d.read(["y1", "k"])
        assert r["k"].quality is Quality.GOOD and r["k"].value == 0, r
        assert "WB_Status.K went back 9 -> 0 (the node restarted?): re-anchored" in caplog.text
        a5 = await command()
        sample(2, a5)  # it skipped a sample, but this is the answer to our command
        r = await d.read(["y1", "k"])
        assert r["k"].quality is Quality.GOOD and r["k"].value == 2, r
        assert d.health().counters["late_samples"] == 1 and d.health().counters["sync_timeouts"] == 1
    finally:
        await d.close()
        peer.close()


def test_sync_echo_config_errors() -> None:
    chan = channel()
    with pytest.raises(ConfigError, match=r"echo 'CmdAlve' is not in WB_Status.*CmdAlive"):
        _echo_driver(chan, echo="CmdAlve").configure()
    with pytest.raises(ConfigError, match="echo needs tx: on_write"):
        make_driver(
            [tag("u1", "WB_Command", "U1", writable=True)],
            database=str(WB_DBC),
            channel=chan,
            tx="periodic",
            e2e={"WB_Command": E2E},
            sync={"message": "WB_Status", "signal": "K", "echo": "CmdAlive"},
        )
