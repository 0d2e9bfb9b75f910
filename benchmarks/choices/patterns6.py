"""Choices of the sixth round's "patterns" topic (issue 12): training on more than one pattern.

The paper (and ``edge train`` until now) repeats ONE 900-min random training pattern for all
cycles. ``train(..., pattern_every=K)`` runs a new pattern every K cycles instead (block 0 is the
seed's own pattern, blocks k >= 1 ``training_pattern(seed=s, index=k)``, a stream no integer seed
reaches: disjoint from the validation, adaptation and test scenarios). Validation seeds only
(test scenarios 1-8; for counting rare failures on Ogunnaike-Ray regulatory tests also the
extended validation seeds 9-40); training pattern seeds 0 and 1 (one network each, their tests
pooled, as coupled5.py does); never a test seed.

    nice -n 10 python benchmarks/choices/patterns6.py        # DEFAULT_VARIANTS on the four columns (~8 min)
    python benchmarks/choices/patterns6.py --plants ogunnaike-ray --variants "every cycle" --trips --seeds 1 \
        --out benchmarks/results/choices_patterns6_trips.md                  # when and why the guard trips
    python benchmarks/choices/patterns6.py --variants "every cycle, 220 cycles" --curve 55,110,165 \
        --out benchmarks/results/choices_patterns6_curve.md                  # learning curve

For each column and variant it trains the default preset plus the column's YAML for ``--cycles``
cycles, then runs the frozen network on the validation seeds of every test kind with the guard on
(the product's default) and off. Ratios are ISE / PI-alone ISE per output: mean, worst test, tests
with any output above 1.0, the guard's trips. ``--curve`` also tests (seeds 1-8) snapshots of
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
from benchmarks.choices.coupled5 import evaluate_both, shadow_margins
from benchmarks.control_quality import DEFAULT_PRESET, VALIDATION_SEEDS, Case, fresh_copy, run
from edge.neural import NeuralController
from edge.training import (
    CycleResult,
    pi_action_energy,
    pi_baseline,
    pi_pattern_scales,
    pi_pulse_responses,
    pi_u_span,
    train,
)
from sim.scenarios import Scenario, training_pattern

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_patterns6.md"
PLANTS = ("ogunnaike-ray", "wood-berry-1min", "wood-berry-3min", "vinante-luyben")
EXTENDED_SEEDS = list(range(9, 41))  # extended validation seeds (test scenarios), for counting rare failures
# variant -> pattern_every (0: the paper's one repeated pattern) and what it sets beside the preset and the
# column's YAML ("cycles": a training length other than --cycles)
VARIANTS: dict[str, dict[str, Any]] = {
    "one pattern (paper)": {"every": 0},
    "every cycle": {"every": 1},
    "every 10 cycles": {"every": 10},
    "every 5 cycles": {"every": 5},
    "every cycle, 220 cycles": {"every": 1, "cycles": 220},
    "one pattern, 220 cycles": {"every": 0, "cycles": 220},
    # the guard trips only on an excess judged on 3 checks (30 min) in a row (round 5's option, default 1)
    "one pattern, guard persist 3": {"every": 0, "guard": {"persist": 3}},
    "every cycle, guard persist 3": {"every": 1, "guard": {"persist": 3}},
    # what commissioning records from the patterns (coupled credit energies, U spans of the output bounds):
    # ``train`` with several patterns takes them from every pattern it runs (mean energy, median span);
    # "commission": N presets them from the first N patterns of the base seed's stream instead (1: the
    # base pattern alone, as the first version of the option did)
    "every cycle, commissioning from block 0": {"every": 1, "commission": 1},
    "one pattern, commissioning 20": {"every": 0, "commission": 20},
    "every cycle, commissioning 20": {"every": 1, "commission": 20},
}
MAIN = ["one pattern (paper)", "every cycle"]
# what runs without --variants (about 8 min)
DEFAULT_VARIANTS = {
    "ogunnaike-ray": [*MAIN, "every cycle, commissioning from block 0", "one pattern, commissioning 20"],
    "wood-berry-1min": MAIN,
    "wood-berry-3min": MAIN,
    "vinante-luyben": MAIN,
}
EXTENDED_PLANTS = ("ogunnaike-ray",)  # where --extended (on by default) adds seeds 9-40 to the regulatory tests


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
    variant: str,
    cycles: int,
    seeds: Sequence[int],
    pattern_seed: int,
    extended: bool,
    curve: Sequence[int],
    trips: bool = False,
    extended_all: bool = False,
) -> dict[str, Any]:
    settings = dict(VARIANTS[variant])
    every = int(settings.pop("every"))
    cycles = int(settings.pop("cycles", cycles))
    commission = settings.pop("commission", None)
    base = pi_baseline(case.plant, case.loops, dt=case.dt)
    cfg = case.config(DEFAULT_PRESET, base, **settings)
    aug = NeuralController(cfg, case.n_loops, case.n_dist, case.dt)
    aug.enable(learning=True, reason="training")
    if commission is not None:
        commissioned(case, aug, [maker(case, pattern_seed)(k) for k in range(int(commission))])
    snapshots: dict[int, NeuralController] = {}

    def progress(cr: CycleResult, total: int) -> None:
        if cr.cycle in curve and cr.cycle != total:
            snap = copy.deepcopy(aug)
            snap.mark_discontinuity()
            snapshots[cr.cycle] = snap

    t0 = time.perf_counter()
    how: dict[str, Any] = (
        {"pattern_every": every, "patterns": maker(case, pattern_seed)}
        if every
        else {"pattern": case.pattern(pattern_seed)}
    )
    res = train(case.plant, case.loops, cfg, cycles, dt=case.dt, augment=aug, progress=progress, **how)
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
    ext_kinds = case.kinds() if extended_all else ["regulatory"] if extended and case.name in EXTENDED_PLANTS else []
    if ext_kinds:
        out["extended"] = evaluate_both(case_with_kinds(case, ext_kinds), aug, EXTENDED_SEEDS)
    if trips and "regulatory" in case.kinds():
        out["trips"] = trip_rows(case, aug, [*VALIDATION_SEEDS, *EXTENDED_SEEDS], f"{variant}, pattern {pattern_seed}")
    return out


def commissioned(case: Case, aug: NeuralController, patterns: Sequence[Scenario]) -> None:
    """Record on ``aug`` what ``train`` records from its one pattern, from several: the coupled
    credit's PI-only P + D energies (their mean over the patterns) and the U spans of the output
    bounds (their median), before ``train`` (which then keeps them)."""
    plant = case.build()
    if aug.safe and aug.cfg.credit == "coupled":
        energy = np.mean([pi_action_energy(plant, case.loops, sc) for sc in patterns], axis=0)
        matrix = pi_pulse_responses(plant, case.loops, horizon=aug.cfg.credit_horizon, full=True)
        aug.set_credit_responses(matrix, "simulator", energy=energy)
    if aug.safe and aug.cfg.output_range != "alpha":
        aug.set_output_range(np.median([pi_u_span(plant, case.loops, sc) for sc in patterns], axis=0), "simulator")


def trip_rows(case: Case, aug: NeuralController, seeds: Sequence[int], label: str) -> list[str]:
    """For each regulatory test on which the guard trips: when (the first check whose margin exceeds 1,
    from a shadow guard fed the guard-off run), on which loops, the feed steps until then, and the
    network's ISE ratio to PI alone (guard off) up to the trip and at the end, and the guard-on end."""
    n = case.n_loops
    out = []
    for seed in seeds:
        sc = case.scenario("regulatory", seed)
        pi = run(case.loops.controller(), case.build(), sc)
        on_net = fresh_copy(aug, False)
        on = run(case.loops.controller(on_net), case.build(), sc)
        assert on_net.perf_guard is not None
        if not on_net.perf_guard.trips:
            continue
        off = run(case.loops.controller(fresh_copy(aug, False, guard=False)), case.build(), sc)
        assert aug.perf_guard is not None
        m = shadow_margins(aug.perf_guard, off, n)
        first = int(np.argmax(np.any(m > 1.0, axis=1))) if np.any(m > 1.0) else -1
        t_trip = (first + 1) * aug.perf_guard.cfg.check_every
        k = int(round(t_trip / case.dt))
        loops = ",".join(str(i + 1) for i in np.flatnonzero(m[first] > 1.0)) if first >= 0 else "?"
        e_pi = np.cumsum((pi.r - pi.y)[:, :n] ** 2, axis=0)
        e_off = np.cumsum((off.r - off.y)[:, :n] ** 2, axis=0)
        at_trip = e_off[k - 1] / np.where(e_pi[k - 1] > 0, e_pi[k - 1], 1.0)
        steps = [
            f"{t / 60:.0f}: " + "/".join(f"{v:.2f}" for v in sc.disturbance_values[i])
            for i, t in enumerate(sc.times)
            if t < t_trip
        ]
        out.append(
            f"| {label} | {seed} | {t_trip / 60:.0f} | {loops} | {'; '.join(steps)} | {f3(at_trip)} | "
            f"{f3(off.ise[:n] / pi.ise[:n])} | {f3(on.ise[:n] / pi.ise[:n])} |"
        )
    return out


