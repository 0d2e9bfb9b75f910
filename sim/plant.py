"""Transfer-function matrices with dead time (FOPDT or any proper rational channel), discretised exactly.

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

A channel may also be any proper rational transfer function with dead time
(``RationalTF(num, den, delay)``, coefficients in descending powers of s). It is put in
controllable canonical state space (A, B, C, D) and discretised the same way, with the
matrix exponential (``expm``, numpy only: Pade 6/6 with scaling and squaring):

    x(k+1) = Ad x(k) + G1 u(k-N) + G2 u(k-N-1)
    Ad = e^{A T},  G1 = Gamma(T - phi),  G2 = e^{A (T-phi)} Gamma(phi),
    Gamma(t) = int_0^t e^{A s} ds B       (from one exponential of [[A, B], [0, 0]] t)
    y(k) = C x(k) + D u(k-1-N)            (the held input just before t_k - theta)

which is exact for inputs held over a sample, fractional delays included. For an FOPDT
channel this reduces to the two-tap form above. Outputs are sampled just before the
sample instant (the left limit, as the tau = 0 limit of the FOPDT form), so even a
biproper channel (D != 0) without delay never makes y(k) depend on u(k): no algebraic
loop with the controller.

Outputs are the sum of their channels' outputs. Parameters may change mid-run
(``PlantChange``: gains, time constants, delays by factors at a given time, applied by the
plant itself as its clock passes, so every host - closed loop, simulator driver, plant
servers - sees the same change); the states and the input history are kept. The model is strictly proper: y(k)
depends on inputs up to k-1 only, so a controller reading y(k) and writing u(k) has no
algebraic loop. Pure logic: no clock, no I/O; the caller advances it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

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
    n_whole, phi = _split_delay(channel.delay, dt)
    if channel.tau == 0:
        a, e_rest = 0.0, 0.0
    else:
        a = math.exp(-dt / channel.tau)
        e_rest = math.exp(-(dt - phi) / channel.tau)
    b1 = channel.gain * (1.0 - e_rest)
    b2 = channel.gain * (e_rest - a)
    return a, b1, b2, n_whole


def _split_delay(delay: float, dt: float) -> tuple[int, float]:
    """delay = N dt + phi with integer N >= 0 and 0 <= phi < dt (phi below 1e-12 dt is 0)."""
    n_whole = int(math.floor(delay / dt + 1e-12))
    phi = delay - n_whole * dt
    if phi < 0 or phi < 1e-12 * dt:
        phi = 0.0
    return n_whole, phi


def _floats(values: Sequence[float], what: str) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} coefficients must be finite")
    return out


@dataclass(frozen=True)
class RationalTF:
    """One channel ``num(s) / den(s) e^{-delay s}``: coefficients in descending powers of s
    (``num=(0.87 * 11.61, 0.87), den=(3.89 * 18.8, 3.89 + 18.8, 1)``), time in seconds.

    Must be proper (degree of num <= degree of den). Time constants are in the units of
    the coefficients: with s in 1/seconds, ``den=(600, 1)`` is tau = 10 min.
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    delay: float = 0.0

    def __post_init__(self) -> None:
        num, den = _floats(self.num, "num"), _floats(self.den, "den")
        while len(den) > 1 and den[0] == 0.0:
            den = den[1:]
        if not den or den[0] == 0.0:
            raise ValueError("den must have a non-zero coefficient")
        while len(num) > 1 and num[0] == 0.0:
            num = num[1:]
        if not num:
            num = (0.0,)
        if len(num) > len(den):
            raise ValueError(f"num has degree {len(num) - 1} > den degree {len(den) - 1}: the channel is not proper")
        if not (math.isfinite(self.delay) and self.delay >= 0):
            raise ValueError("delay must be finite and >= 0")
        object.__setattr__(self, "num", num)
        object.__setattr__(self, "den", den)
        object.__setattr__(self, "delay", float(self.delay))

    @property
    def order(self) -> int:
        return len(self.den) - 1

    @property
    def gain(self) -> float:
        """Steady-state gain G(0) (infinite for an integrating channel)."""
        return self.num[-1] / self.den[-1] if self.den[-1] != 0 else math.inf

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Controllable canonical form (A, B, C, D) of num/den (the delay apart)."""
        n = self.order
        a = np.asarray(self.den) / self.den[0]
        b = np.zeros(n + 1)
        b[n + 1 - len(self.num) :] = np.asarray(self.num) / self.den[0]
        d = float(b[0])
        big_a = np.zeros((n, n))
        if n:
            big_a[0, :] = -a[1:]
            big_a[1:, :-1] = np.eye(n - 1)
        big_b = np.zeros(n)
        if n:
            big_b[0] = 1.0
        c = b[1:] - d * a[1:]
        return big_a, big_b, c, d

    def scaled(self, gain: float = 1.0, tau: float = 1.0, delay: float = 1.0) -> RationalTF:
        """Gain x ``gain``, every time constant x ``tau`` (G(s) -> G(tau s)), delay x ``delay``."""
        m = len(self.den) - 1
        den = tuple(c * tau ** (m - k) for k, c in enumerate(self.den))
        p = len(self.num) - 1
        num = tuple(gain * c * tau ** (p - k) for k, c in enumerate(self.num))
        return RationalTF(num, den, self.delay * delay)

    def _with_delay(self, delay: float) -> RationalTF:
        return RationalTF(self.num, self.den, delay)

    @classmethod
    def from_fopdt(cls, ch: FOPDT) -> RationalTF:
        return cls((ch.gain,), (ch.tau, 1.0) if ch.tau > 0 else (1.0,), ch.delay)


Channel = FOPDT | RationalTF


def expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential: Pade (6, 6) approximant with scaling and squaring (Moler & Van
    Loan's method 3; relative error near machine precision for the small, well-scaled
    matrices of a plant model). numpy only, so scipy is not a dependency."""
    m = np.asarray(m, dtype=float)
    n = m.shape[0]
    if n == 0:
        return np.zeros((0, 0))
    norm = float(np.abs(m).sum(axis=1).max())
    squarings = max(0, int(math.ceil(math.log2(norm / 0.5)))) if norm > 0.5 else 0
    x = m / (2.0**squarings)
    q = 6
    c = 1.0
    big_n = np.eye(n)
    big_d = np.eye(n)
    power = np.eye(n)
    for k in range(1, q + 1):
        c *= (q - k + 1) / (k * (2 * q - k + 1))
        power = power @ x
        big_n = big_n + c * power
        big_d = big_d + ((-1) ** k) * c * power
    e = np.linalg.solve(big_d, big_n)
    for _ in range(squarings):
        e = e @ e
    return e


