"""Builds a running controller from a validated configuration and runs it.

One sample (see docs/ARCHITECTURE.md): the scheduler wakes at the deadline, TagIO
reads every input tag from every driver (scaled, with quality), the runtime builds a
Frame (Y, R, next R, D and the operator's mode requests), the MultiLoopController
updates every loop (PID + optional network, fail-safe on bad inputs), TagIO writes
the outputs, and the trend gets a row. At the end (duration reached, or SIGINT /
SIGTERM) the configured safe outputs are written and the drivers closed.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import signal
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers import load_driver_class
from drivers.base import Driver, Reading
from drivers.simulator import SimulatorDriver
from edge.clock import Clock, SimClock, WallClock
from edge.config import AppConfig, driver_options, tag_bindings
from edge.controller import FailSafe, FailSafeAction, Frame, LoopState, MultiLoopController, NeuralAugment
from edge.errors import DriverError, EdgeError
from edge.io import TagIO
from edge.metrics import Metrics
from edge.pid import PID, Mode, Tunings
from edge.scheduler import Scheduler, SchedulerStats
from edge.trend import TrendRecorder

log = logging.getLogger("edge.runtime")

IN_PROCESS_DRIVERS = ("simulator",)


@dataclass
class RunResult:
    trend: dict[str, np.ndarray]
    ise: dict[str, float]
    stats: SchedulerStats
    samples: int
    out_dir: Path | None
    io_errors: dict[str, Any] = field(default_factory=dict)
    failsafe_samples: dict[str, int] = field(default_factory=dict)
    network: dict[str, Any] | None = None


def build_pids(cfg: AppConfig) -> list[PID]:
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


def build_drivers(cfg: AppConfig, clock: Clock, scenario: str | None = None) -> dict[str, Driver]:
    """Instantiate every driver; ``scenario`` overrides the simulator drivers' scenario."""
    options = driver_options(cfg)
    drivers: dict[str, Driver] = {}
    for name, dcfg in cfg.drivers.items():
        cls = load_driver_class(dcfg.type)
        opts = options[name]
        if scenario is not None and "scenario" in type(opts).model_fields:
            opts = opts.model_copy(update={"scenario": scenario})
        driver = cls(name, opts, tag_bindings(cfg, name), clock)
        driver.sample_period = cfg.sample_period
        drivers[name] = driver
    return drivers


def choose_clock(cfg: AppConfig, speed: float | None) -> Clock:
    mode = cfg.run.clock
    if mode == "auto":
        in_process = all(d.type in IN_PROCESS_DRIVERS for d in cfg.drivers.values())
        mode = "simulated" if in_process else "wall"
    if mode == "simulated":
        return SimClock(speed=speed if speed is not None else cfg.run.speed)
    return WallClock()


