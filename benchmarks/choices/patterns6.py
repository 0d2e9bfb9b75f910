"""Choices of the sixth round's "patterns" topic (issue 12): training on more than one pattern.

The paper (and ``edge train`` until now) repeats ONE 900-min random training pattern for all
cycles. ``train(..., pattern_every=K)`` runs a new pattern every K cycles instead (block 0 is the
seed's own pattern, blocks k >= 1 ``training_pattern(seed=s, index=k)``, a stream no integer seed
reaches: disjoint from the validation, adaptation and test scenarios). Validation seeds only
(test scenarios 1-8; for counting rare failures on Ogunnaike-Ray regulatory tests also the
extended validation seeds 9-40); training pattern seeds 0 and 1 (one network each, their tests
pooled, as coupled5.py does); never a test seed.

    nice -n 10 python benchmarks/choices/patterns6.py                  # MAIN (~12 min)
    python benchmarks/choices/patterns6.py --plants ogunnaike-ray --variants "every cycle" --extended
    python benchmarks/choices/patterns6.py --plants ogunnaike-ray --variants "every cycle" --cycles 220 \\
        --curve 55,110,165,220 --out benchmarks/results/choices_patterns6_curve.md

For each column and variant it trains the default preset plus the column's YAML for ``--cycles``
cycles, then runs the frozen network on the validation seeds of every test kind with the guard on
(the product's default) and off. Ratios are ISE / PI-alone ISE per output: mean, worst test, tests
with any output above 1.0, the guard's trips. ``--curve`` also tests (mixed, seeds 1-8) snapshots of
the network taken during training, and the training curve (mean training-cycle ratio per 10 cycles).
Writes benchmarks/results/choices_patterns6.md (or ``--out``).
"""

from __future__ import annotations

import argparse
import copy
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.choices.coupled import case_of, f3
from benchmarks.choices.coupled5 import evaluate_both
from benchmarks.control_quality import DEFAULT_PRESET, VALIDATION_SEEDS, Case
from edge.neural import NeuralController
from edge.training import CycleResult, pi_baseline, train
from sim.scenarios import Scenario, training_pattern

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_patterns6.md"
PLANTS = ("ogunnaike-ray", "wood-berry-1min", "wood-berry-3min", "vinante-luyben")
EXTENDED_SEEDS = list(range(9, 41))  # extended validation seeds (test scenarios), for counting rare failures
# variant -> pattern_every (0: the paper's one repeated pattern)
VARIANTS: dict[str, int] = {
    "one pattern (paper)": 0,
    "every cycle": 1,
    "every 10 cycles": 10,
}
MAIN = ["one pattern (paper)", "every cycle"]


def maker(case: Case, seed: int) -> Any:
    """Block b's training pattern for base seed ``seed``, with the column's step sizes."""
    sp, d = case.names

    def pattern(block: int) -> Scenario:
        return training_pattern(
            sp,
            d,
            seed=seed,
            index=block,
            dt=case.dt,
            sp_amplitude=case.sp_amplitude,
            d_amplitude=case.d_amplitude,
        )

    return pattern


