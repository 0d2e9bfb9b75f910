"""Dynamic matrix control (DMC): a multivariable linear MPC used as the benchmark anchor.

Why it is here: the neural controller is judged against the multi-loop PI it augments,
but "better than PI" says little on its own. A DMC built from the plant model shows
what a model-based multivariable controller with feed-forward achieves on the same
plant and scenarios, so learned controllers can be placed between the two.

The model (Cutler & Ramaker 1980; Garcia & Morari 1982 for the state-shift form)
-------------------------------------------------------------------------------
``s[n, i, j]`` is output i, n samples after a unit step in input j held from sample 0.
It is computed by stepping the exact ZOH plant ``FOPDTMatrix`` (so fractional delays
such as 8.1 min at a 1- or 3-minute period are exact) up to the model horizon N, the
first sample at which every channel is within ``settle_tol`` of its gain; beyond N the
response is taken as settled (``s[n] = s[N]``). Inputs are the manipulated variables
followed by the measured disturbances, as in the plant.

The controller keeps the *free response* ``Yf[l]`` (l = 0..N): what the model predicts
for y(k+l) if no input moved from now on. Each sample k:

1. the measured disturbance move ``dd(k) = d(k) - d(k-1)`` enters the free response
   through its own step response (feed-forward: d is measured, its future is assumed
   constant at d(k));
2. bias (output-disturbance) correction: ``b = y(k) - Yf[0]``, added to the whole
   prediction. This is what makes DMC offset free under model mismatch and
   unmeasured disturbances;
3. the moves ``du(k..k+M-1)`` minimise
   ``sum_{l=1..P} |W (r(k) - yhat(k+l))|^2 + sum_m |L du(k+m)|^2``
   with ``yhat = Yf[1..P] + b + A du`` (A the dynamic matrix). Unconstrained, the first
   move is ``du(k) = K1 (r - Yf[1..P] - b)`` with K1 precomputed: one matrix-vector
   product per sample. The setpoint is held at r(k) over the horizon;
4. the applied move enters the free response, which then shifts by one sample.

Constraints (no QP)
-------------------
Input limits ``u_min/u_max`` and move limits ``du_max`` (per sample) are enforced on
the first move only, by clipping: if an input's first move would break a limit, that
input's move is fixed at the clipped value and the remaining first-move variables are
re-optimised with it fixed (a small equality-constrained least squares, repeated until
no new input clips, at most once per input). The re-optimisation matters for a coupled
plant: when u1 saturates, u2 is chosen knowing it. Later moves of the horizon are not
constrained, so this is not the constrained optimum; it is the classical industrial
DMC treatment, and because only the applied move enters the model there is no windup.
Inputs in MAN (``frame.manual``) are handled the same way (fixed at their manual
value), so the others keep optimising around them.

Bad data: a bad or non-finite measurement holds every input (the prediction of every
output depends on all of them) while the model keeps advancing; a bad disturbance
reading is treated as "unchanged since the last good one".

Defaults, tuned on Wood-Berry
-----------------------------
P = ceil((max delay + 4 max tau) / dt), capped at 150 samples (93 at dt = 1 min, 31 at
3 min); M = 8 (M = 20 changes the ISE by < 0.5 %); unit output weights; move
suppression lambda = 2.0 per sample on du in the plant's input units (lb/min, outputs
in mol%). lambda was chosen for robustness, not nominal ISE:

* nominal servo ISE barely depends on it: lambda -> 0 reaches the dead-time bound
  (every causal controller leaves e = dr for 2 samples on y1 and 4 on y2 at dt = 1 min,
  0.34 / 0.46 / 0.37 of the PI's ISE on servo_test seeds 1-3), lambda = 2 costs ~20 %;
* lambda <= 1 goes unstable when the plant's gains are 1.3x and its delays 0.7x the
  model's (and lambda <= 0.6 at 1.3x gains and delays); lambda = 2 stays stable there
  and decays (slowly) even at 1.5x gains and delays;
* a unit y1 setpoint step then overshoots 8.8 %, settles to 2 % in 10 min and moves
  y2 by at most 0.12.

Measured sum-of-outputs ISE ratio DMC / multi-loop PI (Kc 0.2, -0.04; tauI 4.44,
2.67 min), dt = 1 min, 600-min tests, DMC always built from the nominal model, the
plant's gains and delays scaled together (``apply_overrides``):

    plant scale   servo_test seed 1/2/3     regulatory_test seed 1/2/3
    1.0           0.41 / 0.54 / 0.43        0.002 / 0.002 / 0.002
    1.3           0.14 / 0.25 / 0.14        0.011 / 0.006 / 0.005   (PI nearly unstable)
    0.7           0.49 / 0.62 / 0.51        0.015 / 0.015 / 0.015

The regulatory ratios are tiny because the feed is measured and the model exact: the
feed-forward cancels the feed almost completely (d reaches y1 after 8.1 min, u1 after
1 min). With ``feedforward=False`` (feedback only, bias correction rejects the feed)
the regulatory ratios are 0.50 / 0.50 / 0.49 nominal, 0.21 / 0.12 / 0.09 at 1.3x and
0.86 / 0.86 / 0.86 at 0.7x.

Pure logic: no clock, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from edge.controller import ControllerOutput, Frame
from edge.errors import ConfigError
from sim.plant import FOPDT, FOPDTMatrix

DEFAULT_CONTROL_HORIZON = 8
DEFAULT_MOVE_SUPPRESSION = 2.0
MAX_PREDICTION_HORIZON = 150
MAX_MODEL_HORIZON = 5000


def step_response_model(channels: Sequence[Sequence[FOPDT | None]], dt: float, n_samples: int) -> np.ndarray:
    """Unit-step responses of the exact discrete plant: array ``s[n, i, j]``, n = 0..n_samples.

    Stepping ``FOPDTMatrix`` rather than sampling the analytic curve keeps the model
    identical to what a ZOH plant does, fractional delays included (and the two agree
    at the sample instants, which the tests check).
    """
    if n_samples < 1:
        raise ConfigError("step-response model needs at least one sample")
    plant = FOPDTMatrix(channels, dt)
    ny, nin = plant.n_outputs, plant.n_inputs
    s = np.zeros((n_samples + 1, ny, nin))
    for j in range(nin):
        plant.reset()
        unit = np.zeros(nin)
        unit[j] = 1.0
        for n in range(1, n_samples + 1):
            plant.step(unit)
            s[n, :, j] = plant.state_outputs
    return s


def settling_samples(channels: Sequence[Sequence[FOPDT | None]], dt: float, tol: float) -> int:
    """Samples until every channel's step response is within ``tol`` (relative) of its gain."""
    n = 1
    for row in channels:
        for ch in row:
            if ch is None or ch.gain == 0:
                continue
            t_settle = ch.delay + (ch.tau * math.log(1.0 / tol) if ch.tau > 0 else 0.0)
            n = max(n, math.ceil(t_settle / dt) + 1)
    return n


