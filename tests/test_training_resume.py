"""Continuing a training from its checkpoint continues its pattern stream (``train(first_block=N)``,
``edge train`` without ``--fresh``, the checkpoint's ``trained_patterns``): which patterns run,
that commissioning data are kept, older and invalid checkpoints, and ``--fresh``."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from edge.neural import NeuralConfig
from edge.neural.checkpoint import read_checkpoint
from edge.training import pi_action_energy, pi_u_span, train, wood_berry_loops
from sim.closed_loop import simulate
from sim.plant_config import PlantOptions
from sim.scenarios import Scenario, training_pattern

DT = 180.0  # the paper's 3-minute period keeps these short
SP, D = ["r_y1", "r_y2"], ["d"]
ROOT = Path(__file__).resolve().parents[1]


def test_two_trainings_continuing_run_the_patterns_of_one_longer_run() -> None:
    plant, loops, cfg = PlantOptions(), wood_berry_loops(DT), NeuralConfig()
    asked: list[int] = []

    def patterns(block: int) -> Scenario:
        asked.append(block)
        return training_pattern(SP, D, seed=1, index=block, dt=DT)

    whole = train(plant, loops, cfg, 4, dt=DT, seed=1, pattern_every=2)
    a = train(plant, loops, cfg, 2, dt=DT, seed=1, pattern_every=2, patterns=patterns)
    b = train(plant, loops, cfg, 2, dt=DT, seed=1, pattern_every=2, patterns=patterns, first_block=1, augment=a.augment)
    assert [c.pattern for c in a.cycles + b.cycles] == [c.pattern for c in whole.cycles] == [0, 0, 1, 1]
    assert asked == [0, 1]  # each call made only the patterns it runs
    assert b.pattern is not None and b.pattern.name == "training-seed1.1"
    # what ran is the pattern reported: the second call's PI-only shadow starts at rest, so its
    # first cycle is PI alone on pattern 1.1 from rest, not on 1.0
    p = plant.build(DT)
    p.reset()
    ref = simulate(p, loops.controller(), training_pattern(SP, D, seed=1, index=1, dt=DT), 300)
    assert np.allclose(b.cycles[0].ise_pi, ref.ise[:2], rtol=1e-12)
    assert not np.allclose(b.cycles[0].ise_pi, a.cycles[0].ise_pi, rtol=1e-3)
    # first_block 0 (the default) is the training of before, cycle for cycle
    assert np.array_equal(a.cycles[0].ise, whole.cycles[0].ise) and np.array_equal(a.cycles[1].ise, whole.cycles[1].ise)


def test_continuing_keeps_the_commissioning_data_a_fresh_start_records_its_own() -> None:
    """A network that carries the coupled credit's energies and the U spans (from its checkpoint)
    keeps them when training goes on at later blocks; one without records them from the blocks it runs."""
    plant, loops = PlantOptions(), wood_berry_loops(DT)
    cfg = NeuralConfig(credit="coupled", output_range="pattern")
    a = train(plant, loops, cfg, 1, dt=DT, seed=1, pattern_every=1).augment
    assert a is not None and a.credit_energy is not None and a.u_span is not None
    energy, span = a.credit_energy.copy(), a.u_span.copy()
    b = train(plant, loops, cfg, 2, dt=DT, seed=1, pattern_every=1, first_block=1, augment=a)
    assert [c.pattern for c in b.cycles] == [1, 2]
    assert np.array_equal(a.credit_energy, energy) and np.array_equal(a.u_span, span)
    fresh = train(plant, loops, cfg, 1, dt=DT, seed=1, pattern_every=1, first_block=1).augment
    assert fresh is not None and fresh.credit_energy is not None and fresh.u_span is not None
    one = training_pattern(SP, D, seed=1, index=1, dt=DT)
    assert np.array_equal(fresh.credit_energy, pi_action_energy(plant.build(DT), loops, one))
    assert np.array_equal(fresh.u_span, pi_u_span(plant.build(DT), loops, one))
    assert not np.allclose(fresh.credit_energy, energy, rtol=1e-3)


def test_first_block_errors() -> None:
    plant, loops, cfg = PlantOptions(), wood_berry_loops(DT), NeuralConfig()
    with pytest.raises(ValueError, match="first_block"):
        train(plant, loops, cfg, 1, dt=DT, pattern_every=1, first_block=-1)
    with pytest.raises(ValueError, match="first_block"):  # one repeated pattern: no stream to continue
        train(plant, loops, cfg, 1, dt=DT, first_block=2)


def _yaml(tmp_path: Path) -> Path:
    """config/woodberry-neural.yaml (a new pattern every cycle) at 3 min."""
    data = yaml.safe_load((ROOT / "config" / "woodberry-neural.yaml").read_text(encoding="utf-8"))
    assert data["neural"]["training_pattern_every"] == 1
    data["sample_period"] = "3 min"
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def _train(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], *extra: str, code: int = 0
) -> tuple[str, list[str], dict[str, int]]:
    """``edge train`` on the tmp config and checkpoint: its stdout, each cycle's pattern index
    (learning_curve.csv) and the checkpoint's trained_patterns afterwards."""
    from edge.cli import main

    out, ckpt = tmp_path / "out", tmp_path / "w.npz"
    args = ["train", str(tmp_path / "c.yaml"), "--no-progress", "--out", str(out), "--checkpoint", str(ckpt)]
    assert main([*args, *extra]) == code
    printed = capsys.readouterr().out
    with (out / "learning_curve.csv").open(encoding="utf-8") as fh:
        patterns = [row["pattern"] for row in csv.DictReader(fh)]
    return printed, patterns, read_checkpoint(ckpt)[0]["trained_patterns"]


