"""Multi-loop PI on the exact Wood-Berry plant: tracking, rejection, stability, reference ISE."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MIN, paper_pi

from sim.closed_loop import simulate
from sim.plant import FOPDTMatrix, wood_berry_channels
from sim.scenarios import disturbance_step, servo_step

SP, D = ["r1", "r2"], ["d"]


# At 3 min the same tuning is less damped (a longer effective delay): measured max |e|
# after 300 min is 2.8e-3 and after 400 min 4.0e-4, so the settled window starts later.
@pytest.mark.parametrize("dt_min, settled_after", [(1.0, 300), (3.0, 400)])
def test_offset_free_servo_and_stable(dt_min: float, settled_after: int) -> None:
    dt = dt_min * MIN
    traj = simulate(
        FOPDTMatrix(wood_berry_channels(), dt), paper_pi(dt), servo_step(SP, D, duration=500 * MIN), int(500 / dt_min)
    )
    late = traj.t >= settled_after * MIN
    assert np.abs(traj.r[late] - traj.y[late]).max() < 1e-3
    # stable: the error envelope decays (last 100 min much quieter than the first 100)
    e = np.abs(traj.r - traj.y)
    assert e[late].max() < 0.01 * e[traj.t < 100 * MIN].max()


@pytest.mark.parametrize("dt_min, settled_after", [(1.0, 300), (3.0, 400)])
def test_feed_step_rejected(dt_min: float, settled_after: int) -> None:
    dt = dt_min * MIN
    traj = simulate(
        FOPDTMatrix(wood_berry_channels(), dt),
        paper_pi(dt),
        disturbance_step(SP, D, duration=500 * MIN),
        int(500 / dt_min),
    )
    assert np.abs(traj.y).max() > 0.1  # the disturbance did act
    assert np.abs(traj.y[traj.t >= settled_after * MIN]).max() < 1e-3


def test_reference_ise_unit_step_y1() -> None:
    """Positional PI, integral updated with e(k) before the output, e at the start of each
    period, ISE = sum e^2 * T over 200 min at 1 min: the reference gets 4.47 and 5.31."""
    traj = simulate(FOPDTMatrix(wood_berry_channels(), MIN), paper_pi(MIN), servo_step(SP, D), 200)
    assert traj.ise == pytest.approx([4.4738, 5.3056], abs=1e-3)
    assert traj.ise.round(2).tolist() == [4.47, 5.31]


def test_three_minute_period_costs_more_ise() -> None:
    fine = simulate(FOPDTMatrix(wood_berry_channels(), MIN), paper_pi(MIN), servo_step(SP, D), 200).ise
    coarse = simulate(FOPDTMatrix(wood_berry_channels(), 3 * MIN), paper_pi(3 * MIN), servo_step(SP, D), 67).ise
    assert np.all(coarse > fine)
