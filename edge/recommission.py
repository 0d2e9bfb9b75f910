"""Re-commissioning after a detected plant change: fit the model, retrain a copy, adopt it.

Online learning at a rate the supervisor can keep safe recovers in five 900-minute windows
about what five training cycles do (docs/NEURAL.md, "Eighth round"), while a network retrained
on the changed plant recovers several times more. So this does what a commissioning engineer
would: when the plant-change detector (``edge.neural.adapt``) fires, record the plant for
``record``, fit the nominal model's factors to the record (every channel's gain; one factor on
every time constant and one on every delay, by a grid), record commissioning again on the
fitted model (PI-only reference and responses, output bounds, credit), train a copy of the
network there for ``cycles`` cycles, and give the live network the copy's weights only if
the copy beats it on every loop on a check pattern on the fitted model.

All of it runs inside the controller's sample, spread out: at most ``steps_per_sample``
simulated samples of work per real sample (a bounded, measured cost per sample; no thread, no
clock: deterministic, as the rest of the controller). The live network keeps learning online
meanwhile; the copy replaces it only at the end.
"""

from __future__ import annotations

import copy
import logging
from collections import deque
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from edge.neural import NeuralController, NeuralState
from edge.neural.config import RecommissionConfig
from edge.training import (
    PILoops,
    adapt_responses,
    pi_baseline,
    pi_pattern_scales,
    pi_pulse_responses,
    pi_step_responses,
)
from sim.closed_loop import simulate
from sim.plant import Channel, FOPDTMatrix
from sim.scenarios import Scenario

if TYPE_CHECKING:
    from edge.config import AppConfig

log = logging.getLogger("edge.neural.recommission")

# the grids of the common factors; every channel's gain is fitted in closed form per candidate
TAU_FACTORS = (0.7, 0.85, 1.0, 1.2, 1.4)
DELAY_FACTORS = tuple(round(0.5 + 0.1 * k, 1) for k in range(11))  # 0.5 .. 1.5
GAIN_RANGE = (0.2, 5.0)  # a fitted gain outside is no fit (sensor fault, not a plant change)
# a loop whose variation the best candidate leaves more than this of unexplained: no fit (the
# model is not the plant: a swapped wiring leaves 13-17 %, measurement noise 0.02 about 0.1 %)
WORST_FIT = 0.1
SEEN = 0.01  # a channel contributing less than this share of an output's variation: not fitted on its own
# the copy's training patterns: their own stream (edge train's default seed is 1, the benchmark's 0)
PATTERN_SEED = 77

Work = Generator[int, None, str]  # yields simulated samples done; returns what happened


@dataclass(frozen=True)
class ModelFit:
    """The nominal model's factors that explain a record best."""

    gains: np.ndarray  # per channel (outputs x inputs): the factor on that channel's gain
    tau: float
    delay: float
    residual: np.ndarray  # per loop: |dy - fit|^2 / |dy|^2 over the scored samples

    def channels(self, nominal: Sequence[Sequence[Channel | None]]) -> list[list[Channel | None]]:
        """The fitted channel matrix: channel (i, j)'s gain x gains[i, j], every tau and delay x the factors."""
        return [
            [None if ch is None else ch.scaled(float(g), self.tau, self.delay) for ch, g in zip(row, grow, strict=True)]
            for row, grow in zip(nominal, self.gains, strict=True)
        ]

    def text(self) -> str:
        n = len(self.residual)
        rows = []
        for grow in self.gains[:n]:
            # an output whose channels all changed alike (the usual case) as one number
            same = np.allclose(grow, grow[0], rtol=5e-3, atol=0)
            rows.append(f"{grow[0]:.3g}" if same else "(" + ", ".join(f"{g:.3g}" for g in grow) + ")")
        unexplained = " / ".join(f"{r:.1%}" for r in self.residual)
        return (
            f"gains x [{', '.join(rows)}], time constants x {self.tau:g}, delays x {self.delay:g} "
            f"(unexplained: {unexplained} of each output's variation)"
        )


def predict(channels: Sequence[Sequence[Channel | None]], dt: float, inputs: np.ndarray) -> np.ndarray:
    """Output deviations of ``channels`` from rest at ``inputs[0]``: row m is the output after
    ``inputs[m]`` was held over the sample before it (inputs: samples x plant inputs)."""
    plant = FOPDTMatrix(channels, dt)
    du = inputs - inputs[0]
    out = np.zeros((len(inputs), plant.n_outputs))
    for m in range(1, len(inputs)):
        out[m] = plant.step(du[m])
    return out


def predict_channels(channels: Sequence[Sequence[Channel | None]], dt: float, inputs: np.ndarray) -> np.ndarray:
    """What each channel alone contributes (``predict`` per channel): samples x outputs x inputs,
    from one run of a plant with a row per channel."""
    n_in = len(channels[0])
    split = [[ch if j == k else None for k in range(n_in)] for row in channels for j, ch in enumerate(row)]
    return predict(split, dt, inputs).reshape(len(inputs), len(channels), n_in)


