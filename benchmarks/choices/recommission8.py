"""Eighth round (issue 12): re-commissioning after a detected plant change, chosen on validation.

Every run: the Wood-Berry network config/woodberry-neural.yaml trains (training pattern 0, as the
benchmark trains it), learning at the runtime rate with its detector and adapter, windows of
900 min of a *training* pattern (2 or 3; the report's windows run on a pattern no choice saw),
the plant changed at window 1; window 5 against the same network frozen.

* ``warm``: why: the trained network trained on, on the exact changed plant, for 5 cycles (what
  five windows of online learning are) and for 40, with its output bounds and credit from the
  nominal plant or recorded again on the changed one.
* ``settings``: the record's length and the copy's training cycles (`adapt.recommission.record`,
  `cycles`) on the validation changes (gains x1.2 / delays x0.8, gains x0.8, gains x1.4 / delays
  x0.6, gains x0.6) and on the report's two (x1.3 / x0.7, x0.7) on these training patterns; "off"
  is the seventh round's scheme (detector and adapter only).
* ``robust``: changes the model's factors cannot express exactly (one channel's gain, one
  output's gains, one input's gains, every time constant x1.3, off the fit's grid) and measurement
  noise, the plant changed from the start: re-commissioning against online learning alone.

    nice -n 10 python benchmarks/choices/recommission8.py      # ~8 min on 2 shared cores

Writes benchmarks/results/choices_recommission8.md (or ``--out``).
"""

from __future__ import annotations

import argparse
import copy
import logging
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.choices.guard6 import trained
from benchmarks.control_quality import WINDOW, Case, fresh_copy, run, runtime_rate_scale, wood_berry
from edge.neural import NeuralController
from edge.recommission import PATTERN_SEED, Recommissioner
from edge.training import pi_pattern_scales, pi_pulse_responses, train
from sim.plant import FOPDTMatrix, PlantChange

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_recommission8.md"
PATTERNS = (2, 3)
VALIDATION_CHANGES = ((1.2, 0.8), (0.8, 1.0), (1.4, 0.6), (0.6, 1.0))
REPORT_CHANGES = ((1.3, 0.7), (0.7, 1.0))
SETTINGS = ((300, 40), (600, 40), (300, 80))  # (record min, cycles); the YAML's first


def attach(aug: NeuralController, case: Case, record: float, cycles: int) -> NeuralController:
    cfg = aug.cfg.adapt.recommission.model_copy(update={"enabled": True, "record": record * 60.0, "cycles": cycles})
    aug.recommission = Recommissioner(cfg, case.build(), case.loops, lambda k: case.pattern(PATTERN_SEED, k))
    return aug


def windows(case: Case, aug: NeuralController, plant: Callable[[], FOPDTMatrix], pattern: int, n: int) -> np.ndarray:
    r = train(plant(), case.loops, aug.cfg, n, dt=case.dt, augment=aug, pattern=case.pattern(pattern))
    return np.asarray(r.ise / r.ise_pi)


def pct(a: np.ndarray, b: np.ndarray) -> str:
    return " / ".join(f"{(x / y - 1) * 100:+.1f}" for x, y in zip(a, b, strict=True))


def settings_section(case: Case, aug: NeuralController, rate: float) -> list[str]:
    head = "| change | pattern | off (detector, adapter) | " + " | ".join(
        f"record {r} min, {c} cycles" for r, c in SETTINGS
    )
    lines = [head + " |", "|---" * (3 + len(SETTINGS)) + "|"]
    means: dict[str, list[np.ndarray]] = {}
    for kind, changes in (("validation", VALIDATION_CHANGES), ("report's", REPORT_CHANGES)):
        for gain, delay in changes:
            for pattern in PATTERNS:

                def plant(gain: float = gain, delay: float = delay) -> FOPDTMatrix:
                    return case.build([PlantChange(WINDOW, gain=gain, delay=delay)])

                frozen = windows(case, fresh_copy(aug, False), plant, pattern, 6)[5]
                cells = [windows(case, fresh_copy(aug, True, rate), plant, pattern, 6)[5] / frozen - 1]
                for record, cycles in SETTINGS:
                    live = attach(fresh_copy(aug, True, rate), case, record, cycles)
                    cells.append(windows(case, live, plant, pattern, 6)[5] / frozen - 1)
                if kind == "validation":
                    for i, c in enumerate(cells):
                        means.setdefault(str(i), []).append(c)
                row = [f"x{gain:g} / x{delay:g} ({kind})", str(pattern)]
                row += [" / ".join(f"{v * 100:+.1f}" for v in c) for c in cells]
                lines.append("| " + " | ".join(row) + " |")
                print(lines[-1], flush=True)
    mean = ["**mean, validation changes**", "2-3"]
    mean += [" / ".join(f"{v * 100:+.1f}" for v in np.mean(means[str(i)], axis=0)) for i in range(1 + len(SETTINGS))]
    lines.append("| " + " | ".join(mean) + " |")
    return lines


