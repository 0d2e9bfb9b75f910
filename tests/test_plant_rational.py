"""Rational transfer-function channels with dead time, and plant changes mid-run, against
analytic step responses and a fine-grid integration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.plant import FOPDT, FOPDTMatrix, PlantChange, RationalTF, expm, wood_berry_channels
from sim.plant_config import PlantOptions

MIN = 60.0


def test_expm_matches_closed_forms() -> None:
    rot = expm(np.array([[0.0, 1.0], [-1.0, 0.0]]) * 2.0)
    assert np.allclose(rot, [[math.cos(2), math.sin(2)], [-math.sin(2), math.cos(2)]], atol=1e-14)
    jordan = expm(np.array([[-3.0, 1.0], [0.0, -3.0]]) * 7.5)  # repeated root: an eigen-decomposition fails here
    e = math.exp(-22.5)
    assert np.allclose(jordan, [[e, 7.5 * e], [0.0, e]], rtol=1e-12, atol=0)


@pytest.mark.parametrize("dt_min", [1.0, 3.0, 0.7])
def test_second_order_step_matches_analytic(dt_min: float) -> None:
    """K e^{-th s} / ((t1 s + 1)(t2 s + 1)), fractional delay at every period."""
    k_gain, t1, t2, th = 2.0, 5 * MIN, 2 * MIN, 2.5 * MIN
    plant = FOPDTMatrix([[RationalTF((k_gain,), (t1 * t2, t1 + t2, 1.0), th)]], dt_min * MIN)
    worst = 0.0
    for k in range(1, int(120 / dt_min)):
        t = k * dt_min * MIN
        exact = (
            0.0
            if t <= th
            else k_gain * (1 - (t1 * math.exp(-(t - th) / t1) - t2 * math.exp(-(t - th) / t2)) / (t1 - t2))
        )
        worst = max(worst, abs(plant.step([1.0])[0] - exact))
    assert worst < 1e-10


def test_lead_lag_with_zero_and_repeated_pole() -> None:
    """(a s + 1) / (t s + 1)^2 e^{-th s}: step = 1 - (1 + (t - a) tt / t^2) e^{-tt/t}, tt = t - th."""
    a, tau, th = 4 * MIN, 3 * MIN, 1.3 * MIN
    plant = FOPDTMatrix([[RationalTF((a, 1.0), (tau * tau, 2 * tau, 1.0), th)]], MIN)
    for k in range(1, 60):
        tt = k * MIN - th
        exact = 0.0 if tt <= 0 else 1 - (1 + (tau - a) * tt / tau**2) * math.exp(-tt / tau)
        assert plant.step([1.0])[0] == pytest.approx(exact, abs=1e-11)


def test_biproper_channel_direct_term_reads_the_delayed_input() -> None:
    """(2 s + 1) / (s + 1) e^{-1.5 s} (s in min): step = 1 + e^{-tt} after the delay (a jump of 2)."""
    plant = FOPDTMatrix([[RationalTF((2.0 * MIN, 1.0), (MIN, 1.0), 1.5 * MIN)]], MIN)
    ys = [plant.step([1.0])[0] for _ in range(8)]
    for k, y in enumerate(ys, start=1):
        tt = k - 1.5
        assert y == pytest.approx(0.0 if tt < 0 else 1 + math.exp(-tt), abs=1e-12)
    # without delay, y(k+1) is the left limit at t_{k+1}: C x(k+1) + D u(k), no algebraic loop
    plant = FOPDTMatrix([[RationalTF((2.0 * MIN, 1.0), (MIN, 1.0), 0.0)]], MIN)
    assert plant.step([1.0])[0] == pytest.approx(1 + math.exp(-1), abs=1e-12)


def _rk4(f, x0: np.ndarray, t_end: float, h: float) -> np.ndarray:
    x, t = x0.copy(), 0.0
    while t < t_end - 1e-9:
        k1 = f(t, x)
        k2 = f(t + h / 2, x + h / 2 * k1)
        k3 = f(t + h / 2, x + h / 2 * k2)
        k4 = f(t + h, x + h * k3)
        x, t = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), t + h
    return x


def test_random_held_inputs_match_fine_grid_integration() -> None:
    """Third order with a zero, delay 2.35 samples, random held inputs: the exact discrete
    plant against RK4 on a 1/200-sample grid of the continuous model."""
    ch = RationalTF((3.0, 2.0), (6.0, 11.0, 6.0, 1.0), 2.35)  # s in 1/s, dt = 1 s
    a, b, c, d = ch.state_space()
    plant = FOPDTMatrix([[ch]], 1.0)
    rng = np.random.default_rng(3)
    u = rng.uniform(-1, 1, size=25)

    def held(t: float) -> float:
        k = math.floor(t - ch.delay + 1e-12)
        return float(u[k]) if 0 <= k < len(u) else 0.0

    x = np.zeros(3)
    for k in range(len(u)):
        y = plant.step([u[k]])[0]
        # integrate [k, k+1] in two pieces so the delayed input's switch lands on a grid point;
        # the input is constant on each piece (read at its middle, never at a switching instant)
        switch = k + (ch.delay % 1)
        for lo, hi in ((k, switch), (switch, k + 1)):
            v = held((lo + hi) / 2)
            x = _rk4(lambda t, s, v=v: a @ s + b * v, x, hi - lo, (hi - lo) / 100)
        assert y == pytest.approx(float(c @ x) + d * held(k + 1), abs=1e-9)


def test_rational_fopdt_equals_fopdt_channel() -> None:
    """The same Wood-Berry column as FOPDT and as rational channels: the same outputs."""
    fopdt = FOPDTMatrix(wood_berry_channels(), 3 * MIN)
    rational = FOPDTMatrix([[RationalTF.from_fopdt(ch) for ch in row] for row in wood_berry_channels()], 3 * MIN)
    rng = np.random.default_rng(0)
    for _ in range(100):
        u = rng.normal(size=3)
        assert np.allclose(fopdt.step(u), rational.step(u), atol=1e-10)


def test_plant_change_mid_run_keeps_state_and_switches_model() -> None:
    """Gains x1.3, delays x0.7 from 10 min on: afterwards the response to an input change is
    the changed plant's, and the output does not jump at the change."""
    ch = FOPDT(2.0, 5 * MIN, 2.0 * MIN)
    plant = FOPDTMatrix([[ch]], MIN, changes=[PlantChange(10 * MIN, gain=1.3, delay=0.7)])
    ys = [plant.step([1.0])[0] for _ in range(10)]
    assert ys[-1] == pytest.approx(ch.step_response(10 * MIN), abs=1e-12)
    y_before = ys[-1]
    changed = ch.scaled(1.3, 1.0, 0.7)
    y_next = plant.step([1.0])[0]  # input unchanged: the state moves toward the new gain
    a = math.exp(-1 / 5)
    assert y_next == pytest.approx(a * y_before + (1 - a) * changed.gain, abs=1e-12)
    plant.reset()
    assert plant.channels[0][0] == ch
    assert [plant.step([1.0])[0] for _ in range(10)] == pytest.approx(ys, abs=1e-15)


