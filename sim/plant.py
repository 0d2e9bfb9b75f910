"""First-order-plus-dead-time (FOPDT) transfer-function matrices, discretised exactly.

Each channel ``K e^{-theta s} / (tau s + 1)`` driven by an input held constant over a
sample (zero-order hold, which is what a digital controller writing an analogue output
does) has an exact discrete form. Write the delay as ``theta = N T + phi`` with integer
``N >= 0`` and ``0 <= phi < T``. Over one sample the delayed input equals
``u(k-N-1)`` for the first ``phi`` and ``u(k-N)`` for the rest, so

    x(k+1) = a x(k) + b1 u(k-N) + b2 u(k-N-1)
    a  = exp(-T/tau)
    b1 = K (1 - exp(-(T-phi)/tau))
    b2 = K (exp(-(T-phi)/tau) - exp(-T/tau))

No Euler integration and no rounding of the delay: 8.1 min at T = 1 min or 3 min is
represented exactly. ``tau = 0`` (a pure gain with delay) is the limit ``a = 0``.

Outputs are the sum of their channels' states. The model is strictly proper: y(k)
depends on inputs up to k-1 only, so a controller reading y(k) and writing u(k) has no
algebraic loop. Pure logic: no clock, no I/O; the caller advances it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

MIN = 60.0  # seconds per minute; the Wood-Berry model is published in minutes


@dataclass(frozen=True)
class FOPDT:
    """One channel: gain (output units per input unit), time constant and delay in seconds."""

    gain: float
    tau: float
    delay: float

    def __post_init__(self) -> None:
        for name in ("gain", "tau", "delay"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"FOPDT {name} must be finite")
        if self.tau < 0:
            raise ValueError("FOPDT tau must be >= 0")
        if self.delay < 0:
            raise ValueError("FOPDT delay must be >= 0")

    def step_response(self, t: float) -> float:
        """Analytic response at time t to a unit step applied at t = 0."""
        if t <= self.delay:
            return 0.0
        if self.tau == 0:
            return self.gain
        return self.gain * (1.0 - math.exp(-(t - self.delay) / self.tau))

    def scaled(self, gain: float = 1.0, tau: float = 1.0, delay: float = 1.0) -> FOPDT:
        """A copy with gain, time constant and delay multiplied, for mismatch studies."""
        return replace(self, gain=self.gain * gain, tau=self.tau * tau, delay=self.delay * delay)


def discretise(channel: FOPDT, dt: float) -> tuple[float, float, float, int]:
    """Exact ZOH coefficients (a, b1, b2, N) of one channel at sample period dt."""
    if not dt > 0:
        raise ValueError("sample period must be > 0")
    n_whole = int(math.floor(channel.delay / dt + 1e-12))
    phi = channel.delay - n_whole * dt
    if phi < 0 or phi < 1e-12 * dt:
        phi = 0.0
    if channel.tau == 0:
        a, e_rest = 0.0, 0.0
    else:
        a = math.exp(-dt / channel.tau)
        e_rest = math.exp(-(dt - phi) / channel.tau)
    b1 = channel.gain * (1.0 - e_rest)
    b2 = channel.gain * (e_rest - a)
    return a, b1, b2, n_whole


class FOPDTMatrix:
    """A MIMO plant whose every channel is FOPDT, advanced one held sample at a time.

    ``channels[i][j]`` maps input j to output i (None: no coupling). Inputs are the
    manipulated variables followed by the disturbances, in the order of ``input_names``.
    Optional measurement noise (seeded, Gaussian, per output) affects only what is
    measured, never the plant state.
    """

    def __init__(
        self,
        channels: Sequence[Sequence[FOPDT | None]],
        dt: float,
        *,
        output_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
        noise_std: Sequence[float] | float = 0.0,
        seed: int | None = None,
    ) -> None:
        ny = len(channels)
        if ny == 0:
            raise ValueError("a plant needs at least one output")
        nin = len(channels[0])
        if nin == 0 or any(len(row) != nin for row in channels):
            raise ValueError("every output row must list the same number of inputs")
        self.dt = float(dt)
        self.channels = [list(row) for row in channels]
        self.output_names = list(output_names or [f"y{i + 1}" for i in range(ny)])
        self.input_names = list(input_names or [f"u{j + 1}" for j in range(nin)])
        if len(self.output_names) != ny or len(self.input_names) != nin:
            raise ValueError("names must match the channel matrix shape")
        self._a = np.zeros((ny, nin))
        self._b1 = np.zeros((ny, nin))
        self._b2 = np.zeros((ny, nin))
        self._lag = np.zeros((ny, nin), dtype=np.intp)
        for i, row in enumerate(self.channels):
            for j, ch in enumerate(row):
                if ch is None:
                    continue
                self._a[i, j], self._b1[i, j], self._b2[i, j], self._lag[i, j] = discretise(ch, self.dt)
        self._depth = int(self._lag.max()) + 2
        # flat positions in the input ring of u(k-N) and u(k-N-1) for every ring head:
        # one np.take per tap and step instead of index arithmetic in the hot path
        heads = np.arange(self._depth)[:, None, None]
        cols = np.arange(nin)[None, None, :]
        rows_n = (heads - self._lag[None]) % self._depth
        self._tap_n = (rows_n * nin + cols).reshape(self._depth, -1)
        self._tap_n1 = (((rows_n - 1) % self._depth) * nin + cols).reshape(self._depth, -1)
        noise = np.broadcast_to(np.asarray(noise_std, dtype=float), (ny,)).copy()
        if np.any(noise < 0) or not np.all(np.isfinite(noise)):
            raise ValueError("noise_std must be finite and >= 0")
        self._noise = noise
        self._noisy = bool(np.any(noise > 0))
        self._seed = seed
        self.reset()

    @property
    def n_outputs(self) -> int:
        return self._a.shape[0]

    @property
    def n_inputs(self) -> int:
        return self._a.shape[1]

    def reset(self, inputs: Sequence[float] | None = None) -> None:
        """Return to steady state at time 0 with the given inputs (zero by default)."""
        u0 = np.zeros(self.n_inputs) if inputs is None else np.asarray(inputs, dtype=float)
        if u0.shape != (self.n_inputs,):
            raise ValueError(f"expected {self.n_inputs} inputs")
        # ring buffer of past inputs (flat): row (head - r) % depth holds u(k-r)
        self._hist = np.tile(u0, self._depth)
        self._head = 0
        gains = self._b1 + self._b2
        steady_gain = np.where(self._a < 1.0, gains / np.maximum(1.0 - self._a, 1e-300), 0.0)
        self._x = steady_gain * u0[None, :]
        self.k = 0
        self._rng = np.random.default_rng(self._seed)
        self._measured = self._measure()

    @property
    def time(self) -> float:
        """Plant time in seconds (k times dt)."""
        return self.k * self.dt

    @property
    def state_outputs(self) -> np.ndarray:
        """Noise-free outputs y(k)."""
        return self._x.sum(axis=1)

    @property
    def outputs(self) -> np.ndarray:
        """Measured outputs y(k), with measurement noise when configured."""
        return self._measured.copy()

    def step(self, inputs: Sequence[float] | np.ndarray) -> np.ndarray:
        """Hold ``inputs`` over [k dt, (k+1) dt) and return the measured y(k+1)."""
        u = np.asarray(inputs, dtype=float)
        nin = self.n_inputs
        if u.shape != (nin,):
            raise ValueError(f"expected {nin} inputs, got shape {u.shape}")
        if not math.isfinite(u.sum()):  # a NaN or an infinity anywhere makes the sum non-finite
            raise ValueError("plant inputs must be finite")
        head = self._head + 1
        if head == self._depth:
            head = 0
        self._head = head
        self._hist[head * nin : (head + 1) * nin] = u
        shape = self._x.shape
        x = self._a * self._x
        x += self._b1 * self._hist.take(self._tap_n[head]).reshape(shape)
        x += self._b2 * self._hist.take(self._tap_n1[head]).reshape(shape)
        self._x = x
        self.k += 1
        self._measured = self._measure()
        return self._measured.copy()

    def _measure(self) -> np.ndarray:
        y = self._x.sum(axis=1)
        if self._noisy:
            y = y + self._rng.normal(0.0, 1.0, size=y.shape) * self._noise
        return y

    def steady_state_gain(self) -> np.ndarray:
        """The gain matrix K (outputs x inputs)."""
        return np.array([[0.0 if ch is None else ch.gain for ch in row] for row in self.channels])


def wood_berry_channels() -> list[list[FOPDT]]:
    """Wood & Berry (1973) methanol-water column: outputs (y1, y2), inputs (u1, u2, d)."""
    return [
        [FOPDT(12.8, 16.7 * MIN, 1.0 * MIN), FOPDT(-18.9, 21.0 * MIN, 3.0 * MIN), FOPDT(3.8, 14.9 * MIN, 8.1 * MIN)],
        [FOPDT(6.6, 10.9 * MIN, 7.0 * MIN), FOPDT(-19.4, 14.4 * MIN, 3.0 * MIN), FOPDT(4.9, 13.2 * MIN, 3.4 * MIN)],
    ]


PRESETS = {"wood-berry": wood_berry_channels}


def apply_overrides(
    channels: list[list[FOPDT | None]],
    overrides: Mapping[tuple[int, int], Mapping[str, float]] | None = None,
    *,
    gain_scale: float = 1.0,
    tau_scale: float = 1.0,
    delay_scale: float = 1.0,
) -> list[list[FOPDT | None]]:
    """Per-channel replacements (gain / tau / delay, seconds) then global scale factors."""
    out = [list(row) for row in channels]
    for (i, j), fields in (overrides or {}).items():
        base = out[i][j] or FOPDT(0.0, 0.0, 0.0)
        out[i][j] = replace(base, **dict(fields))
    return [[None if ch is None else ch.scaled(gain_scale, tau_scale, delay_scale) for ch in row] for row in out]
