"""``edge certs create``: an OPC UA application instance certificate and its key.

asyncua's cert_gen makes a self-signed certificate with the application URI (and the
host name) in the subjectAltName, as OPC 10000-6 6.2.2 requires; it lands in the trust
list folder layout that the driver and other OPC UA stacks use (``pki/own/certs``,
``pki/own/private``), and the folders for trusted and rejected peers are created beside.
"""

from __future__ import annotations

import argparse
import socket
from pathlib import Path
from typing import Any

from edge.cli_args import int_in_range
from edge.errors import ConfigError

_days = int_in_range(1, 20 * 365, "days")


def add_certs_commands(subparsers: Any) -> None:
    certs = subparsers.add_parser("certs", help="OPC UA certificates (create the client certificate and trust list)")
    certs_sub = certs.add_subparsers(dest="certs_command", required=True)
    create = certs_sub.add_parser("create", help="create a self-signed application certificate and the pki folders")
    create.add_argument("--pki", type=Path, default=Path("pki"), help="trust list folder (default ./pki)")
    create.add_argument("--name", default="edge-controller", help="file name and common name (default edge-controller)")
    create.add_argument(
        "--uri", help="application URI (default urn:HOST:NAME); the driver reads it from the certificate"
    )
    create.add_argument("--host", help="host name in the subjectAltName (default this machine's)")
    create.add_argument("--days", type=_days, default=365, help="validity in days (default 365)")
    create.add_argument("--server", action="store_true", help="a server certificate (serverAuth as well)")
    create.add_argument("--force", action="store_true", help="replace an existing certificate and key")
    create.set_defaults(handler=cmd_certs_create)


def cmd_certs_create(args: argparse.Namespace) -> int:
    from drivers.opcua_security import Pki, create_certificate

    pki = Pki(args.pki)
    host = args.host or socket.gethostname()
    uri = args.uri or f"urn:{host}:{args.name}"
    if not uri.startswith("urn:") and "://" not in uri:
        raise ConfigError(f"--uri {uri!r}: an application URI looks like urn:host:name")
    pki.create()
    cert, key = pki.own_pair(args.name)
    if not create_certificate(
        cert, key, uri, common_name=args.name, server=args.server, host_name=host, days=args.days, overwrite=args.force
    ):
        raise ConfigError(f"{cert} and {key} exist already; --force replaces them")
    print(f"certificate {cert}\nprivate key {key}\napplication URI {uri}")
    print(
        f"next: copy {cert} to the server's trusted certificates folder, and the server's certificate to {pki.trusted}/"
    )
    return 0
