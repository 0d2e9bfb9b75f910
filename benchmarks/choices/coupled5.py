"""Choices of the fifth round's "coupled" topic (issue 12): the Ogunnaike-Ray 3 x 3 column
(``config/ogunnaike-ray-neural.yaml``, credit ``coupled``, frozen network). Validation seeds
only (1-8), training pattern seed 0; never a test seed.

    nice -n 10 python benchmarks/choices/coupled5.py          # MAIN variants, training patterns 0 and 1 (~8 min)
    python benchmarks/choices/coupled5.py --variants "spans r, d;decouple 1" --out benchmarks/results/x.md
    python benchmarks/choices/coupled5.py --plants none --verdicts   # the guard's trip rules compared

For each column and variant it trains the default preset plus what the column's YAML sets
(plus the variant's settings) for ``--cycles`` cycles of the training pattern, then runs the
frozen network on the validation seeds of every test kind twice: with the performance guard
on (the product's default) and off. Ratios are ISE / PI-alone ISE per output: mean, worst
test, tests with any output above 1.0, and the guard's trips. For every test with the guard
on it also records the guard's closest approach to a trip, max over its checks of
(actual - trip_ratio x predicted) / (tolerance x isolated) per loop (a trip when above 1).
Writes benchmarks/results/choices_coupled5.md.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import shlex
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import edge.training as training
from benchmarks.choices.coupled import case_of, f3, learning_step_us
from benchmarks.control_quality import DEFAULT_PRESET, VALIDATION_SEEDS, Case, fresh_copy, net, run
from edge.neural import NeuralConfig, NeuralController
from edge.neural.guard import GuardVerdict, PerformanceGuard
from edge.training import pi_action_energy, pi_baseline, pi_pulse_responses, train

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_coupled5.md"
PLANTS = ("ogunnaike-ray", "wood-berry-1min", "wood-berry-3min", "vinante-luyben")

# what each variant sets beside the preset and the YAML (config/ogunnaike-ray-neural.yaml now sets
# credit coupled, credit_decouple 3 and span r 0.1 / 0.1 / 1); "unit_steps" records the guard's
# and the supervisor's PI-only step responses with unit steps, as before this round; "energy"
# weights the coupled credit with other energies (an experiment, ``prepared``)
# "yaml now" in a variant's name: the YAML as it was while exploring, output_fraction 0.6 (the
# preset's); the YAML's final 0.5 was chosen last ("yaml final"); every variant but that pins 0.6
Y6: dict[str, Any] = {"output_fraction": 0.6}
ROUND4: dict[str, Any] = {"span": {}, "credit_decouple": None, **Y6}  # the YAML of round 4: credit coupled only
SPAN_R: dict[str, Any] = {"span": {"r": [0.1, 0.1, 1.0]}, **Y6}
VARIANTS: dict[str, dict[str, Any]] = {
    "unit steps (round 4 yaml)": {**ROUND4, "unit_steps": True},
    "round 4 yaml": ROUND4,
    # the credited errors decoupled (credit_decouple: the damping of the Gauss-Newton step)
    "decouple 0": {**ROUND4, "credit_decouple": 0.0},
    "decouple 0.3": {**ROUND4, "credit_decouple": 0.3},
    "decouple 1": {**ROUND4, "credit_decouple": 1.0},
    "decouple 3": {**ROUND4, "credit_decouple": 3.0},
    # the network's input spans = the column's setpoint (and disturbance) ranges, those of its
    # training pattern and tests: 0.1 / 0.1 / 1 (and 0.5 / 1); the preset's span is 1 for every signal
    "spans r": {**SPAN_R, "credit_decouple": None},
    "spans r, d": {"span": {"r": [0.1, 0.1, 1.0], "d": [0.5, 1.0]}, "credit_decouple": None, **Y6},
    "spans r, decouple 1": {**SPAN_R, "credit_decouple": 1.0},
    "yaml now (spans r, decouple 3)": {**Y6},
    "yaml final (spans r, decouple 3, output_fraction 0.5)": {},
    # the servo topic's feed-forward path on the announced change (docs/neural/round5-servo.md), as
    # config/woodberry-neural.yaml and config/vinante-luyben-neural.yaml set it (chosen by the lead)
    "yaml final + feed-forward path": {"ff_horizon": 2, "ff_rate": 3, "ff_bound": 2, "ff_decay": 0},
    "spans r, decouple 10": {**SPAN_R, "credit_decouple": 10.0},
    # more leakage on the disturbance path (the preset: 2e-5 on d, 3e-4 on r)
    "spans r, d decay 1e-4": {**SPAN_R, "credit_decouple": None, "decay_by_signal": {"r": 3e-4, "d": 1e-4}},
    "spans r, d decay 3e-4": {**SPAN_R, "credit_decouple": None, "decay_by_signal": {"r": 3e-4, "d": 3e-4}},
    # round 4's bound and horizon choices, again with the spans and the decoupling
    "yaml now, output_fraction 0.4": {"output_fraction": 0.4},
    "yaml now, output_fraction 1.0": {"output_fraction": 1.0},
    "yaml now, output_fraction 0.3": {"output_fraction": 0.3},
    "yaml now, output_fraction 0.5": {"output_fraction": 0.5},
    "yaml now, output_fraction 0.4, horizon 120 min": {"output_fraction": 0.4, "credit_horizon": "120 min"},
    "yaml now, horizon 60 min": {**Y6, "credit_horizon": "60 min"},
    "yaml now, horizon 120 min": {**Y6, "credit_horizon": "120 min"},
    # the guard trips only on an excess judged on 3 checks (30 min) in a row
    "yaml now, guard persist 3": {**Y6, "guard": {"persist": 3}},
    "round 4 yaml, guard persist 3": {**ROUND4, "guard": {"persist": 3}},
    "credit response (round 4's rejected)": {**ROUND4, "credit": "response"},
    "credit response, guard persist 3": {**ROUND4, "credit": "response", "guard": {"persist": 3}},
    "yaml now, d decay 1e-4": {**Y6, "decay_by_signal": {"r": 3e-4, "d": 1e-4}},
    "yaml now, d decay 3e-4": {**Y6, "decay_by_signal": {"r": 3e-4, "d": 3e-4}},
    # each loop's error weighted by 1/E_r + 1/E_d: its PI-only P energies on the pattern's setpoint
    # steps alone and on its disturbance steps alone (the servo and regulatory ratios both count)
    "split energies": {**ROUND4, "energy": "split"},
    "split energies, decouple 1": {**ROUND4, "credit_decouple": 1.0, "energy": "split"},
}
# what runs without --variants (about 8 min); the others: --variants, see docs/neural/round5-coupled.md
MAIN = [
    "round 4 yaml",
    "decouple 3",
    "spans r",
    "spans r, decouple 1",
    "yaml now (spans r, decouple 3)",
    "yaml final (spans r, decouple 3, output_fraction 0.5)",
]
# networks the guard's verdict rules are compared on (``--verdicts``): the column's own, one from
# the other allowed training pattern, and two of round 4's rejected ones that do end above PI
VERDICT_NETWORKS: dict[str, tuple[str, dict[str, Any], int]] = {
    "round 4 yaml": ("ogunnaike-ray", ROUND4, 0),
    "round 4 yaml, pattern seed 1": ("ogunnaike-ray", ROUND4, 1),
    "yaml now": ("ogunnaike-ray", Y6, 0),
    "yaml now, pattern seed 1": ("ogunnaike-ray", Y6, 1),
    "credit response (round 4's rejected)": ("ogunnaike-ray", {**ROUND4, "credit": "response"}, 0),
    "decouple 0 (rejected)": ("ogunnaike-ray", {**ROUND4, "credit_decouple": 0.0}, 0),
    "wood-berry-1min": ("wood-berry-1min", {}, 0),
    "wood-berry-3min": ("wood-berry-3min", {}, 0),
    "vinante-luyben": ("vinante-luyben", {}, 0),
}
DEFAULT_VARIANTS = {
    "ogunnaike-ray": ["unit steps (round 4 yaml)", *MAIN],
    "wood-berry-1min": ["yaml final (spans r, decouple 3, output_fraction 0.5)"],
    "wood-berry-3min": ["yaml final (spans r, decouple 3, output_fraction 0.5)"],
    "vinante-luyben": ["yaml final (spans r, decouple 3, output_fraction 0.5)"],
}


@contextmanager
def step_size(size: float) -> Iterator[None]:
    """The size of the recorded PI-only bump tests (``edge.training._STEP``) for a while."""
    old = training._STEP
    training._STEP = size
    try:
        yield
    finally:
        training._STEP = old


def record_margins(guard: PerformanceGuard) -> list[np.ndarray]:
    """Wrap one guard's judgement so every check's margin per loop is kept (an instrument of
    this script, not of the product)."""
    seen: list[np.ndarray] = []
    judge: Callable[[], GuardVerdict] = guard._judge

    def judged() -> GuardVerdict:
        if guard._n_done > guard.hold_blocks:
            k = min(guard._n_done, guard.n_blocks)
            used = guard._blocks[:k].sum(axis=0)
            isolated = guard._unit_ise @ guard._exc_blocks[:k].sum(axis=0)
            excess = used[0] - guard.cfg.trip_ratio * used[1]
            scale = guard.cfg.tolerance * isolated
            seen.append(np.where(scale > 0, excess / np.where(scale > 0, scale, 1.0), 0.0))
        return judge()

    guard._judge = judged  # type: ignore[method-assign]
    return seen


def evaluate_both(case: Case, aug: NeuralController, seeds: Sequence[int]) -> dict[str, dict[str, Any]]:
    """Per kind: ratios guard on / off (seeds x outputs), trips, largest margin per test."""
    n = case.n_loops
    out: dict[str, dict[str, Any]] = {}
    for kind in case.kinds():
        on, off, trips, margins = [], [], [], []
        for seed in seeds:
            sc = case.scenario(kind, seed)
            pi = run(case.loops.controller(), case.build(), sc).ise[:n]
            a = fresh_copy(aug, False)
            assert a.perf_guard is not None
            seen = record_margins(a.perf_guard)
            on.append(run(case.loops.controller(a), case.build(), sc).ise[:n] / pi)
            trips.append(a.perf_guard.trips > 0)
            margins.append(np.max(seen, axis=0) if seen else np.zeros(n))
            off.append(run(case.loops.controller(fresh_copy(aug, False, guard=False)), case.build(), sc).ise[:n] / pi)
        out[kind] = {"on": np.array(on), "off": np.array(off), "trips": np.array(trips), "margin": np.array(margins)}
    return out


def split_energy(case: Case, pattern_seed: int = 0) -> np.ndarray:
    """E with 1/E = 1/E_r + 1/E_d: each loop's PI-only P + D energy on the training pattern's
    setpoint steps alone (E_r) and on its disturbance steps alone (E_d), recorded on the simulator.
    A loop the disturbances barely move (Ogunnaike-Ray's y1) then weighs as its regulatory ratio
    does, not as its share of the mixed pattern."""
    sc = case.pattern(pattern_seed)
    only_r = dataclasses.replace(sc, disturbance_values=np.zeros_like(sc.disturbance_values))
    only_d = dataclasses.replace(sc, setpoint_values=np.zeros_like(sc.setpoint_values))
    e_r = pi_action_energy(case.build(), case.loops, only_r)
    e_d = pi_action_energy(case.build(), case.loops, only_d)
    return np.asarray(1.0 / (1.0 / e_r + 1.0 / e_d), dtype=float)


def prepared(case: Case, cfg: NeuralConfig, energy: str, pattern_seed: int = 0) -> NeuralController:
    """A fresh network whose coupled credit is weighted with other energies (an experiment)."""
    aug = NeuralController(cfg, case.n_loops, case.n_dist, case.dt)
    aug.enable(learning=True, reason="training")
    h = pi_pulse_responses(case.build(), case.loops, horizon=cfg.credit_horizon, full=True)
    assert energy == "split"
    aug.set_credit_responses(h, "simulator", energy=split_energy(case, pattern_seed))
    return aug


def run_variant(
    case: Case, variant: str, cycles: int, seeds: Sequence[int], pattern_seeds: Sequence[int] = (0,)
) -> dict[str, Any]:
    """One network per training pattern seed; their tests pooled (networks x seeds rows)."""
    runs = [train_and_test(case, variant, cycles, seeds, s) for s in pattern_seeds]
    kinds = {
        kind: {key: np.concatenate([r["kinds"][kind][key] for r in runs]) for key in runs[0]["kinds"][kind]}
        for kind in runs[0]["kinds"]
    }
    return {**runs[0], "kinds": kinds, "runs": runs}


def train_and_test(case: Case, variant: str, cycles: int, seeds: Sequence[int], pattern_seed: int) -> dict[str, Any]:
    settings = dict(VARIANTS[variant])
    unit = bool(settings.pop("unit_steps", False))
    energy = settings.pop("energy", None)
    with step_size(1.0 if unit else training._STEP):
        base = pi_baseline(case.plant, case.loops, dt=case.dt)
        cfg = case.config(DEFAULT_PRESET, base, **settings)
        t0 = time.perf_counter()
        start = prepared(case, cfg, energy, pattern_seed) if energy else None
        pattern = case.pattern(pattern_seed)
        res = train(case.plant, case.loops, cfg, cycles, dt=case.dt, pattern=pattern, augment=start)
        wall = time.perf_counter() - t0
    aug = net(res)
    curve = np.array([c.ratio for c in res.cycles])
    return {
        "kinds": evaluate_both(case, aug, seeds),
        "train_s": wall,
        "rollbacks": aug.rollbacks,
        "state": aug.state.value,
        "worst_cycle": float(curve.max()) if len(curve) else float("nan"),
        "last_cycle": curve[-1] if len(curve) else np.array([]),
        "cost": learning_step_us(case, aug),
    }


def shadow_margins(guard: PerformanceGuard, traj: Any, n: int) -> np.ndarray:
    """A fresh copy of ``guard`` fed a run's r, y, d (the run made with the guard off): the
    margin per loop at each of its checks, (checks x loops); a trip rule is then a function of it."""
    g = copy.deepcopy(guard)
    g.restart()
    seen = record_margins(g)
    for k in range(len(traj.t)):
        g.observe(traj.r[k], traj.y[k], traj.d[k])
    return np.array(seen) if seen else np.zeros((0, n))


def trips_loop(m: np.ndarray) -> bool:
    """The guard as it is: any loop's margin above 1 at any check."""
    return bool(np.any(m > 1.0))


def trips_persist(m: np.ndarray, checks: int = 3) -> bool:
    """Any loop's margin above 1 on ``checks`` consecutive checks."""
    over = m > 1.0
    run_len = np.zeros(m.shape[1])
    for row in over:
        run_len = np.where(row, run_len + 1, 0)
        if np.any(run_len >= checks):
            return True
    return False


def trips_total(m: np.ndarray) -> bool:
    """The sum over loops of the margins above 1 (each loop's excess in units of its own
    tolerance: the coupled credit's objective, sum_i ISE_i / ISE_PI,i, judged as one)."""
    return bool(np.any(m.sum(axis=1) > 1.0)) if len(m) else False


RULES: dict[str, Callable[[np.ndarray], bool]] = {
    "per loop (now)": trips_loop,
    "per loop, 3 checks running": trips_persist,
    "sum over loops": trips_total,
}


def verdict_section(cycles: int, seeds: Sequence[int]) -> list[str]:
    """For each network and test (guard off), whether each rule would trip, against whether the
    test ends above PI on any output (a trip is then right) or not (a false trip)."""
    lines = [
        "## The guard's verdict rules (shadow guard on guard-off runs)\n",
        "A trip is right on a test that ends above 1.0 x PI on some output with the guard off, false on one that "
        "does not. Per network: tests ending above PI, then per rule the right / false trips.\n",
        "| network | tests | end above PI | " + " | ".join(RULES) + " |",
        "|---|---|---|" + "---|" * len(RULES),
    ]
    for name, (plant, settings, pattern_seed) in VERDICT_NETWORKS.items():
        case = case_of(plant)
        base = pi_baseline(case.plant, case.loops, dt=case.dt)
        cfg = case.config(DEFAULT_PRESET, base, **settings)
        aug = net(train(case.plant, case.loops, cfg, cycles, dt=case.dt, pattern=case.pattern(pattern_seed)))
        assert aug.perf_guard is not None
        n, bad, total = case.n_loops, 0, 0
        right = dict.fromkeys(RULES, 0)
        false = dict.fromkeys(RULES, 0)
        for kind in case.kinds():
            for seed in seeds:
                sc = case.scenario(kind, seed)
                pi = run(case.loops.controller(), case.build(), sc).ise[:n]
                traj = run(case.loops.controller(fresh_copy(aug, False, guard=False)), case.build(), sc)
                above = bool(np.any(traj.ise[:n] / pi > 1.0))
                m = shadow_margins(aug.perf_guard, traj, n)
                total += 1
                bad += above
                for rule, trips in RULES.items():
                    if trips(m):
                        right[rule] += above
                        false[rule] += not above
        cells = [f"{right[r]} / {false[r]}" for r in RULES]
        lines.append(f"| {name} | {total} | {bad} | " + " | ".join(cells) + " |")
        print("verdicts", name, bad, total, right, false, flush=True)
    return lines + [""]


def parse(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", default="ogunnaike-ray", help=f"columns to run (comma-separated; {', '.join(PLANTS)})")
    ap.add_argument("--variants", default="", help="variants (';'-separated; default: DEFAULT_VARIANTS)")
    ap.add_argument("--cycles", type=int, default=110, help="training cycles of 900 min")
    ap.add_argument(
        "--pattern-seeds",
        default="0,1",
        help="training pattern seeds, one network each (0 and 1 allowed; tests pooled)",
    )
    ap.add_argument("--seeds", type=int, default=len(VALIDATION_SEEDS), help="validation seeds per kind (1-8)")
    ap.add_argument("--verdicts", action="store_true", help="also compare the guard's trip rules (VERDICT_NETWORKS)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    args.plants = [p for p in args.plants.split(",") if p and p != "none"]
    args.pattern_seeds = [int(v) for v in args.pattern_seeds.split(",") if v.strip()]
    if not args.pattern_seeds or any(v not in (0, 1) for v in args.pattern_seeds):
        ap.error("--pattern-seeds: 0 and/or 1 (the allowed training pattern seeds)")
    args.variants = [v.strip() for v in args.variants.split(";") if v.strip()]
    for v in args.variants:
        if v not in VARIANTS:
            ap.error(f"unknown variant {v!r} (known: {', '.join(VARIANTS)})")
    for p in args.plants:
        if p not in PLANTS:
            ap.error(f"unknown plant {p!r} (known: {', '.join(PLANTS)})")
    if not 1 <= args.seeds <= len(VALIDATION_SEEDS):
        ap.error(f"--seeds must be 1-{len(VALIDATION_SEEDS)}")
    return args


def main(argv: Sequence[str] | None = None) -> None:
    args = parse(argv)
    seeds = VALIDATION_SEEDS[: args.seeds]
    t0 = time.perf_counter()
    lines = [
        "# Choices, fifth round: the coupled column (validation seeds only)\n",
        "Command: `nice -n 10 python benchmarks/choices/coupled5.py " + shlex.join(sys.argv[1:]) + "`\n",
        f"Validation seeds {list(seeds)}, training pattern seeds {args.pattern_seeds} (one network each, their tests "
        f"pooled), {args.cycles} cycles; frozen network. Ratios ISE / "
        "PI-alone ISE per output (`y1 / y2 / ...`): mean over the seeds, worst test, tests with any output above "
        "1.0; guard on (the default) and off; trips; the guard's largest margin (a trip above 1), worst test.\n",
    ]
    for plant in args.plants:
        case = case_of(plant)
        lines += [
            f"## {plant}\n",
            "| variant | test | guard on: mean | worst | > 1.0 | trips | guard off: mean | > 1.0 | largest margin |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        notes = []
        for variant in args.variants or DEFAULT_VARIANTS[plant]:
            r = run_variant(case, variant, args.cycles, seeds, args.pattern_seeds)
            for kind, k in r["kinds"].items():
                over_on = int(np.sum(np.any(k["on"] > 1.0, axis=1)))
                over_off = int(np.sum(np.any(k["off"] > 1.0, axis=1)))
                lines.append(
                    f"| {variant} | {kind} | {f3(k['on'].mean(axis=0))} | {f3(k['on'].max(axis=0))} | {over_on} | "
                    f"{int(k['trips'].sum())} | {f3(k['off'].mean(axis=0))} | {over_off} | {f3(k['margin'].max(axis=0))} |"
                )
            for ps, one in zip(args.pattern_seeds, r["runs"]):
                means = "; ".join(f"{k} {f3(v['on'].mean(axis=0))}" for k, v in one["kinds"].items())
                notes.append(
                    f"- {variant}, pattern seed {ps}: training {one['train_s']:.1f} s, {one['rollbacks']} rollbacks, "
                    f"final state {one['state']}, worst training cycle {one['worst_cycle']:.3f} x PI, last "
                    f"{f3(one['last_cycle'])}; learning step {one['cost']:.1f} us (median); guard on: {means}"
                )
            print(plant, variant, {k: f3(v["on"].mean(axis=0)) for k, v in r["kinds"].items()}, flush=True)
        lines += [""] + notes + [""]
    if args.verdicts:
        lines += verdict_section(args.cycles, seeds)
    lines.append(f"Wall time {time.perf_counter() - t0:.0f} s.\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines), encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
