"""Checkpoints: atomic round trip; incompatible, truncated or corrupt files never crash."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from edge.controller import NeuralInputs
from edge.errors import CheckpointError
from edge.neural import NeuralConfig, NeuralController, load_checkpoint, save_checkpoint
from edge.neural.checkpoint import read_checkpoint, trained_patterns


def _inputs(k: int, un: np.ndarray) -> NeuralInputs:
    s = np.sin(0.2 * k)
    return NeuralInputs(
        y=np.array([s, -s]),
        r=np.array([1.0, 0.0]),
        r_next=np.array([1.0, 0.0]),
        d=np.array([0.2 * s]),
        u_prev=np.array([0.1 * s, 0.0]),
        up_prev=np.array([0.05 * s, 0.01]),
        ud_prev=np.zeros(2),
        un_prev=un,
        inputs_good=True,
        all_auto=True,
    )


def _trained(cfg: NeuralConfig | None = None, n: int = 30) -> NeuralController:
    aug = NeuralController(cfg or NeuralConfig(), 2, 1, 60.0)
    un = np.zeros(2)
    for k in range(n):
        un = aug.step(_inputs(k, un))
    return aug


def test_round_trip_restores_weights_and_supervisor_not_the_input_history(tmp_path: Path) -> None:
    aug = _trained()
    path = tmp_path / "net.npz"
    save_checkpoint(path, aug)
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file was renamed, not left behind
    fresh = NeuralController(NeuralConfig(), 2, 1, 60.0)
    assert not np.array_equal(fresh.net.w1, aug.net.w1)
    assert load_checkpoint(path, fresh)
    assert np.array_equal(fresh.net.w1, aug.net.w1) and np.array_equal(fresh.net.w2, aug.net.w2)
    assert np.array_equal(fresh.good_w2, aug.good_w2)
    assert aug.bpp.filled and not fresh.bpp.filled  # the first sample is a plant at rest at its measurement
    assert fresh.supervisor is not None and aug.supervisor is not None
    assert np.array_equal(fresh.supervisor.ise_blocks, aug.supervisor.ise_blocks)
    assert fresh.updates == aug.updates
    # both act identically from a new start (the loaded one does not learn from a stale sample first)
    aug.mark_discontinuity()
    aug.reset_history()
    a = aug.step(_inputs(99, np.zeros(2)))
    b = fresh.step(_inputs(99, np.zeros(2)))
    assert a is not None and b is not None and np.array_equal(a, b)


def test_save_replaces_atomically_and_reports_unwritable(tmp_path: Path) -> None:
    aug = _trained()
    path = tmp_path / "net.npz"
    save_checkpoint(path, aug)
    aug.net.w2 += 0.01
    save_checkpoint(path, aug)
    _, arrays = read_checkpoint(path)
    assert np.array_equal(arrays["w2"], aug.net.w2)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(CheckpointError, match="cannot write checkpoint"):
        save_checkpoint(blocker / "sub" / "net.npz", aug)


def _assert_fresh_start(
    path: Path, caplog: pytest.LogCaptureFixture, match: str, cfg: NeuralConfig | None = None
) -> None:
    target = NeuralController(cfg or NeuralConfig(), 2, 1, 60.0)
    before = target.net.get_weights()
    with caplog.at_level(logging.WARNING, logger="edge.neural"):
        assert load_checkpoint(path, target) is False
    assert any(match in r.getMessage() and "fresh weights" in r.getMessage() for r in caplog.records), [
        r.getMessage() for r in caplog.records
    ]
    after = target.net.get_weights()
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])


def test_incompatible_checkpoint_is_refused(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "net.npz"
    save_checkpoint(path, _trained(NeuralConfig(hidden=6)))
    _assert_fresh_start(path, caplog, "another configuration")


def test_other_sample_period_is_incompatible(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    aug = NeuralController(NeuralConfig(), 2, 1, 180.0)
    path = tmp_path / "net.npz"
    save_checkpoint(path, aug)
    _assert_fresh_start(path, caplog, "another configuration")


def test_truncated_checkpoint_is_refused(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "net.npz"
    save_checkpoint(path, _trained())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    _assert_fresh_start(path, caplog, "unreadable or truncated")


def test_garbage_checkpoint_is_refused(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "net.npz"
    path.write_bytes(b"not a checkpoint at all" * 10)
    _assert_fresh_start(path, caplog, "unreadable or truncated")


def test_foreign_npz_is_refused(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "net.npz"
    np.savez(path, w1=np.zeros(3))
    _assert_fresh_start(path, caplog, "no valid meta record")


def test_non_finite_weights_in_checkpoint_are_refused(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    aug = _trained()
    aug.net.w1[0, 0] = np.inf
    path = tmp_path / "net.npz"
    save_checkpoint(path, aug)
    _assert_fresh_start(path, caplog, "non-finite")


def test_missing_checkpoint_is_a_fresh_start(tmp_path: Path) -> None:
    assert load_checkpoint(tmp_path / "none.npz", NeuralController(NeuralConfig(), 2, 1, 60.0)) is False


def test_fingerprint_ignores_learning_rate_but_not_structure() -> None:
    base = NeuralConfig().fingerprint(2, 1, 60.0)
    assert NeuralConfig(eta=0.01).fingerprint(2, 1, 60.0) == base
    assert NeuralConfig(hidden=11).fingerprint(2, 1, 60.0) != base
    assert NeuralConfig(alpha=0.3).fingerprint(2, 1, 60.0) != base
    assert NeuralConfig().fingerprint(2, 2, 60.0) != base


_BASE = [[1.5, 0.5, 0.2], [0.3, 2.0, 0.4]]


def test_baseline_travels_in_the_checkpoint_when_the_config_has_none(tmp_path: Path) -> None:
    aug = _trained()
    assert aug.supervisor is not None and aug.supervisor.baseline is None
    aug.supervisor.set_baseline(_BASE, "simulator")
    path = tmp_path / "net.npz"
    save_checkpoint(path, aug)
    meta, _ = read_checkpoint(path)
    assert meta["baseline"] == _BASE and meta["baseline_source"] == "simulator"
    fresh = NeuralController(NeuralConfig(), 2, 1, 60.0)
    assert load_checkpoint(path, fresh)
    assert fresh.supervisor is not None and fresh.supervisor.baseline is not None
    assert np.array_equal(fresh.supervisor.baseline, np.array(_BASE))
    assert fresh.supervisor.baseline_source == "checkpoint"


def test_config_baseline_wins_over_the_checkpoint(tmp_path: Path) -> None:
    aug = _trained()
    assert aug.supervisor is not None
    aug.supervisor.set_baseline(_BASE, "simulator")
    path = tmp_path / "net.npz"
    save_checkpoint(path, aug)
    mine = [[9.0, 9.0, 9.0], [8.0, 8.0, 8.0]]
    fresh = NeuralController(NeuralConfig.preset_config(supervisor={"baseline": mine}), 2, 1, 60.0)
    assert load_checkpoint(path, fresh)
    assert fresh.supervisor is not None and fresh.supervisor.baseline is not None
    assert np.array_equal(fresh.supervisor.baseline, np.array(mine))
    assert fresh.supervisor.baseline_source == "config"


def test_checkpoint_without_or_with_invalid_baseline_still_loads(tmp_path: Path, caplog) -> None:
    aug = _trained()
    path = tmp_path / "net.npz"
    save_checkpoint(path, aug)  # no baseline anywhere
    assert "baseline" not in read_checkpoint(path)[0]
    fresh = NeuralController(NeuralConfig(), 2, 1, 60.0)
    assert load_checkpoint(path, fresh)
    assert fresh.supervisor is not None and fresh.supervisor.baseline is None
    assert np.array_equal(fresh.net.w1, aug.net.w1)
    # a baseline of the wrong shape is ignored with a warning; the weights still load
    assert aug.supervisor is not None
    aug.supervisor.set_baseline(_BASE, "simulator")
    aug.supervisor.baseline = np.ones((3, 3))  # as a foreign or edited file would have it
    save_checkpoint(path, aug)
    fresh = NeuralController(NeuralConfig(), 2, 1, 60.0)
    with caplog.at_level(logging.WARNING, logger="edge.neural"):
        assert load_checkpoint(path, fresh)
    assert fresh.supervisor is not None and fresh.supervisor.baseline is None
    assert "PI reference ignored" in caplog.text


def test_supervisor_strikes_of_any_count_round_trip(tmp_path: Path) -> None:
    aug = _trained()
    assert aug.supervisor is not None
    aug.supervisor.strikes = [3, 7]  # rollbacks recorded: the fresh controller has none
    path = tmp_path / "net.npz"
    save_checkpoint(path, aug)
    fresh = NeuralController(NeuralConfig(), 2, 1, 60.0)
    assert load_checkpoint(path, fresh)
    assert fresh.supervisor is not None and fresh.supervisor.strikes == [3, 7]


def _rewrite_meta(path: Path, **meta_changes: object) -> None:
    """The checkpoint at ``path`` with its meta record changed (a value of None: the key removed),
    as an older build or an edited file would have it."""
    meta, arrays = read_checkpoint(path)
    for key, value in meta_changes.items():
        if value is None:
            meta.pop(key, None)
        else:
            meta[key] = value
    np.savez(path, meta=np.array(json.dumps(meta)), **arrays)  # type: ignore[arg-type]


def test_trained_patterns_round_trip_and_older_or_invalid_records(tmp_path: Path, caplog) -> None:
    """`edge train`'s count of pattern blocks trained on, per seed, travels in the meta record;
    a checkpoint older than it loads as none trained on; an invalid one is ignored with a warning
    (the weights load: only edge train's next pattern depends on it) and is a CheckpointError
    for ``trained_patterns``, which edge train reads."""
    aug = _trained()
    aug.trained_patterns = {1: 12, 7: 3}
    path = tmp_path / "net.npz"
    save_checkpoint(path, aug)
    assert read_checkpoint(path)[0]["trained_patterns"] == {"1": 12, "7": 3}
    fresh = NeuralController(NeuralConfig(), 2, 1, 60.0)
    assert load_checkpoint(path, fresh) and fresh.trained_patterns == {1: 12, 7: 3}
    _rewrite_meta(path, trained_patterns=None)  # a checkpoint from before the record
    assert "trained_patterns" not in read_checkpoint(path)[0]
    fresh = NeuralController(NeuralConfig(), 2, 1, 60.0)
    fresh.trained_patterns = {1: 5}
    assert load_checkpoint(path, fresh) and fresh.trained_patterns == {}
    assert trained_patterns(read_checkpoint(path)[0]) == {}
    for bad in ("lots", [3], {"1": -2}, {"1": 2.5}, {"1": True}, {"one": 2}, {" 1": 2}, {"1": "2"}):
        _rewrite_meta(path, trained_patterns=bad)
        fresh = NeuralController(NeuralConfig(), 2, 1, 60.0)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="edge.neural"):
            assert load_checkpoint(path, fresh)
        assert np.array_equal(fresh.net.w1, aug.net.w1) and fresh.trained_patterns == {}
        assert "trained_patterns" in caplog.text and "weights load" in caplog.text, bad
        with pytest.raises(CheckpointError, match=r"net\.npz: trained_patterns .* \(whole numbers >= 0\)"):
            trained_patterns(read_checkpoint(path)[0], path)
