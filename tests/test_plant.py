"""The exact discrete FOPDT plant against analytic step responses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.plant import FOPDT, FOPDTMatrix, apply_overrides, discretise, wood_berry_channels
from sim.plant_config import PlantOptions

MIN = 60.0


@pytest.mark.parametrize("dt_min", [1.0, 3.0, 0.7])
@pytest.mark.parametrize("column", [0, 1, 2])
def test_open_loop_step_matches_analytic(dt_min: float, column: int) -> None:
    dt = dt_min * MIN
    channels = wood_berry_channels()
    plant = FOPDTMatrix(channels, dt)
    step = np.zeros(3)
    step[column] = 1.0
    worst = 0.0
    for k in range(1, int(300 / dt_min)):
        y = plant.step(step)
        for i in range(2):
            worst = max(worst, abs(y[i] - channels[i][column].step_response(k * dt)))
    assert worst < 1e-9


def test_seed_quick_checks() -> None:
    plant = FOPDTMatrix(wood_berry_channels(), MIN)
    for _ in range(10):
        y = plant.step([1.0, 0.0, 0.0])
    assert y[0] == pytest.approx(12.8 * (1 - math.exp(-9 / 16.7)), abs=1e-12)
    assert y[1] == pytest.approx(6.6 * (1 - math.exp(-3 / 10.9)), abs=1e-12)
    assert y[0] == pytest.approx(5.3328, abs=1e-4) and y[1] == pytest.approx(1.5880, abs=1e-4)


def test_fractional_delay_is_not_rounded() -> None:
    """8.1 min at a 3 min period: N = 2, phi = 2.1 min; both taps carry weight."""
    a, b1, b2, n = discretise(FOPDT(3.8, 14.9 * MIN, 8.1 * MIN), 3 * MIN)
    assert n == 2 and b1 > 0 and b2 > 0
    assert a == pytest.approx(math.exp(-3 / 14.9))
    assert b1 + b2 == pytest.approx(3.8 * (1 - a))


def test_pulse_response_superposition() -> None:
    """A held pulse (inputs change every sample) equals the difference of two steps."""
    ch = FOPDT(2.0, 5 * MIN, 2.5 * MIN)
    plant = FOPDTMatrix([[ch]], MIN)
    ys = [plant.step([1.0 if k < 3 else 0.0])[0] for k in range(20)]
    for k, y in enumerate(ys, start=1):
        expected = ch.step_response(k * MIN) - ch.step_response(k * MIN - 3 * MIN)
        assert y == pytest.approx(expected, abs=1e-12)


def test_pure_gain_with_delay() -> None:
    plant = FOPDTMatrix([[FOPDT(2.0, 0.0, 1.5 * MIN)]], MIN)
    ys = [plant.step([1.0])[0] for _ in range(4)]
    assert ys == pytest.approx([0.0, 2.0, 2.0, 2.0])  # y(2 min) = 2 once t > 1.5 min


def test_overrides_and_scales_for_mismatch() -> None:
    nominal = wood_berry_channels()
    scaled = apply_overrides(nominal, {(0, 0): {"gain": 14.0}}, gain_scale=1.3, delay_scale=0.7)
    assert scaled[0][0].gain == pytest.approx(14.0 * 1.3)
    assert scaled[1][2].delay == pytest.approx(3.4 * MIN * 0.7)
    assert scaled[1][2].tau == nominal[1][2].tau


def test_noise_is_seeded_and_only_on_measurement() -> None:
    a = FOPDTMatrix(wood_berry_channels(), MIN, noise_std=0.1, seed=7)
    b = FOPDTMatrix(wood_berry_channels(), MIN, noise_std=0.1, seed=7)
    clean = FOPDTMatrix(wood_berry_channels(), MIN)
    for _ in range(30):
        ya, yb, yc = a.step([1, 0, 0]), b.step([1, 0, 0]), clean.step([1, 0, 0])
    assert np.array_equal(ya, yb)
    assert not np.allclose(ya, yc)
    assert np.allclose(a.state_outputs, yc, atol=1e-12)


def test_general_matrix_from_yaml_options() -> None:
    opts = PlantOptions.model_validate(
        {
            "model": None,
            "outputs": ["T"],
            "manipulated": ["valve"],
            "disturbances": ["load"],
            "channels": [[{"gain": 2.0, "tau": "5 min", "delay": "30 s"}, {"gain": -1.0, "tau": "2 min"}]],
        }
    )
    plant = opts.build(30.0)
    assert plant.output_names == ["T"] and plant.input_names == ["valve", "load"]
    y = [plant.step([1.0, 0.0])[0] for _ in range(20)]
    assert y[-1] == pytest.approx(FOPDT(2.0, 300.0, 30.0).step_response(600.0), abs=1e-12)


def test_reset_to_steady_state() -> None:
    plant = FOPDTMatrix(wood_berry_channels(), MIN)
    plant.reset([0.1, 0.05, 0.0])
    y0 = plant.outputs
    for _ in range(5):
        y = plant.step([0.1, 0.05, 0.0])
    assert np.allclose(y, y0) and np.allclose(y0, plant.steady_state_gain()[:, :2] @ [0.1, 0.05])


@pytest.mark.parametrize(
    "bad", [dict(gain=math.nan, tau=1, delay=0), dict(gain=1, tau=-1, delay=0), dict(gain=1, tau=1, delay=-2)]
)
def test_invalid_channel_rejected(bad: dict) -> None:
    with pytest.raises(ValueError):
        FOPDT(**bad)


def test_non_finite_input_rejected() -> None:
    plant = FOPDTMatrix(wood_berry_channels(), MIN)
    with pytest.raises(ValueError):
        plant.step([math.nan, 0, 0])
