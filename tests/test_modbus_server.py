"""The Modbus plant server's rules (issue 11), each against real pymodbus clients on
127.0.0.1: one writer in lockstep, multi-register values only whole, U within the
plant's declared limits, unknown unit ids answered without a traceback, and the
published sample counter."""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import pytest
from pydantic import ValidationError
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.constants import ExcCodes

from drivers.base import ACCEPTED, Quality, TagBinding
from drivers.modbus import ModbusDriver, ModbusOptions
from drivers.modbus_map import ModbusAddress, encode
from edge.clock import SimClock
from edge.errors import ConfigError
from sim.modbus_server import PlantModbusServer, WriterRule
from sim.plant_config import PlantOptions

F32 = ModbusAddress(table="holding", address=0, type="float32")


def regs(*values: float) -> list[int]:
    """float32 big-endian registers, NaN and infinities included (what a faulty client sends)."""
    out: list[int] = []
    for v in values:
        out += encode(v, F32) if math.isfinite(v) else list(struct.unpack(">HH", struct.pack(">f", v)))
    return out


@asynccontextmanager
async def served(**kw: object) -> AsyncIterator[PlantModbusServer]:
    kw.setdefault("lockstep", True)
    server = PlantModbusServer(PlantOptions(model="wood-berry"), "servo", 60.0, **kw)  # type: ignore[arg-type]
    await server.start()
    try:
        yield server
    finally:
        await server.close()


@asynccontextmanager
async def client(port: int, source: str | None = None) -> AsyncIterator[AsyncModbusTcpClient]:
    c = AsyncModbusTcpClient(
        "127.0.0.1",
        port=port,
        timeout=5,
        retries=0,
        reconnect_delay=0,
        source_address=None if source is None else (source, 0),
    )
    try:
        assert await c.connect(), "no connection to the server on 127.0.0.1"
        yield c
    finally:
        c.close()


async def wait_until(predicate, what: str) -> None:  # type: ignore[no-untyped-def]
    """Wait (bounded: 500 x 10 ms of event-loop turns) for the server to see a change."""
    import asyncio

    for _ in range(500):
        if predicate():
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.asyncio
async def test_in_lockstep_only_the_first_writer_moves_the_plant(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="edge.sim.modbus")
    async with served() as server, client(server.port) as first, client(server.port) as stray:
        assert not (await first.write_registers(0, regs(0.5, -0.25), device_id=1)).isError()
        assert server.k == 1 and list(server.u) == [0.5, -0.25]
        resp = await stray.write_registers(0, regs(1.0, 1.0), device_id=1)
        assert resp.isError() and resp.exception_code == ExcCodes.ILLEGAL_FUNCTION
        assert server.k == 1 and list(server.u) == [0.5, -0.25]  # not applied, the plant did not move
        assert server.refusals == {"ILLEGAL_FUNCTION": 1}
        assert any("refused with ILLEGAL_FUNCTION" in r.getMessage() for r in caplog.records)
        # a reading client is welcome
        assert not (await stray.read_input_registers(0, count=2, device_id=1)).isError()
        # the Modbus driver as the stray client: the refusal reaches it by name, per tag
        tags = [TagBinding(n, ModbusAddress(table="holding", address=a, type="float32"), True) for n, a in (("u1", 0),)]
        driver = ModbusDriver("stray", ModbusOptions(host="127.0.0.1", port=server.port), tags, SimClock(), 60.0)
        await driver.activate()
        try:
            result = (await driver.write({"u1": 1.0}))["u1"]
            assert not result.accepted and result.reason == "ILLEGAL_FUNCTION"
        finally:
            await driver.close()
        assert not (await first.write_registers(0, regs(0.75, -0.25), device_id=1)).isError()
        assert server.k == 2
        # the writer's claim ends with its connection: a controller that reconnects carries on
        first.close()
        await wait_until(lambda: server.writer is None, "the writer's connection to close")
        assert not (await stray.write_registers(0, regs(0.1, 0.2), device_id=1)).isError()
        assert server.k == 3 and list(server.u) == pytest.approx([0.1, 0.2], abs=1e-7)


