"""Builds a running controller from a validated configuration and runs it.

One sample (docs/ARCHITECTURE.md): the scheduler wakes at the deadline; TagIO reads
every read tag from every driver (scaled, qualified); operator tags become commands and
the command inbox is applied; the FrameBuilder turns readings and the operator state
into a Frame; the MultiLoopController updates every loop (PID + optional network,
fail-safe on bad inputs or refused writes); TagIO writes the outputs and returns one
result per tag; alarms are updated; one Snapshot goes to every observer (trend, metrics,
progress bar, ...). At the end (duration reached, or SIGINT / SIGTERM) every driver
writes the configured safe outputs and is deactivated and closed.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import signal
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import Driver, DriverHealth, Quality, Reading
from edge.alarms import AlarmSet
from edge.build import build_drivers, build_failsafes, build_pids, build_startup
from edge.clock import Clock, SimClock, WallClock
from edge.commands import (
    Command,
    CommandInbox,
    Kind,
    LoopLimits,
    NetworkControl,
    OperatorState,
    StartupControl,
    TagCommandSource,
    TuningControl,
)
from edge.config import AppConfig, clock_mode, speed_argument_error
from edge.controller import ControllerOutput, FailSafeAction, LoopState, MultiLoopController, NeuralAugment
from edge.errors import ConfigError, EdgeError
from edge.frame import FrameBuilder, LoopSignals, TagPolicy
from edge.frozen import FrozenWatch
from edge.io import TagIO
from edge.observers import ObserverSet, build_observers, serve_metrics
from edge.scheduler import Scheduler, SchedulerStats
from edge.snapshot import Health, LoopSnapshot, NetworkSnapshot, Observer, Snapshot, TagState
from edge.trend import SUMMARY, TrendWriter, ensure_out_dir, keep_unfinished
from edge.units import format_duration
from edge.watchdog import Watchdog

log = logging.getLogger("edge.runtime")

__all__ = ["ControlApp", "RunResult", "build_drivers", "choose_clock", "run_app", "run_async"]


@dataclass
class RunResult:
    trend: Mapping[str, np.ndarray]  # columns, read back from the trend files on first access
    ise: dict[str, float]
    stats: SchedulerStats
    samples: int
    out_dir: Path | None
    io_errors: dict[str, Any] = field(default_factory=dict)
    failsafe_samples: dict[str, int] = field(default_factory=dict)
    init_samples: dict[str, int] = field(default_factory=dict)  # per loop: samples in INIT (nothing written)
    good_samples: dict[str, int] = field(default_factory=dict)  # per controlled variable: samples in the ISE
    network: dict[str, Any] | None = None
    drivers: dict[str, dict[str, Any]] = field(default_factory=dict)
    never_connected: list[str] = field(default_factory=list)  # drivers that never reached their device
    trend_error: str | None = None  # why the trend files stopped (a full disk), None if complete
    loop_of_pv: dict[str, str] = field(default_factory=dict)  # controlled variable -> the loop controlling it

    def ise_coverage(self) -> dict[str, dict[str, Any]]:
        """How much of the run each ISE covers: its good samples (PV and SP usable) of the
        samples run, and the samples its loop spent in fail-safe. ``complete`` only when it
        covers every sample run with the loop controlling; otherwise the ISE measures some
        samples of the run (a plant server that had already served its scenario, an outage),
        not the scenario, and must not be read as its result."""
        out: dict[str, dict[str, Any]] = {}
        for pv in self.ise:
            good = self.good_samples.get(pv, 0)
            failsafe = self.failsafe_samples.get(self.loop_of_pv.get(pv, ""), 0)
            init = self.init_samples.get(self.loop_of_pv.get(pv, ""), 0)
            out[pv] = {
                "good": good,
                "of": self.samples,
                "failsafe": failsafe,
                "init": init,
                "complete": self.samples > 0 and good == self.samples and failsafe == 0 and init == 0,
            }
        return out


def choose_clock(cfg: AppConfig, speed: float | None) -> Clock:
    """``auto``: simulated when every driver is in-process (no wire), else the wall clock
    (``edge.config.clock_mode``). A ``speed`` on the wall clock is a ConfigError: it would
    not apply (``speed_argument_error``)."""
    problem = speed_argument_error(cfg, speed)
    if problem is not None:
        raise ConfigError(problem)
    mode, _ = clock_mode(cfg)
    if mode == "simulated":
        return SimClock(speed=speed if speed is not None else cfg.run.speed)
    return WallClock()


def format_time(t: float, period: float) -> str:
    """A run time in the sample period's unit (seconds below a 1-min period)."""
    if period < 60.0:
        return f"t={t:.4g} s"
    return f"t={t / 60.0:.4g} min"


