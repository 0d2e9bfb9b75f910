"""The plant as a CAN node in another process (``edge sim serve --protocol can``), joined
over the python-can-remote bridge on 127.0.0.1: the closed loop through the runtime
equals the in-process simulator run, the node killed and restarted, recordings."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
import yaml
from can_helpers import WB_DBC, wait_for
from procs import stop_process

from drivers.base import Quality, TagBinding
from drivers.can import CanDriver, CanOptions
from drivers.simulator import SimulatorOptions
from edge.clock import SimClock, WallClock
from edge.config import AppConfig, driver_options, parse_config
from edge.runtime import run_async
from sim.can_node import PlantCanNode
from sim.plant_host import PlantHost

ROOT = Path(__file__).resolve().parents[1]
SIM_CFG = ROOT / "config" / "woodberry-sim.yaml"
CAN_CFG = ROOT / "config" / "woodberry-can.yaml"
MIN = 60.0
COLUMNS = ["y1", "y2", "u1", "u2", "r_y1", "r_y2", "d", "u1_p", "u1_i", "u2_p", "u2_i"]


class NodeProcess:
    """``edge sim serve --protocol can`` in a subprocess: started, waited for by its
    'ready' line, stopped by PID (terminate, wait, kill)."""

    def __init__(self, *args: str, port: int = 0) -> None:
        self.args = list(args)
        self.port = port
        self.proc: subprocess.Popen[str] | None = None
        self.lines: list[str] = []
        self.url = ""

    def start(self, timeout: float = 30.0) -> NodeProcess:
        cmd = [sys.executable, "-m", "edge.cli", "sim", "serve", "--protocol", "can", "--config", str(SIM_CFG)]
        cmd += ["--port", str(self.port), "--idle-exit", "60", *self.args]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        ready = threading.Event()

        def pump() -> None:
            assert self.proc is not None and self.proc.stdout is not None
            for line in self.proc.stdout:
                self.lines.append(line.rstrip())
                if line.startswith("ready:"):
                    ready.set()
            ready.set()

        threading.Thread(target=pump, daemon=True).start()
        if not ready.wait(timeout) or self.proc.poll() is not None:
            self.stop()
            raise AssertionError("plant node did not get ready:\n" + "\n".join(self.lines))
        ready_line = next(line for line in self.lines if line.startswith("ready:"))
        found = re.search(r"ws://127\.0\.0\.1:(\d+)/", ready_line)
        assert found, ready_line
        self.url, self.port = found.group(0), int(found.group(1))
        return self

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> int | None:
        if self.proc is None:
            return None
        return stop_process(self.proc)


def sim_config() -> AppConfig:
    return parse_config(yaml.safe_load(SIM_CFG.read_text(encoding="utf-8")), source=str(SIM_CFG))


def can_config(url: str, **options: object) -> AppConfig:
    data = yaml.safe_load(CAN_CFG.read_text(encoding="utf-8"))
    data["drivers"]["plant"]["options"].update(channel=url, database=str(WB_DBC), **options)
    return parse_config(data, source=str(CAN_CFG))


async def test_closed_loop_over_can_equals_the_in_process_simulator(tmp_path: Path) -> None:
    """The runtime with config/woodberry-can.yaml against the lockstep node in another
    process, and the same run on the in-process simulator: the same samples, every trend
    within the signals' rounding (24 bits at 1e-5 per bit: 5e-6 half step; the loop
    amplifies it a little, observed at most ~3e-5; tolerance 1e-4), the same ISE to 1e-4
    relative; both ends record the bus with python-can's writers."""
    node = NodeProcess("--lockstep", "--duration", "300 min", "--record", str(tmp_path / "node.blf")).start()
    try:
        ref = await run_async(sim_config(), clock=SimClock(), duration=300 * MIN)
        via = await run_async(
            can_config(node.url, record=str(tmp_path / "controller.asc")), clock=SimClock(), duration=300 * MIN
        )
    finally:
        code = node.stop()
    assert code == 0, node.lines
    assert len(via.trend["t_min"]) == len(ref.trend["t_min"]) == 300
    for c in COLUMNS:
        diff = float(np.max(np.abs(np.asarray(ref.trend[c]) - np.asarray(via.trend[c]))))
        assert diff < 1e-4, (c, diff)
    assert list(via.trend["q_y1"]) == list(ref.trend["q_y1"])
    for name, ise in ref.ise.items():
        assert via.ise[name] == pytest.approx(ise, rel=1e-4), name
    assert float(np.max(np.abs(via.trend["y1"]))) > 0.1 and float(np.max(np.abs(via.trend["d"]))) > 0.01
    exit_line = next(line for line in node.lines if line.startswith("node exit"))
    assert "0 refused" in exit_line and "301 commands" in exit_line, exit_line  # 300 samples + the safe outputs

    db = cantools.database.load_file(str(WB_DBC))
    for path in (tmp_path / "node.blf", tmp_path / "controller.asc"):
        frames = [m for m in can.LogReader(str(path)) if not m.is_error_frame]
        commands = [db.decode_message(m.arbitration_id, m.data) for m in frames if m.arbitration_id == 0x200]
        status = [
            db.decode_message(m.arbitration_id, m.data, decode_choices=False)
            for m in frames
            if m.arbitration_id == 0x300
        ]
        assert len(commands) == 301, path
        # the node recorded its answer to the last command; the controller may close before it arrives
        assert max(s["K"] for s in status) in ((300,) if path.name == "node.blf" else (299, 300)), path  # type: ignore[index]
        assert commands[-1]["U1"] == pytest.approx(via.trend["u1"][-1], abs=1e-5), path  # type: ignore[index]


