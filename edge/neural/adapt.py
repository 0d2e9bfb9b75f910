"""Plant-change detector: learn faster for a while when the plant no longer matches its bump tests.

After training, online learning runs at a fraction of the training rate
(``learning_rate_scale``): at the full rate the network refits itself to the latest pattern
and ordinary tests get worse. After a plant change that small rate is too slow to adapt.
This detector tells the two situations apart from data the controller already has.

For a linear plant under linear PI loops the closed-loop error is a superposition of
responses to every step of a setpoint, a measured disturbance *and the network's own output
Un*: e_i(k) = sum_j sum_k0 s_j(k0) h_ij(k - k0). The responses h_ij are PI-only closed-loop
error responses to unit steps, recorded at commissioning (``edge.training.pi_step_responses``
for setpoints and disturbances, ``edge.training.pi_un_step_responses`` for each loop's Un;
``train`` records them on the simulator and the checkpoint carries them). On the plant they
were recorded on, the prediction is exact whatever the network does and whatever the
setpoints and disturbances do, so the residual e - e_pred is zero: the test is scale-free and
scenario-free, unlike comparing the ISE with a baseline. When the plant's gains, time
constants or delays change, the residual grows with the change.

Every ``check_every`` the detector judges a rolling ``window``: the mismatch of loop i is
its residual ISE divided by the ISE the window's setpoint and disturbance steps would cost PI
alone if each were isolated (the guard's scale, sum c_ij s_j^2). When a loop's mismatch
exceeds ``threshold``, the network learns at ``rate_scale`` x the training rate (at most the
training rate the supervisor saw; never below the runtime rate) for ``duration``, then relaxes
to the runtime rate. One boost per detection: the detector re-arms only once the mismatch has fallen below
half the threshold (the plant matches its bump tests again, e.g. after they were re-recorded).
Every transition is logged on ``edge.neural`` and shown in ``status`` (``rate_factor``,
``adapt_reason``).

What it cannot know: measurement noise and unmeasured disturbances also raise the residual
(``noise_floor``, the residual ISE per minute noise alone gives, is subtracted; a false detection costs a period of faster learning, bounded by the training rate and the
supervisor, never safety); saturating PI outputs make the prediction approximate; after a
(re)start the unknown history makes the prediction wrong until it has flushed, so no verdict
is given for ``hold_off``. When the network goes on or off, Un is handed to or from the PI
integrators without a bump (edge.controller), so that change of Un is no step.

During a boost a ``ResidualAdapter`` (``adapter_rate`` > 0; 0, off, is the default) learns too: a linear
correction on the network's own inputs added to its output, zero until a detection (so nothing
changes on the plant the network was trained on), learned by normalised LMS on the same
credited error as the network's step and frozen when the boost ends. It adds a fast linear path
to the slow, small-rate network; rates above 0.05 are unstable (the credited error is 90 min
old: docs/neural/round5-adapt.md).

Pure logic, no clock: O(loops x response length) per sample.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from edge.neural.config import AdaptConfig, NeuralSetupError
from edge.neural.guard import check_step_responses

log = logging.getLogger("edge.neural")


class PlantWatcher(Protocol):
    """What watches the plant beside the detector (edge.recommission.Recommissioner): fed
    every good sample with R(k), Y(k), D(k) and U(k-1) as applied; ``phase``, ``adoptions`` and
    ``last`` say where it stands, for status and the run's summary."""

    phase: str
    adoptions: int
    last: str

    def observe(self, net: Any, r: np.ndarray, y: np.ndarray, d: np.ndarray, u_prev: np.ndarray) -> None: ...


