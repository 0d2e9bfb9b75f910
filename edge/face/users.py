"""The face's users: name, role and a salted scrypt hash per line, never a password.

File format (one user a line, ``#`` comments)::

    NAME:ROLE:scrypt$N$r$p$SALT_HEX$HASH_HEX

Roles (``ROLES``, each includes the one before): ``viewer`` reads; ``operator`` also
writes SP, MODE, the manual OUT, the network on/off and the DCS heartbeat; ``engineer``
also the tunings, learning on/off and the checkpoint method. ``edge face adduser FILE NAME --role R``
adds or replaces a user, the password read from a prompt or from stdin.
"""

from __future__ import annotations

import hashlib
import hmac
import os
from dataclasses import dataclass
from pathlib import Path

from edge.errors import ConfigError

ROLES = ("viewer", "operator", "engineer")
_N, _R, _P = 2**14, 8, 1  # scrypt cost: ~16 MB, tens of ms per check (a login, not a sample)


@dataclass(frozen=True)
class UserEntry:
    name: str
    role: str
    hash: str


def hash_password(password: str, *, salt: bytes | None = None) -> str:
    salt = salt if salt is not None else os.urandom(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, n=_N, r=_R, p=_P, dklen=32)
    return f"scrypt${_N}${_R}${_P}${salt.hex()}${digest.hex()}"


def verify_password(password: str, stored: str) -> bool:
    try:
        scheme, n, r, p, salt, digest = stored.split("$")
        if scheme != "scrypt":
            return False
        got = hashlib.scrypt(
            password.encode(), salt=bytes.fromhex(salt), n=int(n), r=int(r), p=int(p), dklen=len(digest) // 2
        )
    except (ValueError, MemoryError):
        return False
    return hmac.compare_digest(got.hex(), digest)


def read_users(path: str | Path) -> dict[str, UserEntry]:
    """The users file; ConfigError naming the line for anything malformed (a plain password included)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise ConfigError(f"cannot read users file {path}: {exc.strerror or exc}") from None
    users: dict[str, UserEntry] = {}
    for i, line in enumerate(lines, 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split(":")
        if len(parts) != 3 or not parts[0] or not parts[2].startswith("scrypt$") or parts[2].count("$") != 5:
            raise ConfigError(f"{path}:{i}: expected NAME:ROLE:scrypt$... (use 'edge face adduser')")
        if parts[1] not in ROLES:
            raise ConfigError(f"{path}:{i}: unknown role {parts[1]!r}; use one of {', '.join(ROLES)}")
        users[parts[0]] = UserEntry(parts[0], parts[1], parts[2])
    return users


def add_user(path: str | Path, name: str, role: str, password: str) -> None:
    """Add or replace ``name`` (the file is rewritten with mode 0600)."""
    if role not in ROLES:
        raise ConfigError(f"unknown role {role!r}; use one of {', '.join(ROLES)}")
    if not name or ":" in name or name != name.strip():
        raise ConfigError(f"user name {name!r}: non-empty, no ':' and no surrounding spaces")
    if not password:
        raise ConfigError("empty password")
    path = Path(path)
    users = read_users(path) if path.exists() else {}
    users[name] = UserEntry(name, role, hash_password(password))
    text = "# edge face users: NAME:ROLE:scrypt hash (edge face adduser)\n"
    text += "".join(f"{u.name}:{u.role}:{u.hash}\n" for u in users.values())
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.chmod(0o600)
    tmp.replace(path)