@pytest.mark.asyncio
async def test_writer_option_admits_only_the_named_client() -> None:
    async with (
        served(writer="127.0.0.2") as server,
        client(server.port) as other,
        client(server.port, source="127.0.0.2") as named,
    ):
        resp = await other.write_registers(0, regs(0.5, 0.5), device_id=1)  # first, but not the named one
        assert resp.isError() and resp.exception_code == ExcCodes.ILLEGAL_FUNCTION
        assert not (await named.write_registers(0, regs(0.5, 0.5), device_id=1)).isError()
        assert server.k == 1 and server.refusals == {"ILLEGAL_FUNCTION": 1}
    with pytest.raises(ConfigError, match="not a loopback address"):
        WriterRule.parse("10.0.0.1")
    with pytest.raises(ConfigError, match="port must be"):
        WriterRule.parse("127.0.0.1:0")
    assert WriterRule.parse("[::1]:4000") == WriterRule("::1", 4000)
    assert WriterRule.parse("127.0.0.1:4000").matches(("127.0.0.1", 4000))
    assert not WriterRule.parse("127.0.0.1:4000").matches(("127.0.0.1", 4001))


@pytest.mark.asyncio
async def test_half_of_a_float_is_refused_and_nothing_of_the_request_is_applied() -> None:
    async with served() as server, client(server.port) as c:
        hi, lo = regs(0.5)
        resp = await c.write_register(0, hi, device_id=1)  # the first half of u1 alone
        assert resp.isError() and resp.exception_code == ExcCodes.ILLEGAL_ADDRESS
        resp = await c.write_registers(1, [lo, hi], device_id=1)  # second half of u1, first half of u2
        assert resp.isError() and resp.exception_code == ExcCodes.ILLEGAL_ADDRESS
        assert list(server.u) == [0.0, 0.0] and server.k == 0
        assert (await c.read_holding_registers(0, count=4, device_id=1)).registers == [0, 0, 0, 0]
        # each value whole, even in separate requests, is fine: the plant advances once both are written
        assert not (await c.write_registers(0, regs(0.5), device_id=1)).isError()
        assert server.k == 0
        assert not (await c.write_registers(2, regs(-0.5), device_id=1)).isError()
        assert server.k == 1 and list(server.u) == [0.5, -0.5]
        assert server.refusals == {"ILLEGAL_ADDRESS": 2}


@pytest.mark.asyncio
async def test_outputs_outside_the_declared_limits_or_not_finite_are_illegal_values() -> None:
    async with served() as server, client(server.port) as c:
        assert server.plant_host.input_limits == {"u1": (-1.95, 1.95), "u2": (-1.71, 1.71)}  # the preset's
        for u1 in (1e30, 2.0, -1.96, math.nan, math.inf):
            resp = await c.write_registers(0, regs(u1, 0.0), device_id=1)
            assert resp.isError() and resp.exception_code == ExcCodes.ILLEGAL_VALUE, u1
        assert server.k == 0 and list(server.u) == [0.0, 0.0]
        assert not (await c.write_registers(0, regs(1.9, -1.7), device_id=1)).isError()
        assert server.k == 1
    custom = PlantOptions(model="wood-berry", input_limits={"u1": (-0.5, 0.5)})
    server = PlantModbusServer(custom, "servo", 60.0, lockstep=True)
    await server.start()
    try:
        async with client(server.port) as c:
            resp = await c.write_registers(0, regs(0.6, 5.0), device_id=1)
            assert resp.isError() and resp.exception_code == ExcCodes.ILLEGAL_VALUE
            assert not (await c.write_registers(0, regs(0.5, 5.0), device_id=1)).isError()  # u2: unbounded
    finally:
        await server.close()


def test_input_limits_are_validated_and_default_to_the_preset() -> None:
    assert PlantOptions(model="wood-berry").limits() == {"u1": (-1.95, 1.95), "u2": (-1.71, 1.71)}
    assert PlantOptions(model="wood-berry", manipulated=["r", "s"]).limits() == {"r": (-1.95, 1.95), "s": (-1.71, 1.71)}
    assert PlantOptions(model="wood-berry", input_limits={}).limits() == {}
    one = {"gain": 1.0, "tau": "60 s"}
    assert PlantOptions(model=None, channels=[[one]]).limits() == {}  # a general matrix declares none
    with pytest.raises(ValidationError, match="'d' is not a manipulated input"):
        PlantOptions(input_limits={"d": (0, 1)})
    with pytest.raises(ValidationError, match="need low < high"):
        PlantOptions(input_limits={"u1": (1, -1)})


