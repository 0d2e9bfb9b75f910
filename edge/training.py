"""Training on the simulator: the paper's 900-minute pattern, repeated back to back.

``train`` runs the learning controller (PI + network) on one plant and, beside it, PI
alone on an identical plant with the same pattern, so every cycle reports the network's
ISE and the PI-only ISE *of the same cycle*. The plant is never reset between cycles:
each cycle starts where the last one ended, as in continuous operation.

``pi_baseline`` measures the supervisor's PI-only reference (ISE per unit step squared
of every setpoint and disturbance, with the network off) on the simulator, which is
what a commissioning engineer's bump tests would give on a real unit.

The PI loops come from a ``PILoops`` (a builder called once per controller the trainer
runs: the learning one, the PI-only shadow, one per bump test, since a PID carries state).
``PILoops.from_config`` builds them with ``edge.build``, exactly as ``edge run`` does, so
a configuration trains the PI it will run with (rate limit, derivative, setpoint weight,
tracking time, initial output and all).

This module is application layer (it drives the simulator in ``sim/``); the control
logic it trains (``edge.neural``) imports nothing from there.

The PI-only shadow is deterministic and the pattern repeats, so once two consecutive
shadow cycles give the same ISE (to 1e-12 relative, noise-free plant only) the shadow
stops running and its last ISE is reused: this halves training time without changing
any reported number beyond that tolerance. With several patterns (``pattern_every``) the
shadow runs the same new pattern as the learning controller, and the shortcut holds only
within a block of cycles on one pattern (it restarts at every new pattern; with a new
pattern every cycle the shadow runs every cycle).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from edge.controller import FailSafe, MultiLoopController, NeuralAugment
from edge.neural.augment import NeuralController, NeuralState
from edge.neural.config import NeuralConfig
from edge.pid import PID, Tunings
from sim.closed_loop import Trajectory, simulate
from sim.plant import FOPDTMatrix
from sim.plant_config import PlantOptions
from sim.scenarios import MIN, Scenario, disturbance_step, servo_step, training_pattern

if TYPE_CHECKING:
    from edge.config import AppConfig


@dataclass(frozen=True)
class PILoops:
    """Builds fresh PI loops (and their fail-safes) for each controller the trainer runs."""

    pids: Callable[[], list[PID]]
    failsafes: Callable[[], list[FailSafe]] | None = None  # default: FailSafe() per loop

    @classmethod
    def from_config(cls, cfg: AppConfig) -> PILoops:
        """The loops of a configuration, built by ``edge.build`` as ``edge run`` builds them."""
        from edge.build import build_failsafes, build_pids

        return cls(lambda: build_pids(cfg), lambda: build_failsafes(cfg))

    def controller(self, neural: NeuralAugment | None = None) -> MultiLoopController:
        """New PI loops (+ optional network) in a controller, as the runtime builds it."""
        pids = self.pids()
        failsafes = self.failsafes() if self.failsafes is not None else [FailSafe() for _ in pids]
        return MultiLoopController(pids, failsafes, neural)


def wood_berry_loops(dt: float, out_limit: float = 2.0) -> PILoops:
    """Wood & Berry's PI tunings (Kc 0.2 / -0.04, tauI 4.44 / 2.67 min), outputs +/- out_limit."""
    tunings = [Tunings(0.2, 4.44 * MIN), Tunings(-0.04, 2.67 * MIN)]
    return PILoops(lambda: [PID(t, dt, out_min=-out_limit, out_max=out_limit) for t in tunings])


def _loop_count(loops: PILoops, dt: float) -> int:
    """Number of loops; their sample period must be the plant's."""
    pids = loops.pids()
    if any(p.dt != dt for p in pids):
        raise ValueError(f"the PI loops run at {pids[0].dt:g} s but the plant at {dt:g} s")
    return len(pids)


def _plant(plant: PlantOptions | FOPDTMatrix, dt: float | None) -> FOPDTMatrix:
    if isinstance(plant, FOPDTMatrix):
        return copy.deepcopy(plant)
    if dt is None:
        raise ValueError("give the sample period dt to build a plant from PlantOptions")
    return plant.build(dt)


def _names(plant: FOPDTMatrix, n_loops: int) -> tuple[list[str], list[str]]:
    sp = [f"r_{name}" for name in plant.output_names[:n_loops]]
    d = plant.input_names[n_loops:]
    return sp, list(d)


