"""The plant-change detector (edge/neural/adapt.py): the recorded responses predict the
closed-loop error with the network acting, a changed plant is detected, the learning rate is
raised (never above the training rate) for a while and relaxes, it is visible and
off-switchable, and its responses travel in the checkpoint."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from edge.neural import NeuralConfig, NeuralController
from edge.neural.checkpoint import load_checkpoint, save_checkpoint
from edge.training import adapt_responses, pi_un_step_responses, wood_berry_loops
from sim.closed_loop import simulate
from sim.plant import PlantChange
from sim.plant_config import PlantOptions
from sim.scenarios import mixed_test

DT = 60.0
FAST = {"window": "120 min", "check_every": "10 min", "hold_off": "0 min", "duration": "200 min"}


@pytest.fixture(scope="module")
def responses() -> np.ndarray:
    return adapt_responses(PlantOptions(), wood_berry_loops(DT), dt=DT)


def _acting_net(responses: np.ndarray, learning: bool = False, **adapt: Any) -> NeuralController:
    """A network with fixed, clearly non-zero weights (a feed-forward on r1 and d) and the
    detector's responses; learning at a third of the training rate as ``edge run`` does."""
    cfg = NeuralConfig.preset_config("lee-park-2000-ff2", adapt={**FAST, **adapt})
    net = NeuralController(cfg, 2, 1, DT)
    net.set_adapt_responses(responses, "test")
    net.net.w1[...] = 0.0
    net.net.w2[...] = 0.0
    width = net.bpp.row_width
    net.net.w1[0, : net.bpp.n_inputs : width] = 0.05
    net.net.w1[1, 4 : net.bpp.n_inputs : width] = 0.05
    net.net.w2[0, 0] = 0.1
    net.net.w2[1, 1] = -0.1
    net.eta_sample /= 3.0
    net.mark_discontinuity()
    if not learning:
        net.freeze("test")
    return net


def _run(net: NeuralController, changes: list[PlantChange], steps: int = 600) -> Any:
    plant = PlantOptions().build(DT)
    if changes:
        from sim.plant import FOPDTMatrix

        plant = FOPDTMatrix(
            plant.nominal, DT, output_names=plant.output_names, input_names=plant.input_names, changes=changes
        )
    sc = mixed_test(["r_y1", "r_y2"], ["d"], seed=5, dt=DT)
    return simulate(plant, wood_berry_loops(DT).controller(net), sc, steps)  # type: ignore[arg-type]


def test_un_step_responses_are_the_closed_loop_error_after_a_step_of_un() -> None:
    """Index 0 is the first sample after the step; u1 -> y1 has a 1-min delay, so loop 1's
    error moves from index 1 on, down (Un1 > 0 raises y1), and the PI brings it back."""
    h = pi_un_step_responses(PlantOptions(), wood_berry_loops(DT), dt=DT, duration=200 * DT)
    assert h.shape == (2, 2, 200)
    assert h[0, 0, 0] == pytest.approx(0.0, abs=1e-9) and h[0, 0, 1] < 0
    assert abs(h[0, 0, -1]) < 1e-3 * np.abs(h[0, 0]).max()  # the integral action removes it
    assert h[1, 0, :6].max() == pytest.approx(0.0, abs=1e-9)  # u1 -> y2: 7 min dead time


def test_prediction_is_exact_on_the_recorded_plant_so_nothing_is_detected(responses: np.ndarray) -> None:
    """With the network acting, the recorded responses predict the error: the residual is
    tiny against the threshold and the rate stays the runtime rate."""
    net = _acting_net(responses)
    traj = _run(net, [])
    assert np.abs(traj.un).max() > 0.02  # the network did act
    assert net.adapt is not None and net.adapt.last_mismatch is not None
    assert np.nanmax(net.adapt.last_mismatch) < 1e-6
    assert net.adapt.detections == 0 and net.status.rate_factor == 1.0


