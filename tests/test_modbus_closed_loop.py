"""Closed loop through Modbus (lockstep plant server on 127.0.0.1) against the in-process
simulator, a server outage mid-run, and the ``edge sim serve`` command end to end."""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Awaitable, Callable

import numpy as np
import pytest
import yaml
from conftest import ROOT

from drivers.simulator import SimulatorOptions
from edge.clock import SimClock
from edge.config import AppConfig, driver_options, parse_config
from edge.runtime import run_async
from sim.modbus_server import PlantModbusServer

SIM_CFG = ROOT / "config" / "woodberry-sim.yaml"
MODBUS_CFG = ROOT / "config" / "woodberry-modbus.yaml"
MIN = 60.0
COLUMNS = ["y1", "y2", "u1", "u2", "r_y1", "r_y2", "d", "u1_p", "u1_i", "u2_p", "u2_i"]


def sim_config() -> AppConfig:
    return parse_config(yaml.safe_load(SIM_CFG.read_text(encoding="utf-8")), source=str(SIM_CFG))


def modbus_config(port: int, dtype: str = "float32", loops: list[dict] | None = None) -> AppConfig:
    data = yaml.safe_load(MODBUS_CFG.read_text(encoding="utf-8"))
    data["drivers"]["plant"]["options"]["port"] = port
    if dtype == "float64":  # the same map with 4-register values
        for tag in data["tags"].values():
            float64 = "float64" if tag["address"]["type"] == "float32" else tag["address"]["type"]  # k stays uint32
            tag["address"] = {**tag["address"], "type": float64, "address": tag["address"]["address"] * 2}
    for i, fields in enumerate(loops or []):
        data["loops"][i].update(fields)
    return parse_config(data, source=str(MODBUS_CFG))


def server_for(cfg: AppConfig, **kw: object) -> PlantModbusServer:
    """The plant and scenario of the simulator config, served over Modbus."""
    opts = driver_options(cfg)["plant"]
    assert isinstance(opts, SimulatorOptions)
    return PlantModbusServer(
        opts.plant, opts.scenario, cfg.sample_period, setpoints=opts.setpoints, step=opts.step, lockstep=True, **kw
    )  # type: ignore[arg-type]


async def _both(dtype: str, minutes: float) -> tuple[dict, dict, PlantModbusServer]:
    sim = sim_config()
    server = server_for(sim, dtype=dtype)
    port = await server.start()
    try:
        ref = await run_async(sim, clock=SimClock(), duration=minutes * MIN)
        via = await run_async(modbus_config(port, dtype), clock=SimClock(), duration=minutes * MIN)
    finally:
        await server.close()
    return ref.trend, via.trend, server


@pytest.mark.asyncio
async def test_lockstep_float64_equals_the_in_process_simulator_exactly() -> None:
    ref, via, server = await _both("float64", 300)
    assert len(via["t_min"]) == 300
    for c in COLUMNS:
        assert np.array_equal(ref[c], via[c]), c  # same arithmetic, same sequencing, no rounding on the wire
    assert list(ref["q_y1"]) == list(via["q_y1"])
    assert server.rejected_writes == 0
    assert float(np.max(np.abs(via["y1"]))) > 0.1 and float(np.max(np.abs(via["d"]))) > 0.01  # a real test run


@pytest.mark.asyncio
async def test_lockstep_float32_matches_within_float32_rounding() -> None:
    """Every value on the wire is rounded to float32 (relative 2**-24 = 6e-8, so at most
    ~1.2e-6 for the |values| <= 20 of this run); the stable loop does not amplify it
    (observed max ~1e-7). Tolerance 1e-5: 10x the worst single rounding, far below any
    control-relevant difference (the setpoint steps are ~1 mol%)."""
    ref, via, _ = await _both("float32", 900)
    assert len(via["t_min"]) == 900
    for c in COLUMNS:
        diff = float(np.max(np.abs(ref[c] - via[c])))
        assert diff <= 1e-5, (c, diff)
    assert float(np.max(np.abs(ref["y1"] - via["y1"]))) > 0  # it really went through float32
    assert set(via["q_y1"]) == {"good"} and set(via["state_y1"]) == {"AUTO"}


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


