"""The fault campaign's quick CI share for CAN (the full table: benchmarks/faults.py).

The plant node either in its own process (`edge sim serve --protocol can --lockstep`, its
python-can-remote bridge; the writes are those a second client decoded from the bus) or in
this process with faults on its own frames (``FaultNode``; the writes are the commands the
plant took). Wall clock, 200 ms samples; the rules of issue 11: zero bad writes, fail-safe
within one sample (within ``max_age`` without ``sync``), outputs held, bumpless recovery.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from can_faults import can_fault
from fault_harness import Outcome

QUICK: dict[str, Any] = {"outage": 0.6, "fault_at": 3, "tail": 4}


def _check_held_and_bumpless(o: Outcome, within: int = 1) -> None:
    assert o.bad_writes == 0, o.row()
    assert o.detection is not None and o.detection <= within, o.row()
    assert o.outputs.startswith("held"), o.row()
    assert o.recovery_step is not None and o.recovery_step <= max(2.0 * o.normal_step, 1e-3), o.row()
    assert o.exit_code == 0, o.row()


async def test_node_down_at_start_fails_safe_writes_nothing_and_exits_1(tmp_path: Path) -> None:
    o = await can_fault("peer down at start", "wall", tmp_path, outage=0.6, fault_at=5, tail=7)
    assert o.exit_code == 1 and o.detection == 0 and o.bad_writes == 0, o.row()
    assert any("Connection refused" in line for line in o.log), o.log


async def test_node_killed_by_pid_and_restarted(tmp_path: Path) -> None:
    o = await can_fault("peer killed, back after {outage:g} s", "wall", tmp_path, outage=0.6, fault_at=5, tail=7)
    _check_held_and_bumpless(o)


async def test_a_silent_node_in_lockstep_is_a_missed_sample_at_once(tmp_path: Path) -> None:
    o = await can_fault("peer silent {outage:g} s", "wall", tmp_path, **QUICK)
    _check_held_and_bumpless(o)
    assert any("no new sample: WB_Status.K unchanged after 80 ms" in r for r in o.reasons), o.reasons


async def test_a_silent_node_without_sync_goes_stale_within_max_age(tmp_path: Path) -> None:
    o = await can_fault("peer silent {outage:g} s, real time", "wall", tmp_path, **QUICK)
    _check_held_and_bumpless(o, within=3)  # max_age: 3 samples
    assert any("stale: no update for" in r for r in o.reasons), o.reasons


async def test_a_node_answering_more_than_a_sample_late_never_passes_an_old_sample_as_good(tmp_path: Path) -> None:
    """Each answer 1.5 samples late: the previous command's sample arrives after the next
    command, K has changed, but CmdAlive says it answers the previous command."""
    o = await can_fault("peer answers 1.5 samples late", "wall", tmp_path, **QUICK)
    _check_held_and_bumpless(o)
    assert o.auto_during == 0, o.row()  # before the echo check: 4 loop-samples acted on late samples as good
    assert any(r.startswith("pv y1 uncertain: late sample: WB_Status.K") for r in o.reasons), o.reasons
    assert "late samples" in o.note, o.note


async def test_a_frame_failing_its_crc_fails_safe(tmp_path: Path) -> None:
    o = await can_fault("bad CRC on one read", "wall", tmp_path, **QUICK)
    _check_held_and_bumpless(o)
    assert any("CRC mismatch" in r for r in o.reasons), o.reasons


async def test_a_command_the_node_refuses_shows_as_the_missing_answer(tmp_path: Path) -> None:
    o = await can_fault("command refused by the node once", "wall", tmp_path, **QUICK)
    _check_held_and_bumpless(o)
    assert any("command WB_Command refused: CRC mismatch" in line for line in o.log), o.log
    assert any("no new sample" in r for r in o.reasons), o.reasons


async def test_a_stalled_plant_that_keeps_answering_fails_safe_at_once(tmp_path: Path) -> None:
    o = await can_fault("bad value: K stops (plant stalled)", "wall", tmp_path, **QUICK)
    _check_held_and_bumpless(o)


async def test_a_second_writer_from_can_player_is_refused_flagged_and_alarmed(tmp_path: Path) -> None:
    o = await can_fault("a second writer", "wall", tmp_path, **QUICK)
    assert o.bad_writes == 0, o.row()
    assert "can.player (rc 0)" in o.note and "refused by the node" in o.note and "1 foreign frame" in o.note, o.note
    assert any("alive counter jumped" in line for line in o.log), o.log  # the node's log
    assert any("sent by another node (U1=1.234, U2=0)" in line for line in o.log), o.log  # the controller's
    assert any("ALARM" in line and "readback of u1: device holds 1.234" in line for line in o.log), o.log