@pytest.mark.asyncio
async def test_unknown_unit_id_answers_gateway_no_response_and_logs_no_traceback(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.DEBUG)
    async with served() as server, client(server.port) as c:
        for _ in range(2):
            resp = await c.read_input_registers(0, count=2, device_id=7)
            assert resp.isError() and resp.exception_code == ExcCodes.GATEWAY_NO_RESPONSE
        resp = await c.write_registers(0, regs(0.5, 0.5), device_id=7)
        assert resp.isError() and resp.exception_code == ExcCodes.GATEWAY_NO_RESPONSE
        assert server.k == 0 and list(server.u) == [0.0, 0.0]
        assert not (await c.read_input_registers(0, count=2, device_id=1)).isError()  # the served unit still answers
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "Traceback" not in text and "KeyError" not in text
    warnings = [r for r in caplog.records if "unit id 7" in r.getMessage()]
    assert len(warnings) == 1 and "GATEWAY_NO_RESPONSE" in warnings[0].getMessage()  # once, not per request


@pytest.mark.asyncio
async def test_the_sample_counter_k_is_published_after_every_advance() -> None:
    async with served() as server:
        entry = server.map["k"]
        tags = [
            TagBinding("k", ModbusAddress(table="input", address=entry.address, type="uint32"), False),
            TagBinding("u1", ModbusAddress(table="holding", address=0, type="float32"), True),
            TagBinding("u2", ModbusAddress(table="holding", address=2, type="float32"), True),
        ]
        driver = ModbusDriver("hil", ModbusOptions(host="127.0.0.1", port=server.port), tags, SimClock(), 60.0)
        await driver.activate()
        try:
            seen = []
            for _ in range(3):
                r = (await driver.read(["k"]))["k"]
                assert r.quality is Quality.GOOD
                seen.append(r.value)
                assert await driver.write({"u1": 0.1, "u2": 0.1}) == {"u1": ACCEPTED, "u2": ACCEPTED}
            assert seen == [0.0, 1.0, 2.0] and server.k == 3
        finally:
            await driver.close()


async def raw_exchange(port: int, frames: list[bytes], answers: int) -> list[bytes]:
    """Send raw Modbus TCP frames on one connection and collect ``answers`` whole answers
    (MBAP length-delimited), bounded at 5 s."""
    import asyncio

    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        for frame in frames:
            writer.write(frame)
        await writer.drain()
        out: list[bytes] = []
        for _ in range(answers):
            head = await asyncio.wait_for(reader.readexactly(6), 5)
            out.append(head + await asyncio.wait_for(reader.readexactly(int.from_bytes(head[4:6], "big")), 5))
        return out
    finally:
        writer.close()


def mbap(tid: int, unit: int, pdu: bytes) -> bytes:
    return tid.to_bytes(2, "big") + b"\x00\x00" + (len(pdu) + 1).to_bytes(2, "big") + bytes([unit]) + pdu


@pytest.mark.asyncio
async def test_function_codes_it_does_not_serve_are_answered_and_the_connection_lives_on() -> None:
    """An undecodable function code (0x41), a decodable one the plant does not serve
    (diagnostics, 8) and a read in the same byte stream: two ILLEGAL_FUNCTION exceptions
    with their transaction ids, then the read's answer (pymodbus's framer and PDUs, our
    dispatch)."""
    async with served() as server:
        answers = await raw_exchange(
            server.port,
            [
                mbap(7, 1, b"\x41\x00\x00"),
                mbap(8, 1, b"\x08\x00\x00\x12\x34"),
                mbap(9, 1, b"\x04\x00\x06\x00\x02"),  # r1 (float32 at input 6)
            ],
            3,
        )
    by_tid = {int.from_bytes(a[0:2], "big"): a[7:] for a in answers}
    assert by_tid[7] == bytes([0x41 | 0x80, ExcCodes.ILLEGAL_FUNCTION])
    assert by_tid[8] == bytes([0x08 | 0x80, ExcCodes.ILLEGAL_FUNCTION])
    assert by_tid[9][:2] == b"\x04\x04" and struct.unpack(">f", by_tid[9][2:6])[0] == 1.0
