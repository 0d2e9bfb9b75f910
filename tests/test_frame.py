"""The frame builder on its own: readings + operator state -> Frame, no I/O."""

from __future__ import annotations

import math

import pytest

from drivers.base import Quality, Reading
from edge.frame import FrameBuilder, LoopSignals, TagPolicy

LOOPS = [LoopSignals("top", "y1", "r1", "r1n", "u1"), LoopSignals("bottom", "y2", 0.5, None, "u2")]


def _readings(**over: Reading) -> dict[str, Reading]:
    base = {
        "y1": Reading(1.0, Quality.GOOD, 0.0),
        "y2": Reading(2.0, Quality.GOOD, 0.0),
        "r1": Reading(3.0, Quality.GOOD, 0.0),
        "r1n": Reading(3.5, Quality.GOOD, 0.0),
        "d": Reading(0.1, Quality.GOOD, 0.0),
    }
    base.update(over)
    return base


def _build(fb: FrameBuilder, readings: dict[str, Reading], now: float = 0.0, failing=("", "")):  # type: ignore[no-untyped-def]
    return fb.build(
        readings,
        now,
        manual=[False, False],
        manual_output=[math.nan, math.nan],
        local_sp=[None, None],
        writes_failing=list(failing),
    )


def test_good_readings_make_a_full_frame() -> None:
    fb = FrameBuilder(LOOPS, ["d"], {})
    frame, extras = _build(fb, _readings())
    assert list(frame.y) == [1.0, 2.0] and list(frame.r) == [3.0, 0.5] and list(frame.r_next) == [3.5, 0.5]
    assert frame.y_good.all() and frame.r_good.all() and frame.d_good and list(frame.d) == [0.1]
    assert extras.reasons == ["", ""] and frame.out_ok is not None and frame.out_ok.all()


def test_bad_sp_holds_last_good_value_and_names_the_reason() -> None:
    fb = FrameBuilder(LOOPS, ["d"], {})
    _build(fb, _readings())
    frame, extras = _build(fb, _readings(r1=Reading(9.0, Quality.BAD, 1.0, "BadCommunicationError")))
    assert frame.r[0] == 3.0 and not frame.r_good[0]
    assert extras.reasons[0] == "sp r1 bad: BadCommunicationError"
    assert extras.sp_quality[0] is Quality.BAD


@pytest.mark.parametrize(
    ("policy", "usable", "value"),
    [("use", True, 1.7), ("hold", True, 1.0), ("failsafe", False, 0.0)],
)
def test_uncertain_pv_follows_the_tag_policy(policy: str, usable: bool, value: float) -> None:
    fb = FrameBuilder(LOOPS, ["d"], {"y1": TagPolicy(policy, max_age=120.0)})
    _build(fb, _readings(), now=0.0)  # last good y1 = 1.0 at t=0
    frame, extras = _build(fb, _readings(y1=Reading(1.7, Quality.UNCERTAIN, 60.0, "UncertainLastUsableValue")), 60.0)
    assert bool(frame.y_good[0]) is usable
    assert frame.y[0] == value
    assert (extras.reasons[0] == "") is usable


def test_uncertain_hold_ends_when_the_last_good_value_is_older_than_max_age() -> None:
    fb = FrameBuilder(LOOPS, ["d"], {"y1": TagPolicy("hold", max_age=120.0)})
    _build(fb, _readings(), now=0.0)
    frame, extras = _build(fb, _readings(y1=Reading(1.7, Quality.UNCERTAIN, 200.0)), 200.0)
    assert not frame.y_good[0] and "pv y1 uncertain" in extras.reasons[0]


def test_refused_writes_fail_the_loop_safe() -> None:
    fb = FrameBuilder(LOOPS, ["d"], {})
    frame, extras = _build(fb, _readings(), failing=("", "writes of u2 refused 3 times: IllegalDataAddress"))
    assert frame.out_ok is not None and list(frame.out_ok) == [True, False]
    assert extras.reasons[1].startswith("writes of u2 refused")


def test_local_setpoint_overrides_the_configured_one() -> None:
    fb = FrameBuilder(LOOPS, ["d"], {})
    frame, _ = fb.build(
        _readings(),
        0.0,
        manual=[False, True],
        manual_output=[math.nan, 0.2],
        local_sp=[None, 0.8],
        writes_failing=["", ""],
    )
    assert frame.r[1] == 0.8 and frame.r_next[1] == 0.8
    assert frame.manual is not None and list(frame.manual) == [False, True]
    assert frame.manual_output is not None and frame.manual_output[1] == 0.2


def test_one_bad_disturbance_marks_the_disturbances_unusable() -> None:
    fb = FrameBuilder(LOOPS, ["d"], {})
    frame, _ = _build(fb, _readings(d=Reading(math.nan, Quality.GOOD, 0.0)))
    assert not frame.d_good
