"""Choices of the fifth round's "coupled" topic (issue 12): the Ogunnaike-Ray 3 x 3 column
(``config/ogunnaike-ray-neural.yaml``, credit ``coupled``, frozen network). Validation seeds
only (1-8), training pattern seed 0; never a test seed.

    nice -n 10 python benchmarks/choices/coupled5.py                      # every variant
    python benchmarks/choices/coupled5.py --variants "yaml now;unit steps (round 4)"
    python benchmarks/choices/coupled5.py --plants wood-berry-1min,wood-berry-3min,vinante-luyben --variants "yaml now"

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
from edge.neural import NeuralController
from edge.neural.guard import GuardVerdict, PerformanceGuard
from edge.training import pi_baseline, train

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_coupled5.md"
PLANTS = ("ogunnaike-ray", "wood-berry-1min", "wood-berry-3min", "vinante-luyben")

# what each variant sets beside the preset and the YAML; "unit_steps" records the guard's and
# the supervisor's PI-only step responses with unit steps, as before this round
VARIANTS: dict[str, dict[str, Any]] = {
    "unit steps (round 4)": {"unit_steps": True},
    "yaml now": {},
}
DEFAULT_VARIANTS = {
    "ogunnaike-ray": list(VARIANTS),
    "wood-berry-1min": ["yaml now"],
    "wood-berry-3min": ["yaml now"],
    "vinante-luyben": ["yaml now"],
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


def run_variant(case: Case, variant: str, cycles: int, seeds: Sequence[int]) -> dict[str, Any]:
    settings = dict(VARIANTS[variant])
    unit = bool(settings.pop("unit_steps", False))
    with step_size(1.0 if unit else training._STEP):
        base = pi_baseline(case.plant, case.loops, dt=case.dt)
        cfg = case.config(DEFAULT_PRESET, base, **settings)
        t0 = time.perf_counter()
        res = train(case.plant, case.loops, cfg, cycles, dt=case.dt, pattern=case.pattern())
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


def parse(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", default="ogunnaike-ray", help=f"columns to run (comma-separated; {', '.join(PLANTS)})")
    ap.add_argument("--variants", default="", help="variants (';'-separated; default: DEFAULT_VARIANTS)")
    ap.add_argument("--cycles", type=int, default=110, help="training cycles of 900 min")
    ap.add_argument("--seeds", type=int, default=len(VALIDATION_SEEDS), help="validation seeds per kind (1-8)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    args.plants = [p for p in args.plants.split(",") if p]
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
        "Command: `" + " ".join(["nice -n 10 python benchmarks/choices/coupled5.py", *sys.argv[1:]]) + "`\n",
        f"Validation seeds {list(seeds)}, training pattern seed 0, {args.cycles} cycles; frozen network. Ratios ISE / "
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
            r = run_variant(case, variant, args.cycles, seeds)
            for kind, k in r["kinds"].items():
                over_on = int(np.sum(np.any(k["on"] > 1.0, axis=1)))
                over_off = int(np.sum(np.any(k["off"] > 1.0, axis=1)))
                lines.append(
                    f"| {variant} | {kind} | {f3(k['on'].mean(axis=0))} | {f3(k['on'].max(axis=0))} | {over_on} | "
                    f"{int(k['trips'].sum())} | {f3(k['off'].mean(axis=0))} | {over_off} | {f3(k['margin'].max(axis=0))} |"
                )
            notes.append(
                f"- {variant}: training {r['train_s']:.1f} s, {r['rollbacks']} rollbacks, final state {r['state']}, "
                f"worst training cycle {r['worst_cycle']:.3f} x PI, last {f3(r['last_cycle'])}; learning step "
                f"{r['cost']:.1f} us (median)"
            )
            print(plant, variant, {k: f3(v["on"].mean(axis=0)) for k, v in r["kinds"].items()}, flush=True)
        lines += [""] + notes + [""]
    lines.append(f"Wall time {time.perf_counter() - t0:.0f} s.\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines), encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
