"""Scenarios: setpoint and disturbance trajectories over time, piecewise constant.

A scenario is a table of change times and the values that hold from each change on, for
the setpoints (one per loop) and the disturbances (plant inputs the controller does not
manipulate). Piecewise-constant signals changing at sample instants keep the exact
discrete plant exact. Built-ins: servo steps, feed (regulatory) steps, the Lee & Park
training pattern (consecutive random setpoint steps on every loop plus consecutive
random feed steps, reproducible from a seed), and any table read from CSV so recorded
plant history can be replayed.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from edge.errors import ScenarioError

MIN = 60.0


@dataclass(frozen=True)
class Scenario:
    """Piecewise-constant setpoints and disturbances. Times in seconds from the start."""

    name: str
    setpoint_names: tuple[str, ...]
    disturbance_names: tuple[str, ...]
    times: np.ndarray  # strictly increasing change times, times[0] == 0
    setpoint_values: np.ndarray  # (len(times), n_setpoints)
    disturbance_values: np.ndarray  # (len(times), n_disturbances)
    duration: float

    def _row(self, t: float) -> int:
        return max(int(np.searchsorted(self.times, t + 1e-9, side="right")) - 1, 0)

    def table(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Setpoints and disturbances at many times at once: (len(times), n) arrays."""
        rows = np.maximum(np.searchsorted(self.times, np.asarray(times) + 1e-9, side="right") - 1, 0)
        return self.setpoint_values[rows], self.disturbance_values[rows]

    def setpoints(self, t: float) -> np.ndarray:
        return self.setpoint_values[self._row(t)].copy()

    def disturbances(self, t: float) -> np.ndarray:
        return self.disturbance_values[self._row(t)].copy()


def _table(
    name: str,
    sp_names: Sequence[str],
    d_names: Sequence[str],
    sp_changes: Sequence[list[tuple[float, float]]],
    d_changes: Sequence[list[tuple[float, float]]],
    duration: float,
) -> Scenario:
    """Build a scenario from per-signal lists of (time, value) changes; value 0 before any."""
    all_changes = list(sp_changes) + list(d_changes)
    times = sorted({0.0} | {t for changes in all_changes for t, _ in changes})
    values = np.zeros((len(times), len(all_changes)))
    for col, changes in enumerate(all_changes):
        current = 0.0
        pending = sorted(changes)
        idx = 0
        for row, t in enumerate(times):
            while idx < len(pending) and pending[idx][0] <= t + 1e-9:
                current = pending[idx][1]
                idx += 1
            values[row, col] = current
    n_sp = len(sp_changes)
    return Scenario(
        name=name,
        setpoint_names=tuple(sp_names),
        disturbance_names=tuple(d_names),
        times=np.asarray(times, dtype=float),
        setpoint_values=values[:, :n_sp],
        disturbance_values=values[:, n_sp:],
        duration=float(duration),
    )


def servo_step(
    sp_names: Sequence[str],
    d_names: Sequence[str],
    *,
    loop: int = 0,
    size: float = 1.0,
    at: float = 0.0,
    duration: float = 200 * MIN,
) -> Scenario:
    """A step of ``size`` on setpoint ``loop`` at time ``at``; all else at zero."""
    sp = [[(at, size)] if i == loop else [] for i in range(len(sp_names))]
    return _table(f"servo-step-{sp_names[loop]}", sp_names, d_names, sp, [[] for _ in d_names], duration)


def disturbance_step(
    sp_names: Sequence[str],
    d_names: Sequence[str],
    *,
    index: int = 0,
    size: float = 0.34,
    at: float = 0.0,
    duration: float = 200 * MIN,
) -> Scenario:
    """A step of ``size`` on disturbance ``index`` at ``at`` (default: Wood-Berry's 0.34 lb/min feed step)."""
    d = [[(at, size)] if i == index else [] for i in range(len(d_names))]
    return _table(f"disturbance-step-{d_names[index]}", sp_names, d_names, [[] for _ in sp_names], d, duration)


Amplitude = float | Sequence[float]