def test_switching_the_network_off_and_on_is_no_step_of_un(responses: np.ndarray) -> None:
    """The controller hands Un to / from the integrators without a bump, so the detector
    must not count the switch as a step of Un (it did: a false residual of ~4 %)."""
    net = _acting_net(responses)
    plant = PlantOptions().build(DT)
    ctl = wood_berry_loops(DT).controller(net)
    sc = mixed_test(["r_y1", "r_y2"], ["d"], seed=5, dt=DT)
    worst = 0.0
    for part, (steps, action) in enumerate(((200, None), (150, net.disable), (250, net.enable))):
        if action is not None:
            action("test")
        traj = simulate(plant, ctl, sc, steps, t0=sum((200, 150, 250)[:part]) * DT)  # type: ignore[arg-type]
        assert net.adapt is not None and net.adapt.last_mismatch is not None
        worst = max(worst, float(np.nanmax(net.adapt.last_mismatch)))
        assert traj.network_on.any() == (part != 1)
    assert worst < 1e-6 and net.adapt.detections == 0


def test_the_noise_floor_is_subtracted(responses: np.ndarray) -> None:
    """Measurement noise raises the residual; ``noise_floor`` (about the noise variance)
    removes what noise alone gives."""
    sc = mixed_test(["r_y1", "r_y2"], ["d"], seed=5, dt=DT)
    found = []
    for floor in (0.0, 0.05**2):
        net = _acting_net(responses, noise_floor=floor)
        noisy = PlantOptions(noise_std=0.05, seed=3).build(DT)
        simulate(noisy, wood_berry_loops(DT).controller(net), sc, 600)  # type: ignore[arg-type]
        assert net.adapt is not None and net.adapt.last_mismatch is not None
        found.append(float(np.nanmax(net.adapt.last_mismatch)))
    assert found[0] > 0.01 and found[1] < 0.5 * found[0]


def test_a_changed_plant_raises_the_rate_then_it_relaxes(
    responses: np.ndarray, caplog: pytest.LogCaptureFixture
) -> None:
    net = _acting_net(responses, learning=True)
    runtime = net.eta_sample
    with caplog.at_level(logging.INFO, logger="edge.neural"):
        _run(net, [PlantChange(0.0, gain=1.3, delay=0.7)], steps=150)
    assert net.adapt is not None and net.adapt.detections == 1
    # the default boosted rate: 0.66 x the training rate, about twice the runtime rate of 1/3 here
    assert net.learning_rate() == pytest.approx(0.66 * net.eta_train) and net.eta_train == pytest.approx(3 * runtime)
    status = net.status
    assert status.rate_factor == pytest.approx(1.98)
    assert "plant differs from its recorded responses" in status.adapt_reason
    assert any("learning at 0.66 x the training rate" in r.message for r in caplog.records)
    # after `duration` (200 min) the rate is the runtime rate again, and one detection only
    with caplog.at_level(logging.INFO, logger="edge.neural"):
        _run(net, [PlantChange(0.0, gain=1.3, delay=0.7)], steps=300)
    assert net.learning_rate() == pytest.approx(runtime) and net.adapt.detections == 1
    assert "boost ended" in net.status.adapt_reason


def test_rate_scale_sets_the_boosted_rate_and_enabled_false_switches_it_off(responses: np.ndarray) -> None:
    full = _acting_net(responses, learning=True, rate_scale=1.0)
    _run(full, [PlantChange(0.0, gain=1.3, delay=0.7)], steps=150)
    assert full.learning_rate() == pytest.approx(full.eta_train)  # never above the training rate
    low = _acting_net(responses, learning=True, rate_scale=0.1)  # below the runtime rate: the runtime rate
    _run(low, [PlantChange(0.0, gain=1.3, delay=0.7)], steps=150)
    assert low.adapt is not None and low.adapt.detections == 1 and low.learning_rate() == low.eta_sample
    off = _acting_net(responses, learning=True, enabled=False)
    _run(off, [PlantChange(0.0, gain=1.3, delay=0.7)], steps=150)
    assert off.adapt is not None and off.adapt.detections == 0 and not off.adapt.active
    assert off.learning_rate() == off.eta_sample