def _per_item(value: float | Sequence[float], n: int, name: str) -> np.ndarray:
    """A scalar setting broadcast to n items, or a list of exactly n."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ConfigError(f"DMC {name} must be a number or {n} numbers")
    return arr


class DMC:
    """Multivariable DMC with measured-disturbance feed-forward and bias correction.

    ``channels[i][j]``: FOPDT from input j to output i; the first ``n_manipulated``
    columns are the manipulated inputs, the rest measured disturbances (the order
    ``simulate`` feeds the plant). ``dt`` in seconds. Plugs into
    ``sim.closed_loop.simulate`` through ``update(frame)``.

    ``feedforward=False`` ignores the measured disturbances (the bias correction then
    rejects them as feedback only): a feedback-only DMC, the fair comparator for a
    feedback-only controller.
    """

    def __init__(
        self,
        channels: Sequence[Sequence[FOPDT | None]],
        dt: float,
        n_manipulated: int,
        *,
        prediction_horizon: int | None = None,
        control_horizon: int = DEFAULT_CONTROL_HORIZON,
        move_suppression: float | Sequence[float] = DEFAULT_MOVE_SUPPRESSION,
        output_weights: float | Sequence[float] = 1.0,
        u_min: float | Sequence[float] = -math.inf,
        u_max: float | Sequence[float] = math.inf,
        du_max: float | Sequence[float] | None = None,
        u0: Sequence[float] | None = None,
        d0: Sequence[float] | None = None,
        feedforward: bool = True,
        settle_tol: float = 1e-6,
    ) -> None:
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ConfigError("DMC sample period dt must be a finite number > 0")
        ny = len(channels)
        nin = len(channels[0]) if ny else 0
        if ny == 0 or nin == 0 or any(len(row) != nin for row in channels):
            raise ConfigError("DMC channel matrix must be non-empty and rectangular")
        if not 1 <= n_manipulated <= nin:
            raise ConfigError(f"DMC n_manipulated must be in 1..{nin}")
        if not 0 < settle_tol < 1:
            raise ConfigError("DMC settle_tol must be in (0, 1)")
        self.dt = float(dt)
        self.n_outputs = ny
        self.n_manipulated = nu = n_manipulated
        self.n_disturbances = nin - nu
        self.feedforward = bool(feedforward)
        max_delay = max((ch.delay for row in channels for ch in row if ch is not None), default=0.0)
        max_tau = max((ch.tau for row in channels for ch in row if ch is not None), default=0.0)
        if prediction_horizon is None:
            prediction_horizon = min(max(math.ceil((max_delay + 4.0 * max_tau) / self.dt), 1), MAX_PREDICTION_HORIZON)
        if prediction_horizon < 1 or not 1 <= control_horizon <= prediction_horizon:
            raise ConfigError("DMC horizons must satisfy 1 <= control_horizon <= prediction_horizon")
        self.P = int(prediction_horizon)
        self.M = int(control_horizon)
        self.N = max(self.P, min(settling_samples(channels, self.dt, settle_tol), MAX_MODEL_HORIZON))
        self.move_suppression = _per_item(move_suppression, nu, "move_suppression")
        self.output_weights = _per_item(output_weights, ny, "output_weights")
        if np.any(self.move_suppression < 0) or np.any(self.output_weights < 0):
            raise ConfigError("DMC weights must be >= 0")
        self.u_min = _per_item(u_min, nu, "u_min")
        self.u_max = _per_item(u_max, nu, "u_max")
        if np.any(self.u_min >= self.u_max):
            raise ConfigError("DMC u_min must be below u_max")
        self.du_max = None if du_max is None else _per_item(du_max, nu, "du_max")
        if self.du_max is not None and np.any(~(self.du_max > 0)):
            raise ConfigError("DMC du_max must be > 0")
        self._u0 = np.zeros(nu) if u0 is None else _per_item(u0, nu, "u0")
        self._d0 = np.zeros(nin - nu) if d0 is None else _per_item(d0, nin - nu, "d0")

        self.step_response = step_response_model(channels, self.dt, self.N)  # (N+1, ny, nin)
        self._s_tail = self.step_response[1:]  # responses 1..N samples after a move
        # dynamic matrix: row (l-1)*ny + i, column m*nu + j  ->  s[l-m, i, j]  (0 if l <= m)
        a = np.zeros((self.P * ny, self.M * nu))
        for m in range(self.M):
            for row in range(m + 1, self.P + 1):
                a[(row - 1) * ny : row * ny, m * nu : (m + 1) * nu] = self.step_response[row - m, :, :nu]
        q = np.tile(self.output_weights**2, self.P)
        lam = np.tile(self.move_suppression**2, self.M)
        self._hessian = a.T @ (q[:, None] * a) + np.diag(lam)
        if np.linalg.cond(self._hessian) > 1e12:
            raise ConfigError("DMC problem is ill-posed: increase move_suppression or check the model")
        self._gradient_map = a.T * q[None, :]  # g = A' Q e
        self._k_full = np.linalg.solve(self._hessian, self._gradient_map)
        self._k1 = self._k_full[:nu]  # first move only: the receding-horizon gain
        self.dynamic_matrix = a
        self.reset()

    # -- state -------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to steady state with inputs u0 and disturbances d0 (as at construction)."""
        self._u = self._u0.copy()
        self._d = self._d0.copy()
        steady = self.step_response[-1] @ np.concatenate([self._u, self._d])
        self._free = np.tile(steady, (self.N + 1, 1))  # Yf[l] = y(k+l) with no further moves
        self.bias = np.zeros(self.n_outputs)

    @property
    def inputs(self) -> np.ndarray:
        """The last applied manipulated inputs."""
        return self._u.copy()

    @property
    def free_response(self) -> np.ndarray:
        """Model prediction y(k+l), l = 0..N, with no further moves and without bias."""
        return self._free.copy()

    # -- the law -----------------------------------------------------------------------
    def update(self, frame: Frame) -> ControllerOutput:
        """One sample: read y(k), r(k), d(k); return u(k) to hold over the next sample."""
        nu, ny, nd = self.n_manipulated, self.n_outputs, self.n_disturbances
        y = np.asarray(frame.y, dtype=float)
        r = np.asarray(frame.r, dtype=float)
        if y.shape != (ny,) or r.shape != (ny,):
            raise ValueError(f"DMC expects {ny} measurements and setpoints")
        d = np.asarray(frame.d, dtype=float)
        if d.shape != (nd,):
            raise ValueError(f"DMC expects {nd} disturbances")
        if not (frame.d_good and np.all(np.isfinite(d))):
            d = self._d  # unknown: assume unchanged since the last good reading
        if self.feedforward:
            self._apply_moves(np.concatenate([np.zeros(nu), d - self._d]))
            self._d = d.copy()

        y_ok = bool(np.all(np.asarray(frame.y_good, dtype=bool)) and np.all(np.isfinite(y)))
        r_ok = bool(np.all(np.asarray(frame.r_good, dtype=bool)) and np.all(np.isfinite(r)))
        manual: dict[int, float] = {}  # input -> the operator's value (limited)
        if frame.manual is not None:
            for j in range(nu):
                if frame.manual[j]:
                    mo = None if frame.manual_output is None else frame.manual_output[j]
                    target = float(mo) if mo is not None and math.isfinite(mo) else self._u[j]
                    manual[j] = float(np.clip(target, self.u_min[j], self.u_max[j]))
        fixed = {j: value - self._u[j] for j, value in manual.items()}
        if y_ok:
            self.bias = y - self._free[0]
        if y_ok and r_ok:
            error = (r[None, :] - self._free[1 : self.P + 1] - self.bias[None, :]).ravel()
            du = self._first_move(error, fixed)
        else:
            du = np.array([fixed.get(j, 0.0) for j in range(nu)])
        # exact limits and manual values despite rounding in u(k-1) + du(k)
        u = np.clip(self._u + du, self.u_min, self.u_max)
        for j, value in manual.items():
            u[j] = value
        du = u - self._u
        self._apply_moves(np.concatenate([du, np.zeros(nd)]))
        self._u = u
        self._shift()
        z = np.zeros(nu)
        return ControllerOutput(u=u.copy(), up=z, ui=z.copy(), ud=z.copy(), un=z.copy(), states=[], network_on=False)

    def _first_move(self, error: np.ndarray, fixed: dict[int, float]) -> np.ndarray:
        """Optimal first move with clipped (and manual) inputs fixed, others re-optimised."""
        nu = self.n_manipulated
        du = self._k1 @ error if not fixed else self._solve_fixed(error, fixed)
        for _ in range(nu + 1):  # each pass fixes at least one more input, or stops
            lo = self.u_min - self._u
            hi = self.u_max - self._u
            if self.du_max is not None:
                lo = np.maximum(lo, -self.du_max)
                hi = np.minimum(hi, self.du_max)
            clipped = np.clip(du, lo, hi)
            newly = [j for j in range(nu) if j not in fixed and clipped[j] != du[j]]
            if not newly:
                break
            for j in newly:
                fixed[j] = float(clipped[j])
            du = self._solve_fixed(error, fixed)
        for j, value in fixed.items():
            du[j] = value
        return du

    def _solve_fixed(self, error: np.ndarray, fixed: dict[int, float]) -> np.ndarray:
        """Minimise the DMC cost with the first moves of ``fixed`` inputs held at given values."""
        g = self._gradient_map @ error
        idx_fixed = np.array(list(fixed), dtype=np.intp)
        mask = np.ones(g.size, dtype=bool)
        mask[idx_fixed] = False
        h = self._hessian
        z_fixed = np.array([fixed[j] for j in fixed])
        rhs = g[mask] - h[np.ix_(mask, idx_fixed)] @ z_fixed
        z = np.empty(g.size)
        z[idx_fixed] = z_fixed
        z[mask] = np.linalg.solve(h[np.ix_(mask, mask)], rhs)
        return z[: self.n_manipulated].copy()

    def _apply_moves(self, dv: np.ndarray) -> None:
        """Add the effect of input moves made at sample k to the free response y(k+1..)."""
        if np.any(dv):
            self._free[1:] += self._s_tail @ dv

    def _shift(self) -> None:
        """Advance one sample; the last entry stays (responses are settled beyond N)."""
        self._free[:-1] = self._free[1:]
