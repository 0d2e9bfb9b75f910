"""Re-commissioning after a detected plant change (edge/recommission.py): the fit recovers the
factors of a changed plant from a closed-loop record that starts mid-run, refuses records it
cannot explain, and the whole job (record, fit, commissioning, training, check, adoption) runs
inside the controller's samples with a bounded amount of work per sample, on the real
simulator and PI loops."""

from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from edge.config import load_config
from edge.neural import NeuralConfig, NeuralController, NeuralState
from edge.neural.config import RecommissionConfig
from edge.recommission import Recommissioner, fit_factors, from_config
from edge.training import PILoops, pi_baseline, pi_step_responses, train, wood_berry_loops
from sim.closed_loop import simulate
from sim.plant import FOPDTMatrix, PlantChange, wood_berry_channels
from sim.plant_config import PlantOptions
from sim.scenarios import Scenario, servo_test, training_pattern

ROOT = Path(__file__).resolve().parents[1]
DT = 60.0
NAMES = (["r_y1", "r_y2"], ["d"])


def _pattern(seed: int, index: int = 0) -> Scenario:
    return training_pattern(*NAMES, seed=seed, index=index, dt=DT)


def _finish(gen: Any) -> Any:
    """Run a work generator to its end; its return value."""
    try:
        while True:
            next(gen)
    except StopIteration as stop:
        return stop.value


