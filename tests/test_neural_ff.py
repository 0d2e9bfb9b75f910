"""The fifth round's feed-forward path on the announced setpoint change (``ff_horizon``,
``ff_bound``, ``ff_rate``, ``ff_decay``; edge/neural/feedforward.py): linear in the step,
bounded on its own, taught by the same error as the network, rolled back and checkpointed
with it, off by default."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from edge.config import parse_config
from edge.controller import NeuralInputs
from edge.errors import ConfigError
from edge.neural.augment import NeuralController
from edge.neural.checkpoint import load_checkpoint, save_checkpoint
from edge.neural.config import NeuralConfig
from edge.neural.feedforward import FeedForward
from tests.test_neural_presets import _unit

FF2 = "lee-park-2000-ff2"
# credit by delay (no recorded responses needed), no leakage: every weight change is a learning step
PLAIN = {"credit": "delay", "learn_delay": "1 sample", "weight_decay": 0.0, "decay_by_signal": {}, "ff_decay": 0.0}


def _inputs(r: list[float], r_next: list[float], un_prev: np.ndarray, up_prev: float = 0.0) -> NeuralInputs:
    n = len(r)
    return NeuralInputs(
        y=np.zeros(n),
        r=np.array(r),
        r_next=np.array(r_next),
        d=np.zeros(1),
        u_prev=np.zeros(n),
        up_prev=np.full(n, up_prev),
        ud_prev=np.zeros(n),
        un_prev=np.asarray(un_prev, dtype=float),
        inputs_good=True,
        all_auto=True,
    )


def _controller(**extra: Any) -> NeuralController:
    aug = NeuralController(NeuralConfig.preset_config(FF2, **{**PLAIN, "ff_horizon": 1.0, **extra}), 2, 1, 60.0)
    aug.guard_suspended = True
    return aug


def test_the_path_is_linear_in_the_step_and_clipped_at_its_own_bound() -> None:
    ff = FeedForward(2, 3, np.array([0.5, 0.5]), np.array([1.0, 1.0]))
    ff.w[0, 2] = 0.2  # loop 1 answers loop 1's change of one sample ago
    ff.w[1, 1] = -0.3  # loop 2 answers loop 2's change now
    out = []
    for step in (1.0, 2.0, 4.0):
        ff.reset()
        ff.forward(ff.push(np.zeros(2), np.array([step, step])))
        first = ff.out.copy()
        ff.forward(ff.push(np.array([step, step]), np.array([step, step])))
        out.append((first, ff.out.copy()))
    np.testing.assert_allclose(out[0][0], [0.0, -0.3])
    np.testing.assert_allclose(out[1][0], [0.0, -0.5])  # -0.6 clipped at the bound 0.5
    np.testing.assert_allclose([o[1][0] for o in out], [0.2, 0.4, 0.5])  # proportional until the bound
    # the LMS step: W += eta * error phi^T, and nothing learned without an announced change
    ff.reset()
    phi = ff.push(np.zeros(2), np.array([2.0, 0.0])).copy()
    before = ff.w.copy()
    ff.descend(0.5, np.array([0.1, -0.2]), phi)
    np.testing.assert_allclose(ff.w - before, 0.5 * np.outer([0.1, -0.2], phi))
    ff.descend(0.5, np.array([1.0, 1.0]), np.zeros(6))
    np.testing.assert_allclose(ff.w - before, 0.5 * np.outer([0.1, -0.2], phi))


def test_the_output_is_the_networks_plus_the_paths_and_the_target_signal_excludes_both() -> None:
    """T - O = Up + Ud when Un + Uf was applied as computed: with no P or D action nothing is learned.
    (Without Uf in O the network would learn to take the path's output over as an error.)"""
    aug = _controller(ff_rate=0.0)
    assert aug.ff is not None and aug.ff.taps == 4  # 1 lag unit (3 min, no dead times declared) at 1 min
    aug.ff.w[:, 0] = [0.15, 0.05]  # both loops answer an announced change of loop 1 at once
    un = aug.step(_inputs([0.0, 0.0], [0.0, 0.0], np.zeros(2)))
    assert un is not None
    w1, w2 = aug.net.get_weights()
    applied = aug.step(_inputs([0.0, 0.0], [1.0, 0.0], un))  # the announcement
    assert applied is not None
    np.testing.assert_allclose(applied - aug.net.out, [0.15, 0.05])  # Uf beside the network's Un
    aug.step(_inputs([1.0, 0.0], [1.0, 0.0], applied))
    np.testing.assert_array_equal(aug.net.w1, w1)
    np.testing.assert_array_equal(aug.net.w2, w2)


def test_the_path_learns_from_the_credited_error_at_the_credited_taps() -> None:
    aug = _controller(ff_rate=2.0)
    assert aug.ff is not None
    un = aug.step(_inputs([0.0, 0.0], [0.0, 0.0], np.zeros(2)))
    assert un is not None
    un = aug.step(_inputs([0.0, 0.0], [1.0, 0.0], un))  # announced at k-1 ...
    assert un is not None
    un = aug.step(_inputs([1.0, 0.0], [1.0, 0.0], un, up_prev=0.05))  # ... P action of k-1: before the step
    assert un is not None
    assert not aug.ff.w.any()  # credited to the inputs one sample before the announcement: no change there
    aug.step(_inputs([1.0, 0.0], [1.0, 0.0], un, up_prev=0.05))  # credited to the announcement's sample
    eta = aug.eta_sample * 2.0 * aug.cfg.eta_period / 60.0  # ff_rate x eta per update at any period
    span = 1.0 / aug.ff.inv_span[0]
    expected = np.zeros_like(aug.ff.w)
    expected[:, 0] = eta * 0.05 / span  # tap 0 (age 0) of loop 1's change, both outputs
    np.testing.assert_allclose(aug.ff.w, expected)


def test_a_rollback_restores_the_paths_weights_with_the_networks() -> None:
    aug = _controller()
    assert aug.ff is not None
    aug.ff.w[...] = 0.7
    aug.net.w1[...] = 0.1
    aug._restore_good()  # what the supervisor and a non-finite output do
    assert not aug.ff.w.any()
    aug.ff.w[0, 0] = np.inf
    assert aug.step(_inputs([0.0, 0.0], [0.0, 0.0], np.zeros(2))) is not None  # idle taps: Uf is zero
    with np.errstate(invalid="ignore"):  # inf x a zero tap is NaN: what the check must catch
        out = aug.step(_inputs([0.0, 0.0], [0.0, 1.0], np.zeros(2)))  # the next announced change finds it
    assert out is None and aug.state.value == "OFF" and np.all(np.isfinite(aug.ff.w))


def test_the_checkpoint_carries_the_path_and_one_without_it_is_refused(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    aug = _controller()
    assert aug.ff is not None
    aug.ff.w[...] = np.arange(aug.ff.w.size, dtype=float).reshape(aug.ff.w.shape) / 100
    aug.ff.push(np.zeros(2), np.array([0.5, -0.5]))
    path = tmp_path / "ff.npz"
    save_checkpoint(path, aug)
    other = _controller()
    assert load_checkpoint(path, other)
    assert other.ff is not None
    np.testing.assert_array_equal(other.ff.w, aug.ff.w)
    assert np.any(aug.ff.hist) and not np.any(other.ff.hist)  # its taps start afresh, as the BPP's history
    # a checkpoint made without the path (the preset as shipped) is not loaded into one with it
    old_path = tmp_path / "old.npz"
    save_checkpoint(old_path, NeuralController(NeuralConfig.preset_config(FF2, **PLAIN), 2, 1, 60.0))
    caplog.clear()
    assert not load_checkpoint(old_path, _controller())
    assert "checkpoint was made for another configuration" in caplog.text


def test_the_path_is_off_by_default_and_leaves_the_fingerprint_alone() -> None:
    cfg = NeuralConfig.preset_config(FF2)
    assert cfg.ff_horizon == 0 and cfg.ff_taps(60.0) == 0
    assert NeuralController(cfg, 2, 1, 60.0).ff is None
    on = NeuralConfig.preset_config(FF2, ff_horizon=2.0)
    assert on.ff_taps(60.0) == 7 and on.ff_taps(180.0) == 3  # 6 min: one tap a sample, the current one too
    assert on.fingerprint(2, 1, 60.0) != cfg.fingerprint(2, 1, 60.0)
    assert NeuralConfig.preset_config("lee-park-2000", ff_horizon=2.0).ff_taps(60.0) == 0  # literal: none


@pytest.mark.parametrize(
    ("neural", "key"),
    [
        ({"ff_horizon": -1}, "neural.ff_horizon"),
        ({"ff_bound": 0}, "neural.ff_bound"),
        ({"ff_rate": -0.5}, "neural.ff_rate"),
        ({"ff_decay": 1.0}, "neural.ff_decay"),
    ],
)
def test_bad_feed_forward_settings_are_a_located_error(neural: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(_unit(2, 1, {"preset": FF2, **neural}), source="unit.yaml")
    text = str(info.value)
    assert "unit.yaml" in text and key in text and "Traceback" not in text