@pytest.mark.asyncio
async def test_server_outage_failsafe_reconnect_and_bumpless_return() -> None:
    sim = sim_config()
    server = server_for(sim)
    port = await server.start()
    clock = HookClock({300 * MIN: server.stop, 320 * MIN: server.start})
    cfg = modbus_config(port, loops=[{"failsafe": {"action": "hold"}}, {"failsafe": {"action": "value", "value": 0.2}}])
    try:
        result = await run_async(cfg, clock=clock, duration=400 * MIN)
    finally:
        await server.close()
    tr = result.trend
    t = tr["t_min"]
    out = (t >= 300) & (t < 320)
    # quality is bad from the first sample after the stop, good again from the first after the return
    assert set(tr["q_y1"][out]) == {"bad"} and set(tr["q_y2"][out]) == {"bad"} and set(tr["q_d"][out]) == {"bad"}
    assert set(tr["q_y1"][~out]) == {"good"}
    # fail-safe from the first sample of the outage; the refused writes keep it there until a
    # write is accepted again (at 320, the first sample back), so AUTO returns at 321
    failsafe = (t >= 300) & (t < 321)
    assert set(tr["state_y1"][failsafe]) == {"FAILSAFE"} and set(tr["state_y2"][failsafe]) == {"FAILSAFE"}
    assert set(tr["state_y1"][~failsafe]) == {"AUTO"} and set(tr["state_y2"][~failsafe]) == {"AUTO"}
    assert result.failsafe_samples == {"top": 21, "bottom": 21}
    # outputs go to the configured fail-safe: hold the last output / the safe value
    k0 = int(np.argmax(out))
    assert np.all(tr["u1"][failsafe] == tr["u1"][k0 - 1])
    assert np.all(tr["u2"][failsafe] == 0.2)
    # the driver reconnected when the server returned, and control resumed without a bump
    k1 = int(np.argmax(t >= 321))
    for u, y, r, kc, ti in (("u1", "y1", "r_y1", 0.2, 4.44), ("u2", "y2", "r_y2", -0.04, 2.67)):
        e = tr[r][k1] - tr[y][k1]
        assert abs(tr[u][k1] - tr[u][k1 - 1]) <= abs(kc / ti * e) + 1e-12, u  # integral step only, no P kick
    assert len(np.unique(tr["u1"][k1:])) > 10  # controlling again
    # one refused write per tag and outage sample, with the driver's reason; none after
    assert result.io_errors["refused_by_tag"] == {"u1": 20, "u2": 20}
    plant = result.drivers["plant"]
    assert plant["state"] == "closed" and plant["connects"] == 2 and plant["refused_writes"] == 40
    assert plant["timeouts"] == 0 and plant["exceptions"] == 0
    # nothing non-finite ever reached the plant; every sample outside the outage was written
    assert server.rejected_writes == 0
    assert all(math.isfinite(v) for _, _, v in server.writes)
    assert server.k == 300 + 80 + 1  # 300 before, 80 after, plus the shutdown write of the safe outputs
    assert np.all(np.isfinite(tr["u1"])) and np.all(np.isfinite(tr["u2"]))


@pytest.mark.asyncio
async def test_server_refuses_non_finite_outputs() -> None:
    from pymodbus.client import AsyncModbusTcpClient

    from drivers.modbus_map import ModbusAddress, encode

    server = server_for(sim_config())
    port = await server.start()
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0, reconnect_delay=0)
    try:
        assert await client.connect()
        nan_regs = [0x7FC0, 0x0000]  # float32 quiet NaN
        good = encode(0.5, ModbusAddress(table="holding", address=0, type="float32"))
        resp = await client.write_registers(0, nan_regs + good, device_id=1)
        assert resp.isError() and resp.exception_code == 3  # illegal data value
        assert server.rejected_writes == 1 and server.k == 0 and list(server.u) == [0.0, 0.0]
        resp = await client.write_registers(0, good + good, device_id=1)
        assert not resp.isError() and server.k == 1 and list(server.u) == [0.5, 0.5]
        resp = await client.read_input_registers(100, count=2, device_id=1)  # past the map
        assert resp.isError() and resp.exception_code == 2
    finally:
        client.close()
        await server.close()