class NeuralWiring(NetworkControl):
    """The neural controller's connections to the outside: the commands that switch it,
    and its checkpoints."""

    def __init__(self, cfg: AppConfig) -> None:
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
        self.last_save: float | None = None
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
        from edge.recommission import from_config

        # re-commissioning after a detected plant change (neural.adapt.recommission; off by default)
        self.controller.recommission = from_config(cfg)
        self._next_save: float | None = None

    # NetworkControl: what the command inbox may do
    def state(self) -> str:
        return self.controller.status.state.value

    def set_network(self, value: str, reason: str) -> None:
        if value == "off":
            self.controller.disable(reason)
        else:
            self.controller.enable(learning=value == "on", reason=reason)

    def set_learning(self, learning: bool, reason: str) -> None:
        if learning:
            self.controller.unfreeze(reason=reason)
        else:
            self.controller.freeze(reason=reason)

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
            self.last_save = t
        self._next_save = t + self.rt.checkpoint_interval


class PidTunings(TuningControl):
    """The inbox's access to the loops' tunings (a face's engineer changes them)."""

    def __init__(self, controller: MultiLoopController) -> None:
        self.controller = controller

    def get(self, loop: int) -> dict[str, float]:
        t = self.controller.pids[loop].tunings
        return {"kc": t.kc, "ti": t.ti, "td": t.td}

    def set(self, loop: int, name: str, value: float) -> None:
        pid = self.controller.pids[loop]
        pid.tunings = replace(pid.tunings, **{name: value})


class LoopStartup(StartupControl):
    """The inbox's access to the loops waiting in INIT (an operator releases them)."""

    def __init__(self, controller: MultiLoopController) -> None:
        self.controller = controller

    def waiting(self, loop: int) -> bool:
        return not self.controller.initialised[loop]

    def release(self, loop: int, output: float | None) -> None:
        self.controller.release(loop, output)