def _amplitudes(amplitude: Amplitude, n: int, what: str) -> list[float]:
    """One amplitude per signal: a number for all, or a list of n."""
    values = [float(amplitude)] * n if isinstance(amplitude, int | float) else [float(a) for a in amplitude]
    if len(values) != n or any(not (math.isfinite(a) and a >= 0) for a in values):
        raise ScenarioError(f"{what} amplitude needs one number >= 0 or {n} (one per signal), got {amplitude!r}")
    return values


def _random_steps(
    rng: np.random.Generator,
    duration: float,
    dt: float,
    hold: tuple[float, float],
    amplitude: float,
) -> list[tuple[float, float]]:
    """Consecutive steps to uniform random levels in [-amplitude, amplitude], held for
    a uniform random time in ``hold``, aligned to multiples of ``dt``."""
    changes: list[tuple[float, float]] = []
    t = 0.0
    while t < duration:
        changes.append((t, float(rng.uniform(-amplitude, amplitude))))
        t += max(dt, round(float(rng.uniform(*hold)) / dt) * dt)
    return changes


def training_pattern(
    sp_names: Sequence[str],
    d_names: Sequence[str],
    *,
    seed: int = 0,
    index: int = 0,
    duration: float = 900 * MIN,
    dt: float = MIN,
    sp_amplitude: Amplitude = 1.0,
    d_amplitude: Amplitude = 0.5,
    hold: tuple[float, float] = (60 * MIN, 150 * MIN),
    start_at_rest: bool = True,
) -> Scenario:
    """Lee & Park's pattern: consecutive random setpoint steps on each loop and
    consecutive random disturbance steps, reproducible from ``seed``.

    ``index`` numbers the patterns of a multi-pattern training (``edge.training.train``'s
    ``pattern_every``): index 0 is the pattern of ``seed`` itself; index k >= 1 draws from
    ``SeedSequence([seed, k])``, an entropy that no integer seed below 2^32 gives (numpy pads
    an integer seed n to the words [n, 0, ...]), so these patterns never coincide with a
    training, adaptation or test scenario drawn from an integer seed.

    Levels are uniform in +/-amplitude (1 mol% setpoints, 0.5 lb/min feed for the
    Wood-Berry column: inside what the PI can reach without saturating; one number for
    all signals or one per signal, for plants whose outputs have other scales), each held for
    60-150 min, changes on sample instants. With ``start_at_rest`` the first level of
    every signal is 0, so a repeated pattern starts where the previous cycle's plant
    was last asked to be only approximately; cycles are meant to be run back to back.
    """
    if index < 0:
        raise ScenarioError(f"training pattern index must be >= 0, got {index}")
    rng = np.random.default_rng(seed if index == 0 else [seed, index])
    sp_amp = _amplitudes(sp_amplitude, len(sp_names), "setpoint")
    d_amp = _amplitudes(d_amplitude, len(d_names), "disturbance")
    sp = [_random_steps(rng, duration, dt, hold, a) for a in sp_amp]
    d = [_random_steps(rng, duration, dt, hold, a) for a in d_amp]
    if start_at_rest:
        for changes in sp + d:
            changes[0] = (0.0, 0.0)
    name = f"training-seed{seed}" if index == 0 else f"training-seed{seed}.{index}"
    return _table(name, sp_names, d_names, sp, d, duration)


def servo_test(
    sp_names: Sequence[str],
    d_names: Sequence[str],
    *,
    seed: int,
    duration: float = 600 * MIN,
    dt: float = MIN,
    sp_amplitude: Amplitude = 1.0,
) -> Scenario:
    """Held-out servo test: random consecutive setpoint steps only (no disturbance)."""
    rng = np.random.default_rng(10_000 + seed)
    amp = _amplitudes(sp_amplitude, len(sp_names), "setpoint")
    sp = [_random_steps(rng, duration, dt, (50 * MIN, 120 * MIN), a) for a in amp]
    return _table(f"servo-test-seed{seed}", sp_names, d_names, sp, [[] for _ in d_names], duration)


def regulatory_test(
    sp_names: Sequence[str],
    d_names: Sequence[str],
    *,
    seed: int,
    duration: float = 600 * MIN,
    dt: float = MIN,
    d_amplitude: Amplitude = 0.5,
) -> Scenario:
    """Held-out regulatory test: random consecutive disturbance steps, setpoints at zero."""
    rng = np.random.default_rng(20_000 + seed)
    amp = _amplitudes(d_amplitude, len(d_names), "disturbance")
    d = [_random_steps(rng, duration, dt, (50 * MIN, 120 * MIN), a) for a in amp]
    return _table(f"regulatory-test-seed{seed}", sp_names, d_names, [[] for _ in sp_names], d, duration)