class NeuralWiring:
    """The neural controller's connections to the outside: operator tags, CLI switch,
    checkpoints. Operator tags act on *changes* (edge-triggered), so an automatic
    switch-off on a fault is not undone by a tag that merely stays at 1."""

    def __init__(self, cfg: AppConfig, network: str | None = None) -> None:
        from edge.neural.augment import NeuralController
        from edge.neural.checkpoint import load_checkpoint

        rt = cfg.neural_runtime()
        assert rt is not None
        self.rt = rt
        n_loops, n_dist = len(cfg.loops), len(cfg.disturbances)
        self.controller = NeuralController(cfg.neural_network(), n_loops, n_dist, cfg.sample_period)
        # online adaptation slower than training (docs/NEURAL.md: learning at the full
        # training rate during operation refits the network to the latest pattern)
        self.controller.eta_sample *= rt.learning_rate_scale
        self.fingerprint = self.controller.fingerprint
        self.loaded = False
        if rt.checkpoint is not None and Path(rt.checkpoint).exists():
            self.loaded = load_checkpoint(rt.checkpoint, self.controller, self.fingerprint)
            if self.loaded:
                log.info("neural weights loaded from %s", rt.checkpoint)
            else:
                # keep the file the operator may still want; the next save must not overwrite it
                kept = Path(f"{rt.checkpoint}.rejected")
                Path(rt.checkpoint).replace(kept)
                log.warning(
                    "checkpoint %s not used (see above); kept as %s, starting from fresh weights", rt.checkpoint, kept
                )
        elif rt.checkpoint is not None:
            log.info("no checkpoint at %s yet: starting from fresh weights", rt.checkpoint)
        if network == "off":
            self.controller.disable("command line")
        elif network == "frozen":
            self.controller.enable(learning=False, reason="command line")
        elif network == "on":
            self.controller.enable(learning=True, reason="command line")
        self._enable_last: bool | None = None
        self._learn_last: bool | None = None
        self._next_save: float | None = None

    def operator(self, readings: dict[str, Reading]) -> None:
        if self.rt.enable_tag is not None and readings[self.rt.enable_tag].usable:
            on = readings[self.rt.enable_tag].value >= 0.5
            if self._enable_last is not None and on != self._enable_last:
                if on:
                    self.controller.enable(learning=True, reason=f"tag {self.rt.enable_tag}")
                else:
                    self.controller.disable(reason=f"tag {self.rt.enable_tag}")
            self._enable_last = on
        if self.rt.learn_tag is not None and readings[self.rt.learn_tag].usable:
            learn = readings[self.rt.learn_tag].value >= 0.5
            if self._learn_last is not None and learn != self._learn_last:
                if learn:
                    self.controller.unfreeze(reason=f"tag {self.rt.learn_tag}")
                else:
                    self.controller.freeze(reason=f"tag {self.rt.learn_tag}")
            self._learn_last = learn

    def maybe_save(self, t: float, final: bool = False) -> None:
        if self.rt.checkpoint is None:
            return
        if self._next_save is None:
            self._next_save = t + self.rt.checkpoint_interval
        if not final and t < self._next_save:
            return
        from edge.neural.checkpoint import save_checkpoint

        try:
            save_checkpoint(self.rt.checkpoint, self.controller, self.fingerprint)
        except (OSError, EdgeError) as exc:  # a full disk must not stop the control loop
            log.error("could not save checkpoint %s: %s", self.rt.checkpoint, exc)
        else:
            log.info("checkpoint saved to %s", self.rt.checkpoint)
        self._next_save = t + self.rt.checkpoint_interval

    @property
    def state(self) -> str:
        return self.controller.status.state.value


