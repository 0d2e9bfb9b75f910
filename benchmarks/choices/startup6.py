"""Sixth round (issue 12): are the guard's trips on Ogunnaike-Ray a start-up effect?

Every trip came 10-30 min after a feed-temperature step at t = 0, the network's first sample. This
runs the same regulatory test scenarios as they are and delayed by ``--leads`` samples of rest (so the
first step comes after the network, the PI integrators and the guard have started at rest), on the
network the YAML trains (or ``--one-pattern``: the paper's one repeated pattern, 110 cycles), guard on
and off. Validation seeds 1-40 only (test scenarios; 9-40 the extended validation seeds).

    nice -n 10 python benchmarks/choices/startup6.py --one-pattern      # under a minute (34 s here)

Writes benchmarks/results/choices_startup6.md (or ``--out``).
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

from benchmarks.control_quality import DEFAULT_PRESET, fresh_copy, from_config, net, run
from edge.training import pi_baseline, train
from sim.scenarios import Scenario

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_startup6.md"
SEEDS = list(range(1, 41))


def delayed(sc: Scenario, lead: float) -> Scenario:
    """The scenario ``lead`` seconds later, everything at rest (zero) before it."""
    sv = np.vstack([np.zeros((1, sc.setpoint_values.shape[1])), sc.setpoint_values])
    dv = np.vstack([np.zeros((1, sc.disturbance_values.shape[1])), sc.disturbance_values])
    times = np.concatenate([[0.0], sc.times + lead])
    return Scenario(sc.name, sc.setpoint_names, sc.disturbance_names, times, sv, dv, sc.duration + lead)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--leads", default="0,1,300", help="samples of rest before each test")
    ap.add_argument("--one-pattern", action="store_true", help="train the paper's way: one pattern, 110 cycles")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    logging.getLogger("edge.neural").setLevel(logging.ERROR)
    t0 = time.perf_counter()
    case = from_config("ogunnaike-ray")
    cfg = case.config(DEFAULT_PRESET, pi_baseline(case.plant, case.loops, dt=case.dt))
    if args.one_pattern:
        res = train(case.plant, case.loops, cfg, 110, dt=case.dt, pattern=case.pattern())
        how = "one pattern (seed 0) repeated, 110 cycles"
    else:
        res = train(case.plant, case.loops, cfg, case.cycles, dt=case.dt, **case.training())
        how = f"as its YAML trains it ({case.cycles} cycles, a new pattern every {case.pattern_every})"
    n = case.n_loops
    out = [
        "# Sixth round: are the guard's trips on Ogunnaike-Ray a start-up effect? (validation seeds only)\n",
        f"Command: `nice -n 10 python benchmarks/choices/startup6.py {shlex.join(argv or sys.argv[1:])}`\n",
        f"Network: default preset + config/ogunnaike-ray-neural.yaml, trained {how} from training pattern "
        f"seed 0, frozen. Regulatory test scenarios, seeds {SEEDS[0]}-{SEEDS[-1]}, each as it is (lead 0) "
        "and delayed by the lead (samples at rest first). Ratios ISE / PI-alone ISE `y1 / y2 / y3`.\n",
        "| lead (samples) | guard | mean | worst | tests > 1.0 | trips |",
        "|---|---|---|---|---|---|",
    ]
    for lead in (int(v) for v in args.leads.split(",")):
        for guard in (True, False):
            rows, trips = [], 0
            for s in SEEDS:
                sc = case.scenario("regulatory", s)
                sc = delayed(sc, lead * case.dt) if lead else sc
                pi = run(case.loops.controller(), case.build(), sc).ise[:n]
                a = fresh_copy(net(res), False, guard=guard)
                rows.append(run(case.loops.controller(a), case.build(), sc).ise[:n] / pi)
                trips += int(a.perf_guard is not None and a.perf_guard.trips > 0)
            r = np.array(rows)
            mean, worst = (" / ".join(f"{v:.3f}" for v in x) for x in (r.mean(axis=0), r.max(axis=0)))
            above = int((r.max(axis=1) > 1.0).sum())
            out.append(f"| {lead} | {'on' if guard else 'off'} | {mean} | {worst} | {above} of {len(r)} | {trips} |")
    out.append(f"\nWall time {time.perf_counter() - t0:.0f} s.")
    args.out.write_text("\n".join(out) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
