"""OPC UA client driver on asyncua 2.x (``type: opcua``; docs/OPCUA.md).

What the control loop can rely on:

* Addresses are NodeIds with the namespace given by URI (``nsu=urn:...;s=WoodBerry.Y1``;
  the index form ``ns=2;s=...`` is accepted) or browse paths from Objects
  (``{path: WoodBerry/Y1, namespace: urn:...}``). They are resolved against the
  server's NamespaceArray at every (re)connect, so a server that registers its
  namespaces in another order after a restart is still read right. At connect the
  DataType and UserAccessLevel of every node are read in one request; a node that does
  not exist, is not readable, is not writable (for an output) or has a DataType without
  a numeric encoding is one error naming the tag and the node.
* Input by subscription (default): one subscription, monitored items with queue size 1,
  an optional absolute deadband and a sampling interval derived from the sample period;
  values go into the PushedDriver cache with the runtime-clock time of receipt. A
  keep-alive of a live subscription says "nothing changed", so it refreshes the receipt
  time of the cached values; a dead subscription sends nothing, so its values turn
  STALE by ``max_age``, never stay GOOD. ``input: read``: one batched Read per sample.
* Output: one batched Write per sample, each value encoded in the node's own DataType
  (Double, Float, SByte..UInt64, Boolean); each node's StatusCode is one WriteResult.
* Quality from StatusCode: Good -> GOOD, Uncertain* -> UNCERTAIN, Bad* -> BAD, with the
  status name as the detail; the SourceTimestamp travels as ``source_time``.
* Connection: asyncua's connection supervisor (keep-alive probe every ``keepalive``,
  transport-loss detection) and its stale-subscription watchdog report a loss; then
  every tag is BAD at once and this driver reconnects with exponential backoff and
  jitter (``reconnect_min`` doubling to ``reconnect_max``, each delay cut by a random
  fraction up to ``reconnect_jitter``), re-resolves the namespaces and nodes and creates
  the subscription afresh: values are GOOD again only after fresh data. asyncua's own
  ``auto_reconnect`` is off because it does not cover the first connect (a server that
  is not up yet when the controller starts), has no jitter, and holds requests while it
  reconnects; here no read or write waits longer than ``timeout``.
* Security by default: Basic256Sha256 + SignAndEncrypt; ``security: none`` must be
  written out and logs a warning. The server certificate is checked against the trust
  list (``drivers.opcua_security``); an untrusted one is refused, copied to
  ``pki/rejected/certs`` and the error names the file to move.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import random
import socket
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

from asyncua import Client, Node, ua
from pydantic import Field, field_validator, model_validator

from drivers.base import (
    ACCEPTED,
    Capabilities,
    PushedDriver,
    Quality,
    Reading,
    StrictModel,
    TagBinding,
    WriteResult,
    bad,
    refused,
)
from drivers.opcua_security import (
    DEFAULT_SECURITY,
    Pki,
    Security,
    TrustListValidator,
    certificate_uris,
    create_certificate,
    load_certificate_file,
    parse_security,
)
from edge.clock import Clock
from edge.errors import DriverError
from edge.units import Duration

log = logging.getLogger("edge.drivers.opcua")

MAX_TIMEOUTS = 3  # consecutive request timeouts before the session is dropped and rebuilt
CLIENT_NAME = "edge-controller"

# DataType NodeId (ns=0) -> (VariantType, integer range or None)
_INT_RANGES: dict[ua.VariantType, tuple[int, int]] = {
    ua.VariantType.SByte: (-(2**7), 2**7 - 1),
    ua.VariantType.Byte: (0, 2**8 - 1),
    ua.VariantType.Int16: (-(2**15), 2**15 - 1),
    ua.VariantType.UInt16: (0, 2**16 - 1),
    ua.VariantType.Int32: (-(2**31), 2**31 - 1),
    ua.VariantType.UInt32: (0, 2**32 - 1),
    ua.VariantType.Int64: (-(2**63), 2**63 - 1),
    ua.VariantType.UInt64: (0, 2**64 - 1),
}
_DATA_TYPES: dict[int, ua.VariantType] = {
    ua.ObjectIds.Boolean: ua.VariantType.Boolean,
    ua.ObjectIds.SByte: ua.VariantType.SByte,
    ua.ObjectIds.Byte: ua.VariantType.Byte,
    ua.ObjectIds.Int16: ua.VariantType.Int16,
    ua.ObjectIds.UInt16: ua.VariantType.UInt16,
    ua.ObjectIds.Int32: ua.VariantType.Int32,
    ua.ObjectIds.UInt32: ua.VariantType.UInt32,
    ua.ObjectIds.Int64: ua.VariantType.Int64,
    ua.ObjectIds.UInt64: ua.VariantType.UInt64,
    ua.ObjectIds.Float: ua.VariantType.Float,
    ua.ObjectIds.Double: ua.VariantType.Double,
    ua.ObjectIds.Duration: ua.VariantType.Double,  # a subtype of Double
}

# status codes that mean "this can never work as configured": raised from activate()
_CREDENTIALS = {
    ua.StatusCodes.BadUserAccessDenied,
    ua.StatusCodes.BadIdentityTokenRejected,
    ua.StatusCodes.BadIdentityTokenInvalid,
}
# ... of which these, from the server, mean "I do not trust your certificate": the server's
# operator can fix that while the controller runs, so the driver retries (with its backoff)
_CLIENT_CERTIFICATE_REFUSED = {
    ua.StatusCodes.BadCertificateUntrusted,
    ua.StatusCodes.BadSecurityChecksFailed,  # what node-opcua, open62541 and UA-.NET answer
}
_SECURITY = {
    ua.StatusCodes.BadCertificateUntrusted,
    ua.StatusCodes.BadCertificateInvalid,
    ua.StatusCodes.BadCertificateUriInvalid,
    ua.StatusCodes.BadCertificateTimeInvalid,
    ua.StatusCodes.BadCertificateUseNotAllowed,
    ua.StatusCodes.BadCertificateRevoked,
    ua.StatusCodes.BadSecurityChecksFailed,
    ua.StatusCodes.BadSecurityPolicyRejected,
    ua.StatusCodes.BadSecurityModeRejected,
}


# ---------------------------------------------------------------- configuration


class OpcUaAddress(StrictModel):
    """A tag's node: a NodeId string, or a browse path from Objects in one namespace."""

    node: str | None = Field(default=None, description="NodeId, e.g. nsu=urn:plant;s=WoodBerry.Y1 or ns=2;i=7")
    path: str | None = Field(default=None, description="browse path from Objects, e.g. WoodBerry/Y1")
    namespace: str | None = Field(default=None, description="namespace URI of every path element")

    @model_validator(mode="after")
    def _one_form(self) -> OpcUaAddress:
        if (self.node is None) == (self.path is None):
            raise ValueError("give either `node` (a NodeId) or `path` (a browse path from Objects)")
        if self.node is not None:
            try:
                ua.NodeId.from_string(self.node)
            except (ua.UaStringParsingError, ValueError):
                raise ValueError(
                    f"cannot read NodeId {self.node!r}; write e.g. 'nsu=urn:plant;s=WoodBerry.Y1' or 'ns=2;i=7'"
                ) from None
            if self.namespace is not None:
                raise ValueError("`namespace` goes with `path`; a NodeId carries its own (nsu=...)")
        else:
            assert self.path is not None
            if not self.namespace:
                raise ValueError("a browse path needs `namespace` (the namespace URI of its elements)")
            if not all(p.strip() for p in self.path.strip("/").split("/")):
                raise ValueError(f"browse path {self.path!r} has an empty element")
        return self

    def __str__(self) -> str:
        return self.node if self.node is not None else f"{self.namespace}:/Objects/{self.path}"