def fit_factors(
    nominal: Sequence[Sequence[Channel | None]], dt: float, inputs: np.ndarray, outputs: np.ndarray, warmup: int
) -> Generator[int, None, ModelFit | str]:
    """Fit the factors to a record (``inputs``: U and D held before each row, ``outputs``: the
    loops' measured Y); yields after each candidate; returns the fit or why there is none.

    Per candidate of the common factors (time constants, delays) each output is a linear
    regression on its channels' contributions, so every channel's gain is fitted in closed form:
    a change of one actuator (a column), of one measurement or stage (a row) or of everything
    alike is found as such. A channel whose input hardly moved in the record (its contribution
    under ``SEEN`` of the output's variation) cannot be told apart: it takes its output's mean
    factor (1 if none is fitted), as a poorly excited channel would otherwise get any gain. The record starts wherever
    the plant is, not at rest: what its past inputs still do shows as a transient over the first
    ``warmup`` samples (not scored) and as an offset for good (the rest it was heading for is
    unknown), so the regression has a constant too: everything is centred over the scored samples."""
    n_loops = outputs.shape[1]
    scored = slice(warmup, None)
    dy = outputs[scored] - outputs[scored].mean(axis=0)
    energy = (dy**2).sum(axis=0)
    if np.any(energy <= 0):
        quiet = ", ".join(str(i + 1) for i in np.flatnonzero(energy <= 0))
        return f"the record does not move loop {quiet}"
    best: ModelFit | None = None
    for tau in TAU_FACTORS:
        for delay in DELAY_FACTORS:
            unit = [[None if ch is None else ch.scaled(1.0, tau, delay) for ch in row] for row in nominal]
            parts = predict_channels(unit, dt, inputs)[scored]
            parts -= parts.mean(axis=0)
            yield len(inputs)
            gains = np.ones((len(nominal), len(nominal[0])))
            resid = np.zeros(n_loops)
            for i in range(n_loops):
                x = parts[:, i, :]
                # a channel whose input moved too little in the record to tell its gain (its
                # contribution at the nominal gain under SEEN of the output's variation) is not fitted
                moved = (x**2).sum(axis=0) > SEEN * energy[i]
                k = np.linalg.lstsq(x[:, moved], dy[:, i], rcond=None)[0] if moved.any() else np.zeros(0)
                gains[i, moved] = k
                gains[i, ~moved] = float(k.mean()) if k.size else 1.0
                resid[i] = float(((dy[:, i] - x[:, moved] @ k) ** 2).sum()) / energy[i]
            if best is None or resid.sum() < best.residual.sum():
                best = ModelFit(gains, tau, delay, resid)
    assert best is not None
    lo, hi = GAIN_RANGE
    if np.any(best.gains < lo) or np.any(best.gains > hi):
        return f"fitted {best.text()}: a gain outside {lo:g}-{hi:g}"
    if np.any(best.residual > WORST_FIT):
        return f"no factors explain the record: best {best.text()}"
    return best


