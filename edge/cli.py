"""The ``edge`` command: run, validate (and train, sim serve when available).

Exit codes: 0 success, 1 runtime failure (a driver that cannot connect), 2 bad input
(configuration, scenario, arguments), 130 interrupted before the run started.
Every user error is one clear message on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

from edge import __version__
from edge.cli_args import duration as duration_arg
from edge.cli_args import number
from edge.errors import ConfigError, EdgeError, ScenarioError
from edge.logs import add_logging_arguments, configured_logging, options_from_args

EXIT_OK, EXIT_RUNTIME, EXIT_USAGE = 0, 1, 2

#: top-level module -> the extra that installs it
_EXTRAS = {"pymodbus": "modbus", "asyncua": "opcua", "can": "can", "cantools": "can", "matplotlib": "plots"}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # argparse's default already exits 2; keep one line
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"edge: error: {message}\n")


_speed_arg = number(0.0, inclusive=True, what="speed")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="edge", description="Industrial edge controller: multi-loop PI + online neural control.")
    parser.add_argument("--version", action="version", version=f"edge {__version__}")
    add_logging_arguments(parser)  # --log-level, --log-format, --log-file, ... (edge/logs.py)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="run the controller")
    run.add_argument("config", help="YAML configuration file")
    run.add_argument("--duration", type=duration_arg, help="how long, e.g. '900 min' (default: from config)")
    run.add_argument(
        "--scenario",
        help="simulator scenario: servo[:LOOP[:SIZE]], regulatory, training[:SEED], "
        "servo-test:SEED, regulatory-test:SEED, csv:PATH, none",
    )
    run.add_argument(
        "--speed",
        type=_speed_arg,
        help="simulated clock speed-up (0: as fast as possible; 60: one simulated minute per second). Refused "
        "(exit 2, before any I/O) when the run is on the wall clock: it talks to a device in real time, and a "
        "speed-up asked for there means the command is not doing what its user thinks",
    )
    run.add_argument("--out", help="output folder for trend.csv, trend.png, summary.json")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument(
        "--network",
        choices=["on", "frozen", "off"],
        help="neural controller: learning, acting without learning, or off (pure PI)",
    )
    run.add_argument(
        "--release",
        action="append",
        default=[],
        metavar="LOOP",
        help="start this loop from its initial_output if it cannot read its output back "
        "(instead of waiting in INIT; startup.without_readback: hold); repeatable",
    )

    val = sub.add_parser("validate", help="check a configuration file and report every problem with its line")
    val.add_argument("config")
    for hook in _extra_command_hooks():
        hook(sub)
    return parser


def _extra_command_hooks() -> list[Callable[[Any], None]]:
    """Subcommands from their own modules (plant servers, training, certificates), imported
    here so ``edge --help`` stays quick and each module stays small."""
    from edge.cli_certs import add_certs_commands
    from edge.cli_service import add_service_commands
    from edge.cli_sim import add_sim_commands
    from edge.cli_train import add_train_commands
    from edge.face.cli import add_face_commands

    return [add_sim_commands, add_train_commands, add_certs_commands, add_face_commands, add_service_commands]


def cmd_validate(args: argparse.Namespace) -> int:
    from edge.build import check_buildable
    from edge.config import load_config
    from edge.units import format_duration

    cfg = load_config(args.config)
    check_buildable(cfg)
    print(
        f"{args.config}: OK ({len(cfg.loops)} loops, {len(cfg.tags)} tags, {len(cfg.drivers)} driver(s), "
        f"sample period {format_duration(cfg.sample_period)})"
    )
    return EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    from edge.build import check_buildable
    from edge.config import load_config, speed_argument_error
    from edge.runtime import run_app
    from edge.units import format_duration

    cfg = load_config(args.config)
    check_buildable(cfg)  # the same located errors as `edge validate`, before anything starts
    speed_problem = speed_argument_error(cfg, args.speed)
    if speed_problem is not None:
        raise ConfigError(speed_problem)
    out_dir = args.out or cfg.run.out_dir
    progress = cfg.run.progress and not args.no_progress and sys.stderr.isatty()
    if args.network is not None and cfg.neural is None:
        raise ConfigError(f"{args.config}: --network given but the configuration has no 'neural' block")
    names = [loop.name for loop in cfg.loops]
    for loop in args.release:
        if loop not in names:
            raise ConfigError(f"{args.config}: --release {loop}: no such loop (loops: {', '.join(names)})")
    result = run_app(
        cfg,
        duration=args.duration,
        scenario=args.scenario,
        speed=args.speed,
        out_dir=out_dir,
        progress=progress,
        handle_signals=True,
        network=args.network,
        release=args.release,
    )
    print(
        f"{result.samples} samples at {format_duration(cfg.sample_period)}; overruns {result.stats.overruns}; "
        f"max lateness {result.stats.max_lateness * 1000:.1f} ms"
    )
    for name, value in result.ise.items():
        print(ise_line(name, value, result.ise_coverage()[name], cfg.tags[name].unit or "EU"))
    if result.network is not None:
        net = result.network
        print(
            f"network: {net['state']} ({net['reason']}); {net['updates']} weight updates, "
            f"{net['rollbacks']} rollbacks"
            + (f"; weights from {net['checkpoint']}" if net["loaded_checkpoint"] else "")
        )
    fs = {k: v for k, v in result.failsafe_samples.items() if v}
    if fs:
        print("fail-safe samples: " + ", ".join(f"{k}={v}" for k, v in fs.items()))
    print(f"trend: {out_dir}/trend.csv, {out_dir}/trend.png, {out_dir}/summary.json")
    if result.trend_error is not None:
        print(f"trend incomplete: {result.trend_error}")
    if result.never_connected:
        for name in result.never_connected:
            reason = result.drivers[name].get("last_error") or "no connection"
            print(f"edge: driver {name!r} never reached its device: {reason}", file=sys.stderr)
        return EXIT_RUNTIME
    return EXIT_OK


def ise_line(name: str, value: float, coverage: dict[str, Any], unit: str) -> str:
    """One summary line: the ISE, the samples it covers of those run, and, when it does not
    cover the whole run with the loop controlling, that it is no result of the scenario
    (a second run against a plant server that had already served its scenario once printed
    "ISE y1: 0.0054" over a plant that never moved, 93 of its 100 samples in fail-safe)."""
    good, of, failsafe = coverage["good"], coverage["of"], coverage["failsafe"]
    if good == 0:
        return f"ISE {name}: n/a (no sample with a good {name} and setpoint, of {of} run)"
    line = f"ISE {name}: {value:.4f}  ({unit}^2 min) over {good} of {of} samples"
    if failsafe:
        line += f", its loop in fail-safe for {failsafe}"
    if not coverage["complete"]:
        line += ": partial, not a result of the scenario"
    return line


COMMANDS = {"run": cmd_run, "validate": cmd_validate}


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = COMMANDS.get(args.command) or getattr(args, "handler", None)
    if handler is None:
        parser.error(f"unknown command {args.command!r}")
    try:
        with configured_logging(options_from_args(args)):
            return int(handler(args))
    except (ConfigError, ScenarioError) as exc:
        print(f"edge: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except EdgeError as exc:
        print(f"edge: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    except ModuleNotFoundError as exc:  # an optional protocol stack or plotting library
        extra = _EXTRAS.get((exc.name or "").split(".")[0], "all")
        print(
            f"edge: this needs {exc.name!r}, which is not installed: pip install 'edge-controller[{extra}]'",
            file=sys.stderr,
        )
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("edge: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