class UserIdentity(StrictModel):
    """Anonymous (empty), user name + password (from the environment or a file, never in
    the YAML), or an X.509 user certificate with its key."""

    username: str | None = None
    password_env: str | None = Field(default=None, description="environment variable holding the password")
    password_file: Path | None = Field(default=None, description="file whose first line is the password")
    certificate: Path | None = Field(default=None, description="X.509 user certificate (PEM or DER)")
    private_key: Path | None = None

    @model_validator(mode="after")
    def _kind(self) -> UserIdentity:
        if self.username is not None:
            if (self.password_env is None) == (self.password_file is None):
                raise ValueError("a username needs exactly one of password_env or password_file")
            if self.certificate is not None:
                raise ValueError("give a username or a user certificate, not both")
        elif self.password_env is not None or self.password_file is not None:
            raise ValueError("a password needs a username")
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("a user certificate needs its private_key (and the key its certificate)")
        return self

    @property
    def kind(self) -> str:
        if self.username is not None:
            return "username"
        return "certificate" if self.certificate is not None else "anonymous"

    def password(self) -> str:
        if self.password_env is not None:
            value = os.environ.get(self.password_env)
            if value is None:
                raise DriverError(f"the password variable {self.password_env} is not set")
            return value
        assert self.password_file is not None
        try:
            return self.password_file.read_text().splitlines()[0] if self.password_file.stat().st_size else ""
        except OSError as exc:
            raise DriverError(f"cannot read password file {self.password_file}: {exc.strerror}") from None


class OpcUaOptions(StrictModel):
    """The ``options`` of a ``type: opcua`` driver block."""

    endpoint: str = Field(description="opc.tcp://host:port/path")
    security: str = Field(default=DEFAULT_SECURITY, description="POLICY,MODE or none")
    pki: Path = Field(default=Path("pki"), description="trust list folder (own, trusted, issuers, rejected)")
    certificate: Path | None = Field(default=None, description="client certificate; default pki/own/certs/")
    private_key: Path | None = None
    create_certificate: bool = Field(default=True, description="create the client certificate on first use")
    server_certificate: Path | None = Field(
        default=None, description="the server's certificate, for servers that refuse GetEndpoints without security"
    )
    application_uri: str | None = Field(default=None, description="default: the certificate's, else urn:HOST:edge")
    user: UserIdentity = Field(default_factory=UserIdentity)
    input: Literal["subscription", "read"] = "subscription"
    sampling_interval: Duration | None = Field(default=None, description="default: sample period / 4, <= 10 s")
    deadband: float = Field(default=0.0, ge=0.0, description="absolute deadband of the monitored items")
    timeout: Duration = Field(default=1.0, description="budget of one read or write request")
    keepalive: Duration = Field(default=2.0, description="keep-alive probe and subscription keep-alive interval")
    reconnect_min: Duration = 0.5
    reconnect_max: Duration = 30.0
    reconnect_jitter: float = Field(default=0.5, ge=0.0, le=1.0, description="each delay is cut by up to this")
    seed: int | None = Field(default=None, description="seed of the jitter (tests)")

    @field_validator("endpoint")
    @classmethod
    def _endpoint(cls, v: str) -> str:
        if not v.startswith("opc.tcp://") or len(v) <= len("opc.tcp://"):
            raise ValueError(f"endpoint {v!r} must look like opc.tcp://host:port/path")
        return v

    @field_validator("security")
    @classmethod
    def _security(cls, v: str) -> str:
        return str(parse_security(v))

    @model_validator(mode="after")
    def _times(self) -> OpcUaOptions:
        if not self.timeout > 0:
            raise ValueError("timeout must be > 0")
        if not self.keepalive > 0:
            raise ValueError("keepalive must be > 0")
        if not 0 < self.reconnect_min <= self.reconnect_max:
            raise ValueError("need 0 < reconnect_min <= reconnect_max")
        if self.sampling_interval is not None and not self.sampling_interval > 0:
            raise ValueError("sampling_interval must be > 0")
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("give both certificate and private_key, or neither (then pki/own is used)")
        return self

    @property
    def parsed_security(self) -> Security:
        return parse_security(self.security)


