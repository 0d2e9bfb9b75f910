"""The Lee & Park neural augmentation, as the ``NeuralAugment`` the controller calls.

Each sample k, ``step`` (1) learns from the last sample with the target signal
T(k) = Un(k-1) + Up(k-1) + Ud(k-1), compared with the network's output O(k-1) for the
inputs of k-1 (so the output error is Up(k-1) + Ud(k-1) whenever Un was applied as
computed), then (2) pushes sample k into the BPP and (3) returns Un(k). The controller
adds Un to the PI output, U = Uc + Un, and hands Un over to the PI integrators without a
bump whenever ``step`` starts or stops returning None.

States, visible with a reason string (``status``):

* LEARNING  the network acts and learns (learning is held, not left, while a loop is not
  in AUTO: the target signal means nothing then);
* FROZEN    the network acts with fixed weights;
* OFF       Un is not applied (``step`` returns None); the BPP keeps its history fresh.

The performance guard (``guard.py``) can switch LEARNING or FROZEN to OFF when a loop does
worse than the PI-only error predicted from recorded step responses; ``credit: response``
credits each loop's error through its own recorded pulse response instead of a fixed delay.

Operator methods ``enable``/``disable``/``freeze``/``unfreeze`` are what YAML, the CLI
and a DCS tag map to. Automatic switch-off: bad inputs (OFF until they have been good
for ``lags`` samples, then back to the previous state), non-finite weights or output
(OFF latched, weights rolled back to the last good set; ``enable`` resumes), and the
supervisor (rollback to last good weights; FROZEN after repeated rollbacks). Every
decision is logged on the ``edge.neural`` logger.

Pure logic: no clock, no I/O; the sample period is given at construction.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass
from enum import Enum

import numpy as np

from edge.controller import NeuralInputs
from edge.neural.adapt import ChangeDetector, PlantWatcher, ResidualAdapter
from edge.neural.bpp import BPP
from edge.neural.config import NeuralConfig, NeuralSetupError
from edge.neural.feedforward import FeedForward
from edge.neural.guard import PerformanceGuard
from edge.neural.network import Network
from edge.neural.supervisor import Supervisor, Verdict

log = logging.getLogger("edge.neural")


class NeuralState(str, Enum):
    LEARNING = "LEARNING"
    FROZEN = "FROZEN"
    OFF = "OFF"


@dataclass(frozen=True)
class NeuralStatus:
    """What a faceplate shows: state, why, and whether a weight update happens now."""

    state: NeuralState
    reason: str
    learning_now: bool
    updates: int
    rollbacks: int
    last_ratio: tuple[float, ...] | None
    rate_factor: float = 1.0  # learning rate x this now (the plant-change boost, adapt.py)
    adapt_reason: str = ""  # why the rate is what it is (the change detector's last decision)
    adapter_updates: int = 0  # steps the residual adapter has learned (0: the network's own output)
    # the performance guard (guard.py), for a faceplate: how close it is to switching the network off.
    # Active: it has recorded responses, is enabled and not suspended (training); it judges while
    # the network acts. Per loop at its last check (None before the first and after a restart, e.g.
    # on enable; else kept until the next one; NaN for a loop it did not judge): actual / predicted PI-only ISE, and the level, 1.0 being the
    # trip line (excess / floor: see PerformanceGuard.last_level for why that quantity)
    guard_active: bool = False
    guard_ratio: tuple[float, ...] | None = None
    guard_level: tuple[float, ...] | None = None
    # re-commissioning after a detected plant change (edge.recommission, ``recommission``): its
    # phase ("idle", "recording", "working"; "" when none is attached), the copies adopted since
    # the start and what the last re-commissioning did ("" before any)
    recommission_phase: str = ""
    recommission_adoptions: int = 0
    recommission_last: str = ""


def _vector(value: float | list[float], n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        what = "disturbance" if name.endswith(".d") else "loop"
        raise NeuralSetupError(name, f"{name} needs one value or {n} values (one per {what}), got {arr.size}")
    return arr.copy()


class _WeightGuard:
    """The hard bound |w| <= weight_max after every update, and non-finite weights caught,
    without a pass over the weights every sample: each such pass costs ~2 us, 7-8 % of a
    27-10-2 step (benchmarks/results/step_cost.md), and there would be two.

    ``upper`` is an upper bound of max |w|. A learning step moves no weight by more than the
    step's norm and decay only shrinks, so the clipping passes run only when ``upper`` plus
    the steps since it was measured could exceed the limit. Weights replaced through the
    controller (rollback, load) are measured at once (``measure``); weights written from
    outside (a corrupted memory cell) are found by measuring again every ``RECHECK`` samples,
    which also finds an infinite weight hidden behind a saturated tanh (a NaN weight always
    reaches the output, which is checked every sample).
    """

    RECHECK = 16

    def __init__(self, net: Network, limit: float) -> None:
        self.net, self.limit = net, limit
        self.measure()

    def measure(self) -> None:
        self.upper = self.net.largest_weight()  # NaN when a weight is NaN
        self._age = 0

    def after_step(self, size: float) -> None:
        """A learning step of Frobenius norm ``size`` (inf when it was not finite) was taken."""
        self.upper += size
        if not self.upper <= self.limit:
            for w in (self.net.w1, self.net.w2):
                np.minimum(w, self.limit, out=w)  # np.clip's Python wrapper costs more than these two
                np.maximum(w, -self.limit, out=w)
            self.measure()

    def finite(self) -> bool:
        """Once per sample: False when the weights are found non-finite."""
        self._age += 1
        if self._age >= self.RECHECK:
            self.measure()
        return math.isfinite(self.upper)


class NeuralController:
    """Network + BPP + supervisor + states for ``n_loops`` loops and ``n_disturbances`` measured disturbances."""

    def __init__(self, cfg: NeuralConfig, n_loops: int, n_disturbances: int, dt: float) -> None:
        if n_loops < 1 or n_disturbances < 0:
            raise ValueError("need at least one loop and a non-negative number of disturbances")
        if not dt > 0:
            raise ValueError("sample period must be > 0")
        self.cfg = cfg
        self.n_loops, self.n_disturbances, self.dt = n_loops, n_disturbances, float(dt)
        self.safe = cfg.scheme == "safe"
        self.alpha = _vector(cfg.alpha, n_loops, "alpha")
        center: dict[str, np.ndarray] = {
            k: _vector(v, n_disturbances if k == "d" else n_loops, f"center.{k}") for k, v in cfg.center.items()
        }
        span: dict[str, np.ndarray] = {
            k: _vector(v, n_disturbances if k == "d" else n_loops, f"span.{k}") for k, v in cfg.span.items()
        }
        if not self.safe:
            center, span = {}, {}  # the paper feeds raw (deviation) values
        self.bpp = BPP(
            n_loops,
            n_disturbances,
            offsets=cfg.lag_offsets(dt),
            groups=cfg.signals,
            center=center,
            span=span,
            dr_gain=cfg.dr_gain_at(dt) if self.safe else 1.0,
        )
        self.net = Network(
            self.bpp.n_inputs,
            cfg.hidden,
            n_loops,
            alpha=self.alpha,
            beta=cfg.beta,
            init_scale=cfg.init_scale,
            init_hidden_scale=cfg.init_hidden_scale,
            seed=cfg.seed,
        )
        ratio = self.dt / cfg.eta_period
        # the learning rate is per eta_period: same learning per unit of time at any sample period
        self.eta_sample = cfg.eta * ratio
        # the training rate: a plant-change boost of a reduced runtime rate never exceeds it
        self.eta_train = cfg.eta * ratio
        self.decay_keep = (1.0 - cfg.weight_decay) ** ratio if self.safe else 1.0
        # hidden-layer decay per input column (+ bias column): groups may decay differently
        self._decay_w1: float | np.ndarray = self.decay_keep
        if self.safe and cfg.decay_by_signal:
            by_group: dict[str, float] = {str(g): rate for g, rate in cfg.decay_by_signal.items()}
            rates = [by_group.get(g, cfg.weight_decay) for g in self.bpp.column_groups()]
            self._decay_w1 = (1.0 - np.array(rates + [cfg.weight_decay])) ** ratio
        self._err_clip = cfg.error_clip * self.alpha  # |T - O| <= error_clip * alpha per output
        # output_range "pattern": the bound per output from recorded data (set_output_range);
        # the error is scaled so a step moves the output as far in units of its bound as with alpha
        self.alpha_configured = self.alpha.copy()
        self.output_range_source = "configuration"
        self._out_scale: np.ndarray | None = None
        self.supervisor = Supervisor(cfg.supervisor, n_loops, n_disturbances, dt) if self.safe else None
        # network off when it does worse than PI alone would (guard.py); training suspends it
        self.perf_guard = (
            PerformanceGuard(cfg.guard, n_loops, n_disturbances, dt, loop_span=span.get("r", 1.0))
            if self.safe
            else None
        )
        self.guard_suspended = False
        # the guard's last check as tuples for ``status``, made once per check (status runs every sample)
        self._guard_seen: tuple[object, object] = (None, None)
        self._guard_view: tuple[tuple[float, ...] | None, tuple[float, ...] | None] = (None, None)
        # plant-change detector (adapt.py): raises the learning rate for a while after a change
        self.adapt = ChangeDetector(cfg.adapt, n_loops, n_disturbances, dt) if self.safe else None
        # a linear correction learned only during that boost (credit response / coupled)
        self.adapter = (
            ResidualAdapter(n_loops, self.bpp.n_inputs, cfg.adapt.adapter_rate, cfg.weight_max)
            if self.safe and cfg.adapt.adapter_rate > 0
            else None
        )
        self._adapter_out: np.ndarray | None = None
        # re-commissioning after a detection (edge.recommission), attached by whoever knows the
        # plant model and the PI loops (edge train's caller, the runtime's builder); None: none
        self.recommission: PlantWatcher | None = None
        self.fingerprint = cfg.fingerprint(n_loops, n_disturbances, self.dt)
        self.good_w1, self.good_w2 = self.net.get_weights()
        # the linear feed-forward path on the announced setpoint change (ff_horizon > 0): its
        # own bound, a fraction of the network's; learned from the same credited error
        self.ff: FeedForward | None = None
        taps = cfg.ff_taps(self.dt)  # 0 in the literal scheme
        if taps:
            dr_span = span.get("dr", span.get("r", np.ones(n_loops)))
            self.ff = FeedForward(n_loops, taps, cfg.ff_bound * self.alpha, 1.0 / dr_span)
        self.good_ff = self.ff.w.copy() if self.ff is not None else np.zeros((0, 0))
        self._phi = self.ff.zero if self.ff is not None else np.zeros(0)  # the taps of the last push
        self._uf_prev = np.zeros(n_loops)  # Uf(k-1) as computed (part of O(k-1) in T - O)
        # its rate per update is ff_rate x eta per eta_period, at any period: each tap learns once
        # per setpoint step (a step is at a tap's age in one sample only), so unlike the network's
        # its updates do not come more often at a shorter period (the reason for dr_scale 'period')
        self._ff_factor = cfg.ff_rate / ratio
        ff_decay = cfg.weight_decay if cfg.ff_decay is None else cfg.ff_decay
        self._ff_keep = (1.0 - ff_decay) ** ratio if self.safe else 1.0
        self._err = np.zeros(n_loops)  # T - O of the last sample
        self._guard = _WeightGuard(self.net, cfg.weight_max if self.safe else math.inf)
        self.state = NeuralState(cfg.initial_state.upper())
        self.reason = "initial state from configuration"
        self.updates = 0
        self.rollbacks = 0
        # training patterns the weights have learned from, per pattern seed: blocks 0..N-1 of that
        # seed's stream (``edge train``; it travels in the checkpoint, so a run's saves keep it)
        self.trained_patterns: dict[int, int] = {}
        self.last_ratio: np.ndarray | None = None
        self._have_prev = False  # the network's last forward pass was applied at k-1
        self._input_fault = False
        self._resume_state = self.state
        self._good_run = 0
        self._held = False  # learning held because not all loops are in AUTO
        # each loop's error is credited to the inputs of its learning delay before (its dead time)
        per_loop = cfg.learn_delay_samples(n_loops, self.dt)
        self._delay = max(per_loop)
        # loops with different delays: one (delay, error mask) row per distinct delay
        self._delay_groups: list[tuple[int, np.ndarray]] = []
        if len(set(per_loop)) > 1:
            self._delay_groups = [(d, (np.array(per_loop) == d).astype(float)) for d in sorted(set(per_loop))]
        self._rows_x = np.ones((len(self._delay_groups), self.bpp.n_inputs + 1))  # [x, 1] per delay group
        self._rows_e = np.zeros((len(self._delay_groups), n_loops))
        # inputs of the last acted samples, newest last (cleared when the sequence breaks)
        self._recent: deque[np.ndarray] = deque(maxlen=self._delay + 1)
        # credit "response": each loop's error filtered through its own closed-loop pulse
        # response (set_credit_responses); None until recorded (the learning delay is used)
        self.credit_responses: np.ndarray | None = None
        # credit "coupled": the whole matrix (samples x loops i x loops j, normalised, see
        # set_credit_responses) and what it was made from (raw responses, P + D energies)
        self.credit_matrix: np.ndarray | None = None
        self.credit_raw: np.ndarray | None = None
        self.credit_energy: np.ndarray | None = None
        self.u_span: np.ndarray | None = None  # output_range "pattern": the recorded U spans
        self.credit_source = "none"
        self._credit_len = max(2, int(round(cfg.credit_horizon / self.dt)))
        self._credit_x: deque[np.ndarray] = deque(maxlen=self._credit_len)
        self._credit_e = np.zeros((self._credit_len, n_loops))  # ring of errors, oldest at _credit_pos
        self._credit_pos = 0
        self._credit_count = 0
        # weights at each supervisor block boundary over the last window (for "last good")
        self._window_start: deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = deque()
        if self.supervisor is not None:
            self._window_start.append(self._weights())
        # the feed-forward path's tap vectors, aligned with _recent and _credit_x
        self._recent_phi: deque[np.ndarray] = deque(maxlen=self._delay + 1)
        self._credit_phi: deque[np.ndarray] = deque(maxlen=self._credit_len)
        log.info(
            "neural controller %s: %d-%d-%d, scheme %s, state %s",
            self.fingerprint,
            self.bpp.n_inputs,
            cfg.hidden,
            n_loops,
            cfg.scheme,
            self.state.value,
        )

    # -- the NeuralAugment interface -----------------------------------------------------
    def step(self, inputs: NeuralInputs) -> np.ndarray | None:
        """Learn from sample k-1, then return Un(k), or None when the network is off."""
        if not inputs.inputs_good:
            if not self._input_fault:
                self._input_fault = True
                self._resume_state = self.state
                if self.state is not NeuralState.OFF:
                    self._set(
                        NeuralState.OFF, "inputs not good: network off until they are good again", logging.WARNING
                    )
            self._good_run = 0
            self._have_prev = False
            self.reset_history()
            if self.adapt is not None:
                self.adapt.restart()
            return None
        if self.adapt is not None and self.adapt.active:
            self._watch_plant(inputs)
        if self._input_fault:
            self._push(inputs)
            self._good_run += 1
            if self._good_run < self.bpp.lags:
                return None
            self._input_fault = False
            if self._resume_state is not NeuralState.OFF:
                self._set(self._resume_state, f"inputs good for {self._good_run} samples: resumed")
            return self._act(pushed=True, inputs=inputs) if self.state is not NeuralState.OFF else None
        if self.state is NeuralState.OFF:
            self._push(inputs)
            self._have_prev = False
            return None
        if self.state is NeuralState.LEARNING and self._have_prev:
            if inputs.all_auto:
                if self._held:
                    self._held = False
                    log.info("learning resumed: all loops in AUTO")
                self._learn(inputs)
            elif not self._held:
                self._held = True
                log.info("learning held: not every loop is in AUTO")
        return self._act(pushed=False, inputs=inputs)

    def _watch_plant(self, inputs: NeuralInputs) -> None:
        """Feed the plant-change detector one sample (every state: off, Un is zero)."""
        assert self.adapt is not None
        if not inputs.all_auto:
            # a loop in MAN (or the first sample): the PI-only prediction starts afresh
            self.adapt.restart()
        self.adapt.observe(inputs.r, inputs.y, inputs.d, inputs.un_prev)
        if self.recommission is not None:
            self.recommission.observe(self, inputs.r, inputs.y, inputs.d, inputs.u_prev)

    def learning_rate(self) -> float:
        """The learning rate per sample now: the runtime rate, or during a plant-change boost
        ``adapt.rate_scale`` x the training rate (never above it: rate_scale <= 1), whichever
        is higher."""
        rate = self.eta_sample
        if self.adapt is not None and self.adapt.boost_left > 0:
            rate = max(rate, self.adapt.cfg.rate_scale * self.eta_train)
        return rate

    def _adapter_learns(self) -> bool:
        """The residual adapter learns while a plant-change boost raises the learning rate: not
        when the rate is the training rate anyway (``edge train``, where a detection means nothing)."""
        ad = self.adapt
        return (
            self.adapter is not None
            and ad is not None
            and ad.boost_left > 0
            and ad.cfg.rate_scale * self.eta_train > self.eta_sample
        )

    def set_adapt_responses(self, responses: object, source: str) -> None:
        """PI-only closed-loop error responses to unit steps of every setpoint, disturbance
        and loop's Un (loops x inputs x samples), for the plant-change detector."""
        if self.adapt is None:
            raise ValueError("the literal scheme has no plant-change detector")
        self.adapt.set_responses(responses, source)

    def _learn(self, inputs: NeuralInputs) -> None:
        # T(k) - O(k-1) = Un(k-1) + Up(k-1) + Ud(k-1) - O(k-1); = Up + Ud when Un was applied as computed
        err = np.add(inputs.un_prev, inputs.up_prev, out=self._err)
        err += inputs.ud_prev
        err -= self.net.out
        # T - O with O the whole output applied (adapter and feed-forward path too): Up + Ud again
        if self._adapter_out is not None:
            err -= self._adapter_out
        if self.ff is not None:
            err -= self._uf_prev
        if not self.safe:
            self.net.descend(self.eta_sample, err)
            self.updates += 1
            return
        eta = self.learning_rate()
        if self.credit_responses is not None:
            self._learn_by_response(err)
            return
        np.minimum(err, self._err_clip, out=err)  # |T - O| <= error_clip * alpha
        np.maximum(err, -self._err_clip, out=err)
        # the feed-forward path learns from the error before the output-range scaling (see _learn_by_response)
        raw = err.copy() if self.ff is not None and self._out_scale is not None else err
        if self._out_scale is not None:
            err *= self._out_scale
        if self._delay and len(self._recent) <= self._delay:
            return  # not enough history yet to know which inputs caused this error
        if self._delay_groups:
            # each loop's error is credited to the inputs of its own delay before: one batched
            # step over (inputs of k-1-d, error masked to the loops with delay d)
            rows, errs = self._rows_x, self._rows_e
            for j, (d, mask) in enumerate(self._delay_groups):
                rows[j, :-1] = self._recent[-1 - d]
                np.multiply(err, mask, out=errs[j])
            norm = self.net.descend_rows(eta, rows, errs, clip=self.cfg.grad_clip)
            if self.ff is not None:
                for d, mask in self._delay_groups:
                    self.ff.descend(eta * self._ff_factor, raw * mask, self._recent_phi[-1 - d])
        else:
            if self._delay:
                # gradient at the inputs of k-1-delay, with today's weights
                self.net.forward(self._recent[-1 - self._delay])
            norm = self.net.descend(eta, err, clip=self.cfg.grad_clip)
            if self.ff is not None:
                phi = self._recent_phi[-1 - self._delay] if self._delay else self._phi
                self.ff.descend(eta * self._ff_factor, raw, phi)
        self._after_update(eta, norm)

    def _after_update(self, eta: float, norm: float) -> None:
        """The end of every learning step: weight decay (the network's, the path's), the
        bound |w| <= weight_max, the update count."""
        if self.decay_keep != 1.0 or self.cfg.decay_by_signal:
            self.net.w1 *= self._decay_w1
            self.net.w2 *= self.decay_keep
        if self.ff is not None and self._ff_keep != 1.0:
            self.ff.w *= self._ff_keep
        self._guard.after_step(eta * min(norm, self.cfg.grad_clip) if math.isfinite(norm) else math.inf)
        self.updates += 1

    def set_credit_responses(self, responses: object, source: str, energy: object = None) -> None:
        """The PI-only closed-loop responses of Up + Ud to a unit pulse of Un, from a
        commissioning bump test (``edge.training.pi_pulse_responses`` records them on the
        simulator). Either each loop's own response (loops x samples: ``credit: response``)
        or the whole matrix (loops i x loops j x samples, Un_j -> Up_i + Ud_i: ``credit:
        coupled``) with ``energy``, each loop's PI-only sum of (Up + Ud)^2 on the training
        pattern (``edge.training.pi_action_energy``).

        Diagonal: stored sign-flipped and normalised to unit length, so the credited error
        has the size of Up + Ud and the learning rate keeps its meaning. Matrix: the step for
        Un_j is the gradient of sum_i sum_k (Up_i + Ud_i)^2 / E_i (for a PI-only P action,
        sum_i ISE_i / ISE_PI,i: the benchmark's metric, scale-free), rescaled per output by
        sqrt(E_j) / ||column j||, a positive factor per output (still a descent direction) that
        makes it the diagonal rule exactly when the off-diagonal responses are zero."""
        h = np.asarray(responses, dtype=float)
        n, length = self.n_loops, self._credit_len
        if h.shape not in ((n, length), (n, n, length)) or not np.all(np.isfinite(h)):
            raise ValueError(
                f"credit responses must be {n} loops x {length} samples (or {n} x {n} x {length}) of finite "
                f"values, got shape {h.shape}"
            )
        if h.ndim == 3:
            e = np.asarray(energy, dtype=float) if energy is not None else None
            if e is None or e.shape != (n,) or not np.all(np.isfinite(e)) or np.any(e <= 0):
                raise ValueError(f"a credit response matrix needs {n} positive finite P + D energies, got {energy!r}")
            own = np.sqrt((h[np.arange(n), np.arange(n)] ** 2).sum(axis=1))
            if np.any(own == 0):
                raise ValueError("credit responses: a loop's P + D action does not answer its own Un")
            # column norms of H_ij / sqrt(E_i) over outputs i and samples
            col = np.sqrt(((h * h).sum(axis=2) / e[:, None]).sum(axis=0))
            eff = -h * (np.sqrt(e)[None, :] / (e[:, None] * col[None, :]))[:, :, None]
            if self.cfg.credit_decouple is not None:
                eff = np.einsum("ikm,jk->ijm", eff, self._decoupler(h, e, col))
            self.credit_matrix = np.ascontiguousarray(eff.transpose(2, 0, 1))  # samples x i x j
            self.credit_raw = h.copy()
            self.credit_energy = e.copy()
            self.credit_responses = -h[np.arange(n), np.arange(n)] / own[:, None]
        else:
            norms = np.sqrt((h * h).sum(axis=1))
            if np.any(norms == 0):
                raise ValueError("credit responses: a loop's P + D action does not answer its own Un")
            self.credit_responses = -h / norms[:, None]
            self.credit_matrix = None
            self.credit_raw = None
            self.credit_energy = None
        self.credit_source = source
        self._credit_x.clear()
        self._credit_count = 0

    def _decoupler(self, h: np.ndarray, e: np.ndarray, col: np.ndarray) -> np.ndarray:
        """``credit_decouple``: the matrix P that turns the coupled credit g into P g, a damped
        Gauss-Newton step. The coupled credit is the gradient H^T W e (W = diag 1/E_i) rescaled
        per output; where two Un move the same loop most (Ogunnaike-Ray: Un1 and Un2 both
        mostly y3, their weighted columns correlate at -0.84) the gradient is dominated by that
        loop and the descent trades y1 against y3. (G + lambda diag G)^-1 H^T W e, G = H^T W H
        the Gram matrix of the weighted responses, is the Un pulse that would best have reduced
        every loop's weighted error; rescaled per output by sqrt(E_j) col_j, which makes it the
        diagonal rule when the plant is not coupled, and plain ``coupled`` (up to a factor)
        as lambda grows. Recorded data only; the per-sample cost is unchanged (P is folded in)."""
        lam = float(self.cfg.credit_decouple or 0.0)
        gram = np.einsum("ijm,ikm->jk", h, h / e[:, None, None])
        damped = gram + lam * np.diag(np.diag(gram))
        p = np.linalg.solve(damped, np.diag(col / np.sqrt(e)))  # (G + lam diag G)^-1 diag(col / sqrt E)
        p = (np.sqrt(e) * col)[:, None] * p
        if not np.all(np.isfinite(p)):
            raise ValueError("credit responses: the decoupling matrix is singular (set credit_decouple > 0)")
        return np.asarray((1.0 + lam) * p)

    def set_output_range(self, span: object, source: str) -> None:
        """``output_range: pattern``: each output's bound becomes ``output_fraction`` x the U
        span PI alone needs on the training pattern (``edge.training.pi_u_span``; with
        ``wider``, never less than the configured alpha), so a loop
        whose actuator moves 50 x another's gets a network output of that range, not one
        alpha for all. Outputs, error clip and the supervisor's saturation test follow; the
        learning error of output j is scaled by (alpha_j / bound_j)^2, which keeps a step's
        effect in units of the bound what it was with the configured alpha (the output moves
        as bound^2 x error)."""
        s = np.asarray(span, dtype=float)
        if s.shape != (self.n_loops,) or not np.all(np.isfinite(s)) or np.any(s < 0):
            raise ValueError(f"output range needs {self.n_loops} finite U spans >= 0, got {span!r}")
        # a loop the pattern never moved (span 0) keeps alpha: no data, no new bound
        bound = np.where(s > 0, self.cfg.output_fraction * s, self.alpha_configured)
        if self.cfg.output_range == "wider":
            bound = np.maximum(bound, self.alpha_configured)
        self.alpha[...] = bound
        self.net.alpha[...] = bound
        if self.ff is not None:
            self.ff.bound[...] = self.cfg.ff_bound * bound
        self._err_clip = self.cfg.error_clip * self.alpha
        self._out_scale = (self.alpha_configured / bound) ** 2
        self.u_span = s.copy()
        self.output_range_source = source

    def _learn_by_response(self, err: np.ndarray) -> None:
        """Credit the inputs of ``credit_horizon`` ago with what the loop's P + D action did
        over the horizon since, weighted by how the loop's own PI answers a pulse of its Un
        (a filtered-error / adjoint step for each loop separately; the learning delay is its
        special case of a response that is one pulse at the dead time)."""
        assert self.credit_responses is not None
        # Up + Ud of k-1 (T - O when Un was applied as computed) into the ring, oldest next
        n, pos = self._credit_len, self._credit_pos
        self._credit_e[pos] = err
        pos = self._credit_pos = (pos + 1) % n
        self._credit_count += 1
        if self._credit_count < n or len(self._credit_x) < n:
            return
        # g_i = sum_tau R_i(tau) e_i(tau samples after the credited inputs); the ring's oldest is at pos
        e = self._credit_e
        if self.credit_matrix is not None:
            # g_j = sum_m sum_i M[m, i, j] e_i(m): every loop's error through the whole matrix
            m = self.credit_matrix
            g = np.tensordot(e[pos:], m[: n - pos], axes=([0, 1], [0, 1]))
            if pos:
                g += np.tensordot(e[:pos], m[n - pos :], axes=([0, 1], [0, 1]))
        else:
            r = self.credit_responses
            g = (r[:, : n - pos] * e[pos:].T).sum(axis=1) + (r[:, n - pos :] * e[:pos].T).sum(axis=1)
        np.minimum(g, self._err_clip, out=g)
        np.maximum(g, -self._err_clip, out=g)
        eta = self.learning_rate()
        if self.ff is not None:
            # before the output-range scaling: that keeps the network's step in units of its
            # bound (its output moves as bound^2 x error); the linear path's moves as |phi|^2 x error
            self.ff.descend(eta * self._ff_factor, g, self._credit_phi[0])
        if self._out_scale is not None:
            g *= self._out_scale
        self.net.forward(self._credit_x[0])
        norm = self.net.descend(eta, g, clip=self.cfg.grad_clip)
        if self._adapter_learns():
            assert self.adapter is not None
            self.adapter.learn(g, self.net.xb)  # the same credited error, the same inputs
        self._after_update(eta, norm)

    def _act(self, *, pushed: bool, inputs: NeuralInputs) -> np.ndarray | None:
        if not pushed:
            self._push(inputs)
        x = self.bpp.x
        un = self.net.forward(x)
        self._adapter_out = None
        if self.adapter is not None and self.adapter.used:
            total = self.adapter.apply(un, self.net.xb, self.alpha)
            self._adapter_out = total - un  # what the adapter added: not the network's output O
            un = total
        ff = self.ff
        phi = self._phi
        if ff is not None:
            uf = ff.forward(phi)
            self._uf_prev[...] = uf
            ok = math.isfinite(float(uf.sum()))
        else:
            ok = True
        if not (ok and math.isfinite(float(un.sum())) and self._guard.finite()):
            self._restore_good()
            self._have_prev = False
            self._set(
                NeuralState.OFF,
                "non-finite network weights or output: rolled back to last good weights, network off until enabled",
                logging.ERROR,
            )
            return None
        if self.perf_guard is not None and not self.guard_suspended and self.perf_guard.active:
            if not inputs.all_auto:
                # a loop was not in AUTO (or this is the first sample): the PI-only prediction
                # starts afresh, this sample taken as steady state
                self.perf_guard.restart()
            if (verdict := self.perf_guard.observe(inputs.r, inputs.y, inputs.d)).trip:
                self._have_prev = False
                self._set(NeuralState.OFF, f"{verdict.reason}: network off until enabled", logging.WARNING)
                return None
        if self.supervisor is not None and self.state is NeuralState.LEARNING and inputs.all_auto:
            self._supervise(inputs, un)
        if self._delay:
            if not self._have_prev:
                self._recent.clear()  # the sequence of acted samples is broken
                self._recent_phi.clear()
            self._recent.append(x.copy())
            if ff is not None:
                self._recent_phi.append(phi if phi is ff.zero else phi.copy())
        if self.credit_responses is not None:
            # inputs and errors must stay one per sample, aligned: a sample without learning
            # (sequence broken, frozen, learning held) starts both afresh
            if not self._have_prev or self.state is not NeuralState.LEARNING or not inputs.all_auto:
                self._credit_x.clear()
                self._credit_phi.clear()
                self._credit_count = 0
            self._credit_x.append(x.copy())
            if ff is not None:
                self._credit_phi.append(phi if phi is ff.zero else phi.copy())
        self._have_prev = True
        return un + self._uf_prev if ff is not None else un.copy()

    def _supervise(self, inputs: NeuralInputs, un: np.ndarray) -> None:
        assert self.supervisor is not None
        j = self.supervisor.observe(inputs.r, inputs.y, inputs.d, un, self.alpha)
        if j.ratio is not None:
            self.last_ratio = j.ratio
        if j.verdict is Verdict.GOOD and len(self._window_start) > self.supervisor.n_blocks:
            # the weights that were in use over the whole judged window, not the newest ones:
            # weights changed an hour ago must not be vouched for by a window mostly older
            w1, w2, wf = self._window_start[0]
            self.good_w1[...] = w1
            self.good_w2[...] = w2
            self.good_ff[...] = wf
            log.info("supervisor: %s; weights from the start of the window kept as last good", j.reason)
        elif j.verdict is Verdict.DEGRADED:
            self._restore_good()
            self.rollbacks += 1
            log.warning("supervisor: %s; rolled back to last good weights", j.reason)
        elif j.verdict is Verdict.FREEZE:
            self._restore_good()
            self.rollbacks += 1
            self._set(NeuralState.FROZEN, f"supervisor: {j.reason}", logging.WARNING)
        elif j.reason:
            log.debug("supervisor: %s", j.reason)
        if j.verdict in (Verdict.DEGRADED, Verdict.FREEZE):
            self._window_start.clear()
        if j.block_end:
            self._window_start.append(self._weights())
            while len(self._window_start) > self.supervisor.n_blocks + 1:
                self._window_start.popleft()

    def _restore_good(self) -> None:
        self.net.set_weights(self.good_w1, self.good_w2)
        if self.adapter is not None:
            self.adapter.reset()
        if self.ff is not None:
            self.ff.w[...] = self.good_ff
        self._guard.measure()

    def adopt(self, other: NeuralController, source: str) -> None:
        """Take ``other``'s weights and commissioning: a copy of this network retrained on a
        re-fitted plant model (edge.recommission). Weights (also as the last good ones), the
        feed-forward path, the output bounds, the credit's responses, the guard's and the
        detector's responses, the supervisor's reference and calibration; the residual adapter's
        correction is dropped (the copy learned without it). The input history is this
        network's own: it is the plant's, and the plant is the same."""
        if other.fingerprint != self.fingerprint:
            raise ValueError("adopt: the other network has another structure or scaling")
        w1, w2 = other.net.get_weights()
        self.net.set_weights(w1, w2)
        self.good_w1[...], self.good_w2[...] = w1, w2
        if self.ff is not None and other.ff is not None:
            self.ff.w[...] = other.ff.w
            self.good_ff[...] = other.ff.w
        if other.u_span is not None:
            self.set_output_range(other.u_span, source)
        if other.credit_raw is not None and other.credit_energy is not None:
            self.set_credit_responses(other.credit_raw, source, energy=other.credit_energy)
        elif other.credit_responses is not None:
            self.set_credit_responses(-other.credit_responses, source)  # stored sign-flipped
        if self.perf_guard is not None and other.perf_guard is not None and other.perf_guard.responses is not None:
            self.perf_guard.set_responses(other.perf_guard.responses, source)
        if self.adapt is not None and other.adapt is not None and other.adapt.responses is not None:
            self.adapt.set_responses(other.adapt.responses, source)
        sup, theirs = self.supervisor, other.supervisor
        if sup is not None and theirs is not None and theirs.baseline is not None:
            sup.load_state(theirs.state())
            sup.set_baseline(theirs.baseline, source, keep_calibration=True)
        if self.adapter is not None:
            self.adapter.reset()
        self._guard.measure()
        if self.supervisor is not None:
            self.supervisor.restart()
        self._window_start.clear()
        self._window_start.append(self._weights())
        log.info("neural: weights and commissioning adopted from %s", source)

    def reset_history(self) -> None:
        """Forget the input history (BPP and the feed-forward path's taps): after a fault, or
        for a test that starts afresh."""
        self.bpp.reset()
        if self.ff is not None:
            self.ff.reset()
            self._phi = self.ff.zero

    def _weights(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of every learned weight: the network's two layers and the feed-forward path's."""
        w1, w2 = self.net.get_weights()
        return w1, w2, self.ff.w.copy() if self.ff is not None else self.good_ff.copy()

    def _push(self, inputs: NeuralInputs) -> None:
        """Store sample k in the BPP (and the feed-forward path's taps)."""
        self.bpp.push(inputs.y, inputs.u_prev, inputs.r, inputs.r_next, inputs.d)
        if self.ff is not None:
            self._phi = self.ff.push(inputs.r, inputs.r_next)

    def _set(self, state: NeuralState, reason: str, level: int = logging.INFO) -> None:
        old = self.state
        self.state, self.reason = state, reason
        if state is not NeuralState.OFF and old is NeuralState.OFF and self.perf_guard is not None:
            self.perf_guard.restart()
        if state is NeuralState.LEARNING and old is not NeuralState.LEARNING and self.supervisor is not None:
            self.supervisor.restart()
            self._window_start.clear()
            self._window_start.append(self._weights())
        log.log(level, "neural %s -> %s: %s", old.value, state.value, reason)

    # -- operator ----------------------------------------------------------------------
    def enable(self, learning: bool = True, reason: str = "operator") -> None:
        """Network on (LEARNING, or FROZEN with learning=False). After a fault, resumes
        from the last good weights."""
        if not self.net.weights_finite():
            self._restore_good()
        self._input_fault = False
        self._have_prev = False
        self._set(NeuralState.LEARNING if learning else NeuralState.FROZEN, f"enabled by {reason}")

    def disable(self, reason: str = "operator") -> None:
        """Network off: Un is handed to the PI integrators by the controller, no bump."""
        self._input_fault = False
        self._have_prev = False
        self._set(NeuralState.OFF, f"disabled by {reason}")

    def freeze(self, reason: str = "operator") -> bool:
        """Stop learning, keep acting. Ignored (False) unless LEARNING."""
        if self.state is not NeuralState.LEARNING:
            log.info("freeze by %s ignored: state is %s", reason, self.state.value)
            return False
        self._set(NeuralState.FROZEN, f"frozen by {reason}")
        return True

    def unfreeze(self, reason: str = "operator") -> bool:
        """Resume learning. Ignored (False) unless FROZEN."""
        if self.state is not NeuralState.FROZEN:
            log.info("unfreeze by %s ignored: state is %s", reason, self.state.value)
            return False
        self._have_prev = False  # do not learn from a sample taken before the switch
        self._set(NeuralState.LEARNING, f"unfrozen by {reason}")
        return True

    def mark_discontinuity(self) -> None:
        """Do not learn from the next sample (weights or history were replaced), and let
        no supervisor window vouch for weights it did not see."""
        self._have_prev = False
        self._guard.measure()
        if self.perf_guard is not None:
            self.perf_guard.restart()
        if self.adapt is not None:
            self.adapt.restart()
        if self.supervisor is not None:
            self._window_start.clear()
            self._window_start.append(self._weights())

    @property
    def status(self) -> NeuralStatus:
        learning_now = self.state is NeuralState.LEARNING and not self._held and not self._input_fault
        ratio = None if self.last_ratio is None else tuple(float(v) for v in self.last_ratio)
        factor = self.learning_rate() / self.eta_sample if self.eta_sample > 0 else 1.0
        adapt = "" if self.adapt is None else (self.adapt.reason if self.adapt.active else "no recorded responses")
        adapter = 0 if self.adapter is None else self.adapter.updates
        g = self.perf_guard
        guard_active = g is not None and g.active and not self.guard_suspended
        g_ratio, g_level = self._guard_check()
        rc = self.recommission
        return NeuralStatus(
            self.state,
            self.reason,
            learning_now,
            self.updates,
            self.rollbacks,
            ratio,
            factor,
            adapt,
            adapter,
            guard_active,
            g_ratio,
            g_level,
            "" if rc is None else rc.phase,
            0 if rc is None else rc.adoptions,
            "" if rc is None else rc.last,
        )

    def _guard_check(self) -> tuple[tuple[float, ...] | None, tuple[float, ...] | None]:
        """The guard's last ratio and level per loop as tuples; converted only when a check
        has replaced them (``_judge`` assigns new arrays), not every sample."""
        g = self.perf_guard
        if g is None:
            return None, None
        if g.last_ratio is not self._guard_seen[0] or g.last_excess is not self._guard_seen[1]:
            level = g.last_level
            self._guard_seen = (g.last_ratio, g.last_excess)
            self._guard_view = (
                None if g.last_ratio is None else tuple(g.last_ratio.tolist()),
                None if level is None else tuple(level.tolist()),
            )
        return self._guard_view
