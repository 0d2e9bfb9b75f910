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
import copy
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.choices.servo import Row, Variant, dead_time_floor, diagnose, f3, run_variant, table
from benchmarks.control_quality import VALIDATION_SEEDS, evaluate, fresh_copy, wood_berry
from edge.controller import NeuralInputs
from edge.neural.augment import NeuralController
from edge.neural.config import NeuralConfig

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_servo5.md"

BOTH = (1.0, 3.0)
ONE = (1.0,)


def ff(horizon: float = 2.0, rate: float = 1.0, bound: float = 1.0, decay: float | None = None) -> dict[str, Any]:
    """Settings of the feed-forward path (decay None: the preset's weight_decay). Every key is
    set, so a variant does not inherit the path config/woodberry-neural.yaml now sets."""
    return {"ff_horizon": horizon, "ff_rate": rate, "ff_bound": bound, "ff_decay": decay}


BEST = ff(rate=3.0, bound=2.0, decay=0.0)
VARIANTS: list[Variant] = [
    Variant("ff2", "`lee-park-2000-ff2` as shipped (round 4), no feed-forward path", {"ff_horizon": 0}, periods=BOTH),
    Variant("yaml", "config/woodberry-neural.yaml as shipped now (r3-b2-d0 set there): must be r3-b2-d0", periods=BOTH),
    Variant(
        "h2",
        "linear feed-forward path over 2 lag units (6 min: 7 taps at 1 min, 3 at 3 min), bound 1 x, rate 1 x",
        ff(),
        periods=BOTH,
    ),
    Variant("h2-r0", "h2 with rate 0 (the path present, silent): must be ff2 to the bit", ff(rate=0.0), periods=BOTH),
    # its learning rate per update (a multiple of eta per eta_period, at any period)
    *[Variant(f"h2-r{r:g}", f"h2, rate {r:g}", ff(rate=r), periods=ONE) for r in (2.0, 5.0)],
    Variant("h2-r3", "h2, rate 3", ff(rate=3.0), periods=BOTH),
    # its length
    Variant("h1-r3", "path over 1 lag unit (3 min), rate 3", ff(1.0, 3.0), periods=ONE),
    Variant("h4-r3", "path over 4 lag units (12 min), rate 3", ff(4.0, 3.0), periods=ONE),
    Variant("h7-r3", "path over 7 lag units (21 min, as far as the network's lags), rate 3", ff(7.0, 3.0), periods=ONE),
    # its bound (a fraction of the network's output bound)
    Variant("h2-r3-b0.5", "h2, rate 3, bound 0.5", ff(rate=3.0, bound=0.5), periods=ONE),
    Variant("h2-r3-b2", "h2, rate 3, bound 2", ff(rate=3.0, bound=2.0), periods=ONE),
    # its leakage, and the training budget
    Variant("h2-r3-d0", "h2, rate 3, no weight decay on the path", ff(rate=3.0, decay=0.0), periods=ONE),
    Variant(
        "h2-r3-d1e-4", "h2, rate 3, decay 1e-4 (the preset's 2e-5 otherwise)", ff(rate=3.0, decay=1e-4), periods=ONE
    ),
    Variant("h2-r3-c220", "h2, rate 3, 220 training cycles", ff(rate=3.0), cycles=220, periods=ONE),
    # combinations
    Variant("r1-b2-d0", "h2, rate 1, bound 2, no decay", ff(rate=1.0, bound=2.0, decay=0.0), periods=BOTH),
    Variant("r3-b2-d0", "**h2, rate 3, bound 2, no decay** (the best on y1 and mixed)", BEST, periods=BOTH),
    Variant("r5-b2-d0", "h2, rate 5, bound 2, no decay", ff(rate=5.0, bound=2.0, decay=0.0), periods=BOTH),
    Variant("h7-r3-b2-d0", "path over 7 lag units, rate 3, bound 2, no decay", ff(7.0, 3.0, 2.0, 0.0), periods=ONE),
    Variant(
        "r3-b2-d0-nodr",
        "r3-b2-d0 with the network's `dr` input removed (the path alone sees the announced change)",
        {**BEST, "signals": ["r", "d"]},
        periods=ONE,
    ),
    Variant("r3-coupled", "h2, rate 3, with `credit: coupled`", {**ff(rate=3.0), "credit": "coupled"}, periods=ONE),
    Variant("coupled", "ff2 with `credit: coupled`, no path", {"ff_horizon": 0, "credit": "coupled"}, periods=ONE),
]

OTHER = ("vinante-luyben", "ogunnaike-ray")  # the other two columns, at their configs' period (1 min)
OTHER_VARIANTS = ("ff2", "h2-r0", "h2", "r1-b2-d0", "r3-b2-d0", "r5-b2-d0")