class HookClock(SimClock):
    """Simulated time that runs a test action when a given time is reached (between samples)."""

    def __init__(self, hooks: dict[float, Callable[[], Awaitable[None]]]) -> None:
        super().__init__()
        self.hooks = dict(hooks)

    async def sleep_until(self, deadline: float) -> None:
        await super().sleep_until(deadline)
        for t in sorted(self.hooks):
            if deadline >= t:
                await self.hooks.pop(t)()


async def test_node_outage_failsafe_at_once_and_bumpless_return() -> None:
    """The runtime over the bridge; the node (this process, so the plant survives) goes
    away at 300 min and is back at 303 min. Quality is BAD from the first sample of the
    outage (the bridge's socket closes: no receive timeout to wait for), the loops are in
    their fail-safe (hold / value 0.2), and control resumes without a proportional kick
    from the first sample after the return."""
    sim = sim_config()
    opts = driver_options(sim)["plant"]
    assert isinstance(opts, SimulatorOptions)
    host = PlantHost(opts.plant, opts.scenario, sim.sample_period, setpoints=opts.setpoints, step=opts.step)
    node = PlantCanNode(host, str(WB_DBC), bridge=("127.0.0.1", 0), lockstep=True)
    await node.start()
    clock = HookClock({300 * MIN: node.close, 303 * MIN: node.start})
    data = yaml.safe_load(CAN_CFG.read_text(encoding="utf-8"))
    data["drivers"]["plant"]["options"].update(
        channel=node.url, database=str(WB_DBC), reconnect_min="0.02 s", reconnect_max="0.1 s",
        sync={"message": "WB_Status", "signal": "K", "timeout": "1 s"},
    )  # fmt: skip
    data["loops"][1]["failsafe"] = {"action": "value", "value": 0.2}
    for u in ("u1", "u2"):  # the refused writes of the outage would hold the fail-safe one sample longer
        data["tags"][u]["max_failed_writes"] = 100
    try:
        result = await run_async(parse_config(data, source=str(CAN_CFG)), clock=clock, duration=330 * MIN)
    finally:
        await node.close()
    tr = result.trend
    t = tr["t_min"]
    out = (t >= 300) & (t < 303)
    assert set(tr["q_y1"][out]) == {"bad"} and set(tr["q_d"][out]) == {"bad"}
    assert set(tr["q_y1"][~out]) == {"good"} and set(tr["q_y2"][~out]) == {"good"}
    assert set(tr["state_y1"][out]) == {"FAILSAFE"} and set(tr["state_y2"][out]) == {"FAILSAFE"}
    assert set(tr["state_y1"][~out]) == {"AUTO"}
    k0 = int(np.argmax(out))
    assert np.all(tr["u1"][out] == tr["u1"][k0 - 1]) and np.all(tr["u2"][out] == 0.2)
    k1 = int(np.argmax(t >= 303))
    for u, y, r, kc, ti in (("u1", "y1", "r_y1", 0.2, 4.44), ("u2", "y2", "r_y2", -0.04, 2.67)):
        e = tr[r][k1] - tr[y][k1]
        # from the value the node holds (readback after the reconnect): its last output before
        # the outage, as the fail-safe value's writes were refused while the node was away
        held = tr[u][k0 - 1]
        assert abs(tr[u][k1] - held) <= abs(kc / ti * e) + 1e-12, u  # integral step only, no P kick
    assert len(np.unique(tr["u1"][k1:])) > 10  # controlling again


