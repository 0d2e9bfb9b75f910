"""Benchmark: resident memory of a long run stays flat (issue 7: "Memory is bounded").

Runs config/woodberry-sim.yaml at a 100 ms sample period on the simulated clock, as fast
as possible, with the trend streamed to a temporary folder (and, with ``--metrics``, the
Prometheus observer on 127.0.0.1), for ``--warmup`` + ``--samples`` samples. An
observer beside the others reads VmRSS from /proc/self/status every ``--every`` samples.
Target: RSS at the last sample minus RSS after the warm-up < 20 MB for 200 000 samples.
matplotlib is imported and has drawn one small figure before the run (fonts, renderer),
so the RSS after the run (CSV closed, PNG and summary written) shows what reading the
trend back and drawing it costs, not a one-off load.
Results: benchmarks/results/memory.md.

    python benchmarks/memory.py [--samples 200000] [--warmup 10000] [--metrics] [--tracemalloc] [--append]
    python benchmarks/memory.py --in-memory --append   # control: shows the measurement sees growth
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from edge.snapshot import Snapshot  # noqa: E402

TARGET_MB = 20.0


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status (Linux only)")


class MemoryProbe:
    """An observer that samples the resident memory (and traced Python memory) as the run goes."""

    def __init__(self, warmup: int, every: int, last: int) -> None:
        self.warmup, self.every, self.last = warmup, every, last
        self.points: list[tuple[int, float, float | None]] = []  # (samples done, RSS MB, traced MB)

    def on_snapshot(self, snap: Snapshot) -> None:
        done = snap.k + 1
        if done == self.warmup or done == self.last or (done > self.warmup and (done - self.warmup) % self.every == 0):
            traced = tracemalloc.get_traced_memory()[0] / 2**20 if tracemalloc.is_tracing() else None
            self.points.append((done, rss_mb(), traced))

    def close(self) -> None:
        """Nothing to release."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=200_000, help="samples after the warm-up")
    parser.add_argument("--warmup", type=int, default=10_000)
    parser.add_argument("--every", type=int, default=20_000, help="samples between two RSS readings")
    parser.add_argument("--metrics", action="store_true", help="also serve the Prometheus metrics (127.0.0.1)")
    parser.add_argument("--tracemalloc", action="store_true", help="also trace Python allocations (slow)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "memory.md")
    parser.add_argument("--append", action="store_true", help="add to the results file instead of replacing it")
    parser.add_argument(
        "--in-memory",
        action="store_true",
        help="control run: no folder, so the trend is kept in memory (up to edge.observers.MEMORY_ROWS rows)",
    )
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # one throwaway figure first: fonts and the renderer are loaded once, whatever the run length
    fig, ax = plt.subplots(2, 2)
    ax[0][0].plot([0, 1], [0, 1], label="warm-up")
    ax[0][0].legend()
    fig.tight_layout()
    fig.savefig(io.BytesIO(), format="png", dpi=110)
    plt.close(fig)

    from edge.clock import SimClock
    from edge.config import load_config
    from edge.runtime import run_app

    period = 0.1
    cfg = load_config(ROOT / "config" / "woodberry-sim.yaml")
    run = cfg.run.model_copy(update={"metrics_port": 0 if args.metrics else None})
    cfg = cfg.model_copy(update={"sample_period": period, "run": run})
    total = args.warmup + args.samples
    probe = MemoryProbe(args.warmup, args.every, total)
    if args.tracemalloc:
        tracemalloc.start()
    rss_start = rss_mb()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        out_dir = None if args.in_memory else Path(tmp) / "run"
        result = run_app(cfg, duration=total * period, clock=SimClock(), out_dir=out_dir, observers=[probe])
        wall = time.perf_counter() - t0
        rss_after = rss_mb()
        files = sorted(p.name for p in out_dir.iterdir()) if out_dir else []
        csv_mb = sum(p.stat().st_size for p in out_dir.glob("trend*.csv")) / 1e6 if out_dir else 0.0
    assert result.samples == total, f"ran {result.samples} samples, wanted {total}"
    (_, rss_warm, traced_warm), (_, rss_end, traced_end) = probe.points[0], probe.points[-1]
    growth = rss_end - rss_warm
    command = "python benchmarks/memory.py" + "".join(
        f" {flag}"
        for flag, on in (
            (f"--samples {args.samples}", args.samples != 200_000),
            (f"--warmup {args.warmup}", args.warmup != 10_000),
            (f"--every {args.every}", args.every != 20_000),
            ("--metrics", args.metrics),
            ("--tracemalloc", args.tracemalloc),
            ("--in-memory", args.in_memory),
            ("--append", args.append),
        )
        if on
    )
    lines = [
        f"### {args.samples} samples at 100 ms after {args.warmup} of warm-up"
        f" ({'CONTROL: trend in memory, no folder' if args.in_memory else 'trend streamed'}"
        f"{', metrics served' if args.metrics else ''})",
        "",
        f"Command: `{command}` (config/woodberry-sim.yaml, simulator driver, SimClock as fast as possible).",
        "",
        "| samples done | RSS MB | growth since warm-up MB |" + (" traced Python MB |" if args.tracemalloc else ""),
        "|---|---|---|" + ("---|" if args.tracemalloc else ""),
    ]
    for done, rss, traced in probe.points:
        row = f"| {done} | {rss:.1f} | {rss - rss_warm:+.1f} |"
        if traced is not None:
            row += f" {traced:.1f} |"
        lines.append(row)
    lines += [
        "",
        f"- RSS before the run {rss_start:.1f} MB; after the warm-up {rss_warm:.1f} MB; at the last sample"
        f" {rss_end:.1f} MB: growth **{growth:+.1f} MB** over {args.samples} samples"
        f" (target < {TARGET_MB:.0f} MB: {'met' if growth < TARGET_MB else 'NOT MET'}).",
        f"- After the run (CSV closed, trend.png and summary.json written): {rss_after:.1f} MB."
        if out_dir
        else f"- After the run: {rss_after:.1f} MB.",
        f"- Trend on disk: {', '.join(files)}; CSV {csv_mb:.1f} MB in total." if out_dir else "- No trend file.",
        f"- Wall time {wall:.1f} s ({wall / total * 1e6:.0f} us per sample including the probe).",
    ]
    if traced_warm is not None and traced_end is not None:
        lines.append(f"- Traced Python memory: {traced_warm:.1f} MB after the warm-up, {traced_end:.1f} MB at the end.")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.append and args.out.exists():
        args.out.write_text(args.out.read_text() + "\n" + text)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("# Memory of a long run (issue 7)\n\n" + text)
    if growth >= TARGET_MB:
        raise SystemExit(f"resident memory grew {growth:.1f} MB (target < {TARGET_MB:.0f} MB)")


if __name__ == "__main__":
    main()
