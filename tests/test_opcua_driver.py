"""The OPC UA driver against real asyncua servers on 127.0.0.1 (ephemeral ports): data
types, addressing by namespace URI and browse path, per-node status, both input modes,
and a server outage. Security is in test_opcua_security.py."""

from __future__ import annotations

import asyncio
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
from asyncua import Server, ua
from conftest import ROOT
from opcua_fixtures import INPUTS, driver_for, plant_server, plant_tags, running, until

from drivers.base import Quality, TagBinding
from drivers.opcua import MAX_TIMEOUTS, OpcUaDriver, OpcUaOptions
from edge.errors import DriverError
from sim.opcua_server import NAMESPACE_URI

TYPES_URI = "urn:edge-controller:test:types"
# (VariantType, values to round-trip); an independent check reads the server's own node
ROUND_TRIP: dict[ua.VariantType, list[float]] = {
    ua.VariantType.Double: [math.pi, -0.0, 5e-324, 1.7976931348623157e308, -1 / 3],
    ua.VariantType.Float: [0.5, -1.9, 3.0e38],
    ua.VariantType.SByte: [-128, 127, 0],
    ua.VariantType.Byte: [0, 255],
    ua.VariantType.Int16: [-32768, 32767, -1],
    ua.VariantType.UInt16: [0, 65535],
    ua.VariantType.Int32: [-(2**31), 2**31 - 1],
    ua.VariantType.UInt32: [0, 2**32 - 1],
    ua.VariantType.Int64: [-(2**53), 2**53],
    ua.VariantType.UInt64: [0, 2**53],
    ua.VariantType.Boolean: [0, 1, 0],
}
OUT_OF_RANGE = {
    ua.VariantType.Int16: 40000.0,
    ua.VariantType.Byte: -1.0,
    ua.VariantType.Boolean: 0.5,
    ua.VariantType.Float: 1e39,
}


@pytest.fixture
async def types_server() -> AsyncIterator[tuple[Server, str, int]]:
    """A plain asyncua server with one writable variable per numeric DataType; two
    namespaces registered before ours so its index is not the obvious one."""
    server = Server()
    await server.init()
    server.set_endpoint("opc.tcp://127.0.0.1:0/types")
    server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
    for uri in ("urn:other:a", "urn:other:b"):
        await server.register_namespace(uri)
    idx = await server.register_namespace(TYPES_URI)
    obj = await server.nodes.objects.add_object(ua.NodeId("Types", idx), ua.QualifiedName("Types", idx))
    for vt in ROUND_TRIP:
        start = False if vt is ua.VariantType.Boolean else 0
        var = await obj.add_variable(
            ua.NodeId(f"Types.{vt.name}", idx), ua.QualifiedName(vt.name, idx), ua.Variant(start, vt)
        )
        await var.set_writable(True)
    ro = await obj.add_variable(ua.NodeId("Types.ReadOnly", idx), ua.QualifiedName("ReadOnly", idx), 1.0)
    assert ro is not None
    await obj.add_variable(ua.NodeId("Types.Text", idx), ua.QualifiedName("Text", idx), "not a number")
    await server.start()
    port = server.bserver.port  # type: ignore[union-attr]
    try:
        yield server, f"opc.tcp://127.0.0.1:{port}/types", idx
    finally:
        await server.stop()


def _type_tags() -> list[TagBinding]:
    return [
        TagBinding(vt.name, OpcUaDriver.validate_address(f"nsu={TYPES_URI};s=Types.{vt.name}"), writable=True)
        for vt in ROUND_TRIP
    ]


@pytest.mark.parametrize("mode", ["read", "subscription"])
async def test_every_datatype_round_trips(types_server: tuple[Server, str, int], mode: str) -> None:
    server, endpoint, idx = types_server
    driver = driver_for(endpoint, _type_tags(), input=mode)
    async with running(driver):
        for i in range(max(len(v) for v in ROUND_TRIP.values())):
            batch = {vt.name: vals[i] for vt, vals in ROUND_TRIP.items() if i < len(vals)}
            results = await driver.write(batch)
            assert all(r.accepted for r in results.values()), results
            for vt in ROUND_TRIP:
                if vt.name not in batch:
                    continue
                dv = await server.get_node(ua.NodeId(f"Types.{vt.name}", idx)).read_data_value()
                assert dv.Value.VariantType is vt  # encoded in the node's own DataType
                expected = batch[vt.name]
                if vt is ua.VariantType.Float:
                    assert dv.Value.Value == pytest.approx(expected, rel=1e-7)
                else:
                    assert dv.Value.Value == (bool(expected) if vt is ua.VariantType.Boolean else expected)

            async def arrived(batch: dict[str, float] = batch) -> bool:
                got = await driver.read(list(batch))
                return all(
                    r.quality is Quality.GOOD and r.value == pytest.approx(batch[n], rel=1e-7) for n, r in got.items()
                )

            await until(arrived, f"{mode} readback of write {i}")
        for vt, value in OUT_OF_RANGE.items():
            before = (await server.get_node(ua.NodeId(f"Types.{vt.name}", idx)).read_data_value()).Value.Value
            result = (await driver.write({vt.name: value}))[vt.name]
            assert not result.accepted, (vt, result)
            assert "range" in result.reason or "Boolean" in result.reason, result
            after = (await server.get_node(ua.NodeId(f"Types.{vt.name}", idx)).read_data_value()).Value.Value
            assert after == before  # nothing was sent


