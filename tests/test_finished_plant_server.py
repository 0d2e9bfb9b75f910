"""A lockstep plant server that has served its scenario, and a second controller.

Before: the server answered the second controller with the frozen last sample, the
controller's polling kept the server alive (its linger counted quiet time), the loops
failed safe only when the watchdog on ``k`` tripped 7 samples in (or never, when the
outputs did not move), and ``edge run`` printed an ISE over a plant that never moved
as if it were the scenario's result. Now (against the real servers of ``edge sim serve``
on 127.0.0.1): the finished server answers every read with a Bad status (Modbus
DEVICE_FAILURE, OPC UA BadOutOfService) or falls silent (CAN), so the second
controller's loops fail safe at its first sample; a lockstep server exits ``--linger``
seconds after its last sample whatever the clients do; the ISE line says what it covers.
"""

from __future__ import annotations

import asyncio
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import ROOT
from procs import stop_process

from edge.cli import ise_line
from edge.cli_serve import wait_until_done
from edge.clock import SimClock
from edge.config import AppConfig, parse_config
from edge.runtime import run_async

SIM_CFG = ROOT / "config" / "woodberry-sim.yaml"
MIN = 60.0
READY = {
    "modbus": r"on 127\.0\.0\.1:(\d+) ",
    "opcua": r"at (opc\.tcp://\S+)",
    "can": r"^ready: .*(ws://127\.0\.0\.1:\d+/)",
}


class Serve:
    """``edge sim serve`` in a subprocess: ready when its banner names the address (read
    by a pump thread), stopped by PID (terminate, wait, kill)."""

    def __init__(self, protocol: str, *args: str, cwd: Path) -> None:
        cmd = [sys.executable, "-m", "edge.cli", "sim", "serve", "--protocol", protocol, "--config", str(SIM_CFG)]
        cmd += ["--port", "0", "--lockstep", "--idle-exit", "60", *args]
        if protocol == "opcua":
            cmd += ["--security", "none"]
        if protocol == "can":
            cmd += ["--database", str(ROOT / "config" / "woodberry.dbc")]
        self.lines: list[str] = []
        self.address = ""
        self._ready = threading.Event()
        self._pattern = re.compile(READY[protocol])
        self.proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        threading.Thread(target=self._pump, daemon=True).start()
        if not self._ready.wait(60) or not self.address:
            self.stop()
            raise AssertionError("server did not get ready:\n" + "\n".join(self.lines))

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            m = self._pattern.search(line)
            if m and not self.address:
                self.address = m.group(1)
                self._ready.set()
        self._ready.set()

    def wait_exit(self, timeout: float) -> int:
        return self.proc.wait(timeout=timeout)

    def stop(self) -> int:
        return stop_process(self.proc)


def controller_config(protocol: str, address: str, tmp_path: Path) -> AppConfig:
    path = ROOT / "config" / f"woodberry-{protocol}.yaml"
    data = yaml.safe_load(path.read_text(encoding="utf-8"))
    opts = data["drivers"]["plant"]["options"]
    if protocol == "modbus":
        opts["port"] = int(address)
    elif protocol == "opcua":
        opts.update(endpoint=address, security="none")
    else:
        opts.update(channel=address, database=str(ROOT / "config" / "woodberry.dbc"))
        opts["sync"]["timeout"] = "0.3 s"  # a silent node: each sample waits this long for K
    data["run"]["out_dir"] = str(tmp_path / "run")
    return parse_config(data, source=str(path))


@pytest.mark.parametrize("protocol", ["modbus", "opcua", "can"])
async def test_a_second_controller_fails_safe_at_once_and_its_ise_is_no_result(protocol: str, tmp_path: Path) -> None:
    server = Serve(protocol, "--duration", "20 min", "--linger", "60", cwd=tmp_path)
    try:
        cfg = controller_config(protocol, server.address, tmp_path)
        first = await run_async(cfg, clock=SimClock(), duration=20 * MIN)
        assert first.samples == 20 and all(c["complete"] for c in first.ise_coverage().values())
        assert set(first.trend["q_y1"]) == {"good"}

        second = await run_async(cfg, clock=SimClock(), duration=4 * MIN)  # the server lingers (60 s)
    finally:
        server.stop()
    assert second.samples == 4
    assert second.failsafe_samples == {"top": 4, "bottom": 4}, second.failsafe_samples  # from its first sample
    assert set(second.trend["q_y1"]) != {"good"} and "good" not in set(second.trend["q_y1"])
    reason = {"modbus": "DEVICE_FAILURE", "opcua": "BadOutOfService", "can": "no data"}[protocol]
    assert any(reason in str(s) for s in second.trend["failsafe_y1"]), set(second.trend["failsafe_y1"])
    for name, cov in second.ise_coverage().items():
        assert not cov["complete"] and cov["good"] == 0 and cov["of"] == 4 and cov["failsafe"] == 4, (name, cov)


