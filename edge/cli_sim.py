"""``edge sim serve``: serve the simulated plant over a field protocol (Modbus TCP).

The plant comes from a configuration that uses the in-process ``simulator`` driver
(e.g. config/woodberry-sim.yaml): its sample period, plant model and scenario, so the
plant behind Modbus is exactly the one the simulator driver runs. The server binds a
loopback address only; anything else is refused before a socket is opened.

It runs until SIGINT / SIGTERM, until the configured duration has been simulated, or
until no request arrived for ``--idle-exit`` seconds: never unbounded. After the duration
a lockstep server exits ``--linger`` seconds after its last sample (the controller's last
write and its shutdown write come within milliseconds; a later controller's requests do
not keep a plant alive that will never advance again: it finds no server and says so);
a real-time server exits once its client has been quiet for ``--linger`` seconds.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
from typing import Any

from edge.cli_args import duration as duration_arg
from edge.cli_args import int_in_range, number
from edge.cli_serve import stop_on_signals, wait_until_done
from edge.cli_sim_can import add_can_arguments, cmd_serve_can
from edge.errors import ConfigError

PROTOCOLS = ("modbus", "opcua", "can")


_port = int_in_range(0, 65535, "port", " (0: any free port)")
_positive = number(0.0, inclusive=False)
_device_id = int_in_range(0, 255, "device id")
_duration = duration_arg


def add_sim_commands(subparsers: Any) -> None:
    """Add ``sim serve`` to the ``edge`` command's subparsers."""
    sim = subparsers.add_parser("sim", help="serve the simulated plant over a field protocol")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True)
    serve = sim_sub.add_parser("serve", help="serve a simulator config's plant (e.g. over Modbus TCP on 127.0.0.1)")
    serve.add_argument("--protocol", required=True, choices=PROTOCOLS)
    serve.add_argument("--config", required=True, help="a config with a `simulator` driver (plant + scenario)")
    serve.add_argument("--port", type=_port, default=5020, help="TCP port (default 5020; 0: any free port)")
    serve.add_argument("--host", default="127.0.0.1", help="loopback address to bind (only loopback is accepted)")
    serve.add_argument(
        "--lockstep",
        action="store_true",
        help="advance one sample each time the client has written all outputs (deterministic)",
    )
    serve.add_argument(
        "--speed", type=_positive, default=1.0, help="real-time mode: simulated seconds per wall second (default 1)"
    )
    serve.add_argument("--device-id", type=_device_id, default=1, help="Modbus unit id served (default 1)")
    serve.add_argument("--dtype", choices=("float32", "float64"), default="float32", help="register data type")
    serve.add_argument("--driver", help="which simulator driver of the config to serve (if it has several)")
    serve.add_argument(
        "--writer",
        metavar="HOST[:PORT]",
        help="modbus: the one client address allowed to write the outputs (default in lockstep: the first writer)",
    )
    serve.add_argument("--duration", type=_duration, help="simulated time to serve (default: the config's)")
    serve.add_argument(
        "--linger",
        type=_positive,
        default=2.0,
        help="after the duration: lockstep: exit this many seconds after the last sample, whatever the clients do "
        "(default 2); real time: exit once the client has been quiet this many seconds",
    )
    serve.add_argument(
        "--idle-exit",
        type=_positive,
        default=600.0,
        help="exit when no request arrived for this many seconds (default 600)",
    )
    from edge.cli_sim_opcua import add_opcua_arguments

    add_can_arguments(serve)
    add_opcua_arguments(serve)
    serve.set_defaults(handler=cmd_sim_serve)


def build_server(args: argparse.Namespace) -> Any:
    """The PlantModbusServer described by the arguments and the config (not started)."""
    from drivers.simulator import SimulatorOptions
    from edge.config import driver_options, load_config
    from sim.modbus_server import PlantModbusServer, check_loopback

    check_loopback(args.host)  # refuse early, before reading anything else
    cfg = load_config(args.config)
    sims = [name for name, d in cfg.drivers.items() if d.type == "simulator"]
    if args.driver is not None:
        if args.driver not in sims:
            raise ConfigError(
                f"{args.config}: no simulator driver named {args.driver!r} (have: {', '.join(sims) or 'none'})"
            )
        sims = [args.driver]
    if not sims:
        raise ConfigError(f"{args.config}: no driver of type 'simulator' to serve; use e.g. config/woodberry-sim.yaml")
    if len(sims) > 1:
        raise ConfigError(f"{args.config}: several simulator drivers ({', '.join(sims)}); choose one with --driver")
    opts = driver_options(cfg)[sims[0]]
    assert isinstance(opts, SimulatorOptions)
    if opts.faults:
        print(
            "note: the simulator's `faults` are not served over Modbus (stop the server to test outages)",
            file=sys.stderr,
        )
    duration = args.duration if args.duration is not None else cfg.run.duration
    max_samples = None if duration is None else max(1, int(math.ceil(duration / cfg.sample_period - 1e-9)))
    if args.protocol == "opcua":
        from edge.cli_sim_opcua import build_opcua_server

        return build_opcua_server(args, opts, cfg.sample_period, max_samples)
    return PlantModbusServer(
        opts.plant,
        opts.scenario_spec(),
        cfg.sample_period,
        setpoints=opts.setpoints,
        step=opts.step,
        host=args.host,
        port=args.port,
        device_id=args.device_id,
        lockstep=args.lockstep,
        speed=args.speed,
        dtype=args.dtype,
        max_samples=max_samples,
        writer=args.writer,
    )


async def _serve(server: Any, args: argparse.Namespace) -> int:
    with stop_on_signals() as stop:
        try:
            port = await server.start()
            if args.protocol == "opcua":
                from edge.cli_sim_opcua import banner

                print(banner(server), flush=True)
            else:
                mode = "lockstep" if server.lockstep else f"real time x{server.speed:g}"
                print(
                    f"serving plant over Modbus TCP on {server.host}:{port} (device {server.device_id}, {mode}, "
                    f"{server.period / 60:g} min sample, {server.max_samples or 'unlimited'} samples)"
                )
                print(server.map.describe(), flush=True)
            reason = await wait_until_done(
                stop,
                lambda: server.last_request,
                lambda: server.finished,
                args.linger,
                args.idle_exit,
                lockstep=server.lockstep,
            )
        finally:
            await server.close()
    print(
        f"server exit ({reason}): {server.k} samples served, plant time {server.time / 60:g} min, "
        f"{len(server.writes)} output writes, {server.rejected_writes} refused"
        + (f"; {server.late_reads} reads after the scenario refused" if getattr(server, "late_reads", 0) else ""),
        flush=True,
    )
    return 0


def cmd_sim_serve(args: argparse.Namespace) -> int:
    """Handler of ``edge sim serve``; returns the exit code (errors raise EdgeError)."""
    if args.protocol == "can":
        return cmd_serve_can(args)
    server = build_server(args)
    return asyncio.run(_serve(server, args))
