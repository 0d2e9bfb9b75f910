"""What this project relies on in asyncua, python-can and python-can-remote beyond their
public, documented API (docs/DEPENDENCIES.md lists each use, why there is no public way,
and the test here that pins it).

Each test exercises the library itself, on loopback, with no project code in between where
it can, and fails with a message that names the library and the reliance: a release that
changes one of these fails here, not as a hang or a distant failure elsewhere.
"""

from __future__ import annotations

import asyncio
import functools
import inspect
import logging
import socket
import socketserver
import threading
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

import can
import pytest
from asyncua import Client, Server, ua
from asyncua.common.callback import CallbackType
from asyncua.crypto.permission_rules import User, UserRole
from asyncua.server.internal_session import SessionState
from asyncua.server.user_managers import UserManager
from opcua_fixtures import until

import drivers.opcua
from sim.can_bridge import BridgeServer, ClientSocket

NS = "urn:edge-controller:test:contracts"


def broken(library: str, reliance: str) -> str:
    """The failure message: which library changed what this project relies on."""
    return f"{library} no longer behaves as this project relies on: {reliance} (docs/DEPENDENCIES.md)"


def contract(library: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """A name relied on that is gone or changed shape fails the test with ``broken``'s message
    (not a bare AttributeError or TypeError)."""

    def decorate(test: Callable[..., Any]) -> Callable[..., Any]:
        def failure(exc: Exception) -> AssertionError:
            return AssertionError(broken(library, f"{type(exc).__name__}: {exc}"))

        if inspect.iscoroutinefunction(test):

            @functools.wraps(test)
            async def run_async(*args: Any, **kwargs: Any) -> Any:
                try:
                    return await test(*args, **kwargs)
                except (AttributeError, TypeError, KeyError) as exc:
                    raise failure(exc) from exc

            return run_async

        @functools.wraps(test)
        def run(*args: Any, **kwargs: Any) -> Any:
            try:
                return test(*args, **kwargs)
            except (AttributeError, TypeError, KeyError) as exc:
                raise failure(exc) from exc

        return run

    return decorate


class _OneUserPerSession(UserManager):
    """Anonymous sessions, each with its own User object (as the plant server's managers do)."""

    def get_user(self, iserver: Any, username: Any = None, password: Any = None, certificate: Any = None) -> User:
        return User(role=UserRole.User, name="anonymous")


@asynccontextmanager
async def plain_server(user_manager: UserManager | None = None) -> AsyncIterator[tuple[Server, str, Any]]:
    """A plain asyncua Server on 127.0.0.1, an ephemeral port, no security; one writable Double."""
    server = Server(user_manager=user_manager)
    await server.init()
    server.disable_clock(True)
    server.set_endpoint("opc.tcp://127.0.0.1:0/contracts")
    server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
    idx = await server.register_namespace(NS)
    var = await server.nodes.objects.add_variable(ua.NodeId("X", idx), ua.QualifiedName("X", idx), 1.0)
    await var.set_writable(True)
    await server.start()
    try:
        assert server.bserver is not None, broken("asyncua", "Server.bserver is the listening BinaryServer")
        port = server.bserver.port
        assert isinstance(port, int) and port > 0, broken("asyncua", "BinaryServer.port is the bound port after start")
        yield server, f"opc.tcp://127.0.0.1:{port}/contracts", var
    finally:
        await server.stop()


# ---------------------------------------------------------------- asyncua, server side


@contract("asyncua")
async def test_asyncua_server_reports_its_ephemeral_port_and_restarts_its_network_side() -> None:
    """sim/opcua_server.py: port 0 gives a free port, read back from ``server.bserver.port``;
    ``stop()`` / ``start()`` of ``bserver`` drop every connection and listen again on the same
    port with the address space kept (a plant server taken away mid-run and brought back)."""
    async with plain_server() as (server, url, var):
        client = Client(url, timeout=2)
        await client.connect()
        lost = asyncio.Event()

        async def on_lost(exc: Exception) -> None:
            lost.set()

        client.connection_lost_callback = on_lost
        await var.write_value(2.5)
        bserver = server.bserver
        assert bserver is not None
        port = bserver.port
        await bserver.stop()
        await asyncio.wait_for(lost.wait(), 10)  # every connection dropped
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
        bserver.port = port
        await bserver.start()
        assert bserver.port == port, broken("asyncua", "BinaryServer.start() listens on BinaryServer.port again")
        again = Client(url, timeout=2)
        await again.connect()
        try:
            assert await again.get_node(var.nodeid).read_value() == 2.5, broken(
                "asyncua", "BinaryServer.stop()/start() keep the address space"
            )
        finally:
            await again.disconnect()
        client.disconnect_socket()


@contract("asyncua")
async def test_asyncua_callbacks_carry_the_session_user_found_on_the_server_connections() -> None:
    """sim/opcua_server.py's one-writer rule: a PreWrite callback's ``event.user`` is the
    writing session's User, that session is ``proto.processor.session`` of one of
    ``server.bserver.clients`` (with its ``peer_name``), and a closed session's ``state`` is
    ``SessionState.Closed`` (or its connection is gone from the list)."""
    seen: list[Any] = []

    async def pre_write(event: Any, dispatcher: Any) -> None:
        if event.is_external:
            seen.append(event.user)

    async with plain_server(_OneUserPerSession()) as (server, url, var):
        server.subscribe_server_callback(CallbackType.PreWrite, pre_write)
        a, b = Client(url, timeout=2), Client(url, timeout=2)
        await a.connect()
        await b.connect()
        await a.get_node(var.nodeid).write_value(3.0)
        await b.get_node(var.nodeid).write_value(4.0)
        assert len(seen) == 2 and seen[0] is not seen[1], broken(
            "asyncua", "PreWrite callbacks get event.is_external and one event.user object per session"
        )
        bserver = server.bserver
        assert bserver is not None
        sessions = {}
        for proto in list(bserver.clients):
            session = proto.processor.session if proto.processor is not None else None
            if session is not None:
                sessions[id(session.user)] = (session, proto.peer_name)
        assert all(id(u) in sessions for u in seen), broken(
            "asyncua", "bserver.clients[i].processor.session.user is the User the callbacks get"
        )
        session_a, peer = sessions[id(seen[0])]
        assert isinstance(peer, tuple) and peer[0] == "127.0.0.1", broken("asyncua", "OPCUAProtocol.peer_name")
        assert session_a.state == SessionState.Activated, broken("asyncua", "InternalSession.state")
        await a.disconnect()

        def a_closed() -> bool:
            on_a_connection = any(
                p.processor is not None and p.processor.session is session_a for p in list(bserver.clients)
            )
            return session_a.state == SessionState.Closed or not on_a_connection

        await until(a_closed, broken("asyncua", "a closed session is SessionState.Closed or off bserver.clients"))
        await b.disconnect()


@contract("asyncua")
async def test_asyncua_prewrite_takes_nodes_out_and_postwrite_puts_results_back() -> None:
    """sim/opcua_server.py refuses single nodes of a Write: PreWrite removes them from
    ``event.request_params.NodesToWrite`` (the address space then does not apply them) and
    PostWrite rewrites ``event.response_params`` in place (the client gets that list)."""
    held: dict[int, list[Any]] = {}

    async def pre_write(event: Any, dispatcher: Any) -> None:
        params = event.request_params
        held[id(params)] = list(params.NodesToWrite)
        params.NodesToWrite = params.NodesToWrite[:1]  # refuse every node but the first

    async def post_write(event: Any, dispatcher: Any) -> None:
        params, results = event.request_params, event.response_params
        nodes = held.pop(id(params))
        refused = ua.StatusCode(ua.UInt32(ua.StatusCodes.BadOutOfRange))
        results[:] = [*results, *[refused] * (len(nodes) - len(results))]
        params.NodesToWrite = nodes

    async with plain_server() as (server, url, var):
        idx = await server.get_namespace_index(NS)
        other = await server.nodes.objects.add_variable(ua.NodeId("Y", idx), ua.QualifiedName("Y", idx), 7.0)
        await other.set_writable(True)
        server.subscribe_server_callback(CallbackType.PreWrite, pre_write)
        server.subscribe_server_callback(CallbackType.PostWrite, post_write)
        async with Client(url, timeout=2) as client:
            nodes = [client.get_node(var.nodeid), client.get_node(other.nodeid)]
            codes = await client.write_values(nodes, [5.0, 9.0], raise_on_partial_error=False)
            assert [c.name for c in codes] == ["Good", "BadOutOfRange"], broken(
                "asyncua", "PostWrite's event.response_params is the list the client receives"
            )
            assert await nodes[0].read_value() == 5.0
            assert await nodes[1].read_value() == 7.0, broken(
                "asyncua", "a node taken out of NodesToWrite in PreWrite is not written"
            )


@contract("asyncua")
async def test_asyncua_status_error_raised_in_a_callback_is_a_service_fault() -> None:
    """sim/opcua_server.py's fault injection: a ``ua.UaStatusCodeError`` raised in a PreRead
    callback makes the server answer a ServiceFault with that code (one ERROR line, no
    traceback), and the session goes on."""
    fail = [ua.StatusCodes.BadCommunicationError]

    async def pre_read(event: Any, dispatcher: Any) -> None:
        if event.is_external and fail:
            raise ua.UaStatusCodeError(fail.pop())

    async with plain_server() as (server, url, var):
        server.subscribe_server_callback(CallbackType.PreRead, pre_read)
        async with Client(url, timeout=2) as client:
            node = client.get_node(var.nodeid)
            with pytest.raises(ua.UaStatusCodeError) as err:
                await client.read_attributes([node])
            assert err.value.code == ua.StatusCodes.BadCommunicationError, broken(
                "asyncua", "a UaStatusCodeError raised in a server callback is a ServiceFault with its code"
            )
            assert (await client.read_attributes([node]))[0].Value.Value == 1.0  # the session goes on


@contract("asyncua")
async def test_asyncua_server_subscription_state_the_connect_loss_test_reads() -> None:
    """tests/test_opcua_driver_connect_loss.py and tests/test_opcua_driver.py look into the
    server's subscriptions (no public view exists): ``iserver.subscription_service.subscriptions``,
    each with ``monitored_item_srv._monitored_items`` and ``_triggered_datachanges`` (the first
    values queued until the next publish) and a ``stop()``; and each connection's
    ``transport`` on ``bserver.clients`` (aborted to lose a connection at an exact moment)."""
    async with plain_server() as (server, url, var), Client(url, timeout=2) as client:
        sub = await client.create_subscription(1000, None)  # iterator mode: no handler needed
        await sub.subscribe_data_change([client.get_node(var.nodeid)], queuesize=1)
        subs = list(server.iserver.subscription_service.subscriptions.values())
        assert len(subs) == 1, broken("asyncua", "InternalServer.subscription_service.subscriptions")
        internal = subs[0]
        assert len(internal.monitored_item_srv._monitored_items) == 1, broken(
            "asyncua", "InternalSubscription.monitored_item_srv._monitored_items"
        )
        assert len(internal._triggered_datachanges) in (0, 1), broken(
            "asyncua", "InternalSubscription._triggered_datachanges"
        )
        assert callable(getattr(internal, "stop", None)), broken("asyncua", "InternalSubscription.stop()")
        assert server.bserver is not None
        transports = [p.transport for p in list(server.bserver.clients)]
        assert len(transports) == 1 and callable(getattr(transports[0], "abort", None)), broken(
            "asyncua", "bserver.clients[i].transport is the connection's asyncio transport"
        )
        await sub.delete()


# ---------------------------------------------------------------- asyncua, client side


@contract("asyncua")
async def test_asyncua_client_logs_on_the_loggers_the_driver_filters() -> None:
    """drivers/opcua.py makes asyncua's client tracebacks one line with a filter on each of
    its loggers (a logger filter is not inherited): the names must be the ones asyncua's
    client creates, and it must create no other."""
    async with plain_server() as (_server, url, var), Client(url, timeout=2) as client:
        await client.get_node(var.nodeid).read_value()
    existing = {n for n in logging.Logger.manager.loggerDict if n.startswith("asyncua.client.")}
    ours = set(drivers.opcua._ASYNCUA_CLIENT_LOGGERS)
    client_modules = {n for n in existing if not n.startswith("asyncua.client.ha")}  # HA client: unused
    assert ours <= existing, broken("asyncua", f"its client logs on {sorted(ours - existing)}")
    assert client_modules <= ours, broken("asyncua", f"new client loggers {sorted(client_modules - ours)}")
    assert "asyncua.common.copy_node_util" in logging.Logger.manager.loggerDict, broken(
        "asyncua", "instantiate's warnings come from the asyncua.common.copy_node_util logger"
    )


@contract("asyncua")
async def test_asyncua_subscription_keepalive_moves_last_publish_at() -> None:
    """drivers/opcua.py refreshes cached values on a keep-alive of a live subscription: it
    reads ``Subscription.last_publish_at`` (moved by every publish, keep-alives included)
    and ``Subscription.subscription_id``."""
    async with plain_server() as (_server, url, var), Client(url, timeout=2) as client:
        params = ua.CreateSubscriptionParameters(
            RequestedPublishingInterval=50,
            RequestedMaxKeepAliveCount=1,
            RequestedLifetimeCount=30,
            MaxNotificationsPerPublish=0,
            PublishingEnabled=True,
            Priority=0,
        )
        sub = await client.create_subscription(params, None)
        assert isinstance(sub.subscription_id, int), broken("asyncua", "Subscription.subscription_id")
        await sub.subscribe_data_change([client.get_node(var.nodeid)], queuesize=1)
        await until(lambda: sub.last_publish_at is not None, "the first publish")
        moves: list[float] = []
        for _ in range(3):  # the value never changes: these are keep-alives
            last = sub.last_publish_at
            await until(lambda last=last: sub.last_publish_at != last, broken("asyncua", "keep-alives"))
            assert sub.last_publish_at is not None
            moves.append(sub.last_publish_at)
        assert moves == sorted(moves), broken("asyncua", "last_publish_at is a monotonic time")
        await sub.delete()


# ---------------------------------------------------------------- python-can, python-can-remote


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the send error, below
@contract("python-can")
def test_python_can_thread_based_cyclic_task_re_encodes_each_frame_and_exposes_its_thread() -> None:
    """drivers/can.py runs ``can.broadcastmanager.ThreadBasedCyclicSendTask`` itself on a
    python-can-remote bus: ``modifier_callback`` is called before every frame; it waits for
    ``task.thread`` after ``stop()`` (nothing of the task follows the safe outputs) and tells a
    task that died on a send error by ``task.stopped``."""
    channel = f"contracts-{time.monotonic_ns()}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    count = [0]

    def modify(msg: can.Message) -> None:
        count[0] += 1
        msg.data = bytearray([count[0] % 256])

    task = can.broadcastmanager.ThreadBasedCyclicSendTask(
        tx, threading.Lock(), can.Message(arbitration_id=0x10, data=[0], is_extended_id=False), 0.01,
        modifier_callback=modify,
    )  # fmt: skip
    try:
        frames = [rx.recv(2.0) for _ in range(3)]
        data = [f.data[0] for f in frames if f is not None]
        assert len(data) == 3 and len(set(data)) == 3, broken("python-can", "modifier_callback before every frame")
        thread = getattr(task, "thread", None)
        assert isinstance(thread, threading.Thread) and thread.is_alive(), broken(
            "python-can", "ThreadBasedCyclicSendTask.thread is its sending thread"
        )
        task.stop()
        thread.join(2.0)
        assert not thread.is_alive() and task.stopped, broken("python-can", "stop() ends the thread; .stopped")
        while rx.recv(0.05) is not None:
            pass
        task.start()
        assert not task.stopped
        tx.shutdown()  # the next send fails: the task ends itself
        logging.getLogger("can.broadcastmanager").disabled = True  # it logs the send error's traceback
        try:
            deadline = time.monotonic() + 5
            while not task.stopped and time.monotonic() < deadline:
                time.sleep(0.01)
        finally:
            logging.getLogger("can.broadcastmanager").disabled = False
        assert task.stopped, broken("python-can", "a cyclic task that failed to send has .stopped set")
        if task.thread is not None:
            task.thread.join(2.0)  # its exception is raised here, inside this test
    finally:
        task.stop()
        tx.shutdown()
        rx.shutdown()


@contract("python-can")
def test_python_can_virtual_channels_hold_one_queue_per_open_bus() -> None:
    """tests/test_can_bridge.py counts the buses open on the node's virtual channel (a vanished
    client's bus must be shut down): ``can.interfaces.virtual.channels[channel]`` holds one
    queue per open bus, and ``shutdown()`` takes it out."""
    import can.interfaces.virtual

    channel = f"contracts-count-{time.monotonic_ns()}"
    a = can.Bus(interface="virtual", channel=channel)
    b = can.Bus(interface="virtual", channel=channel)
    try:
        queues = can.interfaces.virtual.channels[channel]
        assert len(queues) == 2, broken("python-can", "virtual.channels[channel] has a queue per open bus")
        b.shutdown()
        assert len(queues) == 1, broken("python-can", "a shut-down virtual bus leaves virtual.channels[channel]")
    finally:
        a.shutdown()
        b.shutdown()


@contract("python-can-remote")
def test_python_can_remote_server_is_a_socketserver_and_its_bus_a_remotebus() -> None:
    """sim/can_bridge.py relies on ``can_remote.RemoteServer`` being a socketserver (its
    ``get_request`` / ``finish_request`` / ``handle_error`` hooks, ``clients``) whose sessions
    read and write the socket ``get_request`` returned; drivers/can.py tells a bridge bus by
    ``isinstance(bus, can_remote.RemoteBus)``."""
    from can_remote import RemoteBus, RemoteServer

    assert issubclass(RemoteServer, socketserver.ThreadingMixIn) and issubclass(RemoteServer, socketserver.TCPServer), (
        broken("python-can-remote", "RemoteServer is a threading socketserver.TCPServer")
    )
    channel = f"contracts-bridge-{time.monotonic_ns()}"
    server = BridgeServer("127.0.0.1", 0, interface="virtual", channel=channel)
    sockets: list[ClientSocket] = []
    get_request: Callable[[], tuple[Any, Any]] = server.get_request

    def recording_get_request() -> tuple[Any, Any]:
        request, address = get_request()
        sockets.append(request)
        return request, address

    server.get_request = recording_get_request  # type: ignore[method-assign]
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    local = can.Bus(interface="virtual", channel=channel)
    try:
        bus = can.Bus(interface="remote", channel=f"ws://127.0.0.1:{server.server_port}/")
        try:
            assert isinstance(bus, RemoteBus), broken("python-can-remote", "the 'remote' interface is RemoteBus")
            deadline = time.monotonic() + 5
            while not server.clients and time.monotonic() < deadline:
                time.sleep(0.01)
            assert len(server.clients) == 1, broken("python-can-remote", "RemoteServer.clients holds the sessions")
            local.send(can.Message(arbitration_id=0x42, data=[1, 2], is_extended_id=False))
            got = bus.recv(5.0)
            assert got is not None and got.arbitration_id == 0x42, broken("python-can-remote", "frames over the bridge")
            assert sockets and isinstance(sockets[0], ClientSocket), broken(
                "python-can-remote", "each session reads and writes the socket get_request returned"
            )
        finally:
            bus.shutdown()
        deadline = time.monotonic() + 10
        while server.clients and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not server.clients, broken("python-can-remote", "a session is dropped when its client closes")
    finally:
        local.shutdown()
        server.shutdown()
        server.server_close()
        thread.join(5)