# size of the setpoint and disturbance bump tests (linear plant: scaled to one); small, so
# the PI outputs stay inside their limits on every column. Kept apart from the Un bump's
# ``_BUMP`` below (the same size): benchmarks/choices/coupled5.py sets this one alone to 1
# to reproduce the unit steps recorded before the fifth round
_STEP = 1e-3


def pi_baseline(
    plant: PlantOptions | FOPDTMatrix,
    loops: PILoops,
    *,
    dt: float | None = None,
    duration: float = 300 * MIN,
) -> list[list[float]]:
    """PI-only ISE per unit step^2: rows loops, columns setpoints then disturbances.

    Measured with a small step (``_STEP``) and scaled to one, as a bump test is: a unit step
    can saturate the PI outputs on a column whose outputs have other scales (Ogunnaike-Ray:
    a unit step of r1 is 10 x the test steps and drives u3 to its limit), and the reference
    is meant for superposition of steps of any size."""
    proto = _plant(plant, dt)
    n = _loop_count(loops, proto.dt)
    sp, d = _names(proto, n)
    steps = int(round(duration / proto.dt))
    cols: list[np.ndarray] = []
    scenarios = [servo_step(sp, d, loop=i, size=_STEP) for i in range(n)]
    scenarios += [disturbance_step(sp, d, index=j, size=_STEP) for j in range(len(d))]
    for sc in scenarios:
        p = copy.deepcopy(proto)
        p.reset()
        traj = simulate(p, loops.controller(), sc, steps)
        cols.append(traj.ise / (_STEP * _STEP))
    return np.column_stack(cols).tolist()


def pi_step_responses(
    plant: PlantOptions | FOPDTMatrix,
    loops: PILoops,
    *,
    dt: float | None = None,
    duration: float = 300 * MIN,
) -> np.ndarray:
    """PI-only closed-loop error responses e = r - y to unit steps, for the performance guard.

    Shape (loops, setpoints + disturbances, samples): entry [i, j, k] is loop i's error k
    samples after a unit step of setpoint / disturbance j at sample 0, network off (the
    bump tests of commissioning, here on the simulator; ``pi_baseline`` is their ISE).
    Measured with a step of ``_STEP`` and scaled to one (a unit step saturates the PI on
    Ogunnaike-Ray, and the guard superposes these responses for steps of any size: its
    prediction for loop 1 on servo tests was 12 % low, for loop 3 50 x too high).
    """
    proto = _plant(plant, dt)
    n = _loop_count(loops, proto.dt)
    sp, d = _names(proto, n)
    steps = int(round(duration / proto.dt))
    scenarios = [servo_step(sp, d, loop=i, size=_STEP, duration=duration) for i in range(n)]
    scenarios += [disturbance_step(sp, d, index=j, size=_STEP, duration=duration) for j in range(len(d))]
    out = np.zeros((n, len(scenarios), steps))
    for j, sc in enumerate(scenarios):
        p = copy.deepcopy(proto)
        p.reset()
        traj = simulate(p, loops.controller(), sc, steps)
        out[:, j, :] = (traj.r - traj.y)[:, :n].T / _STEP
    return out


class _UnBump:
    """A network stand-in whose output on one loop is ``size`` at sample ``at`` only (a
    pulse) or from ``at`` on (a step), zero elsewhere: a bump test of a PI output bias."""

    def __init__(self, n_loops: int, loop: int, at: int, size: float, *, step: bool) -> None:
        self.n, self.loop, self.at, self.size, self.is_step, self.k = n_loops, loop, at, size, step, 0

    def step(self, inputs: object) -> np.ndarray:
        un = np.zeros(self.n)
        if self.k == self.at or (self.is_step and self.k > self.at):
            un[self.loop] = self.size
        self.k += 1
        return un


_BUMP_AT, _BUMP = 1, 1e-3  # the bump's sample and size (linear plant: scaled to one)