class ControlApp:
    """The wiring of one run: drivers, tag I/O, commands, controller, alarms, observers,
    and one sample's logic."""

    def __init__(
        self,
        cfg: AppConfig,
        clock: Clock,
        drivers: dict[str, Driver],
        neural: NeuralAugment | None = None,
        network: str | None = None,
        release: Sequence[str] = (),
    ) -> None:
        self.wiring: NeuralWiring | None = None
        if neural is None and cfg.neural is not None:
            self.wiring = NeuralWiring(cfg)
            neural = self.wiring.controller
        self.cfg = cfg
        self.clock = clock
        self.drivers = drivers
        self.io = TagIO(cfg, drivers, clock)
        self.controller = MultiLoopController(build_pids(cfg), build_failsafes(cfg), neural, build_startup(cfg))
        self.loops = cfg.loops
        n = len(self.loops)
        self.pv_names = [loop.pv for loop in self.loops]
        self.frames = FrameBuilder(
            [LoopSignals(lp.name, lp.pv, lp.sp, lp.sp_next, lp.out) for lp in self.loops],
            cfg.disturbances,
            {name: TagPolicy(tag.uncertain, tag.max_age) for name, tag in cfg.tags.items()},
        )
        pv_out = [(lp.pv, lp.out) for lp in self.loops]
        self.frozen = FrozenWatch.for_loops({n: t.frozen_after for n, t in cfg.tags.items() if t.frozen_after}, pv_out)
        self.watchdog = Watchdog(
            {n: cfg.tags[n].driver for n in cfg.run.watchdog},
            [(cfg.tags[p].driver, cfg.tags[o].driver) for p, o in pv_out],
        )
        self.inbox = CommandInbox()
        self.operator = OperatorState(
            [
                LoopLimits(lp.name, cfg.loop_out_limits(lp), lp.sp if isinstance(lp.sp, str) else None)
                for lp in self.loops
            ],
            [lp.mode == "MAN" for lp in self.loops],
            [None] * n,
            network=self.wiring,
            audit_file=cfg.run.audit_file,
            tunings=PidTunings(self.controller),
            startup=LoopStartup(self.controller),
        )
        rt = cfg.neural_runtime()
        self.tag_commands = TagCommandSource(
            self.inbox.submit,
            {lp.name: lp.mode_tag for lp in self.loops if lp.mode_tag is not None},
            {lp.name: lp.manual_tag for lp in self.loops if lp.manual_tag is not None},
            rt.enable_tag if rt is not None else None,
            rt.learn_tag if rt is not None else None,
        )
        if network is not None:
            if self.wiring is None:
                raise EdgeError("--network given but the configuration has no 'neural' block")
            self.inbox.submit(Command(Kind.NETWORK, "network", network, "command line"))
        for name in release:  # applied at the first sample, audited; a readback still wins
            self.inbox.submit(Command(Kind.RELEASE, name, None, "command line"))
        self.alarms = AlarmSet()
        self.observers = ObserverSet()
        self._states: list[LoopState] = list(self.controller.states)
        self._reasons = [""] * n
        self._sq = np.zeros(n)
        self._good = np.zeros(n, dtype=int)
        self._failsafe_samples = np.zeros(n, dtype=int)
        self._init_samples = np.zeros(n, dtype=int)
        self._connects: dict[str, int] | None = None  # each driver's connection count at the last sample
        self._t0: float | None = None
        self.stats: SchedulerStats | None = None
        self.last_snapshot: Snapshot | None = None
        self.handed_back: set[str] = set()  # output tags the edge does not write (a shed face hands them back)
        self.extra_outputs: dict[str, float] = {}  # written with the loops' outputs (a face's heartbeat tag)
        self.metrics_port: int | None = None

    # ------------------------------------------------------------ one sample

    def _writes_failing(self) -> list[str]:
        out = []
        for loop in self.loops:
            count = self.io.consecutive_refusals.get(loop.out, 0)
            limit = self.cfg.tags[loop.out].max_failed_writes
            reason = self.io.last_refusal.get(loop.out, "")
            out.append(f"writes of {loop.out} refused {count} times: {reason}" if count >= limit else "")
        return out

    async def sample(self, k: int, deadline: float) -> None:
        if self._t0 is None:
            self._t0 = deadline
        t = deadline - self._t0
        when = format_time(t, self.cfg.sample_period)
        started = self.clock.now()
        readings = self.frozen.apply(await self.io.read_inputs(), deadline)  # deadlines: no I/O jitter
        self._reinitialise_reconnected(when)  # before the frame: this sample's readback initialises them
        mismatches = self.io.readback_mismatches(readings)  # the device's value vs the last write
        self.tag_commands.poll(readings)
        self.operator.apply(self.inbox.drain(), t)
        writes_failing = self.watchdog.merge(self._writes_failing(), readings)
        frame, extras = self.frames.build(
            readings,
            self.clock.now(),
            manual=self.operator.manual,
            manual_output=self.operator.manual_output,
            local_sp=self.operator.local_sp,
            writes_failing=writes_failing,
        )
        out = self.controller.update(frame)
        if self.wiring is not None:
            self.wiring.maybe_save(t)
        written = {
            loop.out: float(out.u[i])
            for i, loop in enumerate(self.loops)
            if out.write[i] and loop.out not in self.handed_back  # nothing in INIT
        }
        await self.io.write_outputs(written | self.extra_outputs)
        self.frozen.note_outputs(written, deadline)
        reasons = [
            (extras.reasons[i] or "output not finite or outside limits") if s is LoopState.FAILSAFE else ""
            for i, s in enumerate(out.states)
        ]
        waiting = [self._init_reason(i, readings) if s is LoopState.INIT else "" for i, s in enumerate(out.states)]
        shown = [r or w for r, w in zip(reasons, waiting)]  # what the log, status and trend say
        self._log_initialised(out, frame.out_held, when)
        self._log_states(out, shown, t, when)
        self._update_alarms(mismatches, reasons, t, when, waiting)
        good = frame.y_good & frame.r_good
        self._sq += np.where(good, (frame.r - frame.y) ** 2, 0.0)
        self._good += good
        self._failsafe_samples += np.array([s is LoopState.FAILSAFE for s in out.states])
        self._init_samples += np.array([s is LoopState.INIT for s in out.states])
        snap = self._snapshot(k, t, readings, frame.r, out, shown, extras.pv_quality, extras.sp_quality, started)
        self.last_snapshot = snap
        self.observers.on_snapshot(snap)

    # ------------------------------------------------------------ start and restart of the loops

    def _reinitialise_reconnected(self, when: str) -> None:
        """A driver that connected again since the last sample (its ``connects`` counter
        rose) may be a device that restarted, or one another hand moved meanwhile: its
        loops take their output from the device again (readback, or the startup policy)
        before they write. The connection made at start is no reconnect (every loop
        starts uninitialised anyway)."""
        now = {name: int(d.health().counters.get("connects", 0)) for name, d in self.drivers.items()}
        before, self._connects = self._connects, now
        if before is None:
            return
        for name, count in now.items():
            if count <= before.get(name, 0):
                continue
            for i, loop in enumerate(self.loops):
                if self.cfg.tags[loop.out].driver == name:
                    self.controller.reinitialise(i)
                    log.info("%s loop %s: driver %s connected again: the output is taken from the device again",
                             when, loop.name, name)  # fmt: skip

    def _init_reason(self, i: int, readings: Mapping[str, Reading]) -> str:
        """Why loop i waits in INIT (what an operator reads in the status, trend and log)."""
        loop = self.loops[i]
        if not self.cfg.tags[loop.out].readback:
            return (
                f"no readback of {loop.out}: writes nothing until released "
                "(startup.without_readback: hold; an operator's release or MAN with an output)"
            )
        rd = readings.get(loop.out)
        state = "no value" if rd is None else f"{rd.quality.value}{': ' + rd.status if rd.status else ''}"
        return f"waiting for the readback of {loop.out} ({state}); writes nothing until it is good or released"

    def _log_initialised(self, out: ControllerOutput, held: np.ndarray | None, when: str) -> None:
        for i, loop in enumerate(self.loops):
            how = out.initialised[i] if out.initialised else ""
            if not how:
                continue
            if how == "readback":
                h = float(held[i]) if held is not None else math.nan
                log.info("%s loop %s: output taken from the readback of %s = %.6g (bumpless start; first output %.6g)",
                         when, loop.name, loop.out, h, out.u[i])  # fmt: skip
            elif how == "readback equal":
                log.info("%s loop %s: the readback of %s = %.6g is the loop's own output: started as configured",
                         when, loop.name, loop.out, float(held[i]) if held is not None else math.nan)  # fmt: skip
            elif how == "policy":
                log.warning("%s loop %s: no usable readback of %s: started from its initial_output or last output "
                            "(startup.without_readback: initial_output); first output %.6g",
                            when, loop.name, loop.out, out.u[i])  # fmt: skip
            else:
                log.warning("%s loop %s: released by the operator (%s); first output %.6g",
                            when, loop.name, how, out.u[i])  # fmt: skip

    def _log_states(self, out: ControllerOutput, reasons: list[str], t: float, when: str) -> None:
        for i, loop in enumerate(self.loops):
            state = out.states[i]
            changed_reason = state in (LoopState.FAILSAFE, LoopState.INIT) and reasons[i] != self._reasons[i]
            if state is not self._states[i] or changed_reason:
                level = logging.WARNING if state in (LoopState.FAILSAFE, LoopState.INIT) else logging.INFO
                why = f" ({reasons[i]})" if reasons[i] else ""
                fields = {
                    "event": "loop_state",
                    "run_time_s": t,
                    "loop": loop.name,
                    "state": state.value,
                    "previous_state": self._states[i].value,
                    "reason": reasons[i],
                }  # the JSON log's fields (edge/logs.py)
                log.log(
                    level,
                    "%s loop %s: %s -> %s%s",
                    when,
                    loop.name,
                    self._states[i].value,
                    state.value,
                    why,
                    extra=fields,
                )
        self._states = list(out.states)
        self._reasons = reasons

    def _update_alarms(
        self, mismatches: dict[str, tuple[float, float]], reasons: list[str], t: float, when: str, waiting: list[str]
    ) -> None:
        for i, loop in enumerate(self.loops):
            self.alarms.update(
                f"failsafe.{loop.name}", bool(reasons[i]), f"loop {loop.name} in FAILSAFE: {reasons[i]}", t, when
            )
            self.alarms.update(
                f"init.{loop.name}", bool(waiting[i]), f"loop {loop.name} in INIT: {waiting[i]}", t, when
            )
        for name, count in self.io.consecutive_refusals.items():
            limit = self.cfg.tags[name].max_failed_writes
            self.alarms.update(
                f"write.{name}",
                count >= limit,
                f"writes of {name} refused {count}+ times in a row: {self.io.last_refusal.get(name, '')}",
                t,
                when,
            )
        for name, tag in self.cfg.tags.items():
            if tag.readback:
                held = mismatches.get(name)
                text = f"readback of {name}: device holds {held[0]:.6g}, written {held[1]:.6g}" if held else ""
                self.alarms.update(f"readback.{name}", held is not None, text, t, when)
        for name, driver in self.drivers.items():
            health = driver.health()
            lost = health.state == "disconnected"
            self.alarms.update(
                f"driver.{name}", lost, f"driver {name} disconnected: {health.last_error or '?'}", t, when
            )

    def _snapshot(
        self,
        k: int,
        t: float,
        readings: dict[str, Reading],
        r: np.ndarray,
        out: ControllerOutput,
        reasons: list[str],
        pv_q: list[Quality],
        sp_q: list[Quality],
        started: float,
    ) -> Snapshot:
        tags = {
            name: TagState(rd.value, rd.quality, rd.status, rd.timestamp, rd.source_time)
            for name, rd in readings.items()
        }
        loops = []
        nan = math.nan
        for i, (loop, pid) in enumerate(zip(self.loops, self.controller.pids)):
            lo, hi = pid.out_min, pid.out_max
            wrote = not out.write or out.write[i]  # INIT: nothing written, no output to show
            loops.append(
                LoopSnapshot(
                    name=loop.name,
                    mode=out.states[i].value,
                    failsafe_reason=reasons[i],
                    requested_mode="MAN" if self.operator.manual[i] else "AUTO",
                    sp=float(r[i]),
                    pv=float(readings[loop.pv].value),
                    out=float(out.u[i]) if wrote else nan,
                    up=float(out.up[i]) if wrote else nan,
                    ui=float(out.ui[i]) if wrote else nan,
                    ud=float(out.ud[i]) if wrote else nan,
                    un=float(out.un[i]),
                    pv_tag=loop.pv,
                    sp_tag=loop.sp if isinstance(loop.sp, str) else None,
                    out_tag=loop.out,
                    pv_quality=pv_q[i],
                    sp_quality=sp_q[i],
                    out_limits=(lo, hi),
                    kc=pid.tunings.kc,
                    ti=pid.tunings.ti,
                    td=pid.tunings.td,
                    write_failures=self.io.consecutive_refusals.get(loop.out, 0),
                    initialised=out.initialised[i] if out.initialised else "",
                )
            )
        stats = self.stats
        now = self.clock.now()
        return Snapshot(
            k=k,
            t=t,
            period=self.cfg.sample_period,
            tags=tags,
            loops=tuple(loops),
            disturbances=tuple(self.cfg.disturbances),
            network=self.network_snapshot(out),
            health=Health(
                sample=k,
                cycle_time=now - started,
                lateness=started - (self._t0 or 0.0) - t,
                overruns=stats.overruns if stats else 0,
                skipped=stats.skipped if stats else 0,
                drivers={name: _frozen_health(d.health()) for name, d in self.drivers.items()},
                alarms=self.alarms.active,
            ),
            wall_time=time.time(),
        )

    def network_snapshot(self, out: ControllerOutput) -> NetworkSnapshot:
        share = tuple(float(v) for v in out.un)
        if self.wiring is not None:
            st = self.wiring.controller.status
            return NetworkSnapshot(
                st.state.value,
                st.reason,
                share,
                st.updates,
                st.rollbacks,
                self.wiring.last_save,
                guard_active=st.guard_active,
                # none before the guard's first check: readers pad with NaN (edge.snapshot.loop_values)
                guard_ratio=st.guard_ratio or (),
                guard_level=st.guard_level or (),
                recommission_phase=st.recommission_phase,
                recommission_adoptions=st.recommission_adoptions,
                recommission_last=st.recommission_last,
            )
        if self.controller.neural is None:
            return NetworkSnapshot("NONE", "not configured", share, 0, 0, None)
        return NetworkSnapshot("LEARNING" if out.network_on else "OFF", "", share, 0, 0, None)

    # ------------------------------------------------------------ start and end

    def safe_outputs(self) -> dict[str, float]:
        """Each loop's fail-safe output (hold: the last output); no hold for a loop that was
        never initialised: it does not know the output the device holds, so it writes nothing,
        at the end too (a configured fail-safe value it writes)."""
        ctl = self.controller
        return {
            loop.out: fs.output(pid.output)
            for pid, fs, loop, known in zip(ctl.pids, ctl.failsafes, self.loops, ctl.initialised)
            if known or fs.action is FailSafeAction.VALUE
        }

    async def shutdown(self) -> None:
        """Write the safe outputs through each driver's deactivate, then close every driver."""
        values = self.safe_outputs()
        try:
            results = await self.io.deactivate(values)
        finally:
            await self.io.close()
        failed = {n: r.reason for n, r in results.items() if not r.accepted}
        if failed:
            log.error(
                "could not write the safe outputs at shutdown: %s", "; ".join(f"{n}: {r}" for n, r in failed.items())
            )
        elif values:
            log.info("safe outputs written: %s", ", ".join(f"{k}={v:.4g}" for k, v in values.items()))
        else:
            log.info("no safe outputs written: no loop knows the output its device holds (INIT)")

    def ise(self) -> dict[str, float]:
        """ISE per controlled variable over good samples: sum e^2 * period, time in minutes."""
        dt_min = self.cfg.sample_period / 60.0
        return {pv: float(s * dt_min) for pv, s in zip(self.pv_names, self._sq)}


