"""Who may do what on the face: users, roles, and the asyncua hooks that enforce them.

* ``Users`` (asyncua's UserManager): name + password checked against the salted hashes of
  the users file; without a file, anonymous sessions as viewers. A login on a channel
  without a client certificate (an insecure one) is refused unless the face serves
  ``none``; every refusal is audited (``Refused``) with where it came from
  (edge.face.channel.current_login).
* ``Rules`` (asyncua's PermissionRuleset, asked for every request on a channel of a
  configured policy): per node of a Write and per method of a Call, the user's role
  against the node's; beyond it the request is refused with BadUserAccessDenied, and each
  refused node is audited.
* ``Attributes`` (asyncua's AttributeService): a client's write goes to the face
  (``client_write``: the role checked again, then a command for the inbox or a refusal
  decided at write time), the server's own writes (the publisher, as asyncua's Admin)
  pass through.
* ``role_of`` / ``allows``: the one role rule, used by ``Rules`` and again by the face's
  own write and call handling, so a viewer never writes even where asyncua skipped the
  ruleset (its #None fallback channel has none: edge.face.channel).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from asyncua import ua
from asyncua.crypto.permission_rules import PermissionRuleset, User, UserRole
from asyncua.server.address_space import AttributeService
from asyncua.server.user_managers import UserManager
from asyncua.ua.ua_binary import struct_from_binary

from edge.face.channel import LoginAttempt, current_login
from edge.face.users import ROLES, read_users, verify_password

log = logging.getLogger("edge.face")


def _nid(identifier: str | int, ns: int = 0) -> ua.NodeId:
    return ua.NodeId(identifier, ns)  # type: ignore[arg-type]


class FaceWrites(Protocol):
    """What the hooks need of the face (edge.face.server.FaceServer)."""

    writes: dict[ua.NodeId, WriteSpec]

    def client_write(self, user: User, wv: ua.WriteValue) -> ua.StatusCode: ...

    def audit_refusal(self, user: User, spec: WriteSpec | None, wv: ua.WriteValue, why: str) -> None: ...

    def audit_call(self, user: User | None, method: ua.NodeId, ok: bool, why: str = "") -> None: ...


@dataclass
class FaceUser(User):
    """asyncua's User with the face's role (viewer / operator / engineer)."""

    face_role: str = "viewer"


@dataclass(frozen=True)
class WriteSpec:
    """A writable node: what it commands and the least role allowed to write it."""

    path: str
    kind: str  # setpoint | mode | output | network | learning | heartbeat
    target: str  # a loop name, or 'network' / 'dcs'
    role: str
    variant: ua.VariantType


Refused = Callable[[LoginAttempt, str], None]  # (where the login came from, why refused): audited


def _no_audit(attempt: LoginAttempt, reason: str) -> None:
    """Default of ``Users``: no audit (the warning in the log stands)."""


class Users(UserManager):
    """Name + password against the hash file; without a file, anonymous viewers only.

    ``insecure_ok``: the face serves ``none``. Otherwise a login whose channel carries no
    client certificate is refused: every configured (secure) channel has one, so only an
    insecure channel gets here without, should edge.face.channel ever let one through."""

    def __init__(self, users_file: str | None, *, insecure_ok: bool = False, refused: Refused = _no_audit) -> None:
        self.users = read_users(users_file) if users_file is not None else None
        self.insecure_ok = insecure_ok
        self.refused = refused

    def get_user(
        self, iserver: Any, username: str | None = None, password: str | None = None, certificate: Any = None
    ) -> User | None:
        why = self._refusal(username, password, certificate)
        if why is not None:
            self._refuse(username, why)
            return None
        if self.users is None:
            return FaceUser(role=UserRole.User, name="anonymous", face_role="viewer")
        entry = self.users[username or ""]
        return FaceUser(role=UserRole.User, name=entry.name, face_role=entry.role)

    def _refusal(self, username: str | None, password: str | None, certificate: Any) -> str | None:
        """Why this login is refused (BadUserAccessDenied to the client), None when it is not."""
        if certificate is None and not self.insecure_ok:
            return "no client certificate on the channel (an insecure channel)"
        if self.users is None:
            return None
        entry = self.users.get(username or "")
        if entry is None:
            return "unknown user"
        if password is None or not verify_password(password, entry.hash):
            return "wrong password"
        return None

    def _refuse(self, username: str | None, why: str) -> None:
        attempt = current_login.get() or LoginAttempt("-", "-", "UserName" if username else "Anonymous", username)
        if attempt.user is None and username:
            attempt = LoginAttempt(attempt.client, attempt.channel, attempt.token, username)
        log.warning("face: login refused for user %r from %s (%s): %s", username, attempt.client, attempt.channel, why)
        self.refused(attempt, f"BadUserAccessDenied: {why}")


def role_of(user: User | None) -> str | None:
    """The face role of a session's user: asyncua's Admin (the server itself) counts as engineer."""
    if user is None:
        return None
    if user.role is UserRole.Admin:
        return "engineer"
    role = getattr(user, "face_role", None)
    return role if role in ROLES else None


def allows(role: str | None, needed: str) -> bool:
    """Whether ``role`` includes ``needed`` (viewer < operator < engineer); no role allows nothing."""
    return role is not None and ROLES.index(role) >= ROLES.index(needed)


class Rules(PermissionRuleset):
    """asyncua's per-request hook, deciding per node: a Write to a node beyond the user's
    role, or a Call of a method beyond it, is refused (BadUserAccessDenied) and audited."""

    def __init__(self, face: FaceWrites) -> None:
        self.face = face

    def check_validity(self, user: User, action_type_id: ua.NodeId, body: Any) -> bool:
        role = role_of(user)
        if role is None:
            return False
        if action_type_id == _nid(ua.ObjectIds.WriteRequest_Encoding_DefaultBinary):
            ok = True
            params = struct_from_binary(ua.WriteParameters, body.copy())  # asyncua decodes the original later
            for wv in params.NodesToWrite:
                spec = self.face.writes.get(wv.NodeId)
                needed = spec.role if spec is not None else "engineer"
                if not allows(role, needed):
                    ok = False
                    self.face.audit_refusal(user, spec, wv, f"BadUserAccessDenied: {role} may not write this")
            return ok
        calling = action_type_id == _nid(ua.ObjectIds.CallRequest_Encoding_DefaultBinary)
        if calling and not allows(role, "engineer"):
            for call in struct_from_binary(ua.CallParameters, body.copy()).MethodsToCall:
                self.face.audit_call(user, call.MethodId, False, f"BadUserAccessDenied: {role} may not call this")
            return False
        return True


_ADMIN = User(role=UserRole.Admin)  # asyncua's default: the server's own writes


class Attributes(AttributeService):
    """Client writes to the face's nodes become commands; the server's own writes pass."""

    def __init__(self, aspace: Any, face: FaceWrites) -> None:
        super().__init__(aspace)
        self.face = face

    async def write(self, params: ua.WriteParameters, user: User = _ADMIN) -> list[ua.StatusCode]:
        if user.role is UserRole.Admin:
            return await super().write(params, user)
        return [self.face.client_write(user, wv) for wv in params.NodesToWrite]