def _bump_each_un(proto: FOPDTMatrix, loops: PILoops, samples: int, *, step: bool) -> list[Trajectory]:
    """One PI-only closed-loop run per loop, with a bump of size 1e-3 (scaled to one by the
    callers) on that loop's Un at sample 1 and everything else at rest."""
    n = _loop_count(loops, proto.dt)
    sp, d = _names(proto, n)
    runs = []
    for j in range(n):
        p = copy.deepcopy(proto)
        p.reset()
        sc = servo_step(sp, d, loop=0, size=0.0, duration=(samples + 1) * proto.dt)
        runs.append(simulate(p, loops.controller(_UnBump(n, j, _BUMP_AT, _BUMP, step=step)), sc, samples))
    return runs


def _pi_alone(plant: FOPDTMatrix, loops: PILoops, pattern: Scenario) -> tuple[Trajectory, int]:
    """PI alone over one cycle of ``pattern`` (and the number of loops)."""
    p = _plant(plant, None)
    n = _loop_count(loops, p.dt)
    p.reset()
    return simulate(p, loops.controller(), pattern, int(round(pattern.duration / p.dt))), n


def pi_pulse_responses(
    plant: PlantOptions | FOPDTMatrix,
    loops: PILoops,
    *,
    dt: float | None = None,
    horizon: float = 30 * MIN,
    full: bool = False,
) -> np.ndarray:
    """The PI-only closed-loop responses of Up + Ud to a unit pulse of Un, for the neural
    controller's credit: each loop's to its own Un (loops x samples, ``credit: response``),
    or with ``full`` the whole matrix, entry [i, j] loop i's Up + Ud after a pulse of Un_j
    (loops x loops x samples, ``credit: coupled``). A bump test of the PI output bias, here
    on the simulator (measured with a small pulse, scaled to one)."""
    proto = _plant(plant, dt)
    length = max(2, int(round(horizon / proto.dt)))
    runs = _bump_each_un(proto, loops, length + _BUMP_AT, step=False)
    n = len(runs)
    out = np.zeros((n, n, length))
    for j, traj in enumerate(runs):
        out[:, j, :] = (traj.up + traj.ud)[_BUMP_AT : _BUMP_AT + length, :n].T / _BUMP
    return out if full else out[np.arange(n), np.arange(n)]


def pi_action_energy(plant: FOPDTMatrix, loops: PILoops, pattern: Scenario) -> np.ndarray:
    """Each loop's sum of (Up + Ud)^2 over one cycle of ``pattern``, PI alone: the scale of
    each loop's error in ``credit: coupled`` (for a P action, Kc_i^2 x the PI-only ISE of
    loop i, so weighting by its inverse makes the credit descend sum_i ISE_i / ISE_PI,i)."""
    return _action_energy(*_pi_alone(plant, loops, pattern))


def _action_energy(traj: Trajectory, n: int) -> np.ndarray:
    act = (traj.up + traj.ud)[:, :n]
    return np.asarray((act * act).sum(axis=0), dtype=float)


def _u_span(traj: Trajectory, n: int) -> np.ndarray:
    u = traj.u[:, :n]
    return np.asarray(np.abs(u - u[0]).max(axis=0), dtype=float)


def own_shares(matrix: np.ndarray, energy: np.ndarray) -> np.ndarray:
    """For each Un_j, the share of its weighted effect (sum over samples of H_ij^2 / E_i,
    the weights of ``credit: coupled``) that lands on its own loop: near 1, learning loop by
    loop sees what Un_j does; far below 0.5, most of it goes to other loops and only
    ``credit: coupled`` credits it (Ogunnaike-Ray: 0.09 / 0.35 / 0.98)."""
    w = (matrix * matrix).sum(axis=2) / np.asarray(energy, dtype=float)[:, None]
    return np.asarray(np.diag(w) / w.sum(axis=0), dtype=float)


def pi_u_span(plant: FOPDTMatrix, loops: PILoops, pattern: Scenario) -> np.ndarray:
    """Each loop's largest |U_j(k) - U_j(0)| over one cycle of ``pattern``, PI alone: how far
    each actuator has to move for that pattern, the scale of ``output_range: pattern``."""
    return _u_span(*_pi_alone(plant, loops, pattern))