def _frozen_health(h: DriverHealth) -> DriverHealth:
    """A copy for the snapshot: the driver keeps updating its own object."""
    return DriverHealth(h.state, h.last_error, dict(h.counters))


def resolve_duration(
    cfg: AppConfig, drivers: dict[str, Driver], duration: float | None, scenario: str | None = None
) -> float | None:
    """The run length: the CLI's duration; else, when a scenario was chosen on the command
    line, its length; else the config's duration; else the length of the process a
    driver simulates; else None (run until stopped)."""
    if duration is not None:
        return duration
    natural = next((d.run_length() for d in drivers.values() if d.run_length() is not None), None)
    if scenario is not None and natural is not None:
        return natural
    if cfg.run.duration is not None:
        return cfg.run.duration
    return natural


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
    release: Sequence[str] = (),
    observers: Sequence[Observer] = (),
    on_ready: Callable[[ControlApp], None] | None = None,
) -> RunResult:
    """Run until the duration is reached or ``stop`` is set. ``network`` ('on', 'frozen',
    'off') overrides the configured initial state of the neural controller; ``release``
    names loops to start from their initial_output without a readback; ``observers``
    receive every Snapshot; ``on_ready`` is called once the drivers are active and the
    signal handlers installed (tests wait for it instead of guessing a time)."""
    clock = clock or choose_clock(cfg, speed)  # a --speed that cannot apply fails before anything is touched
    if out_dir is not None:
        ensure_out_dir(Path(out_dir))  # before any driver starts
        kept = keep_unfinished(Path(out_dir))
        if kept is not None:
            log.warning("the previous run in %s did not finish (no summary after its trend): its trend kept in %s",
                        out_dir, kept)  # fmt: skip
    drivers = build_drivers(cfg, clock, scenario)
    app = ControlApp(cfg, clock, drivers, neural, network, release)
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    if handle_signals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
    for obs in observers:
        app.observers.add(obs)
    face = None
    try:
        if cfg.face is not None:  # before the drivers start: a port in use fails the run before any I/O
            from edge.face.server import start_face

            face = await start_face(app)
        if cfg.run.metrics_port is not None:
            metrics, app.metrics_port = serve_metrics(cfg.run.metrics_host, cfg.run.metrics_port)
            app.observers.add(metrics)
        if cfg.sparkplug is not None:  # connects in the background; closed with the observers
            from edge.sparkplug.node import start_sparkplug

            start_sparkplug(app)
        try:
            await app.io.activate()
        except BaseException:
            await app.io.close()
            app.observers.close()
            raise
        total = resolve_duration(cfg, drivers, duration, scenario)
        max_samples = None if total is None else max(1, int(math.ceil(total / cfg.sample_period - 1e-9)))
        scheduler = Scheduler(clock, cfg.sample_period, app.sample, periods=max_samples, stop=stop)
        app.stats = scheduler.stats
        built = build_observers(  # the metrics are served above, before the drivers start
            Path(out_dir) if out_dir is not None else None,
            cfg.run.trend,
            max_samples if progress else False,
            None,
            samples=max_samples,
        )
        for obs in built:
            app.observers.add(obs)
        trend = built.trend
        assert trend is not None
        log.info(
            "running: %d driver(s) active, %s samples of %s%s",
            len(drivers),
            max_samples or "unlimited",
            format_duration(cfg.sample_period),
            "; SIGINT/SIGTERM stop cleanly" if handle_signals else "",
        )
        if on_ready is not None:
            on_ready(app)
        try:
            stats = await scheduler.run()
        finally:
            await app.shutdown()
            if app.wiring is not None:
                app.wiring.maybe_save(clock.now() - (app._t0 or 0.0), final=True)
            app.observers.close()
    finally:
        if face is not None:
            await face.stop()
        if handle_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
    health = {name: d.health() for name, d in drivers.items()}
    result = RunResult(
        trend=trend.view(),
        ise=app.ise(),
        stats=stats,
        samples=stats.samples,
        out_dir=Path(out_dir) if out_dir is not None else None,
        io_errors={
            "read_errors": app.io.stats.read_errors,
            "write_errors": app.io.stats.write_errors,
            "refused_writes": app.io.stats.refused_writes,
            "refused_by_tag": dict(app.io.stats.refused_by_tag),
            "bad_reads": dict(app.io.stats.bad_reads),
        },
        failsafe_samples={lp.name: int(n) for lp, n in zip(cfg.loops, app._failsafe_samples)},
        init_samples={lp.name: int(n) for lp, n in zip(cfg.loops, app._init_samples)},
        good_samples={pv: int(n) for pv, n in zip(app.pv_names, app._good)},
        loop_of_pv={lp.pv: lp.name for lp in cfg.loops},
        network=_network_summary(app),
        drivers={name: {"state": h.state, "last_error": h.last_error, **h.counters} for name, h in health.items()},
        never_connected=[name for name, h in health.items() if h.counters.get("connects", 1) == 0],
        trend_error=trend.error,
    )
    if out_dir is not None:
        try:
            _write_outputs(app, trend, result, Path(out_dir))
        except OSError as exc:  # a full disk at the end: say so in one line
            log.error("could not write %s: %s", exc.filename or out_dir, exc.strerror or exc)
    return result