async def test_integer_outputs_round_to_nearest(types_server: tuple[Server, str, int]) -> None:
    server, endpoint, idx = types_server
    async with running(driver_for(endpoint, _type_tags(), input="read")) as driver:
        assert (await driver.write({"Int16": 12.6}))["Int16"].accepted
        assert await server.get_node(ua.NodeId("Types.Int16", idx)).read_value() == 13


async def test_bad_addresses_are_one_clear_error(types_server: tuple[Server, str, int]) -> None:
    _, endpoint, _ = types_server
    tags = [
        TagBinding("missing", OpcUaDriver.validate_address(f"nsu={TYPES_URI};s=Types.Nope")),
        TagBinding("ro_out", OpcUaDriver.validate_address(f"nsu={TYPES_URI};s=Types.ReadOnly"), writable=True),
        TagBinding("text", OpcUaDriver.validate_address(f"nsu={TYPES_URI};s=Types.Text")),
    ]
    driver = driver_for(endpoint, tags)
    with pytest.raises(DriverError) as err:
        await driver.activate()
    await driver.close()
    msg = str(err.value)
    assert "tag 'missing'" in msg and "s=Types.Nope" in msg and "BadNodeIdUnknown" in msg
    assert "tag 'ro_out'" in msg and "not writable" in msg
    assert "tag 'text'" in msg and "DataType" in msg
    bad_ns = [TagBinding("y", OpcUaDriver.validate_address("nsu=urn:nowhere;s=Types.Double"))]
    driver = driver_for(endpoint, bad_ns)
    with pytest.raises(DriverError, match="namespace 'urn:nowhere' is not on the server"):
        await driver.activate()
    await driver.close()


async def test_browse_path_and_index_forms(types_server: tuple[Server, str, int]) -> None:
    server, endpoint, idx = types_server
    tags = [
        TagBinding("by_path", OpcUaDriver.validate_address({"path": "Types/Double", "namespace": TYPES_URI})),
        TagBinding("by_index", OpcUaDriver.validate_address(f"ns={idx};s=Types.Double")),
    ]
    await server.get_node(ua.NodeId("Types.Double", idx)).write_value(2.5)
    async with running(driver_for(endpoint, tags, input="read")) as driver:
        got = await driver.read(["by_path", "by_index"])
    assert got["by_path"].value == got["by_index"].value == 2.5
    assert got["by_path"].quality is Quality.GOOD and got["by_path"].source_time is not None


def test_address_and_option_errors() -> None:
    with pytest.raises(ValueError, match="cannot read NodeId"):
        OpcUaDriver.validate_address("WoodBerry.Y1")
    with pytest.raises(ValueError, match="needs `namespace`"):
        OpcUaDriver.validate_address({"path": "WoodBerry/Y1"})
    with pytest.raises(ValueError, match="unknown security policy"):
        OpcUaOptions(endpoint="opc.tcp://127.0.0.1:4840", security="Basic128")
    with pytest.raises(ValueError, match=r"opc\.tcp://"):
        OpcUaOptions(endpoint="http://127.0.0.1:4840")
    with pytest.raises(ValueError, match="exactly one of password_env or password_file"):
        OpcUaOptions.model_validate({"endpoint": "opc.tcp://h:1", "user": {"username": "op"}})
    with pytest.raises(ValueError, match=r"[Ee]xtra"):
        OpcUaOptions.model_validate({"endpoint": "opc.tcp://h:1", "user": {"username": "op", "password": "x"}})
    assert OpcUaOptions(endpoint="opc.tcp://h:1").security == "Basic256Sha256,SignAndEncrypt"  # secure by default
    assert OpcUaDriver.cycle_budget(OpcUaOptions(endpoint="opc.tcp://h:1", input="read", timeout="0.5 s")) == 1.0


