"""Closed loop through OPC UA (lockstep plant server on 127.0.0.1, Basic256Sha256 +
SignAndEncrypt with exchanged certificates) against the in-process simulator, and a
server outage mid-run; ``edge sim serve --protocol opcua`` end to end."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import ROOT
from opcua_fixtures import until

from drivers.opcua import CLIENT_NAME
from drivers.opcua_security import Pki, create_certificate
from drivers.simulator import SimulatorOptions
from edge.clock import SimClock
from edge.config import AppConfig, driver_options, parse_config
from edge.runtime import run_async
from sim.opcua_server import PlantOpcUaServer
from sim.opcua_server import read_users_file as _read_users  # noqa: F401 - importable without a server

SIM_CFG = ROOT / "config" / "woodberry-sim.yaml"
OPCUA_CFG = ROOT / "config" / "woodberry-opcua.yaml"
MIN = 60.0
COLUMNS = ["y1", "y2", "u1", "u2", "r_y1", "r_y2", "d", "u1_p", "u1_i", "u2_p", "u2_i"]


def sim_config() -> AppConfig:
    return parse_config(yaml.safe_load(SIM_CFG.read_text(encoding="utf-8")), source=str(SIM_CFG))


def opcua_config(port: int, pki: Path, loops: list[dict] | None = None) -> AppConfig:
    data = yaml.safe_load(OPCUA_CFG.read_text(encoding="utf-8"))
    opts = data["drivers"]["plant"]["options"]
    opts["endpoint"] = f"opc.tcp://127.0.0.1:{port}/edge/woodberry"
    opts["pki"] = str(pki)
    opts["reconnect_min"], opts["reconnect_max"] = "0.05 s", "0.2 s"
    for i, fields in enumerate(loops or []):
        data["loops"][i].update(fields)
    return parse_config(data, source=str(OPCUA_CFG))


async def secure_server(cfg: AppConfig, tmp_path: Path) -> tuple[PlantOpcUaServer, Path]:
    """The simulator config's plant behind a secure-only server, certificates exchanged."""
    from drivers.opcua_security import parse_security

    opts = driver_options(cfg)["plant"]
    assert isinstance(opts, SimulatorOptions)
    server = PlantOpcUaServer(
        opts.plant,
        opts.scenario,
        cfg.sample_period,
        setpoints=opts.setpoints,
        step=opts.step,
        lockstep=True,
        security=[parse_security("Basic256Sha256,SignAndEncrypt")],
        pki=tmp_path / "server-pki",
        server_clock=False,
    )
    await server.start()
    client = Pki(tmp_path / "pki")
    client.create()
    cert, key = client.own_pair(CLIENT_NAME)
    create_certificate(cert, key, "urn:edge-controller:test:hil", common_name=CLIENT_NAME)
    assert server.pki is not None
    shutil.copy(cert, server.pki.trusted / cert.name)
    shutil.copy(server.pki.own_pair("server")[0], client.trusted / "server.der")
    return server, client.root


async def test_hil_lockstep_equals_the_in_process_simulator_exactly(tmp_path: Path) -> None:
    sim = sim_config()
    server, pki = await secure_server(sim, tmp_path)
    minutes = 300
    try:
        ref = await run_async(sim, clock=SimClock(), duration=minutes * MIN)
        via = await run_async(opcua_config(server.port, pki), clock=SimClock(), duration=minutes * MIN)
    finally:
        await server.close()
    assert len(via.trend["t_min"]) == minutes
    for c in COLUMNS:
        assert np.array_equal(ref.trend[c], via.trend[c]), c  # Double on the wire: no rounding at all
    assert via.ise == ref.ise
    assert set(via.trend["q_y1"]) == {"good"} and server.rejected_writes == 0
    assert float(np.max(np.abs(via.trend["y1"]))) > 0.1  # a real run: the setpoints moved the plant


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


