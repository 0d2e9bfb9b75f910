"""Cost of one controller step with the neural augmentation (not a test).

    PYTHONPATH=. python benchmarks/step_cost.py [--steps 20000]

Median wall time of one ``NeuralController.step`` (learn + forward + supervisor) and of one
``MultiLoopController.update`` (2 PI + network), for the 27-10-2 network of the
``lee-park-2000-safe`` preset (the size the cost target is stated for), the 40-10-2
``lee-park-2000-ff`` preset and the 60-10-2 ``lee-park-2000-ff2`` preset of
config/woodberry-neural.yaml, plus 2 PI alone; one run each, the load average is quoted.
The inputs replayed are recorded on the training pattern (see control_quality.step_cost);
``lee-park-2000-ff2`` as config/woodberry-neural.yaml sets it (its per-loop learn_delay).
Writes benchmarks/results/step_cost.md (a "## Notes" section already there is kept).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from control_quality import CONFIG, step_cost, wood_berry, yaml_network

from edge.neural import NeuralConfig

OUT = Path(__file__).resolve().parent / "results"
NOTES = "## Notes"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=20000, help="steps per measurement (median over them)")
    ap.add_argument("--dt", type=float, default=1.0, help="sample period in minutes")
    args = ap.parse_args()
    load = os.getloadavg()
    rows = []
    for name in ("lee-park-2000-safe", "lee-park-2000-ff", "lee-park-2000-ff2"):
        # the default preset as config/woodberry-neural.yaml sets it (per-loop learn_delay)
        if name == "lee-park-2000-ff2":
            cfg = NeuralConfig.model_validate({"preset": name, **yaml_network(CONFIG)})
        else:
            cfg = NeuralConfig.preset_config(name)
        c = step_cost(wood_berry(args.dt), cfg, n=args.steps)
        rows.append(f"| {name} | {c['augment']:.1f} us | {c['controller']:.1f} us |")
    md = "\n".join(
        [
            "# Step cost of the neural controller\n",
            f"Command: `PYTHONPATH=. python benchmarks/step_cost.py --steps {args.steps}`; median of {args.steps} steps, "
            f"one run; {os.cpu_count()} CPUs, load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1 / 5 / 15 min) "
            "at the start. Target: neural step of the 27-10-2 network < 30 us.\n",
            "| preset | neural step (learn + forward + supervisor) | controller step (2 PI + network) |",
            "|---|---|---|",
            *rows,
            "",
        ]
    )
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / "step_cost.md"
    # hand-written notes (before / after comparisons) below NOTES survive a re-run
    old = path.read_text(encoding="utf-8") if path.exists() else ""
    notes = old[old.index(NOTES) :] if NOTES in old else ""
    path.write_text(md + ("\n" + notes if notes else ""), encoding="utf-8")
    print(md)


if __name__ == "__main__":
    main()