def test_sim_serve_command_two_terminal_demo() -> None:
    """`edge sim serve` in a subprocess (terminal 1) and `run_app` on the Modbus config (terminal 2)."""
    import select
    import subprocess

    from edge.runtime import run_app

    cmd = [
        sys.executable,
        "-m",
        "edge.cli",
        "sim",
        "serve",
        "--protocol",
        "modbus",
        "--port",
        "0",
        "--config",
        str(SIM_CFG),
        "--lockstep",
        "--duration",
        "200 min",
        "--linger",
        "0.5",
        "--idle-exit",
        "30",
    ]
    proc = subprocess.Popen(cmd, cwd=str(ROOT), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30)
        assert ready, "server did not start within 30 s"
        line = proc.stdout.readline()  # type: ignore[union-attr]
        match = re.search(r"on 127\.0\.0\.1:(\d+) ", line)
        assert match, line
        result = run_app(modbus_config(int(match.group(1))), clock=SimClock(), duration=200 * MIN)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "server exit (duration served): 200 samples served" in out
    assert result.samples == 200 and set(result.trend["q_y1"]) == {"good"}
    ref = run_app(sim_config(), clock=SimClock(), duration=200 * MIN)
    assert float(np.max(np.abs(ref.trend["y1"] - result.trend["y1"]))) <= 1e-5
    assert float(np.max(np.abs(ref.trend["y1"]))) > 0.1  # the scenario moved the plant


def _env() -> dict[str, str]:
    import os

    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.mark.parametrize("host", ["0.0.0.0", "10.1.2.3", "localhost", "::"])
def test_sim_serve_refuses_non_loopback_hosts(host: str, capsys: pytest.CaptureFixture[str]) -> None:
    from edge.cli import main

    code = main(["sim", "serve", "--protocol", "modbus", "--port", "0", "--config", str(SIM_CFG), "--host", host])
    assert code == 2
    err = capsys.readouterr().err
    assert "loopback" in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--port", "70000"], "port must be 0..65535"),
        (["--speed", "-1"], "finite number > 0"),
        (["--protocol", "profibus"], "invalid choice"),
        (["--duration", "10"], "needs a unit"),
    ],
)
def test_sim_serve_bad_arguments(args: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    from edge.cli import main

    base = {"--protocol": "modbus", "--config": str(SIM_CFG)}
    argv = ["sim", "serve"]
    for key, value in base.items():
        if key not in args:
            argv += [key, value]
    with pytest.raises(SystemExit) as info:
        main(argv + args)
    assert info.value.code == 2
    assert message in capsys.readouterr().err


def test_sim_serve_needs_a_simulator_config(capsys: pytest.CaptureFixture[str]) -> None:
    from edge.cli import main

    code = main(["sim", "serve", "--protocol", "modbus", "--port", "0", "--config", str(MODBUS_CFG)])
    assert code == 2
    assert "no driver of type 'simulator'" in capsys.readouterr().err


@pytest.mark.asyncio
async def test_real_time_mode_advances_by_the_scaled_clock() -> None:
    """Without lockstep the plant advances every period / speed wall seconds on its own;
    one read of y1, y2 and k is one request, so it is a consistent snapshot."""
    import asyncio
    import struct

    from drivers.base import TagBinding
    from drivers.modbus import ModbusDriver, ModbusOptions
    from drivers.modbus_map import ModbusAddress
    from sim.plant_config import PlantOptions

    server = PlantModbusServer(PlantOptions(model="wood-berry"), "regulatory", 60.0, speed=1200.0)  # 50 ms / sample
    port = await server.start()
    tags = [
        TagBinding(n, ModbusAddress(table="input", address=a, type=t), False)
        for n, a, t in (("y1", 0, "float32"), ("y2", 2, "float32"), ("k", 14, "uint32"))
    ]
    driver = ModbusDriver("p", ModbusOptions(host="127.0.0.1", port=port), tags, SimClock(), 60.0)
    try:
        await driver.activate()
        r: dict = {}
        for _ in range(200):  # bounded: at most 200 x 50 ms
            r = await driver.read(["y1", "y2", "k"])
            if r["k"].value >= 12:
                break
            await asyncio.sleep(0.05)
    finally:
        await driver.close()
        await server.close()
    k = int(r["k"].value)
    assert k >= 12
    ref = PlantOptions(model="wood-berry").build(60.0)
    for _ in range(k):
        ref.step([0.0, 0.0, 0.34])  # u held at 0, the regulatory scenario's feed step from t = 0
    f32 = [struct.unpack(">f", struct.pack(">f", v))[0] for v in ref.outputs]
    assert [r["y1"].value, r["y2"].value] == f32
    assert r["y1"].value > 0 and r["y2"].value > 0  # the feed step moved the plant (after its 8.1 / 3.4 min delays)


@pytest.mark.parametrize(("writer", "message"), [("10.0.0.1", "not a loopback address"), ("127.0.0.1:x", "port")])
def test_sim_serve_refuses_a_bad_writer(writer: str, message: str, capsys: pytest.CaptureFixture[str]) -> None:
    from edge.cli import main

    argv = ["sim", "serve", "--protocol", "modbus", "--port", "0", "--config", str(SIM_CFG), "--writer", writer]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