async def test_server_outage_failsafe_reconnect_and_bumpless_return(tmp_path: Path) -> None:
    sim = sim_config()
    server, pki = await secure_server(sim, tmp_path)

    apps: list[Any] = []

    async def restart() -> None:
        """Back on the network; the simulated clock waits (bounded) until the driver's
        background reconnection is through: in a run as fast as the CPU allows, the
        real-time backoff would otherwise outlast the whole run."""
        await server.start()
        driver = apps[0].drivers["plant"]
        await until(lambda: driver.health().connected, "the driver reconnected", timeout=15.0)

    clock = HookClock({100 * MIN: server.stop, 110 * MIN: restart})
    cfg = opcua_config(server.port, pki, loops=[{}, {"failsafe": {"action": "value", "value": 0.2}}])
    try:
        result = await run_async(cfg, clock=clock, duration=200 * MIN, on_ready=apps.append)
    finally:
        await server.close()
    tr = result.trend
    t = tr["t_min"]
    out = (t >= 100) & (t < 110)
    # BAD from the first sample after the stop: fail-safe at once
    assert set(tr["q_y1"][out]) == {"bad"} and set(tr["q_d"][out]) == {"bad"}
    assert set(tr["state_y1"][out]) == {"FAILSAFE"} and set(tr["state_y2"][out]) == {"FAILSAFE"}
    assert set(tr["q_y1"][t < 100]) == {"good"}
    k0 = int(np.argmax(out))
    assert np.all(tr["u1"][out] == tr["u1"][k0 - 1]) and np.all(tr["u2"][out] == 0.2)
    # reconnected while the clock waited at the restart: GOOD from the first sample after it
    back = t >= 110
    assert set(tr["q_y1"][back]) == {"good"}, tr["q_y1"][back][:5]
    # AUTO again once a write was accepted (the runtime's refused-writes rule holds one more sample)
    k1 = int(np.argmax(back & (tr["state_y1"] == "AUTO")))
    assert 110 <= t[k1] <= 112, t[k1]
    assert set(tr["state_y1"][k1:]) == {"AUTO"} and set(tr["state_y2"][k1:]) == {"AUTO"}
    for u, y, r, kc, ti in (("u1", "y1", "r_y1", 0.2, 4.44), ("u2", "y2", "r_y2", -0.04, 2.67)):
        e = tr[r][k1] - tr[y][k1]
        assert abs(tr[u][k1] - tr[u][k1 - 1]) <= abs(kc / ti * e) + 1e-12, u  # bumpless: integral step only
    # nothing reached the plant while it was away; nothing non-finite ever did
    ks = [k for k, _, _ in server.writes]
    assert ks.count(100) == 2  # the plant waited at sample 100 for the first writes after the return
    assert len(server.writes) == 2 * (200 - 10) + 2  # every sample but the outage's, plus the shutdown write
    assert server.rejected_writes == 0 and all(math.isfinite(v) for _, _, v in server.writes)
    assert result.drivers["plant"]["lost"] == 1 and result.drivers["plant"]["connects"] == 2


@pytest.mark.timeout(300)  # longer than its own bound (120 s) on a step, so that bound reports first
def test_edge_sim_serve_opcua_and_edge_run_end_to_end(tmp_path: Path) -> None:
    """The README's two-terminal demo (insecure variant, to keep it short), as two processes."""
    cfg = yaml.safe_load(OPCUA_CFG.read_text(encoding="utf-8"))
    cfg["run"]["duration"] = "60 min"
    cfg["run"]["speed"] = 0
    cfg["run"]["out_dir"] = str(tmp_path / "run")
    opts = cfg["drivers"]["plant"]["options"]
    opts["security"] = "none"
    serve = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "edge.cli",
            "sim",
            "serve",
            "--protocol",
            "opcua",
            "--port",
            "0",
            "--lockstep",
            "--security",
            "none",
            "--config",
            str(SIM_CFG),
            "--duration",
            "60 min",
            "--linger",
            "0.5",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=tmp_path,
    )
    try:
        assert serve.stdout is not None
        endpoint = None
        deadline = time.monotonic() + 60
        lines = []
        while endpoint is None and time.monotonic() < deadline:
            line = serve.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"at (opc\.tcp://\S+)", line)
            endpoint = m.group(1) if m else None
        assert endpoint, "".join(lines)
        opts["endpoint"] = endpoint
        path = tmp_path / "opcua.yaml"
        path.write_text(yaml.safe_dump(cfg), encoding="utf-8")
        run = subprocess.run(
            [sys.executable, "-m", "edge.cli", "run", str(path), "--no-progress"],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=tmp_path,
        )
        assert run.returncode == 0, run.stdout + run.stderr
        assert "security none" in run.stderr  # the warning at start
        out, _ = serve.communicate(timeout=30)
        assert "server exit (duration served): 60 samples served" in out, out
    finally:
        if serve.poll() is None:
            serve.terminate()
            try:
                serve.wait(timeout=10)
            except subprocess.TimeoutExpired:
                serve.kill()


async def test_bad_status_on_one_node_fails_safe_only_its_loop(tmp_path: Path) -> None:
    """BadSensorFailure on Y1 from 50 to 60 min: the top loop fails safe, the bottom loop
    keeps controlling, and the top loop returns once Y1 is Good again."""
    from asyncua import ua

    sim = sim_config()
    server, pki = await secure_server(sim, tmp_path)

    async def fail() -> None:
        await server.set_status("y1", ua.StatusCodes.BadSensorFailure)

    async def heal() -> None:
        await server.set_status("y1", None)

    clock = HookClock({50 * MIN: fail, 60 * MIN: heal})
    try:
        result = await run_async(opcua_config(server.port, pki), clock=clock, duration=100 * MIN)
    finally:
        await server.close()
    tr = result.trend
    t = tr["t_min"]
    window = (t >= 50) & (t < 60)
    assert set(tr["q_y1"][window]) == {"bad"} and set(tr["state_y1"][window]) == {"FAILSAFE"}
    assert set(tr["q_y2"]) == {"good"} and set(tr["state_y2"]) == {"AUTO"}  # the other loop never noticed
    assert set(tr["state_y1"][t >= 60]) == {"AUTO"} and set(tr["state_y1"][t < 50]) == {"AUTO"}
    k0 = int(np.argmax(window))
    assert np.all(tr["u1"][window] == tr["u1"][k0 - 1])  # held, as configured