def train_and_test(
    case: Case,
    every: int,
    cycles: int,
    seeds: Sequence[int],
    pattern_seed: int,
    extended: bool,
    curve: Sequence[int],
) -> dict[str, Any]:
    base = pi_baseline(case.plant, case.loops, dt=case.dt)
    cfg = case.config(DEFAULT_PRESET, base)
    aug = NeuralController(cfg, case.n_loops, case.n_dist, case.dt)
    aug.enable(learning=True, reason="training")
    snapshots: dict[int, NeuralController] = {}

    def progress(cr: CycleResult, total: int) -> None:
        if cr.cycle in curve and cr.cycle != total:
            snap = copy.deepcopy(aug)
            snap.mark_discontinuity()
            snapshots[cr.cycle] = snap

    t0 = time.perf_counter()
    if every:
        res = train(
            case.plant,
            case.loops,
            cfg,
            cycles,
            dt=case.dt,
            augment=aug,
            pattern_every=every,
            patterns=maker(case, pattern_seed),
            progress=progress,
        )
    else:
        res = train(
            case.plant,
            case.loops,
            cfg,
            cycles,
            dt=case.dt,
            augment=aug,
            pattern=case.pattern(pattern_seed),
            progress=progress,
        )
    wall = time.perf_counter() - t0
    if cycles in curve:
        snapshots[cycles] = aug
    ratios = np.array([c.ratio for c in res.cycles])
    out: dict[str, Any] = {
        "kinds": evaluate_both(case, aug, seeds),
        "train_s": wall,
        "rollbacks": aug.rollbacks,
        "state": aug.state.value,
        "ratios": ratios,
        "patterns": len({c.pattern for c in res.cycles}),
        "curve": {c: evaluate_both(case, snapshots[c], VALIDATION_SEEDS) for c in sorted(snapshots)},
    }
    if extended and "regulatory" in case.kinds():
        ext = case_with_kinds(case, ["regulatory"])
        out["extended"] = evaluate_both(ext, aug, EXTENDED_SEEDS)["regulatory"]
    return out


def case_with_kinds(case: Case, kinds: list[str]) -> Case:
    """The same case with only some test kinds (for the extended seeds)."""
    c = copy.copy(case)
    c.kinds = lambda: kinds  # type: ignore[method-assign]
    return c


def pooled(runs: list[dict[str, Any]], key: str) -> dict[str, dict[str, np.ndarray]]:
    """Per test kind, the runs' arrays (one network per training pattern seed) stacked."""
    return {
        kind: {k: np.concatenate([r[key][kind][k] for r in runs]) for k in runs[0][key][kind]} for kind in runs[0][key]
    }


def row(name: str, kind: str, k: dict[str, np.ndarray]) -> str:
    over_on = int(np.sum(np.any(k["on"] > 1.0, axis=1)))
    over_off = int(np.sum(np.any(k["off"] > 1.0, axis=1)))
    return (
        f"| {name} | {kind} | {f3(k['on'].mean(axis=0))} | {f3(k['on'].max(axis=0))} | {over_on} of {len(k['on'])} | "
        f"{int(k['trips'].sum())} | {f3(k['off'].mean(axis=0))} | {over_off} |"
    )


HEADER = [
    "| variant | test | guard on: mean | worst | > 1.0 | trips | guard off: mean | > 1.0 |",
    "|---|---|---|---|---|---|---|---|",
]


