"""The Modbus plant server against another Modbus stack: Debian's ``mbpoll`` (libmodbus),
run as a process against the server on 127.0.0.1. It reads the register map of
docs/MODBUS.md (float32 big-endian input registers, the uint32 sample counter), writes U
(one lockstep sample), and is refused a write of half a float32 and a request for another
unit id. ``.ci/run`` installs mbpoll; elsewhere the test is skipped saying so."""

from __future__ import annotations

import asyncio
import re
import shutil
from collections.abc import AsyncIterator

import pytest

from sim.modbus_server import PlantModbusServer
from sim.plant_config import PlantOptions

MBPOLL = shutil.which("mbpoll")
pytestmark = pytest.mark.skipif(MBPOLL is None, reason="mbpoll is not installed (apt-get install mbpoll)")


@pytest.fixture
async def server() -> AsyncIterator[PlantModbusServer]:
    s = PlantModbusServer(PlantOptions(model="wood-berry"), "servo", 60.0, lockstep=True)
    await s.start()
    try:
        yield s
    finally:
        await s.close()


async def mbpoll(port: int, *args: str, values: tuple[str, ...] = ()) -> tuple[int, dict[int, float]]:
    """Run mbpoll once (PDU addressing, 2 s time-out) and return its exit code and the
    values it printed by reference. The server keeps serving while it runs."""
    assert MBPOLL is not None
    argv = [MBPOLL, "-p", str(port), "-o", "2", "-0", "-1", *args, "127.0.0.1"]
    if values:
        argv += ["--", *values]
    proc = await asyncio.create_subprocess_exec(*argv, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT)
    out, _ = await asyncio.wait_for(proc.communicate(), timeout=30)
    printed = {int(ref): float(v) for ref, v in re.findall(r"^\[(\d+)\]:\s+(\S+)$", out.decode(), re.M)}
    return int(proc.returncode or 0), printed


async def test_mbpoll_reads_the_register_map(server: PlantModbusServer) -> None:
    code, floats = await mbpoll(server.port, "-t", "3:float", "-B", "-r", "0", "-c", "7")
    assert code == 0
    for name in ("y1", "y2", "d", "r1", "r2", "r1.next", "r2.next"):
        entry = server.map[name]
        assert floats[entry.address] == pytest.approx(server.plant_host.value(name), abs=1e-6), name
    assert floats[server.map["r1"].address] == 1.0  # the servo scenario's unit step, so not all zeros
    code, ints = await mbpoll(server.port, "-t", "3:int", "-B", "-r", str(server.map["k"].address), "-c", "1")
    assert (code, ints) == (0, {server.map["k"].address: 0})


async def test_mbpoll_writes_u_and_the_lockstep_plant_advances(server: PlantModbusServer) -> None:
    code, _ = await mbpoll(server.port, "-t", "4:float", "-B", "-r", "0", values=("1.5", "-0.25"))
    assert code == 0
    assert list(server.u) == [1.5, -0.25]
    assert server.k == 1
    code, floats = await mbpoll(server.port, "-t", "4:float", "-B", "-r", "0", "-c", "2")
    assert (code, floats) == (0, {0: 1.5, 2: -0.25})


async def test_mbpoll_is_refused_half_a_value_and_another_unit(server: PlantModbusServer) -> None:
    code, _ = await mbpoll(server.port, "-t", "4", "-r", "0", values=("5",))
    assert code != 0
    assert server.refusals["ILLEGAL_ADDRESS"] == 1 and list(server.u) == [0.0, 0.0]
    code, printed = await mbpoll(server.port, "-a", "7", "-t", "3", "-r", "0")
    assert code != 0 and printed == {}
