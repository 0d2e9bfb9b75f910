"""DMC benchmark controller: model exactness, offset-free control, feed-forward, limits.

ISE bounds are measured values with headroom (see sim/dmc.py for the numbers), not
hoped-for ones: the DMC is the anchor other controllers are placed against, so a
regression in it must show.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from edge.controller import FailSafe, Frame, MultiLoopController
from edge.errors import ConfigError
from edge.pid import PID, Tunings
from sim.closed_loop import simulate
from sim.dmc import DMC, step_response_model
from sim.plant import FOPDT, MIN, FOPDTMatrix, apply_overrides, wood_berry_channels
from sim.scenarios import disturbance_step, regulatory_test, servo_step, servo_test

SP, D = ("y1", "y2"), ("d",)
DT = 60.0


def wood_berry_pi(dt: float = DT) -> MultiLoopController:
    return MultiLoopController(
        [PID(Tunings(0.2, 4.44 * MIN), dt), PID(Tunings(-0.04, 2.67 * MIN), dt)], [FailSafe(), FailSafe()]
    )


def dmc(**kwargs: object) -> DMC:
    return DMC(wood_berry_channels(), DT, 2, **kwargs)  # type: ignore[arg-type]


def run(controller: object, scenario: object, channels: list | None = None, dt: float = DT):
    plant = FOPDTMatrix(channels or wood_berry_channels(), dt)
    return simulate(plant, controller, scenario, int(round(scenario.duration / dt)))  # type: ignore[arg-type]


@pytest.mark.parametrize("dt", [60.0, 180.0, 45.0])
def test_step_response_model_equals_analytic_fopdt(dt: float) -> None:
    channels = wood_berry_channels()
    s = step_response_model(channels, dt, 120)
    for i, row in enumerate(channels):
        for j, ch in enumerate(row):
            analytic = np.array([ch.step_response(n * dt) for n in range(121)])
            np.testing.assert_allclose(s[:, i, j], analytic, rtol=1e-12, atol=1e-12)
    # the model is not trivially zero where the fractional 8.1-min feed delay has passed
    assert s[math.ceil(8.1 * MIN / dt), 0, 2] > 0.0


def test_controller_model_covers_settling_and_defaults() -> None:
    c = dmc()
    assert math.ceil((8.1 + 4 * 21.0) * MIN / DT) == c.P
    assert c.M == 8
    np.testing.assert_allclose(
        c.step_response[-1], FOPDTMatrix(wood_berry_channels(), DT).steady_state_gain(), rtol=1e-5
    )
    assert c.dynamic_matrix.shape == (2 * c.P, 2 * c.M)


def test_offset_free_servo_step_on_y1() -> None:
    traj = run(dmc(), servo_step(SP, D, loop=0, size=1.0, duration=300 * MIN))
    e = traj.r - traj.y
    assert np.abs(e[-1]).max() < 1e-3
    assert traj.y[:, 0].max() < 1.15  # well damped: measured overshoot 8.8 %
    assert np.abs(traj.y[:, 1]).max() < 0.2  # interaction kept small: measured 0.12


def test_feed_step_rejected_and_feedforward_pays() -> None:
    scenario = disturbance_step(SP, D, size=0.34, duration=300 * MIN)
    with_ff = run(dmc(), scenario)
    without_ff = run(dmc(feedforward=False), scenario)
    for traj in (with_ff, without_ff):
        assert np.abs(traj.y[-1]).max() < 1e-3
    # exact model + measured feed: almost perfect cancellation (measured ISE 0.01 vs 1.2)
    assert with_ff.ise.sum() < 0.05 * without_ff.ise.sum()
    assert without_ff.ise.sum() < run(wood_berry_pi(), scenario).ise.sum()


def test_ise_well_below_multiloop_pi_on_held_out_tests() -> None:
    servo = servo_test(SP, D, seed=1)
    regulatory = regulatory_test(SP, D, seed=1)
    servo_ratio = run(dmc(), servo).ise.sum() / run(wood_berry_pi(), servo).ise.sum()
    reg_ratio = run(dmc(), regulatory).ise.sum() / run(wood_berry_pi(), regulatory).ise.sum()
    # measured 0.41 (the dead-time bound for any causal controller here is 0.34) and 0.0016
    assert servo_ratio < 0.5
    assert reg_ratio < 0.02


@pytest.mark.parametrize("scale", [1.3, 0.7])
def test_nominal_model_on_mismatched_plant_stays_stable_and_offset_free(scale: float) -> None:
    plant_channels = apply_overrides(wood_berry_channels(), gain_scale=scale, delay_scale=scale)
    step = run(dmc(), servo_step(SP, D, loop=0, size=1.0, duration=300 * MIN), plant_channels)
    assert np.abs((step.r - step.y)[-1]).max() < 1e-3
    assert np.abs((step.r - step.y)[150:]).max() < 1e-3  # settled, not still ringing
    servo = servo_test(SP, D, seed=1)
    dmc_ise = run(dmc(), servo, plant_channels).ise.sum()
    # measured: 55 at 1.3 (PI 401), 34 at 0.7 (PI 70); nominal DMC 32
    assert dmc_ise < 2.5 * run(dmc(), servo).ise.sum()
    assert dmc_ise < 0.75 * run(wood_berry_pi(), servo, plant_channels).ise.sum()


def test_input_and_move_limits_respected_and_still_offset_free() -> None:
    c = dmc(move_suppression=0.3, u_min=-0.2, u_max=0.2, du_max=0.05)
    traj = run(c, servo_step(SP, D, loop=0, size=1.0, duration=300 * MIN))
    assert traj.u.min() >= -0.2 - 1e-12 and traj.u.max() <= 0.2 + 1e-12
    assert np.abs(traj.u[0]).max() == pytest.approx(0.05)  # the first move was clipped
    assert np.abs(np.diff(traj.u, axis=0)).max() <= 0.05 + 1e-12
    assert np.abs((traj.r - traj.y)[-1]).max() < 1e-3  # steady u (0.157, 0.053) is inside


def test_reoptimising_after_a_clip_beats_plain_clipping() -> None:
    """When u1 hits its limit, u2 is re-chosen knowing it; plain clipping would not."""
    c = dmc(move_suppression=0.3, u_max=[0.2, math.inf], u_min=[-0.2, -math.inf])
    unconstrained = dmc(move_suppression=0.3)
    frame = Frame(
        y=np.zeros(2),
        r=np.array([1.0, 0.0]),
        r_next=np.array([1.0, 0.0]),
        d=np.zeros(1),
        y_good=np.ones(2, bool),
        r_good=np.ones(2, bool),
    )
    free = unconstrained.update(frame).u
    clipped = c.update(frame).u
    assert free[0] > 0.2 and clipped[0] == pytest.approx(0.2)
    assert not np.isclose(clipped[1], free[1], rtol=1e-3)


def test_bad_measurement_holds_and_manual_input_is_respected() -> None:
    c = dmc()
    good = np.ones(2, bool)
    r = np.array([1.0, 0.0])
    first = c.update(Frame(y=np.zeros(2), r=r, r_next=r, d=np.zeros(1), y_good=good, r_good=good)).u
    held = c.update(Frame(y=np.array([np.nan, 0.0]), r=r, r_next=r, d=np.zeros(1), y_good=good, r_good=good)).u
    np.testing.assert_array_equal(held, first)
    manual = c.update(
        Frame(
            y=np.zeros(2),
            r=r,
            r_next=r,
            d=np.zeros(1),
            y_good=good,
            r_good=good,
            manual=np.array([True, False]),
            manual_output=np.array([0.05, np.nan]),
        )
    ).u
    assert manual[0] == 0.05 and np.all(np.isfinite(manual))
    c.reset()
    again = c.update(Frame(y=np.zeros(2), r=r, r_next=r, d=np.zeros(1), y_good=good, r_good=good)).u
    np.testing.assert_allclose(again, first)


def test_output_plugs_into_simulate_contract() -> None:
    out = dmc().update(
        Frame(
            y=np.zeros(2),
            r=np.ones(2),
            r_next=np.ones(2),
            d=np.zeros(1),
            y_good=np.ones(2, bool),
            r_good=np.ones(2, bool),
        )
    )
    assert out.states == [] and out.network_on is False
    for part in (out.up, out.ui, out.ud, out.un):
        np.testing.assert_array_equal(part, np.zeros(2))


def test_600_samples_run_fast() -> None:
    scenario = servo_test(SP, D, seed=2)
    c = dmc()
    start = time.perf_counter()
    run(c, scenario)
    assert time.perf_counter() - start < 1.0  # measured ~0.05 s including the plant


def test_bad_configuration_is_a_config_error() -> None:
    with pytest.raises(ConfigError):
        dmc(control_horizon=0)
    with pytest.raises(ConfigError):
        dmc(u_min=1.0, u_max=0.0)
    with pytest.raises(ConfigError):
        dmc(move_suppression=[1.0, 2.0, 3.0])
    with pytest.raises(ConfigError):
        DMC([[FOPDT(1.0, 60.0, 0.0)]], DT, 2)
