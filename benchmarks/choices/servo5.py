"""Fifth round, topic "servo": Wood-Berry servo with ``lee-park-2000-ff2`` (issue 12).

Round 4 (``servo.py``) found y1's servo error in the first minutes after a step of r1, with
the network's kick as large as its target-signal learning makes it. This script measures a
separately bounded, linear feed-forward path on the announced setpoint change beside the
network (``neural.ff_horizon``, ``ff_bound``, ``ff_rate``; edge/neural/feedforward.py),
learned by the same credited error. Every variant is trained on training pattern seed 0
(110 cycles) and evaluated frozen, guard on, on the validation seeds 1-8 (servo, regulatory,
mixed), ratio to PI alone. Never a test seed. Writes ``benchmarks/results/choices_servo5.md``.

    nice -n 10 python benchmarks/choices/servo5.py                 # every variant, and the other columns
    nice -n 10 python benchmarks/choices/servo5.py --only ff2,h2   # some variants
    nice -n 10 python benchmarks/choices/servo5.py --quick         # 2 validation seeds, 20 cycles (smoke)
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.choices.servo import Row, Variant, dead_time_floor, diagnose, f3, run_variant, table
from benchmarks.control_quality import VALIDATION_SEEDS

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_servo5.md"

VARIANTS: list[Variant] = [
    Variant("ff2", "`lee-park-2000-ff2` as shipped (round 4), no feed-forward path"),
    Variant(
        "h2",
        "linear feed-forward path over 2 lag units (6 min: 7 taps at 1 min, 3 at 3 min), bound 1 x, rate 1 x",
        {"ff_horizon": 2.0},
    ),
    # its learning rate (a multiple of the network's per sample)
    Variant("h2-r3", "h2, rate 3 x", {"ff_horizon": 2.0, "ff_rate": 3.0}),
    Variant("h2-r10", "h2, rate 10 x", {"ff_horizon": 2.0, "ff_rate": 10.0}),
    Variant("h2-r30", "h2, rate 30 x", {"ff_horizon": 2.0, "ff_rate": 30.0}),
    # its length
    Variant("h1", "path over 1 lag unit (3 min)", {"ff_horizon": 1.0}),
    Variant("h4", "path over 4 lag units (12 min)", {"ff_horizon": 4.0}),
    Variant("h7", "path over 7 lag units (21 min, as far as the network's lags)", {"ff_horizon": 7.0}),
    # its bound (a fraction of the network's output bound)
    Variant("h2-b0.5", "h2, bound 0.5 x", {"ff_horizon": 2.0, "ff_bound": 0.5}),
    Variant("h2-b2", "h2, bound 2 x", {"ff_horizon": 2.0, "ff_bound": 2.0}),
]

OTHER = ("vinante-luyben", "ogunnaike-ray")  # the other two columns, at their configs' period (1 min)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="", help="comma-separated variant names (default: all)")
    ap.add_argument("--periods", default="", help="comma-separated sample periods in min (default: each variant's)")
    ap.add_argument("--other", default="", help="comma-separated variants to run on the other two columns too")
    ap.add_argument("--diagnose", default="ff2", help="comma-separated variants to diagnose at 1 min")
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 validation seeds, 20 cycles")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    chosen = [v for v in VARIANTS if not args.only or v.name in args.only.split(",")]
    seeds = VALIDATION_SEEDS[:2] if args.quick else VALIDATION_SEEDS
    cycles = 20 if args.quick else None
    t0 = time.perf_counter()
    rows: list[Row] = []
    for v in chosen:
        periods = tuple(float(p) for p in args.periods.split(",")) if args.periods else v.periods
        for p in periods:
            rows.append(run_variant(v, p, seeds, cycles))
            print(table([rows[-1]], {}).splitlines()[-1], flush=True)
    for plant in OTHER:
        for v in VARIANTS:
            if v.name in args.other.split(","):
                rows.append(run_variant(v, 1.0, seeds, cycles, plant=plant))
                print(table([rows[-1]], {}).splitlines()[-1], flush=True)
    diag: list[str] = []
    for r in rows:
        if r.variant in args.diagnose.split(",") and r.period == 1.0:
            diag += [f"**{r.variant}**:\n", *diagnose(r.extra["net"], 1.0, seeds), ""]
    floors = {p: dead_time_floor(p, seeds) for p in (1.0, 3.0)}
    wall = time.perf_counter() - t0
    cmd = "nice -n 10 python benchmarks/choices/servo5.py " + " ".join(argv if argv is not None else sys.argv[1:])
    notes = {v.name: v.note for v in VARIANTS}
    text = [
        "# Choices for the servo topic (issue 12, fifth round)\n",
        f"Command: `{cmd.strip()}`; wall time {wall:.0f} s. Training pattern seed 0, trained network frozen with "
        f"the guard on, validation seeds {list(seeds)} (servo, regulatory, mixed); ratio of ISE to PI alone, mean "
        "over the seeds, `y1 / y2` (`y1 / y2 / y3` on Ogunnaike-Ray). No test seed is run. Rows `plant: variant` "
        "are the other columns at 1 min (Vinante-Luyben: only the servo column is a test).\n",
        table(rows, notes),
        "",
        "Dead-time floor of the servo ratio (round 4's, any causal feed-forward with one sample of preview): "
        + "; ".join(f"{p:g} min {f3(v)}" for p, v in floors.items())
        + ".",
        "",
        *diag,
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(text), encoding="utf-8")
    print(f"wrote {args.out} ({wall:.0f} s)")


if __name__ == "__main__":
    main()
