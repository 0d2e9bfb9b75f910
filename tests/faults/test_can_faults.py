"""The fault campaign's quick CI share for CAN: the plant node (`edge sim serve --protocol
can --lockstep`, with its python-can-remote bridge) in its own process; the writes are
those a second client on the bridge decoded from the bus."""

from __future__ import annotations

from pathlib import Path

from fault_harness import can_fault


async def test_node_down_at_start_fails_safe_writes_nothing_and_exits_1(tmp_path: Path) -> None:
    o = await can_fault("peer down at start", "wall", tmp_path, outage=0.6, fault_at=5, tail=7)
    assert o.exit_code == 1 and o.detection == 0 and o.bad_writes == 0, o.row()
    assert any("Connection refused" in line for line in o.log), o.log


async def test_node_killed_by_pid_and_restarted(tmp_path: Path) -> None:
    o = await can_fault("peer killed, back after {outage:g} s", "wall", tmp_path, outage=0.6, fault_at=5, tail=7)
    assert o.bad_writes == 0, o.row()
    assert o.detection is not None and o.detection <= 1, o.row()
    assert o.outputs.startswith("held"), o.row()
    assert o.recovery_step is not None and o.recovery_step <= max(2.0 * o.normal_step, 1e-3), o.row()
    assert o.exit_code == 0