# ---------------------------------------------------------------- values


@dataclass(frozen=True)
class NodeInfo:
    """A resolved node: its id on this connection and its value encoding."""

    node: Node
    vtype: ua.VariantType


class EncodeError(ValueError):
    """A value cannot be written in the node's DataType."""


def encode(value: float, vtype: ua.VariantType) -> ua.Variant:
    """The value as a Variant of the node's own type: integers rounded to nearest and
    range-checked, Boolean only from 0 or 1."""
    if not math.isfinite(value):
        raise EncodeError(f"non-finite value {value!r}")
    if vtype is ua.VariantType.Boolean:
        if value not in (0.0, 1.0):
            raise EncodeError(f"{value!r} is not a Boolean (0 or 1)")
        return ua.Variant(bool(value), vtype)
    if vtype in _INT_RANGES:
        lo, hi = _INT_RANGES[vtype]
        n = int(round(value))
        if not lo <= n <= hi:
            raise EncodeError(f"{value!r} is out of the {vtype.name} range {lo}..{hi}")
        return ua.Variant(n, vtype)
    if vtype is ua.VariantType.Float and abs(value) > 3.4028234663852886e38:
        raise EncodeError(f"{value!r} is out of the Float range")
    return ua.Variant(float(value), vtype)


def quality_of(status: ua.StatusCode | None) -> Quality:
    if status is None or status.is_good():
        return Quality.GOOD
    return Quality.UNCERTAIN if status.is_uncertain() else Quality.BAD


def _epoch(ts: Any) -> float | None:
    return None if ts is None else float(ts.timestamp())


def to_reading(dv: ua.DataValue, now: float) -> Reading:
    """One DataValue as a Reading: quality from its StatusCode, the status name as detail."""
    status = dv.StatusCode
    quality = quality_of(status)
    detail = "" if status is None or status.is_good() else status.name
    raw = dv.Value.Value if dv.Value is not None else None
    if isinstance(raw, bool | int | float):
        value = float(raw)
    else:
        value = math.nan
        if quality is not Quality.BAD:
            quality, detail = Quality.BAD, f"not a number ({type(raw).__name__})"
    return Reading(value, quality, now, detail, _epoch(dv.SourceTimestamp))


def _status_name(exc: BaseException) -> str:
    if isinstance(exc, ua.UaStatusCodeError):
        return ua.StatusCode(exc.code).name
    if isinstance(exc, TimeoutError):
        return "timeout"
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


