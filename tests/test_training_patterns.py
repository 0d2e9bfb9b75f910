"""Training on more than one pattern (``train(pattern_every=K)``, ``edge train --pattern-every``,
``neural.training_pattern_every``): which patterns run, that the PI-only shadow runs the same
ones, that what commissioning records from a pattern is unchanged, and the option's errors."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import yaml

from edge.errors import ConfigError, ScenarioError
from edge.neural import NeuralConfig
from edge.training import pi_action_energy, pi_u_span, train, wood_berry_loops
from sim.closed_loop import simulate
from sim.plant_config import PlantOptions
from sim.scenarios import Scenario, training_pattern

DT = 180.0  # the paper's 3-minute period keeps these short
SP, D = ["r_y1", "r_y2"], ["d"]
ROOT = Path(__file__).resolve().parents[1]


def _levels(sc: Scenario) -> np.ndarray:
    return np.concatenate([np.ravel(sc.setpoint_values), np.ravel(sc.disturbance_values)])


def test_pattern_index_zero_is_the_seeds_own_and_the_others_are_new() -> None:
    own = training_pattern(SP, D, seed=1, dt=DT)
    assert np.array_equal(_levels(training_pattern(SP, D, seed=1, index=0, dt=DT)), _levels(own))
    again = training_pattern(SP, D, seed=1, index=3, dt=DT)
    assert np.array_equal(_levels(again), _levels(training_pattern(SP, D, seed=1, index=3, dt=DT)))
    assert again.name == "training-seed1.3"
    # index >= 1: no integer seed's pattern (the training, adaptation and test streams), nor another base's
    others = [_levels(training_pattern(SP, D, seed=s, dt=DT)) for s in range(0, 50)]
    others.append(_levels(training_pattern(SP, D, seed=0, index=3, dt=DT)))
    for k in range(1, 6):
        lv = _levels(training_pattern(SP, D, seed=1, index=k, dt=DT))
        assert not any(len(o) == len(lv) and np.array_equal(o, lv) for o in others)
    with pytest.raises(ScenarioError, match="index"):
        training_pattern(SP, D, seed=1, index=-1, dt=DT)


def test_training_runs_a_new_pattern_per_block_and_the_shadow_runs_it_too() -> None:
    plant, loops, cfg = PlantOptions(), wood_berry_loops(DT), NeuralConfig()
    seen: list[str] = []

    def patterns(block: int) -> Scenario:
        sc = training_pattern(SP, D, seed=0, index=block, dt=DT)
        seen.append(sc.name)
        return sc

    res = train(plant, loops, cfg, 5, dt=DT, pattern_every=2, patterns=patterns)
    assert [c.pattern for c in res.cycles] == [0, 0, 1, 1, 2]
    assert seen == ["training-seed0", "training-seed0.1", "training-seed0.2"]
    one = train(plant, loops, cfg, 3, dt=DT)  # the paper's: seed 0's pattern every cycle
    # block 0 is seed 0's own pattern: the first cycles are the one-pattern training's
    assert np.array_equal(res.cycles[0].ise, one.cycles[0].ise)
    assert np.array_equal(res.cycles[1].ise_pi, one.cycles[1].ise_pi)
    # the shadow ran pattern 1 from where its plant was: PI alone on the same two patterns back to back
    p, ctl = plant.build(DT), loops.controller()
    p.reset()
    for b in (0, 0, 1):
        ref = simulate(p, ctl, training_pattern(SP, D, seed=0, index=b, dt=DT), 300)
    assert np.allclose(res.cycles[2].ise_pi, ref.ise[:2], rtol=1e-12)
    assert not np.allclose(res.cycles[2].ise_pi, one.cycles[2].ise_pi, rtol=1e-3)
    # the default stream is the same as ``patterns`` above
    default = train(plant, loops, cfg, 3, dt=DT, pattern_every=2)
    assert np.array_equal(default.cycles[2].ise, res.cycles[2].ise)
    assert default.pattern is not None and default.pattern.name == "training-seed0"


def test_commissioning_data_come_from_every_pattern_trained_on() -> None:
    """The coupled credit's energies and the output bounds' U spans are recorded from the patterns
    the training runs (mean energy, median span); with one pattern, from that pattern as before."""
    plant, loops = PlantOptions(), wood_berry_loops(DT)
    cfg = NeuralConfig(credit="coupled", output_range="pattern")
    own = [training_pattern(SP, D, seed=1, index=k, dt=DT) for k in range(3)]
    energies = [pi_action_energy(plant.build(DT), loops, sc) for sc in own]
    spans = [pi_u_span(plant.build(DT), loops, sc) for sc in own]
    one = train(plant, loops, cfg, 1, dt=DT, seed=1).augment
    assert one is not None and one.credit_energy is not None and one.u_span is not None
    assert np.array_equal(one.credit_energy, energies[0]) and np.array_equal(one.u_span, spans[0])
    many = train(plant, loops, cfg, 3, dt=DT, seed=1, pattern_every=1).augment
    assert many is not None and many.credit_energy is not None and many.u_span is not None
    assert np.allclose(many.credit_energy, np.mean(energies, axis=0))
    assert np.allclose(many.u_span, np.median(spans, axis=0))
    assert not np.allclose(many.credit_energy, energies[0], rtol=1e-3)
    # three cycles in blocks of two: two patterns
    two = train(plant, loops, cfg, 3, dt=DT, seed=1, pattern_every=2).augment
    assert two is not None and np.allclose(two.credit_energy, np.mean(energies[:2], axis=0))  # type: ignore[arg-type]


def test_pattern_every_errors() -> None:
    plant, loops, cfg = PlantOptions(), wood_berry_loops(DT), NeuralConfig()
    with pytest.raises(ValueError, match="pattern_every"):
        train(plant, loops, cfg, 1, dt=DT, pattern_every=-1)
    with pytest.raises(ValueError, match="patterns"):
        train(plant, loops, cfg, 1, dt=DT, pattern_every=1, pattern=training_pattern(SP, D, dt=DT))


def _yaml(tmp_path: Path, every: object | None, cycles: object | None = None) -> Path:
    """config/woodberry-neural.yaml at 3 min with neural.training_pattern_every = ``every``
    (None: not set, although the shipped YAML sets it) and training_cycles = ``cycles``."""
    data = yaml.safe_load((ROOT / "config" / "woodberry-neural.yaml").read_text(encoding="utf-8"))
    data["sample_period"] = "3 min"
    data["neural"].pop("training_pattern_every", None)
    if every is not None:
        data["neural"]["training_pattern_every"] = every
    if cycles is not None:
        data["neural"]["training_cycles"] = cycles
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def _patterns_run(tmp_path: Path, path: Path, *extra: str, cycles: str | None = "3") -> list[str]:
    from edge.cli import main

    out = tmp_path / "out"
    args = [
        "train",
        str(path),
        *(["--cycles", cycles] if cycles else []),
        "--fresh",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main([*args, "--checkpoint", str(tmp_path / "w.npz"), *extra]) == 0
    with (out / "learning_curve.csv").open(encoding="utf-8") as fh:
        return [row["pattern"] for row in csv.DictReader(fh)]


def test_edge_train_pattern_every_flag_and_yaml_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _patterns_run(tmp_path, _yaml(tmp_path, None)) == ["0", "0", "0"]  # the paper's, by default
    assert _patterns_run(tmp_path, _yaml(tmp_path, 1)) == ["0", "1", "2"]  # the config's key
    assert "a new training pattern every 1 cycle(s)" in capsys.readouterr().out
    assert _patterns_run(tmp_path, _yaml(tmp_path, 1), "--pattern-every", "0") == ["0", "0", "0"]  # the flag wins
    assert _patterns_run(tmp_path, _yaml(tmp_path, None), "--pattern-every", "2") == ["0", "0", "1"]


def test_training_pattern_every_bad_values_name_the_key(tmp_path: Path) -> None:
    from edge.cli import main
    from edge.config import load_config

    for bad in (-1, "often"):
        with pytest.raises(ConfigError, match=r"c\.yaml:\d+: neural\.training_pattern_every"):
            load_config(_yaml(tmp_path, bad))
    with pytest.raises(SystemExit):
        main(["train", str(_yaml(tmp_path, None)), "--pattern-every", "-1"])


def test_edge_train_cycles_from_the_yaml_unless_the_flag_says(tmp_path: Path) -> None:
    from edge.config import load_config

    assert len(_patterns_run(tmp_path, _yaml(tmp_path, 1, cycles=2), cycles=None)) == 2  # the config's key
    assert len(_patterns_run(tmp_path, _yaml(tmp_path, 1, cycles=2), cycles="3")) == 3  # the flag wins
    assert load_config(_yaml(tmp_path, None)).neural_runtime().training_cycles == 110  # the paper's by default
    for bad in (0, "many"):
        with pytest.raises(ConfigError, match=r"c\.yaml:\d+: neural\.training_cycles"):
            load_config(_yaml(tmp_path, None, cycles=bad))
