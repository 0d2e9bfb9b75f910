"""The simulated plant served over OPC UA (asyncua server), for HIL runs and CI.

The plant is ``sim.plant_host.PlantHost`` (the one every plant server and the simulator
driver share). Address space, in the namespace ``NAMESPACE_URI`` (fixed, so clients
address nodes by URI whatever index the server gives it):

* ``Objects/WoodBerry`` (an object) with AnalogItemType variables ``Y1``, ``Y2``, ``D``,
  ``R1``, ``R2``, ``R1Next``, ``R2Next`` (read-only) and ``U1``, ``U2`` (writable), each
  Double with the standard ``EURange`` and ``EngineeringUnits`` properties, NodeIds
  ``s=WoodBerry.<name>``; and ``K`` (UInt32, read-only), the sample counter.

The plant advances in scaled real time (one sample every ``period / speed`` wall seconds)
or in **lockstep**: one sample each time every U was written. The advance happens in
asyncua's PostWrite callback, before the Write response is sent, so a client that reads
after its write is answered sees the next sample.

``stop()`` closes the network side only (every connection dropped; the plant and the
address space are kept) and ``start()`` listens again on the same port: a test can take
the server away mid-run and bring it back. ``extra_namespaces`` are registered before the plant's, to give it another
index. ``set_status`` makes one node report a StatusCode (a failed sensor); ``force``
makes one node serve a given value instead of the plant's (a bad value, a frozen or
jumping sensor); ``fail_requests`` makes the next client Read or Write of the plant's
nodes answer a ServiceFault with a given StatusCode (the fault campaign's injections).

What the server accepts (issue 11; each refusal is that node's StatusCode in the Write
response, logged once per session and reason, counted in ``refusals``; nothing of a
refused node is applied, to the node or to the plant):

* one writer: in lockstep only one session may write U: the first that writes; a write
  of U from any other session is ``BadUserAccessDenied``. The claim ends when the
  writer's session closes or no connection carries it any more (a client that lost its
  connection and comes back on a new session is the writer again).
* U finite and within the plant's declared ``input_limits``, else ``BadOutOfRange``;
  a U written with a StatusCode that is not Good (OPC UA allows it; asyncua would store
  a null value) is ``BadWriteNotSupported``.

In lockstep, once the scenario is served (``max_samples``), every node reports
``BadOutOfService``: the plant will never advance again, and a controller that connects
then fails safe at its first sample with that reason rather than control a frozen plant.
Writes are still taken (the safe outputs of the controller that ran the scenario);
``edge sim serve`` exits ``--linger`` seconds after the last sample.

The checks run in asyncua's PreWrite callback, which takes the refused nodes out of the
request before the address space applies it; PostWrite puts their StatusCodes back in
place, so the client gets one result per node as it asked.

Security: a list of ``drivers.opcua_security.Security`` settings; insecure only when
``none`` is in it. The server's certificate is created in its ``pki`` folder on first
use; client certificates are checked against that folder's trust list (a refused one is
copied to ``pki/rejected/certs``). ``users``: user name -> password;
``user_certificates``: X.509 user certificates accepted as identities; when either is
given, anonymous sessions are refused. Binds loopback addresses only.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
import weakref
from collections import Counter, deque
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from asyncua import Node, Server, ua
from asyncua.common.callback import CallbackType
from asyncua.common.instantiate_util import instantiate
from asyncua.crypto.permission_rules import User, UserRole
from asyncua.server.internal_session import InternalSession, SessionState
from asyncua.server.user_managers import UserManager
from cryptography.hazmat.primitives import serialization

from drivers.opcua_security import Pki, Security, TrustListValidator, create_certificate, load_certificate_file
from edge.errors import ConfigError
from sim.modbus_server import check_loopback
from sim.plant_config import PlantOptions
from sim.plant_host import Lockstep, PlantHost
from sim.scenarios import ScenarioSpec

log = logging.getLogger("edge.sim.opcua")

NAMESPACE_URI = "urn:edge-controller:sim:woodberry"
APPLICATION_URI = "urn:edge-controller:sim:server"
OBJECT_NAME = "WoodBerry"
ENDPOINT_PATH = "/edge/woodberry"
UNECE_URI = "http://www.opcfoundation.org/UA/units/un/cefact"

# signal kind -> (engineering unit display name, UNECE code or None, EURange)
_WOOD_BERRY_UNITS = {
    "output": ("mol%", "P1", (-20.0, 20.0)),  # P1: percent
    "setpoint": ("mol%", "P1", (-20.0, 20.0)),
    "manipulated": ("lb/min", None, (-5.0, 5.0)),
    "disturbance": ("lb/min", None, (-5.0, 5.0)),
}


def node_id(identifier: str | int, namespace: int = 0) -> ua.NodeId:
    """A NodeId from plain values (asyncua types its fields as NewType aliases)."""
    return ua.NodeId(identifier, namespace)  # type: ignore[arg-type]


def node_name(signal: str) -> str:
    """Plant signal name -> browse name: ``y1`` -> ``Y1``, ``r1.next`` -> ``R1Next``."""
    if signal.endswith(".next"):
        return signal[:-5].upper() + "Next"
    return signal.upper()


def unece_id(code: str) -> int:
    """The UnitId of a UNECE Rec. 20 common code (OPC 10000-8 5.6.3)."""
    n = 0
    for c in code:
        n = (n << 8) | ord(c)
    return n


@contextmanager
def _quiet(logger: str) -> Iterator[None]:
    lg = logging.getLogger(logger)
    level = lg.level
    lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        lg.setLevel(level)


class _Users(UserManager):
    """User name + password (the ``--users`` file) and X.509 user certificates (DER
    bytes; asyncua has checked the token's signature before asking); no anonymous access."""

    def __init__(self, users: Mapping[str, str], certificates: Sequence[bytes] = ()) -> None:
        self._users = dict(users)
        self._certificates = set(certificates)

    def get_user(
        self, iserver: Any, username: str | None = None, password: str | None = None, certificate: Any = None
    ) -> User | None:
        if username is not None and username in self._users and self._users[username] == password:
            return User(role=UserRole.User, name=username)
        if certificate is not None and bytes(certificate) in self._certificates:
            return User(role=UserRole.User, name="x509")
        return None


def read_users_file(path: Path) -> dict[str, str]:
    """``name:password`` per line ('#' comments); ConfigError naming the line otherwise."""
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise ConfigError(f"cannot read users file {path}: {exc.strerror}") from None
    users: dict[str, str] = {}
    for i, line in enumerate(lines, 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        name, sep, password = line.partition(":")
        if not sep or not name.strip():
            raise ConfigError(f"{path}:{i}: expected name:password")
        users[name.strip()] = password
    if not users:
        raise ConfigError(f"{path}: no users")
    return users


#: every value's status once a lockstep plant has served its scenario (it never advances again)
_OUT_OF_SERVICE = ua.StatusCode(ua.UInt32(ua.StatusCodes.BadOutOfService))


class PlantOpcUaServer:
    """A PlantHost served as OPC UA variables (see the module docstring)."""

    def __init__(
        self,
        plant: PlantOptions,
        scenario: str | ScenarioSpec,
        sample_period: float,
        *,
        setpoints: Sequence[str] | None = None,
        step: float | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        lockstep: bool = False,
        speed: float = 1.0,
        max_samples: int | None = None,
        security: Sequence[Security] = (),
        pki: Path | None = None,
        users: Mapping[str, str] | None = None,
        extra_namespaces: Sequence[str] = (),
        server_clock: bool = True,
        user_certificates: Sequence[Path] = (),
    ) -> None:
        self.host = check_loopback(host)
        if not 0 <= port <= 65535:
            raise ConfigError(f"port {port} is out of range 0..65535")
        if not lockstep and not (math.isfinite(speed) and speed > 0):
            raise ConfigError(f"speed must be a finite number > 0, got {speed!r}")
        if not security:
            raise ConfigError("give at least one security setting (none only if asked for)")
        if any(not s.insecure for s in security) and pki is None:
            raise ConfigError("a secure endpoint needs a pki folder for the server certificate and trust list")
        self.port = port
        self.lockstep = lockstep
        self.speed = speed
        self.security = list(security)
        self.pki = Pki(pki) if pki is not None else None
        self.users = dict(users) if users else None
        self.user_certificates = list(user_certificates)  # X.509 user identities accepted
        self.extra_namespaces = list(extra_namespaces)
        self.server_clock = server_clock  # off in tests: asyncua's clock task makes stop() wait 1 s
        self.plant_host = PlantHost(
            plant, scenario, sample_period, setpoints=setpoints, step=step, max_samples=max_samples
        )
        self._lockstep = Lockstep(self.plant_host)
        self.period = self.plant_host.period
        self.writes: deque[tuple[int, str, float]] = deque(maxlen=100_000)
        self.rejected_writes = 0
        self.last_request = time.monotonic()
        self.advanced = asyncio.Event()
        self.statuses: dict[str, ua.StatusCode] = {}  # signal -> forced StatusCode
        self.forced: dict[str, float] = {}  # signal -> value served instead of the plant's
        self.refusals: Counter[str] = Counter()  # refused U writes by StatusCode name
        self.writer: InternalSession | None = None  # the session that holds the right to write U
        self.writer_peer = ""  # its client's address, for the log
        self._refused_seen: weakref.WeakKeyDictionary[Any, set[str]] = weakref.WeakKeyDictionary()  # logged
        self._held: dict[int, tuple[Any, list[Any], list[ua.StatusCode | None]]] = {}
        self._fail: dict[str, list[int]] = {"read": [], "write": []}  # service -> StatusCodes to answer
        self._server: Server | None = None
        self._nodes: dict[str, Node] = {}  # signal -> variable ('k' for the counter)
        self._by_id: dict[ua.NodeId, str] = {}
        self._ticker: asyncio.Task[None] | None = None
        self._listening = False
        self.ns_index: int | None = None

    # ------------------------------------------------------------ plant side

    @property
    def k(self) -> int:
        return self.plant_host.k

    @property
    def time(self) -> float:
        return self.plant_host.time

    @property
    def finished(self) -> bool:
        return self.plant_host.finished

    @property
    def max_samples(self) -> int | None:
        return self.plant_host.max_samples

    @property
    def running(self) -> bool:
        return self._listening

    @property
    def endpoint(self) -> str:
        return f"opc.tcp://{self.host}:{self.port}{ENDPOINT_PATH}"

    def _kind(self, signal: str) -> str:
        h = self.plant_host
        if signal in h.outputs:
            return "output"
        if signal in h.manipulated:
            return "manipulated"
        if signal in h.disturbances:
            return "disturbance"
        return "setpoint"

    async def _publish(self) -> None:
        """Every signal's current value into its node (K last), with one source time."""
        server = self._server
        if server is None:
            return
        now: Any = datetime.now(UTC)  # asyncua's DateTime alias
        values = self.plant_host.values()
        served = self.lockstep and self.finished
        for signal, node in self._nodes.items():
            status = _OUT_OF_SERVICE if served else self.statuses.get(signal)
            if signal == "k":
                variant = ua.Variant(int(self.forced.get("k", values["k"])), ua.VariantType.UInt32)
            else:
                variant = ua.Variant(float(self.forced.get(signal, values[signal])), ua.VariantType.Double)
            dv = ua.DataValue(variant, status or ua.StatusCode(), now, now)
            await server.write_attribute_value(node.nodeid, dv)

    async def advance(self) -> None:
        """One sample (real-time mode, or a test driving the plant by hand)."""
        if self.finished:
            return
        self.plant_host.advance()
        await self._advanced()

    async def _advanced(self) -> None:
        await self._publish()
        self.advanced.set()
        self.advanced = asyncio.Event()

    async def set_status(self, signal: str, status: int | None) -> None:
        """Make ``signal``'s node report ``status`` (a ua.StatusCodes value); None: Good again."""
        if status is None:
            self.statuses.pop(signal, None)
        else:
            self.statuses[signal] = ua.StatusCode(ua.UInt32(status))
        await self._publish()

    async def force(self, signal: str, value: float | None) -> None:
        """Serve ``value`` on ``signal``'s node instead of the plant's (None: the plant's again)."""
        if signal != "k" and signal not in self.plant_host.values():
            raise KeyError(signal)
        if value is None:
            self.forced.pop(signal, None)
        else:
            self.forced[signal] = float(value)
        await self._publish()

    def fail_requests(self, service: str, status: int, count: int = 1) -> None:
        """The next ``count`` client Read requests of a plant node (``service`` "read") or
        Write requests of U ("write") answer a ServiceFault with ``status``."""
        if service not in self._fail:
            raise ValueError(f"service {service!r}: 'read' or 'write'")
        self._fail[service] += [status] * count

    def _maybe_fail(self, service: str, touches_plant: bool) -> None:
        if touches_plant and self._fail[service]:
            status = self._fail[service].pop(0)
            log.info("%s request answered %s (injected)", service, ua.StatusCode(ua.UInt32(status)).name)
            raise ua.UaStatusCodeError(status)  # asyncua answers it as a ServiceFault with that code

    async def _tick(self) -> None:
        loop = asyncio.get_running_loop()
        interval = self.period / self.speed
        t0, k0 = loop.time(), self.k
        while not self.finished:  # bounded by max_samples, or cancelled by close()
            await asyncio.sleep(max(0.0, t0 + (self.k - k0 + 1) * interval - loop.time()))
            await self.advance()

    # ------------------------------------------------------------ OPC UA side

    def _session_of(self, user: Any) -> tuple[InternalSession | None, str]:
        """The session (and its client's address) a request came from: asyncua hands the
        callbacks the session's User: one object per activated session with both user managers
        used here (asyncua's permissive default and ``_Users``), which create one per activation."""
        bserver = self._server.bserver if self._server is not None else None
        for proto in list(bserver.clients) if bserver is not None else []:
            proc = proto.processor
            if proc is not None and proc.session is not None and proc.session.user is user:
                peer = proto.peer_name
                return proc.session, f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)
        return None, "?"

    @property
    def writer_connected(self) -> bool:
        """The writer's session is open and some connection carries it."""
        writer = self.writer
        if writer is None or writer.state == SessionState.Closed or self._server is None:
            return False
        bserver = self._server.bserver
        return bserver is not None and any(
            p.processor is not None and p.processor.session is writer for p in list(bserver.clients)
        )

    def _judge(self, signal: str, wv: Any, session: InternalSession | None, peer: str) -> ua.StatusCode | None:
        """None if this write of U may be applied, else the StatusCode that refuses it."""
        if self.lockstep:
            if self.writer is not None and self.writer is not session and not self.writer_connected:
                log.info("writer %s has gone; the next session to write becomes the writer", self.writer_peer)
                self.writer, self.writer_peer = None, ""
            if self.writer is None and session is not None:
                self.writer, self.writer_peer = session, peer
                log.info("writer of the outputs: %s (first session to write)", peer)
            if session is None or session is not self.writer:
                return self._refuse(
                    ua.StatusCodes.BadUserAccessDenied, session, peer, f"the outputs are written by {self.writer_peer}"
                )
        dv = wv.Value
        if dv is not None and dv.StatusCode is not None and not dv.StatusCode.is_good():
            return self._refuse(
                ua.StatusCodes.BadWriteNotSupported, session, peer, f"{signal} written with status {dv.StatusCode.name}"
            )
        raw = dv.Value.Value if dv is not None and dv.Value is not None else None
        if isinstance(raw, bool) or not isinstance(raw, int | float):
            return None  # not a number: asyncua's own type check answers BadTypeMismatch
        try:
            self.plant_host.check_input(signal, float(raw))
        except ValueError as exc:
            return self._refuse(ua.StatusCodes.BadOutOfRange, session, peer, str(exc))
        return None

    def _refuse(self, code: int, session: InternalSession | None, peer: str, why: str) -> ua.StatusCode:
        """Count a refused write of U; log it at WARNING the first time for this session and
        reason (on change, not every sample), then at DEBUG."""
        status = ua.StatusCode(ua.UInt32(code))
        self.refusals[status.name] += 1
        self.rejected_writes += 1
        seen = self._refused_seen.setdefault(session if session is not None else self, set())
        first = status.name not in seen
        seen.add(status.name)
        log.log(
            logging.WARNING if first else logging.DEBUG, "write from %s refused with %s: %s", peer, status.name, why
        )
        return status

    async def _pre_write(self, event: Any, dispatcher: Any) -> None:
        """asyncua's PreWrite: judge every write of U; take the refused ones out of the request."""
        if not event.is_external:
            return
        params = event.request_params
        self._maybe_fail(
            "write", any(self._by_id.get(wv.NodeId) in self.plant_host.manipulated for wv in params.NodesToWrite)
        )
        session, peer = self._session_of(event.user)
        decisions: list[ua.StatusCode | None] = []
        for wv in params.NodesToWrite:
            signal = self._by_id.get(wv.NodeId)
            if signal is None or signal not in self.plant_host.manipulated or wv.AttributeId != ua.AttributeIds.Value:
                decisions.append(None)
            else:
                decisions.append(self._judge(signal, wv, session, peer))
        if any(d is not None for d in decisions):
            nodes = list(params.NodesToWrite)
            self._held[id(params)] = (params, nodes, decisions)
            params.NodesToWrite = [wv for wv, d in zip(nodes, decisions, strict=True) if d is None]

    def _restore(self, params: Any, results: list[ua.StatusCode]) -> None:
        """PostWrite side of ``_pre_write``: the request whole again, each node's result in place."""
        held = self._held.pop(id(params), None)
        if held is None or held[0] is not params:
            return
        _, nodes, decisions = held
        applied = iter(list(results))
        params.NodesToWrite = nodes
        results[:] = [d if d is not None else next(applied) for d in decisions]

    async def _post_write(self, event: Any, dispatcher: Any) -> None:
        """asyncua's PostWrite: take the client's U writes; in lockstep, advance."""
        if not event.is_external:
            return
        self.last_request = time.monotonic()
        params, results = event.request_params, event.response_params
        if results is not None:
            self._restore(params, results)
        written: list[str] = []
        for wv, status in zip(params.NodesToWrite, results or [], strict=False):
            signal = self._by_id.get(wv.NodeId)
            if signal is None or signal not in self.plant_host.manipulated or not status.is_good():
                continue
            value = wv.Value.Value.Value if wv.Value is not None and wv.Value.Value is not None else None
            try:
                self.plant_host.set_input(signal, float(value))  # type: ignore[arg-type]
            except (TypeError, ValueError) as exc:
                self.rejected_writes += 1
                log.error("refused write %s = %r: %s", signal, value, exc)
                continue
            self.writes.append((self.k, signal, float(value)))  # type: ignore[arg-type]
            written.append(signal)
        if self.lockstep and written and not self.finished and self._lockstep.written(written):
            await self._advanced()

    async def _on_request(self, event: Any, dispatcher: Any) -> None:
        if event.is_external:  # not the server's own reads (its clock task reads every second)
            self.last_request = time.monotonic()
            self._maybe_fail("read", any(rv.NodeId in self._by_id for rv in event.request_params.NodesToRead))

    async def _build(self) -> Server:
        users: _Users | None = None
        if self.users is not None or self.user_certificates:
            ders = [load_certificate_file(p).public_bytes(serialization.Encoding.DER) for p in self.user_certificates]
            users = _Users(self.users or {}, ders)
        server = Server(user_manager=users)
        await server.init()
        server.disable_clock(not self.server_clock)
        server.set_endpoint(f"opc.tcp://{self.host}:{self.port}{ENDPOINT_PATH}")
        server.set_server_name("edge-controller simulated plant")
        await server.set_application_uri(APPLICATION_URI)
        server.set_security_policy([s.server_type() for s in self.security])
        if self.pki is not None:
            self.pki.create()
            cert, key = self.pki.own_pair("server")
            if create_certificate(cert, key, APPLICATION_URI, common_name="edge-sim-server", server=True):
                log.info("created server certificate %s", cert)
            await server.load_certificate(str(cert))
            await server.load_private_key(str(key))
            validator = TrustListValidator(self.pki, peer="client")
            await validator.load()
            server.set_certificate_validator(validator)
        if users is not None:
            tokens: list[type] = [ua.UserNameIdentityToken] if self.users is not None else []
            server.set_identity_tokens([*tokens, *([ua.X509IdentityToken] if self.user_certificates else [])])
        for uri in self.extra_namespaces:
            await server.register_namespace(uri)
        idx = await server.register_namespace(NAMESPACE_URI)
        self.ns_index = idx
        obj = await server.nodes.objects.add_object(node_id(OBJECT_NAME, idx), ua.QualifiedName(OBJECT_NAME, idx))
        analog_type = server.get_node(node_id(ua.ObjectIds.AnalogItemType))
        self._nodes, self._by_id = {}, {}
        values = self.plant_host.values()
        h = self.plant_host
        signals = [*h.outputs, *h.disturbances, *h.setpoints, *(f"{s}.next" for s in h.setpoints), *h.manipulated]
        for signal in signals:
            name = node_name(signal)
            # asyncua logs a warning per attribute a variable type lacks (AccessLevel...): noise here
            with _quiet("asyncua.common.copy_node_util"):
                created = await instantiate(
                    obj,
                    analog_type,
                    nodeid=node_id(f"{OBJECT_NAME}.{name}", idx),
                    bname=ua.QualifiedName(name, idx),
                    idx=idx,
                    instantiate_optional=False,  # EURange only; EngineeringUnits is added below
                )
            var = created[0]
            await var.write_attribute(
                ua.AttributeIds.DataType,
                ua.DataValue(ua.Variant(node_id(ua.ObjectIds.Double), ua.VariantType.NodeId)),
            )
            await var.write_value(ua.Variant(float(values[signal]), ua.VariantType.Double))
            unit, code, (lo, hi) = _WOOD_BERRY_UNITS[self._kind(signal)]
            eu_range = await var.get_child(ua.QualifiedName("EURange", 0))
            await eu_range.write_value(ua.Variant(ua.Range(Low=lo, High=hi), ua.VariantType.ExtensionObject))
            eu = ua.EUInformation(
                NamespaceUri=UNECE_URI,
                UnitId=unece_id(code) if code else -1,
                DisplayName=ua.LocalizedText(unit),
                Description=ua.LocalizedText(unit),
            )
            try:
                units = await var.get_child(ua.QualifiedName("EngineeringUnits", 0))
            except ua.UaStatusCodeError:
                units = await var.add_property(
                    node_id(f"{OBJECT_NAME}.{name}.EngineeringUnits", idx),
                    ua.QualifiedName("EngineeringUnits", 0),
                    eu,
                    datatype=node_id(ua.ObjectIds.EUInformation),
                )
            else:
                await units.write_value(ua.Variant(eu, ua.VariantType.ExtensionObject))
            if signal in h.manipulated:
                await var.set_writable(True)
            self._nodes[signal] = var
            self._by_id[var.nodeid] = signal
        counter = await obj.add_variable(
            node_id(f"{OBJECT_NAME}.K", idx),
            ua.QualifiedName("K", idx),
            ua.Variant(int(values["k"]), ua.VariantType.UInt32),
        )
        self._nodes["k"] = counter
        server.subscribe_server_callback(CallbackType.PreWrite, self._pre_write)
        server.subscribe_server_callback(CallbackType.PostWrite, self._post_write)
        server.subscribe_server_callback(CallbackType.PreRead, self._on_request)
        return server

    async def start(self) -> int:
        """Listen (port 0: an ephemeral port, reused by later restarts). Returns the port.
        After ``stop()`` only the network side is rebuilt: the address space is kept."""
        if self._listening:
            return self.port
        if self._server is None:
            server = await self._build()
            try:
                await server.start()
            except OSError as exc:
                raise ConfigError(f"cannot listen on {self.host}:{self.port}: {exc.strerror or exc}") from None
            self._server = server
        else:
            bserver = self._server.bserver
            assert bserver is not None
            bserver.port = self.port
            try:
                await bserver.start()
            except OSError as exc:
                raise ConfigError(f"cannot listen on {self.host}:{self.port}: {exc.strerror or exc}") from None
        self.port = self._server.bserver.port  # type: ignore[union-attr]
        self._listening = True
        await self._publish()
        if not self.lockstep and self._ticker is None:
            self._ticker = asyncio.create_task(self._tick(), name="plant-opcua-ticker")
        return self.port

    async def stop(self) -> None:
        """Stop listening and drop every connection (the plant and address space are kept)."""
        if self._server is not None and self._listening:
            self._listening = False
            await self._server.bserver.stop()  # type: ignore[union-attr]

    async def close(self) -> None:
        """Stop the ticker and the whole server."""
        if self._ticker is not None:
            self._ticker.cancel()
            try:
                await self._ticker
            except asyncio.CancelledError:
                pass
            self._ticker = None
        server, self._server = self._server, None
        self._listening = False
        if server is not None:
            await server.stop()

    def describe(self) -> str:
        """The served nodes, for the console and the docs."""
        lines = [f"namespace {NAMESPACE_URI} (index {self.ns_index})", "node                      access  signal"]
        for signal in self._nodes:
            access = "rw" if signal in self.plant_host.manipulated else "r"
            name = "K" if signal == "k" else node_name(signal)
            lines.append(f"s={OBJECT_NAME}.{name:<16} {access:<7} {signal}")
        return "\n".join(lines)
