"""Learning on during operation, on validation seeds only (issue 12, fourth round).

    nice -n 10 python benchmarks/choices/runtime.py            # about 3 min on 2 shared cores

The product runs the trained network with learning on at ``runtime.learning_rate_scale`` (0.33 x
the training rate), its performance guard on and its plant-change detector on. This script
separates the three on every column, so that a loss seen with learning on can be put where it
belongs: each column's default network (110 cycles of training pattern 0, as the benchmark trains
it) runs the validation seeds 1-8 of every test kind it has, frozen or learning, with the guard
and the detector each on or off. Never a test seed. Writes benchmarks/results/choices_runtime.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.control_quality import (
    DEFAULT_PRESET,
    GUARD_TRIPS,
    ROOT,
    VALIDATION_SEEDS,
    Case,
    Controllers,
    evaluate,
    fresh_copy,
    from_config,
    net,
    runtime_rate_scale,
    wood_berry,
)
from edge.neural import NeuralController
from edge.training import pi_baseline, train

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_runtime.md"
PLANTS = ("wood-berry-1min", "vinante-luyben", "ogunnaike-ray")
# (name, learning, guard on, detector on)
VARIANTS = (
    ("frozen", False, True, True),
    ("frozen, guard off", False, False, True),
    ("learning", True, True, True),
    ("learning, detector off", True, True, False),
    ("learning, guard off", True, False, True),
    ("learning, guard and detector off", True, False, False),
)


def case_of(name: str) -> Case:
    return wood_berry(60.0) if name == "wood-berry-1min" else from_config(name)


def copy_for(trained: NeuralController, learning: bool, guard: bool, detector: bool, rate: float) -> NeuralController:
    a = fresh_copy(trained, learning, rate if learning else 1.0, guard=guard)
    if not detector and a.adapt is not None:
        a.adapt.cfg = a.adapt.cfg.model_copy(update={"enabled": False})
    return a


def f3(v: np.ndarray) -> str:
    return " / ".join(f"{x:.3f}" for x in v)


def run_plant(plant: str, cycles: int, seeds: Sequence[int]) -> list[str]:
    """Train the column's default network, then every variant on the validation seeds."""
    case = case_of(plant)
    rate = runtime_rate_scale(ROOT / case.source)
    base = pi_baseline(case.plant, case.loops, dt=case.dt)
    res = train(case.plant, case.loops, case.config(DEFAULT_PRESET, base), cycles, dt=case.dt, pattern=case.pattern())
    trained = net(res)
    made: dict[str, list[NeuralController]] = {}

    def maker(name: str, learning: bool, guard: bool, detector: bool) -> object:
        def make() -> object:
            a = copy_for(trained, learning, guard, detector, rate)
            made.setdefault(name, []).append(a)
            return case.loops.controller(a)

        return make

    controllers: Controllers = {v[0]: maker(*v) for v in VARIANTS}  # type: ignore[misc]
    GUARD_TRIPS.clear()
    ratios, _, _ = evaluate(case, controllers, seeds)
    lines = [
        f"## {plant} (runtime rate {rate:g} x)\n",
        "| variant | test | mean | worst | tests > 1.0 |",
        "|---|---|---|---|---|",
    ]
    for name in controllers:
        for kind, arr in ratios[name].items():
            over = int(np.sum(np.any(arr > 1.0, axis=1)))
            lines.append(f"| {name} | {kind} | {f3(arr.mean(0))} | {f3(arr.max(0))} | {over} / {len(arr)} |")
    lines.append("")
    for name in controllers:
        nets = made.get(name, [])
        fired = sum(1 for a in nets if a.adapt is not None and a.adapt.detections)
        lines.append(
            f"- {name}: guard tripped in {GUARD_TRIPS.get((case.name, name), 0)} of {len(nets)} tests, "
            f"detector fired in {fired}"
        )
        print(plant, name, {k: f3(a.mean(0)) for k, a in ratios[name].items()}, flush=True)
    lines.append("")
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", default=",".join(PLANTS), help="columns (comma-separated)")
    ap.add_argument("--cycles", type=int, default=110, help="training cycles of 900 min")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    seeds = VALIDATION_SEEDS
    lines = [
        "# Choices, fourth round: learning on during operation (validation seeds only)\n",
        "Command: `" + " ".join(["nice -n 10 python benchmarks/choices/runtime.py", *(argv or sys.argv[1:])]) + "`\n",
        f"Validation seeds {seeds}, each column's default network trained {args.cycles} cycles on training "
        "pattern 0; learning at the YAML's runtime rate. Ratios ISE / PI-alone ISE per output: mean, worst, "
        "tests with an output above 1.0; guard trips; tests in which the plant-change detector fired.\n",
    ]
    for plant in [p for p in args.plants.split(",") if p]:
        lines += run_plant(plant, args.cycles, seeds)
    lines.append(f"Wall time {time.perf_counter() - t0:.0f} s.\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines), encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
