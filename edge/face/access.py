"""Who may do what on the face: users, roles, and the two asyncua hooks that enforce them.

* ``Users`` (asyncua's UserManager): name + password checked against the salted hashes of
  the users file; without a file, anonymous sessions as viewers.
* ``Rules`` (asyncua's PermissionRuleset, asked for every request): per node of a Write
  and per method of a Call, the user's role against the node's; beyond it the request is
  refused with BadUserAccessDenied, and each refused node is audited.
* ``Attributes`` (asyncua's AttributeService): a client's write goes to the face
  (``client_write``: a command for the inbox, or a refusal decided at write time), the
  server's own writes (the publisher, as asyncua's Admin) pass through.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Protocol

from asyncua import ua
from asyncua.crypto.permission_rules import PermissionRuleset, User, UserRole
from asyncua.server.address_space import AttributeService
from asyncua.server.user_managers import UserManager
from asyncua.ua.ua_binary import struct_from_binary

from edge.face.users import ROLES, read_users, verify_password

log = logging.getLogger("edge.face")


def _nid(identifier: str | int, ns: int = 0) -> ua.NodeId:
    return ua.NodeId(identifier, ns)  # type: ignore[arg-type]


class FaceWrites(Protocol):
    """What the hooks need of the face (edge.face.server.FaceServer)."""

    writes: dict[ua.NodeId, WriteSpec]
    caller: str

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


class Users(UserManager):
    """Name + password against the hash file; without a file, anonymous viewers only."""

    def __init__(self, users_file: str | None) -> None:
        self.users = read_users(users_file) if users_file is not None else None

    def get_user(
        self, iserver: Any, username: str | None = None, password: str | None = None, certificate: Any = None
    ) -> User | None:
        if self.users is None:
            return FaceUser(role=UserRole.User, name="anonymous", face_role="viewer")
        entry = self.users.get(username or "")
        if entry is None or password is None or not verify_password(password, entry.hash):
            log.warning("face: login refused for user %r", username)
            return None
        return FaceUser(role=UserRole.User, name=entry.name, face_role=entry.role)


def _role_of(user: User | None) -> str | None:
    if user is None:
        return None
    if user.role is UserRole.Admin:
        return "engineer"
    return getattr(user, "face_role", None)


def _allows(role: str | None, needed: str) -> bool:
    return role is not None and ROLES.index(role) >= ROLES.index(needed)


class Rules(PermissionRuleset):
    """asyncua's per-request hook, deciding per node: a Write to a node beyond the user's
    role, or a Call of a method beyond it, is refused (BadUserAccessDenied) and audited."""

    def __init__(self, face: FaceWrites) -> None:
        self.face = face

    def check_validity(self, user: User, action_type_id: ua.NodeId, body: Any) -> bool:
        role = _role_of(user)
        if role is None:
            return False
        if action_type_id == _nid(ua.ObjectIds.WriteRequest_Encoding_DefaultBinary):
            ok = True
            params = struct_from_binary(ua.WriteParameters, body.copy())  # asyncua decodes the original later
            for wv in params.NodesToWrite:
                spec = self.face.writes.get(wv.NodeId)
                needed = spec.role if spec is not None else "engineer"
                if not _allows(role, needed):
                    ok = False
                    self.face.audit_refusal(user, spec, wv, f"BadUserAccessDenied: {role} may not write this")
            return ok
        if action_type_id == _nid(ua.ObjectIds.CallRequest_Encoding_DefaultBinary):
            if not _allows(role, "engineer"):
                for call in struct_from_binary(ua.CallParameters, body.copy()).MethodsToCall:
                    self.face.audit_call(user, call.MethodId, False, f"BadUserAccessDenied: {role} may not call this")
                return False
            self.face.caller = user.name or "-"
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
