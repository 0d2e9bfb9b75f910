"""The performance guard (edge/neural/guard.py), the BPP's start-up rule, and the learning
delay derived from the loops' declared dead times (or estimated by a bump test)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from edge.config import load_config
from edge.controller import ControllerOutput, Frame
from edge.neural import NeuralConfig, NeuralController
from edge.neural.augment import NeuralStatus
from edge.neural.bpp import BPP
from edge.neural.checkpoint import load_checkpoint, save_checkpoint
from edge.neural.config import GuardConfig
from edge.neural.guard import PerformanceGuard
from edge.training import estimate_dead_times, pi_pulse_responses, pi_step_responses, wood_berry_loops
from sim.closed_loop import simulate
from sim.plant_config import PlantOptions
from sim.scenarios import mixed_test

ROOT = Path(__file__).resolve().parents[1]
DT = 60.0


@pytest.fixture(scope="module")
def responses() -> np.ndarray:
    return pi_step_responses(PlantOptions(), wood_berry_loops(DT), dt=DT)


def _scenario(seed: int = 5) -> object:
    return mixed_test(["r_y1", "r_y2"], ["d"], seed=seed, dt=DT)


def test_guard_predicts_the_pi_only_ise_of_a_run_it_only_watches(responses: np.ndarray) -> None:
    """Watching a PI-only run, its predicted PI-only ISE is that run's ISE (linear plant):
    the superposition of the recorded step responses, the first sample taken at rest."""
    sc = _scenario()
    pi = simulate(PlantOptions().build(DT), wood_berry_loops(DT).controller(), sc, 600)  # type: ignore[arg-type]
    guard = PerformanceGuard(GuardConfig.model_validate({"trip_ratio": 1e9, "window": "600 min"}), 2, 1, DT)
    guard.set_responses(responses, "test")
    for k in range(len(pi.t)):
        assert not guard.observe(pi.r[k], pi.y[k], pi.d[k]).trip
    actual, predicted = guard._blocks.sum(axis=0)
    np.testing.assert_allclose(actual, pi.ise, rtol=1e-12)
    np.testing.assert_allclose(predicted, pi.ise, rtol=1e-4)  # the responses end at 300 min
    assert guard.last_ratio is not None and np.all(np.abs(guard.last_ratio - 1.0) < 1e-4)


def _frozen_net(responses: np.ndarray, **guard: object) -> NeuralController:
    cfg = NeuralConfig.preset_config("lee-park-2000-ff2", guard=GuardConfig(**guard))  # type: ignore[arg-type]
    net = NeuralController(cfg, 2, 1, DT)
    assert net.perf_guard is not None
    net.perf_guard.set_responses(responses, "test")
    net.freeze("test")
    return net


def _wrong_way(net: NeuralController) -> NeuralController:
    """Weights that push u1 against every rise of setpoint 1 (a feed-forward of the wrong sign)."""
    net.net.w1[...] = 0.0
    net.net.w2[...] = 0.0
    width = net.bpp.row_width
    net.net.w1[0, : net.bpp.n_inputs : width] = 0.1  # hidden 1 = tanh(r1) over every lag
    net.net.w2[0, 0] = -0.3  # Un1 = -alpha tanh(3 tanh(r1))
    net.mark_discontinuity()
    return net


def test_guard_switches_a_network_that_hurts_off_bumplessly(
    responses: np.ndarray, caplog: pytest.LogCaptureFixture
) -> None:
    """A network that makes control worse is switched OFF by the guard within its check
    period of the excess, with the reason, and U does not jump at the switch."""
    net = _wrong_way(_frozen_net(responses))
    ctl = wood_berry_loops(DT).controller(net)
    with caplog.at_level(logging.WARNING, logger="edge.neural"):
        traj = simulate(PlantOptions().build(DT), ctl, _scenario(), 600)  # type: ignore[arg-type]
    assert net.state.value == "OFF" and net.perf_guard is not None and net.perf_guard.trips == 1
    assert "worse than PI alone would be" in net.reason
    assert any("guard" in r.getMessage() for r in caplog.records)
    off = int(np.argmax(~traj.network_on))
    assert 0 < off < 600 and not traj.network_on[off:].any()
    # bumpless: the integrator takes over Un, U moves by about one sample of PI action
    assert abs(traj.u[off, 0] - traj.u[off - 1, 0]) < 0.05


def test_guard_leaves_a_harmless_network_on_and_waits_while_suspended(responses: np.ndarray) -> None:
    net = _frozen_net(responses)
    traj = simulate(PlantOptions().build(DT), wood_berry_loops(DT).controller(net), _scenario(), 600)  # type: ignore[arg-type]
    assert traj.network_on.all() and net.perf_guard is not None and net.perf_guard.trips == 0
    bad = _wrong_way(_frozen_net(responses))
    bad.guard_suspended = True  # training: the guard waits
    traj = simulate(PlantOptions().build(DT), wood_berry_loops(DT).controller(bad), _scenario(), 600)  # type: ignore[arg-type]
    assert traj.network_on.all()


def test_guard_without_responses_does_nothing_and_bad_responses_are_refused(responses: np.ndarray) -> None:
    guard = PerformanceGuard(GuardConfig(), 2, 1, DT)
    assert not guard.active and not guard.observe(np.ones(2), np.zeros(2), np.zeros(1)).trip
    for bad in (responses[:1], responses[:, :2], np.full((2, 3, 5), np.nan), "x"):
        with pytest.raises(ValueError, match="guard responses"):
            guard.set_responses(bad, "test")


def test_checkpoint_carries_the_guard_responses(responses: np.ndarray, tmp_path: Path) -> None:
    net = _frozen_net(responses)
    path = tmp_path / "n.npz"
    save_checkpoint(path, net)
    fresh = NeuralController(NeuralConfig.preset_config("lee-park-2000-ff2"), 2, 1, DT)
    assert load_checkpoint(path, fresh)
    assert fresh.perf_guard is not None and fresh.perf_guard.source == "checkpoint"
    np.testing.assert_array_equal(fresh.perf_guard.responses, net.perf_guard.responses)  # type: ignore[union-attr]


def test_bpp_first_sample_is_a_plant_at_rest_at_its_measurement() -> None:
    """Older lags of the first sample: setpoints at Y, disturbances at their centers, no
    setpoint change; so a setpoint away from Y is seen as a step that just happened."""
    bpp = BPP(2, 1, offsets=[0, 1, 3], groups=["r", "d", "dr"], center={"d": np.array([0.5])})
    x = bpp.push(np.array([0.1, 0.2]), np.zeros(2), np.array([1.0, -1.0]), np.array([1.0, -1.0]), np.array([2.0]))
    rows = x.reshape(3, -1)  # per lag: r1, r2, d, dr1, dr2
    np.testing.assert_allclose(rows[0], [1.0, -1.0, 1.5, 0.0, 0.0])
    for older in rows[1:]:
        np.testing.assert_allclose(older, [0.1, 0.2, 0.0, 0.0, 0.0])


def test_learn_delay_is_derived_from_the_loops_declared_dead_times() -> None:
    """The default preset holds no plant number: the configuration passes each loop's
    dead_time in, and the learning delay is that, less one sample, never below one sample."""
    cfg = load_config(str(ROOT / "config" / "woodberry-neural.yaml"))
    net = cfg.neural_network()
    assert net.dead_times == [60.0, 180.0]
    assert "learn_delay" not in (cfg.neural or {})
    assert net.learn_delay_samples(2, 60.0) == [1, 2]
    assert net.learn_delay_samples(2, 180.0) == [1, 1]
    plain = NeuralConfig.preset_config("lee-park-2000-ff2")
    assert plain.learn_delay_samples(3, 60.0) == [1, 1, 1]  # nothing declared: one sample
    partial = NeuralConfig.preset_config("lee-park-2000-ff2", dead_times=["5 min", None])
    assert partial.learn_delay_samples(2, 60.0) == [4, 1]
    with pytest.raises(ValueError, match="one entry per loop"):
        partial.learn_delay_samples(3, 60.0)


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("woodberry-neural", [1.0, 3.0]),
        ("ogunnaike-ray-neural", [2.0, 3.0, 1.0]),
        ("vinante-luyben-neural", [1.0, 0.0]),
    ],
)
def test_bump_test_dead_times_agree_with_the_declared_ones_to_one_sample(name: str, expected: list[float]) -> None:
    """The open-loop bump test finds each loop's dead time to one sample (the lower end of
    the sample interval it falls in) and agrees with what the YAML declares."""
    from drivers.simulator import SimulatorOptions
    from edge.config import driver_options

    cfg = load_config(str(ROOT / "config" / f"{name}.yaml"))
    plant = next(o for o in driver_options(cfg).values() if isinstance(o, SimulatorOptions)).plant
    found = estimate_dead_times(plant, len(cfg.loops), dt=cfg.sample_period)
    assert [t / 60.0 for t in found] == expected
    for loop, t in zip(cfg.loops, found):
        assert loop.dead_time is not None and t <= loop.dead_time < t + cfg.sample_period


def test_pulse_responses_are_each_loops_p_action_answering_its_own_un() -> None:
    """Wood-Berry at 1 min: a pulse of Un1 reaches y1 after its 1-min dead time, so loop 1's
    P action answers from the second sample on, opposite in sign (Kc > 0, gain > 0); loop 2's
    (Kc < 0, gain < 0) likewise after 3 min."""
    h = pi_pulse_responses(PlantOptions(), wood_berry_loops(DT), dt=DT, horizon=30 * 60.0)
    assert h.shape == (2, 30)
    assert np.all(h[0, :2] == 0.0) and h[0, 2] < 0.0  # y(k) is the left limit: one more sample
    assert np.all(h[1, :4] == 0.0) and h[1, 4] < 0.0
    np.testing.assert_allclose(h[0, 2], -0.2 * 12.8 * (1 - np.exp(-1 / 16.7)), rtol=1e-9)


def test_credit_by_response_steps_along_the_filtered_error_and_travels_in_the_checkpoint(tmp_path: Path) -> None:
    """With a response that is one pulse at lag 2 the credited error is the loop's error two
    samples after the inputs (the learning delay as a special case); the checkpoint keeps the
    responses, train() records them."""
    cfg = NeuralConfig.preset_config("lee-park-2000-ff2", credit_horizon="4 min", weight_decay=0.0, decay_by_signal={})
    aug = NeuralController(cfg, 2, 1, DT)
    pulse = np.zeros((2, 4))
    pulse[:, 2] = -3.0  # -H: normalised to unit length and sign-flipped on set
    aug.set_credit_responses(pulse, "test")
    np.testing.assert_array_equal(aug.credit_responses, -pulse / 3.0)
    errors = np.array([[0.01, -0.02], [0.03, 0.0], [0.05, 0.04], [0.0, 0.0]])
    aug._credit_x.extend(np.full(aug.bpp.n_inputs, float(i)) for i in range(4))
    aug._credit_count = 0
    w1, w2 = aug.net.get_weights()
    for e in errors:
        aug._learn_by_response(e.copy())
    # one step, at the oldest inputs, with the error two samples after them: errors[2]
    ref = NeuralController(cfg, 2, 1, DT)
    ref.net.set_weights(w1, w2)
    ref.net.forward(np.full(aug.bpp.n_inputs, 0.0))
    ref.net.descend(ref.eta_sample, errors[2], clip=cfg.grad_clip)
    np.testing.assert_allclose(aug.net.w2, ref.net.w2, rtol=1e-12)
    np.testing.assert_allclose(aug.net.w1, ref.net.w1, rtol=1e-12)
    with pytest.raises(ValueError, match="credit responses"):
        aug.set_credit_responses(np.zeros((2, 3)), "test")
    path = tmp_path / "c.npz"
    save_checkpoint(path, aug)
    fresh = NeuralController(cfg, 2, 1, DT)
    assert load_checkpoint(path, fresh) and fresh.credit_source == "checkpoint"
    np.testing.assert_allclose(fresh.credit_responses, aug.credit_responses)  # type: ignore[arg-type]


def test_train_records_the_credit_responses_and_the_guard_responses() -> None:
    from edge.training import train

    cfg = NeuralConfig.preset_config("lee-park-2000-ff2")
    res = train(PlantOptions(), wood_berry_loops(DT), cfg, 1, dt=DT)
    aug = res.augment
    assert aug is not None and aug.credit_source == "simulator"
    assert aug.perf_guard is not None and aug.perf_guard.source == "simulator" and not aug.guard_suspended


def test_guard_persist_trips_only_on_an_excess_judged_on_checks_in_a_row() -> None:
    """One loop whose PI-only error after a unit setpoint step is 1 throughout (checks every 10
    samples, no tolerance). An excess in the first 10 samples that the next 20 repay is judged
    worse on two checks in a row: persist 1 trips at the first, persist 3 never; an excess that
    lasts trips persist 3 at the third check."""

    def first_trip(persist: int, errors: list[float]) -> int | None:
        cfg = GuardConfig.model_validate({"tolerance": 0.0, "floor": 0.0, "persist": persist})
        guard = PerformanceGuard(cfg, 1, 0, DT)
        guard.set_responses(np.ones((1, 1, 300)), "test")
        for k, e in enumerate(errors):
            if guard.observe(np.array([1.0]), np.array([1.0 - e]), np.zeros(0)).trip:
                return k
        return None

    # the first sample is the step itself (r - y = 1, taken as the step's size); then ISE 21.25
    # against 10, 20, 30 at the checks
    repaid = [1.0] + [1.5] * 9 + [0.0] * 20 + [1.0] * 30
    lasting = [1.0] + [1.5] * 59
    assert first_trip(1, repaid) == 9
    assert first_trip(3, repaid) is None
    assert first_trip(3, lasting) == 29
    with pytest.raises(ValueError, match="persist"):
        GuardConfig.model_validate({"persist": 0})


def _feed_step_trip(floor: float, span: float, excess: float) -> tuple[int | None, PerformanceGuard]:
    """One loop and one disturbance, at rest at the first sample; under PI alone a unit setpoint
    step costs an ISE of 30 (error 1 for 30 samples) and the disturbance step d = 1 at the second
    sample barely moves the loop (error 0.01 for 30 samples: ISE 0.003). The watched error is
    ``excess`` x that; no tolerance. The sample at which the guard trips (checks every 10) or None,
    and the guard."""
    cfg = GuardConfig.model_validate({"tolerance": 0.0, "floor": floor})
    guard = PerformanceGuard(cfg, 1, 1, DT, loop_span=span)
    h = np.zeros((1, 2, 300))
    h[0, 0, :30] = 1.0
    h[0, 1, :30] = 0.01
    guard.set_responses(h, "test")
    for k in range(300):
        e = 0.01 * excess if 1 <= k <= 30 else 0.0
        if guard.observe(np.zeros(1), np.array([-e]), np.full(1, 1.0 if k else 0.0)).trip:
            return k, guard
    return None, guard


def test_guard_floor_an_excess_tiny_on_the_loops_own_scale_is_no_verdict() -> None:
    """After a feed step that barely moves the loop under PI, twice PI's error (an excess of
    0.009 over the step, 0.03 % of a setpoint step's ISE) trips a guard without a floor at the
    first check; a floor of 0.05 x the ISE of a setpoint step of the loop's span (1.5) lets it
    pass, and still trips on an excess above it (50 x PI's error: 2.25 by the first check). The
    floor's scale is the span's square: span 0.1 makes it 0.015, and 10 x PI's error trips it."""
    at, guard = _feed_step_trip(0.0, 1.0, 2.0)
    assert at == 9 and guard.last_excess is not None
    assert guard.last_excess[0] == pytest.approx(9 * (0.02**2 - 0.01**2) / 30)  # in units of the span step's 30
    assert _feed_step_trip(0.05, 1.0, 2.0)[0] is None
    assert _feed_step_trip(0.05, 1.0, 50.0)[0] == 9
    assert _feed_step_trip(0.05, 1.0, 10.0)[0] is None  # excess 0.297 over the step < 1.5
    assert _feed_step_trip(0.05, 0.1, 10.0)[0] == 9  # 0.089 by the first check > 0.015
    with pytest.raises(ValueError, match="floor"):
        GuardConfig.model_validate({"floor": -0.1})
    # the network's guard takes its loops' spans from span.r
    net = NeuralController(NeuralConfig.preset_config("lee-park-2000-ff2", span={"r": [0.1, 0.2]}), 2, 1, DT)
    assert net.perf_guard is not None
    np.testing.assert_array_equal(net.perf_guard.loop_span, [0.1, 0.2])


class _Watch:
    """The Wood-Berry PI loops with ``net`` inside, recording the network's ``status`` after
    every sample (what a faceplate would read between two samples)."""

    def __init__(self, net: NeuralController) -> None:
        self.net = net
        self.ctl = wood_berry_loops(DT).controller(net)
        self.seen: list[NeuralStatus] = []

    def update(self, frame: Frame) -> ControllerOutput:
        out = self.ctl.update(frame)
        self.seen.append(self.net.status)
        return out


def _checks(seen: list[NeuralStatus]) -> list[tuple[int, NeuralStatus]]:
    """The samples at which the guard checked (its ratio was replaced), with the status then."""
    return [
        (k, st)
        for k, st in enumerate(seen)
        if st.guard_ratio is not None and (k == 0 or st.guard_ratio is not seen[k - 1].guard_ratio)
    ]


def test_status_shows_the_guards_ratio_and_level_which_crosses_1_exactly_at_the_trip(responses: np.ndarray) -> None:
    """Run through its checks, ``status`` carries the guard's ratio and level per loop (None
    before the first check, then the guard's own numbers, excess / floor). A network pushing
    the wrong way: every level is at most 1 until the check at which the guard switches it
    off, where loop 1's is above 1. A harmless network: below 1 at every check, never off."""
    bad = _wrong_way(_frozen_net(responses))
    assert bad.status.guard_active and bad.status.guard_ratio is None and bad.status.guard_level is None
    watch = _Watch(bad)
    simulate(PlantOptions().build(DT), watch, _scenario(), 600)  # type: ignore[arg-type]
    assert bad.perf_guard is not None and bad.perf_guard.trips == 1
    checks = _checks(watch.seen)
    assert len(checks) >= 2 and all(st.guard_ratio is None for st in watch.seen[: checks[0][0]])
    off = next(k for k, st in enumerate(watch.seen) if st.state.value == "OFF")
    over = [k for k, st in checks if max(st.guard_level or ()) > 1.0]
    assert over[0] == off  # the first check above the trip line is the trip
    tripped = watch.seen[off]
    assert tripped.guard_level is not None and tripped.guard_level[0] > 1.0  # loop 1, pushed the wrong way
    assert all(max(st.guard_level or ()) <= 1.0 for k, st in checks if k < off)
    # the network is off: the guard waits, and status keeps the numbers of the check that tripped it
    last = bad.status
    assert last.guard_ratio == tripped.guard_ratio and last.guard_level == tripped.guard_level
    assert last.guard_ratio is not None and last.guard_ratio[0] > 1.0  # worse than PI alone
    assert bad.perf_guard.last_ratio is not None and bad.perf_guard.last_excess is not None
    np.testing.assert_array_equal(last.guard_ratio, bad.perf_guard.last_ratio)
    np.testing.assert_allclose(tripped.guard_level, bad.perf_guard.last_excess / 0.05)
    # enabled again, the guard starts afresh: the trip's numbers judged a window that is gone
    bad.enable(learning=False, reason="operator")
    assert bad.status.guard_active and bad.status.guard_ratio is None and bad.status.guard_level is None

    good = _frozen_net(responses)
    watch = _Watch(good)
    simulate(PlantOptions().build(DT), watch, _scenario(), 600)  # type: ignore[arg-type]
    checks = _checks(watch.seen)
    assert len(checks) >= 50 and all(st.state.value == "FROZEN" for st in watch.seen)
    levels = np.array([st.guard_level for _, st in checks])
    assert np.all(np.isfinite(levels)) and levels.max() <= 1.0

    suspended = _frozen_net(responses)
    suspended.guard_suspended = True  # training: the guard waits, and says so
    assert not suspended.status.guard_active
    unrecorded = NeuralController(NeuralConfig.preset_config("lee-park-2000-ff2"), 2, 1, DT)
    assert not unrecorded.status.guard_active and unrecorded.status.guard_level is None


def test_guard_level_is_the_excess_in_units_of_the_floor_with_1_the_trip_line() -> None:
    """``last_level`` = last_excess / floor: above 1 at the check that trips, at most 1 at a
    check that passes; with floor 0 (any excess trips) 1 + the excess, still tripping above 1."""
    assert PerformanceGuard(GuardConfig(), 1, 0, DT).last_level is None  # before the first check
    at, guard = _feed_step_trip(0.05, 1.0, 50.0)
    assert at == 9 and guard.last_level is not None and guard.last_excess is not None
    assert guard.last_level[0] == pytest.approx(guard.last_excess[0] / 0.05) and guard.last_level[0] > 1.0
    at, guard = _feed_step_trip(0.05, 1.0, 10.0)  # excess 0.297 over the step, floor 1.5: never trips
    assert at is None and guard.last_level is not None and guard.last_excess is not None
    assert guard.last_level[0] == pytest.approx(guard.last_excess[0] / 0.05) and guard.last_level[0] <= 1.0
    at, guard = _feed_step_trip(0.0, 1.0, 2.0)
    assert at == 9 and guard.last_level is not None and guard.last_excess is not None
    assert guard.last_level[0] == pytest.approx(1.0 + guard.last_excess[0]) and guard.last_level[0] > 1.0
