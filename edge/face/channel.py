"""Which secure channels the face serves sessions on, and what a login attempt came over.

asyncua 2.1 opens every connection on a built-in SecurityPolicy#None channel and keeps it
when a client asks for #None, whatever the server's configured policies (``SecureConnection.
select_policy`` falls back to it). That channel carries no permission ruleset, so the
face's role rules (edge.face.access.Rules) are never asked there, and asyncua serves
CreateSession / ActivateSession / Read / Write on it. No public asyncua API sees the
channel of a request before a session exists (the UserManager gets no channel, the
permission ruleset is not asked for the session services, the certificate validator only
when the client sends a certificate), so the face installs one narrow hook: a wrapper of
``asyncua.server.uaprocessor.UaProcessor.process_message`` (the per-request entry of every
connection) that acts only for the servers registered here (``ChannelGate.attach``) and
leaves every other asyncua server of the process alone. For a registered face:

* a channel whose (policy, mode) is not among the face's configured ones serves discovery
  only (GetEndpoints, FindServers, CloseSecureChannel), as open62541's
  ``securityPolicyNoneDiscoveryOnly``: anything else, CreateSession and ActivateSession
  included, is answered BadSecurityPolicyRejected and never reaches asyncua; a session
  attempt there is audited;
* RegisterServer / RegisterServer2 are refused on every channel (BadServiceUnsupported):
  the face is no discovery server, and asyncua would let anyone add servers to its
  FindServers answer without a session;
* every forwarded request runs with its session's user in ``current_user`` (asyncua passes
  no user to a method callback: the face's SaveCheckpoint checks the caller's role with it);
* an ActivateSession on a served channel runs with its ``LoginAttempt`` (client address,
  channel policy, token type, user name) in a context variable, so the face's user manager
  can audit a refused login with where it came from; an identity token of a type the face
  does not offer is audited here (asyncua then refuses it, BadIdentityTokenRejected).

tests/test_face_security.py pins what this relies on: a plain asyncua server, secure
policies only, still creates a session on a #None channel (the reason for the hook), and
through the face the same client is refused.
"""

from __future__ import annotations

import logging
import weakref
from collections.abc import Awaitable, Callable
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Any

from asyncua import ua
from asyncua.server import uaprocessor
from asyncua.ua.ua_binary import nodeid_from_binary, struct_from_binary

log = logging.getLogger("edge.face")


def _typeid(identifier: int) -> ua.NodeId:
    return ua.NodeId(identifier)  # type: ignore[arg-type]


DISCOVERY = frozenset(
    _typeid(i)
    for i in (
        ua.ObjectIds.GetEndpointsRequest_Encoding_DefaultBinary,
        ua.ObjectIds.FindServersRequest_Encoding_DefaultBinary,
        ua.ObjectIds.CloseSecureChannelRequest_Encoding_DefaultBinary,
    )
)
REGISTER_SERVER = frozenset(
    _typeid(i)
    for i in (
        ua.ObjectIds.RegisterServerRequest_Encoding_DefaultBinary,
        ua.ObjectIds.RegisterServer2Request_Encoding_DefaultBinary,
    )
)
CREATE_SESSION = _typeid(ua.ObjectIds.CreateSessionRequest_Encoding_DefaultBinary)
ACTIVATE_SESSION = _typeid(ua.ObjectIds.ActivateSessionRequest_Encoding_DefaultBinary)

Channel = tuple[str, ua.MessageSecurityMode]  # (security policy URI, mode)


@dataclass(frozen=True)
class LoginAttempt:
    """Where a session request came from: for the audit of a refused login."""

    client: str  # "host:port" of the peer
    channel: str  # "Basic256Sha256 SignAndEncrypt", "None"
    token: str  # the identity token's type: UserName, Anonymous, X509, ...
    user: str | None  # the user name of a UserName token


#: the ActivateSession being processed in this task (asyncua runs a connection's requests in one task)
current_login: ContextVar[LoginAttempt | None] = ContextVar("edge_face_login", default=None)

#: the session's user of the request being processed in this task: the face's method handler
#: (asyncua passes no user to a method) checks the caller's role with it; None outside a request
current_user: ContextVar[Any] = ContextVar("edge_face_user", default=None)

Refused = Callable[[LoginAttempt, str], None]  # (attempt, reason): the face audits it


def channel_name(uri: str, mode: ua.MessageSecurityMode) -> str:
    """How the audit names a channel: 'Basic256Sha256 SignAndEncrypt', or 'None' (no security)."""
    policy = uri.rsplit("#", 1)[-1]
    if mode == ua.MessageSecurityMode.None_:
        return "None" if policy == "None" else f"{policy} None"
    return f"{policy} {mode.name}"


