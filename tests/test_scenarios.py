"""Scenarios: built-ins, the seeded training pattern, CSV replay and spec parsing."""

from __future__ import annotations

import numpy as np
import pytest

from edge.errors import ScenarioError
from sim.scenarios import from_csv, parse_scenario_spec, servo_step, training_pattern

MIN = 60.0
SP, D = ["r1", "r2"], ["d"]


def test_training_pattern_reproducible_and_seed_dependent() -> None:
    a, b, c = training_pattern(SP, D, seed=3), training_pattern(SP, D, seed=3), training_pattern(SP, D, seed=4)
    assert np.array_equal(a.times, b.times) and np.array_equal(a.setpoint_values, b.setpoint_values)
    assert not np.array_equal(a.setpoint_values, c.setpoint_values)
    assert a.duration == 900 * MIN
    # consecutive steps on every setpoint and on the feed, on sample instants
    assert all(len(np.unique(a.setpoint_values[:, i])) >= 4 for i in range(2))
    assert len(np.unique(a.disturbance_values[:, 0])) >= 4
    assert np.allclose(a.times % MIN, 0)
    assert np.abs(a.setpoint_values).max() <= 1.0 and np.abs(a.disturbance_values).max() <= 0.5


def test_step_lookup_holds_until_next_change() -> None:
    s = servo_step(SP, D, loop=1, size=2.0, at=10 * MIN)
    assert s.setpoints(9 * MIN).tolist() == [0.0, 0.0]
    assert s.setpoints(10 * MIN).tolist() == [0.0, 2.0]
    assert s.setpoints(500 * MIN).tolist() == [0.0, 2.0]


def test_csv_replay(tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "hist.csv"
    path.write_text("# recorded\ntime,r1,r2,d\n0,0,0,0\n5,1.0,0,0\n20,1.0,-0.5,0.3\n", encoding="utf-8")
    s = from_csv(path, SP, D)
    assert s.setpoints(6 * MIN).tolist() == [1.0, 0.0]
    assert s.disturbances(25 * MIN).tolist() == [0.3]
    assert s.duration == 35 * MIN


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("time,r1,d\n0,1,0\n", "missing column(s) r2"),
        ("time,r1,r2,d\n0,1,0,0\n0,1,0,0\n", ":3: times must"),
        ("time,r1,r2,d\n0,x,0,0\n", ":2: not a number"),
        ("t,r1,r2,d\n0,1,0,0\n", "first column"),
    ],
)
def test_csv_errors_name_the_line(tmp_path, text: str, fragment: str) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "bad.csv"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ScenarioError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        from_csv(path, SP, D)


def test_spec_parsing() -> None:
    assert parse_scenario_spec("servo:r2:0.5", SP, D).setpoints(0).tolist() == [0.0, 0.5]
    assert parse_scenario_spec("servo:1", SP, D).setpoints(0).tolist() == [1.0, 0.0]
    assert parse_scenario_spec("regulatory", SP, D).disturbances(0).tolist() == [0.34]
    assert parse_scenario_spec("training:2", SP, D).name == "training-seed2"
    for bad in ("servo:r9", "training:x", "bogus", "servo:1:abc"):
        with pytest.raises(ScenarioError):
            parse_scenario_spec(bad, SP, D)


def test_mixed_test_moves_setpoints_and_disturbances_from_its_own_seed_stream() -> None:
    from sim.scenarios import mixed_test, regulatory_test, servo_test

    m = parse_scenario_spec("mixed-test:4", SP, D, dt=3 * MIN)
    assert m.name == "mixed-test-seed4" and m.duration == 600 * MIN
    assert all(len(np.unique(m.setpoint_values[:, i])) >= 3 for i in range(2))
    assert len(np.unique(m.disturbance_values[:, 0])) >= 3
    assert np.allclose(m.times % (3 * MIN), 0)
    assert np.array_equal(m.setpoint_values, mixed_test(SP, D, seed=4, dt=3 * MIN).setpoint_values)
    assert not np.array_equal(mixed_test(SP, D, seed=5).setpoint_values, mixed_test(SP, D, seed=4).setpoint_values)
    servo, reg = servo_test(SP, D, seed=4), regulatory_test(SP, D, seed=4)
    assert servo.setpoint_values[1:].tolist() != m.setpoint_values[1 : len(servo.times)].tolist()
    assert reg.disturbance_values[1:].tolist() != m.disturbance_values[1 : len(reg.times)].tolist()


def test_the_random_kinds_take_their_amplitudes_and_the_simulator_passes_its_own() -> None:
    """A plant with other output scales (Ogunnaike-Ray: 0.1 mole fraction) gives its random
    scenarios their step sizes; the simulator's ``amplitudes`` reach the scenario it serves."""
    from drivers.simulator import SimulatorOptions
    from sim.plant_host import PlantHost

    for spec in ("training:2", "servo-test:2", "mixed-test:2"):
        small = parse_scenario_spec(spec, SP, D, sp_amplitude=[0.1, 0.2], d_amplitude=0.05)
        big = parse_scenario_spec(spec, SP, D)
        assert np.abs(small.setpoint_values[:, 0]).max() <= 0.1 and np.abs(small.setpoint_values[:, 1]).max() <= 0.2
        assert np.abs(small.setpoint_values).max() > 0.0
        assert np.abs(small.disturbance_values).max() <= 0.05
        assert np.abs(big.setpoint_values).max() > 0.2  # the defaults are 1 and 0.5
    reg = parse_scenario_spec("regulatory-test:2", SP, D, d_amplitude=0.05)
    assert 0.0 < np.abs(reg.disturbance_values).max() <= 0.05
    opts = SimulatorOptions.model_validate(
        {"scenario": "mixed-test:2", "amplitudes": {"setpoints": [0.1, 0.2], "disturbances": 0.05}}
    )
    host = PlantHost(opts.plant, opts.scenario_spec(), 60.0)
    assert np.array_equal(
        host.scenario.setpoint_values,
        parse_scenario_spec("mixed-test:2", SP, D, dt=60.0, sp_amplitude=[0.1, 0.2], d_amplitude=0.05).setpoint_values,
    )
    assert opts.scenario_spec("servo-test:4").spec == "servo-test:4"  # edge run --scenario keeps the amplitudes
    assert opts.scenario_spec("servo-test:4").sp_amplitude == [0.1, 0.2]