def pi_pattern_scales(
    plant: FOPDTMatrix, loops: PILoops, patterns: Sequence[Scenario]
) -> tuple[np.ndarray, np.ndarray]:
    """What commissioning records from the training patterns, over several: the mean of their
    ``pi_action_energy`` (the expected P + D energy of a cycle, the coupled credit's weights)
    and the median of their ``pi_u_span`` (a typical actuator travel: each span is one
    pattern's extreme, and some patterns drive an actuator to its limit). For one pattern,
    exactly that pattern's two values. Why several: on Ogunnaike-Ray the loops' energies of
    training patterns 0 and 1 weigh y1 against y3 3.4 x apart (y3's energy 685 against 1626),
    which is most of the 2.7 x between their networks on regulatory y1 (round6-patterns.md)."""
    energies, spans = [], []
    for sc in patterns:
        run = _pi_alone(plant, loops, sc)  # one PI-only run gives both
        energies.append(_action_energy(*run))
        spans.append(_u_span(*run))
    if not energies:
        raise ValueError("pi_pattern_scales needs at least one pattern")
    return np.asarray(np.mean(energies, axis=0), dtype=float), np.asarray(np.median(spans, axis=0), dtype=float)


def pi_un_step_responses(
    plant: PlantOptions | FOPDTMatrix, loops: PILoops, *, dt: float | None = None, duration: float = 300 * MIN
) -> np.ndarray:
    """PI-only closed-loop error responses e = r - y to a unit step of each loop's Un
    (loops x loops x samples): entry [i, l, m] is loop i's error m + 1 samples after Un_l
    stepped (index 0 is the first sample whose measurement the step can have moved), for
    the plant-change detector (``edge.neural.adapt``): a bump test of the PI output bias,
    here on the simulator (measured with a small step, scaled to one)."""
    proto = _plant(plant, dt)
    length = max(2, int(round(duration / proto.dt)))
    runs = _bump_each_un(proto, loops, length + _BUMP_AT + 1, step=True)
    n = len(runs)
    out = np.zeros((n, n, length))
    for j, traj in enumerate(runs):
        out[:, j, :] = (traj.r - traj.y)[_BUMP_AT + 1 : _BUMP_AT + 1 + length, :n].T / _BUMP
    return out


def adapt_responses(
    plant: PlantOptions | FOPDTMatrix, loops: PILoops, *, dt: float | None = None, duration: float = 300 * MIN
) -> np.ndarray:
    """What the plant-change detector predicts the closed-loop error with: the PI-only error
    responses to unit steps of every setpoint and disturbance (``pi_step_responses``) and of
    every loop's Un (``pi_un_step_responses``), loops x inputs x samples."""
    steps = pi_step_responses(plant, loops, dt=dt, duration=duration)
    return np.concatenate([steps, pi_un_step_responses(plant, loops, dt=dt, duration=duration)], axis=1)


def estimate_dead_times(
    plant: PlantOptions | FOPDTMatrix,
    n_loops: int,
    *,
    dt: float | None = None,
    duration: float = 120 * MIN,
    threshold: float = 0.01,
) -> list[float]:
    """Each loop's dead time (u_i -> y_i) from an open-loop bump test, in seconds.

    A unit step on u_i with every other input at rest; the estimate is k dt when the first
    sample at which |y_i| exceeds ``threshold`` x its largest value in the test is (k+1) dt
    (a lag adds about threshold x tau). Sampled, so it is known to one sample only: a true
    dead time in [k dt, (k+1) dt) gives k dt (Wood-Berry at 1 min: 1 and 3 min exactly;
    Ogunnaike-Ray's 2.6 min gives 2 min). What a commissioning engineer's bump test on the
    unit gives; here on the simulator (``edge train`` reports it beside the declared
    ``dead_time``).
    """
    proto = _plant(plant, dt)
    steps = int(round(duration / proto.dt))
    out: list[float] = []
    for i in range(n_loops):
        p = copy.deepcopy(proto)
        p.reset()
        u = np.zeros(p.n_inputs)
        u[i] = 1.0
        y = np.array([p.step(u)[i] for _ in range(steps)])  # y[k] is the output at (k+1) dt
        peak = float(np.abs(y).max())
        if peak == 0.0:
            raise ValueError(f"loop {i + 1}: its output does not answer its manipulated variable")
        first = int(np.argmax(np.abs(y) > threshold * peak))  # first sample (k+1) dt with a response
        out.append(first * proto.dt)
    return out