async def test_namespace_by_uri_survives_reordered_namespaces() -> None:
    """The same addresses read the same plant whatever index the server gives the URI."""
    seen = []
    for extra in ([], ["urn:x:1", "urn:x:2", "urn:x:3"]):
        server = plant_server(extra_namespaces=extra)
        await server.start()
        try:
            async with running(driver_for(server.endpoint, plant_tags(), input="read")) as driver:
                assert all((await driver.write({"U1": 0.5, "U2": -0.3})).values())
                got = await driver.read(list(INPUTS))
        finally:
            await server.close()
        assert all(r.quality is Quality.GOOD for r in got.values()), got
        seen.append((server.ns_index, {n: r.value for n, r in got.items()}))
    (i1, v1), (i2, v2) = seen
    assert i1 != i2
    assert v1 == v2 and v1["K"] == 1.0


@pytest.mark.parametrize("mode", ["read", "subscription"])
async def test_bad_status_on_one_node_only_that_tag(mode: str) -> None:
    server = plant_server()
    await server.start()
    try:
        async with running(driver_for(server.endpoint, plant_tags(), input=mode)) as driver:
            await server.set_status("y1", ua.StatusCodes.BadSensorFailure)
            await server.set_status("y2", ua.StatusCodes.UncertainLastUsableValue)

            async def flagged() -> bool:
                got = await driver.read(list(INPUTS))
                return got["Y1"].quality is Quality.BAD and got["Y2"].quality is Quality.UNCERTAIN

            await until(flagged, "Y1 BAD and Y2 UNCERTAIN")
            got = await driver.read(list(INPUTS))
            assert got["Y1"].status == "BadSensorFailure" and got["Y2"].status == "UncertainLastUsableValue"
            assert all(got[n].quality is Quality.GOOD for n in INPUTS if n not in ("Y1", "Y2")), got
            await server.set_status("y1", None)
            await server.set_status("y2", None)

            async def clear() -> bool:
                return all(r.quality is Quality.GOOD for r in (await driver.read(list(INPUTS))).values())

            await until(clear, "all GOOD again")
    finally:
        await server.close()


async def _closed_loop(mode: str, samples: int) -> list[tuple[float, ...]]:
    """A proportional loop on both outputs through a lockstep server; in subscription
    mode each sample waits (bounded) for the pushed counter K of the new sample."""
    server = plant_server(scenario="servo")
    await server.start()
    rows = []
    try:
        async with running(driver_for(server.endpoint, plant_tags(), input=mode)) as driver:
            for k in range(samples):

                async def sample_k(k: int = k) -> bool:
                    r = (await driver.read(["K"]))["K"]
                    return r.quality is Quality.GOOD and r.value == k

                await until(sample_k, f"sample {k} in {mode} mode")
                got = await driver.read(list(INPUTS))
                y1, y2, r1, r2 = (got[n].value for n in ("Y1", "Y2", "R1", "R2"))
                u1, u2 = 0.2 * (r1 - y1), -0.04 * (r2 - y2)
                rows.append((y1, y2, r1, r2, u1, u2))
                assert all(r.accepted for r in (await driver.write({"U1": u1, "U2": u2})).values())
    finally:
        await server.close()
    return rows


async def test_subscription_and_read_give_the_same_closed_loop() -> None:
    by_read = await _closed_loop("read", 30)
    by_sub = await _closed_loop("subscription", 30)
    assert by_read == by_sub
    assert any(abs(row[0]) > 0.1 for row in by_read)  # the servo step moved the plant


@pytest.mark.parametrize("mode", ["read", "subscription"])
async def test_server_restart_bad_at_once_then_fresh_good(mode: str) -> None:
    server = plant_server()
    await server.start()
    try:
        async with running(driver_for(server.endpoint, plant_tags(), input=mode)) as driver:
            assert all((await driver.write({"U1": 1.0, "U2": 0.0})).values())

            async def sample_1() -> bool:
                return (await driver.read(["K"]))["K"].value == 1.0

            await until(sample_1, "sample 1")
            before = await driver.read(list(INPUTS))
            assert all(r.quality is Quality.GOOD for r in before.values())
            await server.stop()

            async def all_bad() -> bool:
                return all(r.quality is Quality.BAD for r in (await driver.read(list(INPUTS))).values())

            await until(all_bad, "every tag BAD after the server went away", timeout=5.0)
            assert not driver.health().connected
            results = await driver.write({"U1": 1.0, "U2": 0.0})
            assert not any(r.accepted for r in results.values())  # nothing written while down
            await server.advance()  # the plant moves on while the network is down
            seen_good_while_down: list[str] = []

            async def watch() -> None:  # every event-loop turn of the reconnect (cancelled below)
                while True:
                    got = await driver.read(list(INPUTS))
                    if not driver.health().connected:
                        seen_good_while_down.extend(n for n, r in got.items() if r.quality is Quality.GOOD)
                    await asyncio.sleep(0)

            watcher = asyncio.create_task(watch())
            await server.start()

            async def fresh_good() -> bool:
                got = await driver.read(list(INPUTS))
                return all(r.quality is Quality.GOOD for r in got.values()) and got["K"].value == 2.0

            try:
                await until(fresh_good, "GOOD again with the new sample after the restart", timeout=15.0)
            finally:
                watcher.cancel()
            # values that came during the reconnect count only once it has: never GOOD while health
            # says disconnected (subscription mode used to show them in between)
            assert not seen_good_while_down
            assert driver.health().counters["lost"] >= 1 and driver.health().counters["connects"] >= 2
            assert (await driver.write({"U1": 0.5, "U2": 0.0}))["U1"].accepted
    finally:
        await server.close()


