"""Choices of the seventh round (issue 12): the performance guard's ``floor`` (validation seeds only).

The guard switched the Ogunnaike-Ray network off 10-30 min after a feed-temperature step whose PI-only
y1 error is almost nothing, and those tests then ended a few % above PI, while the same network with
the guard off ends every validation test below PI (``choices_guard6.md``). A larger ``tolerance``
(a multiple of the PI-only cost of the window's own steps) let those tests pass but no longer caught
a network pushing the wrong way. The floor asks instead that an excess also be large on the loop's
own scale: more than ``floor`` x the PI-only ISE of a setpoint step of the loop's span (``span.r``).

Method: each test is run once with a guard that watches but never trips (the network acts as with
the guard off) and records, at every check, the excess beyond ``trip_ratio`` x the prediction +
``tolerance`` x the isolated cost in units of the span step's ISE (``PerformanceGuard.last_excess``).
With ``persist`` 1 the guard trips at a floor f exactly when that peak exceeds f (its observations
are the same until the first trip), so one run gives the trip count of every floor; a test that
would trip is run again with that floor to get its actual ratios. Networks: each column's YAML,
trained as its YAML says from training patterns 0 and 1, on validation seeds 1-8 and extended
validation 9-40; bad networks (``credit: response`` at 110 cycles; the pattern-0 network with its
outputs reversed) on seeds 1-16. Never a test seed.

    nice -n 10 python benchmarks/choices/floor7.py                 # ~15 min on 2 shared cores
    nice -n 10 python benchmarks/choices/floor7.py --plants ogunnaike-ray --out /tmp/f.md

Writes benchmarks/results/choices_floor7.md (or ``--out``).
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.choices.guard6 import BAD, f3, reversed_outputs, trained
from benchmarks.control_quality import Case, fresh_copy, from_config, run, wood_berry
from edge.neural import NeuralController
from edge.neural.guard import GuardVerdict

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_floor7.md"
SEEDS = list(range(1, 41))  # validation 1-8 and extended validation 9-40
FLOORS = (0.0, 0.01, 0.03, 0.05, 0.1)
WATCH = 1e12  # a floor no excess reaches: the guard judges every check and never trips


def case_of(name: str) -> Case:
    if name.startswith("wood-berry-"):
        return wood_berry(60.0 * float(name.removeprefix("wood-berry-").removesuffix("min")))
    return from_config(name)


def test_once(case: Case, aug: NeuralController, kind: str, seed: int, floor: float) -> tuple[np.ndarray, float]:
    """One test with the product's guard at ``floor`` (``WATCH``: it never trips): the ratios to PI
    per output and the peak over the checks and loops of the guard's excess in span-step units."""
    sc = case.scenario(kind, seed)
    n = case.n_loops
    pi = run(case.loops.controller(), case.build(), sc).ise[:n]
    a = fresh_copy(aug, False, guard=True)
    guard = a.perf_guard
    assert guard is not None and guard.active and guard.cfg.persist == 1  # the counterfactual rule's premise
    guard.cfg = guard.cfg.model_copy(update={"floor": floor})
    peak = [-np.inf]
    observe = guard.observe

    def watched(r: np.ndarray, y: np.ndarray, d: np.ndarray) -> GuardVerdict:
        verdict = observe(r, y, d)
        if guard.last_excess is not None and guard._in_block == 0:  # a check has just been made
            peak[0] = max(peak[0], float(np.nanmax(guard.last_excess, initial=-np.inf)))
        return verdict

    guard.observe = watched  # type: ignore[method-assign]
    ratios = run(case.loops.controller(a), case.build(), sc).ise[:n] / pi
    # the counterfactual rule (main) holds: a test whose peak exceeds the floor is one the guard tripped in
    assert (guard.trips > 0) == (peak[0] > floor), (case.name, kind, seed, floor, peak[0], guard.trips)
    return ratios, peak[0]


def cells(rows: np.ndarray) -> str:
    """Tests with any output above 1.0, mean and worst per output, as table cells."""
    return f"{int((rows.max(axis=1) > 1.0).sum())} of {len(rows)} | {f3(rows.mean(axis=0))} | {f3(rows.max(axis=0))} |"


def networks(case: Case) -> dict[str, tuple[NeuralController, list[int]]]:
    good = {f"pattern {s}": trained(case, s, {}) for s in (0, 1)}
    return {
        **{k: (v, SEEDS) for k, v in good.items()},
        "credit: response, 110 cycles": (trained(case, 0, BAD, cycles=110), SEEDS[:16]),
        "pattern 0, outputs reversed": (reversed_outputs(good["pattern 0"]), SEEDS[:16]),
    }


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", default="ogunnaike-ray,vinante-luyben,wood-berry-1min,wood-berry-3min")
    ap.add_argument("--floors", default=",".join(f"{f:g}" for f in FLOORS), help="floors to compare")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    logging.getLogger("edge.neural").setLevel(logging.ERROR)  # one line per trip otherwise
    t_start = time.perf_counter()
    floors = [float(v) for v in args.floors.split(",")]
    out = [
        "# Choices, seventh round: the guard's floor (validation seeds only)\n",
        f"Command: `nice -n 10 python benchmarks/choices/floor7.py {shlex.join(argv or sys.argv[1:])}`\n",
        "Networks: default preset + each column's YAML, trained as the YAML says from training patterns 0 and "
        f"1, frozen; test scenarios with seeds {SEEDS[0]}-{SEEDS[-1]} (1-8 validation, 9-40 extended validation); "
        "bad networks on seeds 1-16. Guard otherwise the default (tolerance 1, persist 1). *Peak excess*: the "
        "largest excess of a loop over PI's prediction + tolerance x the isolated cost at any check of a test, "
        "in units of the PI-only ISE of a setpoint step of that loop's span (the guard trips at floor f when it "
        "exceeds f): median and largest over the tests. Then per floor: tests the guard trips in, tests with any "
        "output above 1.0 (ratio ISE / PI-alone ISE), and the mean ratio per output.\n",
    ]
    for name in [p for p in args.plants.split(",") if p]:
        case = case_of(name)
        t0 = time.perf_counter()
        nets = networks(case)
        print(f"{name}: trained in {time.perf_counter() - t0:.0f} s", flush=True)
        out += [
            f"## {name} ({case.source}, {case.cycles} cycles)\n",
            "| network | kind | guard | tests tripped | tests > 1.0 | mean | worst |",
            "|---|---|---|---|---|---|---|",
        ]
        for label, (aug, seeds) in nets.items():
            for kind in case.kinds():
                watch = [test_once(case, aug, kind, s, WATCH) for s in seeds]
                peaks = np.array([p for _, p in watch])
                off = np.array([r for r, _ in watch])
                out.append(
                    f"| {label} | {kind} | off (peak excess median {np.median(peaks):.3g}, max {peaks.max():.3g}) | - | "
                    + cells(off)
                )
                for f in floors:
                    # a test the guard would trip in is run again with that floor; the rest are the watch's
                    rows = np.array(
                        [test_once(case, aug, kind, s, f)[0] if p > f else r for s, (r, p) in zip(seeds, watch)]
                    )
                    out.append(f"| | | floor {f:g} | {int((peaks > f).sum())} | " + cells(rows))
            print(f"  {label} done", flush=True)
        out.append("")
    out.append(f"Wall time {time.perf_counter() - t_start:.0f} s.")
    args.out.write_text("\n".join(out) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
