"""Every neural preset fits any N x M unit from YAML, and validate builds the network as run does."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from edge.clock import SimClock
from edge.config import driver_options, parse_config
from edge.errors import ConfigError
from edge.neural.config import PRESETS
from edge.runtime import ControlApp
from edge.training import PILoops, train
from sim.closed_loop import simulate
from sim.scenarios import training_pattern

DT = 60.0


def _unit(n: int, m: int, neural: dict[str, Any]) -> dict[str, Any]:
    """A simulated unit with n loops (y_i <- u_i, diagonal-dominant FOPDT) and m measured disturbances."""
    outs = [f"y{i + 1}" for i in range(n)]
    mvs = [f"u{i + 1}" for i in range(n)]
    dists = [f"d{j + 1}" for j in range(m)]
    channels = [
        [{"gain": 2.0 if i == k else 0.3, "tau": f"{5 + 2 * i} min", "delay": f"{1 + i} min"} for k in range(n)]
        + [{"gain": 0.8, "tau": "8 min", "delay": "2 min"} for _ in range(m)]
        for i in range(n)
    ]
    tags: dict[str, Any] = {}
    for i in range(n):
        tags[outs[i]] = {"driver": "plant", "address": outs[i]}
        tags[f"r{i + 1}"] = {"driver": "plant", "address": f"r{i + 1}"}
        tags[f"r{i + 1}_next"] = {"driver": "plant", "address": f"r{i + 1}.next"}
        tags[mvs[i]] = {"driver": "plant", "address": mvs[i], "writable": True, "limits": [-2, 2]}
    for name in dists:
        tags[name] = {"driver": "plant", "address": name}
    plant = {"model": None, "outputs": outs, "manipulated": mvs, "disturbances": dists, "channels": channels}
    return {
        "sample_period": "1 min",
        "drivers": {"plant": {"type": "simulator", "options": {"plant": plant, "scenario": "training:1"}}},
        "tags": tags,
        "loops": [
            {"name": f"loop{i + 1}", "pv": outs[i], "sp": f"r{i + 1}", "sp_next": f"r{i + 1}_next", "out": mvs[i]}
            | {"kc": 0.3, "ti": f"{5 + 2 * i} min"}
            for i in range(n)
        ],
        "disturbances": dists,
        "neural": neural,
    }


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize(("n", "m"), [(3, 3), (1, 1)])
def test_every_preset_validates_and_runs_on_any_unit(preset: str, n: int, m: int) -> None:
    cfg = parse_config(_unit(n, m, {"preset": preset}), source=f"unit{n}x{m}.yaml")
    ctl = ControlApp(cfg, SimClock(), {}).controller  # what `edge run` builds, network included
    for i in range(n):  # these frames carry no readback: started as from a plant holding initial_output
        ctl.release(i)
    aug = ctl.neural
    assert aug is not None and aug.n_loops == n and aug.n_disturbances == m
    plant_opts = driver_options(cfg)["plant"].plant
    pattern = training_pattern([f"r{i + 1}" for i in range(n)], [f"d{j + 1}" for j in range(m)], seed=2, dt=DT)
    traj = simulate(plant_opts.build(DT), ctl, pattern, 120)
    assert traj.network_on[1:].all() and np.all(np.isfinite(traj.u)) and np.abs(traj.un).max() > 0
    assert aug.state.value == "LEARNING" and aug.updates > 100  # it acted and learnt every sample
    # and `edge train`'s path on the same unit: one short cycle
    short = training_pattern(
        [f"r_{o}" for o in plant_opts.signal_names()[0]], plant_opts.signal_names()[2], seed=1, dt=DT, duration=90 * DT
    )
    result = train(plant_opts, PILoops.from_config(cfg), cfg.neural_network(), 1, dt=DT, pattern=short)
    assert result.ise.shape == (1, n) and np.all(np.isfinite(result.ise))


def test_no_disturbance_unit_runs_the_feed_forward_preset() -> None:
    cfg = parse_config(_unit(2, 0, {"preset": "lee-park-2000-ff2"}))
    aug = ControlApp(cfg, SimClock(), {}).controller.neural
    assert aug is not None and aug.bpp.n_inputs == 12 * 4  # [r1 r2 dr1 dr2] x 12 lags, no d


def _errors(n: int, m: int, neural: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as info:
        parse_config(_unit(n, m, neural), source="unit.yaml")
    return str(info.value)


def test_learn_delay_per_loop_must_match_the_loops() -> None:
    text = _errors(2, 1, {"preset": "lee-park-2000-ff2", "learn_delay": ["1 min", "2 min", "3 min"]})
    assert "unit.yaml: neural.learn_delay: learn_delay needs one duration or 2 (one per loop), got 3" in text
    assert "Traceback" not in text
    # one per loop is fine, and so is one for all
    parse_config(_unit(3, 1, {"preset": "lee-park-2000-ff2", "learn_delay": ["1 min", "2 min", "3 min"]}))
    parse_config(_unit(3, 1, {"preset": "lee-park-2000-ff2", "learn_delay": "2 min"}))


@pytest.mark.parametrize(
    ("neural", "where"),
    [
        ({"alpha": [0.2, 0.2, 0.2]}, "neural.alpha: alpha needs one value or 2 values (one per loop), got 3"),
        ({"span": {"d": [1.0, 2.0]}}, "neural.span.d: span.d needs one value or 1 values (one per disturbance)"),
        ({"center": {"y": [0.0, 1.0, 2.0]}}, "neural.center.y: center.y needs one value or 2 values (one per loop)"),
    ],
)
def test_sizes_that_do_not_fit_the_unit_are_located_errors(neural: dict[str, Any], where: str) -> None:
    assert where in _errors(2, 1, neural)


def _write(tmp_path, data: dict[str, Any]):  # type: ignore[no-untyped-def]
    import yaml

    path = tmp_path / "unit.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize(("n", "m"), [(3, 3), (1, 1)])
def test_edge_validate_then_edge_run_a_few_samples(tmp_path, capsys, preset: str, n: int, m: int) -> None:  # type: ignore[no-untyped-def]
    import json

    from edge.cli import main

    path = _write(tmp_path, _unit(n, m, {"preset": preset}))
    assert main(["validate", str(path)]) == 0
    out = tmp_path / "run"
    assert main(["run", str(path), "--duration", "12 min", "--no-progress", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["samples"] == 12, summary
    assert "Traceback" not in capsys.readouterr().err


def test_edge_validate_reports_the_learn_delay_mismatch_with_its_line(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    from edge.cli import main

    path = _write(tmp_path, _unit(2, 1, {"preset": "lee-park-2000-ff2", "learn_delay": ["1 min", "2 min", "3 min"]}))
    line = next(i for i, text in enumerate(path.read_text().splitlines(), 1) if text.strip().startswith("learn_delay"))
    assert main(["validate", str(path)]) == 2
    assert main(["run", str(path), "--duration", "3 min", "--no-progress", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert f"unit.yaml:{line}: neural.learn_delay: learn_delay needs one duration or 2 (one per loop), got 3" in err
    assert "Traceback" not in err and "ValueError" not in err


def test_a_non_zero_learn_delay_never_rounds_to_zero_samples() -> None:
    """[1 min, 2 min] is [1, 2] samples at 1 min and [1, 1] at 3 min (not [0, 1]); 0 stays 0."""
    from edge.neural.config import NeuralConfig

    cfg = NeuralConfig.preset_config("lee-park-2000-ff2", learn_delay=["1 min", "2 min"])
    assert cfg.learn_delay_samples(2, 60.0) == [1, 2]
    assert cfg.learn_delay_samples(2, 180.0) == [1, 1]
    assert cfg.learn_delay_samples(2, 600.0) == [1, 1]
    assert NeuralConfig.preset_config("lee-park-2000-safe").learn_delay_samples(2, 180.0) == [0, 0]
