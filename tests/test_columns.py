"""The other columns in config/ (Ogunnaike-Ray 3x3, Vinante-Luyben 2x2): their models against
the quick checks written in the YAML, their published PI tunings in a closed-loop step test,
`edge train` on each, and a CI-sized smoke of the control-quality benchmark's evaluation."""

from __future__ import annotations

import importlib.util
import math
import re
import sys
from collections.abc import Iterable
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from drivers.simulator import SimulatorOptions
from edge.cli import main
from edge.config import AppConfig, driver_options, load_config
from edge.training import PILoops
from sim.closed_loop import simulate
from sim.plant_config import PlantOptions
from sim.scenarios import servo_step

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = ["ogunnaike-ray", "vinante-luyben"]


def _column(name: str) -> tuple[AppConfig, PlantOptions]:
    cfg = load_config(str(ROOT / "config" / f"{name}-neural.yaml"))
    plant = next(o for o in driver_options(cfg).values() if isinstance(o, SimulatorOptions)).plant
    return cfg, plant


@pytest.mark.parametrize(
    ("name", "inp", "out", "expected"),
    [
        ("ogunnaike-ray", 0, 0, 0.66 * (1 - math.exp(-7.4 / 6.7))),
        # 0.87 (11.61 s + 1) e^{-s} / ((3.89 s + 1)(18.8 s + 1)): partial fractions at t - 1 = 9 min
        (
            "ogunnaike-ray",
            2,
            2,
            0.87
            * (
                1
                + (11.61 - 3.89) / (3.89 - 18.8) * math.exp(-9 / 3.89)
                + (11.61 - 18.8) / (18.8 - 3.89) * math.exp(-9 / 18.8)
            ),
        ),
        ("vinante-luyben", 0, 0, -2.2 * (1 - math.exp(-9 / 7))),
    ],
)
def test_open_loop_quick_checks_of_the_yaml(name: str, inp: int, out: int, expected: float) -> None:
    """The numbers quoted in the YAML comments: a unit step, the output at 10 min."""
    cfg, options = _column(name)
    plant = options.build(cfg.sample_period)
    u = np.zeros(plant.n_inputs)
    u[inp] = 1.0
    for _ in range(10):
        y = plant.step(u)
    assert y[out] == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("name", COLUMNS)
def test_published_pi_tunings_settle_every_loop(name: str) -> None:
    """A small setpoint step on each loop in turn: the multi-loop PI of the YAML brings every
    output back to its setpoint (tunings transcribed, so checked here for stability)."""
    cfg, options = _column(name)
    loops = PILoops.from_config(cfg)
    n = len(cfg.loops)
    sp = [f"r{i}" for i in range(n)]
    dists = list(options.signal_names()[2])
    for i in range(n):
        plant = options.build(cfg.sample_period)
        traj = simulate(plant, loops.controller(), servo_step(sp, dists, loop=i, size=0.1, duration=900 * 60), 900)
        err = np.abs(traj.r - traj.y[:, :n])
        # the BLT tunings are detuned (slow, no oscillation): within 0.1 % of the step after 800 min
        assert err[-100:].max() < 1e-4, f"loop {i + 1} of {name} did not settle"
        assert err[-100:].max() < 0.1 * err[300:400].max() + 1e-12  # still converging, not a sustained oscillation
        assert np.abs(traj.u).max() < 19.0  # inside the configured output limits: not a saturated settle


