"""The fourth round's servo options: the gain on the announced setpoint change (``dr_scale``)
and the time unit of the lag ages (``lag_unit``), from YAML to the network's inputs."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from edge.config import parse_config
from edge.errors import ConfigError
from edge.neural.augment import NeuralController
from edge.neural.bpp import BPP
from edge.neural.config import NeuralConfig
from tests.test_neural_presets import _unit

FF2 = "lee-park-2000-ff2"


def _dr_columns(aug: NeuralController) -> np.ndarray:
    """The dr inputs of every lag after one announced unit step on loop 1 (rows: lags)."""
    n = aug.n_loops
    x = aug.bpp.push(np.zeros(n), np.zeros(n), np.zeros(n), np.array([1.0] + [0.0] * (n - 1)), np.zeros(1))
    cols = [i for i, g in enumerate(aug.bpp.column_groups()) if g == "dr"]
    return x[cols].reshape(aug.bpp.lags, n)


def test_bpp_dr_gain_multiplies_only_the_announced_change() -> None:
    plain = BPP(2, 1, offsets=[0, 1, 3], groups=["r", "d", "dr"], span={"r": np.array([2.0, 2.0])})
    gained = BPP(2, 1, offsets=[0, 1, 3], groups=["r", "d", "dr"], span={"r": np.array([2.0, 2.0])}, dr_gain=3.0)
    args = (np.zeros(2), np.zeros(2), np.array([0.5, 0.0]), np.array([1.5, 0.0]), np.array([0.2]))
    a, b = plain.push(*args).copy(), gained.push(*args).copy()
    dr = [i for i, g in enumerate(plain.column_groups()) if g == "dr"]
    rest = [i for i in range(len(a)) if i not in dr]
    assert a[dr][0] == pytest.approx(0.5) and b[dr][0] == pytest.approx(1.5)  # (1.5 - 0.5) / span 2, x 3
    np.testing.assert_array_equal(a[rest], b[rest])  # levels and disturbances untouched
    with pytest.raises(ValueError, match="dr_gain"):
        BPP(2, 1, groups=["r", "dr"], dr_gain=0.0)


def test_dr_scale_period_is_sqrt_of_eta_period_over_dt_and_one_at_eta_period() -> None:
    cfg = NeuralConfig.preset_config(FF2)
    assert cfg.dr_scale == "period"
    assert cfg.dr_gain_at(60.0) == pytest.approx(math.sqrt(3.0))
    assert cfg.dr_gain_at(180.0) == 1.0
    assert NeuralConfig.preset_config(FF2, dr_scale=2.5).dr_gain_at(60.0) == 2.5
    # the network's dr inputs carry the gain; at the 3-min eta_period nothing changes
    at1 = _dr_columns(NeuralController(cfg, 2, 1, 60.0))
    old1 = _dr_columns(NeuralController(NeuralConfig.preset_config(FF2, dr_scale=1.0), 2, 1, 60.0))
    assert at1[0, 0] == pytest.approx(math.sqrt(3.0) * old1[0, 0]) and old1[0, 0] == pytest.approx(1.0)
    np.testing.assert_array_equal(
        _dr_columns(NeuralController(cfg, 2, 1, 180.0)),
        _dr_columns(NeuralController(NeuralConfig.preset_config(FF2, dr_scale=1.0), 2, 1, 180.0)),
    )


def test_dr_scale_enters_the_fingerprint_only_when_it_is_not_one() -> None:
    new, old = NeuralConfig.preset_config(FF2), NeuralConfig.preset_config(FF2, dr_scale=1.0)
    assert new.fingerprint(2, 1, 180.0) == old.fingerprint(2, 1, 180.0)  # 3-min checkpoints stay loadable
    assert new.fingerprint(2, 1, 60.0) != old.fingerprint(2, 1, 60.0)  # 1-min ones were trained on other inputs
    # the literal scheme has no dr gain at all
    lit = NeuralConfig.preset_config("lee-park-2000", signals=["r", "dr"], dr_scale=2.0)
    assert NeuralController(lit, 2, 1, 60.0).bpp.push(
        np.zeros(2), np.zeros(2), np.zeros(2), np.array([1.0, 0.0]), np.zeros(1)
    ).max() == pytest.approx(1.0)


def _ff2_unit(neural: dict[str, Any], dead_times: list[str] | None = None) -> dict[str, Any]:
    data = _unit(2, 1, {"preset": FF2, **neural})
    for loop, dead in zip(data["loops"], dead_times or []):
        loop["dead_time"] = dead
    return data


def test_lag_unit_dead_time_uses_the_largest_declared_loop_dead_time() -> None:
    ages = NeuralConfig.preset_config(FF2).lag_ages
    assert ages is not None
    cfg = parse_config(_ff2_unit({"lag_unit": "dead_time"}, ["1 min", "2 min"])).neural_network()
    assert cfg.lag_unit_seconds() == 120.0
    assert cfg.lag_offsets(60.0) == sorted({int(round(a * 2)) for a in ages})
    # Wood-Berry's loops (1 and 3 min) give the fixed rule's 3 min: the same lags
    wb = parse_config(_ff2_unit({"lag_unit": "dead_time"}, ["1 min", "3 min"])).neural_network()
    assert wb.lag_offsets(60.0) == NeuralConfig.preset_config(FF2).lag_offsets(60.0)
    # the preset's own rule: Vinante-Luyben's loops (1 and 0.35 min) give lags 0-7 min at 1 min
    assert NeuralConfig.preset_config(FF2).lag_unit == "dead_time"
    vl = parse_config(_ff2_unit({}, ["1 min", "0.35 min"])).neural_network()
    assert vl.lag_offsets(60.0) == list(range(8))
    assert vl.fingerprint(2, 1, 60.0) != NeuralConfig.preset_config(FF2, lag_unit="eta_period").fingerprint(2, 1, 60.0)
    # no dead time declared: eta_period; a duration is taken as given
    none = parse_config(_ff2_unit({"lag_unit": "dead_time"})).neural_network()
    assert none.lag_unit_seconds() == none.eta_period == 180.0
    assert NeuralConfig.preset_config(FF2, lag_unit="90 s").lag_offsets(60.0)[-1] == round(7 * 1.5)


@pytest.mark.parametrize(
    ("neural", "key"),
    [
        ({"lag_unit": "soon"}, "neural.lag_unit"),
        ({"lag_unit": "-1 min"}, "neural.lag_unit"),
        ({"dr_scale": 0}, "neural.dr_scale"),
        ({"dr_scale": "fast"}, "neural.dr_scale"),
    ],
)
def test_bad_lag_unit_or_dr_scale_is_a_located_error(neural: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(_ff2_unit(neural), source="unit.yaml")
    text = str(info.value)
    assert "unit.yaml" in text and key in text and "Traceback" not in text


def test_a_one_minute_checkpoint_of_the_old_ff2_is_refused_with_a_warning_and_a_three_minute_one_loads(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The 1-min network was trained on dr inputs sqrt(3) smaller: loading it would be wrong, so it
    is not loaded (fresh weights, the reason logged: retrain with `edge train`)."""
    from edge.neural.checkpoint import load_checkpoint, save_checkpoint

    for dt, loads in ((60.0, False), (180.0, True)):
        old = NeuralController(NeuralConfig.preset_config(FF2, dr_scale=1.0), 2, 1, dt)
        path = tmp_path / f"old-{dt:g}.npz"
        save_checkpoint(path, old)
        new = NeuralController(NeuralConfig.preset_config(FF2), 2, 1, dt)
        if loads:
            assert load_checkpoint(path, new, new.fingerprint)
            np.testing.assert_array_equal(new.net.w1, old.net.w1)
        else:
            caplog.clear()
            assert not load_checkpoint(path, new, new.fingerprint)
            assert "checkpoint was made for another configuration" in caplog.text
