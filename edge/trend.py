"""The trend of a run: one row per sample, kept in memory, written as CSV and a plot.

Columns: ``t_min`` then, per loop, the setpoint, measurement, output and its parts
(Up, Ui, Ud, Un), the loop state and the PV quality; per disturbance its value and
quality; and whether the network was on. The CSV is what an engineer opens in a
spreadsheet; the PNG is what they look at first.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import numpy as np


class TrendRecorder:
    def __init__(
        self, loop_names: Sequence[str], pv_names: Sequence[str], out_names: Sequence[str], dist_names: Sequence[str]
    ) -> None:
        self.loops = list(loop_names)
        self.pv_names = list(pv_names)
        self.out_names = list(out_names)
        self.dists = list(dist_names)
        cols = ["t_min"]
        for pv, out in zip(self.pv_names, self.out_names):
            cols += [f"r_{pv}", pv, out, f"{out}_p", f"{out}_i", f"{out}_d", f"{out}_n", f"state_{pv}", f"q_{pv}"]
        for d in self.dists:
            cols += [d, f"q_{d}"]
        cols += ["network"]
        self.columns = cols
        self.rows: list[list[object]] = []

    def add(self, row: list[object]) -> None:
        self.rows.append(row)

    def as_arrays(self) -> dict[str, np.ndarray]:
        if not self.rows:
            return {c: np.zeros(0) for c in self.columns}
        cols = list(zip(*self.rows))
        out: dict[str, np.ndarray] = {}
        for name, values in zip(self.columns, cols):
            try:
                out[name] = np.asarray(values, dtype=float)
            except (TypeError, ValueError):
                out[name] = np.asarray(values, dtype=object)
        return out

    def write_csv(self, path: Path) -> None:
        with path.open("w", newline="", encoding="utf-8") as fh:
            writer = csv.writer(fh)
            writer.writerow(self.columns)
            for row in self.rows:
                writer.writerow([f"{v:.9g}" if isinstance(v, float) else v for v in row])

    def plot(self, path: Path, title: str = "") -> None:
        """Y and R per loop on top, U with its parts below (matplotlib, no display)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        data = self.as_arrays()
        t = data["t_min"]
        n = len(self.pv_names)
        fig, axes = plt.subplots(2, n, figsize=(6 * n, 6), sharex=True, squeeze=False)
        for i, (pv, out) in enumerate(zip(self.pv_names, self.out_names)):
            ax = axes[0][i]
            ax.step(t, data[f"r_{pv}"], where="post", color="k", lw=1, label="setpoint")
            ax.plot(t, data[pv], lw=1.2, label=pv)
            ax.set_title(f"{self.loops[i]}: {pv}")
            ax.legend(loc="best", fontsize=8)
            ax.grid(alpha=0.3)
            ax = axes[1][i]
            ax.step(t, data[out], where="post", lw=1.2, label=f"{out} (total)")
            ax.step(t, data[f"{out}_p"] + data[f"{out}_i"] + data[f"{out}_d"], where="post", lw=0.8, label="PI part Uc")
            ax.step(t, data[f"{out}_n"], where="post", lw=0.8, label="network part Un")
            ax.set_xlabel("time [min]")
            ax.legend(loc="best", fontsize=8)
            ax.grid(alpha=0.3)
        if title:
            fig.suptitle(title)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