def _node_driver(url: str, **options: object) -> CanDriver:
    opts = CanOptions.model_validate(
        {
            **options,
            "database": str(WB_DBC),
            "interface": "remote",
            "channel": url,
            "reconnect_min": "0.1 s",
            "reconnect_max": "0.5 s",
            "e2e": {
                "WB_Measurements": {"counter": "Alive", "crc": "CRC"},
                "WB_Command": {"counter": "Alive", "crc": "CRC"},
            },
        }
    )
    tags = [
        TagBinding("y1", {"message": "WB_Measurements", "signal": "Y1"}),
        TagBinding("k", {"message": "WB_Status", "signal": "K"}),
        TagBinding("u1", {"message": "WB_Command", "signal": "U1"}, writable=True, readable=False),
        TagBinding("u2", {"message": "WB_Command", "signal": "U2"}, writable=True, readable=False),
    ]
    driver = CanDriver("plant", opts, tags, WallClock(), 1.0)
    driver.configure()
    return driver


async def test_plant_node_killed_and_restarted_bad_at_once_then_good() -> None:
    """Real-time node (x60: a 1 s sample) killed with SIGKILL: the bridge's socket closes,
    so the very next read is BAD ('bus lost') and writes are refused, long before a
    receive timeout would say so; the node back on the same port: GOOD again and the
    command frames reach it."""
    node = NodeProcess("--speed", "60").start()
    driver = _node_driver(node.url)
    try:
        await driver.activate()
        await wait_for(
            lambda: (driver.cached("y1") or driver.cached("k")) is not None and driver.cached("k") is not None
        )
        assert (await driver.write({"u1": 0.5, "u2": 0.0}))["u1"].accepted
        await wait_for(lambda: driver.cached("y1").value > 0.0, timeout=20, what="y1 answering u1")  # type: ignore[union-attr]
        node.kill()
        await wait_for(lambda: driver.health().state == "disconnected", timeout=5, what="the bus lost")
        r = await driver.read(["y1", "k"])
        assert all(x.quality is Quality.BAD and "bus lost" in x.status for x in r.values()), r
        assert r["y1"].value > 0.0  # the last value is kept for display
        res = await driver.write({"u1": 0.5, "u2": 0.0})
        assert not res["u1"].accepted and "bus down" in res["u1"].reason
        node = NodeProcess("--speed", "60", port=node.port).start()
        await wait_for(lambda: driver.health().state == "connected", timeout=15, what="reconnected")
        await wait_for(lambda: driver.cached("k").quality is Quality.GOOD, timeout=5, what="GOOD again")  # type: ignore[union-attr]
        assert (await driver.read(["k"]))["k"].quality is Quality.GOOD
        assert all(r.accepted for r in (await driver.write({"u1": 0.25, "u2": 0.0})).values())
        assert driver.health().counters["connects"] == 2
    finally:
        await driver.close()
        node.stop()


