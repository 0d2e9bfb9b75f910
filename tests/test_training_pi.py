"""`edge train` runs the PI of `edge run`: one configuration, one PI, every option included."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from edge.clock import SimClock
from edge.config import AppConfig, driver_options, parse_config
from edge.neural import NeuralConfig
from edge.pid import PID, Tunings
from edge.runtime import ControlApp
from edge.training import PILoops, train
from sim.closed_loop import simulate
from sim.scenarios import training_pattern

ROOT = Path(__file__).resolve().parents[1]
# every PI option set to a non-default value, on both loops
OPTIONS = [
    {
        "td": "1 min",
        "derivative_filter": 8.0,
        "setpoint_weight": 0.7,
        "tracking_time": "3 min",
        "rate_limit": "0.05 /min",
        "initial_output": 0.3,
        "out_limits": [-0.6, 0.6],
    },
    {
        "td": "0.5 min",
        "derivative_filter": 5.0,
        "setpoint_weight": 0.5,
        "tracking_time": "2 min",
        "rate_limit": "0.2 /min",
        "initial_output": -0.2,
        "anti_windup": False,
    },
]


def _config() -> AppConfig:
    data = yaml.safe_load((ROOT / "config" / "woodberry-neural.yaml").read_text(encoding="utf-8"))
    del data["neural"]  # PI alone (and no checkpoint file touched)
    for loop, extra in zip(data["loops"], OPTIONS):
        loop.update(extra)
    return parse_config(data, source="woodberry-neural+options")


def _run_path_controller(cfg: AppConfig):  # type: ignore[no-untyped-def]
    """The controller object `edge run` builds (no driver needed to construct it)."""
    ctl = ControlApp(cfg, SimClock(), {}).controller
    assert ctl.neural is None
    for i in range(len(ctl.pids)):  # started as edge run's plant would: it holds initial_output
        ctl.release(i)  # (these frames carry no readback; before the first update: the PID untouched)
    return ctl


def test_train_and_run_build_the_same_pi_from_one_config() -> None:
    cfg = _config()
    plant = driver_options(cfg)["plant"].plant.build(cfg.sample_period)
    pattern = training_pattern(["r_y1", "r_y2"], ["d"], seed=3, dt=cfg.sample_period)
    steps = 400
    run_ctl = _run_path_controller(cfg)
    train_ctl = PILoops.from_config(cfg).controller()
    a = simulate(copy.deepcopy(plant), run_ctl, pattern, steps)
    b = simulate(copy.deepcopy(plant), train_ctl, pattern, steps)
    for part in ("u", "up", "ui", "ud"):
        assert np.array_equal(getattr(a, part), getattr(b, part)), part
    # the options matter on this run: the PI the trainer used to build (tunings and limits only) differs
    old = PILoops(
        lambda: [
            PID(Tunings(lp.kc, lp.ti, lp.td), cfg.sample_period, out_min=lo, out_max=hi)
            for lp, (lo, hi) in ((lp, cfg.loop_out_limits(lp)) for lp in cfg.loops)
        ]
    )
    c = simulate(copy.deepcopy(plant), old.controller(), pattern, steps)
    assert np.abs(c.u - a.u).max() > 0.05
    assert a.u[0, 0] != 0.0 and np.abs(np.diff(a.u[:, 0])).max() <= 0.05 + 1e-12  # initial output, rate limit


def test_training_shadow_is_the_run_pi() -> None:
    """The PI-only ISE `edge train` reports per cycle is that of the PI `edge run` builds."""
    cfg = _config()
    plant_opts = driver_options(cfg)["plant"].plant
    pattern = training_pattern(["r_y1", "r_y2"], ["d"], seed=1, dt=cfg.sample_period, duration=300 * 60.0)
    result = train(
        plant_opts,
        PILoops.from_config(cfg),
        NeuralConfig(),
        1,
        dt=cfg.sample_period,
        pattern=pattern,
        baseline=False,
    )
    run_ctl = _run_path_controller(cfg)
    ref = simulate(plant_opts.build(cfg.sample_period), run_ctl, pattern, 300)
    assert np.array_equal(result.cycles[0].ise_pi, ref.ise[:2])


def test_edge_train_reports_the_pi_only_ise_of_the_run_pi(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """`edge train` itself (the CLI): its learning curve's PI-only column is the run PI's ISE."""
    import csv

    from edge.cli import main

    data = yaml.safe_load((ROOT / "config" / "woodberry-neural.yaml").read_text(encoding="utf-8"))
    for loop, extra in zip(data["loops"], OPTIONS):
        loop.update(extra)
    path = tmp_path / "options.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    ckpt, out = tmp_path / "w.npz", tmp_path / "train"
    args = ["train", str(path), "--cycles", "1", "--seed", "1", "--fresh", "--no-progress"]
    assert main([*args, "--checkpoint", str(ckpt), "--out", str(out)]) == 0
    with (out / "learning_curve.csv").open(encoding="utf-8") as fh:
        row = next(csv.DictReader(fh))
    cfg = _config()
    plant = driver_options(cfg)["plant"].plant.build(cfg.sample_period)
    pattern = training_pattern(["r_y1", "r_y2"], ["d"], seed=1, dt=cfg.sample_period)
    ref = simulate(plant, _run_path_controller(cfg), pattern, int(round(pattern.duration / cfg.sample_period)))
    assert float(row["ise_pi_y1"]) == pytest.approx(ref.ise[0], rel=1e-5)
    assert float(row["ise_pi_y2"]) == pytest.approx(ref.ise[1], rel=1e-5)
