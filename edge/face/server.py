"""The face: the controller's own OPC UA server, fed by the Snapshot, writing into the inbox.

* ``on_snapshot`` (the control task) only keeps the newest Snapshot, checks the DCS
  heartbeat and sets an event; a task of the face's own publishes it into the address
  space (one pass, only the values that changed, the sample's UTC time as SourceTimestamp,
  the quality as StatusCode). The control sample never waits on a client.
* A client's write never touches the published value: it becomes a ``Command`` (source
  ``face``, the session's user name, the node) for the next sample, applied through
  ``OperatorState.apply`` like every other command. What can be decided at write time is
  answered at once: a role that may not write the node -> BadUserAccessDenied (asyncua's
  permission ruleset, per node); a manual OUT outside the limits or a MODE that is not
  AUTO/MAN -> BadOutOfRange; a remote SP -> BadNotWritable. Every write is one audit line.
* Who may write what: edge.face.access (asyncua's user manager, permission ruleset and
  attribute service).
* Security: asyncua's policies, its certificate generation and TrustStore /
  CertificateValidator through ``drivers.opcua_security`` (refused client certificates
  land in ``pki/rejected/certs``); users from the hash file (edge.face.users).

Address space (namespace ``NAMESPACE_URI``; NodeIds ``s=<path>``): docs/FACE.md.
"""

from __future__ import annotations

import asyncio
import logging
import math
import operator
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from asyncua import Node, Server, ua
from asyncua.common.instantiate_util import instantiate
from asyncua.common.structures104 import new_enum
from asyncua.crypto import security_policies
from asyncua.crypto.permission_rules import User

from drivers.base import DriverHealth, Quality
from drivers.opcua_security import Pki, TrustListValidator, create_certificate, parse_security
from edge.commands import Command, Kind, Outcome, tuning_problem
from edge.errors import ConfigError
from edge.face.access import Attributes, Rules, Users, WriteSpec, allows, role_of
from edge.face.channel import Channel, ChannelGate, LoginAttempt, current_user
from edge.face.config import FaceConfig
from edge.face.intervals import MonitoredIntervals
from edge.face.shed import ShedWatch
from edge.face.surface import ControlSurface
from edge.snapshot import LoopSnapshot, Snapshot, loop_values

log = logging.getLogger("edge.face")

NAMESPACE_URI = "urn:edge-controller:face"
APPLICATION_URI = "urn:edge-controller:face:server"
ENDPOINT_PATH = "/edge/face"
ROOT = "Edge"
#: LoopMode's values; INIT: a loop that could not read its output back at start, writing
#: nothing until released (docs/CONFIG.md, "Start and restart"). Written: AUTO or MAN only.
MODES = ("AUTO", "MAN", "FAILSAFE", "INIT")
NETWORK_STATES = ("NONE", "OFF", "FROZEN", "LEARNING")
UNECE_URI = "http://www.opcfoundation.org/UA/units/un/cefact"

_STATUS = {
    Quality.GOOD: ua.StatusCodes.Good,
    Quality.UNCERTAIN: ua.StatusCodes.Uncertain,
    Quality.BAD: ua.StatusCodes.Bad,
    Quality.STALE: ua.StatusCodes.UncertainLastUsableValue,
}


def _nid(identifier: str | int, ns: int = 0) -> ua.NodeId:
    return ua.NodeId(identifier, ns)  # type: ignore[arg-type]


def _loop(i: int, f: Callable[[LoopSnapshot], Any]) -> Callable[[Snapshot], Any]:
    return lambda s: f(s.loops[i])


def _driver(name: str, f: Callable[[DriverHealth], Any]) -> Callable[[Snapshot], Any]:
    return lambda s: f(s.health.drivers[name])


_Getter = Callable[[Snapshot], tuple[Any, ua.VariantType, ua.StatusCode | None]]


class PublishedValue(ua.DataValue):
    """A DataValue the face publishes: built afresh for each write and never changed after,
    so it answers ``copy.deepcopy`` with itself.

    asyncua's monitored items deep-copy every notified value
    (``MonitoredItemValues.set_current_datavalue``) in case the writer changes it in place
    later; the face never does (a new DataValue, Variant and list per write, nothing
    written by clients: their writes become commands), and the generic deepcopy of a
    DataValue was ~70 % of the face's publishing time with one client watching 40 values
    (benchmarks/results/face_cost.md). Encoding is unchanged: asyncua serialises a
    notification's value by its field type, DataValue, and a subclass without fields of
    its own has the same ones.
    """

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any]) -> PublishedValue:
        return self