def test_serve_refuses_a_non_loopback_host() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "edge.cli", "sim", "serve", "--protocol", "can", "--config", str(SIM_CFG), "--host", "0.0.0.0"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode != 0
    assert "not a loopback address" in out.stderr + out.stdout and "Traceback" not in out.stderr


async def test_periodic_commands_over_the_bridge_reach_the_node_and_stop_after_the_safe_outputs() -> None:
    """tx: periodic on a remote bus runs python-can's thread-based task on the client
    (python-can-remote's own cannot re-encode frames): the node counts ~10 commands a
    second, all passing its CRC and alive checks, the last one the safe outputs; none after."""
    sim = sim_config()
    opts = driver_options(sim)["plant"]
    assert isinstance(opts, SimulatorOptions)
    host = PlantHost(opts.plant, opts.scenario, sim.sample_period, setpoints=opts.setpoints, step=opts.step)
    node = PlantCanNode(host, str(WB_DBC), bridge=("127.0.0.1", 0), speed=1.0)
    await node.start()
    driver = _node_driver(node.url or "", tx="periodic")
    try:
        await driver.activate()
        await wait_for(lambda: driver.health().state == "connected")
        assert all(r.accepted for r in (await driver.write({"u1": 0.5, "u2": -0.25})).values())
        t0 = time.monotonic()
        await wait_for(lambda: node.commands >= 10, timeout=10, what="10 periodic commands at the node")
        rate = node.commands / (time.monotonic() - t0)
        assert 5 < rate < 15, rate  # 100 ms cycle (loose: arrival at the node, through the bridge)
        assert host.value("u1") == pytest.approx(0.5) and node.rejected == 0
        await driver.deactivate({"u1": 0.0, "u2": 0.0})
        await wait_for(lambda: host.value("u1") == 0.0, what="the safe outputs at the node")
        n = node.commands
        await asyncio.sleep(0.35)
        assert node.commands == n  # the task stopped after the safe frame
    finally:
        await driver.close()
        await node.close()


async def test_node_process_killed_mid_run_failsafe_within_one_sample_then_bumpless() -> None:
    """The runtime against the lockstep node in another process, killed with SIGKILL at
    300 min and started again (a fresh plant, same port) at 303 min: the first sample
    after the kill is already BAD and in fail-safe, the first after the restart GOOD and
    in AUTO, without a proportional kick."""
    holder = {"node": NodeProcess("--lockstep").start()}

    async def kill() -> None:
        holder["node"].kill()

    async def restart() -> None:
        holder["node"] = NodeProcess("--lockstep", port=holder["node"].port).start()

    clock = HookClock({300 * MIN: kill, 303 * MIN: restart})
    data = yaml.safe_load(CAN_CFG.read_text(encoding="utf-8"))
    data["drivers"]["plant"]["options"].update(
        channel=holder["node"].url, database=str(WB_DBC), reconnect_min="0.02 s", reconnect_max="0.1 s",
        sync={"message": "WB_Status", "signal": "K", "timeout": "1 s"},
    )  # fmt: skip
    for u in ("u1", "u2"):  # the refused writes of the outage would hold the fail-safe one sample longer
        data["tags"][u]["max_failed_writes"] = 100
    try:
        result = await run_async(parse_config(data, source=str(CAN_CFG)), clock=clock, duration=320 * MIN)
    finally:
        holder["node"].stop()
    tr = result.trend
    t = tr["t_min"]
    out = (t >= 300) & (t < 303)
    assert set(tr["q_y1"][out]) == {"bad"} and set(tr["state_y1"][out]) == {"FAILSAFE"}
    assert set(tr["q_y1"][~out]) == {"good"} and set(tr["state_y1"][~out]) == {"AUTO"}
    k1 = int(np.argmax(t >= 303))
    for u, y, r, kc, ti in (("u1", "y1", "r_y1", 0.2, 4.44), ("u2", "y2", "r_y2", -0.04, 2.67)):
        e = tr[r][k1] - tr[y][k1]
        assert abs(tr[u][k1] - tr[u][k1 - 1]) <= abs(kc / ti * e) + 1e-12, u  # integral step only, no P kick