def mixed_test(
    sp_names: Sequence[str],
    d_names: Sequence[str],
    *,
    seed: int,
    duration: float = 600 * MIN,
    dt: float = MIN,
    sp_amplitude: Amplitude = 1.0,
    d_amplitude: Amplitude = 0.5,
) -> Scenario:
    """Held-out mixed test: random consecutive setpoint steps on every loop and random
    disturbance steps at once (the paper's training pattern and its Figs. 3-4 test both
    together), from a seed stream of its own (30000 + seed) so it never repeats a servo,
    regulatory or training pattern."""
    rng = np.random.default_rng(30_000 + seed)
    sp_amp = _amplitudes(sp_amplitude, len(sp_names), "setpoint")
    d_amp = _amplitudes(d_amplitude, len(d_names), "disturbance")
    sp = [_random_steps(rng, duration, dt, (50 * MIN, 120 * MIN), a) for a in sp_amp]
    d = [_random_steps(rng, duration, dt, (50 * MIN, 120 * MIN), a) for a in d_amp]
    return _table(f"mixed-test-seed{seed}", sp_names, d_names, sp, d, duration)


def from_csv(path: str | Path, sp_names: Sequence[str], d_names: Sequence[str]) -> Scenario:
    """Read a scenario from CSV with a header ``time, <setpoints...>, <disturbances...>``.

    ``time`` is in minutes unless the header says ``time_s``. Every named setpoint and
    disturbance must have a column; rows must have strictly increasing times starting
    at or after 0; values hold until the next row; lines starting with '#' are
    comments. The duration is the last row's time plus the last interval.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read scenario file: {exc.strerror or exc}") from exc
    rows = [line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise ScenarioError(f"{path}: scenario file is empty")
    reader = csv.reader(rows)
    header = [h.strip() for h in next(reader)]
    if not header or header[0] not in ("time", "time_min", "time_s"):
        raise ScenarioError(f"{path}:1: first column must be 'time' (minutes) or 'time_s' (seconds)")
    scale = 1.0 if header[0] == "time_s" else MIN
    missing = [n for n in [*sp_names, *d_names] if n not in header]
    if missing:
        raise ScenarioError(f"{path}:1: missing column(s) {', '.join(missing)}; header has {', '.join(header)}")
    cols = [header.index(n) for n in [*sp_names, *d_names]]
    times: list[float] = []
    values: list[list[float]] = []
    for lineno, row in enumerate(reader, start=2):
        if len(row) != len(header):
            raise ScenarioError(f"{path}:{lineno}: expected {len(header)} fields, got {len(row)}")
        try:
            numbers = [float(row[0]), *(float(row[c]) for c in cols)]
        except ValueError as exc:
            raise ScenarioError(f"{path}:{lineno}: not a number ({exc})") from exc
        if not all(math.isfinite(x) for x in numbers):
            raise ScenarioError(f"{path}:{lineno}: values must be finite")
        t = numbers[0] * scale
        if t < 0 or (times and t <= times[-1]):
            raise ScenarioError(f"{path}:{lineno}: times must start at >= 0 and increase strictly")
        times.append(t)
        values.append(numbers[1:])
    if not times:
        raise ScenarioError(f"{path}: scenario file has a header but no rows")
    if times[0] > 0:
        times.insert(0, 0.0)
        values.insert(0, [0.0] * len(cols))
    table = np.asarray(values, dtype=float)
    step = times[-1] - times[-2] if len(times) > 1 else MIN
    n_sp = len(sp_names)
    return Scenario(
        name=path.stem,
        setpoint_names=tuple(sp_names),
        disturbance_names=tuple(d_names),
        times=np.asarray(times),
        setpoint_values=table[:, :n_sp],
        disturbance_values=table[:, n_sp:],
        duration=times[-1] + step,
    )


@dataclass(frozen=True)
class ScenarioSpec:
    """A scenario spec with the step sizes of its random kinds (training and the tests): a
    plant whose outputs have other scales than Wood-Berry's (Ogunnaike-Ray: 0.1 mole fraction
    and 1 degC) needs other amplitudes, or every random pattern saturates its PI."""

    spec: str
    sp_amplitude: Amplitude = 1.0
    d_amplitude: Amplitude = 0.5


def parse_scenario_spec(
    spec: str,
    sp_names: Sequence[str],
    d_names: Sequence[str],
    *,
    dt: float = MIN,
    duration: float | None = None,
    sp_amplitude: Amplitude = 1.0,
    d_amplitude: Amplitude = 0.5,
) -> Scenario:
    """Build a scenario from a short spec, as written in YAML or on the command line.

    ``servo`` / ``servo:LOOP[:SIZE]``, ``regulatory`` / ``regulatory:DIST[:SIZE]``,
    ``training[:SEED]``, ``servo-test:SEED``, ``regulatory-test:SEED``, ``mixed-test:SEED``, ``csv:PATH``,
    ``none`` (everything at zero). LOOP and DIST are names or 1-based indices. The random kinds
    (training and the three tests) step setpoints within +/- ``sp_amplitude`` and disturbances
    within +/- ``d_amplitude`` (one number, or one per signal).
    """
    kind, _, rest = spec.strip().partition(":")
    args = [a for a in rest.split(":")] if rest else []

    def pick(names: Sequence[str], token: str, what: str) -> int:
        if token in names:
            return list(names).index(token)
        try:
            index = int(token) - 1
        except ValueError:
            raise ScenarioError(f"scenario {spec!r}: unknown {what} {token!r}; known: {', '.join(names)}") from None
        if not 0 <= index < len(names):
            raise ScenarioError(f"scenario {spec!r}: {what} index {token} out of range 1..{len(names)}")
        return index

    def number(token: str) -> float:
        try:
            value = float(token)
        except ValueError:
            raise ScenarioError(f"scenario {spec!r}: {token!r} is not a number") from None
        if not math.isfinite(value):
            raise ScenarioError(f"scenario {spec!r}: {token!r} is not finite")
        return value

    def integer(token: str) -> int:
        try:
            return int(token)
        except ValueError:
            raise ScenarioError(f"scenario {spec!r}: seed {token!r} is not an integer") from None

    extra: dict[str, Any] = {} if duration is None else {"duration": duration}
    if kind == "servo":
        loop = pick(sp_names, args[0], "setpoint") if args else 0
        size = number(args[1]) if len(args) > 1 else 1.0
        return servo_step(sp_names, d_names, loop=loop, size=size, **extra)
    if kind == "regulatory":
        if not d_names:
            raise ScenarioError(f"scenario {spec!r}: the plant has no disturbance inputs")
        index = pick(d_names, args[0], "disturbance") if args else 0
        size = number(args[1]) if len(args) > 1 else 0.34
        return disturbance_step(sp_names, d_names, index=index, size=size, **extra)
    if kind in ("training", "servo-test", "regulatory-test", "mixed-test"):
        seed = integer(args[0]) if args else 0
        if kind == "training":
            return training_pattern(
                sp_names, d_names, seed=seed, dt=dt, sp_amplitude=sp_amplitude, d_amplitude=d_amplitude, **extra
            )
        if kind == "servo-test":
            return servo_test(sp_names, d_names, seed=seed, dt=dt, sp_amplitude=sp_amplitude, **extra)
        if kind == "regulatory-test":
            return regulatory_test(sp_names, d_names, seed=seed, dt=dt, d_amplitude=d_amplitude, **extra)
        return mixed_test(
            sp_names, d_names, seed=seed, dt=dt, sp_amplitude=sp_amplitude, d_amplitude=d_amplitude, **extra
        )
    if kind == "csv":
        if not rest:
            raise ScenarioError("scenario 'csv:' needs a path, e.g. csv:history.csv")
        return from_csv(rest, sp_names, d_names)
    if kind == "none":
        return _table("none", sp_names, d_names, [[] for _ in sp_names], [[] for _ in d_names], duration or 200 * MIN)
    raise ScenarioError(
        f"unknown scenario {spec!r}; use servo[:LOOP[:SIZE]], regulatory[:DIST[:SIZE]], training[:SEED], "
        "servo-test:SEED, regulatory-test:SEED, mixed-test:SEED, csv:PATH or none"
    )