class ResidualAdapter:
    """Un += A [x, 1], clipped to the output bound; A learns only while the caller says so.

    A linear map on the network's input vector (with a bias) per output: about 2 x 60 numbers
    for Wood-Berry. Learned by normalised LMS on the credited error g of the network's step,
    A += rate g [x, 1]^T / |[x, 1]|^2, so ``rate`` is the fraction of g one step moves the
    output by, whatever the inputs' scale; |A| <= ``limit`` (the network's weight_max)."""

    def __init__(self, n_out: int, n_in: int, rate: float, limit: float) -> None:
        self.a = np.zeros((n_out, n_in + 1))
        self.rate, self.limit = float(rate), float(limit)
        self.updates = 0

    @property
    def used(self) -> bool:
        """Has it learned anything (a zero adapter costs nothing per sample)?"""
        return self.updates > 0

    def apply(self, un: np.ndarray, xb: np.ndarray, bound: np.ndarray) -> np.ndarray:
        """The network's output ``un`` for inputs ``xb`` = [x, 1] plus the correction, within +-bound."""
        return np.clip(un + self.a @ xb, -bound, bound)

    def learn(self, g: np.ndarray, xb: np.ndarray) -> None:
        """One normalised LMS step on the credited error ``g`` of the inputs ``xb``."""
        norm = float(xb @ xb)
        if self.rate <= 0 or not norm > 0:
            return
        self.a += (self.rate / norm) * np.outer(g, xb)
        np.clip(self.a, -self.limit, self.limit, out=self.a)
        self.updates += 1

    def reset(self) -> None:
        """Back to the network's own output (after a rollback: the adaptation learned is dropped)."""
        self.a[...] = 0.0
        self.updates = 0

    def load(self, a: object) -> None:
        arr = np.asarray(a, dtype=float)
        if arr.shape != self.a.shape or not np.all(np.isfinite(arr)):
            raise ValueError(f"adapter weights must be {self.a.shape} finite values, got shape {arr.shape}")
        self.a[...] = arr
        self.updates = int(np.any(arr != 0.0))


@dataclass(frozen=True)
class AdaptVerdict:
    """The detector's judgement of one window (at a block end)."""

    mismatch: np.ndarray  # per loop; NaN where the window had no excitation
    fired: bool
    reason: str