async def test_a_lockstep_server_exits_after_its_linger_though_a_client_keeps_polling(tmp_path: Path) -> None:
    """The second controller's requests no longer keep a finished server alive: it exits
    ``--linger`` seconds after its last sample while a client reads every 50 ms."""
    from pymodbus.client import AsyncModbusTcpClient

    server = Serve("modbus", "--duration", "5 min", "--linger", "1", cwd=tmp_path)
    try:
        cfg = controller_config("modbus", server.address, tmp_path)
        await run_async(cfg, clock=SimClock(), duration=5 * MIN)
        client = AsyncModbusTcpClient("127.0.0.1", port=int(server.address), timeout=1)
        await client.connect()
        answers: list[Any] = []
        deadline = time.monotonic() + 30
        try:
            while server.proc.poll() is None and time.monotonic() < deadline:  # bounded by time
                try:
                    answers.append(await client.read_input_registers(0, count=2, device_id=1))
                except Exception as exc:  # the server went away mid-request
                    answers.append(exc)
                    break
                await asyncio.sleep(0.05)
        finally:
            client.close()
        assert server.wait_exit(timeout=30) == 0
    finally:
        server.stop()
    assert time.monotonic() < deadline, "the server kept serving a finished plant while polled"
    assert any(getattr(a, "exception_code", None) == 4 for a in answers)  # DEVICE_FAILURE while it lingered
    exit_line = next(line for line in server.lines if line.startswith("server exit"))
    assert "duration served" in exit_line and "reads after the scenario refused" in exit_line, exit_line
    assert "scenario served; the plant advances no more: exit in 1 s" in server.lines


async def test_the_wait_loop_counts_a_lockstep_linger_from_the_end_of_the_scenario() -> None:
    """In-process, the shared wait loop: with a client always active, lockstep ends
    ``linger`` after the finish; real time waits for quiet (here: until idle_exit, which
    it never reaches either, so the stop event ends it)."""
    stop = asyncio.Event()
    t0 = time.monotonic()
    reason = await asyncio.wait_for(
        wait_until_done(stop, time.monotonic, lambda: True, 0.3, 60.0, lockstep=True), timeout=20
    )
    assert reason == "duration served" and time.monotonic() - t0 >= 0.3

    loop = asyncio.get_running_loop()
    loop.call_later(1.0, stop.set)
    reason = await asyncio.wait_for(
        wait_until_done(stop, time.monotonic, lambda: True, 0.3, 60.0, lockstep=False), timeout=20
    )
    assert reason == "signal"  # a polling client keeps a real-time server: its linger counts quiet time


def test_the_ise_line_says_what_it_covers() -> None:
    full = {"good": 900, "of": 900, "failsafe": 0, "complete": True}
    assert ise_line("y1", 22.5756, full, "mol%") == "ISE y1: 22.5756  (mol%^2 min) over 900 of 900 samples"
    frozen = {"good": 100, "of": 100, "failsafe": 93, "complete": False}
    line = ise_line("y1", 0.0054, frozen, "mol%")
    assert "over 100 of 100 samples, its loop in fail-safe for 93: partial, not a result of the scenario" in line
    few = {"good": 6, "of": 900, "failsafe": 0, "complete": False}
    assert ise_line("y2", 571.46, few, "mol%").endswith("over 6 of 900 samples: partial, not a result of the scenario")
    none = {"good": 0, "of": 4, "failsafe": 4, "complete": False}
    assert ise_line("y1", 0.0, none, "mol%") == "ISE y1: n/a (no sample with a good y1 and setpoint, of 4 run)"


def test_summary_json_holds_the_coverage(tmp_path: Path) -> None:
    import json

    data = yaml.safe_load(SIM_CFG.read_text(encoding="utf-8"))
    data["drivers"]["plant"]["options"]["faults"] = [{"tag": "y1", "start": "2 min", "end": "5 min"}]
    cfg = parse_config(data, source="test")
    result = asyncio.run(run_async(cfg, clock=SimClock(), duration=10 * MIN, out_dir=tmp_path))
    cov = json.loads((tmp_path / "summary.json").read_text())["ise_coverage"]
    assert cov["y2"] == {"good": 10, "of": 10, "failsafe": 0, "init": 0, "complete": True}
    assert cov["y1"]["of"] == 10 and cov["y1"]["good"] < 10 and not cov["y1"]["complete"]
    assert cov == result.ise_coverage() and np.isfinite(result.ise["y1"])
