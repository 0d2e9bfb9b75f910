"""What re-commissioning costs a sample (not a test).

    nice -n 10 python benchmarks/recommission_cost.py       # ~1 min on 2 shared cores

The Wood-Berry network of config/woodberry-neural.yaml (trained on pattern 0 as the benchmark
trains it), learning at the runtime rate with its detector, adapter and re-commissioning as the
YAML sets them, in the closed loop at 1 min: one nominal window of 900 min, then gains x1.3 /
delays x0.7 for three windows. Every controller step (2 PI + network + the re-commissioning's
share of work) is timed: medians while idle and recording, median and largest while the work
runs, how many samples the work took and what it did. One run; the load average is quoted.
Writes benchmarks/results/recommission_cost.md.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.choices.guard6 import trained
from benchmarks.control_quality import WINDOW, fresh_copy, runtime_rate_scale, wood_berry
from edge.controller import ControllerOutput, Frame
from edge.recommission import PATTERN_SEED, Recommissioner
from sim.closed_loop import simulate
from sim.plant import PlantChange

OUT = Path(__file__).resolve().parent / "results" / "recommission_cost.md"


class Timed:
    """The controller with every update timed and the re-commissioning's phase noted."""

    def __init__(self, ctl: Any, rc: Recommissioner) -> None:
        self.ctl, self.rc = ctl, rc
        self.rows: list[tuple[str, float]] = []

    def update(self, frame: Frame) -> ControllerOutput:
        phase = self.rc.phase
        t0 = time.perf_counter()
        out = self.ctl.update(frame)
        self.rows.append((phase, time.perf_counter() - t0))
        return out


def main() -> None:
    logging.getLogger("edge.neural").setLevel(logging.ERROR)
    load = os.getloadavg()
    case = wood_berry(60.0)
    aug = fresh_copy(trained(case, 0, {}), True, runtime_rate_scale())
    cfg = aug.cfg.adapt.recommission
    assert cfg.enabled, "config/woodberry-neural.yaml enables adapt.recommission"
    rc = Recommissioner(cfg, case.build(), case.loops, lambda k: case.pattern(PATTERN_SEED, k))
    aug.recommission = rc
    pattern = case.pattern(9000)
    # the same run without re-commissioning, then with it, alternating windows so that load
    # changes hit both alike: what its idle bookkeeping costs is the difference while idle
    bare = fresh_copy(aug, True)
    bare.recommission = None
    without = Timed(case.loops.controller(bare), rc)
    timed = Timed(case.loops.controller(aug), rc)
    plants = [case.build([PlantChange(WINDOW, gain=1.3, delay=0.7)]) for _ in range(2)]
    for _ in range(4):
        for ctl, plant in zip((without, timed), plants, strict=True):
            simulate(plant, ctl, pattern, int(round(pattern.duration / case.dt)))
    idle = np.array([q == "idle" for q, _ in timed.rows])
    bare_ms = np.array([t for _, t in without.rows])[idle] * 1e3
    ms = {p: np.array([t for q, t in timed.rows if q == p]) * 1e3 for p in ("idle", "recording", "working")}
    work = ms["working"]
    lines = [
        "# What re-commissioning costs a sample\n",
        "Command: `nice -n 10 python benchmarks/recommission_cost.py`; one run, "
        f"{os.cpu_count()} CPUs, load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} at the start.\n",
        f"config/woodberry-neural.yaml's network (record {cfg.record / 60:g} min, {cfg.cycles} cycles, "
        f"{cfg.steps_per_sample} simulated samples per real sample), 1 min period, gains x1.3 / delays x0.7 from "
        "900 min; every controller step (2 PI + network + the re-commissioning's share) timed.\n",
        "| phase | samples | median ms | largest ms |",
        "|---|---|---|---|",
        f"| none attached (same samples as idle) | {len(bare_ms)} | {np.median(bare_ms):.3f} | {bare_ms.max():.2f} |",
        *(
            f"| {p} | {len(v)} | {np.median(v):.3f} | {v.max():.2f} |" if len(v) else f"| {p} | 0 | - | - |"
            for p, v in ms.items()
        ),
        "",
        f"The work took {len(work)} samples ({len(work) / 60:.1f} h of plant time at 1 min), "
        f"{work.sum() / 1e3:.1f} s of CPU in all; most simulated samples in one real sample: {rc.max_steps}. "
        f"Outcome: {rc.last}",
    ]
    OUT.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