def discretise_rational(
    channel: RationalTF, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, int, int]:
    """Exact ZOH form of one rational channel: (Ad, G1, G2, C, D, N, D_lag).

    ``x(k+1) = Ad x(k) + G1 u(k-N) + G2 u(k-N-1)``; the direct term of the output that
    ``step`` returns (y(k+1)) reads the input ``D_lag`` samples before the newest one.
    """
    if not dt > 0:
        raise ValueError("sample period must be > 0")
    a, b, c, d = channel.state_space()
    n = a.shape[0]
    n_whole, phi = _split_delay(channel.delay, dt)

    def gamma(t: float) -> tuple[np.ndarray, np.ndarray]:
        """(e^{A t}, int_0^t e^{A s} ds B) from one exponential of the augmented matrix."""
        aug = np.zeros((n + 1, n + 1))
        aug[:n, :n] = a * t
        aug[:n, n] = b * t
        e = expm(aug)
        return e[:n, :n], e[:n, n]

    ad, _ = gamma(dt)
    e_rest, g1 = gamma(dt - phi)
    _, g_phi = gamma(phi)
    g2 = e_rest @ g_phi
    # y(k+1) is sampled just before t_{k+1} (as the FOPDT path's tau = 0 limit): the direct
    # term reads the input held just before t_{k+1} - delay, which is u(k-N) for any phi
    return ad, g1, g2, c, d, n_whole, n_whole


@dataclass(frozen=True)
class PlantChange:
    """From time ``at`` (seconds) on, every channel's gain, time constants and delay are the
    nominal ones times these factors (not cumulative: each change is relative to nominal)."""

    at: float
    gain: float = 1.0
    tau: float = 1.0
    delay: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.at) and self.at >= 0):
            raise ValueError("a plant change needs a time >= 0")
        for name in ("gain", "tau", "delay"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"plant change factor {name} must be finite and > 0")


