"""Shared pieces of the OPC UA tests: the plant server, a driver on it, readiness waits.

Every wait is bounded (``wait_for``) and polls a condition, never a guessed sleep.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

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
    return PlantOpcUaServer(PlantOptions(), scenario, MIN, lockstep=True, security=parsed, pki=pki, **kw)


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
