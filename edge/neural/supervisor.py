"""Performance supervisor: is the network making control better or worse than PI alone?

A deployed controller cannot re-run the plant with PI alone to compare, and the ISE of a
window depends mostly on how hard the plant was excited in it (setpoint moves and
disturbances), not on the controller. What it *can* observe every sample is the error
e = R - Y and the changes in setpoints and measured disturbances. For a linear loop
under PI alone, the ISE caused by an isolated step of size s in input j on loop i is
c_ij * s^2, so the PI-only reference ISE of a window is

    ref_i = sum_j c_ij * sum_(steps in window) s_j^2  +  noise_floor_i * window_minutes

with c (``baseline``) measured at commissioning with the network off (one bump test per
setpoint and disturbance, or on the simulator with ``training.pi_baseline``). The
verdict is the ratio ISE_i / ref_i over a rolling window (divided, with ``calibrate``,
by the ratio of the first judged window, when the network starting from near-zero weights
still acts as PI: this removes the bias of the approximate reference), judged every ``check_every``
and only when the window held enough excitation (ref >= min_reference) to mean
something. The reference is approximate (overlapping steps interact; a step near the
window edge is counted whole), so the thresholds are deliberately loose: it exists to
catch a network that makes things clearly worse, not to grade a good one.

Independently of any baseline it watches for divergence: an output pinned at +/-alpha
for most of a window means the network saturated (tanh dead zone, learning stalls).

Decisions (``Verdict``) are returned to the augment, which acts on them and logs them:
GOOD (snapshot these weights as last good), DEGRADED (roll back to the last good
weights), FREEZE (too many rollbacks: stop learning), or NONE. Pure logic, no clock.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from edge.neural.config import SupervisorConfig


class Verdict(str, Enum):
    NONE = "none"
    GOOD = "good"
    DEGRADED = "degraded"
    FREEZE = "freeze"


@dataclass(frozen=True)
class Judgement:
    verdict: Verdict
    reason: str
    ratio: np.ndarray | None = None
    block_end: bool = False  # a check block just ended (the augment snapshots its weights)


_NOTHING = Judgement(Verdict.NONE, "")  # the answer of almost every sample: built once


class Supervisor:
    """Rolling-window ISE ratio to a PI-only reference, plus a saturation watch."""

    def __init__(self, cfg: SupervisorConfig, n_loops: int, n_disturbances: int, dt: float) -> None:
        self.cfg = cfg
        self.n_loops, self.n_disturbances = n_loops, n_disturbances
        self.dt_min = dt / 60.0
        self.block = max(1, int(round(cfg.check_every / dt)))
        self.n_blocks = max(1, int(round(cfg.window / cfg.check_every)))
        n_exc = n_loops + n_disturbances
        self.baseline: np.ndarray | None = None
        self.baseline_source = "none"  # "config", "checkpoint", "simulator" or "none"
        if cfg.baseline is not None:
            self.baseline = self.check_baseline(cfg.baseline)
            self.baseline_source = "config"
        self.noise_floor = np.broadcast_to(np.asarray(cfg.noise_floor, dtype=float), (n_loops,)).copy()
        self.ise_blocks = np.zeros((self.n_blocks, n_loops))
        self.exc_blocks = np.zeros((self.n_blocks, n_exc))
        self.sat_blocks = np.zeros(self.n_blocks)
        self.blocks_seen = 0  # blocks in the current window (reset after a rollback)
        self.total_blocks = 0  # blocks since start, for the strike memory
        self.samples_in_block = 0
        self.strikes: list[int] = []  # total_blocks at which a rollback happened
        self._last: list[float] | None = None  # last [r, d] seen, for step sizes
        # the block in progress, in plain floats (numpy on 2-3 numbers per sample costs ~10 % of a
        # controller step, benchmarks/step_cost.py); the arrays above hold the finished blocks
        self._ise: list[float] = [0.0] * n_loops
        self._exc: list[float] = [0.0] * n_exc
        self._sat = 0
        self.calibration: np.ndarray | None = None  # largest ratios of the first judged windows
        self.cal_count = 0  # judged windows in the calibration so far

    def check_baseline(self, baseline: object) -> np.ndarray:
        """The baseline as an array, or ValueError: one row per loop, one column per
        setpoint then per disturbance, finite and >= 0 (an ISE per unit step squared)."""
        n_exc = self.n_loops + self.n_disturbances
        try:
            c = np.asarray(baseline, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"supervisor baseline is not a table of numbers: {exc}") from exc
        if c.shape != (self.n_loops, n_exc) or not np.all(np.isfinite(c)) or np.any(c < 0):
            raise ValueError(
                f"supervisor.baseline must be {self.n_loops} rows x {n_exc} columns of finite values >= 0 "
                f"(one row per loop; columns: setpoints then disturbances), got shape {c.shape}"
            )
        return c.copy()

    def set_baseline(self, baseline: object, source: str, *, keep_calibration: bool = False) -> None:
        """Install a PI-only reference measured elsewhere (simulator, checkpoint).

        A calibration made against another reference means nothing, so it is dropped
        unless the caller restores the calibration that was made with this baseline
        (a checkpoint stores both)."""
        self.baseline = self.check_baseline(baseline)
        self.baseline_source = source
        if not keep_calibration:
            self.calibration = None
            self.cal_count = 0

    def observe(
        self, r: np.ndarray, y: np.ndarray, d: np.ndarray, un: np.ndarray | None, alpha: np.ndarray
    ) -> Judgement:
        """Account one sample; at the end of each block, judge the window."""
        if not self.cfg.enabled:
            return _NOTHING
        n = self.n_loops
        if self.samples_in_block == 0:
            self._ise = [0.0] * n
            self._exc = [0.0] * len(self._exc)
            self._sat = 0
        dtm = self.dt_min
        for i in range(n):
            e = float(r[i]) - float(y[i])
            self._ise[i] += e * e * dtm
        sig = [float(v) for v in r[:n]] + [float(v) for v in d]
        if self._last is not None:
            for i, (v, before) in enumerate(zip(sig, self._last)):
                self._exc[i] += (v - before) * (v - before)
        self._last = sig
        if un is not None:
            lim = self.cfg.saturation_limit
            if any(abs(float(un[i])) >= lim * float(alpha[i]) for i in range(n)):
                self._sat += 1
        self.samples_in_block += 1
        if self.samples_in_block < self.block:
            return _NOTHING
        self._store_block()
        self.samples_in_block = 0
        self.blocks_seen += 1
        self.total_blocks += 1
        j = self._judge()
        return Judgement(j.verdict, j.reason, j.ratio, block_end=True)

    def _store_block(self) -> None:
        """The block in progress into its slot of the window."""
        slot = self.blocks_seen % self.n_blocks
        self.ise_blocks[slot] = self._ise
        self.exc_blocks[slot] = self._exc
        self.sat_blocks[slot] = self._sat

    def _judge(self) -> Judgement:
        n = min(self.blocks_seen, self.n_blocks)
        samples = n * self.block
        if self.blocks_seen < self.n_blocks:
            return _NOTHING  # wait for one full window
        sat = self.sat_blocks.sum() / samples
        if sat >= self.cfg.saturation_fraction:
            return self._strike(f"network output saturated in {100 * sat:.0f}% of the window", None)
        if self.baseline is None:
            return _NOTHING
        ise = self.ise_blocks.sum(axis=0)
        exc = self.exc_blocks.sum(axis=0)
        ref = self.baseline @ exc + self.noise_floor * samples * self.dt_min
        if np.any(ref < self.cfg.min_reference):
            return Judgement(Verdict.NONE, "window not excited enough to judge")
        ratio = ise / ref
        if self.cfg.calibrate:
            # the reference's bias depends on what a window holds (a cycle that starts at rest,
            # overlapping steps): one window is not enough, the largest of the first few is a
            # bias the network (still ~PI while they pass) cannot be blamed for
            if self.cal_count < self.cfg.calibrate_windows:
                self.calibration = ratio.copy() if self.calibration is None else np.maximum(self.calibration, ratio)
                self.cal_count += 1
                return Judgement(
                    Verdict.NONE,
                    f"calibrating ({self.cal_count}/{self.cfg.calibrate_windows}): ratios "
                    + ", ".join(f"{v:.3f}" for v in self.calibration),
                    None,
                )
            assert self.calibration is not None
            ratio = ratio / self.calibration
        text = ", ".join(
            f"loop {i + 1}: ISE {ise[i]:.4g} / PI ref {ref[i]:.4g} = {ratio[i]:.2f}" for i in range(self.n_loops)
        )
        if np.any(ratio > self.cfg.degrade_ratio):
            return self._strike(f"performance worse than PI reference ({text})", ratio)
        if np.all(ratio <= self.cfg.good_ratio):
            return Judgement(Verdict.GOOD, f"performance good ({text})", ratio)
        return Judgement(Verdict.NONE, f"performance acceptable ({text})", ratio)

    def _strike(self, reason: str, ratio: np.ndarray | None) -> Judgement:
        now = self.total_blocks
        self.strikes = [b for b in self.strikes if now - b < self.cfg.strike_memory * self.n_blocks] + [now]
        # after a rollback, judge a fresh window: the old one was made by the old weights
        self.blocks_seen = 0
        self._clear()
        if len(self.strikes) >= self.cfg.max_rollbacks:
            self.strikes = []
            return Judgement(Verdict.FREEZE, f"{reason}; {self.cfg.max_rollbacks} rollbacks, freezing", ratio)
        return Judgement(Verdict.DEGRADED, reason, ratio)

    def _clear(self) -> None:
        self.ise_blocks[:] = 0.0
        self.exc_blocks[:] = 0.0
        self.sat_blocks[:] = 0.0
        self.samples_in_block = 0

    def restart(self) -> None:
        """Start a fresh window (after the network was off, frozen or reloaded)."""
        self.blocks_seen = 0
        self._clear()
        self._last = None

    # -- persistence -------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray]:
        self._store_block()  # the block in progress is saved too
        return {
            "ise_blocks": self.ise_blocks.copy(),
            "exc_blocks": self.exc_blocks.copy(),
            "sat_blocks": self.sat_blocks.copy(),
            "counters": np.array([self.blocks_seen, self.samples_in_block, self.total_blocks], dtype=np.int64),
            "strikes": np.array(self.strikes, dtype=np.int64),
            "calibration": np.full(self.n_loops, np.nan) if self.calibration is None else self.calibration.copy(),
            "cal_count": np.array(self.cal_count, dtype=np.int64),
        }

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        for key in ("ise_blocks", "exc_blocks", "sat_blocks"):
            if np.asarray(state[key]).shape != getattr(self, key).shape:
                raise ValueError(f"supervisor {key} shape does not match")
        self.ise_blocks[...] = state["ise_blocks"]
        self.exc_blocks[...] = state["exc_blocks"]
        self.sat_blocks[...] = state["sat_blocks"]
        self.blocks_seen, self.samples_in_block, self.total_blocks = (int(v) for v in state["counters"])
        self.strikes = [int(v) for v in state["strikes"]]
        slot = self.blocks_seen % self.n_blocks  # the block in progress continues
        self._ise = [float(v) for v in self.ise_blocks[slot]]
        self._exc = [float(v) for v in self.exc_blocks[slot]]
        self._sat = int(self.sat_blocks[slot])
        cal = np.asarray(state["calibration"], dtype=float)
        if cal.shape != (self.n_loops,):
            raise ValueError("supervisor calibration shape does not match")
        self.calibration = None if np.any(np.isnan(cal)) else cal.copy()
        # checkpoints from before the multi-window calibration hold a finished one
        default = 0 if self.calibration is None else self.cfg.calibrate_windows
        self.cal_count = int(state["cal_count"]) if "cal_count" in state else default
        self._last = None