def test_bad_adapt_settings_are_config_errors_naming_the_key() -> None:
    from tests.test_neural_presets import _errors

    bad = (("rate_scale", 2), ("threshold", 0), ("duration", "0 min"), ("window", "5 min"), ("adapter_rate", 0.2))
    for key, value in bad + (("adapter_rate", -1),):
        text = _errors(2, 1, {"preset": "lee-park-2000-ff2", "adapt": {key: value}})
        assert "neural.adapt" in text and "Traceback" not in text, text
    with pytest.raises(ValueError, match="adapt responses"):
        NeuralController(NeuralConfig.preset_config("lee-park-2000-ff2"), 2, 1, DT).set_adapt_responses(
            np.zeros((2, 3, 10)), "test"
        )


def test_checkpoint_carries_the_adapt_responses_and_old_checkpoints_load(responses: np.ndarray, tmp_path: Path) -> None:
    net = _acting_net(responses)
    path = tmp_path / "n.npz"
    save_checkpoint(path, net)
    fresh = NeuralController(NeuralConfig.preset_config("lee-park-2000-ff2"), 2, 1, DT)
    assert load_checkpoint(path, fresh)
    assert fresh.adapt is not None and fresh.adapt.source == "checkpoint" and fresh.adapt.active
    np.testing.assert_array_equal(fresh.adapt.responses, responses)  # type: ignore[arg-type]
    # a checkpoint written before the detector existed: loads, detector inactive and says so
    with np.load(path, allow_pickle=False) as data:
        old = {k: data[k] for k in data.files if k != "adapt_responses"}
    np.savez(tmp_path / "old.npz", **old)  # type: ignore[arg-type]
    older = NeuralController(NeuralConfig.preset_config("lee-park-2000-ff2"), 2, 1, DT)
    assert load_checkpoint(tmp_path / "old.npz", older)
    assert older.adapt is not None and not older.adapt.active
    assert older.status.adapt_reason == "no recorded responses"


def test_train_records_the_adapt_responses() -> None:
    from edge.training import train

    res = train(PlantOptions(), wood_berry_loops(DT), NeuralConfig.preset_config("lee-park-2000-ff2"), 1, dt=DT)
    aug = res.augment
    assert aug is not None and aug.adapt is not None and aug.adapt.source == "simulator"
    assert aug.adapt.responses is not None and aug.adapt.responses.shape == (2, 5, 300)


# -- the residual adapter (adapt.adapter_rate): learned only during a boost ----------------


def _credited_net(responses: np.ndarray, **adapt: Any) -> NeuralController:
    """The acting network, learning, credited through its recorded pulse responses (the path
    the adapter learns on, as after `edge train`)."""
    from edge.training import pi_pulse_responses

    net = _acting_net(responses, learning=True, **{"adapter_rate": 0.01, **adapt})
    h = pi_pulse_responses(PlantOptions(), wood_berry_loops(DT), horizon=net.cfg.credit_horizon, dt=DT)
    net.set_credit_responses(h, "test")
    return net


def test_the_adapter_stays_zero_on_the_recorded_plant(responses: np.ndarray) -> None:
    """No detection, no adapter: the network with it is bit-identical to the one without."""
    with_it = _credited_net(responses)
    without = _credited_net(responses, adapter_rate=0.0)
    assert with_it.adapter is not None and without.adapter is None
    a, b = _run(with_it, [], steps=400), _run(without, [], steps=400)
    assert with_it.updates > 0 and with_it.adapter.updates == 0
    np.testing.assert_array_equal(a.un, b.un)