class ControlApp:
    """The wiring of one run: drivers, tag I/O, controller, trend, and one sample's logic."""

    def __init__(
        self,
        cfg: AppConfig,
        clock: Clock,
        drivers: dict[str, Driver],
        neural: NeuralAugment | None = None,
        network: str | None = None,
    ) -> None:
        self.wiring: NeuralWiring | None = None
        if neural is None and cfg.neural is not None:
            self.wiring = NeuralWiring(cfg, network)
            neural = self.wiring.controller
        self.cfg = cfg
        self.clock = clock
        self.io = TagIO(cfg, drivers, clock)
        self.controller = MultiLoopController(build_pids(cfg), build_failsafes(cfg), neural)
        self.loops = cfg.loops
        n = len(self.loops)
        self.pv_names = [loop.pv for loop in self.loops]
        self.trend = TrendRecorder(
            [lp.name for lp in self.loops], self.pv_names, [lp.out for lp in self.loops], cfg.disturbances
        )
        self._manual = np.array([loop.mode == "MAN" for loop in self.loops])
        self._manual_out = np.full(n, math.nan)
        self._r_last = np.array([loop.sp if isinstance(loop.sp, float) else 0.0 for loop in self.loops])
        self._states: list[LoopState] = list(self.controller.states)
        self._sq = np.zeros(n)
        self._failsafe_samples = np.zeros(n, dtype=int)
        self._t0: float | None = None
        self.on_sample: Callable[[int], None] | None = None
        self.metrics: Metrics | None = None
        self.overruns = lambda: 0

    def _frame(self, readings: dict[str, Reading]) -> Frame:
        n = len(self.loops)
        y = np.zeros(n)
        y_good = np.zeros(n, dtype=bool)
        r = np.zeros(n)
        r_good = np.zeros(n, dtype=bool)
        r_next = np.zeros(n)
        for i, loop in enumerate(self.loops):
            pv = readings[loop.pv]
            y[i], y_good[i] = (pv.value, True) if pv.usable else (0.0, False)
            if isinstance(loop.sp, str):
                sp = readings[loop.sp]
                if sp.usable:
                    r[i], r_good[i] = sp.value, True
                    self._r_last[i] = sp.value
                else:
                    r[i] = self._r_last[i]
            else:
                r[i], r_good[i] = loop.sp, True
            r_next[i] = r[i]
            if loop.sp_next is not None and readings[loop.sp_next].usable:
                r_next[i] = readings[loop.sp_next].value
            if loop.mode_tag is not None:
                mode = readings[loop.mode_tag]
                if mode.usable:
                    self._manual[i] = mode.value < 0.5
            if loop.manual_tag is not None:
                man = readings[loop.manual_tag]
                self._manual_out[i] = man.value if man.usable else math.nan
        d_read = [readings[name] for name in self.cfg.disturbances]
        d = np.array([x.value if x.usable else 0.0 for x in d_read])
        d_good = all(x.usable for x in d_read)
        return Frame(
            y=y,
            r=r,
            r_next=r_next,
            d=d,
            y_good=y_good,
            r_good=r_good,
            d_good=d_good,
            manual=self._manual.copy(),
            manual_output=self._manual_out.copy(),
        )

    async def sample(self, k: int, deadline: float) -> None:
        if self._t0 is None:
            self._t0 = deadline
        readings = await self.io.read_inputs()
        frame = self._frame(readings)
        if self.wiring is not None:
            self.wiring.operator(readings)
        out = self.controller.update(frame)
        if self.wiring is not None:
            self.wiring.maybe_save(deadline)
        await self.io.write_outputs({loop.out: float(out.u[i]) for i, loop in enumerate(self.loops)})
        t_min = (deadline - self._t0) / 60.0
        for i, loop in enumerate(self.loops):
            if out.states[i] is not self._states[i]:
                level = logging.WARNING if out.states[i] is LoopState.FAILSAFE else logging.INFO
                log.log(
                    level,
                    "t=%.1f min loop %s: %s -> %s (pv %s %s)",
                    t_min,
                    loop.name,
                    self._states[i].value,
                    out.states[i].value,
                    loop.pv,
                    readings[loop.pv].quality.value,
                )
        self._states = list(out.states)
        good = frame.y_good & frame.r_good
        self._sq += np.where(good, (frame.r - frame.y) ** 2, 0.0)
        self._failsafe_samples += np.array([s is LoopState.FAILSAFE for s in out.states])
        row: list[object] = [t_min]
        for i, loop in enumerate(self.loops):
            pv = readings[loop.pv]
            row += [
                float(frame.r[i]),
                float(pv.value),
                float(out.u[i]),
                float(out.up[i]),
                float(out.ui[i]),
                float(out.ud[i]),
                float(out.un[i]),
                out.states[i].value,
                pv.quality.value,
            ]
        for name in self.cfg.disturbances:
            row += [float(readings[name].value), readings[name].quality.value]
        row.append(self.network_state(out.network_on))
        self.trend.add(row)
        if self.metrics is not None:
            self.metrics.record(
                readings,
                [
                    (
                        float(frame.r[i]),
                        float(readings[lp.pv].value),
                        float(out.u[i]),
                        float(out.un[i]),
                        out.states[i].value,
                    )
                    for i, lp in enumerate(self.loops)
                ],
                out.network_on,
                self.clock.now() - deadline,
                self.overruns(),
                self.io.stats.write_errors,
            )
        if self.on_sample is not None:
            self.on_sample(k)

    async def write_safe_outputs(self) -> None:
        """Shutdown: each loop writes its fail-safe output (hold: the last output)."""
        values = {}
        for pid, fs, loop in zip(self.controller.pids, self.controller.failsafes, self.loops):
            values[loop.out] = fs.output(pid.output)
        if not await self.io.write_outputs(values):
            log.error("could not write the safe outputs at shutdown")
        else:
            log.info("safe outputs written: %s", ", ".join(f"{k}={v:.4g}" for k, v in values.items()))

    def network_state(self, applied: bool) -> str:
        """NONE (no network configured), OFF, FROZEN or LEARNING, as the trend shows it."""
        if self.wiring is not None:
            return self.wiring.state
        if self.controller.neural is None:
            return "NONE"
        return "ON" if applied else "OFF"

    def ise(self) -> dict[str, float]:
        """ISE per controlled variable over good samples: sum e^2 * period, time in minutes."""
        dt_min = self.cfg.sample_period / 60.0
        return {pv: float(s * dt_min) for pv, s in zip(self.pv_names, self._sq)}


def resolve_duration(
    cfg: AppConfig, drivers: dict[str, Driver], duration: float | None, scenario: str | None = None
) -> float | None:
    """The run length: the CLI's duration; else, when a scenario was chosen on the command
    line, its length; else the config's duration; else the simulator scenario's length;
    else None (run until stopped)."""
    if duration is not None:
        return duration
    sim_length = next(
        (
            d.scenario.duration
            for d in drivers.values()
            if isinstance(d, SimulatorDriver) and d.scenario is not None and d.scenario.name != "none"
        ),
        None,
    )
    if scenario is not None and sim_length is not None:
        return sim_length
    if cfg.run.duration is not None:
        return cfg.run.duration
    return sim_length


