"""ISA PID: parts, limits, anti-windup, derivative filter, modes and bumpless transfer."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.pid import PID, Mode, Tunings
from sim.plant import FOPDT, FOPDTMatrix

MIN = 60.0


def test_parts_of_first_sample() -> None:
    pid = PID(Tunings(2.0, 4 * MIN, 1 * MIN), MIN, derivative_filter=10)
    u = pid.update(1.0, 0.0)
    assert pid.up == pytest.approx(2.0)
    assert pid.ui == pytest.approx(2.0 * 1 / 4)  # integral updated with e(k) before the output
    assert pid.ud == 0.0  # no derivative kick on the first sample
    assert u == pytest.approx(pid.up + pid.ui + pid.ud)


def test_derivative_on_pv_filtered_and_no_setpoint_kick() -> None:
    pid = PID(Tunings(1.0, 1e9, 2 * MIN), MIN, derivative_filter=4)
    pid.update(0.0, 0.0)
    pid.update(5.0, 0.0)  # setpoint step: no derivative action
    assert pid.ud == 0.0
    pid.update(5.0, 1.0)  # PV moves by 1: Ud = -Kc*Td/(Tf+T) * dy, Tf = Td/N
    tf = 2 * MIN / 4
    assert pid.ud == pytest.approx(-1.0 * 2 * MIN / (tf + MIN))
    first = pid.ud
    pid.update(5.0, 1.0)  # PV constant: the filter decays geometrically
    assert pid.ud == pytest.approx(first * tf / (tf + MIN))


def test_setpoint_weight_only_on_proportional() -> None:
    pid = PID(Tunings(1.0, 10 * MIN), MIN, setpoint_weight=0.5)
    pid.update(2.0, 0.0)
    assert pid.up == pytest.approx(1.0)
    assert pid.ui == pytest.approx(2.0 / 10)


def test_direct_action_by_sign_of_gain() -> None:
    pid = PID(Tunings(-0.04, 2.67 * MIN), MIN)
    assert pid.update(1.0, 0.0) < 0


def test_output_and_rate_limits() -> None:
    pid = PID(Tunings(10.0, 1 * MIN), MIN, out_min=-1.0, out_max=1.0, rate_limit=0.25 / MIN)
    outputs = [pid.update(100.0, 0.0) for _ in range(10)]
    assert outputs[:4] == pytest.approx([0.25, 0.5, 0.75, 1.0])
    assert max(outputs) == 1.0
    assert all(abs(b - a) <= 0.25 + 1e-12 for a, b in zip([0.0] + outputs, outputs))


def _saturating_run(anti_windup: bool) -> tuple[float, np.ndarray]:
    """Setpoint step that needs 60% of the output range: the rise saturates for long."""
    plant = FOPDTMatrix([[FOPDT(1.0, 10 * MIN, 2 * MIN)]], MIN)
    pid = PID(Tunings(3.0, 3 * MIN), MIN, out_min=-1.0, out_max=1.0, anti_windup=anti_windup)
    y = plant.outputs
    ys = []
    for _ in range(400):
        u = pid.update(0.6, y[0])
        y = plant.step([u])
        ys.append(y[0])
    ys_arr = np.array(ys)
    return float(ys_arr.max() - 0.6), ys_arr


def test_back_calculation_bounds_overshoot_after_saturation() -> None:
    over_aw, ys_aw = _saturating_run(True)
    over_raw, _ = _saturating_run(False)
    # measured: 0.085 with back-calculation (Tt = tauI), 0.30 without
    assert over_aw < 0.1
    assert over_raw > 0.25 and over_raw > 3 * over_aw
    assert abs(ys_aw[-1] - 0.6) < 1e-4  # still offset free


def test_man_to_auto_moves_by_one_sample_of_integral_action() -> None:
    pid = PID(Tunings(0.5, 5 * MIN), MIN, mode=Mode.MAN, initial_output=0.3)
    for _ in range(5):
        assert pid.update(2.0, 0.5) == 0.3  # MAN: output held whatever the error
    pid.set_auto()
    u = pid.update(2.0, 0.5)
    assert u - 0.3 == pytest.approx(0.5 * 1 / 5 * 1.5)  # Kc*T/tauI*e(k), no proportional kick


def test_auto_to_man_is_continuous() -> None:
    pid = PID(Tunings(0.5, 5 * MIN), MIN)
    for k in range(10):
        last = pid.update(1.0, 0.1 * k)
    pid.set_manual()
    assert pid.update(1.0, 5.0) == last  # held, whatever the PV does now


def test_tracking_then_return_is_bumpless() -> None:
    pid = PID(Tunings(0.2, 4.44 * MIN), MIN)
    for _ in range(5):
        pid.update(1.0, 0.0)
    pid.track(0.1, pv=None)  # fail-safe value; PV bad
    u = pid.update(1.0, 0.2)
    assert u - 0.1 == pytest.approx(0.2 * 1 / 4.44 * 0.8)


def test_tuning_change_is_bumpless() -> None:
    pid = PID(Tunings(1.0, 5 * MIN), MIN)
    for _ in range(3):
        before = pid.update(1.0, 0.4)
    pid.tunings = Tunings(2.0, 5 * MIN)
    after = pid.update(1.0, 0.4)
    assert after - before == pytest.approx(2.0 * 1 / 5 * 0.6)  # only the new integral step


def test_shift_integral_moves_share_without_changing_output() -> None:
    pid = PID(Tunings(1.0, 5 * MIN), MIN)
    a = pid.update(1.0, 0.5, ff=0.2)
    pid.shift_integral(0.2)
    b = pid.update(1.0, 0.5, ff=0.0)
    assert b - a == pytest.approx(1.0 / 5 * 0.5)


@pytest.mark.parametrize("kwargs", [dict(out_min=1.0, out_max=1.0), dict(rate_limit=0.0), dict(derivative_filter=0)])
def test_bad_settings_rejected(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        PID(Tunings(1.0, MIN), MIN, **kwargs)


def test_bad_tunings_rejected() -> None:
    with pytest.raises(ValueError):
        Tunings(1.0, 0.0)
    with pytest.raises(ValueError):
        Tunings(math.inf, 1.0)


def test_initialisation_from_a_held_output_is_bumpless_and_rate_limited_from_it() -> None:
    """A restart: the device holds 1.2, the PID was built at initial_output 0. Tracking the
    held value back-calculates the integrator from it: the first AUTO output is the held
    value plus one sample of integral action (no proportional kick), within one rate step,
    and a feed-forward share (the network's Un) is taken out of the integrator, not added."""
    kc, ti = 0.5, 4 * MIN
    free = PID(Tunings(kc, ti), MIN, out_min=-2, out_max=2)
    free.track(1.2)
    assert free.update(1.0, 0.4) == pytest.approx(1.2 + kc * MIN / ti * 0.6)
    limited = PID(Tunings(kc, ti), MIN, out_min=-2, out_max=2, rate_limit=0.01 / MIN)
    limited.track(1.2)
    assert limited.update(5.0, 0.0) == pytest.approx(1.2 + 0.01)  # the rate limit applies from the held value
    shared = PID(Tunings(kc, ti), MIN, out_min=-2, out_max=2)
    shared.track(1.2)
    u = shared.update(1.0, 0.4, ff=0.3)
    assert u == pytest.approx(1.2 + kc * MIN / ti * 0.6) and shared.ff == 0.3  # the total starts at 1.2
