"""frozen_after (edge/frozen.py) and the watchdog tags (edge/watchdog.py)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import pytest
import yaml

from drivers.base import Quality, Reading
from edge.config import parse_config
from edge.errors import ConfigError
from edge.frozen import FrozenWatch
from edge.runtime import run_app
from edge.watchdog import Watchdog

ROOT = Path(__file__).resolve().parents[1]


def _good(v: float, t: float) -> dict[str, Reading]:
    return {"y1": Reading(v, Quality.GOOD, t)}


def test_unchanged_value_while_the_output_moves_is_uncertain_then_bad() -> None:
    w = FrozenWatch.for_loops({"y1": 3.0}, [("y1", "u1")])
    seen = []
    for k in range(9):
        rd = w.apply(_good(5.0, float(k)), float(k))["y1"]
        seen.append((rd.quality, rd.status))
        w.note_outputs({"u1": 0.1 * k}, float(k))  # the output moves every sample
    # the clock starts at the first move (k=1); UNCERTAIN from 3 s later, BAD from 6 s
    assert [q for q, _ in seen] == [Quality.GOOD] * 4 + [Quality.UNCERTAIN] * 3 + [Quality.BAD] * 2
    assert seen[4][1] == "frozen for 3 s" and seen[7][1] == "frozen for 6 s"
    rd = w.apply(_good(5.1, 9.0), 9.0)["y1"]  # a change ends it at once
    assert rd.quality is Quality.GOOD and rd.status == ""


def test_a_still_output_is_no_evidence() -> None:
    w = FrozenWatch.for_loops({"y1": 2.0}, [("y1", "u1")])
    for k in range(20):
        assert w.apply(_good(5.0, float(k)), float(k))["y1"].quality is Quality.GOOD
        w.note_outputs({"u1": 0.5}, float(k))


def test_a_counter_watches_every_loops_output_and_bad_readings_pass_through() -> None:
    w = FrozenWatch.for_loops({"k": 2.0}, [("y1", "u1"), ("y2", "u2")])
    w.apply({"k": Reading(7.0, Quality.GOOD, 0.0)}, 0.0)
    w.note_outputs({"u1": 0.0, "u2": 0.0}, 0.0)
    w.note_outputs({"u1": 0.0, "u2": 0.3}, 1.0)  # only the other loop moves: still counts
    assert w.apply({"k": Reading(7.0, Quality.GOOD, 3.0)}, 3.0)["k"].quality is Quality.UNCERTAIN
    dead = Reading(7.0, Quality.BAD, 4.0, "timeout")
    assert w.apply({"k": dead}, 4.0)["k"] is dead


def test_watchdog_bad_stops_the_loops_of_its_driver_only() -> None:
    dog = Watchdog({"k": "plc"}, [("plc", "plc"), ("other", "other")])
    ok = {"k": Reading(1.0, Quality.UNCERTAIN, 0.0, "frozen for 3 s")}
    assert dog.reasons(ok) == ["", ""]
    bad = {"k": Reading(1.0, Quality.BAD, 0.0, "frozen for 6 s")}
    assert dog.reasons(bad) == ["watchdog k bad: frozen for 6 s", ""]
    assert dog.merge(["writes of u1 refused 3 times: x", ""], bad) == ["writes of u1 refused 3 times: x", ""]


def _sim(**edit: Any) -> Any:
    data = yaml.safe_load((ROOT / "config/woodberry-sim.yaml").read_text())
    data["drivers"]["plant"]["options"]["scenario"] = "servo"
    for key, value in edit.items():
        if key == "faults":
            data["drivers"]["plant"]["options"]["faults"] = value
        elif key == "tags":
            for name, fields in value.items():
                data["tags"].setdefault(name, {}).update(fields)
        else:
            data["run"][key] = value
    return parse_config(data, source="test")


def test_a_frozen_pv_puts_its_loop_in_failsafe(caplog: pytest.LogCaptureFixture) -> None:
    cfg = _sim(
        faults=[{"tag": "y1", "start": "10 min", "end": "40 min", "kind": "freeze"}],
        tags={"y1": {"frozen_after": "3 min"}},
    )
    with caplog.at_level(logging.INFO, logger="edge.runtime"):
        result = run_app(cfg, duration=60 * 60)
    assert result.failsafe_samples["top"] > 0
    assert "pv y1 uncertain: frozen for 180 s" in caplog.text
    assert result.failsafe_samples["bottom"] == 0


def test_a_stalled_plant_counter_stops_every_loop_of_its_driver(caplog: pytest.LogCaptureFixture) -> None:
    cfg = _sim(
        faults=[{"tag": "k", "start": "10 min", "end": "30 min", "kind": "freeze"}],
        tags={"k": {"driver": "plant", "address": "k", "frozen_after": "2 min"}},
        watchdog=["k"],
    )
    with caplog.at_level(logging.INFO, logger="edge.runtime"):
        result = run_app(cfg, duration=40 * 60)
    assert "watchdog k bad: frozen for 240 s" in caplog.text
    assert result.failsafe_samples["top"] > 0 and result.failsafe_samples["bottom"] > 0
    # back to AUTO once the counter moves again
    assert "FAILSAFE -> AUTO" in caplog.text


def test_watchdog_and_frozen_after_are_checked() -> None:
    with pytest.raises(ConfigError, match=r"run.watchdog\[0\]: tag 'nope' is used but not defined"):
        _sim(watchdog=["nope"])
    with pytest.raises(ConfigError, match="frozen_after must be > 0"):
        _sim(tags={"y1": {"frozen_after": "0 s"}})