@dataclass
class CycleResult:
    cycle: int
    ise: np.ndarray  # per output, PI + network
    ise_pi: np.ndarray  # per output, PI alone, same cycle
    state: str
    rollbacks: int
    u_max: float  # largest |U| of the cycle
    y_max: float  # largest |Y| of the cycle
    seconds: float
    pattern: int = 0  # index of the cycle's training pattern (``train``'s ``pattern_every``)

    @property
    def ratio(self) -> np.ndarray:
        return self.ise / self.ise_pi


@dataclass
class TrainResult:
    cycles: list[CycleResult] = field(default_factory=list)
    augment: NeuralController | None = None
    controller: MultiLoopController | None = None
    plant: FOPDTMatrix | None = None
    loops: PILoops | None = None
    pattern: Scenario | None = None
    wall_seconds: float = 0.0

    @property
    def ise(self) -> np.ndarray:
        return np.array([c.ise for c in self.cycles])

    @property
    def ise_pi(self) -> np.ndarray:
        return np.array([c.ise_pi for c in self.cycles])


ProgressCallback = Callable[[CycleResult, int], None]
PatternMaker = Callable[[int], Scenario]  # block index -> that block's training pattern


def train(
    plant: PlantOptions | FOPDTMatrix,
    loops: PILoops,
    cfg: NeuralConfig,
    cycles: int,
    *,
    seed: int = 0,
    dt: float | None = None,
    augment: NeuralController | None = None,
    pattern: Scenario | None = None,
    progress: ProgressCallback | None = None,
    shadow: bool = True,
    baseline: bool = True,
    pattern_every: int = 0,
    patterns: PatternMaker | None = None,
    first_block: int = 0,
) -> TrainResult:
    """Repeat the 900-minute training pattern ``cycles`` times, learning online.

    ``pattern_every`` 0 (default) is the paper's scheme: one pattern for every cycle. With
    ``pattern_every`` K >= 1 every block of K cycles runs a new pattern, ``patterns(b)`` for
    block b (default: ``training_pattern(seed=seed, index=b)``, the seed's own pattern first,
    then patterns from a stream no integer seed reaches, see ``training_pattern``); ``pattern``,
    when given, must then be left out (block 0 is ``patterns(0)``). What commissioning records
    from the pattern (``pi_action_energy`` for ``credit: coupled``, ``pi_u_span`` for the output
    bounds) then comes from every pattern the training runs (``pi_pattern_scales``: the mean
    energy, the median span), so the credit's weights and the bounds are those of the training's
    distribution of patterns, not of one draw; the checkpoint records them as before (same
    arrays, other values). The supervisor's reference and the guard's responses are from bump
    tests (no pattern); the supervisor's calibration takes the first judged windows as before,
    whichever patterns they hold.

    ``first_block`` (``pattern_every`` >= 1 only) starts the stream at block ``first_block``
    instead of 0: cycle c runs ``patterns(first_block + c // pattern_every)`` and reports that
    index, so a training continued from its checkpoint (``augment``) goes on with new patterns
    (``edge train`` passes the number of blocks the checkpoint has trained on). A network that
    already carries commissioning data (the checkpoint's credit energies and U spans) keeps
    them, as before; only data it lacks are recorded, from the patterns this call runs.

    ``augment`` continues training an existing network (e.g. loaded from a checkpoint);
    else a fresh one is built from ``cfg``. ``progress(cycle_result, cycles)`` is called
    after every cycle (the CLI's progress bar). ``shadow=False`` skips the PI-only run
    (ise_pi is then NaN). With ``baseline`` (default), a supervisor without a PI-only
    reference gets one from ``pi_baseline`` on this plant before training, so the
    checkpoint saved afterwards carries it to the runtime (see ``load_checkpoint``).
    """
    if cycles < 0:
        raise ValueError("cycles must be >= 0")
    if pattern_every < 0:
        raise ValueError("pattern_every must be >= 0 (0: one pattern for every cycle)")
    if pattern_every and pattern is not None:
        raise ValueError("give the patterns with ``patterns`` (block 0 is patterns(0)), not ``pattern``")
    if first_block < 0 or (first_block and not pattern_every):
        raise ValueError(f"first_block must be >= 0, and 0 unless pattern_every >= 1 (got {first_block})")
    start = time.perf_counter()
    p = _plant(plant, dt)
    n = _loop_count(loops, p.dt)
    if p.n_inputs - n < 0 or p.n_outputs < n:
        raise ValueError(f"the plant has {p.n_outputs} outputs and {p.n_inputs} inputs; {n} loops do not fit")
    sp, d = _names(p, n)
    if pattern_every and patterns is None:

        def patterns(block: int) -> Scenario:
            return training_pattern(sp, d, seed=seed, index=block, dt=p.dt)

    if pattern_every:
        assert patterns is not None
        blocks = [patterns(first_block + b) for b in range(max(1, -(-cycles // pattern_every)))]
    else:
        blocks = [pattern or training_pattern(sp, d, seed=seed, dt=p.dt)]
    scenario = blocks[0]
    steps = int(round(scenario.duration / p.dt))
    net = augment or NeuralController(cfg, n, len(d), p.dt)
    if augment is None and net.state is not NeuralState.LEARNING:
        # initial_state is how `edge run` starts; a network built here is built to learn
        net.enable(learning=True, reason="training")
    if baseline and net.supervisor is not None and net.supervisor.baseline is None:
        net.supervisor.set_baseline(pi_baseline(p, loops), "simulator")
    guard = net.perf_guard
    if baseline and guard is not None and guard.responses is None:
        guard.set_responses(pi_step_responses(p, loops, duration=guard.cfg.response_time), "simulator")
    adapt = net.adapt
    if baseline and adapt is not None and adapt.cfg.enabled and adapt.responses is None:
        adapt.set_responses(adapt_responses(p, loops, duration=adapt.cfg.response_time), "simulator")
    if baseline and net.safe and net.cfg.credit == "response" and net.credit_responses is None:
        net.set_credit_responses(pi_pulse_responses(p, loops, horizon=net.cfg.credit_horizon), "simulator")
    need_energy = baseline and net.safe and net.cfg.credit == "coupled" and net.credit_matrix is None
    need_span = baseline and net.safe and net.cfg.output_range != "alpha" and net.u_span is None
    if need_energy or need_span:
        energy, span = pi_pattern_scales(p, loops, blocks)
        if need_energy:
            matrix = pi_pulse_responses(p, loops, horizon=net.cfg.credit_horizon, full=True)
            net.set_credit_responses(matrix, "simulator", energy=energy)
        if need_span:
            net.set_output_range(span, "simulator")
    # on the simulator the network may be worse than PI while it learns: the guard waits
    suspended, net.guard_suspended = net.guard_suspended, True
    ctl = loops.controller(net)
    ref_plant = copy.deepcopy(p)
    ref_ctl = loops.controller()
    periodic = not np.any(p._noise > 0)
    last_pi: np.ndarray | None = None
    settled = False
    result = TrainResult(augment=net, controller=ctl, plant=p, loops=loops, pattern=scenario)
    block = 0
    for c in range(cycles):
        t_cycle = time.perf_counter()
        if pattern_every and c // pattern_every != block:
            # a new pattern: its cycles start where the last pattern's ended (continuous
            # operation), and the PI-only shadow runs again until it repeats within this block
            block = c // pattern_every
            scenario = blocks[block]
            steps = int(round(scenario.duration / p.dt))
            last_pi, settled = None, False
        traj = simulate(p, ctl, scenario, steps)
        if not shadow:
            ise_pi = np.full(n, np.nan)
        elif settled and last_pi is not None:
            ise_pi = last_pi
        else:
            ise_pi = simulate(ref_plant, ref_ctl, scenario, steps).ise[:n]
            if periodic and last_pi is not None and np.allclose(ise_pi, last_pi, rtol=1e-12, atol=0):
                settled = True
            last_pi = ise_pi
        cr = CycleResult(
            cycle=c + 1,
            ise=traj.ise[:n],
            ise_pi=ise_pi,
            state=net.state.value,
            rollbacks=net.rollbacks,
            u_max=float(np.abs(traj.u).max()),
            y_max=float(np.abs(traj.y).max()),
            seconds=time.perf_counter() - t_cycle,
            pattern=first_block + block,
        )
        result.cycles.append(cr)
        if progress is not None:
            progress(cr, cycles)
    net.guard_suspended = suspended
    net.mark_discontinuity()
    result.wall_seconds = time.perf_counter() - start
    return result