def _service(typeid: ua.NodeId) -> str:
    """'CreateSessionRequest' for a request's encoding NodeId (for the log)."""
    ident = typeid.Identifier
    name = ua.ObjectIdNames.get(ident, "") if typeid.NamespaceIndex == 0 and isinstance(ident, int) else ""
    return name.removesuffix("_Encoding_DefaultBinary") or str(typeid)


def _peer(processor: Any) -> str:
    name = processor.name
    return f"{name[0]}:{name[1]}" if isinstance(name, tuple) and len(name) >= 2 else str(name)


def _token_type(token: Any) -> tuple[str, str | None]:
    """The identity token's type name (as the audit shows it) and its user name, if any."""
    if isinstance(token, ua.ExtensionObject) and token.TypeId == _typeid(ua.ObjectIds.Null):
        return "Anonymous", None  # a null token is anonymous (Part 4, 5.6.3), as asyncua reads it
    name = type(token).__name__.removesuffix("IdentityToken")
    return name, getattr(token, "UserName", None)


class ChannelGate:
    """The face's rules per secure channel (see the module docstring), for one asyncua server."""

    def __init__(self, served: set[Channel], tokens: tuple[type, ...], refused: Refused) -> None:
        self.served = served
        self.tokens = tokens
        self.refused = refused

    def attach(self, iserver: Any) -> None:
        """Apply to every connection of this asyncua InternalServer (before it listens)."""
        _install()
        _GATES[iserver] = self

    async def process(
        self, processor: Any, seqhdr: Any, body: Any, forward: Callable[[Any, Any, Any], Awaitable[Any]]
    ) -> Any:
        """One request of one connection: answered here (refused) or forwarded to asyncua."""
        buf = body.copy()
        typeid = nodeid_from_binary(buf)
        header = struct_from_binary(ua.RequestHeader, buf)
        policy = processor._connection.security_policy  # the channel's policy: no public accessor
        channel = channel_name(policy.URI, policy.Mode)
        if (policy.URI, policy.Mode) not in self.served and typeid not in DISCOVERY:
            if typeid in (CREATE_SESSION, ACTIVATE_SESSION):
                attempt = self._attempt(processor, channel, typeid, buf)
                self.refused(attempt, f"BadSecurityPolicyRejected: {channel} channel serves discovery only")
            log.warning(
                "face: %s from %s on a %s channel refused: discovery only", _service(typeid), _peer(processor), channel
            )
            return self._fault(processor, seqhdr, header, ua.StatusCodes.BadSecurityPolicyRejected)
        if typeid in REGISTER_SERVER:
            return self._fault(processor, seqhdr, header, ua.StatusCodes.BadServiceUnsupported)
        session = processor.session
        user_mark = current_user.set(session.user if session is not None else None)
        login_mark = None
        if typeid == ACTIVATE_SESSION:
            attempt = self._attempt(processor, channel, typeid, buf)
            if attempt.token not in {t.__name__.removesuffix("IdentityToken") for t in self.tokens}:
                self.refused(attempt, f"BadIdentityTokenRejected: the face does not accept {attempt.token} tokens")
            login_mark = current_login.set(attempt)
        try:
            return await forward(processor, seqhdr, body)
        finally:
            if login_mark is not None:
                current_login.reset(login_mark)
            current_user.reset(user_mark)

    @staticmethod
    def _attempt(processor: Any, channel: str, typeid: ua.NodeId, buf: Any) -> LoginAttempt:
        token, user = "-", None
        if typeid == ACTIVATE_SESSION:
            try:
                params = struct_from_binary(ua.ActivateSessionParameters, buf)
                token, user = _token_type(params.UserIdentityToken)
            except Exception:  # a malformed request: asyncua answers it; the audit says what is known
                token = "undecodable"
        return LoginAttempt(_peer(processor), channel, token, user)

    @staticmethod
    def _fault(processor: Any, seqhdr: Any, header: ua.RequestHeader, code: int) -> bool:
        response = ua.ServiceFault()
        response.ResponseHeader.ServiceResult = ua.StatusCode(ua.UInt32(code))
        processor.send_response(header.RequestHandle, seqhdr, response)
        return True  # keep the connection: the client may still ask for the endpoints


_GATES: weakref.WeakKeyDictionary[Any, ChannelGate] = weakref.WeakKeyDictionary()
_ORIGINAL = uaprocessor.UaProcessor.process_message


async def _gated(self: Any, seqhdr: Any, body: Any) -> Any:
    gate = _GATES.get(self.iserver)
    if gate is None:
        return await _ORIGINAL(self, seqhdr, body)
    return await gate.process(self, seqhdr, body, _ORIGINAL)


def _install() -> None:
    """Wrap asyncua's per-request entry once per process (idempotent)."""
    if uaprocessor.UaProcessor.process_message is not _gated:
        uaprocessor.UaProcessor.process_message = _gated  # type: ignore[method-assign]