def step_cost(settings: dict[str, Any], samples: int = 20000, repeats: int = 5) -> float:
    """Median wall time of one ``NeuralController.step`` (learning, credit by response) in us,
    Wood-Berry at 1 min, a setpoint step every 20 samples (the path learns only after one)."""
    case = wood_berry(60.0)
    # the supervisor off: it would freeze the net on this unjudged pattern and the steps stop learning
    cfg = NeuralConfig.preset_config(
        "lee-park-2000-ff2", **{**case.network, **settings, "supervisor": {"enabled": False}}
    )
    rng = np.random.default_rng(0)
    steps = np.where(np.arange(samples + 1) % 20 == 0, rng.normal(scale=0.2, size=(2, samples + 1)), 0.0)
    r = np.cumsum(steps, axis=1).T
    times = []
    for _ in range(repeats):
        aug = NeuralController(cfg, 2, 1, 60.0)
        aug.guard_suspended = True
        aug.set_credit_responses(np.ones((2, aug._credit_len)), "benchmark")
        z, un = np.zeros(2), np.zeros(2)
        t0 = time.perf_counter()
        for k in range(samples):
            inp = NeuralInputs(z, r[k], r[k + 1], np.zeros(1), z, np.full(2, 0.01), z, un, True, True)
            out = aug.step(inp)
            un = out if out is not None else z
        times.append((time.perf_counter() - t0) / samples * 1e6)
    return float(np.median(times))


PROBE_OUT = OUT.with_name("choices_servo5_probe.md")


def probe(seeds: Sequence[int]) -> str:
    """Is the trained path at an optimum of its r2 -> u2 kick? Train r3-b2-d0 (1 min), then scale
    groups of its taps by hand and evaluate frozen (servo and mixed, validation seeds)."""
    case = wood_berry(60.0)
    row = run_variant(next(v for v in VARIANTS if v.name == "r3-b2-d0"), 1.0, seeds)
    trained = row.extra["net"]
    lines = [
        "| taps scaled | factor | servo | mixed |",
        "|---|---|---|---|",
    ]
    # taps are [dR1, dR2] per age: column 1::2 are loop 2's announced change
    for what, out, col, factor in [
        ("none", 0, 0, 1.0),
        ("dR2 -> u2", 1, 1, 0.7),
        ("dR2 -> u2", 1, 1, 1.5),
        ("dR2 -> u2", 1, 1, 2.0),
        ("dR1 -> u1", 0, 0, 1.3),
        ("dR2 -> u1 (decoupling)", 0, 1, 1.5),
        ("dR2 -> u1 (decoupling)", 0, 1, 0.0),
    ]:
        aug: NeuralController = copy.deepcopy(trained)
        assert aug.ff is not None
        aug.ff.w[out, col::2] *= factor

        def scaled(a: NeuralController = aug) -> Any:
            return case.loops.controller(fresh_copy(a, False))

        ratios, _, _ = evaluate(case, {"n": scaled}, seeds)
        r = ratios["n"]
        lines.append(f"| {what} | {factor:g} | {f3(r['servo'].mean(0))} | {f3(r['mixed'].mean(0))} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="", help="comma-separated variant names (default: all)")
    ap.add_argument("--periods", default="", help="comma-separated sample periods in min (default: each variant's)")
    ap.add_argument(
        "--other",
        default=",".join(OTHER_VARIANTS),
        help="comma-separated variants to run on the other two columns too ('' for none)",
    )
    ap.add_argument("--diagnose", default="ff2,r3-b2-d0", help="comma-separated variants to diagnose at 1 min")
    ap.add_argument("--probe", action="store_true", help="only the hand-scaled taps probe (writes PROBE_OUT)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 validation seeds, 20 cycles")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    if args.probe:
        t0 = time.perf_counter()
        found = probe(VALIDATION_SEEDS)
        PROBE_OUT.write_text(
            "# Servo, fifth round: the trained path's taps scaled by hand (r3-b2-d0, Wood-Berry 1 min)\n\n"
            f"Command: `nice -n 10 python benchmarks/choices/servo5.py --probe`; wall time "
            f"{time.perf_counter() - t0:.0f} s; validation seeds {list(VALIDATION_SEEDS)}, frozen, guard on.\n\n"
            + found
            + "\n",
            encoding="utf-8",
        )
        print(found)
        return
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
    cost = {name: step_cost(settings) for name, settings in (("ff2", {}), ("r3-b2-d0", BEST))}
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
        "Cost of one learning `step` (Wood-Berry, 1 min, credit by response, median of 5 x 20000 samples, "
        "this run, a shared machine): " + ", ".join(f"{k} {v:.1f} us" for k, v in cost.items()) + ".",
        "",
        *diag,
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(text), encoding="utf-8")
    print(f"wrote {args.out} ({wall:.0f} s)")


if __name__ == "__main__":
    main()
