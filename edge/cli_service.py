"""``edge service unit CONFIG``: print a systemd unit that runs this configuration.

The unit goes to stdout (``> /etc/systemd/system/edge-controller.service``); what the
installer must still do (create the user, folders outside the working directory) goes to
stderr, so the redirected file holds the unit alone. docs/SERVICE.md walks through it.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any


def add_service_commands(subparsers: Any) -> None:
    service = subparsers.add_parser("service", help="run the controller as a systemd service")
    service_sub = service.add_subparsers(dest="service_command", required=True)
    unit = service_sub.add_parser("unit", help="print a systemd unit for a configuration (docs/SERVICE.md)")
    unit.add_argument("config", help="YAML configuration file (validated as `edge validate` does)")
    unit.add_argument("--user", default="edge", help="the service's system user (default edge; useradd --system)")
    unit.add_argument(
        "--working-directory",
        help="where the run's relative paths resolve and the only folder it writes: runs/, checkpoints, pki "
        "(default: the current directory)",
    )
    unit.set_defaults(handler=cmd_service_unit)


def cmd_service_unit(args: argparse.Namespace) -> int:
    from edge.service import render_unit, spec_for

    spec = spec_for(args.config, args.user, args.working_directory)
    sys.stdout.write(render_unit(spec))
    for note in spec.notes:
        print(f"edge: note: {note}", file=sys.stderr)
    return 0
