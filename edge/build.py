"""Objects built from a validated configuration, the same way for every command.

``edge run``, ``edge train`` and ``edge validate`` build their PI loops, fail-safes and
drivers here, so one configuration gives the same controller in all three.
"""

from __future__ import annotations

from drivers import load_driver_class
from drivers.base import Driver
from edge.clock import Clock
from edge.config import AppConfig, driver_options, tag_bindings
from edge.controller import FailSafe, FailSafeAction, Startup, StartupPolicy
from edge.pid import PID, Mode, Tunings


def build_pids(cfg: AppConfig) -> list[PID]:
    """One ISA PID per loop with every tuning, limit and option of the configuration."""
    pids = []
    for loop in cfg.loops:
        lo, hi = cfg.loop_out_limits(loop)
        pids.append(
            PID(
                Tunings(loop.kc, loop.ti, loop.td),
                cfg.sample_period,
                out_min=lo,
                out_max=hi,
                rate_limit=loop.rate_limit,
                setpoint_weight=loop.setpoint_weight,
                derivative_filter=loop.derivative_filter,
                tracking_time=loop.tracking_time,
                anti_windup=loop.anti_windup,
                initial_output=loop.initial_output,
                mode=Mode.MAN if loop.mode == "MAN" else Mode.AUTO,
            )
        )
    return pids


def build_failsafes(cfg: AppConfig) -> list[FailSafe]:
    return [FailSafe(FailSafeAction(loop.failsafe.action), loop.failsafe.value or 0.0) for loop in cfg.loops]


def build_startup(cfg: AppConfig) -> list[Startup]:
    """Each loop's start rule: its ``startup.without_readback`` policy, and its output tag's
    readback tolerance (a held value this close to the PID's output counts as equal)."""
    return [Startup(StartupPolicy(loop.startup.without_readback), cfg.tags[loop.out].tolerance()) for loop in cfg.loops]


def build_drivers(cfg: AppConfig, clock: Clock, scenario: str | None = None) -> dict[str, Driver]:
    """Instantiate and configure every driver (no I/O); ``scenario`` overrides the
    scenario of drivers whose process advances with the clock (simulators)."""
    options = driver_options(cfg)
    drivers: dict[str, Driver] = {}
    for name, dcfg in cfg.drivers.items():
        cls = load_driver_class(dcfg.type)
        opts = options[name]
        if scenario is not None and cls.capabilities.advances_with_clock and "scenario" in type(opts).model_fields:
            opts = opts.model_copy(update={"scenario": scenario})
        driver = cls(name, opts, tag_bindings(cfg, name), clock, cfg.sample_period)
        driver.configure()
        drivers[name] = driver
    return drivers


def check_buildable(cfg: AppConfig) -> None:
    """Build what parsing did not, as ``edge run`` will: every driver's configure step
    and the PI loops (parsing already built the neural controller: ``_check_neural``).
    Raises ConfigError with every problem located ``FILE:LINE: key.path: message``."""
    from edge.clock import SimClock
    from edge.errors import ConfigError, EdgeError

    problems: list[str] = []
    clock = SimClock()
    options = driver_options(cfg)
    for name, dcfg in cfg.drivers.items():
        cls = load_driver_class(dcfg.type)
        try:
            cls(name, options[name], tag_bindings(cfg, name), clock, cfg.sample_period).configure()
        except (EdgeError, ValueError) as exc:
            problems.append(cfg.locate(("drivers", name, "options"), str(exc)))
    try:
        build_pids(cfg)
    except ValueError as exc:
        problems.append(cfg.locate(("loops",), str(exc)))
    if problems:
        head = "configuration error:" if len(problems) == 1 else f"{len(problems)} configuration error(s):"
        raise ConfigError("\n".join([head, *problems]))
