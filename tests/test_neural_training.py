"""CI-sized training on the simulator, the supervisor's decisions, and the config schema."""

from __future__ import annotations

import copy
import logging

import numpy as np
import pytest
from pydantic import ValidationError

from edge.neural import NeuralConfig, NeuralState
from edge.neural.config import SupervisorConfig
from edge.neural.supervisor import Supervisor, Verdict
from edge.training import pi_baseline, train, wood_berry_loops
from sim.closed_loop import simulate
from sim.plant import FOPDTMatrix, wood_berry_channels
from sim.plant_config import PlantOptions
from sim.scenarios import MIN, regulatory_test, servo_test

DT = 180.0  # the paper's 3-minute period keeps the CI run short


def test_short_training_beats_pi_on_held_out_scenarios() -> None:
    seen: list[int] = []
    result = train(
        PlantOptions(), wood_berry_loops(DT), NeuralConfig(), 15, dt=DT, progress=lambda c, n: seen.append(c.cycle)
    )
    assert seen == list(range(1, 16))
    assert result.ise.shape == (15, 2) and np.all(np.isfinite(result.ise_pi))
    assert np.all(result.ise[-1] < result.ise[0])  # the learning curve goes down
    aug = result.augment
    assert aug is not None and aug.state is NeuralState.LEARNING
    aug.freeze("test")
    sp, dn = ["r1", "r2"], ["d"]
    for scenario in (servo_test(sp, dn, seed=101), regulatory_test(sp, dn, seed=101)):
        steps = int(scenario.duration / DT)
        pi = simulate(FOPDTMatrix(wood_berry_channels(), DT), wood_berry_loops(DT).controller(), scenario, steps)
        aug.mark_discontinuity()
        aug.bpp.reset()
        nn = simulate(FOPDTMatrix(wood_berry_channels(), DT), wood_berry_loops(DT).controller(aug), scenario, steps)
        ratio = nn.ise / pi.ise
        assert np.all(ratio < 0.9), (scenario.name, ratio)


def test_pi_baseline_matches_the_reference_servo_ise() -> None:
    base = np.array(pi_baseline(PlantOptions(), wood_berry_loops(60.0), dt=60.0, duration=200 * MIN))
    assert base.shape == (2, 3)
    # the project's reference numbers for PI alone, unit step on r1, 200 min
    assert base[0, 0] == pytest.approx(4.4738, abs=1e-3) and base[1, 0] == pytest.approx(5.3056, abs=1e-3)


