"""Seventh round (issue 12): does the plant-change detector still fire on Ogunnaike-Ray's nominal plant?

Round 5 (``adapt5.py --sections detector-or``, networks of 110 cycles on one pattern) found the
detector firing on ordinary servo and mixed tests of the unchanged Ogunnaike-Ray column, which is
why the residual adapter is off by default (``AdaptConfig.adapter_rate``). This re-measures it with
the network the YAML now trains (config/ogunnaike-ray-neural.yaml: 220 cycles, a new pattern each),
frozen, detector on at its defaults, on the validation seeds 1-8 and the extended 9-40 (never a
test seed): per kind, the tests it fired in and the largest mismatch (residual ISE / the PI-only
cost of the window's steps; it fires above ``adapt.threshold``, 0.05).

    nice -n 10 python benchmarks/choices/detector7.py          # ~2 min on 2 shared cores

Writes benchmarks/results/choices_detector7.md (or ``--out``).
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

from benchmarks.choices.guard6 import trained
from benchmarks.control_quality import fresh_copy, from_config, run

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_detector7.md"


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=40, help="validation seeds 1..N")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    logging.getLogger("edge.neural").setLevel(logging.ERROR)  # one line per detection otherwise
    t0 = time.perf_counter()
    case = from_config("ogunnaike-ray")
    aug = trained(case, 0, {})
    rows = []
    for kind in case.kinds():
        fired, peak = 0, -np.inf
        for seed in range(1, args.seeds + 1):
            a = fresh_copy(aug, False)
            detector = a.adapt
            assert detector is not None and detector.active
            worst = [-np.inf]
            judge = detector._judge

            def watched(judge=judge, detector=detector, worst=worst):
                verdict = judge()
                if detector.last_mismatch is not None:
                    worst[0] = max(worst[0], float(np.nanmax(detector.last_mismatch, initial=-np.inf)))
                return verdict

            detector._judge = watched  # type: ignore[method-assign]
            run(case.loops.controller(a), case.build(), case.scenario(kind, seed))
            fired += int(detector.detections > 0)
            peak = max(peak, worst[0])
        rows.append(f"| {kind} | {fired} of {args.seeds} | {peak:.3g} |")
        print(rows[-1], flush=True)
    text = [
        "# Seventh round: the plant-change detector on Ogunnaike-Ray's nominal plant (validation seeds only)\n",
        f"Command: `nice -n 10 python benchmarks/choices/detector7.py {shlex.join(argv or sys.argv[1:])}`\n",
        f"Network: config/ogunnaike-ray-neural.yaml as it trains ({case.cycles} cycles, a new pattern every "
        f"{case.pattern_every} cycle(s), training pattern 0), frozen, detector at its defaults (threshold 0.05); "
        f"test scenarios with seeds 1-{args.seeds}, the plant unchanged.\n",
        "| test | detector fired in | largest mismatch |",
        "|---|---|---|",
        *rows,
        f"\nWall time {time.perf_counter() - t0:.0f} s.",
    ]
    args.out.write_text("\n".join(text) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