def _datavalue(value: Any, vtype: ua.VariantType, status: ua.StatusCode | None, when: datetime) -> ua.DataValue:
    """A published value: a Bad StatusCode carries a null value, never a number."""
    bad = status is not None and status.is_bad()
    variant = ua.Variant(None, ua.VariantType.Null) if bad else ua.Variant(value, vtype)
    return PublishedValue(variant, status or ua.StatusCode(), when, when)  # type: ignore[arg-type]


def _comparable(value: Any) -> Any:
    """A published value as changed-only publishing compares it: NaN equal to NaN, also inside
    an array (NaN != NaN, and a list compares its NaN elements equal only when they are the
    same object): an array that stays NaN (a loop not judged) is not re-sent every sample."""
    if isinstance(value, float):
        return "nan" if value != value else value
    if isinstance(value, list):
        return tuple("nan" if isinstance(v, float) and v != v else v for v in value)
    return value


#: one StatusCode per quality, shared by every published value (never changed in place)
_STATUS_CODES = {q: ua.StatusCode(ua.UInt32(code)) for q, code in _STATUS.items()}


def status_of(q: Quality) -> ua.StatusCode:
    return _STATUS_CODES[q]


class FaceServer:
    """The face of one ControlSurface (see the module docstring). ``start`` before the run,
    ``stop`` after it; it is an Observer of the run in between."""

    def __init__(self, app: ControlSurface, cfg: FaceConfig, *, version: str = "") -> None:
        self.app = app
        self.cfg = cfg
        self.version = version
        self.security = [parse_security(s) for s in cfg.security]
        for s in self.security:
            if s.insecure:
                log.warning(
                    "face: security 'none' is enabled: anyone on %s can read (and log in) unencrypted", cfg.host
                )
        self.pki = Pki(Path(cfg.pki))
        self.port = cfg.port
        self.writes: dict[ua.NodeId, WriteSpec] = {}
        self.shed = ShedWatch(app, cfg) if cfg.heartbeat is not None else None
        self.latest: Snapshot | None = None
        self.published = 0  # snapshots published
        self.published_k = -1  # the sample of the newest published snapshot
        self.publish_seconds = 0.0  # time spent publishing (the benchmark reads it)
        self.validator: TrustListValidator | None = None
        self._server: Server | None = None
        self._event = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._pub: list[tuple[ua.NodeId, _Getter]] = []
        self._attvals: list[Any] | None = None
        self._last: dict[ua.NodeId, tuple[Any, int]] = {}  # what each node holds (changed-only publishing)
        self._due: dict[ua.NodeId, float] = {}  # run time from which a monitored node may be written again
        self.intervals = MonitoredIntervals()
        self._intervals_seen = -1
        self._start_time = datetime.now(UTC)
        self.ns = 0
        self.dcs_heartbeat_node: ua.NodeId | None = None

    # ------------------------------------------------------------ the observer side (control task)

    def on_snapshot(self, snap: Snapshot) -> None:
        self.latest = snap
        if self.shed is not None:
            self.shed.observe(snap)
        self._event.set()

    def close(self) -> None:
        """Observer protocol: the run ended; ``stop`` (async) closes the server."""
        if self._task is not None:
            self._task.cancel()

    @property
    def endpoint(self) -> str:
        return f"opc.tcp://{self.cfg.host}:{self.port}{ENDPOINT_PATH}"

    # ------------------------------------------------------------ writes from clients

    def client_write(self, user: User, wv: ua.WriteValue) -> ua.StatusCode:
        """A client's write: the role checked again (Rules may have been skipped: a channel
        asyncua serves without the ruleset), then refused now or a command for the inbox."""
        spec = self.writes.get(wv.NodeId)
        role = role_of(user)
        if not allows(role, spec.role if spec is not None else "engineer"):
            self.audit_refusal(user, spec, wv, f"BadUserAccessDenied: {role or 'no role'} may not write this")
            return ua.StatusCode(ua.UInt32(ua.StatusCodes.BadUserAccessDenied))
        if spec is None or wv.AttributeId != ua.AttributeIds.Value:
            self.audit_refusal(user, spec, wv, "BadNotWritable")
            return ua.StatusCode(ua.UInt32(ua.StatusCodes.BadNotWritable))
        variant = wv.Value.Value if wv.Value is not None else None
        if variant is None or variant.VariantType != spec.variant:
            self.audit_refusal(user, spec, wv, f"BadTypeMismatch: expected {spec.variant.name}")
            return ua.StatusCode(ua.UInt32(ua.StatusCodes.BadTypeMismatch))
        value = variant.Value
        if spec.kind == "heartbeat":  # not audited: the DCS writes it every few seconds
            if self.shed is not None:
                self.shed.dcs_wrote(value)
            return ua.StatusCode()
        command, refusal = self._command(spec, value, user.name)
        if refusal is not None:
            code, why = refusal
            self.audit_refusal(user, spec, wv, f"{ua.StatusCode(ua.UInt32(code)).name}: {why}")
            return ua.StatusCode(ua.UInt32(code))
        assert command is not None
        if not self.app.inbox.submit(command):
            self.audit_refusal(user, spec, wv, "BadTooManyOperations: command inbox full")
            return ua.StatusCode(ua.UInt32(ua.StatusCodes.BadTooManyOperations))
        return ua.StatusCode()  # applied (and audited) at the next sample

    def _command(self, spec: WriteSpec, value: Any, user: str | None) -> tuple[Command | None, tuple[int, str] | None]:
        op = self.app.operator
        if spec.kind == "network":
            return Command(Kind.NETWORK, "network", "on" if value else "off", "face", user, spec.path), None
        if spec.kind == "learning":
            return Command(Kind.LEARNING, "network", bool(value), "face", user, spec.path), None
        i = op.index[spec.target]
        limits = op.loops[i]
        if spec.kind == "mode":
            if value not in (0, 1):
                return None, (ua.StatusCodes.BadOutOfRange, f"MODE {value}: write 0 (AUTO) or 1 (MAN)")
            return Command(Kind.MODE, spec.target, MODES[value], "face", user, spec.path), None
        number = float(value)
        if not math.isfinite(number):
            return None, (ua.StatusCodes.BadOutOfRange, "not a finite number")
        if spec.kind == "tuning":
            name = spec.path.rsplit(".", 1)[1].lower()
            assert op.tunings is not None
            problem = tuning_problem(name, number, op.tunings.get(i)["kc"])
            if problem:
                return None, (ua.StatusCodes.BadOutOfRange, problem)
            return Command(Kind.TUNING, spec.target, (name, number), "face", user, spec.path), None
        if spec.kind == "output":
            lo, hi = limits.out_limits
            if not lo <= number <= hi:
                return None, (ua.StatusCodes.BadOutOfRange, f"outside the output limits [{lo:g}, {hi:g}]")
            return Command(Kind.OUTPUT, spec.target, number, "face", user, spec.path), None
        if limits.sp_tag is not None:
            return None, (ua.StatusCodes.BadNotWritable, f"the setpoint comes from tag {limits.sp_tag!r} (remote)")
        lo, hi = self._sp_range(spec.target)
        if not lo <= number <= hi:
            return None, (ua.StatusCodes.BadOutOfRange, f"outside the PV range [{lo:g}, {hi:g}]")
        return Command(Kind.SETPOINT, spec.target, number, "face", user, spec.path), None

    def _sp_range(self, loop: str) -> tuple[float, float]:
        lc = next(lp for lp in self.app.loops if lp.name == loop)
        return self.app.cfg.tags[lc.pv].limits or (-math.inf, math.inf)

    def _old(self, spec: WriteSpec | None) -> Any:
        snap = self.latest
        if spec is None or snap is None:
            return None
        if spec.kind in ("network", "learning"):
            return snap.network.state
        lp = next((x for x in snap.loops if x.name == spec.target), None)
        if lp is None:
            return None
        if spec.kind == "tuning":
            return getattr(lp, spec.path.rsplit(".", 1)[1].lower())
        return {"setpoint": lp.sp, "mode": lp.mode, "output": lp.out}.get(spec.kind)

    def audit_refusal(self, user: User, spec: WriteSpec | None, wv: ua.WriteValue, why: str) -> None:
        new = wv.Value.Value.Value if wv.Value is not None and wv.Value.Value is not None else None
        kinds = {
            "setpoint": Kind.SETPOINT,
            "mode": Kind.MODE,
            "output": Kind.OUTPUT,
            "learning": Kind.LEARNING,
            "tuning": Kind.TUNING,
        }
        kind = kinds.get(spec.kind if spec is not None else "", Kind.NETWORK)
        node = spec.path if spec is not None else str(wv.NodeId.Identifier)
        target = spec.target if spec is not None else node
        command = Command(kind, target, new, "face", user.name, node)
        self.app.operator.record([Outcome(command, False, self._old(spec), new, why)], self._t())

    def audit_call(self, user: User | None, method: ua.NodeId, ok: bool, why: str = "") -> None:
        name = user.name if user is not None else None
        command = Command(Kind.NETWORK, "network", "save checkpoint", "face", name, str(method.Identifier))
        self.app.operator.record([Outcome(command, ok, None, "save checkpoint", why)], self._t())

    def audit_login(self, attempt: LoginAttempt, reason: str) -> None:
        """A refused login or session (edge.face.channel, edge.face.access.Users): one audit line."""
        self.app.operator.record_login(
            attempt.user, attempt.client, attempt.channel, attempt.token, reason, self._t(), endpoint=self.endpoint
        )

    def _t(self) -> float:
        return self.latest.t if self.latest is not None else 0.0

    async def _save_checkpoint(self, parent: ua.NodeId) -> list[ua.Variant] | ua.StatusCode:
        """SaveCheckpoint(): engineers only, checked here too (asyncua passes no user to a
        method: the caller is the request's session user, edge.face.channel.current_user; a
        coroutine, so asyncua runs it in the request's task, where that is set)."""
        wiring = self.app.wiring
        method = _nid(f"{ROOT}.Network.SaveCheckpoint", self.ns)
        user = current_user.get()
        role = role_of(user)
        if not allows(role, "engineer"):
            self.audit_call(user, method, False, f"BadUserAccessDenied: {role or 'no role'} may not call this")
            return ua.StatusCode(ua.UInt32(ua.StatusCodes.BadUserAccessDenied))
        if wiring is None or wiring.rt.checkpoint is None:
            self.audit_call(user, method, False, "BadNotSupported: no checkpoint file configured")
            return ua.StatusCode(ua.UInt32(ua.StatusCodes.BadNotSupported))  # asyncua: a StatusCode is the result
        wiring.maybe_save(self._t(), final=True)
        if wiring.last_save != self._t():  # maybe_save sets it to t on success only
            self.audit_call(user, method, False, "BadInternalError: could not save (see the log)")
            return ua.StatusCode(ua.UInt32(ua.StatusCodes.BadInternalError))
        self.audit_call(user, method, True)
        return [ua.Variant(str(wiring.rt.checkpoint), ua.VariantType.String)]

    # ------------------------------------------------------------ the address space

    async def _analog(
        self, parent: Node, path: str, name: str, unit: str | None, eu_range: tuple[float, float]
    ) -> Node:
        analog_type = self._srv().get_node(_nid(ua.ObjectIds.AnalogItemType))
        copy_log = logging.getLogger("asyncua.common.copy_node_util")  # a warning per attribute the type lacks
        level, copy_log.level = copy_log.level, logging.ERROR
        try:
            created = await instantiate(
                parent,
                analog_type,
                nodeid=_nid(path, self.ns),
                bname=ua.QualifiedName(name, self.ns),
                idx=self.ns,
                instantiate_optional=False,
            )
        finally:
            copy_log.setLevel(level)
        var = created[0]
        await var.write_attribute(
            ua.AttributeIds.DataType, ua.DataValue(ua.Variant(_nid(ua.ObjectIds.Double), ua.VariantType.NodeId))
        )
        await var.write_value(ua.Variant(0.0, ua.VariantType.Double))
        lo, hi = eu_range
        if math.isfinite(lo) and math.isfinite(hi):
            rng = await var.get_child(ua.QualifiedName("EURange", 0))
            await rng.write_value(ua.Variant(ua.Range(Low=lo, High=hi), ua.VariantType.ExtensionObject))
        if unit:
            eu = ua.EUInformation(
                NamespaceUri=UNECE_URI,
                UnitId=-1,
                DisplayName=ua.LocalizedText(unit),
                Description=ua.LocalizedText(unit),
            )
            await var.add_property(
                _nid(f"{path}.EngineeringUnits", self.ns),
                ua.QualifiedName("EngineeringUnits", 0),
                eu,
                datatype=_nid(ua.ObjectIds.EUInformation),
            )
        return var

    async def _enum(self, name: str, values: tuple[str, ...]) -> ua.NodeId:
        dtype = await new_enum(self._srv(), self.ns, name, list(values))
        await dtype.add_property(
            _nid(f"{ROOT}.Types.{name}.EnumStrings", self.ns),
            ua.QualifiedName("EnumStrings", 0),
            ua.Variant([ua.LocalizedText(v) for v in values], ua.VariantType.LocalizedText),
        )
        return dtype.nodeid

    async def _var(
        self,
        parent: Node,
        path: str,
        name: str,
        initial: Any,
        vtype: ua.VariantType,
        getter: Callable[[Snapshot], Any] | None,
        *,
        datatype: ua.NodeId | None = None,
        status: Callable[[Snapshot], ua.StatusCode | None] | None = None,
        node: Node | None = None,
    ) -> Node:
        if node is None:
            node = await parent.add_variable(
                _nid(path, self.ns), ua.QualifiedName(name, self.ns), ua.Variant(initial, vtype), datatype=datatype
            )
        if getter is not None:
            st = status

            def get(snap: Snapshot) -> tuple[Any, ua.VariantType, ua.StatusCode | None]:
                return getter(snap), vtype, (st(snap) if st is not None else None)

            self._pub.append((node.nodeid, get))
        return node

    def _writable(self, node: Node, path: str, kind: str, target: str, role: str, vtype: ua.VariantType) -> None:
        self.writes[node.nodeid] = WriteSpec(path, kind, target, role, vtype)

    def served_channels(self) -> set[Channel]:
        """The (policy URI, mode) pairs configured: the only channels sessions are served on."""
        served: set[Channel] = set()
        for s in self.security:
            cls, mode, _level = security_policies.SECURITY_POLICY_TYPE_MAP[s.server_type()]
            served.add((cls.URI, mode))  # type: ignore[attr-defined, arg-type]  # asyncua types the map loosely
        return served

    async def _build(self) -> Server:
        insecure_ok = any(s.insecure for s in self.security)
        users = Users(self.cfg.users_file, insecure_ok=insecure_ok, refused=self.audit_login)
        server = Server(user_manager=users)
        self._server = server
        await server.init()
        server.disable_clock(True)
        server.set_endpoint(self.endpoint)
        server.set_server_name("edge-controller face")
        await server.set_application_uri(APPLICATION_URI)
        server.set_security_policy([s.server_type() for s in self.security], permission_ruleset=Rules(self))  # type: ignore[arg-type]
        if any(not s.insecure for s in self.security):
            self.pki.create()
            cert, key = self.pki.own_pair("face")
            if create_certificate(cert, key, APPLICATION_URI, common_name="edge-face", server=True):
                log.info("face: created server certificate %s", cert)
            await server.load_certificate(str(cert))
            await server.load_private_key(str(key))
            self.validator = TrustListValidator(self.pki, peer="client")
            await self.validator.load()
            server.set_certificate_validator(self.validator)
        tokens: list[type] = [ua.UserNameIdentityToken] if users.users is not None else [ua.AnonymousIdentityToken]
        server.set_identity_tokens(tokens)
        ChannelGate(self.served_channels(), tuple(tokens), self.audit_login).attach(server.iserver)
        server.iserver.attribute_service = Attributes(server.iserver.aspace, self)
        self.intervals.attach(server)
        self.ns = await server.register_namespace(NAMESPACE_URI)
        await self._address_space(server)
        return server

    @property
    def asyncua_server(self) -> Server:
        """The asyncua Server behind the face (after ``start``): for tests and benchmarks."""
        return self._srv()

    def _srv(self) -> Server:
        assert self._server is not None
        return self._server

    async def _address_space(self, server: Server) -> None:
        ns, app = self.ns, self.app
        root = await server.nodes.objects.add_object(_nid(ROOT, ns), ua.QualifiedName(ROOT, ns))
        mode_type = await self._enum("LoopMode", MODES)
        net_type = await self._enum("NetworkState", NETWORK_STATES)
        loops = await root.add_folder(_nid(f"{ROOT}.Loops", ns), ua.QualifiedName("Loops", ns))
        D, S, B = ua.VariantType.Double, ua.VariantType.String, ua.VariantType.Boolean
        for i, lc in enumerate(app.loops):
            p = f"{ROOT}.Loops.{lc.name}"
            obj = await loops.add_object(_nid(p, ns), ua.QualifiedName(lc.name, ns))
            pv_tag, out_tag = app.cfg.tags[lc.pv], app.cfg.tags[lc.out]
            pv_range = pv_tag.limits or (-math.inf, math.inf)
            out_range = app.cfg.loop_out_limits(lc)

            pv = await self._analog(obj, f"{p}.PV", "PV", pv_tag.unit, pv_range)
            await self._var(
                obj,
                "",
                "",
                None,
                D,
                _loop(i, lambda lp: lp.pv),
                node=pv,
                status=_loop(i, lambda lp: status_of(lp.pv_quality)),
            )
            sp = await self._analog(obj, f"{p}.SP", "SP", pv_tag.unit, pv_range)
            await self._var(
                obj,
                "",
                "",
                None,
                D,
                _loop(i, lambda lp: lp.sp),
                node=sp,
                status=_loop(i, lambda lp: status_of(lp.sp_quality)),
            )
            await sp.set_writable(True)
            self._writable(sp, f"{p}.SP", "setpoint", lc.name, "operator", D)
            out = await self._analog(obj, f"{p}.OUT", "OUT", out_tag.unit, out_range)
            await self._var(obj, "", "", None, D, _loop(i, lambda lp: lp.out), node=out)
            await out.set_writable(True)
            self._writable(out, f"{p}.OUT", "output", lc.name, "operator", D)
            for name, attr in (("OUT_P", "up"), ("OUT_I", "ui"), ("OUT_D", "ud"), ("OUT_N", "un")):
                await self._var(obj, f"{p}.{name}", name, 0.0, D, _loop(i, operator.attrgetter(attr)))
            mode = await self._var(
                obj,
                f"{p}.MODE",
                "MODE",
                0,
                ua.VariantType.Int32,
                _loop(i, lambda lp: MODES.index(lp.mode)),
                datatype=mode_type,
            )
            await mode.set_writable(True)
            self._writable(mode, f"{p}.MODE", "mode", lc.name, "operator", ua.VariantType.Int32)
            await self._var(
                obj,
                f"{p}.RequestedMode",
                "RequestedMode",
                0,
                ua.VariantType.Int32,
                _loop(i, lambda lp: MODES.index(lp.requested_mode)),
                datatype=mode_type,
            )
            await self._var(
                obj, f"{p}.FailsafeReason", "FailsafeReason", "", S, _loop(i, lambda lp: lp.failsafe_reason)
            )
            await self._var(obj, f"{p}.PVQuality", "PVQuality", "", S, _loop(i, lambda lp: lp.pv_quality.name))
            await self._var(obj, f"{p}.SPQuality", "SPQuality", "", S, _loop(i, lambda lp: lp.sp_quality.name))
            await self._var(obj, f"{p}.OutLow", "OutLow", out_range[0], D, None)
            await self._var(obj, f"{p}.OutHigh", "OutHigh", out_range[1], D, None)
            for name in ("Kc", "Ti", "Td"):
                tuning = await self._var(obj, f"{p}.{name}", name, 0.0, D, _loop(i, operator.attrgetter(name.lower())))
                await tuning.set_writable(True)
                self._writable(tuning, f"{p}.{name}", "tuning", lc.name, "engineer", D)
            await self._var(obj, f"{p}.Shed", "Shed", False, B, self._shed_now)
        # the network
        p = f"{ROOT}.Network"
        net = await root.add_object(_nid(p, ns), ua.QualifiedName("Network", ns))
        await self._var(
            net,
            f"{p}.State",
            "State",
            0,
            ua.VariantType.Int32,
            lambda s: NETWORK_STATES.index(s.network.state) if s.network.state in NETWORK_STATES else 0,
            datatype=net_type,
        )
        await self._var(net, f"{p}.Reason", "Reason", "", S, lambda s: s.network.reason)
        enable = await self._var(
            net, f"{p}.Enable", "Enable", False, B, lambda s: s.network.state in ("FROZEN", "LEARNING")
        )
        await enable.set_writable(True)
        self._writable(enable, f"{p}.Enable", "network", "network", "operator", B)
        learning = await self._var(net, f"{p}.Learning", "Learning", False, B, lambda s: s.network.state == "LEARNING")
        await learning.set_writable(True)
        self._writable(learning, f"{p}.Learning", "learning", "network", "engineer", B)
        await self._var(net, f"{p}.Share", "Share", [0.0] * len(app.loops), D, lambda s: list(s.network.share))
        await self._var(net, f"{p}.Updates", "Updates", 0, ua.VariantType.UInt64, lambda s: s.network.updates)
        await self._var(net, f"{p}.Rollbacks", "Rollbacks", 0, ua.VariantType.UInt64, lambda s: s.network.rollbacks)
        await self._var(net, f"{p}.IseRatio", "IseRatio", [math.nan] * len(app.loops), D, self._ise_ratio)
        # the performance guard, from the Snapshot (no call into the controller per read)
        n = len(app.loops)
        await self._var(net, f"{p}.GuardActive", "GuardActive", False, B, lambda s: s.network.guard_active)
        await self._var(
            net, f"{p}.GuardRatio", "GuardRatio", [math.nan] * n, D, lambda s: loop_values(s.network.guard_ratio, n)
        )
        await self._var(
            net, f"{p}.GuardLevel", "GuardLevel", [math.nan] * n, D, lambda s: loop_values(s.network.guard_level, n)
        )
        # re-commissioning after a detected plant change, from the Snapshot ("" / 0 when none is attached)
        await self._var(
            net, f"{p}.RecommissionPhase", "RecommissionPhase", "", S, lambda s: s.network.recommission_phase
        )
        await self._var(
            net,
            f"{p}.RecommissionAdoptions",
            "RecommissionAdoptions",
            0,
            ua.VariantType.UInt64,
            lambda s: s.network.recommission_adoptions,
        )
        await self._var(net, f"{p}.RecommissionLast", "RecommissionLast", "", S, lambda s: s.network.recommission_last)
        await self._var(
            net,
            f"{p}.LastCheckpoint",
            "LastCheckpoint",
            math.nan,
            D,
            lambda s: math.nan if s.network.last_checkpoint is None else s.network.last_checkpoint,
        )
        await net.add_method(
            _nid(f"{p}.SaveCheckpoint", ns), ua.QualifiedName("SaveCheckpoint", ns), self._save_checkpoint, [], [S]
        )
        # health
        p = f"{ROOT}.Health"
        health = await root.add_object(_nid(p, ns), ua.QualifiedName("Health", ns))
        U32, U64 = ua.VariantType.UInt32, ua.VariantType.UInt64
        await self._var(health, f"{p}.Sample", "Sample", 0, U64, lambda s: s.k)
        await self._var(health, f"{p}.Heartbeat", "Heartbeat", 0, U32, lambda s: s.k % 2**32)
        await self._var(health, f"{p}.CycleTime", "CycleTime", 0.0, D, lambda s: s.health.cycle_time)
        await self._var(health, f"{p}.Lateness", "Lateness", 0.0, D, lambda s: s.health.lateness)
        await self._var(health, f"{p}.Overruns", "Overruns", 0, U64, lambda s: s.health.overruns)
        await self._var(health, f"{p}.Skipped", "Skipped", 0, U64, lambda s: s.health.skipped)
        await self._var(
            health, f"{p}.Alarms", "Alarms", [], S, lambda s: [f"{a.since:.6g} s {a.text}" for a in s.health.alarms]
        )
        await self._var(health, f"{p}.Version", "Version", self.version, S, None)
        await self._var(health, f"{p}.StartTime", "StartTime", self._start_time, ua.VariantType.DateTime, None)
        dcs = await self._var(health, f"{p}.DcsHeartbeat", "DcsHeartbeat", 0, U32, self._dcs_heartbeat)
        await dcs.set_writable(True)
        self._writable(dcs, f"{p}.DcsHeartbeat", "heartbeat", "dcs", "operator", U32)
        self.dcs_heartbeat_node = dcs.nodeid
        await self._var(health, f"{p}.Shed", "Shed", False, B, self._shed_now)
        drivers = await health.add_folder(_nid(f"{p}.Drivers", ns), ua.QualifiedName("Drivers", ns))
        for name in app.drivers:
            dp = f"{p}.Drivers.{name}"
            dobj = await drivers.add_object(_nid(dp, ns), ua.QualifiedName(name, ns))
            await self._var(dobj, f"{dp}.State", "State", "", S, _driver(name, lambda h: h.state))
            await self._var(dobj, f"{dp}.LastError", "LastError", "", S, _driver(name, lambda h: h.last_error or ""))

    def _dcs_heartbeat(self, snap: Snapshot) -> int:
        value = self.shed.written if self.shed is not None else None
        return int(value) if isinstance(value, int) else 0

    def _shed_now(self, snap: Snapshot) -> bool:
        return self.shed is not None and self.shed.shed

    def _ise_ratio(self, snap: Snapshot) -> list[float]:
        wiring = self.app.wiring
        ratio = wiring.controller.status.last_ratio if wiring is not None else None
        return [float(v) for v in ratio] if ratio is not None else [math.nan] * len(snap.loops)

    # ------------------------------------------------------------ publishing (the face's task)

    async def publish(self, snap: Snapshot) -> int:
        """Bring the address space up to ``snap``; returns the nodes written.

        A node some client monitors (asyncua keeps a data-change callback on it) is written
        when its value or StatusCode differs from what it holds and the fastest interval of
        its monitored items (edge.face.intervals) has passed since its last write, stamped
        with the sample's UTC time as SourceTimestamp (the time the edge saw it): the
        subscription then notifies. So a subscriber sees the newest value at each of its
        intervals (a faceplate at 1 s over 100 ms samples costs a tenth of the writes), and
        every change when its interval is the sample period or shorter. Any other node is
        not written at all: a value callback answers a Read from the newest Snapshot
        (SourceTimestamp: that sample's time), so a value nobody watches costs nothing per
        sample. ``Health.Heartbeat`` and ``Health.Sample`` change every sample: a client
        always sees how fresh the view is.
        """
        server = self._srv()
        when = datetime.fromtimestamp(snap.wall_time or time.time(), UTC)
        aspace = server.iserver.aspace
        last, due, intervals = self._last, self._due, self.intervals
        intervals.refresh()
        if intervals.version != self._intervals_seen:  # a subscriber came, went or changed: due at once
            self._intervals_seen = intervals.version
            due.clear()
        now = snap.t
        written = 0
        if self._attvals is None:  # asyncua's per-attribute records: stable once the space is built
            self._attvals = [aspace[nodeid].attributes[ua.AttributeIds.Value] for nodeid, _ in self._pub]
        for (nodeid, get), attval in zip(self._pub, self._attvals):
            if not attval.datachange_callbacks:
                if attval.value_callback is None:  # not (or no longer) monitored: answer reads lazily
                    server.set_attribute_value_callback(nodeid, self._reader(get), ua.AttributeIds.Value)
                    last.pop(nodeid, None)
                    due.pop(nodeid, None)
                continue
            fresh = attval.value_callback is not None  # just monitored: it holds no written value yet
            if not fresh and now < due.get(nodeid, now):
                continue  # written less than its fastest subscriber's interval ago
            value, vtype, status = get(snap)
            key = (_comparable(value), status.value if status else 0)
            if last.get(nodeid) == key and not fresh:
                continue
            last[nodeid] = key
            interval = intervals.interval(nodeid)
            if interval > 0:
                due[nodeid] = now + interval - 1e-9  # a sample at exactly the interval is due
            await server.write_attribute_value(nodeid, _datavalue(value, vtype, status, when), ua.AttributeIds.Value)
            written += 1
        return written

    def _reader(self, get: _Getter) -> Callable[[ua.NodeId, ua.AttributeIds], ua.DataValue]:
        def read(nodeid: ua.NodeId, attr: ua.AttributeIds) -> ua.DataValue:
            snap = self.latest
            if snap is None:
                return ua.DataValue(StatusCode=ua.StatusCode(ua.UInt32(ua.StatusCodes.BadWaitingForInitialData)))
            value, vtype, status = get(snap)
            return _datavalue(value, vtype, status, datetime.fromtimestamp(snap.wall_time or time.time(), UTC))

        return read

    async def _publisher(self) -> None:
        while True:
            await self._event.wait()
            self._event.clear()
            snap = self.latest
            if snap is None:
                continue
            started = time.perf_counter()
            try:
                await self.publish(snap)
            except Exception:  # a publishing bug must not end the face silently
                log.exception("face: publishing sample %d failed", snap.k)
            self.publish_seconds += time.perf_counter() - started
            self.published += 1
            self.published_k = snap.k

    # ------------------------------------------------------------ lifecycle

    async def start(self) -> int:
        server = await self._build()
        try:
            await server.start()
        except OSError as exc:
            raise ConfigError(f"face: cannot listen on {self.cfg.host}:{self.port}: {exc.strerror or exc}") from None
        encrypt_user_tokens(server.iserver.endpoints)
        assert server.bserver is not None
        self.port = server.bserver.port
        self._task = asyncio.create_task(self._publisher(), name="edge-face-publisher")
        log.info("face: serving %s (%s)", self.endpoint, ", ".join(str(s) for s in self.security))
        return self.port

    async def stop(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass
        server, self._server = self._server, None
        if server is not None:
            await server.stop()


def encrypt_user_tokens(endpoints: list[ua.EndpointDescription]) -> None:
    """On every secured endpoint, the UserName token policy encrypts the password with the
    endpoint's own policy.

    asyncua 2.1 advertises #None for it on SignAndEncrypt endpoints (the channel encrypts
    it), which tells a client that the password may travel in clear, and one that forces
    a #None channel would send it so. Called right after ``Server.start`` builds the
    endpoints: the same step of the event loop, before any connection is served (asyncio
    runs the accepting of a connection only after the starting task yields)."""
    for edp in endpoints:
        if edp.SecurityMode == ua.MessageSecurityMode.None_:
            continue
        for token in edp.UserIdentityTokens:
            if token.TokenType == ua.UserTokenType.UserName:
                token.SecurityPolicyUri = edp.SecurityPolicyUri


async def start_face(app: ControlSurface) -> FaceServer:
    """The face of ``app`` (its ``cfg.face``), listening and added to its observers."""
    from edge import __version__

    assert app.cfg.face is not None
    if app.cfg.face.audit_file is not None:
        app.operator.audit_file = Path(app.cfg.face.audit_file)
    face = FaceServer(app, app.cfg.face, version=__version__)
    await face.start()
    app.observers.add(face)
    return face
