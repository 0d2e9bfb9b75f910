"""Benchmark: wall time of `edge run config/woodberry-sim.yaml` (900 min at 1 min).

Target (issue 2): under 5 s here. Measures the whole command as a user runs it
(interpreter start, imports, run, trend CSV/PNG) and the in-process run alone, over
several repetitions; reports medians. Results: benchmarks/results/run_time.md.

    python benchmarks/run_time.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    from edge.config import load_config
    from edge.runtime import run_app

    cfg_path = ROOT / "config" / "woodberry-sim.yaml"
    cli, inproc, inproc_sample = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            t = time.perf_counter()
            subprocess.run(
                [sys.executable, "-m", "edge.cli", "run", str(cfg_path), "--out", f"{tmp}/r{i}"],
                cwd=ROOT,
                check=True,
                capture_output=True,
                timeout=120,
            )
            cli.append(time.perf_counter() - t)
            cfg = load_config(cfg_path)
            t = time.perf_counter()
            result = run_app(cfg)
            inproc.append(time.perf_counter() - t)
            inproc_sample.append(inproc[-1] / result.samples)
    lines = [
        "# `edge run config/woodberry-sim.yaml`: 900 min at 1 min on the simulator",
        "",
        f"Repeats: {args.repeats}; medians of one run of this script; target < 5 s.",
        "",
        "| what | median | min | max |",
        "|---|---|---|---|",
        f"| whole command (start-up, run, CSV + PNG) | {statistics.median(cli):.2f} s | {min(cli):.2f} s | {max(cli):.2f} s |",
        f"| in-process run (no output files) | {statistics.median(inproc) * 1000:.0f} ms | {min(inproc) * 1000:.0f} ms | {max(inproc) * 1000:.0f} ms |",
        f"| per sample (read, update, write, trend row) | {statistics.median(inproc_sample) * 1e6:.0f} us | | |",
        "",
        f"Target met: {'yes' if statistics.median(cli) < 5 else 'NO'}",
    ]
    out = ROOT / "benchmarks" / "results" / "run_time.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
