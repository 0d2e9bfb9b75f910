"""The driver contract as executable checks, for every driver (built-in or third-party).

A driver's test suite provides a ``ContractHarness``: how to build the driver bound to
some input and output tags, and how to stop and restart its real counterpart (a server
on 127.0.0.1, a bus node). ``tests/test_driver_contract.py`` runs every check below over
every registered driver; a third-party package runs the same checks with its harness::

    from drivers.contract import CHECKS
    @pytest.mark.parametrize("check", CHECKS)
    async def test_contract(check, my_harness):
        await check(my_harness)

Each check raises AssertionError with a message saying which promise broke.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from typing import Protocol

from drivers.base import Driver, Quality, Reading, WriteResult


class ContractHarness(Protocol):
    """How the checks reach one driver and its real counterpart."""

    #: a peer that can go away (False for an in-process driver such as the simulator)
    has_peer: bool
    #: input tags to read, and output values that are valid to write
    inputs: Sequence[str]
    outputs: Mapping[str, float]
    #: the longest one read may block (seconds of wall time), timeouts included
    read_budget: float
    #: how long the driver may take to be back after its peer restarted (backoff included)
    reconnect_within: float

    async def start_peer(self) -> None: ...

    async def stop_peer(self) -> None: ...

    def make_driver(self) -> Driver:
        """A new driver, configured (``configure()`` called), not yet active."""
        ...


async def _read(driver: Driver, tags: Sequence[str], budget: float) -> dict[str, Reading]:
    started = time.monotonic()
    try:
        readings = await asyncio.wait_for(driver.read(list(tags)), timeout=budget * 3 + 1.0)
    except Exception as exc:  # the promise is that nothing comes out of read()
        raise AssertionError(f"read() raised {type(exc).__name__}: {exc}") from exc
    took = time.monotonic() - started
    assert took <= budget * 1.5 + 0.5, f"read() blocked {took:.2f} s, more than its budget {budget:g} s"
    assert set(readings) == set(tags), f"read() answered {sorted(readings)}, asked {sorted(tags)}"
    for name, reading in readings.items():
        assert isinstance(reading, Reading), f"{name}: read() gave {reading!r}, not a Reading"
        assert isinstance(reading.quality, Quality), f"{name}: quality {reading.quality!r}"
    return readings


def _check_results(results: Mapping[str, WriteResult], asked: Mapping[str, float]) -> None:
    assert set(results) == set(asked), f"write() answered {sorted(results)}, asked {sorted(asked)}"
    for name, result in results.items():
        assert isinstance(result, WriteResult), f"{name}: write() gave {result!r}, not a WriteResult"
        assert result.accepted or result.reason, f"{name}: refused without a reason"


async def check_reads_have_quality_and_writes_have_results(h: ContractHarness) -> None:
    """With the peer up: every tag read has a quality, GOOD values are finite, and one
    write gives one accepted result per tag."""
    await h.start_peer()
    driver = h.make_driver()
    try:
        await driver.activate()
        deadline = time.monotonic() + h.reconnect_within
        readings = await _read(driver, h.inputs, h.read_budget)
        while not all(r.usable for r in readings.values()) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)  # a pushed driver fills its cache after the first data arrives
            readings = await _read(driver, h.inputs, h.read_budget)
        bad = {n: (r.quality.value, r.status) for n, r in readings.items() if not r.usable}
        assert not bad, f"peer up but not GOOD: {bad}"
        results = await driver.write(dict(h.outputs))
        _check_results(results, h.outputs)
        refused = {n: r.reason for n, r in results.items() if not r.accepted}
        assert not refused, f"peer up but writes refused: {refused}"
        health = driver.health()
        assert health.state == "connected", f"health says {health.state!r} with the peer up"
    finally:
        await driver.close()


async def check_dead_peer_is_bad_not_an_exception(h: ContractHarness) -> None:
    """The peer goes away: reads are BAD (never GOOD, never an exception) within the read
    budget, writes are refused per tag with a reason."""
    if not h.has_peer:
        return
    await h.start_peer()
    driver = h.make_driver()
    try:
        await driver.activate()
        await _read(driver, h.inputs, h.read_budget)
        await h.stop_peer()
        readings: dict[str, Reading] = {}
        for _ in range(3):  # the first read may still see a cached value; three periods are plenty
            readings = await _read(driver, h.inputs, h.read_budget)
            if not any(r.quality is Quality.GOOD for r in readings.values()):
                break
            await asyncio.sleep(h.read_budget)
        good = [n for n, r in readings.items() if r.quality is Quality.GOOD]
        assert not good, f"peer down but still GOOD: {good}"
        results = await driver.write(dict(h.outputs))
        _check_results(results, h.outputs)
        accepted = [n for n, r in results.items() if r.accepted]
        assert not accepted, f"peer down but writes accepted: {accepted}"
    finally:
        await driver.close()
        await h.start_peer()


async def check_reconnects_after_the_peer_returns(h: ContractHarness) -> None:
    """Peer down then up again: GOOD values come back without a new driver."""
    if not h.has_peer:
        return
    await h.start_peer()
    driver = h.make_driver()
    try:
        await driver.activate()
        await _read(driver, h.inputs, h.read_budget)
        await h.stop_peer()
        await _read(driver, h.inputs, h.read_budget)
        await h.start_peer()
        deadline = time.monotonic() + h.reconnect_within
        readings = await _read(driver, h.inputs, h.read_budget)
        while not all(r.usable for r in readings.values()):  # bounded by the deadline
            assert time.monotonic() < deadline, (
                f"not GOOD again {h.reconnect_within:g} s after the peer returned: "
                f"{ {n: (r.quality.value, r.status) for n, r in readings.items()} }"
            )
            await asyncio.sleep(0.05)
            readings = await _read(driver, h.inputs, h.read_budget)
        assert all(math.isfinite(r.value) for r in readings.values())
    finally:
        await driver.close()


async def check_close_is_idempotent(h: ContractHarness) -> None:
    """close() twice, and close() of a driver never activated, do not raise."""
    await h.start_peer()
    never = h.make_driver()
    await never.close()
    await never.close()
    driver = h.make_driver()
    await driver.activate()
    await driver.close()
    await driver.close()


async def check_deactivate_writes_the_safe_outputs(h: ContractHarness) -> None:
    """deactivate(safe) answers one result per safe output (accepted with the peer up)."""
    await h.start_peer()
    driver = h.make_driver()
    try:
        await driver.activate()
        await _read(driver, h.inputs, h.read_budget)
        results = await driver.deactivate(dict(h.outputs))
        _check_results(results, h.outputs)
        assert all(r.accepted for r in results.values()), {n: r.reason for n, r in results.items()}
    finally:
        await driver.close()


CHECKS: list[Callable[[ContractHarness], Awaitable[None]]] = [
    check_reads_have_quality_and_writes_have_results,
    check_dead_peer_is_bad_not_an_exception,
    check_reconnects_after_the_peer_returns,
    check_close_is_idempotent,
    check_deactivate_writes_the_safe_outputs,
]
