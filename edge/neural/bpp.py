"""Lee & Park's buffer and pre-processor (BPP): stores past samples and scales them.

At sample k the network sees, for every lag n = 0 .. lags-1 (the paper: n = 0, 1, 2),
with m = n * spacing samples (spacing 1: the paper at its own 3-minute period), or with
m = offsets[n] when explicit, possibly non-uniform, lag ages are given (dense lags for
the first minutes after a change, sparse ones further back):

    Y(k-m)        the measured controlled variables
    U(k-1-m)      the applied manipulated variables
    R(k-m)        the setpoints
    R(k-m+1)      the next setpoints (as known at k-m: the scenario / DCS value, else R(k-m))
    D(k-m)        the measured disturbances
    R(k-m+1)-R(k-m)  (group ``dr``, optional) the announced setpoint change: non-zero only in
                  the sample before a step, so with dense lags it marks how long ago a step
                  began (a step-onset feature), which setpoint levels only show as a difference;
                  scaled by its span and multiplied by ``dr_gain``

``spacing`` keeps the time the network looks back independent of the sample period:
the paper's three lags at 3 min span 6 min of history, which covers most of the
Wood-Berry dead times; three lags at 1 min would span only 2 min. With
``lag_spacing: 3 min`` a 1-minute controller sees the same 27 signals at the same ages
as the paper's 3-minute one (while still acting and learning every minute).

Which U is "known" at k: Un(k) is an input of U(k) = Uc(k) + Un(k), so U(k) itself
cannot be an input to the network that computes it. The most recent manipulated value
the controller knows is U(k-1), the value it applied (after clamping and rate limits),
so "U(k-n)" is read as the applied U shifted back one sample. For Wood-Berry
(2 loops, 1 disturbance, 3 lags) this is 3*(2+2+2+2+1) = 27 inputs, as in the paper.

Scaling: each signal is mapped to (value - center) / span before it reaches the
network, with center and span per signal (engineering range of the tag). Spans of 1
and centers of 0 give the paper's literal raw inputs. Before the first sample the
buffer holds nothing: the first sample is taken as a plant at rest at its measurement (older
lags: setpoints at Y, disturbances at their centers, no setpoint change; Y and U as now),
so a setpoint or disturbance away from rest at the first sample is seen as a step that just
happened, as the performance guard sees it, not as a level held for the whole history.

Pure logic, preallocated: ``push`` shifts the history and writes the scaled input vector
into one reused array.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

GROUPS = ("y", "u", "r", "r_next", "d", "dr")
PAPER_GROUPS = GROUPS[:5]  # the paper's BPP; dr is an option


class BPP:
    """History of the last ``lags`` samples of the selected signal groups, scaled."""

    def __init__(
        self,
        n_loops: int,
        n_disturbances: int,
        *,
        lags: int = 3,
        spacing: int = 1,
        offsets: Sequence[int] | None = None,
        groups: Sequence[str] = PAPER_GROUPS,
        center: dict[str, np.ndarray] | None = None,
        span: dict[str, np.ndarray] | None = None,
        dr_gain: float = 1.0,
    ) -> None:
        if lags < 1:
            raise ValueError("lags must be >= 1")
        if spacing < 1:
            raise ValueError("lag spacing must be >= 1 sample")
        self.spacing = spacing
        if offsets is None:
            offsets = [n * spacing for n in range(lags)]
        offs = [int(o) for o in offsets]
        if not offs or offs[0] != 0 or any(b <= a for a, b in zip(offs, offs[1:])):
            raise ValueError(f"lag offsets must start at 0 and increase strictly, got {offs}")
        lags = len(offs)
        self.offsets = np.array(offs, dtype=np.intp)
        # uniform offsets take a strided view (cheaper than a gather)
        self._stride = offs[1] - offs[0] if len(offs) > 1 else 1
        self._uniform = all(b - a == self._stride for a, b in zip(offs, offs[1:]))
        unknown = [g for g in groups if g not in GROUPS]
        if unknown:
            raise ValueError(f"unknown BPP signal group(s) {unknown}; known: {GROUPS}")
        if not groups:
            raise ValueError("the BPP needs at least one signal group")
        self.n_loops, self.n_disturbances, self.lags = n_loops, n_disturbances, lags
        self.groups = tuple(g for g in GROUPS if g in groups)  # canonical order
        widths = {"y": n_loops, "u": n_loops, "r": n_loops, "r_next": n_loops, "d": n_disturbances, "dr": n_loops}
        self.widths = {g: widths[g] for g in self.groups}
        self.row_width = sum(self.widths.values())
        # (source index in push's arguments, start, end) of every non-empty group in the row
        self._slots: list[tuple[int, int, int]] = []
        pos = 0
        for g in self.groups:
            if self.widths[g]:
                self._slots.append((GROUPS.index(g), pos, pos + self.widths[g]))
                pos += self.widths[g]
        if self.row_width == 0:
            raise ValueError("the selected BPP signal groups are empty")
        if not (np.isfinite(dr_gain) and dr_gain > 0):
            raise ValueError(f"BPP dr_gain must be finite and > 0, got {dr_gain}")
        c_row, s_row = [], []
        for g in self.groups:
            key = "r" if g == "r_next" else g  # the next setpoint is scaled like the setpoint
            c_value = 0.0 if g == "dr" else (center or {}).get(key, 0.0)  # a change has no offset
            c = np.broadcast_to(np.asarray(c_value, dtype=float), (widths[g],))
            s_value = (span or {}).get(key, (span or {}).get("r", 1.0) if g == "dr" else 1.0)  # dr: own span, else r's
            s = np.broadcast_to(np.asarray(s_value, dtype=float), (widths[g],))
            if g == "dr":
                s = s / dr_gain
            if not (np.all(np.isfinite(c)) and np.all(np.isfinite(s)) and np.all(s > 0)):
                raise ValueError(f"BPP center/span of {key!r} must be finite, spans > 0")
            c_row.append(c)
            s_row.append(s)
        self._center_row = np.concatenate(c_row)
        self._inv_span_row = 1.0 / np.concatenate(s_row)
        self.hist = np.zeros((offs[-1] + 1, self.row_width))  # scaled rows, row n = sample k-n
        self._x2d = np.zeros((lags, self.row_width))
        self._row = np.zeros(self.row_width)
        self._dr = np.zeros(n_loops)
        self._want_dr = "dr" in self.groups
        self.filled = False

    @property
    def x(self) -> np.ndarray:
        """The current scaled network input (a view, valid until the next push)."""
        return self._x2d.reshape(-1)

    def column_groups(self) -> list[str]:
        """The signal group of every network input, in input order (lag-major rows)."""
        row = [g for g in self.groups for _ in range(self.widths[g])]
        return row * self.lags

    @property
    def n_inputs(self) -> int:
        return self.lags * self.row_width

    def push(self, y: np.ndarray, u_prev: np.ndarray, r: np.ndarray, r_next: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Store sample k and return the scaled input vector (a view, reused)."""
        row = self._row
        dr = self._dr
        if self._want_dr:
            np.subtract(r_next, r, out=dr)
        srcs = (y, u_prev, r, r_next, d, dr)
        for i, a, b in self._slots:
            row[a:b] = srcs[i]
        row -= self._center_row
        row *= self._inv_span_row
        if self.filled:
            self.hist[1:] = self.hist[:-1]
            self.hist[0] = row
        else:
            self.hist[1:] = self._rest_row(y)
            self.hist[0] = row
            self.filled = True
        self._gather()
        return self._x2d.reshape(-1)

    def _rest_row(self, y: np.ndarray) -> np.ndarray:
        """The scaled row of a plant at rest at measurement y: setpoints at y (so a setpoint
        away from y is a step now, not a level held for ever), disturbances at their centers
        (the nominal point), no setpoint change, Y and U as now. The same start-up assumption
        as the performance guard's (guard.py)."""
        rest = self._row.copy()
        for i, a, b in self._slots:
            if GROUPS[i] in ("r", "r_next"):
                rest[a:b] = (np.asarray(y, dtype=float) - self._center_row[a:b]) * self._inv_span_row[a:b]
            elif GROUPS[i] in ("d", "dr"):
                rest[a:b] = 0.0
        return rest

    def _gather(self) -> None:
        if self._uniform:
            self._x2d[...] = self.hist[:: self._stride]
        else:
            np.take(self.hist, self.offsets, axis=0, out=self._x2d)

    def reset(self) -> None:
        """Forget the history (after a fault or a long OFF period: old samples are stale)."""
        self.hist[:] = 0.0
        self._x2d[:] = 0.0
        self.filled = False

    def state(self) -> dict[str, np.ndarray]:
        return {"hist": self.hist.copy(), "filled": np.array(self.filled)}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        hist = np.asarray(state["hist"], dtype=float)
        if hist.shape != self.hist.shape:
            raise ValueError(f"BPP history shape {hist.shape} does not match {self.hist.shape}")
        self.hist[...] = hist
        self._gather()
        self.filled = bool(state["filled"])