class ChangeDetector:
    """Residual of the recorded-response prediction of the closed-loop error; a learning-rate boost."""

    def __init__(self, cfg: AdaptConfig, n_loops: int, n_disturbances: int, dt: float) -> None:
        self.n_loops, self.n_dist = n_loops, n_disturbances
        self.n_exc = 2 * n_loops + n_disturbances  # setpoints, disturbances, then each loop's Un
        self.dt = dt
        self.dt_min = dt / 60.0
        self.responses: np.ndarray | None = None
        self.source = "none"
        self.length = 2
        self._unit_ise = np.zeros((n_loops, n_loops + n_disturbances))
        self.last_mismatch: np.ndarray | None = None
        self.detections = 0
        self.boost_left = 0  # samples of boosted learning still to come
        self.armed = True
        self.reason = "no change detected"
        self.reconfigure(cfg)

    def reconfigure(self, cfg: AdaptConfig) -> None:
        """Take new settings (e.g. another threshold or noise floor); the prediction restarts."""
        n, dt = self.n_loops, self.dt
        self.cfg = cfg
        self.block = max(1, int(round(cfg.check_every / dt)))
        self.n_blocks = max(1, int(round(cfg.window / cfg.check_every)))
        self.hold_blocks = int(round(cfg.hold_off / cfg.check_every))
        self.boost_samples = max(1, int(round(cfg.duration / dt)))
        vectors = []
        for key, value, size in (("rest_d", cfg.rest_d, self.n_dist), ("noise_floor", cfg.noise_floor, n)):
            try:
                vectors.append(np.broadcast_to(np.asarray(value, dtype=float), (size,)).copy())
            except ValueError:
                raise NeuralSetupError(f"adapt.{key}", f"adapt.{key} needs one value or {size}") from None
        self._rest_d, self._floor = vectors
        self.restart()

    # -- commissioning data ---------------------------------------------------------------
    def set_responses(self, responses: object, source: str) -> None:
        """PI-only error responses to unit steps: loops x (setpoints + disturbances + Un) x samples."""
        h = check_step_responses(
            responses, self.n_loops, self.n_exc, "adapt responses", "inputs (setpoints, disturbances, Un)"
        )
        self.responses = h.copy()
        self.length = h.shape[2]
        # inputs x (loops * samples): one matrix product adds a sample's steps to the prediction
        self._resp2 = np.ascontiguousarray(h.transpose(1, 0, 2).reshape(self.n_exc, -1))
        self.source = source
        self._unit_ise = (h[:, : self.n_loops + self.n_dist] ** 2).sum(axis=2) * self.dt_min
        self.restart()

    @property
    def active(self) -> bool:
        return self.cfg.enabled and self.responses is not None

    # -- running --------------------------------------------------------------------------
    def restart(self) -> None:
        """Start the prediction afresh (after a start, MAN, bad inputs); the boost state is
        about the plant and is kept."""
        # predicted future errors, the current sample at column _pos; twice the response length,
        # so a step's whole response is one contiguous slice (shifted back when _pos reaches it)
        self._pred = np.zeros((self.n_loops, 2 * self.length))
        self._pos = 0
        self._last: list[float] | None = None
        self._blocks = np.zeros((self.n_blocks, self.n_loops))  # residual ISE per block
        self._exc_blocks = np.zeros((self.n_blocks, self.n_loops + self.n_dist))  # squared steps per input
        self._cur_res = [0.0] * self.n_loops
        self._cur_exc = [0.0] * (self.n_loops + self.n_dist)
        self._in_block = 0
        self._n_done = 0

    def observe(self, r: np.ndarray, y: np.ndarray, d: np.ndarray, un_prev: np.ndarray) -> AdaptVerdict | None:
        """Account one sample: setpoints r, measurements y, disturbances d and the Un applied
        at the previous sample (zeros when the network was off). A verdict at block ends."""
        if self.boost_left > 0:
            self.boost_left -= 1
            if self.boost_left == 0:
                self.reason = f"learning-rate boost ended after {self.cfg.duration / 60:g} min: runtime rate again"
                log.info("adapt: %s", self.reason)
        if not self.active:
            return None
        assert self.responses is not None
        n, m, length = self.n_loops, self.n_dist, self.length
        # the per-sample arithmetic on 5-odd numbers in plain floats: numpy costs more than it
        # (the guard's choice too); numpy only for the response matrix
        rs = r[:n].tolist()
        ys = y[:n].tolist()
        uns = un_prev[:n].tolist()
        sig = rs + d.tolist() + uns
        last = self._last
        if last is None:
            # at rest at the first sample: Y at the setpoint, D at rest_d, no network output
            last = ys + self._rest_d.tolist() + [0.0] * n
        steps = [a - b for a, b in zip(sig, last)]
        if any(uns) != any(last[n + m :]):
            # the network went on or off: the controller hands Un to / from the PI integrators
            # without a bump, so U did not step (a network acting from its first sample is the
            # plant at rest with that Un)
            steps[n + m :] = [0.0] * n
        self._last = sig
        pos = self._pos
        if pos == length:  # shift the second half back: the ring's wrap, once per response length
            self._pred[:, :length] = self._pred[:, length:]
            self._pred[:, length:] = 0.0
            pos = 0
        if any(steps):
            exc = self._cur_exc
            for j in range(n + m):
                exc[j] += steps[j] * steps[j]
            self._pred[:, pos : pos + length] += (np.array(steps) @ self._resp2).reshape(n, length)
        e_pred = self._pred[:, pos].tolist()
        self._pos = pos + 1
        cur, dtm = self._cur_res, self.dt_min
        for i in range(n):
            res = rs[i] - ys[i] - e_pred[i]
            cur[i] += res * res * dtm
        self._in_block += 1
        if self._in_block < self.block:
            return None
        slot = self._n_done % self.n_blocks
        self._blocks[slot] = self._cur_res
        self._exc_blocks[slot] = self._cur_exc
        self._n_done += 1
        self._cur_res = [0.0] * n
        self._cur_exc = [0.0] * (n + self.n_dist)
        self._in_block = 0
        return self._judge()

    def _judge(self) -> AdaptVerdict | None:
        if self._n_done <= self.hold_blocks:
            return None
        k = min(self._n_done, self.n_blocks)
        # what measurement noise alone gives over the judged blocks is no evidence of a change
        residual = np.maximum(self._blocks[:k].sum(axis=0) - self._floor * k * self.block * self.dt_min, 0.0)
        isolated = self._unit_ise @ self._exc_blocks[:k].sum(axis=0)
        judged = isolated > 0.0
        if not np.any(judged):
            return None
        mismatch = np.where(judged, residual / np.where(judged, isolated, 1.0), np.nan)
        self.last_mismatch = mismatch
        over = judged & (mismatch > self.cfg.threshold)
        if self.armed and np.any(over):
            self.armed = False
            self.detections += 1
            self.boost_left = self.boost_samples
            text = ", ".join(f"loop {i + 1} {mismatch[i]:.3g}" for i in np.flatnonzero(over))
            self.reason = (
                f"plant differs from its recorded responses (residual / PI step ISE: {text} > "
                f"{self.cfg.threshold:g}): learning at {self.cfg.rate_scale:g} x the training rate for "
                f"{self.cfg.duration / 60:g} min"
            )
            log.warning("adapt: %s", self.reason)
            return AdaptVerdict(mismatch, True, self.reason)
        if not self.armed and self.boost_left == 0 and np.all(~judged | (mismatch < 0.5 * self.cfg.threshold)):
            self.armed = True
            self.reason = "plant matches its recorded responses again: detector re-armed"
            log.info("adapt: %s", self.reason)
        return AdaptVerdict(mismatch, False, "")

    # -- persistence ----------------------------------------------------------------------
    def responses_array(self) -> np.ndarray | None:
        return None if self.responses is None else self.responses.copy()
