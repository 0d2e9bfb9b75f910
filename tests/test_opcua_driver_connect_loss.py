"""A connection lost while the driver waits for its new subscription's first publish fails
that connection attempt (the reconnect backoff retries it); it does not count a dead
session as connected.

Before the fix the loss was ignored there: ``_drop`` saw ``not _connected`` and returned,
``_connect`` went on after its bounded wait and marked the dead session connected
(``connects`` counted, health ``connected``), and nothing would ever report that loss again
(asyncua's supervisor reports a loss once and, with its auto-reconnect off, stops).

Why the window is caught every time, not by luck (asyncua 2.1, server and client in this
test's event loop):

* the server's subscription task publishes at its start (the startup message, empty: no
  monitored items yet) and then once per publishing interval; a monitored item's first
  value is queued at its creation (``InternalSubscription._triggered_datachanges``) and
  goes out only at the next cycle, here ``sampling_interval`` = 1 s after the subscription
  was created (the client's first Publish request is sent before its CreateMonitoredItems
  on the same connection, so it takes the startup message, not the values);
* the test polls (every 10 ms, bounded) for the state in which the server has created
  every monitored item of the driver's subscription and still holds every first value,
  *and* the driver has its subscription (``_subscribe`` past CreateMonitoredItems, in its
  wait for ``_all_seen``) and is not connected;
* in the same synchronous step as that check (no ``await`` between them, so nothing else
  in the loop runs) it aborts the server side of the driver's connection: no first value
  can reach the driver any more, the client sees the transport lost inside the wait.

The window is about 1 s wide against a 10 ms poll; missing it (the loop stalled for the
whole second) fails the test with a message saying so, never passes it.
"""

from __future__ import annotations

import asyncio
import logging
import re
import time

import pytest
from opcua_fixtures import INPUTS, driver_for, plant_server, plant_tags, until

from drivers.base import Quality
from drivers.opcua import OpcUaDriver
from sim.opcua_server import PlantOpcUaServer

# what the driver says of the loss: asyncua's supervisor reports the transport lost, then tells
# the subscription BadShutdown; the driver keeps the first report, the root cause
LOSS = re.compile(r"connection lost")
SAMPLING = 1.0  # s: publishing interval, i.e. the width of the window before the first values go out


def _first_values_held(server: PlantOpcUaServer, items: int) -> bool:
    """The server has created ``items`` monitored items in one subscription and has sent
    none of their first values yet (a publish takes them all out of the queue at once)."""
    assert server._server is not None
    for sub in server._server.iserver.subscription_service.subscriptions.values():
        if len(sub.monitored_item_srv._monitored_items) == items and len(sub._triggered_datachanges) == items:
            return True
    return False


def _waiting_for_first_publish(driver: OpcUaDriver) -> bool:
    """The driver is in ``_subscribe``'s bounded wait: subscription and items created, not up."""
    return driver._subscription is not None and not driver._connected and not driver._all_seen.is_set()


def _abort_connections(server: PlantOpcUaServer) -> int:
    """Abort (no flush) the server side of every client connection; returns how many."""
    assert server._server is not None and server._server.bserver is not None
    n = 0
    for proto in list(server._server.bserver.clients):
        if proto.transport is not None:
            proto.transport.abort()
            n += 1
    return n


async def test_connection_lost_while_waiting_for_the_first_publish_fails_the_attempt(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING, logger="edge.drivers.opcua")
    server = plant_server()
    await server.start()
    driver = driver_for(server.endpoint, plant_tags(), input="subscription", sampling_interval=f"{SAMPLING} s")
    items = len(INPUTS)
    activating = asyncio.create_task(driver.activate())
    try:
        deadline = time.monotonic() + 10.0
        while not (_first_values_held(server, items) and _waiting_for_first_publish(driver)):
            assert not activating.done(), f"activate() ended before the window: {driver.health()}"
            assert not driver._all_seen.is_set(), "the first publish came before the check saw the window (missed)"
            assert time.monotonic() < deadline, "timed out waiting for the driver's monitored items on the server"
            await asyncio.sleep(0.01)
        # no await since the check: the first values are still on the server, the driver waits for them
        assert _abort_connections(server) == 1
        await server.stop()  # and the port closed, so the retries fail until the restart below

        # activate() gives the attempt up after its bounded wait (max(timeout, 3 x sampling) = 3 s here)
        await asyncio.wait_for(activating, timeout=3 * SAMPLING + 5.0)
        health = driver.health()  # activate()'s verdict, taken before the reconnector's first retry
        assert health.counters["connects"] == 0, f"a dead session counted as connected: {health}"
        assert health.counters["failed_connects"] >= 1 and health.counters["lost"] == 0, health.counters
        assert health.state != "connected" and not health.connected, health
        assert LOSS.search(health.last_error or ""), health.last_error
        assert health.counters["notifications"] == 0, "a first value reached the driver: the window was missed"
        got = await driver.read(list(INPUTS))
        assert all(r.quality is Quality.BAD for r in got.values()), {n: (r.quality, r.status) for n, r in got.items()}
        assert all(LOSS.search(r.status) for r in got.values()), {n: r.status for n, r in got.items()}
        said = [r.getMessage() for r in caplog.records if r.name == "edge.drivers.opcua"]
        assert any("not reachable yet" in m and LOSS.search(m) for m in said), said

        await server.start()  # same port
        await until(lambda: driver.health().connected, "the reconnect after the restart", timeout=10.0)
        assert driver.health().counters["connects"] == 1, driver.health().counters
        got = await driver.read(list(INPUTS))
        assert all(r.quality is Quality.GOOD for r in got.values()), {n: r.status for n, r in got.items()}
    finally:
        if not activating.done():
            activating.cancel()
        try:
            await activating
        except BaseException:
            pass
        await driver.close()
        await server.close()