def test_plant_change_longer_delay_keeps_input_history() -> None:
    """Delays x3 at 20 min: the deeper history is served from inputs applied before the change."""
    ch = FOPDT(1.0, 0.0, 1.0 * MIN)  # a pure delay: y(k) = u(k - delay)
    plant = FOPDTMatrix([[ch]], MIN, changes=[PlantChange(20 * MIN, delay=3.0)])
    ys = [plant.step([float(k)])[0] for k in range(30)]
    # step k returns y(k+1), the left limit at t_{k+1}: u(k - N) with N the delay in samples
    assert ys[18] == 17.0  # before the change: u(k - 1)
    assert ys[25] == 22.0  # after it: u(k - 3)
    assert ys[20] == 17.0  # the first sample after the change reads an input applied before it


def test_plant_options_rational_and_changes() -> None:
    """YAML form: num / den with a time unit, and a change list; FOPDT channels unchanged."""
    opts = PlantOptions.model_validate(
        {
            "model": None,
            "channels": [
                [
                    {"num": [2.0], "den": [10.0, 7.0, 1.0], "delay": "1.5 min", "time_unit": "1 min"},
                    {"gain": 1, "tau": "2 min"},
                ]
            ],
            "disturbances": ["d"],
            "changes": [{"at": "30 min", "gain": 1.3}],
        }
    )
    plant = opts.build(MIN)
    ch = plant.channels[0][0]
    assert isinstance(ch, RationalTF) and ch.den == pytest.approx((10.0 * MIN**2, 7.0 * MIN, 1.0))
    assert plant.steady_state_gain()[0] == pytest.approx([2.0, 1.0])
    assert plant.changes == [PlantChange(30 * MIN, gain=1.3)]
    for bad, msg in (
        ({"num": [1.0], "den": [1.0, 1.0]}, "time_unit"),
        ({"num": [1.0, 1.0, 1.0], "den": [1.0, 1.0], "time_unit": "1 min"}, "not proper"),
        ({"num": [1.0], "den": [1.0, 1.0], "gain": 1.0, "time_unit": "1 min"}, "not both"),
        ({"gain": 1.0}, "needs gain and tau"),
    ):
        with pytest.raises(ValueError, match=msg):
            PlantOptions.model_validate({"model": None, "channels": [[bad]]})
    with pytest.raises(ValueError, match="greater than 0"):
        PlantOptions.model_validate({"changes": [{"at": "1 min", "gain": 0}]})
