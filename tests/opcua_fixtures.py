"""Shared pieces of the OPC UA tests: the plant server, a driver on it, readiness waits.

Every wait is bounded (``wait_for``) and polls a condition, never a guessed sleep.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any, ClassVar

from drivers.base import TagBinding
from drivers.opcua import OpcUaDriver, OpcUaOptions
from drivers.opcua_security import Security, parse_security
from edge.clock import WallClock
from sim.opcua_server import NAMESPACE_URI, PlantOpcUaServer
from sim.plant_config import PlantOptions

MIN = 60.0
INPUTS = ("Y1", "Y2", "D", "R1", "R2", "R1Next", "R2Next", "K")
OUTPUTS = ("U1", "U2")


def plant_server(
    *, security: str | list[str] = "none", pki: Path | None = None, scenario: str = "servo", **kw: Any
) -> PlantOpcUaServer:
    settings = [security] if isinstance(security, str) else security
    parsed: list[Security] = [parse_security(s) for s in settings]
    return PlantOpcUaServer(
        PlantOptions(), scenario, MIN, lockstep=True, security=parsed, pki=pki, server_clock=False, **kw
    )


def plant_tags(names: tuple[str, ...] = INPUTS, outputs: tuple[str, ...] = OUTPUTS) -> list[TagBinding]:
    tags = [TagBinding(n, OpcUaDriver.validate_address(f"nsu={NAMESPACE_URI};s=WoodBerry.{n}")) for n in names]
    tags += [
        TagBinding(
            n, OpcUaDriver.validate_address(f"nsu={NAMESPACE_URI};s=WoodBerry.{n}"), writable=True, readable=False
        )
        for n in outputs
    ]
    return tags


def driver_for(endpoint: str, tags: list[TagBinding], **options: Any) -> OpcUaDriver:
    opts = OpcUaOptions.model_validate(
        {
            "endpoint": endpoint,
            "security": "none",
            "sampling_interval": "20 ms",
            "timeout": "2 s",
            "keepalive": "0.5 s",
            "reconnect_min": "0.05 s",
            "reconnect_max": "0.2 s",
            "seed": 1,
            **options,
        }
    )
    driver = OpcUaDriver("plant", opts, tags, WallClock(), MIN)
    driver.configure()
    return driver


@asynccontextmanager
async def running(driver: OpcUaDriver) -> AsyncIterator[OpcUaDriver]:
    await driver.activate()
    try:
        yield driver
    finally:
        await driver.close()


async def until(cond: Callable[[], Any], what: str, timeout: float = 10.0) -> None:
    """Poll ``cond`` (sync or async) until true; AssertionError naming ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        result = cond()
        if asyncio.iscoroutine(result):
            result = await result
        if result:
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        await asyncio.sleep(0.01)


class OpcUaHarness:
    """The plant server for drivers/contract.py: the peer goes away and comes back on its
    network side (every connection dropped, the port closed), the driver subscribes."""

    has_peer = True
    inputs = ("Y1", "Y2", "D")
    outputs: ClassVar[dict[str, float]] = {"U1": 0.25, "U2": -0.5}
    read_budget = 0.5
    reconnect_within = 10.0

    def __init__(self) -> None:
        self.server = plant_server()

    async def start_peer(self) -> None:
        await self.server.start()

    async def stop_peer(self) -> None:
        await self.server.stop()

    def make_driver(self) -> OpcUaDriver:
        return driver_for(self.server.endpoint, plant_tags(self.inputs), timeout="0.5 s")