def scale_lines(case: Case, seeds: Sequence[int], n_patterns: int = 110) -> list[str]:
    """What commissioning records from single patterns and from a multi-pattern training: each loop's
    PI-only P + D energy and U span on the base pattern, their range over the first 20 patterns of the
    stream, and the mean energy / median span over ``n_patterns`` (what ``train`` records for a new
    pattern every cycle over that many cycles)."""
    plant = case.build()
    lines = [
        "| base seed | quantity | base pattern | first 20 patterns: min - max | over 110: mean energy / median span |",
        "|---|---|---|---|---|",
    ]
    for seed in seeds:
        mk = maker(case, seed)
        patterns = [mk(k) for k in range(n_patterns)]
        energy = np.array([pi_action_energy(plant, case.loops, sc) for sc in patterns])
        span = np.array([pi_u_span(plant, case.loops, sc) for sc in patterns])
        e_mean, s_med = pi_pattern_scales(plant, case.loops, patterns)
        for name, v, whole in (("P + D energy", energy, e_mean), ("U span", span, s_med)):
            rng = " / ".join(f"{lo:.4g}-{hi:.4g}" for lo, hi in zip(v[:20].min(axis=0), v[:20].max(axis=0)))
            lines.append(f"| {seed} | {name} | {g4(v[0])} | {rng} | {g4(whole)} |")
    return lines + [""]


