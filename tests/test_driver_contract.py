"""Every registered driver against the same promises (drivers/contract.py), each with its
real counterpart on 127.0.0.1 or in-process. A driver that lands adds its harness here."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from typing import ClassVar

import pytest

from drivers import load_driver_class
from drivers.base import Driver, TagBinding
from drivers.contract import CHECKS, ContractHarness
from edge.clock import SimClock, WallClock


class SimulatorHarness:
    """The in-process simulator: no peer to lose."""

    has_peer = False
    inputs = ("y1", "y2", "d", "r1")
    outputs: ClassVar[dict[str, float]] = {"u1": 0.1, "u2": -0.1}
    read_budget = 0.5
    reconnect_within = 1.0

    async def start_peer(self) -> None:
        """In-process: nothing to start."""

    async def stop_peer(self) -> None:
        """In-process: nothing to stop."""

    def make_driver(self) -> Driver:
        cls = load_driver_class("simulator")
        opts = cls.options_model.model_validate({"scenario": "servo"})
        tags = [TagBinding(n, n) for n in self.inputs] + [TagBinding(n, n, writable=True) for n in self.outputs]
        driver = cls("plant", opts, tags, SimClock(), 60.0)
        driver.configure()
        return driver


class ModbusHarness:
    """A pymodbus server (the plain register bank) on an ephemeral loopback port."""

    has_peer = True
    inputs = ("y1", "y2")
    outputs: ClassVar[dict[str, float]] = {"u1": 0.25, "u2": -0.5}
    read_budget = 0.3
    reconnect_within = 5.0

    def __init__(self) -> None:
        from sim.modbus_server import RegisterBank

        self.bank = RegisterBank(64)

    async def start_peer(self) -> None:
        await self.bank.start()

    async def stop_peer(self) -> None:
        await self.bank.stop()

    def make_driver(self) -> Driver:
        cls = load_driver_class("modbus")
        opts = cls.options_model.model_validate(
            {
                "host": "127.0.0.1",
                "port": self.bank.port,
                "timeout": "0.3 s",
                "reconnect_min": "0.05 s",
                "reconnect_max": "0.2 s",
            }
        )
        tags = [
            TagBinding("y1", cls.validate_address({"table": "input", "address": 0, "type": "float32"})),
            TagBinding("y2", cls.validate_address({"table": "input", "address": 2, "type": "float32"})),
            TagBinding("u1", cls.validate_address({"table": "holding", "address": 0, "type": "float32"}), True, False),
            TagBinding("u2", cls.validate_address({"table": "holding", "address": 2, "type": "float32"}), True, False),
        ]
        driver = cls("dev", opts, tags, WallClock(), 1.0)
        driver.configure()
        return driver


class CanHarness:
    """The Wood-Berry plant node (sim/can_node.py) with its python-can-remote bridge on an
    ephemeral loopback port; the driver joins with ``interface: remote``. Stopping the
    peer closes the bridge, as unplugging a USB adapter would."""

    has_peer = True
    inputs = ("y1", "y2")
    outputs: ClassVar[dict[str, float]] = {"u1": 0.25, "u2": -0.5}
    read_budget = 0.3
    reconnect_within = 5.0

    def __init__(self) -> None:
        self.node = None  # type: ignore[var-annotated]
        self.port = 0

    async def start_peer(self) -> None:
        if self.node is not None:
            return
        from drivers.simulator import SimulatorOptions
        from sim.can_node import PlantCanNode
        from sim.plant_host import PlantHost

        plant = SimulatorOptions.model_validate({"scenario": "servo"}).plant
        host = PlantHost(plant, "servo", 60.0)
        self.node = PlantCanNode(host, "config/woodberry.dbc", bridge=("127.0.0.1", self.port), speed=600.0)
        await self.node.start()
        self.port = self.node.port

    async def stop_peer(self) -> None:
        if self.node is not None:
            node, self.node = self.node, None
            await node.close()

    def make_driver(self) -> Driver:
        cls = load_driver_class("can")
        opts = cls.options_model.model_validate(
            {
                "database": "config/woodberry.dbc",
                "interface": "remote",
                "channel": f"ws://127.0.0.1:{self.port}/",
                "reconnect_min": "0.05 s",
                "reconnect_max": "0.2 s",
            }
        )
        tags = [
            TagBinding("y1", cls.validate_address({"message": "WB_Measurements", "signal": "Y1"})),
            TagBinding("y2", cls.validate_address({"message": "WB_Measurements", "signal": "Y2"})),
            TagBinding("u1", cls.validate_address({"message": "WB_Command", "signal": "U1"}), True, False),
            TagBinding("u2", cls.validate_address({"message": "WB_Command", "signal": "U2"}), True, False),
        ]
        driver = cls("bus", opts, tags, WallClock(), 1.0)
        driver.configure()
        return driver


def _opcua_harness() -> ContractHarness:
    from opcua_fixtures import OpcUaHarness

    return OpcUaHarness()


HARNESSES: dict[str, Callable[[], ContractHarness]] = {
    "simulator": SimulatorHarness,
    "modbus": ModbusHarness,
    "can": CanHarness,
    "opcua": _opcua_harness,
}


@pytest.fixture(params=sorted(HARNESSES))
async def harness(request: pytest.FixtureRequest) -> AsyncIterator[ContractHarness]:
    h = HARNESSES[request.param]()
    yield h
    await h.stop_peer()


@pytest.mark.parametrize("check", CHECKS, ids=[c.__name__.removeprefix("check_") for c in CHECKS])
async def test_driver_keeps_the_contract(harness: ContractHarness, check) -> None:  # type: ignore[no-untyped-def]
    await check(harness)


def test_every_builtin_driver_has_a_contract_harness() -> None:
    from drivers import BUILTIN_DRIVERS

    missing = sorted(set(BUILTIN_DRIVERS) - set(HARNESSES))
    assert not missing, f"drivers without a contract harness in this file: {missing}"