class _OneLine(logging.Filter):
    """asyncua's client logs some errors with a traceback (a Publish that fails when the
    server goes away, a late answer to a request that already timed out, a close that
    fails on a dead connection). The driver reports the loss itself, in one line; in the
    controller's log these become one line too: the message, the exception's type and text."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info:
            exc = record.exc_info[1]
            text = record.getMessage()
            if exc is not None:
                detail = " ".join(str(exc).split())[:200]
                text = f"{text}: {type(exc).__name__}{': ' + detail if detail else ''}"
            record.msg, record.args = text, None
            record.exc_info, record.exc_text = None, None
        return True


_ONE_LINE = _OneLine()
_ASYNCUA_CLIENT_LOGGERS = (  # a logger filter is not inherited: every logger asyncua's client logs on
    "asyncua.client.client",
    "asyncua.client.ua_client",
    "asyncua.client.ua_client.UaClient",
    "asyncua.client.ua_client.UASocketProtocol",
    "asyncua.client.ua_session",
    "asyncua.client.ua_session.UaSession",
)


def _one_line_asyncua_logs() -> None:
    for name in _ASYNCUA_CLIENT_LOGGERS:
        logger = logging.getLogger(name)
        if _ONE_LINE not in logger.filters:
            logger.addFilter(_ONE_LINE)


class _Fatal(Exception):
    """Internal: a connect failure that retrying cannot fix (message for DriverError)."""


class _Refused(Exception):
    """Internal: the server refused this client's certificate; retried with the backoff,
    since trusting it on the server needs nothing from this side (message for the log)."""


# ---------------------------------------------------------------- the driver


class OpcUaDriver(PushedDriver):
    """Reads by subscription (or batched Read) and writes by batched Write."""

    options_model = OpcUaOptions
    options: OpcUaOptions
    capabilities: ClassVar[Capabilities] = Capabilities(pushes=True)

    # ------------------------------------------------------------ config time

    @classmethod
    def validate_address(cls, raw: Any) -> OpcUaAddress:
        if isinstance(raw, str):
            if not raw.strip():
                raise ValueError("address must be a NodeId such as 'nsu=urn:plant;s=WoodBerry.Y1'")
            return OpcUaAddress(node=raw.strip())
        return OpcUaAddress.model_validate(raw)

    @classmethod
    def cycle_budget(cls, options: Any) -> float | None:
        assert isinstance(options, OpcUaOptions)
        return options.timeout * (1 if options.input == "subscription" else 2)

    def __init__(
        self, name: str, options: OpcUaOptions, tags: Sequence[TagBinding], clock: Clock, sample_period: float
    ) -> None:
        super().__init__(name, options, tags, clock, sample_period)
        self.security = options.parsed_security
        self.pki = Pki(options.pki)
        self._addresses: dict[str, OpcUaAddress] = {}
        self._rng = random.Random(options.seed)
        self._client: Client | None = None
        self._nodes: dict[str, NodeInfo] = {}  # tag -> node on the current connection
        self._by_node: dict[ua.NodeId, list[str]] = {}  # node -> tags (subscription dispatch)
        self._subscription: Any = None
        self._generation = 0  # of the live subscription; older handlers' late callbacks are ignored
        self._seen_publish: float | None = None
        self._seen_subscription: int | None = None  # the subscription id ``_seen_publish`` belongs to
        self._awaited: set[ua.NodeId] = set()  # monitored nodes whose first value has not come yet
        self._all_seen = asyncio.Event()
        self._connected = False
        self._lost_connecting: str | None = None  # a loss during a connection attempt: the attempt failed
        self._session_open = False  # client.connect() succeeded and its transport has not been lost since
        self._closed = False
        self._lost = asyncio.Event()
        self._reconnector: asyncio.Task[None] | None = None
        self._timeouts = 0
        self._validator: TrustListValidator | None = None
        self._application_uri = options.application_uri
        counters = ("connects", "failed_connects", "lost", "reads", "failed_reads", "timeouts", "notifications")
        self._health.counters = {k: 0 for k in (*counters, "writes", "refused_writes")}

    def configure(self) -> None:
        for tag in self.tags.values():
            addr = tag.address
            self._addresses[tag.name] = addr if isinstance(addr, OpcUaAddress) else self.validate_address(addr)

    @property
    def _subscribing(self) -> bool:
        return self.options.input == "subscription"

    @property
    def sampling_interval(self) -> float:
        """Wall seconds between samples of a monitored item (and between publishes): a
        quarter of the sample period as it passes in wall time (on a simulated clock with
        a ``speed``, the period divided by the speed), 10 ms to 10 s."""
        if self.options.sampling_interval is not None:
            return self.options.sampling_interval
        speed = getattr(self.clock, "speed", None) or 1.0
        return min(max(self.sample_period / speed / 4, 0.01), 10.0)

    # ------------------------------------------------------------ connecting

    async def _make_client(self) -> Client:
        opts = self.options
        client = Client(opts.endpoint, timeout=opts.timeout, watchdog_intervall=opts.keepalive)
        client.name = client.description = CLIENT_NAME
        client.product_uri = "urn:edge-controller"
        client.session_timeout = max(30_000, int(opts.keepalive * 4_000))
        if not self.security.insecure:
            cert, key = self._own_pair()
            client.application_uri = self._application_uri or client.application_uri
            self._validator = self._validator or TrustListValidator(self.pki, peer="server")
            await self._validator.load()
            self._validator.last_rejected = None  # only this attempt's refusal names a file
            client.certificate_validator = self._validator
            server_cert = str(opts.server_certificate) if opts.server_certificate is not None else None
            if server_cert is not None and not Path(server_cert).is_file():
                raise _Fatal(f"server_certificate {server_cert} does not exist")
            # without server_certificate, asyncua asks GetEndpoints over an unsecured channel for it
            await asyncio.wait_for(
                client.set_security(
                    self.security.policy_class(),
                    str(cert),
                    str(key),
                    server_certificate=server_cert,
                    mode=self.security.message_mode(),
                ),
                timeout=max(opts.timeout, 1.0) * 4,
            )
        elif self._application_uri:
            client.application_uri = self._application_uri
        user = opts.user
        if user.kind == "username":
            assert user.username is not None
            client.set_user(user.username)
            client.set_password(user.password())
        elif user.kind == "certificate":
            assert user.certificate is not None and user.private_key is not None
            for path in (user.certificate, user.private_key):
                if not path.is_file():
                    raise _Fatal(f"user identity file {path} does not exist")
            await client.load_client_certificate(str(user.certificate))
            await client.load_private_key(user.private_key)
        return client

    def _own_pair(self) -> tuple[Path, Path]:
        """The client certificate and key, created on first use (asyncua's cert_gen)."""
        opts = self.options
        if opts.certificate is not None and opts.private_key is not None:
            cert, key = opts.certificate, opts.private_key
        else:
            cert, key = self.pki.own_pair(CLIENT_NAME)
        if not (cert.exists() and key.exists()):
            if not opts.create_certificate or opts.certificate is not None:
                raise _Fatal(f"client certificate {cert} or key {key} is missing (create them: edge certs create)")
            uri = self._application_uri or f"urn:{socket.gethostname()}:{CLIENT_NAME}"
            self.pki.create()
            create_certificate(cert, key, uri, common_name=CLIENT_NAME)
            log.warning(
                "%s: created client certificate %s (application URI %s); trust it on the server "
                "(copy it to the server's trusted certificates folder)",
                self.name,
                cert,
                uri,
            )
        if self._application_uri is None:
            try:
                uris = certificate_uris(load_certificate_file(cert))
            except (OSError, ValueError) as exc:
                raise _Fatal(f"cannot read client certificate: {exc}") from None
            if not uris:
                raise _Fatal(f"client certificate {cert} has no application URI in its subjectAltName")
            self._application_uri = uris[0]
        return cert, key

    async def _connect(self) -> None:
        """One connection attempt: session, nodes, subscription. Raises _Fatal for what
        retrying cannot fix, anything else for a transient failure."""
        self._lost_connecting = None
        try:
            client = await self._make_client()
        except ua.UaStatusCodeError as exc:
            raise self._classify(exc, discovery=True) from None
        try:
            try:
                await asyncio.wait_for(client.connect(), timeout=max(self.options.timeout, 1.0) * 4)
            except ua.UaStatusCodeError as exc:
                raise self._classify(exc) from None
            except ua.UaError as exc:
                if "endpoint" in str(exc).lower():
                    raise _Fatal(
                        f"{self.options.endpoint} offers no endpoint with security {self.security} ({exc})"
                    ) from None
                raise
            except (OSError, TimeoutError):
                raise
            except Exception as exc:
                # not a status, not the network: asyncua could not read the server's answer. Seen with
                # node-opcua, which refuses an untrusted client certificate by answering OpenSecureChannel
                # with a ServiceFault (BadSecurityChecksFailed); asyncua 2.1 then fails an assert.
                raise self._unreadable_refusal(exc) from None
            self._session_open = True
            client.connection_lost_callback = self._on_connection_lost
            await self._resolve(client)
            self._client = client
            if self._subscribing:
                await self._subscribe(client)
            if self._lost_connecting is not None:  # lost while waiting for the first publish
                raise ConnectionError(self._lost_connecting)
        except BaseException:
            self._client = None
            await self._dispose(client)
            raise
        self._connected = True
        self._timeouts = 0
        self._lost.clear()
        self._health.state = "connected"
        self._health.counters["connects"] += 1

    def _client_certificate(self) -> Path | None:
        return None if self.security.insecure else self._own_pair()[0]

    def _refused_certificate(self, reason: str) -> _Refused:
        """One line: the server refused this client's certificate, and the file to trust there."""
        return _Refused(
            f"{self.options.endpoint} refused this client's certificate ({reason}): trust "
            f"{self._client_certificate()} on the server (copy it to its trusted certificates); retrying"
        )

    def _unreadable_refusal(self, exc: BaseException) -> Exception:
        name = type(exc).__name__
        if self.security.insecure:
            return ConnectionError(f"the connection failed inside asyncua ({name})")
        return self._refused_certificate(f"the secure channel was refused; asyncua could not read why: {name}")

    def _classify(self, exc: ua.UaStatusCodeError, discovery: bool = False) -> Exception:
        code, name = exc.code, ua.StatusCode(exc.code).name
        if code in _CREDENTIALS:
            return _Fatal(f"{self.options.endpoint} refused the user identity ({self.options.user.kind}): {name}")
        if code == ua.StatusCodes.BadCertificateUntrusted and self._validator and self._validator.last_rejected:
            rejected = self._validator.last_rejected.path
            return _Fatal(
                f"the server certificate of {self.options.endpoint} is not trusted ({name}); it was copied to "
                f"{rejected}: to trust it, move that file to {self.pki.trusted}/"
            )
        if code in _CLIENT_CERTIFICATE_REFUSED and not discovery and not self.security.insecure:
            return self._refused_certificate(name)
        if code in _SECURITY:
            cert = self._client_certificate()
            hint = f"; trust the client certificate {cert} on the server" if cert else ""
            if discovery:
                hint = (
                    " while asking for its endpoints without security; if it allows no unsecured discovery, "
                    "give its certificate as `server_certificate`"
                )
            return _Fatal(f"{self.options.endpoint} refused the secure connection ({self.security}): {name}{hint}")
        return exc

    async def _resolve(self, client: Client) -> None:
        """Namespace URIs to indexes, browse paths to nodes; DataType and access level checked."""
        ns_array: list[str] = await asyncio.wait_for(client.get_namespace_array(), self.options.timeout)
        problems: list[str] = []
        nodes: dict[str, Node] = {}
        for name, addr in self._addresses.items():
            try:
                nodes[name] = await self._node_of(client, addr, ns_array)
            except _Fatal as exc:
                problems.append(f"tag {name!r}: {exc}")
        if problems:
            raise _Fatal("; ".join(problems))
        ids = list({n.nodeid: n for n in nodes.values()}.values())
        params = ua.ReadParameters()
        for n in ids:
            for attr in (ua.AttributeIds.DataType, ua.AttributeIds.UserAccessLevel):
                params.NodesToRead.append(ua.ReadValueId(NodeId=n.nodeid, AttributeId=attr))
        results = await asyncio.wait_for(client.uaclient.read(params), self.options.timeout)
        info: dict[ua.NodeId, tuple[ua.DataValue, ua.DataValue]] = {
            n.nodeid: (results[2 * i], results[2 * i + 1]) for i, n in enumerate(ids)
        }
        resolved: dict[str, NodeInfo] = {}
        for name, node in nodes.items():
            tag, addr = self.tags[name], self._addresses[name]
            dt, access = info[node.nodeid]
            where = f"tag {name!r}: node {addr}"
            if dt.StatusCode is not None and not dt.StatusCode.is_good():
                problems.append(f"{where} does not exist or is not a variable ({dt.StatusCode.name})")
                continue
            dt_id = dt.Value.Value if dt.Value is not None else None
            vtype = (
                _DATA_TYPES.get(int(dt_id.Identifier))
                if isinstance(dt_id, ua.NodeId) and dt_id.NamespaceIndex == 0
                else None
            )
            if vtype is None:
                problems.append(f"{where} has DataType {dt_id}, not a number (Double, Float, Int*, UInt*, Boolean)")
                continue
            level = int(access.Value.Value) if access.Value is not None and access.Value.Value is not None else 0
            if tag.readable and not level & ua.AccessLevelType.CurrentRead:
                problems.append(f"{where} is not readable by this user")
                continue
            if tag.writable and not level & ua.AccessLevelType.CurrentWrite:
                problems.append(f"{where} is not writable by this user")
                continue
            resolved[name] = NodeInfo(node, vtype)
        if problems:
            raise _Fatal("; ".join(problems))
        self._nodes = resolved
        self._by_node = {}
        for name, ni in resolved.items():
            if self.tags[name].readable:
                self._by_node.setdefault(ni.node.nodeid, []).append(name)

    async def _node_of(self, client: Client, addr: OpcUaAddress, ns_array: list[str]) -> Node:
        def index(uri: str) -> int:
            try:
                return ns_array.index(uri)
            except ValueError:
                raise _Fatal(f"namespace {uri!r} is not on the server (it has {', '.join(ns_array)})") from None

        if addr.node is not None:
            nid = ua.NodeId.from_string(addr.node)
            if isinstance(nid, ua.ExpandedNodeId) and nid.NamespaceUri:
                nid = ua.NodeId(nid.Identifier, ua.Int16(index(nid.NamespaceUri)), nid.NodeIdType)
            return client.get_node(nid)
        assert addr.path is not None and addr.namespace is not None
        idx = index(addr.namespace)
        path = [f"{idx}:{p.strip()}" for p in addr.path.strip("/").split("/")]
        try:
            return await asyncio.wait_for(client.nodes.objects.get_child(path), self.options.timeout)
        except ua.UaStatusCodeError as exc:
            raise _Fatal(f"browse path {addr} not found ({ua.StatusCode(exc.code).name})") from None

    async def _subscribe(self, client: Client) -> None:
        interval_ms = self.sampling_interval * 1000.0
        params = ua.CreateSubscriptionParameters(
            RequestedPublishingInterval=interval_ms,
            RequestedMaxKeepAliveCount=max(1, math.ceil(self.options.keepalive * 1000.0 / interval_ms)),
            RequestedLifetimeCount=max(3, 3 * math.ceil(self.options.keepalive * 1000.0 / interval_ms)) * 4,
            MaxNotificationsPerPublish=0,
            PublishingEnabled=True,
            Priority=0,
        )
        self._generation += 1
        sub = await asyncio.wait_for(
            client.create_subscription(params, _Handler(self, self._generation)), self.options.timeout
        )
        requests = []
        # the handles are ours: this subscription is new and only these items go into it
        # (create_monitored_items wants them unique within the subscription)
        for handle, nid in enumerate(self._by_node, start=1):
            mparams = ua.MonitoringParameters(
                ClientHandle=handle, SamplingInterval=interval_ms, QueueSize=1, DiscardOldest=True
            )
            if self.options.deadband > 0:
                mparams.Filter = ua.DataChangeFilter(
                    Trigger=ua.DataChangeTrigger.StatusValue,
                    DeadbandType=ua.DeadbandType.Absolute,
                    DeadbandValue=self.options.deadband,
                )
            requests.append(
                ua.MonitoredItemCreateRequest(
                    ItemToMonitor=ua.ReadValueId(NodeId=nid, AttributeId=ua.AttributeIds.Value),
                    MonitoringMode=ua.MonitoringMode.Reporting,
                    RequestedParameters=mparams,
                )
            )
        self._awaited = set(self._by_node)
        self._all_seen.clear()
        results = await asyncio.wait_for(sub.create_monitored_items(requests), self.options.timeout)
        for req, res in zip(requests, results, strict=True):
            if isinstance(res, ua.StatusCode):  # this item only: its tags BAD with the reason
                self._awaited.discard(req.ItemToMonitor.NodeId)
                for name in self._by_node[req.ItemToMonitor.NodeId]:
                    self.invalidate([name], f"monitored item refused: {res.name}")
        self._subscription = sub
        self._seen_publish = None
        # the first publish carries every item's current value: wait for it (bounded), so
        # that the first sample after a (re)connect has data instead of 'no data yet'
        if self._awaited:
            try:
                await asyncio.wait_for(
                    self._all_seen.wait(), max(self.options.timeout, 3 * self.sampling_interval, 0.5)
                )
            except TimeoutError:
                pass  # those values stay 'no data yet' (BAD) until they come

    async def _on_connection_lost(self, exc: Exception) -> None:
        self._session_open = False  # asyncua's supervisor saw the transport go: nothing to close politely
        self._drop(f"connection lost: {_status_name(exc)}")

    def _drop(self, reason: str) -> None:
        """Every tag BAD at once; the reconnector takes over."""
        if not self._connected:
            # not up yet: ``_connect`` gives this attempt up, with the first reason (a transport loss
            # is followed by the subscription's BadShutdown, which would hide it)
            self._lost_connecting = self._lost_connecting or reason
            self._all_seen.set()  # ... at once, not after the first-publish wait's whole bound
            return
        log.warning("%s: %s", self.name, reason)
        self._connected = False
        self._generation += 1
        self._health.state = "disconnected"
        self._health.last_error = reason
        self._health.counters["lost"] += 1
        self.invalidate(None, reason)
        self._lost.set()

    async def _dispose(self, client: Client | None) -> None:
        session_open, self._session_open = self._session_open, False
        if client is None:
            return
        client.connection_lost_callback = None
        if not session_open:
            # a connection that never opened (asyncua's connect closes its socket when it fails)
            # or is gone: nothing to close politely (asyncua would log a warning per attempt, i.e.
            # per reconnect try while a server is away)
            try:
                client.disconnect_socket()
            except Exception:
                pass
            return
        try:
            await asyncio.wait_for(client.disconnect(), timeout=1.0)
        except BaseException:
            try:
                client.disconnect_socket()
            except Exception:
                pass

    def _backoff(self, step: int) -> float:
        base = min(self.options.reconnect_max, self.options.reconnect_min * 2.0 ** min(step, 60))
        return base * (1.0 - self.options.reconnect_jitter * self._rng.random())

    async def _reconnect_loop(self) -> None:
        """Background: after every loss, reconnect with backoff and jitter until it works."""
        while not self._closed:
            await self._lost.wait()
            old, self._client, self._subscription = self._client, None, None
            await self._dispose(old)
            step = 0
            while not self._closed and not self._connected:
                await asyncio.sleep(self._backoff(step))
                step += 1
                self._health.state = "connecting"
                try:
                    await self._connect()
                    log.info("%s: reconnected to %s", self.name, self.options.endpoint)
                except asyncio.CancelledError:
                    raise
                except BaseException as exc:
                    error = str(exc) if isinstance(exc, _Fatal | _Refused) else _status_name(exc)
                    if error != self._health.last_error:  # once per new reason, not every attempt
                        if isinstance(exc, _Refused):  # the reason is the tags' detail too, and says it all
                            log.warning("%s: %s", self.name, error)
                            self.invalidate(None, f"not connected: {error}")
                        else:
                            log.warning(
                                "%s: reconnect to %s failed: %s; retrying", self.name, self.options.endpoint, error
                            )
                    self._health.state = "disconnected"
                    self._health.counters["failed_connects"] += 1
                    self._health.last_error = error

    # ------------------------------------------------------------ lifecycle

    async def activate(self) -> None:
        if not self._addresses:
            self.configure()
        _one_line_asyncua_logs()
        if self.security.insecure:
            log.warning(
                "%s: security none: messages to %s are neither signed nor encrypted", self.name, self.options.endpoint
            )
        self._closed = False
        self._health.state = "connecting"
        try:
            await self._connect()
        except _Fatal as exc:
            self._health.state = "disconnected"
            self._health.last_error = str(exc)
            raise DriverError(f"driver {self.name!r}: {exc}") from None
        except _Refused as exc:  # the server's operator can trust us while we wait
            self._health.state = "disconnected"
            self._health.counters["failed_connects"] += 1
            self._health.last_error = str(exc)
            log.warning("%s: %s", self.name, exc)
            self.invalidate(None, f"not connected: {exc}")
            self._lost.set()
        except Exception as exc:  # not reachable yet, or anything else asyncua raised: retried, one line
            self._health.state = "disconnected"
            self._health.counters["failed_connects"] += 1
            self._health.last_error = _status_name(exc)
            log.warning(
                "%s: %s not reachable yet (%s); retrying", self.name, self.options.endpoint, self._health.last_error
            )
            self.invalidate(None, f"not connected: {self._health.last_error}")
            self._lost.set()
        self._reconnector = asyncio.create_task(self._reconnect_loop(), name=f"opcua-reconnect-{self.name}")

    async def deactivate(self, safe_outputs: Mapping[str, float]) -> dict[str, WriteResult]:
        results = await self.write(safe_outputs) if safe_outputs else {}
        sub, self._subscription = self._subscription, None
        if sub is not None and self._connected:
            try:
                await asyncio.wait_for(sub.delete(), self.options.timeout)
            except BaseException:
                pass
        return results

    async def close(self) -> None:
        self._closed = True
        task, self._reconnector = self._reconnector, None
        if task is not None:
            task.cancel()
            try:
                await task
            except BaseException:
                pass
        self._connected = False
        client, self._client, self._subscription = self._client, None, None
        await self._dispose(client)
        self._health.state = "closed"

    # ------------------------------------------------------------ reading

    def _on_data(self, generation: int, nodeid: ua.NodeId, dv: ua.DataValue) -> None:
        if generation != self._generation:
            return
        self._health.counters["notifications"] += 1
        if self._awaited:
            self._awaited.discard(nodeid)
            if not self._awaited:
                self._all_seen.set()
        r = to_reading(dv, self.clock.now())
        for name in self._by_node.get(nodeid, ()):
            self.publish(name, r.value, r.quality, r.status, r.source_time)

    def _on_status_change(self, generation: int, status: ua.StatusCode) -> None:
        if generation == self._generation and status.is_bad():
            self._drop(f"subscription status {status.name}")

    async def read(self, tags: Sequence[str]) -> dict[str, Reading]:
        if self._subscribing:
            if self._connected:
                self._refresh_on_keepalive()
                return await super().read(tags)
            # values pushed during a (re)connect are served once it has counted as up, so that
            # no value is GOOD while health still says disconnected
            got = await super().read(tags)
            now = self.clock.now()
            return {t: r if r.quality is Quality.BAD else bad(now, r.value, "connecting") for t, r in got.items()}
        return await self._read_batch(tags)

    def _refresh_on_keepalive(self) -> None:
        """A publish (data or keep-alive) of a live subscription: cached values are current.
        Not after asyncua recreated it (its stale watchdog, e.g. after the process was
        stopped): ``recreate`` resets ``last_publish_at`` with nothing published, so the
        values are current again only by the new subscription's own notifications."""
        sub = self._subscription
        if not self._connected or sub is None or sub.last_publish_at is None:
            return
        if sub.subscription_id != self._seen_subscription:  # created or recreated since the last read
            self._seen_subscription = sub.subscription_id
            self._seen_publish = sub.last_publish_at
            return
        if sub.last_publish_at == self._seen_publish:
            return
        self._seen_publish = sub.last_publish_at
        now = self.clock.now()
        for name, r in list(self._cache.items()):
            if r.quality in (Quality.GOOD, Quality.UNCERTAIN):
                self._cache[name] = Reading(r.value, r.quality, now, r.status, r.source_time)

    def _not_connected(self, tags: Sequence[str]) -> dict[str, Reading]:
        now = self.clock.now()
        status = self._health.last_error or "not connected"
        return {t: bad(now, self._last_value(t), status) for t in tags}

    async def _read_batch(self, tags: Sequence[str]) -> dict[str, Reading]:
        client = self._client
        if not self._connected or client is None:
            return self._not_connected(tags)
        now = self.clock.now()
        nodes = list({self._nodes[t].node.nodeid: self._nodes[t].node for t in tags}.values())
        self._health.counters["reads"] += 1
        try:
            dvs = await asyncio.wait_for(client.read_attributes(nodes), self.options.timeout)
        except BaseException as exc:
            if isinstance(exc, asyncio.CancelledError):
                raise
            return self._failed(tags, exc, now)
        self._timeouts = 0
        now = self.clock.now()
        by_id = {n.nodeid: to_reading(dv, now) for n, dv in zip(nodes, dvs, strict=True)}
        out = {t: by_id[self._nodes[t].node.nodeid] for t in tags}
        self._cache.update(out)
        return out

    def _last_value(self, tag: str) -> float:
        last = self._cache.get(tag)
        return math.nan if last is None else last.value

    def _failed(self, tags: Sequence[str], exc: BaseException, now: float) -> dict[str, Reading]:
        self._health.counters["failed_reads"] += 1
        status = _status_name(exc)
        if isinstance(exc, TimeoutError):
            self._health.counters["timeouts"] += 1
            self._timeouts += 1
            if self._timeouts >= MAX_TIMEOUTS:
                self._drop(f"{self._timeouts} request timeouts in a row")
        elif isinstance(exc, ConnectionError | OSError) or (
            isinstance(exc, ua.UaStatusCodeError)
            and exc.code in (ua.StatusCodes.BadSessionIdInvalid, ua.StatusCodes.BadSessionClosed)
        ):
            self._drop(f"connection lost: {status}")
        self._health.last_error = status
        return {t: bad(now, self._last_value(t), status) for t in tags}

    # ------------------------------------------------------------ writing

    async def write(self, values: Mapping[str, float]) -> dict[str, WriteResult]:
        for t in values:
            if t not in self.tags or not self.tags[t].writable:
                raise DriverError(f"driver {self.name!r}: tag {t!r} is not a writable tag of this driver")
        out: dict[str, WriteResult] = {}
        client = self._client
        if not self._connected or client is None:
            reason = f"not connected: {self._health.last_error or 'no session'}"
            self._health.counters["refused_writes"] += len(values)
            return {t: refused(reason) for t in values}
        names, nodes, dvs = [], [], []
        for t, v in values.items():
            info = self._nodes[t]
            try:
                variant = encode(float(v), info.vtype)
            except EncodeError as exc:
                out[t] = refused(str(exc))
                continue
            names.append(t)
            nodes.append(info.node)
            dvs.append(ua.DataValue(variant))
        if names:
            self._health.counters["writes"] += 1
            try:
                codes = await asyncio.wait_for(
                    client.write_values(nodes, dvs, raise_on_partial_error=False), self.options.timeout
                )
            except BaseException as exc:
                if isinstance(exc, asyncio.CancelledError):
                    raise
                self._failed([], exc, self.clock.now())
                for t in names:
                    out[t] = refused(_status_name(exc))
            else:
                self._timeouts = 0
                for t, code in zip(names, codes, strict=True):
                    out[t] = ACCEPTED if code.is_good() else refused(code.name)
        self._health.counters["refused_writes"] += sum(not r.accepted for r in out.values())
        return {t: out[t] for t in values}


class _Handler:
    """asyncua subscription callbacks into the driver's cache (called from asyncua tasks)."""

    def __init__(self, driver: OpcUaDriver, generation: int) -> None:
        self._driver = driver
        self._generation = generation

    def datachange_notification(self, node: Node, val: Any, data: Any) -> None:
        self._driver._on_data(self._generation, node.nodeid, data.monitored_item.Value)

    def status_change_notification(self, status: ua.StatusChangeNotification) -> None:
        self._driver._on_status_change(self._generation, status.Status)
