"""Choices of the sixth round (issue 12): the performance guard's tolerance on Ogunnaike-Ray, and the
final Ogunnaike-Ray YAML on validation.

With a new training pattern every cycle (docs/neural/round6-patterns.md) the network is rarely worse
than PI on this column with the guard off, but the guard still switches it off 10-30 min after a
feed-temperature step, whose PI-only y1 error is almost nothing, and those tests then end a few %
above PI. This script measures the guard's ``tolerance`` (an excess must also exceed this x the PI-only
ISE of the window's own steps) on the regulatory tests of the validation seeds 1-8 and the extended
validation seeds 9-40, on networks trained as config/ogunnaike-ray-neural.yaml says (its
``training_pattern_every`` and ``training_cycles``) from training patterns 0 and 1; then whether
bad networks (``credit: response`` at 110 cycles; the trained network pushing the wrong way) are
still switched off; then every test kind with the YAML as committed. Validation seeds only; never a test seed.

    nice -n 10 python benchmarks/choices/guard6.py --tolerances 1,2,4     # ~3 min on 2 shared cores

Outcome (benchmarks/results/choices_guard6.md): tolerance 4 leaves no validation test above PI,
but it no longer switches off a network pushing the wrong way (its threshold is then an excess of
4 x the PI-only cost of the window's steps, i.e. about 5 x PI); the YAML keeps the default, 1.
The seventh round's floor (an excess must also be large on the loop's own scale) resolves the trade:
benchmarks/choices/floor7.py.

Writes benchmarks/results/choices_guard6.md (or ``--out``).
"""

from __future__ import annotations

import argparse
import copy
import logging
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.control_quality import DEFAULT_PRESET, Case, fresh_copy, from_config, net, run
from edge.neural import NeuralController
from edge.training import pi_baseline, train

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_guard6.md"
SEEDS = list(range(1, 41))  # validation 1-8 and extended validation 9-40 (test scenarios)
BAD = {"credit": "response", "credit_decouple": None}  # bad on feed steps at 110 cycles (rounds 4-5)


def trained(case: Case, seed: int, extra: dict[str, Any], cycles: int | None = None) -> NeuralController:
    base = pi_baseline(case.plant, case.loops, dt=case.dt)
    cfg = case.config(DEFAULT_PRESET, base, **extra)
    return net(train(case.plant, case.loops, cfg, cycles or case.cycles, dt=case.dt, **case.training(seed)))


def reversed_outputs(aug: NeuralController) -> NeuralController:
    """The same network pushing the other way (output layer and feed-forward path negated: Un -> -Un),
    e.g. trained on a plant whose actuator was then re-ranged the other way round."""
    bad = copy.deepcopy(aug)
    bad.net.w2 *= -1.0
    if bad.ff is not None:
        bad.ff.w *= -1.0
    return bad


def ratios(case: Case, aug: NeuralController, kind: str, seeds: Sequence[int], tolerance: float | None) -> Any:
    """(tests x outputs) ISE ratios to PI alone and the tests the guard tripped in; ``None``: guard off."""
    rows, trips = [], 0
    n = case.n_loops
    for s in seeds:
        sc = case.scenario(kind, s)
        pi = run(case.loops.controller(), case.build(), sc).ise[:n]
        a = fresh_copy(aug, False, guard=tolerance is not None)
        if tolerance is not None and a.perf_guard is not None:
            a.perf_guard.cfg = a.perf_guard.cfg.model_copy(update={"tolerance": tolerance})
        rows.append(run(case.loops.controller(a), case.build(), sc).ise[:n] / pi)
        trips += int(a.perf_guard is not None and a.perf_guard.trips > 0)
    return np.array(rows), trips


def f3(v: np.ndarray) -> str:
    return " / ".join(f"{x:.3f}" for x in v)


def row(label: str, r: np.ndarray, trips: int | None) -> str:
    above = int((r.max(axis=1) > 1.0).sum())
    t = "-" if trips is None else str(trips)
    return f"| {label} | {f3(r.mean(axis=0))} | {f3(r.max(axis=0))} | {above} of {len(r)} | {t} |"


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tolerances", default="1,2,4,8", help="guard tolerances to compare")
    ap.add_argument("--bad-seeds", type=int, default=16, help="seeds 1..N for the bad networks")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    logging.getLogger("edge.neural").setLevel(logging.ERROR)  # one line per trip otherwise
    t_start = time.perf_counter()
    case = from_config("ogunnaike-ray")
    tols = [float(v) for v in args.tolerances.split(",")]
    yaml_tol = float(case.network.get("guard", {}).get("tolerance", 1.0))
    head = "| network / guard | mean | worst | tests > 1.0 | trips |\n|---|---|---|---|---|"
    out = [
        "# Choices, sixth round: the guard's tolerance on Ogunnaike-Ray (validation seeds only)\n",
        f"Command: `nice -n 10 python benchmarks/choices/guard6.py {shlex.join(argv or sys.argv[1:])}`\n",
        f"Networks: default preset + config/ogunnaike-ray-neural.yaml, trained {case.cycles} cycles with a new "
        f"pattern every {case.pattern_every} cycle(s) from training pattern seeds 0 and 1, frozen. Test scenarios "
        f"with seeds {SEEDS[0]}-{SEEDS[-1]} (1-8 validation, 9-40 extended validation). Ratios ISE / PI-alone ISE "
        "per output `y1 / y2 / y3`: mean, worst test; tests with any output above 1.0; tests the guard tripped in.\n",
        "## Regulatory tests: guard tolerance\n",
        head,
    ]
    nets = {}
    for seed in (0, 1):
        t0 = time.perf_counter()
        nets[seed] = trained(case, seed, {})
        print(f"pattern {seed}: trained in {time.perf_counter() - t0:.1f} s", flush=True)
        r, _ = ratios(case, nets[seed], "regulatory", SEEDS, None)
        out.append(row(f"pattern {seed}, guard off", r, None))
        for tol in tols:
            r, trips = ratios(case, nets[seed], "regulatory", SEEDS, tol)
            out.append(row(f"pattern {seed}, tolerance {tol:g}", r, trips))
    out += [
        "\n## Bad networks: are they still switched off? (regulatory and mixed tests, seeds 1-"
        f"{args.bad_seeds}, pattern 0)\n",
        "`credit: response` at 110 cycles (otherwise the YAML; bad on feed steps in rounds 4-5), and the YAML's "
        "trained network with its outputs reversed (Un -> -Un).\n",
        head,
    ]
    bad_seeds = SEEDS[: args.bad_seeds]
    for bad_name, bad in (
        ("credit: response, 110 cycles", trained(case, 0, BAD, cycles=110)),
        ("outputs reversed", reversed_outputs(nets[0])),
    ):
        for kind in ("regulatory", "mixed"):
            for bad_tol in [None, *tols]:
                r, trips = ratios(case, bad, kind, bad_seeds, bad_tol)
                label = f"{bad_name}, {kind}, " + ("guard off" if bad_tol is None else f"tolerance {bad_tol:g}")
                out.append(row(label, r, None if bad_tol is None else trips))
    out += [f"\n## The YAML as committed (guard tolerance {yaml_tol:g}): every kind\n", head]
    for seed in (0, 1):
        for kind in case.kinds():
            r, trips = ratios(case, nets[seed], kind, SEEDS, yaml_tol)
            out.append(row(f"pattern {seed}, {kind}", r, trips))
            out.append(row(f"pattern {seed}, {kind}, seeds 1-8", r[:8], None))
    out.append(f"\nWall time {time.perf_counter() - t_start:.0f} s.")
    args.out.write_text("\n".join(out) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
