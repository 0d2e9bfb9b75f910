"""Performance guard: switch the network off when it makes control worse than PI alone.

The supervisor (``supervisor.py``) compares a window's ISE with a *rough* PI-only reference
(c_ij times the squared step sizes) and divides by a calibration; it catches gross failure
while learning. This guard answers a sharper question, in every state in which the network
acts (learning or frozen): *what would the error have been under PI alone?*

For a linear plant under linear PI loops the PI-only error is a superposition: every change
s of setpoint or measured disturbance j at sample k0 adds s * h_ij(k - k0) to loop i's error,
h_ij being the PI-only closed-loop error response to a unit step of j (recorded at
commissioning with the network off: one bump test per setpoint and measured disturbance;
``edge.training.pi_step_responses`` records them on the simulator). The guard keeps that sum
running (a ring buffer of predicted future errors: a step adds its response once, each sample
pops one value), accumulates the actual and the predicted PI-only ISE per loop over a rolling
window, and trips when any loop's actual ISE exceeds ``trip_ratio`` x its prediction. The
augment then switches the network OFF (latched, with the reason; ``enable`` resumes) and the
controller hands Un to the PI integrators, so U does not bump.

What it can and cannot know online, honestly:

* it needs the recorded responses; on a real unit they come from bump tests, so they carry
  measurement noise and the plant's nonlinearity: the prediction is then approximate;
* it is exact only for a linear plant whose PI outputs do not saturate, that starts at rest
  (the first sample it sees is taken as steady state at the measured Y, so a setpoint away
  from it counts as a setpoint step) and whose only excitation is the
  measured setpoints and disturbances: unmeasured disturbances and noise raise the actual ISE
  but not the prediction, so they can trip it (a false alarm costs the network's help, never
  safety);
* the first sample after a (re)start is taken as steady state: Y at rest (so R - Y counts as a
  setpoint step) and D at ``rest_d`` (the nominal point of deviation variables; a D held away
  from it for long before a restart makes the prediction too large, i.e. the guard lenient,
  for one ``response_time``);
* a short excess is not a verdict: it trips only when the excess over ``trip_ratio`` x the
  prediction also exceeds ``tolerance`` x the ISE the window's steps would cost PI alone if
  each were isolated (sum of c_ij s^2, c_ij the ISE of a unit step response: scale-free, so
  a 0.1-mole-fraction step and a 1-degC step are judged alike), every ``check_every``; right
  after a step the prediction is still small against that, so early transients pass, and
  over a window a trip means a persistent excess; a window can end up to that much above;
* nor is an excess too small to matter on the loop's own scale: it must also exceed ``floor``
  x the PI-only ISE of a setpoint step of the loop's span (``span.r``, the size of its usual
  setpoint moves). After a feed step that barely moves a loop under PI, the scale above is
  almost nothing, and a network that costs that loop a trace early (and repays it later)
  would be switched off for it; a network pushing the wrong way exceeds the floor many times
  over (benchmarks/choices/floor7.py);
* it cannot undo the ISE accrued before it trips, and after the trip the network's earlier
  moves still propagate through the plant: a window can end slightly above ``trip_ratio``.

Pure logic, no clock, cheap: O(loops) per sample, O(loops x response length) per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.neural.config import GuardConfig


def check_step_responses(responses: object, n_loops: int, n_inputs: int, what: str, inputs: str) -> np.ndarray:
    """Recorded PI-only step responses as an array (loops x inputs x samples, finite), or a
    ValueError that says what was expected (the guard's and the plant-change detector's)."""
    try:
        h = np.asarray(responses, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} are not a table of numbers: {exc}") from exc
    if h.ndim != 3 or h.shape[:2] != (n_loops, n_inputs) or h.shape[2] < 2 or not np.all(np.isfinite(h)):
        raise ValueError(
            f"{what} must be {n_loops} loops x {n_inputs} {inputs} x samples of finite values, got shape {h.shape}"
        )
    return h


@dataclass(frozen=True)
class GuardVerdict:
    trip: bool
    reason: str
    ratio: np.ndarray | None = None


_QUIET = GuardVerdict(False, "")


class PerformanceGuard:
    """Actual vs predicted PI-only ISE per loop over a rolling window."""

    def __init__(self, cfg: GuardConfig, n_loops: int, n_disturbances: int, dt: float, loop_span: object = 1.0) -> None:
        self.cfg = cfg
        # each loop's setpoint span (the network's span.r): the floor's scale, with the responses
        self.loop_span = np.broadcast_to(np.asarray(loop_span, dtype=float), (n_loops,)).copy()
        self.n_loops, self.n_exc = n_loops, n_loops + n_disturbances
        self.dt_min = dt / 60.0
        self.length = max(2, int(round(cfg.response_time / dt)))
        self.block = max(1, int(round(cfg.check_every / dt)))
        self.n_blocks = max(1, int(round(cfg.window / cfg.check_every)))
        self.hold_blocks = int(round(cfg.hold_off / cfg.check_every))
        self.responses: np.ndarray | None = None
        self.source = "none"
        self._unit_ise = np.zeros((n_loops, self.n_exc))
        self._span_ise = np.zeros(n_loops)
        self._rest_d = np.broadcast_to(np.asarray(cfg.rest_d, dtype=float), (n_disturbances,)).copy()
        self.last_ratio: np.ndarray | None = None  # actual / predicted ISE per loop at the last check
        # at the last check, per loop: the excess over trip_ratio x predicted + tolerance x isolated,
        # in units of a span step's PI-only ISE (trips above ``floor``; how close it came)
        self.last_excess: np.ndarray | None = None
        self.trips = 0
        self.restart()

    # -- commissioning data ---------------------------------------------------------------
    def set_responses(self, responses: object, source: str) -> None:
        h = check_step_responses(responses, self.n_loops, self.n_exc, "guard responses", "inputs")
        if h.shape[2] < self.length:  # shorter than asked: the tail is taken as settled
            h = np.concatenate([h, np.repeat(h[:, :, -1:], self.length - h.shape[2], axis=2)], axis=2)
        self.responses = h[:, :, : self.length].copy()
        self.source = source
        # ISE of each isolated unit step (the supervisor's c_ij): the scale of the tolerance
        self._unit_ise = (self.responses**2).sum(axis=2) * self.dt_min
        # the ISE of a setpoint step of the loop's span under PI alone: the floor's scale
        self._span_ise = np.diagonal(self._unit_ise[:, : self.n_loops]) * self.loop_span**2
        self.restart()

    @property
    def active(self) -> bool:
        return self.cfg.enabled and self.responses is not None

    @property
    def last_level(self) -> np.ndarray | None:
        """How close the last check came to switching the network off, per loop, for an
        operator: **1.0 is the trip line** whatever the configuration (a loop above it trips,
        at once with ``persist`` 1, else once above on that many checks in a row).

        It is ``last_excess / floor``: the excess in units of the last threshold it must
        pass, so (1 - level) x floor x a span step's PI-only ISE is the ISE the window could
        still take. 0.5 is half-way from "actual = trip_ratio x prediction + the tolerance"
        to the trip; a negative value is below even that (after steps, by many floors: the
        tolerance grows with them). Why not another number: the ratio alone does not say it
        (1.35 x PI is far from a trip right after large steps, whose tolerance is large); the
        raw excess trips at ``floor``, a number that differs between configurations; the
        window's ISE as a fraction of the tripping ISE would need the window's sums, which
        the check does not keep. With ``floor`` 0 (any excess trips) it is 1 + the excess
        (in units of a span step's PI-only ISE), so that 1.0 stays the line.

        None before the first check; NaN for a loop not judged (no prediction) or whose own
        setpoint response is zero. Read-only: the decision is ``_judge``'s.
        """
        if self.last_excess is None:
            return None
        floor = self.cfg.floor
        return self.last_excess / floor if floor > 0 else 1.0 + self.last_excess

    # -- running --------------------------------------------------------------------------
    def restart(self) -> None:
        """Start afresh: the next sample is taken as steady state (after enable, load, MAN).
        The last check's numbers go too: they judged a window that is gone, and an operator
        re-enabling a tripped network must not read the trip's level until a new check."""
        self.last_ratio = None
        self.last_excess = None
        self._pred = np.zeros((self.n_loops, self.length))
        self._pos = 0
        self._last: list[float] | None = None
        self._blocks = np.zeros((self.n_blocks, 2, self.n_loops))  # [actual, predicted] ISE per block
        self._exc_blocks = np.zeros((self.n_blocks, self.n_exc))  # sum of squared steps per input
        # the block in progress in plain floats: numpy on 2-3 numbers per sample costs more than
        # the arithmetic (the same choice as the supervisor's)
        self._cur_a = [0.0] * self.n_loops
        self._cur_p = [0.0] * self.n_loops
        self._cur_exc = [0.0] * self.n_exc
        self._in_block = 0
        self._n_done = 0
        self._worse_run = np.zeros(self.n_loops, dtype=int)  # checks in a row each loop was judged worse

    def observe(self, r: np.ndarray, y: np.ndarray, d: np.ndarray) -> GuardVerdict:
        """Account one sample (r, y of every loop, measured d); a verdict at block ends."""
        if not self.active:
            return _QUIET
        assert self.responses is not None
        n = self.n_loops
        rs = [float(v) for v in r[:n]]
        ys = [float(v) for v in y[:n]]
        sig = rs + [float(v) for v in d]
        last = self._last
        if last is None:
            # the plant is taken as at rest at the first sample: a setpoint away from the
            # measurement then acts as a setpoint step of r - y (exact for a linear plant)
            last = ys + [float(v) for v in self._rest_d]
        steps = [a - b for a, b in zip(sig, last)]
        if any(steps):
            for j, s in enumerate(steps):
                self._cur_exc[j] += s * s
            idx = (self._pos + np.arange(self.length)) % self.length
            self._pred[:, idx] += np.tensordot(np.array(steps), self.responses, axes=(0, 1))
        self._last = sig
        column = self._pred[:, self._pos]
        e_pi = column.tolist()
        column[:] = 0.0
        self._pos = (self._pos + 1) % self.length
        dtm = self.dt_min
        for i in range(n):
            e = rs[i] - ys[i]
            self._cur_a[i] += e * e * dtm
            self._cur_p[i] += e_pi[i] * e_pi[i] * dtm
        self._in_block += 1
        if self._in_block < self.block:
            return _QUIET
        slot = self._n_done % self.n_blocks
        self._blocks[slot, 0] = self._cur_a
        self._blocks[slot, 1] = self._cur_p
        self._exc_blocks[slot] = self._cur_exc
        self._n_done += 1
        self._cur_a = [0.0] * n
        self._cur_p = [0.0] * n
        self._cur_exc = [0.0] * self.n_exc
        self._in_block = 0
        return self._judge()

    def _judge(self) -> GuardVerdict:
        if self._n_done <= self.hold_blocks:
            return _QUIET
        k = min(self._n_done, self.n_blocks)
        used = self._blocks[:k].sum(axis=0)
        actual, predicted = used[0], used[1]
        # the ISE these steps would cost PI alone if each were isolated: the tolerance's scale
        isolated = self._unit_ise @ self._exc_blocks[:k].sum(axis=0)
        judged = predicted > 0.0
        if not np.any(judged):
            return _QUIET
        ratio = np.where(judged, actual / np.where(judged, predicted, 1.0), np.nan)
        self.last_ratio = ratio
        excess = actual - self.cfg.trip_ratio * predicted - self.cfg.tolerance * isolated
        # the excess in units of a span step's PI-only ISE: the number the floor is compared with
        scaled = self._span_ise > 0.0
        self.last_excess = np.where(judged & scaled, excess / np.where(scaled, self._span_ise, 1.0), np.nan)
        worse = judged & (excess > self.cfg.floor * self._span_ise)
        # ``persist``: an excess that the next checks no longer show is a transient, not a verdict
        self._worse_run = np.where(worse, self._worse_run + 1, 0)
        worse &= self._worse_run >= self.cfg.persist
        if not np.any(worse):
            return GuardVerdict(False, "", ratio)
        self.trips += 1
        text = ", ".join(
            f"loop {i + 1}: ISE {actual[i]:.4g} vs PI-only {predicted[i]:.4g}" for i in np.flatnonzero(worse)
        )
        return GuardVerdict(True, f"guard: control worse than PI alone would be ({text})", ratio)

    # -- persistence ----------------------------------------------------------------------
    def responses_array(self) -> np.ndarray | None:
        return None if self.responses is None else self.responses.copy()