class FOPDTMatrix:
    """A MIMO plant of FOPDT (and rational) channels, advanced one held sample at a time.

    ``channels[i][j]`` maps input j to output i (None: no coupling). Inputs are the
    manipulated variables followed by the disturbances, in the order of ``input_names``.
    Optional measurement noise (seeded, Gaussian, per output) affects only what is
    measured, never the plant state. FOPDT channels take the vectorised two-tap path;
    ``RationalTF`` channels are stacked into one block-diagonal state space. ``changes``
    (``PlantChange``) retune the plant at given times; ``reset`` returns to nominal.
    """

    def __init__(
        self,
        channels: Sequence[Sequence[Channel | None]],
        dt: float,
        *,
        output_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
        noise_std: Sequence[float] | float = 0.0,
        seed: int | None = None,
        changes: Sequence[PlantChange] = (),
    ) -> None:
        ny = len(channels)
        if ny == 0:
            raise ValueError("a plant needs at least one output")
        nin = len(channels[0])
        if nin == 0 or any(len(row) != nin for row in channels):
            raise ValueError("every output row must list the same number of inputs")
        if not dt > 0:
            raise ValueError("sample period must be > 0")
        self.dt = float(dt)
        self.nominal = [list(row) for row in channels]
        self.channels = [list(row) for row in channels]
        self.output_names = list(output_names or [f"y{i + 1}" for i in range(ny)])
        self.input_names = list(input_names or [f"u{j + 1}" for j in range(nin)])
        if len(self.output_names) != ny or len(self.input_names) != nin:
            raise ValueError("names must match the channel matrix shape")
        self.changes = sorted(changes, key=lambda c: c.at)
        self._depth = 0
        self._build(self.channels)
        for change in self.changes:  # every scheduled plant must be buildable before the run starts
            self._coefficients(self._changed(change), self.dt)
        noise = np.broadcast_to(np.asarray(noise_std, dtype=float), (ny,)).copy()
        if np.any(noise < 0) or not np.all(np.isfinite(noise)):
            raise ValueError("noise_std must be finite and >= 0")
        self._noise = noise
        self._noisy = bool(np.any(noise > 0))
        self._seed = seed
        self.reset()

    def _changed(self, change: PlantChange) -> list[list[Channel | None]]:
        return [
            [None if ch is None else ch.scaled(change.gain, change.tau, change.delay) for ch in row]
            for row in self.nominal
        ]

    @staticmethod
    def _coefficients(channels: Sequence[Sequence[Channel | None]], dt: float) -> dict[str, Any]:
        """Every coefficient array of a channel matrix (FOPDT taps, rational blocks)."""
        ny, nin = len(channels), len(channels[0])
        co: dict[str, Any] = {
            "a": np.zeros((ny, nin)),
            "b1": np.zeros((ny, nin)),
            "b2": np.zeros((ny, nin)),
            "lag": np.zeros((ny, nin), dtype=np.intp),
        }
        blocks = []
        for i, row in enumerate(channels):
            for j, ch in enumerate(row):
                if isinstance(ch, FOPDT):
                    co["a"][i, j], co["b1"][i, j], co["b2"][i, j], co["lag"][i, j] = discretise(ch, dt)
                elif isinstance(ch, RationalTF):
                    blocks.append((i, j, *discretise_rational(ch, dt)))
        order = sum(b[2].shape[0] for b in blocks)
        ad = np.zeros((order, order))
        g1, g2 = np.zeros(order), np.zeros(order)
        c = np.zeros((ny, order))
        col, lag_n = np.zeros(order, dtype=np.intp), np.zeros(order, dtype=np.intp)
        direct = []  # (output, input, D, lag) of every biproper channel
        pos = 0
        max_lag = int(co["lag"].max()) if co["lag"].size else 0
        for i, j, a_d, gg1, gg2, cc, d, n_whole, d_lag in blocks:
            n = a_d.shape[0]
            sl = slice(pos, pos + n)
            ad[sl, sl], g1[sl], g2[sl], c[i, sl] = a_d, gg1, gg2, cc
            col[sl], lag_n[sl] = j, n_whole
            if d != 0.0:
                direct.append((i, j, d, d_lag))
            max_lag = max(max_lag, n_whole)
            pos += n
        co.update(ad=ad, g1=g1, g2=g2, c=c, col=col, lag_n=lag_n, direct=direct, depth=max_lag + 2)
        return co

    def _build(self, channels: Sequence[Sequence[Channel | None]]) -> None:
        """Install the coefficients of ``channels``; the input history is kept (and deepened)."""
        co = self._coefficients(channels, self.dt)
        nin = self.n_inputs if self._depth else len(channels[0])
        old_depth = self._depth
        history = self._ordered_history() if old_depth else None
        self._a, self._b1, self._b2, self._lag = co["a"], co["b1"], co["b2"], co["lag"]
        self._ad, self._g1, self._g2, self._c = co["ad"], co["g1"], co["g2"], co["c"]
        self._col, self._lag_n, self._direct = co["col"], co["lag_n"], co["direct"]
        self._rational = self._ad.shape[0] > 0
        self._depth = max(co["depth"], old_depth)
        # flat positions in the input ring of u(k-N) and u(k-N-1) for every ring head:
        # one np.take per tap and step instead of index arithmetic in the hot path
        heads = np.arange(self._depth)[:, None, None]
        cols = np.arange(nin)[None, None, :]
        rows_n = (heads - self._lag[None]) % self._depth
        self._tap_n = (rows_n * nin + cols).reshape(self._depth, -1)
        self._tap_n1 = (((rows_n - 1) % self._depth) * nin + cols).reshape(self._depth, -1)
        if history is not None:
            self._hist = np.tile(history[-1], self._depth)
            for r in range(len(history)):
                self._hist[((-r) % self._depth) * nin : ((-r) % self._depth + 1) * nin] = history[r]
            self._head = 0

    def _ordered_history(self) -> np.ndarray:
        """Rows r = 0 .. depth-1 hold u(k-r)."""
        nin = self.n_inputs
        ring = self._hist.reshape(self._depth, nin)
        return np.array([ring[(self._head - r) % self._depth] for r in range(self._depth)])

    @property
    def n_outputs(self) -> int:
        return self._a.shape[0]

    @property
    def n_inputs(self) -> int:
        return self._a.shape[1]

    def reset(self, inputs: Sequence[float] | None = None) -> None:
        """Return to steady state at time 0 with the given inputs (zero by default), on the
        nominal plant (scheduled changes are applied again as time passes)."""
        if self.channels != self.nominal:
            self.channels = [list(row) for row in self.nominal]
            self._depth = 0
            self._build(self.channels)
        self._pending = list(self.changes)
        u0 = np.zeros(self.n_inputs) if inputs is None else np.asarray(inputs, dtype=float)
        if u0.shape != (self.n_inputs,):
            raise ValueError(f"expected {self.n_inputs} inputs")
        # ring buffer of past inputs (flat): row (head - r) % depth holds u(k-r)
        self._hist = np.tile(u0, self._depth)
        self._head = 0
        gains = self._b1 + self._b2
        steady_gain = np.where(self._a < 1.0, gains / np.maximum(1.0 - self._a, 1e-300), 0.0)
        self._x = steady_gain * u0[None, :]
        self._xr = np.zeros(self._ad.shape[0])
        if self._rational and np.any(u0 != 0):
            forcing = (self._g1 + self._g2) * u0[self._col]
            try:
                self._xr = np.linalg.solve(np.eye(len(forcing)) - self._ad, forcing)
            except np.linalg.LinAlgError:  # an integrating channel has no steady state
                self._xr = np.zeros(len(forcing))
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
        return self._noise_free()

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
        while self._pending and self.time >= self._pending[0].at - 1e-9 * self.dt:
            self.channels = self._changed(self._pending.pop(0))
            self._build(self.channels)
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
        if self._rational:
            ring = self._hist.reshape(self._depth, nin)
            u_n = ring[(head - self._lag_n) % self._depth, self._col]
            u_n1 = ring[(head - self._lag_n - 1) % self._depth, self._col]
            self._xr = self._ad @ self._xr + self._g1 * u_n + self._g2 * u_n1
        self.k += 1
        self._measured = self._measure()
        return self._measured.copy()

    def _noise_free(self) -> np.ndarray:
        y = self._x.sum(axis=1)
        if self._rational:
            y = y + self._c @ self._xr
            if self._direct:
                ring = self._hist.reshape(self._depth, self.n_inputs)
                for i, j, d, lag in self._direct:
                    y[i] += d * ring[(self._head - lag) % self._depth, j]
        return y

    def _measure(self) -> np.ndarray:
        y = self._noise_free()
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
    channels: list[list[Channel | None]],
    overrides: Mapping[tuple[int, int], Mapping[str, float]] | None = None,
    *,
    gain_scale: float = 1.0,
    tau_scale: float = 1.0,
    delay_scale: float = 1.0,
) -> list[list[Channel | None]]:
    """Per-channel replacements (gain / tau / delay, seconds) then global scale factors.

    On a rational channel only ``delay`` can be replaced (give its num / den instead)."""
    out = [list(row) for row in channels]
    for (i, j), fields in (overrides or {}).items():
        base = out[i][j] or FOPDT(0.0, 0.0, 0.0)
        if isinstance(base, RationalTF):
            if set(fields) - {"delay"}:
                raise ValueError("a rational channel's override can only set delay; change its num / den instead")
            out[i][j] = base._with_delay(float(fields["delay"]))
        else:
            out[i][j] = replace(base, **dict(fields))
    return [[None if ch is None else ch.scaled(gain_scale, tau_scale, delay_scale) for ch in row] for row in out]
