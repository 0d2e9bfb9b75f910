"""Issue 21 item 3, "a restart bumps the outputs": the controller process (`edge run`, wall
clock, 200 ms) against the Modbus plant server in its own process in real time (not
lockstep, so the plant keeps running while the controller is dead), killed with SIGKILL
mid-run and started again with the same command. What was written is read on the
server's side (its JSON-lines write log, stamped with CLOCK_MONOTONIC): the first write
after the restart must lie within one rate-limit step of the value the device held."""

from __future__ import annotations

import math
import signal
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
from fault_harness import ServerProcess, free_port, modbus_config_data, servo_plant_yaml
from proc_harness import Controller

RATE = 0.1  # /s on both loops: 0.02 per 200-ms sample
STEP = RATE * 0.2


def real_time_server(port: int, log: Path, plant: Path) -> ServerProcess:
    """``edge sim serve --protocol modbus`` in real time (x300: one 1-min plant sample per
    0.2 s of wall time), its writes appended to ``log`` as they arrive."""
    return ServerProcess(port, log, plant, pacing=("--speed", "300"))


def _config(tmp: Path, port: int, **startup: Any) -> Path:
    """woodberry-modbus (readback: true on u1, u2) on the wall clock at 200 ms, rate limits."""
    data = modbus_config_data(port, "wall")
    data["run"].update(duration="120 s", trend={"flush_every": "0.1 s"})
    for loop in data["loops"]:
        loop["rate_limit"] = f"{RATE:g} /s"
        if startup:
            loop["startup"] = startup
    path = tmp / "restart.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def _held_after_a_tick(port: int) -> dict[str, float]:
    """u1, u2 as the server's holding registers hold them, read once its counter k moved."""
    from fault_harness import from_f32
    from pymodbus.client import ModbusTcpClient

    client = ModbusTcpClient("127.0.0.1", port=port, timeout=2)
    try:
        assert client.connect()

        def k() -> list[int]:
            return list(client.read_input_registers(14, count=2, device_id=1).registers)

        first = k()
        _wait("the plant server's counter k to advance", lambda: k() != first, timeout=10.0)
        regs = client.read_holding_registers(0, count=4, device_id=1).registers
        return {"u1": from_f32(regs[0:2]), "u2": from_f32(regs[2:4])}
    finally:
        client.close()


def _wait(what: str, ok: Any, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not ok():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout} s: {what}")
        time.sleep(0.02)


def test_sigkill_then_restart_starts_from_the_held_outputs(tmp_path: Path) -> None:
    server = real_time_server(free_port(), tmp_path / "writes.jsonl", servo_plant_yaml(tmp_path / "plant.yaml"))
    server.start()
    first: Controller | None = None
    second: Controller | None = None
    try:
        cfg = _config(tmp_path, server.port)
        out = tmp_path / "out"
        first = Controller(cfg, out)
        first.wait_for_line("running:")

        def u1() -> list[float]:
            return [v for _, n, v in server.writes() if n == "u1"]

        # the servo step drives u1 up at the rate limit (to about 0.16, then it settles near
        # 0.07): wait until it is well away from its initial_output (0), so that a restart
        # from initial_output would be a step of several rate limits
        _wait("u1 >= 6 rate steps", lambda: max(u1(), default=0.0) >= 6 * STEP)
        first.signal(signal.SIGKILL)
        assert first.proc.wait(timeout=10) == -signal.SIGKILL
        first.finish(timeout=10)

        # what the device holds, read from it: once its sample counter has advanced, anything
        # the dead process had sent is served (a write in flight is logged before this)
        held_regs = _held_after_a_tick(server.port)
        restarted = time.monotonic()
        second = Controller(cfg, out)  # the same command
        second.wait_for_line("running:")

        def after() -> list[tuple[float, str, float]]:
            return [w for w in server.writes() if w[0] > restarted]

        _wait("a write of u1 and u2 after the restart", lambda: {n for _, n, _ in after()} >= {"u1", "u2"})
        held = {n: v for t, n, v in server.writes() if t < restarted}  # the last value the device took
        first_after = {n: next(v for _, m, v in after() if m == n) for n in ("u1", "u2")}
        second.signal(signal.SIGTERM)
        rc, _, stderr = second.finish(timeout=30)
        second = None
    finally:
        for ctl in (first, second):
            if ctl is not None and ctl.proc.poll() is None:
                ctl.proc.kill()
                ctl.proc.wait(10)
        server.stop()
    print(f"held {held}, first writes after the restart {first_after}, rate step {STEP:g}")  # shown with -s
    assert held_regs == pytest.approx(held, abs=1e-7)  # the log's last writes are what the device holds
    for name in ("u1", "u2"):
        assert math.isfinite(first_after[name])
        assert abs(first_after[name] - held[name]) <= STEP + 1e-6, (name, held[name], first_after[name])
    assert held["u1"] >= 5 * STEP  # a start from initial_output 0 would be a step of 4 limits or more
    assert rc == 0, stderr
    assert "output taken from the readback of u1" in stderr, stderr
    assert "Traceback" not in stderr
