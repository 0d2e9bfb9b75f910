"""``edge sim serve --protocol can``: the simulated plant as a CAN node (``sim.can_node``).

The plant and scenario come from a simulator configuration, as for Modbus; the frames
from the database (default config/woodberry.dbc). With the default ``--interface
virtual`` the node runs the python-can-remote bridge on ``--host``:``--port`` (loopback
only), so a controller in another process uses ``interface: remote``; with
``--interface socketcan --channel vcan0`` (or a real adapter) it sits on that bus.
"""

from __future__ import annotations

import argparse
import asyncio
import math
from typing import Any

from edge.cli_serve import stop_on_signals, wait_until_done
from edge.errors import ConfigError


def add_can_arguments(serve: Any) -> None:
    """The CAN-only options of ``edge sim serve``."""
    serve.add_argument("--database", default="config/woodberry.dbc", help="CAN: the signal database (DBC, KCD, ...)")
    serve.add_argument("--node", default="Plant", help="CAN: the database node the plant plays (default Plant)")
    serve.add_argument(
        "--interface",
        default="virtual",
        help="CAN: python-can interface (default virtual, bridged to other processes on --host:--port)",
    )
    serve.add_argument("--channel", help="CAN: python-can channel (e.g. vcan0 for socketcan)")
    serve.add_argument("--record", help="CAN: write the bus traffic to this file (.blf, .asc, .log, .csv, .trc)")


def build_can_node(args: argparse.Namespace) -> Any:
    """The PlantCanNode described by the arguments and the config (not started)."""
    from drivers.simulator import SimulatorOptions
    from edge.config import driver_options, load_config
    from sim.can_node import PlantCanNode, check_loopback_host
    from sim.plant_host import PlantHost

    check_loopback_host(args.host)
    cfg = load_config(args.config)
    sims = [name for name, d in cfg.drivers.items() if d.type == "simulator"]
    if args.driver is not None:
        if args.driver not in sims:
            raise ConfigError(
                f"{args.config}: no simulator driver named {args.driver!r} (have: {', '.join(sims) or 'none'})"
            )
        sims = [args.driver]
    if len(sims) != 1:
        raise ConfigError(
            f"{args.config}: needs exactly one simulator driver to serve (has: {', '.join(sims) or 'none'}); "
            "use e.g. config/woodberry-sim.yaml, or --driver"
        )
    opts = driver_options(cfg)[sims[0]]
    assert isinstance(opts, SimulatorOptions)
    duration = args.duration if args.duration is not None else cfg.run.duration
    max_samples = None if duration is None else max(1, int(math.ceil(duration / cfg.sample_period - 1e-9)))
    host = PlantHost(
        opts.plant,
        opts.scenario_spec(),
        cfg.sample_period,
        setpoints=opts.setpoints,
        step=opts.step,
        max_samples=max_samples,
    )
    bridge = (args.host, args.port) if args.interface == "virtual" else None
    return PlantCanNode(
        host,
        args.database,
        node=args.node,
        interface=args.interface,
        channel=args.channel,
        bridge=bridge,
        lockstep=args.lockstep,
        speed=args.speed,
        record=args.record,
    )


async def serve_can(args: argparse.Namespace) -> int:
    from sim.can_node import describe

    node = build_can_node(args)
    with stop_on_signals() as stop:
        try:
            await node.start()
            mode = "lockstep" if node.lockstep else f"real time x{node.speed:g}"
            where = f"bridge {node.url} (python-can-remote)" if node.url else f"{node.interface} {node.channel}"
            print(describe(node))
            print(
                f"ready: plant CAN node {node.node!r} on {where}, {mode}, {node.host.period / 60:g} min sample, "
                f"{node.host.max_samples or 'unlimited'} samples"
                + (f", recording {args.record}" if args.record else ""),
                flush=True,
            )
            reason = await wait_until_done(
                stop,
                lambda: node.last_command,
                lambda: node.finished,
                args.linger,
                args.idle_exit,
                "command",
                lockstep=node.lockstep is not None,
            )
        finally:
            await node.close()
    print(
        f"node exit ({reason}): {node.k} samples, plant time {node.host.time / 60:g} min, "
        f"{node.commands} commands, {node.rejected} refused, {node.frames_sent} frames sent",
        flush=True,
    )
    return 0


def cmd_serve_can(args: argparse.Namespace) -> int:
    return asyncio.run(serve_can(args))