def g4(v: np.ndarray) -> str:
    return " / ".join(f"{x:.4g}" for x in v)


TRIP_HEADER = [
    "| network | seed | trip at (min) | loops | feed d1/d2 from (min) | guard off: ratio until the trip | "
    "guard off: end | guard on: end |",
    "|---|---|---|---|---|---|---|---|",
]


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
    ap.add_argument("--variants", default="", help="';'-separated (default: DEFAULT_VARIANTS; 'none': no training)")
    ap.add_argument("--cycles", type=int, default=110, help="training cycles of 900 min")
    ap.add_argument("--pattern-seeds", default="0,1", help="base training pattern seeds (0 and/or 1)")
    ap.add_argument("--seeds", type=int, default=len(VALIDATION_SEEDS), help="validation seeds per kind (1-8)")
    ap.add_argument(
        "--extended",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="Ogunnaike-Ray's regulatory tests also on the extended validation seeds 9-40 (default on)",
    )
    ap.add_argument("--extended-all", action="store_true", help="every plant's every test kind also on seeds 9-40")
    ap.add_argument("--trips", action="store_true", help="list the guard's trips on regulatory tests (seeds 1-40)")
    ap.add_argument("--scales", action="store_true", help="also tabulate the commissioning data of the patterns")
    ap.add_argument("--curve", default="", help="cycles at which to test snapshots (seeds 1-8)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    args.plants = [p for p in args.plants.split(",") if p]
    args.pattern_seeds = [int(v) for v in args.pattern_seeds.split(",") if v.strip()]
    if not args.pattern_seeds or any(v not in (0, 1) for v in args.pattern_seeds):
        ap.error("--pattern-seeds: 0 and/or 1 (the allowed training pattern seeds)")
    args.variants = [v.strip() for v in args.variants.split(";") if v.strip()]
    for v in args.variants:
        if v not in VARIANTS and args.variants != ["none"]:
            ap.error(f"unknown variant {v!r} (known: {', '.join(VARIANTS)})")
    for p in args.plants:
        if p not in PLANTS:
            ap.error(f"unknown plant {p!r} (known: {', '.join(PLANTS)})")
    if not 1 <= args.seeds <= len(VALIDATION_SEEDS):
        ap.error(f"--seeds must be 1-{len(VALIDATION_SEEDS)}")
    args.curve = [int(v) for v in args.curve.split(",") if v.strip()]
    if any(c < 1 for c in args.curve):
        ap.error("--curve: cycles >= 1")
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
            f" (every test kind also on the extended validation seeds {EXTENDED_SEEDS[0]}-{EXTENDED_SEEDS[-1]})"
            if args.extended_all
            else f" (Ogunnaike-Ray regulatory also on extended validation seeds {EXTENDED_SEEDS[0]}-{EXTENDED_SEEDS[-1]})"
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
        lines += [f"## {plant}\n"]
        if args.scales:
            lines += ["What commissioning records, per loop (PI alone on the training patterns):\n"]
            lines += scale_lines(case, args.pattern_seeds)
        lines += [*HEADER] if args.variants != ["none"] else []
        notes: list[str] = []
        ext_lines: list[str] = []
        curve_lines: list[str] = []
        trip_lines: list[str] = []
        for variant in [] if args.variants == ["none"] else args.variants or DEFAULT_VARIANTS[plant]:
            runs = [
                train_and_test(
                    case, variant, args.cycles, seeds, s, args.extended, args.curve, args.trips, args.extended_all
                )
                for s in args.pattern_seeds
            ]
            kinds = pooled(runs, "kinds")
            for kind, k in kinds.items():
                lines.append(row(variant, kind, k))
            if "extended" in runs[0]:
                for kind, ext in pooled(runs, "extended").items():
                    ext_lines.append(row(variant, f"{kind} 9-40", ext))
                    both = {key: np.concatenate([kinds[kind][key], ext[key]]) for key in ext}
                    ext_lines.append(row(variant, f"{kind} 1-40", both))
            for ps, one in zip(args.pattern_seeds, runs):
                r = one["ratios"]
                tail = r[-10:].mean(axis=0)
                per10 = "; ".join(f"{c + 10}: {f3(r[c : c + 10].mean(axis=0))}" for c in range(0, len(r), 10))
                means = "; ".join(
                    f"{k} {f3(v['on'].mean(axis=0))} (off {f3(v['off'].mean(axis=0))})" for k, v in one["kinds"].items()
                )
                notes.append(
                    f"- {variant}, pattern seed {ps}: {len(r)} cycles, {one['patterns']} patterns, training {one['train_s']:.1f} s, "
                    f"{one['rollbacks']} rollbacks, final state {one['state']}, mean training ratio of the last 10 "
                    f"cycles {f3(tail)}; guard on (off): {means}"
                )
                notes.append(f"  - training curve (mean ratio per 10 cycles, cycle: ratio): {per10}")
            for one in runs:
                trip_lines += one.get("trips", [])
            if runs[0]["curve"]:
                for c in runs[0]["curve"]:
                    for kind, k in pooled([r["curve"] for r in runs], c).items():
                        curve_lines.append(row(f"{variant}, after {c} cycles", kind, k))
            print(plant, variant, {k: f3(v["on"].mean(axis=0)) for k, v in kinds.items()}, flush=True)
        lines += [""]
        if ext_lines:
            lines += ["Tests on the extended validation seeds:\n", *HEADER, *ext_lines, ""]
        if args.trips:
            lines += ["The guard's trips on regulatory tests (seeds 1-40):\n", *TRIP_HEADER, *trip_lines, ""]
        if curve_lines:
            lines += ["Snapshots during training (seeds 1-8):\n", *HEADER, *curve_lines, ""]
        lines += notes + [""]
    lines.append(f"Wall time {time.perf_counter() - t0:.0f} s.\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines), encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
