"""The OPC UA part of ``edge sim serve --protocol opcua``: its options and its server.

Kept apart from edge/cli_sim.py so that command stays protocol-neutral; asyncua is
imported only when an OPC UA server is actually built.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from edge.errors import ConfigError

DEFAULT_SECURITY = "Basic256Sha256,SignAndEncrypt"  # drivers.opcua_security.DEFAULT_SECURITY, without asyncua


def add_opcua_arguments(serve: argparse.ArgumentParser) -> None:
    """The OPC UA options of ``edge sim serve``."""
    serve.add_argument(
        "--security",
        action="append",
        metavar="POLICY[,MODE]",
        help=f"OPC UA endpoint security, repeatable: Basic256Sha256, Aes128_Sha256_RsaOaep, Aes256_Sha256_RsaPss "
        f"with Sign or SignAndEncrypt, or none (default {DEFAULT_SECURITY}; insecure only when asked)",
    )
    serve.add_argument("--users", type=Path, metavar="FILE", help="OPC UA: name:password per line; no anonymous access")
    serve.add_argument(
        "--pki", type=Path, default=Path("pki-sim"), help="OPC UA: the server's certificate and trust list folder"
    )


def build_opcua_server(args: argparse.Namespace, opts: Any, sample_period: float, max_samples: int | None) -> Any:
    """The PlantOpcUaServer for the simulator options ``opts`` (not started)."""
    from drivers.opcua_security import parse_security
    from sim.opcua_server import PlantOpcUaServer, read_users_file

    try:
        security = [parse_security(s) for s in (args.security or [DEFAULT_SECURITY])]
    except ValueError as exc:
        raise ConfigError(f"--security: {exc}") from None
    users = read_users_file(args.users) if args.users is not None else None
    secure = any(not s.insecure for s in security)
    return PlantOpcUaServer(
        opts.plant,
        opts.scenario_spec(),
        sample_period,
        setpoints=opts.setpoints,
        step=opts.step,
        host=args.host,
        port=args.port,
        lockstep=args.lockstep,
        speed=args.speed,
        max_samples=max_samples,
        security=security,
        pki=args.pki if secure else None,
        users=users,
    )


def banner(server: Any) -> str:
    """What the console shows once the server listens."""
    mode = "lockstep" if server.lockstep else f"real time x{server.speed:g}"
    lines = [
        f"serving plant over OPC UA at {server.endpoint} ({mode}, {server.period / 60:g} min sample, "
        f"{server.max_samples or 'unlimited'} samples)",
        f"security: {', '.join(str(s) for s in server.security)}; users: "
        f"{'from file (no anonymous)' if server.users else 'anonymous'}",
    ]
    if server.pki is not None:
        cert = server.pki.own_pair("server")[0]
        lines.append(f"server certificate: {cert} (copy it to the client's pki/trusted/certs)")
        lines.append(
            f"client certificates: refused ones land in {server.pki.rejected}; move them to {server.pki.trusted}"
        )
    if any(s.insecure for s in server.security):
        lines.append("WARNING: security none offered: messages are neither signed nor encrypted")
    lines.append(server.describe())
    return "\n".join(lines)