def _record(
    channels: list[list[Any]], start: int = 200, scenario: Scenario | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """A PI-only closed-loop record of ``channels`` from sample ``start`` on (the plant is not at
    rest there): rows of U and D held before each sample, and the loops' Y."""
    plant = FOPDTMatrix(channels, DT)
    traj = simulate(plant, wood_berry_loops(DT).controller(), scenario or _pattern(11), 900)
    inputs = np.concatenate([traj.u[:-1], traj.d[:-1]], axis=1)[start:]
    return inputs, traj.y[1:, :2][start:]


def _changed(factor: Any, tau: float = 1.0, delay: float = 1.0) -> list[list[Any]]:
    """Wood-Berry with channel (i, j)'s gain x factor(i, j), every tau and delay x the factors."""
    return [
        [ch.scaled(factor(i, j), tau, delay) for j, ch in enumerate(row)] for i, row in enumerate(wood_berry_channels())
    ]


@pytest.mark.parametrize(
    ("name", "factor", "tau", "delay"),
    [
        ("every channel alike", lambda i, j: 1.3, 1.0, 0.7),
        ("one output's channels (a stage, a measurement)", lambda i, j: (1.3, 0.8)[i], 1.2, 0.7),
        ("one input's channels (an actuator)", lambda i, j: 1.3 if j == 1 else 1.0, 1.0, 1.0),
        ("one channel", lambda i, j: 1.5 if (i, j) == (0, 0) else 1.0, 0.85, 1.0),
    ],
)
def test_the_fit_recovers_every_channels_gain_and_the_common_factors_from_a_record_mid_run(
    name: str, factor: Any, tau: float, delay: float
) -> None:
    inputs, outputs = _record(_changed(factor, tau, delay))
    fit = _finish(fit_factors(wood_berry_channels(), DT, inputs, outputs, warmup=150))
    assert not isinstance(fit, str), fit
    expected = [[factor(i, j) for j in range(3)] for i in range(2)]
    # to 1e-3: what is left of the unknown start's transient after the warm-up
    np.testing.assert_allclose(fit.gains, expected, atol=1e-3, err_msg=name)
    assert (fit.tau, fit.delay) == (tau, delay)
    assert np.all(fit.residual < 1e-5)


def test_the_fit_finds_the_nominal_plant_nominal_and_gives_an_unmoved_input_its_outputs_factor() -> None:
    fit = _finish(fit_factors(wood_berry_channels(), DT, *_record(wood_berry_channels()), warmup=150))
    assert not isinstance(fit, str)
    np.testing.assert_allclose(fit.gains, np.ones((2, 3)), atol=1e-3)
    assert (fit.tau, fit.delay) == (1.0, 1.0)
    assert fit.text().startswith("gains x [1, 1], time constants x 1, delays x 1")
    # setpoint steps only: the feed never moves, its channels cannot be told apart
    servo = servo_test(*NAMES, seed=4, dt=DT)
    inputs, outputs = _record(_changed(lambda i, j: (1.3, 0.8)[i]), start=100, scenario=servo)
    assert np.ptp(inputs[:, 2]) == 0.0
    fit = _finish(fit_factors(wood_berry_channels(), DT, inputs, outputs, warmup=150))
    assert not isinstance(fit, str), fit
    np.testing.assert_allclose(fit.gains, [[1.3, 1.3, 1.3], [0.8, 0.8, 0.8]], atol=1e-3)


def test_a_channel_whose_input_hardly_moved_takes_its_outputs_factor_instead_of_a_guess() -> None:
    # feed steps of 0.005 (the setpoints' are 1): the feed's share of each output's variation is
    # far under 1 %, and with measurement noise its own gain would be a guess
    pattern = training_pattern(*NAMES, seed=11, dt=DT, d_amplitude=0.005)
    plant = FOPDTMatrix(_changed(lambda i, j: (1.3, 0.8)[i]), DT, noise_std=0.005, seed=3)
    traj = simulate(plant, wood_berry_loops(DT).controller(), pattern, 900)
    inputs = np.concatenate([traj.u[:-1], traj.d[:-1]], axis=1)[200:]
    fit = _finish(fit_factors(wood_berry_channels(), DT, inputs, traj.y[1:, :2][200:], warmup=150))
    assert not isinstance(fit, str), fit
    np.testing.assert_allclose(fit.gains[:, :2], [[1.3, 1.3], [0.8, 0.8]], atol=0.01)
    np.testing.assert_allclose(fit.gains[:, 2], fit.gains[:, :2].mean(axis=1), rtol=1e-12)


def test_the_fit_refuses_a_record_that_does_not_move_a_loop_or_that_no_factors_explain() -> None:
    nominal = wood_berry_channels()
    inputs, outputs = _record(nominal)
    quiet = outputs.copy()
    quiet[:, 1] = 0.25
    assert _finish(fit_factors(nominal, DT, inputs, quiet, warmup=150)) == "the record does not move loop 2"
    # outputs that answer other inputs (a swapped wiring): no gain of the model explains them
    swapped = _finish(fit_factors(nominal, DT, inputs, outputs[:, ::-1], warmup=150))
    assert isinstance(swapped, str) and ("no factors explain" in swapped or "outside" in swapped), swapped
    # a reversed output: a negative gain, outside the range a plant change gives
    reversed_ = _finish(fit_factors(nominal, DT, inputs, -outputs, warmup=150))
    assert isinstance(reversed_, str) and "outside" in reversed_, reversed_


@pytest.fixture(scope="module")
def trained() -> NeuralController:
    """A briefly trained network of the Wood-Berry YAML's settings (detector responses recorded)."""
    cfg = load_config(str(ROOT / "config" / "woodberry-neural.yaml"))
    net_cfg = cfg.neural_network()
    res = train(
        PlantOptions(),
        wood_berry_loops(DT),
        net_cfg,
        8,
        dt=DT,
        pattern_every=1,
        patterns=lambda k: _pattern(0, k),
    )
    assert res.augment is not None
    return res.augment


def _live(trained: NeuralController, **settings: Any) -> tuple[NeuralController, Recommissioner]:
    net = copy.deepcopy(trained)
    net.eta_sample *= 0.33
    net.reset_history()
    net.mark_discontinuity()
    net.enable(learning=True, reason="test")
    cfg = RecommissionConfig(enabled=True, **settings)
    rc = Recommissioner(cfg, PlantOptions().build(DT), wood_berry_loops(DT), lambda k: _pattern(77, k))
    net.recommission = rc
    return net, rc


def test_after_a_detection_the_copy_is_fitted_trained_checked_and_adopted_within_bounded_work(
    trained: NeuralController, caplog: pytest.LogCaptureFixture
) -> None:
    net, rc = _live(trained, record="120 min", cycles=3, steps_per_sample=500)
    change = PlantChange(900 * DT, gain=1.3, delay=0.7)
    plant = FOPDTMatrix(PlantOptions().build(DT).nominal, DT, changes=[change])
    with caplog.at_level(logging.INFO):
        train(plant, wood_berry_loops(DT), net.cfg, 3, dt=DT, augment=net, pattern=_pattern(3))
    assert net.adapt is not None and net.adapt.detections >= 1
    assert rc.phase == "idle", rc.phase
    assert "gains x [1.3, 1.3], time constants x 1, delays x 0.7" in rc.last, rc.last
    assert rc.adoptions == 1 and rc.last.startswith("copy adopted"), rc.last
    assert (net.status.recommission_phase, net.status.recommission_adoptions) == ("idle", 1)
    assert net.status.recommission_last == rc.last
    # the live network now judges with what the fitted (here: the true) plant gives
    changed = FOPDTMatrix([[ch.scaled(1.3, 1.0, 0.7) for ch in row] for row in plant.nominal], DT)
    assert net.perf_guard is not None and net.perf_guard.responses is not None
    expected = pi_step_responses(changed, wood_berry_loops(DT), duration=net.perf_guard.cfg.response_time)
    # (to the fit's 1e-4 on the gains)
    np.testing.assert_allclose(net.perf_guard.responses, expected[:, :, : net.perf_guard.length], atol=1e-4)
    assert net.supervisor is not None and net.supervisor.baseline is not None
    np.testing.assert_allclose(net.supervisor.baseline, pi_baseline(changed, wood_berry_loops(DT)), rtol=1e-3)
    # bounded work per real sample: the budget plus at most one indivisible piece (the largest:
    # the detector's bump tests, (3 inputs + 2 Un) x 300 samples)
    assert 0 < rc.max_steps < 500 + 1500
    said = [r.getMessage() for r in caplog.records if "recommission" in r.getMessage()]
    assert any("recording the plant for 120 min" in m for m in said), said
    assert any(m.startswith("recommission: copy adopted") for m in said), said
    # the copies' own lines stay out of the log: no "re-commissioning check" state change
    assert not any("re-commissioning" in r.getMessage() for r in caplog.records if r.name == "edge.neural")


def test_the_job_stops_when_the_network_stops_learning_and_a_copy_of_the_network_copies_no_work(
    trained: NeuralController,
) -> None:
    # the status shows it (a faceplate's view): nothing without one attached
    assert trained.recommission is None
    st = trained.status
    assert (st.recommission_phase, st.recommission_adoptions, st.recommission_last) == ("", 0, "")
    net, rc = _live(trained, record="60 min")
    assert (net.status.recommission_phase, net.status.recommission_last) == ("idle", "")
    assert net.adapt is not None
    net.adapt.detections += 1  # as the detector does when it fires
    plant = PlantOptions().build(DT)
    simulate(plant, wood_berry_loops(DT).controller(net), _pattern(3), 30)
    assert rc.phase == "recording" and net.status.recommission_phase == "recording"
    twin = copy.deepcopy(net)
    assert isinstance(twin.recommission, Recommissioner) and twin.recommission is not rc
    assert twin.recommission.phase == "idle" and twin.recommission.cfg == rc.cfg
    net.freeze("operator")
    simulate(plant, wood_berry_loops(DT).controller(net), _pattern(3), 5)
    assert rc.phase == "idle"  # a record must be one unbroken stretch of learning
    assert rc.last.startswith("record dropped: the network is FROZEN"), rc.last
    assert net.state is NeuralState.FROZEN and rc.adoptions == 0
    st = net.status
    assert (st.recommission_phase, st.recommission_adoptions, st.recommission_last) == ("idle", 0, rc.last)


def test_adopt_takes_weights_and_commissioning_and_refuses_another_structure(trained: NeuralController) -> None:
    live = copy.deepcopy(trained)
    other = copy.deepcopy(trained)
    other.net.w1 *= 0.5
    assert other.u_span is not None
    other.set_output_range(other.u_span * 1.2, "test")
    assert other.perf_guard is not None and other.perf_guard.responses is not None
    other.perf_guard.set_responses(other.perf_guard.responses * 1.1, "test")
    live.adopt(other, "test")
    np.testing.assert_array_equal(live.net.w1, other.net.w1)
    np.testing.assert_array_equal(live.good_w1, other.net.w1)
    np.testing.assert_array_equal(live.alpha, other.alpha)
    assert live.perf_guard is not None and live.perf_guard.responses is not None
    np.testing.assert_array_equal(live.perf_guard.responses, other.perf_guard.responses)
    small = NeuralController(NeuralConfig.preset_config("lee-park-2000-ff2", hidden=4), 2, 1, DT)
    with pytest.raises(ValueError, match="another structure"):
        live.adopt(small, "test")


def test_from_config_builds_it_from_the_simulator_and_says_when_there_is_no_plant_model(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    cfg = load_config(str(ROOT / "config" / "woodberry-neural.yaml"))
    rc = from_config(cfg)
    assert isinstance(rc, Recommissioner)
    assert rc.nominal == PlantOptions().build(DT).nominal and rc.cfg.record == 300 * 60.0
    assert isinstance(rc.loops, PILoops) and rc.patterns(0).duration == 900 * 60.0
    # off in the code's defaults
    text = (ROOT / "config" / "woodberry-neural.yaml").read_text()
    assert "recommission:\n      enabled: true" in text
    off = tmp_path / "off.yaml"
    off.write_text(text.replace("recommission:\n      enabled: true", "recommission:\n      enabled: false"))
    assert from_config(load_config(str(off))) is None
    # enabled beside a Modbus plant with no simulator driver: no plant model, said once, off
    neural = text[text.index("\nneural:") :]
    modbus = tmp_path / "modbus.yaml"
    modbus.write_text((ROOT / "config" / "woodberry-modbus.yaml").read_text() + neural)
    with caplog.at_level(logging.WARNING, logger="edge.neural"):
        assert from_config(load_config(str(modbus))) is None
    assert any("needs the plant model" in r.getMessage() for r in caplog.records)
