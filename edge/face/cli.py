"""``edge face adduser FILE NAME --role ROLE``: add or replace a user of the face.

The password is read from a prompt (twice) or, when stdin is not a terminal, from its
first line; it is stored as a salted scrypt hash (edge.face.users), never in the YAML.
"""

from __future__ import annotations

import argparse
import getpass
import sys
from pathlib import Path
from typing import Any

from edge.errors import ConfigError
from edge.face.users import ROLES, add_user


def add_face_commands(subparsers: Any) -> None:
    face = subparsers.add_parser("face", help="the controller's OPC UA server face (users)")
    face_sub = face.add_subparsers(dest="face_command", required=True)
    add = face_sub.add_parser("adduser", help="add or replace a user (password from a prompt or stdin)")
    add.add_argument("file", type=Path, help="users file (face.users_file)")
    add.add_argument("name")
    add.add_argument("--role", choices=ROLES, required=True)
    add.set_defaults(handler=cmd_face_adduser)


def _password() -> str:
    if not sys.stdin.isatty():
        return sys.stdin.readline().rstrip("\r\n")
    first = getpass.getpass("password: ")
    if getpass.getpass("again: ") != first:
        raise ConfigError("the passwords differ")
    return first


def cmd_face_adduser(args: argparse.Namespace) -> int:
    add_user(args.file, args.name, args.role, _password())
    print(f"{args.file}: user {args.name} ({args.role})")
    return 0