async def test_missing_server_is_not_fatal_and_connects_later() -> None:
    server = plant_server()
    await server.start()
    endpoint = server.endpoint
    await server.stop()
    async with running(driver_for(endpoint, plant_tags(), input="subscription")) as driver:
        got = await driver.read(["Y1"])
        assert got["Y1"].quality is Quality.BAD and "not connected" in got["Y1"].status
        await server.start()
        try:
            await until(lambda: driver.health().connected, "connection once the server is up", timeout=15.0)

            async def good() -> bool:
                return (await driver.read(["Y1"]))["Y1"].quality is Quality.GOOD

            await until(good, "first value")
        finally:
            await server.close()


async def test_pushed_values_go_stale_when_the_subscription_dies() -> None:
    """A subscription that stops publishing (the server's publish loop gone, the socket
    still open) must not leave GOOD values behind: STALE by max_age."""
    server = plant_server()
    await server.start()
    try:
        tags = [TagBinding("Y1", OpcUaDriver.validate_address(f"nsu={NAMESPACE_URI};s=WoodBerry.Y1"), max_age=0.3)]
        driver = driver_for(server.endpoint, tags, input="subscription", keepalive="0.1 s")
        async with running(driver):
            await until(lambda: driver.cached("Y1") is not None, "first value")
            assert (await driver.read(["Y1"]))["Y1"].quality is Quality.GOOD
            await asyncio.sleep(0.5)  # longer than max_age: keep-alives keep the value current
            assert (await driver.read(["Y1"]))["Y1"].quality is Quality.GOOD
            iserver = server._server.iserver  # type: ignore[union-attr]
            for sub in list(iserver.subscription_service.subscriptions.values()):
                await sub.stop()  # the server-side subscription dies; the session lives on

            async def stale() -> bool:
                return (await driver.read(["Y1"]))["Y1"].quality is Quality.STALE

            await until(stale, "STALE once no publish arrives for max_age", timeout=5.0)
            # asyncua's stale-subscription watchdog then recreates it: fresh data, GOOD again

            async def good() -> bool:
                return (await driver.read(["Y1"]))["Y1"].quality is Quality.GOOD

            await until(good, "GOOD after the subscription was recreated", timeout=10.0)
    finally:
        await server.close()


async def test_hung_server_reads_are_bounded_then_reconnect(tmp_path: Path) -> None:
    """The server process frozen (SIGSTOP: the socket stays open, nothing answers): every
    read returns BAD within its timeout, three timeouts drop the session, and once the
    process runs again the driver reconnects by itself."""
    proc = subprocess.Popen(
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
            "--security",
            "none",
            "--config",
            str(ROOT / "config" / "woodberry-sim.yaml"),
            "--idle-exit",
            "120",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=tmp_path,
    )
    try:
        assert proc.stdout is not None
        endpoint = None
        for _ in range(200):  # bounded: the banner comes within a few lines
            line = proc.stdout.readline()
            if not line:
                break
            m = re.search(r"at (opc\.tcp://\S+)", line)
            if m:
                endpoint = m.group(1)
                break
        assert endpoint, "server did not start"
        driver = driver_for(endpoint, plant_tags(("Y1", "D")), input="read", timeout="0.3 s", keepalive="5 s")
        async with running(driver):
            assert (await driver.read(["Y1"]))["Y1"].quality is Quality.GOOD
            os.kill(proc.pid, signal.SIGSTOP)
            try:
                for _ in range(MAX_TIMEOUTS):
                    started = time.monotonic()
                    got = await driver.read(["Y1", "D"])
                    took = time.monotonic() - started
                    assert took < 0.3 * 1.5 + 0.5, took
                    assert {r.quality for r in got.values()} == {Quality.BAD}
                assert not driver.health().connected  # dropped after MAX_TIMEOUTS timeouts
                assert driver.health().counters["timeouts"] >= MAX_TIMEOUTS
                results = await driver.write({"U1": 0.1, "U2": 0.1})
                assert not any(r.accepted for r in results.values())
            finally:
                os.kill(proc.pid, signal.SIGCONT)

            async def good() -> bool:
                return (await driver.read(["Y1"]))["Y1"].quality is Quality.GOOD

            await until(good, "GOOD again after the server runs again", timeout=30.0)
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