@pytest.mark.parametrize("name", COLUMNS)
def test_edge_train_runs_on_each_column(name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(
        [
            "train",
            str(ROOT / "config" / f"{name}-neural.yaml"),
            "--cycles",
            "1",
            "--checkpoint",
            str(tmp_path / "w.npz"),
        ]
        + ["--out", str(tmp_path), "--no-progress"]
    )
    out = capsys.readouterr().out
    assert rc == 0 and (tmp_path / "w.npz").exists() and (tmp_path / "learning_curve.csv").exists()
    assert "final state LEARNING" in out
    if name == "ogunnaike-ray":
        # the YAML's simulator amplitudes (0.1 mole fraction on y1), not unit steps (about 100 x the ISE)
        pi_alone = float(re.search(r"ISE y1: .*\(PI alone ([0-9.]+),", out).group(1))  # type: ignore[union-attr]
        assert pi_alone < 1.0, out


def test_edge_train_rejects_a_wrong_amplitude_count(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(
        ["train", str(ROOT / "config" / "ogunnaike-ray-neural.yaml"), "--cycles", "1"]
        + ["--checkpoint", str(tmp_path / "w.npz"), "--no-progress", "--sp-amplitude", "0.1,0.1"]
    )
    err = capsys.readouterr().err
    assert rc != 0 and "one per signal" in err and "Traceback" not in err


def _benchmark() -> ModuleType:
    spec = importlib.util.spec_from_file_location("control_quality", ROOT / "benchmarks" / "control_quality.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["control_quality"] = module
    spec.loader.exec_module(module)
    return module


def test_benchmark_seed_sets_are_disjoint_and_the_test_set_is_large_enough() -> None:
    cq = _benchmark()
    sets = [
        {cq.TRAINING_SEED},
        set(cq.VALIDATION_SEEDS),
        set(cq.TEST_SEEDS),
        set(cq.SMOKE_SEEDS),
        set(cq.RETIRED_TEST_SEEDS),
    ]
    assert sum(len(s) for s in sets) == len(set().union(*sets))
    assert len(cq.TEST_SEEDS) >= 20
    assert cq.parse(["--quick"]).seeds == cq.SMOKE_SEEDS  # a smoke run never looks at the test set

    # the kinds draw from offset streams (servo 10000 + seed, regulatory 20000 + seed, mixed 30000 +
    # seed, sim.scenarios): no test scenario may share a random stream with a validation or smoke one
    def streams(seeds: Iterable[int]) -> set[int]:
        return {offset + s for s in seeds for offset in (10_000, 20_000, 30_000)}

    seen = streams(range(1, 41)) | streams(cq.SMOKE_SEEDS)  # validation incl. the extended 9-40
    assert not streams(cq.TEST_SEEDS) & seen


def test_benchmark_evaluation_smoke_on_a_column() -> None:
    """One smoke seed, servo only, on Vinante-Luyben: PI against itself is exactly 1, and the
    statistics are those of the per-seed ratios."""
    cq = _benchmark()
    case = cq.from_config("vinante-luyben")
    ratios, pi_ise, _ = cq.evaluate(case, {"pi again": lambda: case.loops.controller()}, cq.SMOKE_SEEDS[:1])
    assert list(ratios["pi again"]) == ["servo"]
    assert np.array_equal(ratios["pi again"]["servo"], np.ones((1, 2)))
    assert pi_ise["servo"].shape == (1, 2) and np.all(pi_ise["servo"] > 0)
    s = cq.stats(np.array([[0.5, 2.0], [1.5, 0.5]]))
    assert s["mean"].tolist() == [1.0, 1.25] and s["worst"].tolist() == [1.5, 2.0] and s["over1"] == 2


def test_pi_step_responses_are_those_of_the_test_steps_on_ogunnaike_ray() -> None:
    """The guard superposes the recorded PI-only step responses for steps of any size, so they
    must be the linear ones: a unit step of r1 drives u3 into its limit on this column (10 x the
    test steps), and recorded that way it predicted loop 3's error 50 x too large."""
    from edge.training import pi_baseline, pi_step_responses

    cfg, plant = _column("ogunnaike-ray")
    loops = PILoops.from_config(cfg)
    p = plant.build(cfg.sample_period)
    h = pi_step_responses(p, loops, duration=300 * 60.0)
    size = 0.1  # a test-sized step of r1: the PI stays inside its output limits
    p.reset()
    sp, d = list(p.output_names[:3]), list(p.input_names[3:])
    traj = simulate(p, loops.controller(), servo_step(sp, d, loop=0, size=size, duration=300 * 60.0), h.shape[2])
    assert np.abs(traj.u).max() < 20.0
    np.testing.assert_allclose(h[:, 0, :] * size, (traj.r - traj.y)[:, :3].T, atol=1e-9)
    # the supervisor's reference per unit step squared is the same linear one
    ise = np.array(pi_baseline(p, loops))[:, 0]
    np.testing.assert_allclose(ise * size**2, traj.ise[:3], rtol=1e-6)