def test_the_adapter_learns_during_the_boost_only_and_adds_to_un(responses: np.ndarray) -> None:
    net = _credited_net(responses)
    _run(net, [PlantChange(0.0, gain=1.3, delay=0.7)], steps=300)  # detected, boost of 200 min over
    assert net.adapt is not None and net.adapt.detections == 1 and net.adapt.boost_left == 0
    assert net.adapter is not None and net.adapter.updates > 0 and np.abs(net.adapter.a).max() > 0
    assert net.status.adapter_updates == net.adapter.updates
    learned, updates = net.adapter.a.copy(), net.adapter.updates
    _run(net, [PlantChange(0.0, gain=1.3, delay=0.7)], steps=200)  # after the boost: the network learns, A does not
    np.testing.assert_array_equal(net.adapter.a, learned)
    assert net.adapter.updates == updates
    # it acts: Un = the network's output + A [x, 1], within the bound
    x = net.bpp.x.copy()
    base = net.net.forward(x).copy()
    np.testing.assert_allclose(net.adapter.apply(base, net.net.xb, net.alpha), base + learned @ net.net.xb)


def test_the_learning_error_is_up_plus_ud_with_the_adapter_acting(responses: np.ndarray) -> None:
    """T - O with O the whole output applied (network + adapter): the credited error is the PI's
    P + D action, as without an adapter (counting the adapter's output as error was a defect)."""
    net = _credited_net(responses)
    _run(net, [PlantChange(0.0, gain=1.3, delay=0.7)], steps=150)
    assert net.adapter is not None and net.adapter.used
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    step, learn = net.step, net._learn_by_response

    def record_step(inputs: Any) -> Any:
        seen.append((inputs.up_prev + inputs.ud_prev, np.zeros(2)))
        return step(inputs)

    def record_learn(err: np.ndarray) -> None:
        seen[-1][1][...] = err
        learn(err)

    net.step = record_step  # type: ignore[method-assign]
    net._learn_by_response = record_learn  # type: ignore[method-assign]
    _run(net, [PlantChange(0.0, gain=1.3, delay=0.7)], steps=100)
    pairs = np.array([(a, b) for a, b in seen[5:]])
    assert np.abs(pairs[:, 0]).max() > 1e-3
    np.testing.assert_allclose(pairs[:, 1], pairs[:, 0], atol=1e-12)


def test_a_rollback_resets_the_adapter_and_the_checkpoint_carries_it(responses: np.ndarray, tmp_path: Path) -> None:
    net = _credited_net(responses)
    _run(net, [PlantChange(0.0, gain=1.3, delay=0.7)], steps=300)
    assert net.adapter is not None and net.adapter.used
    path = tmp_path / "n.npz"
    save_checkpoint(path, net)
    on = NeuralConfig.preset_config("lee-park-2000-ff2", adapt={"adapter_rate": 0.01})
    fresh = NeuralController(on, 2, 1, DT)
    assert load_checkpoint(path, fresh) and fresh.adapter is not None and fresh.adapter.used
    np.testing.assert_array_equal(fresh.adapter.a, net.adapter.a)
    # a checkpoint without one (older, or nothing learned yet): the network's own output
    with np.load(path, allow_pickle=False) as data:
        old = {k: data[k] for k in data.files if k != "adapter"}
    np.savez(tmp_path / "old.npz", **old)  # type: ignore[arg-type]
    older = NeuralController(on, 2, 1, DT)
    assert load_checkpoint(tmp_path / "old.npz", older) and older.adapter is not None and not older.adapter.used
    # the code's default is off: no adapter, the checkpoint's is ignored with a warning
    assert NeuralController(NeuralConfig.preset_config("lee-park-2000-ff2"), 2, 1, DT).adapter is None
    net._restore_good()  # what a supervisor rollback does
    assert not net.adapter.used and not np.any(net.adapter.a)


def test_the_adapter_does_not_learn_at_the_training_rate(responses: np.ndarray) -> None:
    """In `edge train` the rate is the training rate already: a detection there (e.g. while the
    network is still wild) raises nothing, so the adapter must not learn either."""
    net = _credited_net(responses)
    net.eta_sample = net.eta_train
    _run(net, [PlantChange(0.0, gain=1.3, delay=0.7)], steps=150)
    assert net.adapt is not None and net.adapt.detections == 1 and net.adapt.boost_left > 0
    assert net.adapter is not None and net.adapter.updates == 0
