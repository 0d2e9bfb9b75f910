"""ISA-form PID for one loop: pure logic, no I/O, time injected as the sample period.

    u = Kc * (b*r - y) + Ui + Ud + ff            (clamped, then rate limited)
    Ui(k) = Ui(k-1) + Kc*T/tauI * e(k) + T/Tt * (u(k) - v(k))   (back-calculation)
    Ud(k) = Tf/(Tf+T) * Ud(k-1) - Kc*tauD/(Tf+T) * (y(k) - y(k-1)),  Tf = tauD/N

The sign of Kc sets the action (Kc > 0: reverse acting in ISA terms, u rises when y
falls below r; Kc < 0: direct acting). The derivative acts on the measurement only,
through a first-order filter, so setpoint steps give no derivative kick.

The integral is updated with e(k) *before* the output is formed (positional form,
backward-Euler integral), so a step in e moves u at once by Kc*(1 + T/tauI)*e.

``ff`` is an additive feed-forward inside the limits: the neural controller's Un goes
there, so saturation and anti-windup see the total output. The parts ``up``, ``ui``,
``ud`` and ``ff`` of the last update are exposed because the neural controller learns
from Up + Ud (Lee & Park's target signal).

Modes: AUTO computes the law. MAN (and forced tracking, used by fail-safe) writes a
given output and flags the integrator for re-initialisation, so the first AUTO sample
after it gives ``u(k) = u(k-1) + Kc*T/tauI*e(k)``: the output moves by one sample of
integral action only, whatever the error was when the switch happened (bumpless).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum


class Mode(str, Enum):
    """Operating mode of a loop, as a DCS faceplate shows it."""

    MAN = "MAN"
    AUTO = "AUTO"


@dataclass(frozen=True)
class Tunings:
    """ISA tunings: controller gain, integral time and derivative time (seconds)."""

    kc: float
    ti: float
    td: float = 0.0

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.kc, self.ti, self.td)):
            raise ValueError("tunings must be finite")
        if self.ti <= 0:
            raise ValueError("tauI must be > 0 (use a very large value for P-only)")
        if self.td < 0:
            raise ValueError("tauD must be >= 0")


def _clamp(value: float, lo: float, hi: float) -> float:
    return hi if value > hi else lo if value < lo else value


class PID:
    """One ISA PID loop with back-calculation anti-windup, limits, tracking and modes."""

    def __init__(
        self,
        tunings: Tunings,
        dt: float,
        *,
        out_min: float = -math.inf,
        out_max: float = math.inf,
        rate_limit: float | None = None,
        setpoint_weight: float = 1.0,
        derivative_filter: float = 10.0,
        tracking_time: float | None = None,
        anti_windup: bool = True,
        initial_output: float = 0.0,
        mode: Mode = Mode.AUTO,
    ) -> None:
        if not dt > 0:
            raise ValueError("sample period must be > 0")
        if not out_min < out_max:
            raise ValueError("out_min must be below out_max")
        if rate_limit is not None and not rate_limit > 0:
            raise ValueError("rate_limit must be > 0 (units per second)")
        if derivative_filter <= 0:
            raise ValueError("derivative_filter N must be > 0")
        self.dt = float(dt)
        self.out_min = float(out_min)
        self.out_max = float(out_max)
        self.rate_limit = rate_limit
        self.setpoint_weight = float(setpoint_weight)
        self.derivative_filter = float(derivative_filter)
        self.anti_windup = anti_windup
        self._tracking_time = tracking_time
        self._tunings = tunings
        self.mode = mode
        self.output = _clamp(float(initial_output), self.out_min, self.out_max)
        self.up = 0.0
        self.ui = self.output
        self.ud = 0.0
        self.ff = 0.0
        self.v = self.output
        self.error = 0.0
        self._pv_prev: float | None = None
        # at rest in AUTO: Ui carries the initial output, so the first sample acts fully
        self._needs_init = mode is Mode.MAN

    # -- tunings -------------------------------------------------------------------
    @property
    def tunings(self) -> Tunings:
        return self._tunings

    @tunings.setter
    def tunings(self, new: Tunings) -> None:
        """Change tunings without a bump: the integral absorbs the change in Up."""
        if self._pv_prev is not None:
            old_up = self.up
            new_up = old_up * (new.kc / self._tunings.kc) if self._tunings.kc != 0 else 0.0
            self.ui += old_up - new_up
            self.up = new_up
        self._tunings = new

    @property
    def tracking_time(self) -> float:
        """Back-calculation time constant Tt; default tauI (never below one sample)."""
        tt = self._tracking_time if self._tracking_time is not None else self._tunings.ti
        return max(tt, self.dt)

    # -- modes ---------------------------------------------------------------------
    def set_manual(self, output: float | None = None) -> None:
        """Switch to MAN, holding the last output unless another is given (bumpless)."""
        self.mode = Mode.MAN
        if output is not None:
            self.output = _clamp(float(output), self.out_min, self.out_max)
        self._needs_init = True

    def set_auto(self) -> None:
        """Switch to AUTO; the next update starts from the current output (bumpless)."""
        if self.mode is not Mode.AUTO:
            self._needs_init = True
        self.mode = Mode.AUTO

    def shift_integral(self, delta: float) -> None:
        """Move ``delta`` of output share into (or out of) the integral.

        Used when the neural controller's share Un is handed to the PI (network off)
        or handed back (network on), so the total output does not jump.
        """
        self.ui += delta

    # -- the law -------------------------------------------------------------------
    def track(self, output: float, pv: float | None = None) -> float:
        """Force the output (MAN, fail-safe) and keep the state ready for a bumpless return.

        ``pv`` refreshes the derivative memory when a good measurement is available;
        pass None when the measurement is bad.
        """
        self.output = _clamp(float(output), self.out_min, self.out_max)
        self.v = self.output
        if pv is not None and math.isfinite(pv):
            self._pv_prev = float(pv)
        self._needs_init = True
        return self.output

    def update(self, setpoint: float, pv: float, ff: float = 0.0) -> float:
        """One sample: returns the output to write (already within limits)."""
        if self.mode is Mode.MAN:
            return self.track(self.output, pv)
        t = self._tunings
        dt = self.dt
        e = setpoint - pv
        up = t.kc * (self.setpoint_weight * setpoint - pv)
        if t.td > 0 and self._pv_prev is not None:
            tf = t.td / self.derivative_filter
            ud = (tf * self.ud - t.kc * t.td * (pv - self._pv_prev)) / (tf + dt)
        else:
            ud = 0.0
        if self._needs_init:
            # bumpless start: choose Ui(k-1) so that the law reproduces u(k-1)
            ui_prev = self.output - up - ud - ff
            self._needs_init = False
        else:
            ui_prev = self.ui
        ui = ui_prev + t.kc * dt / t.ti * e
        v = up + ui + ud + ff
        u = _clamp(v, self.out_min, self.out_max)
        if self.rate_limit is not None:
            step = self.rate_limit * dt
            u = _clamp(u, self.output - step, self.output + step)
        if self.anti_windup:
            ui += dt / self.tracking_time * (u - v)
        self.error, self.up, self.ui, self.ud, self.ff, self.v, self.output = e, up, ui, ud, ff, v, u
        self._pv_prev = pv
        return u