def parse(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", default=",".join(PLANTS), help=f"columns (comma-separated; {', '.join(PLANTS)})")
    ap.add_argument("--variants", default="", help=f"';'-separated (default: {'; '.join(MAIN)})")
    ap.add_argument("--cycles", type=int, default=110, help="training cycles of 900 min")
    ap.add_argument("--pattern-seeds", default="0,1", help="base training pattern seeds (0 and/or 1)")
    ap.add_argument("--seeds", type=int, default=len(VALIDATION_SEEDS), help="validation seeds per kind (1-8)")
    ap.add_argument("--extended", action="store_true", help="Ogunnaike-Ray regulatory also on seeds 9-40")
    ap.add_argument("--curve", default="", help="cycles at which to test snapshots (mixed, seeds 1-8)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    args.plants = [p for p in args.plants.split(",") if p]
    args.pattern_seeds = [int(v) for v in args.pattern_seeds.split(",") if v.strip()]
    if not args.pattern_seeds or any(v not in (0, 1) for v in args.pattern_seeds):
        ap.error("--pattern-seeds: 0 and/or 1 (the allowed training pattern seeds)")
    args.variants = [v.strip() for v in args.variants.split(";") if v.strip()] or MAIN
    for v in args.variants:
        if v not in VARIANTS:
            ap.error(f"unknown variant {v!r} (known: {', '.join(VARIANTS)})")
    for p in args.plants:
        if p not in PLANTS:
            ap.error(f"unknown plant {p!r} (known: {', '.join(PLANTS)})")
    if not 1 <= args.seeds <= len(VALIDATION_SEEDS):
        ap.error(f"--seeds must be 1-{len(VALIDATION_SEEDS)}")
    args.curve = [int(v) for v in args.curve.split(",") if v.strip()]
    if any(not 1 <= c <= args.cycles for c in args.curve):
        ap.error(f"--curve: cycles between 1 and {args.cycles}")
    return args


def main(argv: Sequence[str] | None = None) -> None:
    args = parse(argv)
    seeds = VALIDATION_SEEDS[: args.seeds]
    t0 = time.perf_counter()
    lines = [
        "# Choices, sixth round: training on more than one pattern (validation seeds only)\n",
        "Command: `nice -n 10 python benchmarks/choices/patterns6.py " + shlex.join(sys.argv[1:]) + "`\n",
        f"Validation seeds {list(seeds)}"
        + (
            f" (Ogunnaike-Ray regulatory also on extended validation seeds {EXTENDED_SEEDS[0]}-{EXTENDED_SEEDS[-1]})"
            if args.extended
            else ""
        )
        + f", base training pattern seeds {args.pattern_seeds} (one network each, their tests pooled), "
        f"{args.cycles} cycles; frozen network, default preset plus the column's YAML. Ratios ISE / PI-alone ISE "
        "per output (`y1 / y2 / ...`): mean, worst test, tests with any output above 1.0, guard on (the default) "
        "and off, the guard's trips.\n",
    ]
    for plant in args.plants:
        case = case_of(plant)
        lines += [f"## {plant}\n", *HEADER]
        notes: list[str] = []
        ext_lines: list[str] = []
        curve_lines: list[str] = []
        for variant in args.variants:
            every = VARIANTS[variant]
            runs = [
                train_and_test(case, every, args.cycles, seeds, s, args.extended, args.curve)
                for s in args.pattern_seeds
            ]
            kinds = pooled(runs, "kinds")
            for kind, k in kinds.items():
                lines.append(row(variant, kind, k))
            if "extended" in runs[0]:
                ext = {key: np.concatenate([r["extended"][key] for r in runs]) for key in runs[0]["extended"]}
                ext_lines.append(row(variant, "regulatory 9-40", ext))
                both = {key: np.concatenate([kinds["regulatory"][key], ext[key]]) for key in ext}
                ext_lines.append(row(variant, "regulatory 1-40", both))
            for ps, one in zip(args.pattern_seeds, runs):
                r = one["ratios"]
                tail = r[-10:].mean(axis=0)
                per10 = "; ".join(f"{c + 10}: {f3(r[c : c + 10].mean(axis=0))}" for c in range(0, len(r), 10))
                means = "; ".join(f"{k} {f3(v['on'].mean(axis=0))}" for k, v in one["kinds"].items())
                notes.append(
                    f"- {variant}, pattern seed {ps}: {one['patterns']} patterns, training {one['train_s']:.1f} s, "
                    f"{one['rollbacks']} rollbacks, final state {one['state']}, mean training ratio of the last 10 "
                    f"cycles {f3(tail)}; guard on: {means}"
                )
                notes.append(f"  - training curve (mean ratio per 10 cycles, cycle: ratio): {per10}")
            if runs[0]["curve"]:
                for c in runs[0]["curve"]:
                    mixed = {
                        key: np.concatenate([r["curve"][c]["mixed"][key] for r in runs])
                        for key in runs[0]["curve"][c]["mixed"]
                    }
                    curve_lines.append(row(f"{variant}, after {c} cycles", "mixed", mixed))
            print(plant, variant, {k: f3(v["on"].mean(axis=0)) for k, v in kinds.items()}, flush=True)
        lines += [""]
        if ext_lines:
            lines += ["Regulatory tests on the extended validation seeds:\n", *HEADER, *ext_lines, ""]
        if curve_lines:
            lines += ["Snapshots during training (mixed tests, seeds 1-8):\n", *HEADER, *curve_lines, ""]
        lines += notes + [""]
    lines.append(f"Wall time {time.perf_counter() - t0:.0f} s.\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines), encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