def robust_section(case: Case, aug: NeuralController, rate: float) -> list[str]:
    nominal = case.build().nominal

    def rows(f: Callable[[Any, int, int], Any]) -> list[list[Any]]:
        return [[None if c is None else f(c, i, j) for j, c in enumerate(row)] for i, row in enumerate(nominal)]

    cases: dict[str, tuple[list[list[Any]], float]] = {
        "y1 <- u1 gain x1.5 only": (rows(lambda c, i, j: c.scaled(1.5) if (i, j) == (0, 0) else c), 0.0),
        "y2's gains x0.7 only": (rows(lambda c, i, j: c.scaled(0.7) if i == 1 else c), 0.0),
        "u2's gains x1.3 only": (rows(lambda c, i, j: c.scaled(1.3) if j == 1 else c), 0.0),
        "every time constant x1.3 (off the grid)": (rows(lambda c, i, j: c.scaled(1.0, 1.3)), 0.0),
        "x1.3 / x0.7, noise 0.02": (rows(lambda c, i, j: c.scaled(1.3, 1.0, 0.7)), 0.02),
    }
    lines = [
        "| change (from the start) | pattern | online learning only | re-commissioning | what it did |",
        "|---|---|---|---|---|",
    ]
    for name, (channels, noise) in cases.items():
        for pattern in PATTERNS:

            def plant(channels: list[list[Any]] = channels, noise: float = noise) -> FOPDTMatrix:
                return FOPDTMatrix(channels, case.dt, noise_std=noise, seed=5)

            frozen = windows(case, fresh_copy(aug, False), plant, pattern, 5)[4]
            online = windows(case, fresh_copy(aug, True, rate), plant, pattern, 5)[4]
            live = attach(fresh_copy(aug, True, rate), case, *SETTINGS[0])
            rc = windows(case, live, plant, pattern, 5)[4]
            said = live.recommission.last if isinstance(live.recommission, Recommissioner) else ""
            said = said.split(" (check")[0]
            lines.append(f"| {name} | {pattern} | {pct(online, frozen)} | {pct(rc, frozen)} | {said} |")
            print(lines[-1], flush=True)
    return lines


def warm_section(case: Case, aug: NeuralController) -> list[str]:
    """Why: the trained network trained on, on the exact changed plant (training rate, new patterns),
    for as many cycles as five windows are and as re-commissioning runs; with the output bounds and
    the credit's responses as recorded on the nominal plant, or recorded again on the changed one."""
    lines = [
        "| change | pattern | bounds, credit | 5 cycles | 40 cycles |",
        "|---|---|---|---|---|",
    ]
    for gain, delay in REPORT_CHANGES:
        changed = FOPDTMatrix(
            [[None if c is None else c.scaled(gain, 1.0, delay) for c in row] for row in case.build().nominal], case.dt
        )

        def score(a: NeuralController, pattern: int, changed: FOPDTMatrix = changed) -> np.ndarray:
            pi = run(case.loops.controller(), copy.deepcopy(changed), case.pattern(pattern)).ise[:2]
            ctl = case.loops.controller(fresh_copy(a, False))
            return np.asarray(run(ctl, copy.deepcopy(changed), case.pattern(pattern)).ise[:2] / pi)

        frozen = {p: score(aug, p) for p in PATTERNS}
        for recorded in ("nominal", "changed"):
            a = fresh_copy(aug, True)
            if recorded == "changed":
                model = copy.deepcopy(changed)
                a.set_credit_responses(pi_pulse_responses(model, case.loops, horizon=a.cfg.credit_horizon), "changed")
                _, span = pi_pattern_scales(model, case.loops, [case.pattern(0, k) for k in range(500, 510)])
                a.set_output_range(span, "changed")
            cells: dict[int, list[str]] = {p: [] for p in PATTERNS}
            done = 0
            for n in (5, 40):
                train(
                    copy.deepcopy(changed),
                    case.loops,
                    a.cfg,
                    n - done,
                    dt=case.dt,
                    augment=a,
                    pattern_every=1,
                    patterns=lambda k: case.pattern(0, k),
                    first_block=500 + done,
                )
                done = n
                for p in PATTERNS:
                    cells[p].append(pct(score(a, p), frozen[p]))
            for p in PATTERNS:
                lines.append(f"| x{gain:g} / x{delay:g} | {p} | {recorded} | " + " | ".join(cells[p]) + " |")
                print(lines[-1], flush=True)
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sections", default="warm,settings,robust")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    logging.getLogger("edge.neural").setLevel(logging.ERROR)  # a line per detection otherwise
    t0 = time.perf_counter()
    case = wood_berry(60.0)
    aug = trained(case, 0, {})
    rate = runtime_rate_scale()
    text = [
        "# Eighth round: re-commissioning after a plant change (training patterns, validation changes)\n",
        f"Command: `nice -n 10 python benchmarks/choices/recommission8.py {shlex.join(argv or sys.argv[1:])}`\n",
        f"Network: config/woodberry-neural.yaml's, trained on pattern 0 ({case.cycles} cycles), learning at "
        f"{rate:g} x with its detector and adapter; windows of 900 min of training pattern 2 or 3. Cells: window 5 "
        "ISE against the same network frozen, y1 / y2, in %.\n",
    ]
    sections = args.sections.split(",")
    if "settings" in sections:
        text += ["## Settings (plant changed at window 1)\n", *settings_section(case, aug, rate), ""]
    if "warm" in sections:
        text += [
            "## Why: the trained network trained on, on the exact changed plant (window-5 metric: frozen on the "
            "pattern, against the nominal network frozen)\n",
            *warm_section(case, aug),
            "",
        ]
    if "robust" in sections:
        text += [
            "## Changes the fit cannot express exactly, and noise (record 300 min, 40 cycles; window 5)\n",
            *robust_section(case, aug, rate),
            "",
        ]
    text.append(f"Wall time {time.perf_counter() - t0:.0f} s.")
    args.out.write_text("\n".join(text) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