def _network_summary(app: ControlApp) -> dict[str, Any] | None:
    if app.wiring is None:
        return None
    st = app.wiring.controller.status
    guard = app.wiring.controller.perf_guard
    return {
        "state": st.state.value,
        "reason": st.reason,
        "updates": st.updates,
        "rollbacks": st.rollbacks,
        "checkpoint": app.wiring.rt.checkpoint,
        "loaded_checkpoint": app.wiring.loaded,
        # the plant-change detector: learning rate x this at the end, and why (docs/NEURAL.md)
        "learning_rate_factor": st.rate_factor,
        "adapt": st.adapt_reason,
        "adapter_updates": st.adapter_updates,  # the residual adapter learned after a detection
        # the performance guard: did it switch the network off, and where its last check stood
        # (ratio actual / PI-only ISE, level 1.0 the trip line; null where unknown)
        "guard": {
            "active": st.guard_active,
            "trips": guard.trips if guard is not None else 0,
            "ratio": _finite_or_null(st.guard_ratio),
            "level": _finite_or_null(st.guard_level),
        },
        # re-commissioning after a detected plant change, as the status shows it (null: not configured)
        "recommission": None
        if app.wiring.controller.recommission is None
        else {"phase": st.recommission_phase, "adoptions": st.recommission_adoptions, "last": st.recommission_last},
    }