def _feed(sup: Supervisor, blocks: int, e: float, step_every: int = 10) -> list:
    out = []
    n = sup.block * blocks
    for k in range(n):
        r = np.array([1.0 if (k // step_every) % 2 else 0.0, 0.0])
        y = r - e * np.array([1.0, 1.0])
        j = sup.observe(r, y, np.zeros(1), np.zeros(2), np.full(2, 0.2))
        if j.verdict is not Verdict.NONE:
            out.append(j)
    return out


def test_supervisor_flags_degradation_then_freezes() -> None:
    cfg = SupervisorConfig(
        window="60 min", check_every="20 min", baseline=[[0.1, 0, 0], [0.1, 0, 0]], calibrate=False, max_rollbacks=2
    )
    sup = Supervisor(cfg, 2, 1, 60.0)
    good = _feed(sup, 3, e=0.05)  # ISE far below the reference
    assert good and all(j.verdict is Verdict.GOOD for j in good)
    bad = _feed(sup, 6, e=1.0)
    assert [j.verdict for j in bad] == [Verdict.DEGRADED, Verdict.FREEZE]
    assert "worse than PI reference" in bad[0].reason


def test_supervisor_sees_saturation_without_baseline() -> None:
    sup = Supervisor(SupervisorConfig(window="30 min", check_every="10 min"), 2, 1, 60.0)
    verdicts = []
    for _ in range(30):
        j = sup.observe(np.zeros(2), np.zeros(2), np.zeros(1), np.array([0.2, 0.0]), np.full(2, 0.2))
        verdicts.append(j.verdict)
    assert Verdict.DEGRADED in verdicts


def test_supervisor_rolls_back_corrupted_weights_in_closed_loop(caplog: pytest.LogCaptureFixture) -> None:
    """Weights blown up mid-run make control worse; the supervisor restores the last good set."""
    base = pi_baseline(PlantOptions(), wood_berry_loops(DT), dt=DT)
    cfg = NeuralConfig(supervisor=SupervisorConfig(baseline=base, window="300 min", check_every="60 min"))
    result = train(PlantOptions(), wood_berry_loops(DT), cfg, 6, dt=DT)
    aug = result.augment
    assert aug is not None
    good = aug.good_w2.copy()
    aug.net.w2 *= 40.0
    aug.net.w1 *= 3.0
    with caplog.at_level(logging.WARNING, logger="edge.neural"):
        train(result.plant, wood_berry_loops(DT), cfg, 2, dt=DT, augment=aug, shadow=False)
    assert aug.rollbacks >= 1
    assert any("rolled back" in r.getMessage() or "freezing" in r.getMessage() for r in caplog.records)
    assert np.abs(aug.net.w2).max() <= max(np.abs(good).max(), cfg.weight_max) + 1e-12


def test_config_presets_and_errors() -> None:
    from edge.neural import NeuralController

    paper = NeuralConfig.preset_config("lee-park-2000")
    assert (paper.hidden, paper.alpha, paper.beta, paper.eta, paper.scheme) == (10, 0.2, 10.0, 0.4, "literal")
    assert NeuralConfig.preset_config("lee-park-2000", eta=0.1).eta == 0.1
    assert NeuralConfig().scheme == "safe"
    ff2 = NeuralConfig.preset_config("lee-park-2000-ff2")
    ff2_net = NeuralController(ff2, 2, 1, 60.0)
    assert ff2_net.bpp.n_inputs == 12 * 5 and ff2_net._delay == 1  # [r1 r2 d dr1 dr2] x 12 lags; one sample
    assert ff2.lag_offsets(60.0) == [0, 1, 2, 3, 4, 5, 6, 9, 12, 15, 18, 21]  # in eta_periods of 3 min
    assert ff2.lag_offsets(180.0) == [0, 1, 2, 3, 4, 5, 6, 7]
    assert ff2.model_copy(update={"eta_period": 30.0}).lag_offsets(10.0) == [0, 1, 2, 3, 4, 5, 6, 9, 12, 15, 18, 21]
    with pytest.raises(ValidationError, match="alpha"):
        NeuralConfig(alpha=[0.2, -0.1])
    with pytest.raises(ValidationError, match="Extra inputs"):
        NeuralConfig.model_validate({"hiden": 10})
    with pytest.raises(ValidationError, match="duration needs a unit"):
        NeuralConfig.model_validate({"eta_period": 3})
    with pytest.raises(ValidationError):
        NeuralConfig.model_validate({"preset": "nope"})
    with pytest.raises(ValueError, match="one value or 2 values"):
        from edge.neural import NeuralController

        NeuralController(NeuralConfig(alpha=[0.2, 0.2, 0.2]), 2, 1, 60.0)


def test_train_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="cycles"):
        train(PlantOptions(), wood_berry_loops(DT), NeuralConfig(), -1, dt=DT)
    with pytest.raises(ValueError, match="sample period"):
        train(PlantOptions(), wood_berry_loops(DT), NeuralConfig(), 1)
    with pytest.raises(ValueError, match="PI loops run at 60 s but the plant at 180 s"):
        train(PlantOptions(), wood_berry_loops(60.0), NeuralConfig(), 1, dt=DT)
    plant = FOPDTMatrix(wood_berry_channels(), DT)
    kept = copy.deepcopy(plant._x)
    train(plant, wood_berry_loops(DT), NeuralConfig(), 1)
    assert np.array_equal(plant._x, kept)  # the caller's plant is not advanced


def test_train_gives_the_supervisor_a_simulator_baseline_unless_configured() -> None:
    loops = wood_berry_loops(DT)
    result = train(PlantOptions(), loops, NeuralConfig(), 1, dt=DT, shadow=False)
    sup = result.augment.supervisor if result.augment is not None else None
    assert sup is not None and sup.baseline is not None and sup.baseline_source == "simulator"
    assert np.allclose(sup.baseline, pi_baseline(PlantOptions(), loops, dt=DT))
    mine = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    kept = train(
        PlantOptions(), loops, NeuralConfig(supervisor=SupervisorConfig(baseline=mine)), 1, dt=DT, shadow=False
    ).augment
    assert kept is not None and kept.supervisor is not None
    assert np.array_equal(kept.supervisor.baseline, np.array(mine)) and kept.supervisor.baseline_source == "config"


def test_training_learns_whatever_initial_state_edge_run_starts_in() -> None:
    """``initial_state: frozen`` (how a YAML asks `edge run` to start) must not make `edge train`
    train nothing: a network that train builds itself learns; one handed in keeps its state
    (the adaptation benchmark runs frozen copies through train on purpose)."""
    loops = wood_berry_loops(60.0)
    cfg = NeuralConfig.preset_config("lee-park-2000-ff2", initial_state="frozen")
    built = train(PlantOptions(), loops, cfg, 2, dt=60.0)
    assert built.augment is not None
    assert built.augment.state is NeuralState.LEARNING and built.augment.updates > 0
    handed = copy.deepcopy(built.augment)
    handed.freeze("test")
    before = handed.updates
    again = train(PlantOptions(), loops, cfg, 1, dt=60.0, augment=handed)
    assert again.augment is handed and handed.state is NeuralState.FROZEN and handed.updates == before