async def run_async(
    cfg: AppConfig,
    *,
    duration: float | None = None,
    scenario: str | None = None,
    speed: float | None = None,
    out_dir: str | Path | None = None,
    clock: Clock | None = None,
    progress: bool = False,
    neural: NeuralAugment | None = None,
    stop: asyncio.Event | None = None,
    handle_signals: bool = False,
    network: str | None = None,
) -> RunResult:
    """Run until the duration is reached or ``stop`` is set. ``network`` ('on', 'frozen',
    'off') overrides the configured initial state of the neural controller."""
    clock = clock or choose_clock(cfg, speed)
    drivers = build_drivers(cfg, clock, scenario)
    app = ControlApp(cfg, clock, drivers, neural, network)
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    if handle_signals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
    try:
        try:
            await app.io.connect()
        except DriverError:
            await app.io.close()
            raise
        total = resolve_duration(cfg, drivers, duration, scenario)
        max_samples = None if total is None else max(1, int(math.ceil(total / cfg.sample_period - 1e-9)))
        scheduler = Scheduler(clock, cfg.sample_period, app.sample, max_samples=max_samples, stop=stop)
        app.overruns = lambda: scheduler.stats.overruns
        if cfg.run.metrics_port is not None:
            app.metrics = Metrics([lp.name for lp in cfg.loops])
            app.metrics_port = app.metrics.serve(cfg.run.metrics_host, cfg.run.metrics_port)
        bar = _progress(max_samples) if progress else None
        if bar is not None:
            task = bar.add_task("control", total=max_samples)
            app.on_sample = lambda k: bar.update(task, advance=1, description=_describe(app))
            bar.start()
        try:
            stats = await scheduler.run()
        finally:
            if bar is not None:
                bar.stop()
            await app.write_safe_outputs()
            await app.io.close()
            if app.wiring is not None:
                app.wiring.maybe_save(clock.now(), final=True)
            if app.metrics is not None:
                app.metrics.stop()
    finally:
        if handle_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
    result = RunResult(
        trend=app.trend.as_arrays(),
        ise=app.ise(),
        stats=stats,
        samples=stats.samples,
        out_dir=Path(out_dir) if out_dir is not None else None,
        io_errors={
            "read_errors": app.io.stats.read_errors,
            "write_errors": app.io.stats.write_errors,
            "refused_writes": app.io.stats.refused_writes,
            "bad_reads": dict(app.io.stats.bad_reads),
        },
        failsafe_samples={lp.name: int(n) for lp, n in zip(cfg.loops, app._failsafe_samples)},
        network=_network_summary(app),
    )
    if out_dir is not None:
        _write_outputs(app, result, Path(out_dir))
    return result


def _network_summary(app: ControlApp) -> dict[str, Any] | None:
    if app.wiring is None:
        return None
    st = app.wiring.controller.status
    return {
        "state": st.state.value,
        "reason": st.reason,
        "updates": st.updates,
        "rollbacks": st.rollbacks,
        "checkpoint": app.wiring.rt.checkpoint,
        "loaded_checkpoint": app.wiring.loaded,
    }


def _describe(app: ControlApp) -> str:
    ise = app.ise()
    return "ISE " + " ".join(f"{k}={v:.3g}" for k, v in ise.items())


def _progress(total: int | None):  # type: ignore[no-untyped-def]
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), transient=True
    )


def _write_outputs(app: ControlApp, result: RunResult, out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    app.trend.write_csv(out_dir / "trend.csv")
    summary = {
        "source": app.cfg.source,
        "samples": result.samples,
        "sample_period_s": app.cfg.sample_period,
        "ise": result.ise,
        "ise_units": "EU^2 min",
        "overruns": result.stats.overruns,
        "skipped_samples": result.stats.skipped,
        "max_lateness_s": result.stats.max_lateness,
        "median_lateness_s": result.stats.median_lateness,
        "failsafe_samples": result.failsafe_samples,
        "io": result.io_errors,
        "network": result.network,
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    try:
        app.trend.plot(out_dir / "trend.png", title=f"{app.cfg.source}")
    except Exception as exc:  # a plot is a convenience; never lose the run over it
        log.warning("could not draw trend.png: %s", exc)


def run_app(cfg: AppConfig, **kwargs: Any) -> RunResult:
    """Synchronous wrapper of run_async for tests and the CLI."""
    return asyncio.run(run_async(cfg, **kwargs))