def test_edge_train_again_continues_the_stream(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _yaml(tmp_path)
    printed, patterns, done = _train(tmp_path, capsys, "--cycles", "2")
    assert "continuing" not in printed and patterns == ["0", "1"] and done == {"1": 2}
    printed, patterns, done = _train(tmp_path, capsys, "--cycles", "2")
    assert f"continuing from {tmp_path / 'w.npz'}: patterns from block 2 (1.2)" in printed
    assert "1.2, 1.3, ... (after 1.0-1.1; output bounds and credit weights: the checkpoint's" in printed
    assert patterns == ["2", "3"] and done == {"1": 4}
    # another pattern_every: block b is the same pattern for any, so the next one not trained on
    printed, patterns, done = _train(tmp_path, capsys, "--cycles", "3", "--pattern-every", "2")
    assert "patterns from block 4 (1.4)" in printed and patterns == ["4", "4", "5"] and done == {"1": 6}


def test_edge_train_seeds_pattern_every_0_and_fresh(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _yaml(tmp_path)
    # one repeated pattern (the paper's): the seed's own, block 0, which is then trained on
    printed, patterns, done = _train(tmp_path, capsys, "--cycles", "2", "--pattern-every", "0")
    assert patterns == ["0", "0"] and done == {"1": 1}
    # another seed is another stream: from its own start; seed 1's count is kept
    printed, patterns, done = _train(tmp_path, capsys, "--cycles", "1", "--seed", "5")
    assert "patterns from block 0 (5.0)" in printed and patterns == ["0"] and done == {"1": 1, "5": 1}
    printed, patterns, done = _train(tmp_path, capsys, "--cycles", "1")
    assert "patterns from block 1 (1.1)" in printed and patterns == ["1"] and done == {"1": 2, "5": 1}
    printed, patterns, done = _train(tmp_path, capsys, "--cycles", "1", "--pattern-every", "0")
    assert "continuing from" in printed and "the pattern of seed 1 (block 0)" in printed
    assert patterns == ["0"] and done == {"1": 2, "5": 1}
    # --fresh: new weights, the stream from block 0, the counts start again
    printed, patterns, done = _train(tmp_path, capsys, "--cycles", "2", "--fresh")
    assert "continuing" not in printed and patterns == ["0", "1"] and done == {"1": 2}


def _rewrite_trained_patterns(path: Path, value: object | None) -> None:
    meta, arrays = read_checkpoint(path)
    if value is None:
        meta.pop("trained_patterns")  # as a checkpoint from before the record has it
    else:
        meta["trained_patterns"] = value
    np.savez(path, meta=np.array(json.dumps(meta)), **arrays)  # type: ignore[arg-type]


def test_edge_train_on_an_older_or_invalid_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _yaml(tmp_path)
    ckpt = tmp_path / "w.npz"
    _train(tmp_path, capsys, "--cycles", "2")
    _rewrite_trained_patterns(ckpt, None)
    printed, patterns, done = _train(tmp_path, capsys, "--cycles", "1")  # older: none trained on
    assert "continuing from" in printed and "patterns from block 0 (1.0)" in printed
    assert patterns == ["0"] and done == {"1": 1}
    _rewrite_trained_patterns(ckpt, {"1": "many"})
    before = ckpt.read_bytes()
    from edge.cli import main

    code = main(["train", str(tmp_path / "c.yaml"), "--cycles", "1", "--no-progress", "--checkpoint", str(ckpt)])
    text = capsys.readouterr().err
    assert code != 0 and ckpt.read_bytes() == before  # refused, the checkpoint left as it was
    # one error line (the log, on stderr as in a real process, may say more before it)
    err = [line for line in text.strip().splitlines() if line.startswith("edge: ")]
    assert len(err) == 1 and "w.npz: trained_patterns" in err[0] and "Traceback" not in text
    assert err[0].endswith("cannot tell which patterns come next; --fresh starts over")
    printed, patterns, done = _train(tmp_path, capsys, "--cycles", "1", "--fresh")
    assert patterns == ["0"] and done == {"1": 1}