def _finite_or_null(values: tuple[float, ...] | None) -> list[float | None] | None:
    """Per-loop numbers for JSON: NaN (a loop not judged) as null, which json.dumps would
    otherwise write as the invalid token NaN."""
    return None if values is None else [v if math.isfinite(v) else None for v in values]


def _write_outputs(app: ControlApp, trend: TrendWriter, result: RunResult, out_dir: Path) -> None:
    """summary.json and trend.png (trend.csv was streamed during the run)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = {
        "source": app.cfg.source,
        "samples": result.samples,
        "sample_period_s": app.cfg.sample_period,
        "ise": result.ise,
        "ise_units": "EU^2 min",
        "good_samples": result.good_samples,
        "ise_coverage": result.ise_coverage(),
        "overruns": result.stats.overruns,
        "skipped_samples": result.stats.skipped,
        "max_lateness_s": result.stats.max_lateness,
        "median_lateness_s": result.stats.median_lateness,
        "failsafe_samples": result.failsafe_samples,
        "init_samples": result.init_samples,
        "io": result.io_errors,
        "drivers": result.drivers,
        "alarms_raised": app.alarms.raised_total,
        "trend_error": result.trend_error,
        "network": result.network,
    }
    (out_dir / SUMMARY).write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    if trend.error is not None:
        log.warning("trend.png not drawn: the trend is incomplete (see the error above)")
        return
    try:
        trend.plot(out_dir / "trend.png", title=f"{app.cfg.source}")
    except Exception as exc:
        log.warning("could not draw trend.png: %s", exc)


def run_app(cfg: AppConfig, **kwargs: Any) -> RunResult:
    """Synchronous wrapper of run_async for tests and the CLI."""
    return asyncio.run(run_async(cfg, **kwargs))