class Recommissioner:
    """Watches a NeuralController's plant-change detector; re-commissions after a detection.

    ``nominal``: the plant model the network was trained on (inputs: U then D); ``loops``: the
    PI loops; ``patterns(k)``: the k-th training pattern of the copy (k = cycles: the check).
    Attach with ``controller.recommission = Recommissioner(...)``; the controller calls
    ``observe`` every good sample. A deep copy of the controller gets an idle copy of this (the
    settings, not the work in progress)."""

    def __init__(
        self,
        cfg: RecommissionConfig,
        nominal: FOPDTMatrix,
        loops: PILoops,
        patterns: Callable[[int], Scenario],
    ) -> None:
        self.cfg = cfg
        self.nominal = [list(row) for row in nominal.nominal]
        self.dt = nominal.dt
        self.loops = loops
        self.patterns = patterns
        self.record_samples = max(8, int(round(cfg.record / self.dt)))
        self.phase = "idle"  # idle, recording, working
        self.last = ""  # what the last re-commissioning did
        self.adoptions = 0
        self.max_steps = 0  # the most simulated samples one real sample did (the cost's bound)
        self._seen = 0
        self._warmup = 0  # samples of the record from before the detection (not scored)
        self._rows: deque[np.ndarray] = deque()
        self._ys: deque[np.ndarray] = deque()
        self._d_prev: np.ndarray | None = None
        self._work: Work | None = None

    def __deepcopy__(self, memo: dict) -> Recommissioner:
        twin = Recommissioner.__new__(Recommissioner)
        twin.__dict__.update(self.__dict__)
        twin.phase, twin._rows, twin._ys, twin._d_prev, twin._work = "idle", deque(), deque(), None, None
        memo[id(self)] = twin
        return twin

    def observe(self, net: NeuralController, r: np.ndarray, y: np.ndarray, d: np.ndarray, u_prev: np.ndarray) -> None:
        """One good sample: Y(k), D(k) and U(k-1) as applied."""
        detector = net.adapt
        if detector is None or net.state is not NeuralState.LEARNING:
            self._d_prev = None
            if self.phase == "recording":  # the record must be one unbroken stretch of learning
                self.phase = "idle"
                self.last = f"record dropped: the network is {net.state.value}; the next detection records again"
                log.warning("recommission: %s", self.last)
            self._rows.clear()
            self._ys.clear()
            return
        # the last response_time of samples always kept: the fit's warm-up (the model's state)
        keep = max(1, int(round(detector.cfg.response_time / self.dt)))
        if self.phase == "idle" and detector.detections > self._seen:
            self._seen = detector.detections
            self.phase, self._warmup = "recording", len(self._rows)
            log.info("recommission: plant change detected; recording the plant for %g min", self.cfg.record / 60)
        if self.phase != "working" and self._d_prev is not None:
            self._rows.append(np.concatenate([u_prev, self._d_prev]))
            self._ys.append(np.array(y, dtype=float))
            if self.phase == "idle" and len(self._rows) > keep:
                self._rows.popleft()
                self._ys.popleft()
            if self.phase == "recording" and len(self._rows) >= self._warmup + self.record_samples:
                self._work = self._job(net, np.array(self._rows), np.array(self._ys), self._warmup)
                self.phase = "working"
                self._rows.clear()
                self._ys.clear()
        self._d_prev = np.array(d, dtype=float)
        if self.phase == "working":
            self._advance()
            if self.phase == "idle":
                # detections during the work were of the change just handled (the copy learned
                # on the plant as it is); the next one after this starts another record
                self._seen = detector.detections

    def _advance(self) -> None:
        assert self._work is not None
        done = 0
        # the copies' own lines (their supervisor's every judgement, their state changes) would
        # bury the live network's in the log: silenced while they run; the job says what they did
        neural, was = logging.getLogger("edge.neural"), logging.getLogger("edge.neural").disabled
        neural.disabled = True
        try:
            while done < self.cfg.steps_per_sample:
                done += next(self._work)
        except StopIteration as stop:
            self.last = str(stop.value)
            self.phase, self._work = "idle", None
            # an operator must see it: the weights were replaced, or a change was not followed
            log.warning("recommission: %s", self.last)
        finally:
            neural.disabled = was
        self.max_steps = max(self.max_steps, done)

    # -- the work, in pieces -----------------------------------------------------------
    def _job(self, live: NeuralController, inputs: np.ndarray, outputs: np.ndarray, warmup: int) -> Work:
        # with no history before the detection (a start right before it), a quarter of the record
        found = yield from fit_factors(self.nominal, self.dt, inputs, outputs, warmup=max(warmup, len(inputs) // 4))
        if isinstance(found, str):
            return f"no re-commissioning: {found}"
        log.info("recommission: fitted %s", found.text())
        channels = found.channels(self.nominal)
        shadow = copy.deepcopy(live)
        shadow.recommission = None
        rollbacks = shadow.rollbacks
        yield from self._commission(shadow, channels)
        shadow.eta_sample = shadow.eta_train  # the copy trains as `edge train` does
        shadow.guard_suspended = True
        shadow.reset_history()
        shadow.enable(learning=True, reason="re-commissioning")
        plant = FOPDTMatrix(channels, self.dt)
        ctl = self.loops.controller(shadow)
        for c in range(self.cfg.cycles):
            yield from self._run(plant, ctl, self.patterns(c))
        ise = {}
        check = self.patterns(self.cfg.cycles)
        for name, net in (("copy", shadow), ("live", live)):
            frozen = copy.deepcopy(net)
            frozen.recommission = None
            frozen.guard_suspended = True
            frozen.reset_history()
            frozen.enable(learning=False, reason="re-commissioning check")
            ise[name] = yield from self._run(FOPDTMatrix(channels, self.dt), self.loops.controller(frozen), check)
        pi = yield from self._run(FOPDTMatrix(channels, self.dt), self.loops.controller(), check)
        ratio = {k: v / np.maximum(pi, 1e-300) for k, v in ise.items()}
        said = f"check pattern on the fitted model: copy {_text(ratio['copy'])} vs live {_text(ratio['live'])} x PI"
        if not np.all(ise["copy"] < ise["live"]):
            return f"copy not adopted ({said})"
        if live.state is not NeuralState.LEARNING:
            return f"copy not adopted: the network is {live.state.value} now ({said})"
        live.adopt(shadow, "re-commissioning")
        self.adoptions += 1
        return (
            f"copy adopted after {self.cfg.cycles} cycles on the fitted model ({shadow.rollbacks - rollbacks} "
            f"supervisor rollbacks there), {found.text()} ({said})"
        )

    def _commission(self, net: NeuralController, channels: list[list[Channel | None]]) -> Generator[int, None, None]:
        """Record on the fitted model what `edge train` records on the simulator."""
        plant = FOPDTMatrix(channels, self.dt)
        loops = self.loops
        bumps = plant.n_inputs  # a bump test per setpoint and per disturbance (as many as the plant's inputs)

        def samples(duration: float) -> int:
            return int(round(duration / self.dt))

        if net.supervisor is not None:
            # the calibration made in training stays: it is about the network, the reference about the plant
            net.supervisor.set_baseline(pi_baseline(plant, loops), "fitted model", keep_calibration=True)
            yield bumps * samples(300 * 60.0)  # pi_baseline's bump tests
        if net.perf_guard is not None:
            duration = net.perf_guard.cfg.response_time
            net.perf_guard.set_responses(pi_step_responses(plant, loops, duration=duration), "fitted model")
            yield bumps * samples(duration)
        if net.adapt is not None:
            duration = net.adapt.cfg.response_time
            net.adapt.set_responses(adapt_responses(plant, loops, duration=duration), "fitted model")
            yield (bumps + net.n_loops) * samples(duration)  # and a bump of every loop's Un
        if net.safe and (net.credit_raw is not None or net.u_span is not None):
            energies, spans = [], []
            for k in range(min(10, self.cfg.cycles)):  # as pi_pattern_scales, a pattern per piece
                pattern = self.patterns(k)
                e, u = pi_pattern_scales(plant, loops, [pattern])
                energies.append(e)
                spans.append(u)
                yield int(round(pattern.duration / self.dt))
            energy, span = np.mean(energies, axis=0), np.median(spans, axis=0)
            if net.u_span is not None:
                net.set_output_range(span, "fitted model")
            if net.credit_raw is not None:
                matrix = pi_pulse_responses(plant, loops, horizon=net.cfg.credit_horizon, full=True)
                net.set_credit_responses(matrix, "fitted model", energy=energy)
        if net.safe and net.credit_raw is None and net.credit_responses is not None:
            net.set_credit_responses(pi_pulse_responses(plant, loops, horizon=net.cfg.credit_horizon), "fitted model")
        yield net.n_loops * samples(net.cfg.credit_horizon)  # a pulse of every loop's Un

    def _run(self, plant: FOPDTMatrix, ctl: object, pattern: Scenario) -> Generator[int, None, np.ndarray]:
        """One cycle of ``pattern`` in chunks; returns its ISE per loop."""
        steps = int(round(pattern.duration / self.dt))
        chunk = max(1, min(self.cfg.steps_per_sample, steps))
        n = len(pattern.setpoint_names)
        ise = np.zeros(n)
        for start in range(0, steps, chunk):
            k = min(chunk, steps - start)
            traj = simulate(plant, ctl, pattern, k, t0=start * self.dt)  # type: ignore[arg-type]
            ise += ((traj.r - traj.y[:, :n]) ** 2).sum(axis=0) * (self.dt / 60.0)
            yield k
        return ise


def _text(v: np.ndarray) -> str:
    return " / ".join(f"{x:.3f}" for x in v)


def from_config(cfg: AppConfig) -> Recommissioner | None:
    """The runtime's re-commissioning for an application config: the first simulator driver's
    plant (without its scheduled changes: the model the network was trained on), the PI loops
    of `edge run` and training patterns of the simulator's amplitudes; None, with a warning,
    where it is enabled but the configuration has no plant model."""
    from drivers.simulator import SimulatorOptions
    from edge.config import driver_options
    from sim.scenarios import training_pattern

    net_cfg = cfg.neural_network()
    if not net_cfg.adapt.recommission.enabled:
        return None
    sims = [o for o in driver_options(cfg).values() if isinstance(o, SimulatorOptions)]
    if not sims:
        log.warning("adapt.recommission needs the plant model (a simulator driver in the configuration): off")
        return None
    sim = sims[0]
    built = sim.plant.build(cfg.sample_period)
    nominal = FOPDTMatrix(built.nominal, cfg.sample_period)
    outs, _, dists = sim.plant.signal_names()
    setpoints = [f"r_{o}" for o in outs[: len(cfg.loops)]]

    def patterns(index: int) -> Scenario:
        return training_pattern(
            setpoints,
            dists,
            seed=PATTERN_SEED,
            index=index,
            dt=cfg.sample_period,
            sp_amplitude=sim.amplitudes.setpoints,
            d_amplitude=sim.amplitudes.disturbances,
        )

    return Recommissioner(net_cfg.adapt.recommission, nominal, PILoops.from_config(cfg), patterns)
