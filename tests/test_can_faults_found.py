"""The defects the CAN fault campaign (tests/faults/can_faults.py, issue 11) found, each on a
real python-can ``virtual`` bus in this process: the driver against a raw python-can peer,
the plant node against a raw "controller" and a raw intruder."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import can
import pytest
from can_helpers import ROOT, WB_DBC, ManualClock, Peer, channel, make_driver, tag, wait_for

from drivers.base import Quality, TagBinding
from drivers.can import CanDriver
from drivers.can_db import E2EOptions, MessageCodec, load_database
from edge.clock import WallClock
from sim.can_node import CommandSequence, PlantCanNode
from sim.plant_host import PlantHost

E2E = {"counter": "Alive", "crc": "CRC"}


def _wb(tags: list[TagBinding], clock: Any = None, **options: Any) -> CanDriver:
    return make_driver(tags, clock, database=str(WB_DBC), interface="virtual", **options)


# ---------------------------------------------------------------- the driver


async def test_a_sync_wait_that_times_out_makes_the_previous_sample_uncertain() -> None:
    """With ``sync``, a read whose K did not change is the previous sample's values, however
    fresh the repeated frames are: UNCERTAIN 'no new sample' (before: GOOD, so a command the
    node refused, or a stalled plant, went unnoticed)."""
    chan = channel()
    clock = ManualClock(0.0)
    d = _wb(
        [tag("y1", "WB_Measurements", "Y1", max_age=10.0), tag("k", "WB_Status", "K", max_age=10.0)],
        clock,
        channel=chan,
        sync={"message": "WB_Status", "signal": "K", "timeout": "50 ms"},
    )
    peer = Peer(chan, WB_DBC)
    await d.activate()
    try:
        peer.send("WB_Measurements", {"Y1": 1.0, "Y2": 0, "Alive": 0, "CRC": 0})
        peer.send("WB_Status", {"K": 1, "State": 1, "CmdAlive": 0, "Alive": 0, "CRC": 0})
        r = await d.read(["y1", "k"])
        assert r["y1"].quality is Quality.GOOD and r["k"].value == 1, r
        peer.send("WB_Measurements", {"Y1": 1.0, "Y2": 0, "Alive": 1, "CRC": 0})  # a repeat, K unchanged
        await wait_for(lambda: d.health().counters["frames_rx"] >= 3, what="the repeat")
        r = await d.read(["y1", "k"])
        assert r["y1"].quality is Quality.UNCERTAIN and r["k"].quality is Quality.UNCERTAIN, r
        assert r["y1"].status == "no new sample: WB_Status.K unchanged after 50 ms", r
        assert d.health().counters["sync_timeouts"] == 1
        peer.send("WB_Status", {"K": 2, "State": 1, "CmdAlive": 0, "Alive": 1, "CRC": 0})
        r = await d.read(["y1", "k"])
        assert r["y1"].quality is Quality.GOOD and r["k"].value == 2, r
    finally:
        await d.close()
        peer.close()


async def test_reads_with_the_bus_down_are_bad_at_once_not_after_the_sync_timeout() -> None:
    """The remote bus (the plant node's bridge) is not there: each read is BAD at once with
    the reason, however long ``sync.timeout`` is (before: every read waited the whole
    timeout for the bus to come back, so a simulated run with the node down took the
    timeout per sample)."""
    import socket

    with socket.socket() as s:  # a port nothing listens on (127.0.0.1 only)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    d = make_driver(
        [tag("y1", "WB_Measurements", "Y1", max_age=10.0), tag("k", "WB_Status", "K", max_age=10.0)],
        WallClock(),
        database=str(WB_DBC),
        interface="remote",
        channel=f"ws://127.0.0.1:{port}/",
        sync={"message": "WB_Status", "signal": "K", "timeout": "30 s"},
    )
    await d.activate()  # not fatal: the supervisor retries in the background
    try:
        loop = asyncio.get_running_loop()
        started = loop.time()
        for _ in range(3):
            r = await d.read(["y1", "k"])
            assert r["y1"].quality is Quality.BAD and "cannot open remote bus" in r["y1"].status, r
        assert loop.time() - started < 30.0  # not one sync timeout, let alone three (90 s before)
    finally:
        await d.close()


async def test_another_node_sending_our_command_is_flagged_read_back_and_contested(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """CAN frames carry no sender: a WB_Command this driver did not send is a second writer.
    Counted, logged once, read back as the value it carried, and the next write (still sent)
    is refused 'contested' (before: the frame was filtered out, nobody noticed)."""
    chan = channel()
    d = _wb(
        [
            tag("u1", "WB_Command", "U1", writable=True, readable=False),
            tag("u2", "WB_Command", "U2", writable=True, readable=False),
        ],
        channel=chan,
        e2e={"WB_Command": E2E},
    )
    peer = Peer(chan, WB_DBC)
    await d.activate()
    try:
        assert all(r.accepted for r in (await d.write({"u1": 0.25, "u2": 0.0})).values())
        assert (await d.read(["u1"]))["u1"].value == 0.25
        with caplog.at_level(logging.WARNING, logger="edge.drivers.can"):
            intruder = Commander(chan)
            intruder.send(1.5, counter=9)  # valid CRC
            intruder.close()
            await wait_for(lambda: d.health().counters["foreign_frames"] == 1, what="the foreign frame")
        assert any("WB_Command (0x200) sent by another node (U1=1.5, U2=0)" in m for m in caplog.messages)
        back = (await d.read(["u1"]))["u1"]
        assert back.value == pytest.approx(1.5, abs=1e-5) and back.status == "as sent by another node", back
        res = await d.write({"u1": 0.25, "u2": 0.0})
        assert not res["u1"].accepted and res["u1"].reason.startswith("contested: WB_Command also sent"), res
        await wait_for(lambda: len(peer.of("WB_Command")) == 3, what="our contested frame on the bus")
        assert (await d.read(["u1"]))["u1"].value == 0.25  # ours again
        assert all(r.accepted for r in (await d.write({"u1": 0.25, "u2": 0.0})).values())
    finally:
        await d.close()
        peer.close()


async def test_own_frames_echoed_to_a_recording_are_not_a_second_writer(tmp_path: Path) -> None:
    chan = channel()
    d = _wb(
        [tag("u1", "WB_Command", "U1", writable=True, readable=False)], channel=chan, record=str(tmp_path / "r.asc")
    )
    await d.activate()
    try:
        for _ in range(3):
            assert (await d.write({"u1": 0.5}))["u1"].accepted
        await wait_for(lambda: d._echoed == 3, what="the echoes")
        assert d.health().counters["foreign_frames"] == 0
    finally:
        await d.close()


async def test_activate_waits_for_a_first_frame_of_every_cyclic_message() -> None:
    """A node that sent its frames before the controller joined: the first read used to be
    'no data yet' (a fail-safe and an alarm at every start); activate now waits (bounded by
    two of the longest cycles) for one frame of each cyclic receive message."""
    chan = channel()
    peer = Peer(chan, WB_DBC)
    status = peer.db.get_message_by_name("WB_Status")  # type: ignore[union-attr]
    frame = can.Message(
        arbitration_id=status.frame_id, data=status.encode({"K": 7, "State": 1, "CmdAlive": 0, "Alive": 0, "CRC": 0})
    )
    frame.is_extended_id = False
    task = peer.bus.send_periodic(frame, 0.45)  # WB_Status's GenMsgCycleTime is 500 ms
    d = _wb([tag("k", "WB_Status", "K")], WallClock(), channel=chan)
    try:
        await wait_for(lambda: len(peer.frames) == 0 and task is not None, what="the periodic task")
        await d.activate()
        r = (await d.read(["k"]))["k"]
        assert r.quality is Quality.GOOD and r.value == 7, r
    finally:
        task.stop()
        await d.close()
        peer.close()


# ---------------------------------------------------------------- the plant node


def _host() -> PlantHost:
    from drivers.simulator import SimulatorOptions
    from edge.config import driver_options, load_config

    sim = load_config(ROOT / "config" / "woodberry-sim.yaml")
    opts = driver_options(sim)["plant"]
    assert isinstance(opts, SimulatorOptions)
    return PlantHost(opts.plant, "servo", sim.sample_period, setpoints=opts.setpoints, step=opts.step)


class Commander:
    """A raw node sending WB_Command frames with the project's codec (counter and CRC)."""

    def __init__(self, chan: str) -> None:
        db = load_database(str(WB_DBC))
        self.codec = MessageCodec(db.get_message_by_name("WB_Command"), E2EOptions(counter="Alive", crc="CRC"))
        self.bus = can.Bus(interface="virtual", channel=chan)

    def send(self, u1: float, u2: float = 0.0, *, counter: int | None = None, crc_ok: bool = True) -> None:
        if counter is not None:
            self.codec._next_count = counter
        data = bytearray(self.codec.encode({"U1": u1, "U2": u2, "Mode": 1}))
        if not crc_ok:
            data[7] ^= 0x5A
        self.bus.send(can.Message(arbitration_id=self.codec.frame_id, data=data, is_extended_id=False))

    def close(self) -> None:
        self.bus.shutdown()


@asynccontextmanager
async def _node_and_writer(chan: str | None = None) -> AsyncIterator[tuple[PlantCanNode, Commander]]:
    """The lockstep plant node and a raw writer of WB_Command on one virtual channel, both
    closed afterwards."""
    chan = chan or channel()
    node = PlantCanNode(_host(), str(WB_DBC), channel=chan, lockstep=True)
    await node.start()
    ctl = Commander(chan)
    try:
        yield node, ctl
    finally:
        ctl.close()
        await node.close()


async def test_node_refuses_a_stray_command_out_of_sequence_and_takes_the_writer_s_next() -> None:
    """A second node's WB_Command (valid CRC, its own counter) used to move the plant's
    inputs and advance the lockstep plant a sample, unnoticed. Now it is refused and logged;
    the writer's next command is accepted (one stray frame, one refusal)."""
    chan = channel()
    intruder = Commander(chan)
    async with _node_and_writer(chan) as (node, ctl):
        try:
            ctl.send(0.5, counter=3)
            await wait_for(lambda: node.k == 1, what="the first command")
            intruder.send(1.5, counter=9)
            await wait_for(lambda: node.rejected == 1, what="the intruder refused")
            assert node.k == 1 and node.host.u[0] == pytest.approx(0.5, abs=1e-5)
            ctl.send(0.25)  # counter 4
            await wait_for(lambda: node.k == 2, what="the writer's next command")
            assert node.host.u[0] == pytest.approx(0.25, abs=1e-5) and node.rejected == 1
            ctl.send(0.3)  # counter 5
            await wait_for(lambda: node.k == 3, what="the command after")
            ctl.send(0.3, counter=5)  # replayed
            await wait_for(lambda: node.rejected == 2, what="the replay refused")
            assert node.k == 3
        finally:
            intruder.close()


async def test_node_takes_the_command_after_a_lost_one_without_a_second_refusal() -> None:
    async with _node_and_writer() as (node, ctl):
        ctl.send(0.5, counter=0)
        await wait_for(lambda: node.k == 1, what="the first command")
        ctl.send(0.6, crc_ok=False)  # counter 1, corrupted: lost
        await wait_for(lambda: node.rejected == 1, what="the corrupted command")
        ctl.send(0.7)  # counter 2
        await wait_for(lambda: node.k == 2, what="the next command")
        assert node.rejected == 1 and node.host.u[0] == pytest.approx(0.7, abs=1e-5)


async def test_node_refuses_a_command_outside_the_plant_s_limits() -> None:
    """WB_Command.U1 may carry +-5 (the database), the plant's u1 is limited to +-1.95: the
    node used to apply 4.0 (the Modbus server refuses it with Illegal Data Value)."""
    async with _node_and_writer() as (node, ctl):
        ctl.send(0.5, counter=0)
        await wait_for(lambda: node.k == 1, what="the first command")
        ctl.send(4.0)
        await wait_for(lambda: node.rejected == 1, what="the command refused")
        assert node.k == 1 and node.host.u[0] == pytest.approx(0.5, abs=1e-5)


async def test_node_ignores_an_extended_frame_with_the_command_s_id() -> None:
    async with _node_and_writer() as (node, ctl):
        data = ctl.codec.encode({"U1": 0.5, "U2": 0.0, "Mode": 1})
        ctl.bus.send(can.Message(arbitration_id=ctl.codec.frame_id, data=data, is_extended_id=True))
        ctl.send(0.25)  # the standard one after it: the only command
        await wait_for(lambda: node.k == 1, what="the standard command")
        assert node.commands == 1 and node.host.u[0] == pytest.approx(0.25, abs=1e-5)


def test_command_sequence_resyncs_on_two_in_a_row_and_after_idle() -> None:
    seq = CommandSequence(16, idle=1.0)
    assert seq.accept(5, 0.0)[0] and seq.accept(6, 0.1)[0]
    ok, why = seq.accept(12, 0.2)
    assert not ok and "jumped 6 -> 12 (expected 7)" in why
    assert seq.accept(7, 0.3)[0]  # the writer's next
    assert not seq.accept(0, 0.4)[0] and seq.accept(1, 0.5)[0]  # a writer that restarted: 0, 1
    assert seq.accept(9, 2.0)[0]  # after an idle second: any counter
    assert not seq.accept(9, 2.1)[0]  # repeated


@pytest.mark.parametrize("raw", [float("nan"), float("inf")])
async def test_a_float_signal_carrying_nan_or_inf_is_bad(raw: float) -> None:
    """The campaign's NaN / +inf on a float signal (config/woodberry.dbc has none; the types
    database's T_Float does): the frame's values are BAD with the reason, never used."""
    import struct

    chan = channel()
    d = make_driver([tag("f", "T_Float", "F32"), tag("g", "T_Float", "F32M")], interface="virtual", channel=chan)
    peer = Peer(chan)
    await d.activate()
    try:
        peer.send("T_Float", {"F32": 1.5, "F32M": 2.5})
        await wait_for(lambda: d.cached("f") is not None, what="a good frame")
        data = bytearray(peer.db.get_message_by_name("T_Float").encode({"F32": 1.5, "F32M": 2.5}))  # type: ignore[union-attr]
        data[0:4] = struct.pack("<f", raw)  # F32: Intel, bits 0..31
        peer.send_raw(0x125, bytes(data))
        await wait_for(lambda: d.cached("f").quality is Quality.BAD, what="the NaN frame")  # type: ignore[union-attr]
        r = (await d.read(["f", "g"]))["f"]
        assert r.quality is Quality.BAD and "F32 is not finite" in r.status and r.value == 1.5, r
    finally:
        await d.close()
        peer.close()


async def test_a_second_writer_episode_is_logged_once(caplog: pytest.LogCaptureFixture) -> None:
    """Foreign frames in consecutive writes are one episode (one warning, every write
    contested); a write that saw none ends it, the next foreign frame is logged again."""
    chan = channel()
    d = _wb([tag("u1", "WB_Command", "U1", writable=True, readable=False)], channel=chan, e2e={"WB_Command": E2E})
    intruder = Commander(chan)
    await d.activate()
    try:
        with caplog.at_level(logging.WARNING, logger="edge.drivers.can"):
            for n in (1, 2, 3):
                intruder.send(1.0)
                await _foreign(d, n)
                assert not (await d.write({"u1": 0.1}))["u1"].accepted
            assert (await d.write({"u1": 0.1}))["u1"].accepted  # none since: the episode ends
            intruder.send(1.0)
            await _foreign(d, 4)
        assert sum("sent by another node" in m for m in caplog.messages) == 2, caplog.messages
    finally:
        intruder.close()
        await d.close()


async def _foreign(d: CanDriver, n: int) -> None:
    await wait_for(lambda: d.health().counters["foreign_frames"] == n, what=f"foreign frame {n}")
