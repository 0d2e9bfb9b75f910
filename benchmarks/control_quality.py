"""Control-quality benchmark of the Lee & Park neural controller (not a test).

    nice -n 10 python benchmarks/control_quality.py            # every table and plot (~6 min on 2 cores)
    python benchmarks/control_quality.py --quick --out /tmp/cq # smoke run, about a minute

Writes benchmarks/results/control_quality.md (tables) and PNG plots beside it.

Seeds. Three disjoint sets, fixed here and printed in the report:

* training: the 900-min training pattern, seed 0 (``training_pattern`` draws from its own
  seed stream; ``edge train``'s default pattern seed 1 is also training, never a test);
* validation: test scenarios with seeds 1-8 (every choice of preset, rate and option in
  docs/NEURAL.md was made on these: 1-3 up to the third round, 1-8 from the fourth; this
  benchmark reports them separately);
* test: test scenarios with seeds 11000-11019 (20 per kind), first run for this report;
* retired test sets, never used again: 2000-2019 (used once before one change made on validation
  seeds; that run is kept in benchmarks/results/control_quality_first_test_run.md) and 3000-3019
  (used once for the report before the performance guard, the derived learning delays and the
  BPP's start-up rule, all chosen on validation seeds; git history of control_quality.md),
  4000-4019 (the third evaluation's report, before the fourth round), 5000-5019 (the fourth
  round's report, before the fifth), 6000-6019 (the fifth round's report, before the sixth),
  7000-7019 (the sixth round's report, before the seventh), 8000-8019 (the seventh's, before
  the eighth) and 9000-9019 (looked at once in the eighth round, before its fit was made
  per channel; 10000-10019 are skipped: their servo scenarios would draw from the stream of
  the regulatory validation seeds);
* smoke (``--quick`` only): seeds 900-901, so a smoke run never looks at a test seed.

Test scenarios (600 min each, ``sim.scenarios``): servo (random setpoint steps), regulatory
(random measured-disturbance steps), mixed (both at once). Results are ISE ratios to PI alone
on the same plant and scenario, per output, over the test seeds: mean, worst (largest) and
the 10-90 % spread; plus how many tests have any output above 1.0 (worse than PI).

Sections: Wood-Berry at 1 min and at the paper's 3 min, default preset and the paper's
literal preset (learning curves, test tables, Figs. 3-5 analogues); other columns from
config/ (default preset, no plant-specific neural constants); adaptation to a plant change
mid-run (learning vs frozen vs retrained, windows of 900 min, DMC with the nominal model);
20 % of the weights corrupted; a long run; step cost.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from edge.controller import Frame, NeuralInputs
from edge.neural import NeuralConfig, NeuralController
from edge.neural.config import SupervisorConfig
from edge.recommission import PATTERN_SEED, Recommissioner
from edge.training import PILoops, TrainResult, pi_baseline, train, wood_berry_loops
from sim.closed_loop import Trajectory, simulate
from sim.plant import FOPDT, FOPDTMatrix, PlantChange, wood_berry_channels
from sim.plant_config import PlantOptions
from sim.scenarios import Scenario, mixed_test, regulatory_test, servo_test, training_pattern

try:
    from sim.dmc import DMC
except ImportError:  # pragma: no cover - the DMC columns are skipped
    DMC = None  # type: ignore[assignment,misc]

ROOT = Path(__file__).resolve().parents[1]
OUT = Path(__file__).resolve().parent / "results"
CONFIG = ROOT / "config" / "woodberry-neural.yaml"
DEFAULT_PRESET = "lee-park-2000-ff2"
LITERAL_PRESET = "lee-park-2000"
TRAINING_SEED = 0
VALIDATION_SEEDS = list(range(1, 9))  # 1-3 until the fourth round, 4-8 added then
TEST_SEEDS = list(range(11000, 11020))
# looked at once each (first to sixth evaluations): never a test set again
RETIRED_TEST_SEEDS = [s for first in (2000, 3000, 4000, 5000, 6000, 7000, 8000, 9000) for s in range(first, first + 20)]
SMOKE_SEEDS = [900, 901]
# the training pattern of the adaptation windows: a seed no choice has seen (training patterns draw
# from their own seed stream; the fourth round's choices used patterns 2-3, benchmarks/choices/adapt.py;
# pattern 1, the earlier rounds' window pattern, and 5000-9000, the fourth to eighth reports', were looked at)
ADAPT_PATTERN_SEED = 11000
KINDS = ("servo", "regulatory", "mixed")
WINDOW = 900 * 60.0  # one training-pattern cycle


# --------------------------------------------------------------------------- cases


@dataclass
class Case:
    """One plant with its PI loops, test amplitudes and the default network's YAML settings."""

    name: str
    plant: PlantOptions
    loops: PILoops
    dt: float
    n_loops: int
    n_dist: int
    network: dict[str, Any]  # what the plant's YAML sets beside the preset
    sp_amplitude: float | list[float] = 1.0
    d_amplitude: float | list[float] = 0.5
    dmc_channels: list[list[FOPDT | None]] | None = None
    source: str = ""
    # the YAML's neural.training_pattern_every (how `edge train` trains the default network there):
    # 0, one repeated pattern, the paper's; K >= 1, a new pattern every K cycles (edge.training.train)
    pattern_every: int = 0
    # the YAML's neural.training_cycles (110, the paper's, unless the column's YAML says otherwise)
    cycles: int = 110

    @property
    def names(self) -> tuple[list[str], list[str]]:
        p = self.plant.build(self.dt)
        return [f"r_{o}" for o in p.output_names[: self.n_loops]], list(p.input_names[self.n_loops :])

    def scenario(self, kind: str, seed: int) -> Scenario:
        sp, d = self.names
        if kind == "servo":
            return servo_test(sp, d, seed=seed, dt=self.dt, sp_amplitude=self.sp_amplitude)
        if kind == "regulatory":
            return regulatory_test(sp, d, seed=seed, dt=self.dt, d_amplitude=self.d_amplitude)
        if kind == "mixed":
            return mixed_test(
                sp, d, seed=seed, dt=self.dt, sp_amplitude=self.sp_amplitude, d_amplitude=self.d_amplitude
            )
        raise ValueError(kind)

    def kinds(self) -> list[str]:
        return [k for k in KINDS if self.n_dist or k == "servo"]

    def pattern(self, seed: int = TRAINING_SEED, index: int = 0) -> Scenario:
        sp, d = self.names
        return training_pattern(
            sp, d, seed=seed, index=index, dt=self.dt, sp_amplitude=self.sp_amplitude, d_amplitude=self.d_amplitude
        )

    def training(self, seed: int = TRAINING_SEED) -> dict[str, Any]:
        """``train``'s pattern arguments for the default network, as `edge train` trains it on this
        column's YAML: its one pattern, or with ``pattern_every`` a new one every so many cycles."""
        if not self.pattern_every:
            return {"pattern": self.pattern(seed)}
        return {"pattern_every": self.pattern_every, "patterns": lambda k: self.pattern(seed, k)}

    def config(self, preset: str, baseline: Any = None, **extra: Any) -> NeuralConfig:
        settings = {**self.network, **extra} if preset == DEFAULT_PRESET else dict(extra)
        if baseline is not None and preset != LITERAL_PRESET:
            settings["supervisor"] = SupervisorConfig(baseline=baseline)
        return NeuralConfig.preset_config(preset, **settings)

    def build(self, changes: Sequence[PlantChange] = ()) -> FOPDTMatrix:
        p = self.plant.build(self.dt)
        if changes:
            p = FOPDTMatrix(
                p.nominal,
                self.dt,
                output_names=p.output_names,
                input_names=p.input_names,
                changes=changes,
            )
        return p


def yaml_network(path: Path) -> dict[str, Any]:
    """What a config sets beside its preset, and the loops' declared dead times the
    configuration layer passes in (as ``edge run`` and ``edge train`` build it)."""
    from edge.config import load_config, split_neural

    cfg = load_config(str(path))
    network = {**cfg.loop_dead_times(), **split_neural(cfg.neural or {})[1]}
    network.pop("preset", None)
    return network


def yaml_training(cfg: Any) -> tuple[int, int]:
    """How `edge train` trains a loaded config's network: its neural.training_pattern_every (0:
    one repeated pattern) and neural.training_cycles, ``Case``'s ``pattern_every`` and ``cycles``."""
    rt = cfg.neural_runtime()
    return (rt.training_pattern_every, rt.training_cycles) if rt is not None else (0, 110)


def every_text(case: Case) -> str:
    """How the default network of a case is trained, for the report (the literal: one pattern)."""
    if not case.pattern_every:
        return " (one pattern repeated, the paper's)"
    return f" (the default: a new pattern every {case.pattern_every} cycle(s), as its YAML trains it)"


def runtime_rate_scale(path: Path = CONFIG) -> float:
    """neural.learning_rate_scale of a config: the rate `edge run` keeps learning at."""
    import yaml

    block = (yaml.safe_load(path.read_text(encoding="utf-8")) or {}).get("neural") or {}
    return float(block.get("learning_rate_scale", 1.0))


def wood_berry(dt: float) -> Case:
    from edge.config import load_config

    every, cycles = yaml_training(load_config(str(CONFIG)))
    return Case(
        name=f"wood-berry-{dt / 60:g}min",
        plant=PlantOptions(),
        loops=wood_berry_loops(dt),
        dt=dt,
        n_loops=2,
        n_dist=1,
        network=yaml_network(CONFIG),
        dmc_channels=wood_berry_channels(),  # type: ignore[arg-type]
        source="config/woodberry-neural.yaml",
        pattern_every=every,
        cycles=cycles,
    )


def from_config(name: str) -> Case:
    from drivers.simulator import SimulatorOptions
    from edge.config import driver_options, load_config

    path = ROOT / "config" / f"{name}-neural.yaml"
    cfg = load_config(str(path))
    sim = next(o for o in driver_options(cfg).values() if isinstance(o, SimulatorOptions))
    every, cycles = yaml_training(cfg)
    return Case(
        name=name,
        plant=sim.plant,
        loops=PILoops.from_config(cfg),
        dt=cfg.sample_period,
        n_loops=len(cfg.loops),
        n_dist=len(cfg.disturbances),
        network=yaml_network(path),
        source=f"config/{name}-neural.yaml",
        pattern_every=every,
        cycles=cycles,
        # the test signals' sizes (the test's choice, not the controller's): the simulator's
        # `amplitudes` in the YAML, steps the PI follows without saturating its outputs
        sp_amplitude=sim.amplitudes.setpoints,
        d_amplitude=sim.amplitudes.disturbances,
    )


# --------------------------------------------------------------------------- running


def net(res: TrainResult) -> NeuralController:
    """The trained network of a training run (always set by ``train``)."""
    assert res.augment is not None
    return res.augment


def fresh_copy(aug: NeuralController, learning: bool, rate_scale: float = 1.0, guard: bool = True) -> NeuralController:
    """A copy for one test: history cleared, learning or frozen, at rate_scale x its rate,
    with its performance guard on (the product's default) or off (``guard=False``)."""
    a = copy.deepcopy(aug)
    a.guard_suspended = not guard
    a.eta_sample *= rate_scale
    a.reset_history()
    a.mark_discontinuity()
    a.enable(learning=learning, reason="benchmark")
    return a


def run(ctl: Any, p: FOPDTMatrix, scenario: Scenario) -> Trajectory:
    return simulate(p, ctl, scenario, int(round(scenario.duration / p.dt)))


Controllers = dict[str, Callable[[], Any]]
GUARD_TRIPS: dict[tuple[str, str], int] = {}  # (case, controller) -> tests in which the guard switched the net off


def evaluate(
    case: Case, controllers: Controllers, seeds: Sequence[int], changes: Sequence[PlantChange] = ()
) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, np.ndarray], dict[str, dict[str, Trajectory]]]:
    """ratios[name][kind] = array (seeds, outputs) of ISE / PI-alone ISE; one example per kind."""
    ratios: dict[str, dict[str, np.ndarray]] = {k: {} for k in controllers}
    pi_ise: dict[str, np.ndarray] = {}
    examples: dict[str, dict[str, Trajectory]] = {}
    n = case.n_loops
    for kind in case.kinds():
        rows: dict[str, list[np.ndarray]] = {k: [] for k in controllers}
        pis = []
        for i, seed in enumerate(seeds):
            sc = case.scenario(kind, seed)
            pi = run(case.loops.controller(), case.build(changes), sc)
            pis.append(pi.ise[:n])
            ex = {"pi": pi}
            for name, make in controllers.items():
                ctl = make()
                traj = run(ctl, case.build(changes), sc)
                rows[name].append(traj.ise[:n] / pi.ise[:n])
                guard = getattr(getattr(ctl, "neural", None), "perf_guard", None)
                key = (case.name, name)
                GUARD_TRIPS[key] = GUARD_TRIPS.get(key, 0) + (1 if guard is not None and guard.trips else 0)
                ex[name] = traj
            if i == 0:
                examples[kind] = ex
        for name in controllers:
            ratios[name][kind] = np.array(rows[name])
        pi_ise[kind] = np.array(pis)
    return ratios, pi_ise, examples


def guard_line(case_name: str, names: Sequence[str], tests: int) -> str:
    """How many tests the performance guard switched the network off in (since the last clear)."""
    parts = [f"{name} {GUARD_TRIPS.get((case_name, name), 0)} of {tests}" for name in names]
    return "Performance guard switched the network off in: " + ", ".join(parts) + " tests."


def stats(r: np.ndarray) -> dict[str, Any]:
    return {
        "mean": r.mean(axis=0),
        "worst": r.max(axis=0),
        "p10": np.percentile(r, 10, axis=0),
        "p90": np.percentile(r, 90, axis=0),
        "over1": int(np.sum(np.any(r > 1.0, axis=1))),
        "n": r.shape[0],
    }


def f3(v: np.ndarray) -> str:
    return " / ".join(f"{x:.3f}" for x in v)


def f2(v: np.ndarray) -> str:
    return " / ".join(f"{x:.2f}" for x in v)


def table(rows: list[list[str]], head: list[str]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def stats_table(ratios: dict[str, dict[str, np.ndarray]]) -> str:
    rows = []
    for name, by_kind in ratios.items():
        for kind, r in by_kind.items():
            s = stats(r)
            rows.append(
                [
                    name,
                    kind,
                    f3(s["mean"]),
                    f3(s["worst"]),
                    f"{f2(s['p10'])} .. {f2(s['p90'])}",
                    f"{s['over1']} / {s['n']}",
                ]
            )
    return table(rows, ["controller", "test", "mean", "worst", "10-90 %", "tests with an output > 1.0"])


@dataclass
class Report:
    md: list[str] = field(default_factory=list)
    summary: list[list[str]] = field(default_factory=list)

    def add(self, *lines: str) -> None:
        self.md.extend(lines)


def learning_curve_plot(out: Path, tag: str, curves: dict[str, Any]) -> None:
    first = next(iter(curves.values()))
    n_out = first.ise.shape[1]
    fig, axes = plt.subplots(1, n_out, figsize=(5.5 * n_out, 4), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[0]):
        for name, res in curves.items():
            ax.semilogy(range(1, len(res.cycles) + 1), res.ise[:, i], label=f"PI + {name}")
        ax.semilogy(range(1, len(first.cycles) + 1), first.ise_pi[:, i], "k--", label="PI alone")
        ax.set_title(f"{tag}: ISE of y{i + 1} per 900-min training cycle", fontsize=9)
        ax.set_xlabel("cycle")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / f"learning_curve_{tag}.png", dpi=100)
    plt.close(fig)


def example_plots(out: Path, tag: str, examples: dict[str, dict[str, Trajectory]], seed: int) -> None:
    """Figs. 3-4 analogues (outputs, PI vs trained) and Fig. 5 (U = Uc + Un) of one test seed."""
    for kind, trajs in examples.items():
        pi = trajs["pi"]
        n = pi.r.shape[1]
        fig, axes = plt.subplots(n + 1, 1, figsize=(10, 2.6 * (n + 1)), sharex=True)
        t = pi.t / 60.0
        for i in range(n):
            axes[i].plot(t, pi.r[:, i], "k:", label="setpoint")
            for k, style in (("pi", "C0"), ("default", "C3"), ("literal", "C2--"), ("dmc", "C4-.")):
                if k in trajs:
                    axes[i].plot(t, trajs[k].y[:, i], style, label=k, lw=1.1)
            axes[i].set_ylabel(f"y{i + 1}")
        axes[0].legend(ncol=5, fontsize=8)
        if pi.d.shape[1]:
            axes[n].plot(t, pi.d, "k")
        axes[n].set_ylabel("d")
        axes[n].set_xlabel("time (min)")
        fig.suptitle(f"{tag}: {kind} test, test seed {seed}")
        fig.tight_layout()
        fig.savefig(out / f"test_{tag}_{kind}.png", dpi=100)
        plt.close(fig)
    tr = examples["mixed" if "mixed" in examples else "servo"]["default"]
    n = tr.u.shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.6 * n), sharex=True, squeeze=False)
    axes = axes[:, 0]
    t = tr.t / 60.0
    for i in range(n):
        axes[i].plot(t, tr.u[:, i], "k", label="U")
        axes[i].plot(t, tr.up[:, i] + tr.ui[:, i] + tr.ud[:, i], "C0", label="Uc (PI)")
        axes[i].plot(t, tr.un[:, i], "C3", label="Un (network)")
        axes[i].set_ylabel(f"u{i + 1}")
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("time (min)")
    fig.suptitle(f"{tag}: trained default controller, U = Uc + Un (paper Fig. 5)")
    fig.tight_layout()
    fig.savefig(out / f"u_split_{tag}.png", dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------- sections


def wood_berry_section(rep: Report, args: argparse.Namespace, dt_min: float, rate_scale: float) -> dict[str, Any]:
    case = wood_berry(dt_min * 60.0)
    tag = case.name
    base = pi_baseline(case.plant, case.loops, dt=case.dt)
    cfg = case.config(DEFAULT_PRESET, base)
    cycles = args.cycles or case.cycles
    t0 = time.perf_counter()
    default = train(case.plant, case.loops, cfg, cycles, dt=case.dt, **case.training())
    wall = time.perf_counter() - t0
    literal = train(case.plant, case.loops, case.config(LITERAL_PRESET), cycles, dt=case.dt, pattern=case.pattern())
    learning_curve_plot(args.out, tag, {"default": default, "literal": literal})
    marks = sorted({1, 10, 25, 50, cycles} & set(range(1, cycles + 1)))
    rep.add(f"## Wood-Berry, sample period {dt_min:g} min\n")
    rep.add(
        f"Training: pattern seed {TRAINING_SEED}, {cycles} cycles of 900 min{every_text(case)}; default = "
        f"`{DEFAULT_PRESET}` with "
        f"the settings of {case.source} (no neural numbers of its own; credit `{cfg.credit}` over "
        f"{cfg.credit_horizon / 60:g} min: each loop's error credited through its own PI-only pulse response, recorded "
        f"by `train` on the simulator; the fallback learning delays from the loops' `dead_time` would be "
        f"{cfg.learn_delay_samples(2, case.dt)} samples); literal = `{LITERAL_PRESET}` (the paper as "
        f"written, one pattern repeated). Training wall time of the default: {wall:.1f} s. Plot: `learning_curve_{tag}.png`.\n"
    )
    rep.add(
        table(
            [
                [str(c), f3(default.cycles[c - 1].ratio), f3(literal.cycles[c - 1].ratio), default.cycles[c - 1].state]
                for c in marks
            ],
            ["cycle", "default", "literal", "default state"],
        )
    )
    rep.add(f"\nDefault: {net(default).rollbacks} supervisor rollbacks, final state {net(default).state.value}.\n")
    trained = net(default)
    untrained = NeuralController(cfg, 2, 1, case.dt)
    controllers: Controllers = {
        "default": lambda: case.loops.controller(fresh_copy(trained, False)),
        "default (learning)": lambda: case.loops.controller(fresh_copy(trained, True, rate_scale)),
        "default, guard off": lambda: case.loops.controller(fresh_copy(trained, False, guard=False)),
        "literal": lambda: case.loops.controller(fresh_copy(net(literal), True)),
        "untrained": lambda: case.loops.controller(fresh_copy(untrained, False)),
    }
    if DMC is not None:
        controllers["dmc"] = lambda: DMC(wood_berry_channels(), case.dt, 2, u_min=-2.0, u_max=2.0)
    val, _, _ = evaluate(case, controllers, VALIDATION_SEEDS[: args.validation_seeds])
    GUARD_TRIPS.clear()
    test, _, examples = evaluate(case, controllers, args.seeds)
    example_plots(args.out, tag, examples, args.seeds[0])
    rep.add(
        f"### {args.seed_label} ({len(args.seeds)} per kind)\n",
        f"Ratios to PI alone, `y1 / y2`. default = trained, frozen, performance guard on (the product's default, "
        f"docs/NEURAL.md); default (learning) = the same, learning on during the test "
        f"at {rate_scale:g} x the training rate (`neural.learning_rate_scale` of {case.source}); default, guard off = "
        "frozen without the guard; literal = trained "
        "literal preset, learning on at its own rate as in the paper (it has no frozen mode); untrained = the default's initial "
        "weights; DMC = exact model with measured-disturbance feed-forward (sim/dmc.py), an anchor.\n",
        stats_table(test),
        "",
        guard_line(case.name, ["default", "default (learning)"], len(args.seeds) * len(case.kinds())),
        f"\nPlots: `test_{tag}_servo.png`, `test_{tag}_regulatory.png`, `test_{tag}_mixed.png` (Figs. 3-4), "
        f"`u_split_{tag}.png` (Fig. 5).\n",
        f"### Validation seeds {VALIDATION_SEEDS[: args.validation_seeds]} (where the choices were made)\n",
        stats_table({k: v for k, v in val.items() if k in ("default", "default, guard off", "literal")}),
        "",
    )
    share_traj = examples["mixed"]["default"]
    share = np.abs(share_traj.un).sum(axis=0) / np.abs(share_traj.u).sum(axis=0).clip(1e-12)
    rep.add(f"Share of |Un| in |U| on the mixed test, seed {args.seeds[0]}: {f2(share)} (Fig. 5).\n")
    return {"case": case, "default": default, "cfg": cfg, "test": test, "literal": literal, "base": base}


def other_plant_section(rep: Report, args: argparse.Namespace, name: str) -> dict[str, Any]:
    case = from_config(name)
    base = pi_baseline(case.plant, case.loops, dt=case.dt)
    cfg = case.config(DEFAULT_PRESET, base)
    cycles = args.cycles or case.cycles  # the column's YAML's neural.training_cycles
    t0 = time.perf_counter()
    res = train(case.plant, case.loops, cfg, cycles, dt=case.dt, **case.training())
    wall = time.perf_counter() - t0
    learning_curve_plot(args.out, name, {"default": res})
    rate = runtime_rate_scale(ROOT / case.source)
    controllers: Controllers = {
        "default": lambda: case.loops.controller(fresh_copy(net(res), False)),
        "default (learning)": lambda: case.loops.controller(fresh_copy(net(res), True, rate)),
        "default, guard off": lambda: case.loops.controller(fresh_copy(net(res), False, guard=False)),
    }
    GUARD_TRIPS.clear()
    val, _, _ = evaluate(case, controllers, VALIDATION_SEEDS[: args.validation_seeds])
    val_trips = guard_line(case.name, ["default", "default (learning)"], args.validation_seeds * len(case.kinds()))
    GUARD_TRIPS.clear()
    test, _, examples = evaluate(case, controllers, args.seeds)
    example_plots(args.out, name, examples, args.seeds[0])
    marks = sorted({1, 10, 25, 50, cycles} & set(range(1, cycles + 1)))
    n = case.n_loops
    outs = " / ".join(f"y{i + 1}" for i in range(n))
    rep.add(
        f"## {name} ({case.source}), sample period {case.dt / 60:g} min\n",
        f"{n} loops, {case.n_dist} measured disturbances; default preset `{DEFAULT_PRESET}` with no plant number in "
        f"the neural block (the preset's lag ages in units of the largest loop dead time, output bounds from the "
        f"recorded U spans, spans, and credit `{cfg.credit}`"
        f"{' (set in the YAML: a mechanism chosen on validation seeds, docs/NEURAL.md)' if cfg.credit != 'response' else ''}"
        f" over {cfg.credit_horizon / 60:g} min through the pulse responses recorded by `train`; fallback learning delays "
        f"{cfg.learn_delay_samples(n, case.dt)} samples from the loops' declared `dead_time`). Test amplitudes: setpoints "
        f"{case.sp_amplitude}, disturbances {case.d_amplitude}. Training: pattern seed {TRAINING_SEED} at these "
        f"amplitudes, {cycles} cycles{every_text(case)} ({wall:.1f} s), {net(res).rollbacks} rollbacks, final state "
        f"{net(res).state.value}. Ratios `{outs}`.\n",
        table(
            [[str(c), f3(res.cycles[c - 1].ratio), res.cycles[c - 1].state] for c in marks],
            ["cycle", "default", "state"],
        ),
        "",
        f"{args.seed_label}:\n",
        stats_table(test),
        "",
        guard_line(case.name, ["default", "default (learning)"], len(args.seeds) * len(case.kinds())),
        "",
        f"Validation seeds {VALIDATION_SEEDS[: args.validation_seeds]}:\n",
        stats_table(val),
        "",
        val_trips,
        "",
        f"Plots: `learning_curve_{name}.png`, `test_{name}_*.png`, `u_split_{name}.png`.\n",
    )
    return {"case": case, "test": test}


def adaptation_section(rep: Report, args: argparse.Namespace, wb: dict[str, Any], rate_scale: float) -> list[str]:
    """A plant change at the start of window 1; windows of 900 min of the training pattern."""
    case: Case = wb["case"]
    cfg: NeuralConfig = wb["cfg"]
    trained: NeuralController = net(wb["default"])
    notes: list[str] = []
    rep.add(
        "## Adaptation: the plant changes mid-run (Wood-Berry, 1 min)\n",
        f"Window 0 is the nominal plant; at {WINDOW / 60:.0f} min (`PlantChange`, `plant.changes` in YAML) every "
        f"gain / delay is multiplied as stated and stays so for {args.adapt_windows} windows of 900 min (the training "
        f"pattern with seed {ADAPT_PATTERN_SEED}, a seed no choice has seen: the choices were made on patterns 2-3 "
        "and other changes, benchmarks/choices/adapt.py). Per window: ISE ratio to PI "
        f"alone on the same changed plant and window. learning = the trained default learning on at the runtime rate "
        f"({rate_scale:g} x) with its plant-change detector (`neural.adapt`, on by default: when the closed-loop error "
        "departs from what the recorded responses predict it learns at `adapt.rate_scale` x the training rate for "
        "`adapt.duration`) and, as config/woodberry-neural.yaml sets, re-commissioning (`adapt.recommission`: after a "
        "detection the plant is recorded, the model's factors fitted, a copy trained on the fitted model in the "
        "background and adopted if it beats the live network there); learning, no re-commissioning = without the "
        "latter; learning, detector off = the same at the runtime rate only; frozen = the same network "
        f"frozen; retrained = a network trained {args.retrain_cycles} "
        "cycles on the changed plant from fresh weights, then frozen (what learning should approach).\n",
    )
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharex=True)
    for ci, (gain, delay) in enumerate(((1.3, 0.7), (0.7, 1.0))):
        change = PlantChange(WINDOW, gain=gain, delay=delay)
        windows = args.adapt_windows + 1
        pattern = case.pattern(ADAPT_PATTERN_SEED)

        def windows_of(
            aug: NeuralController, change: PlantChange = change, windows: int = windows, pattern: Scenario = pattern
        ) -> tuple[np.ndarray, NeuralController]:
            r = train(case.build([change]), case.loops, cfg, windows, dt=case.dt, augment=aug, pattern=pattern)
            return r.ise / r.ise_pi, aug

        live = fresh_copy(trained, True, rate_scale)
        if cfg.adapt.recommission.enabled:  # as `edge run` attaches it (edge.recommission.from_config)
            live.recommission = Recommissioner(
                cfg.adapt.recommission, case.build(), case.loops, lambda k: case.pattern(PATTERN_SEED, k)
            )
        learn, learned = windows_of(live)
        online, _ = windows_of(fresh_copy(trained, True, rate_scale))
        plain = fresh_copy(trained, True, rate_scale)
        if plain.adapt is not None:
            plain.adapt.cfg = plain.adapt.cfg.model_copy(update={"enabled": False})
        learn_plain, _ = windows_of(plain)
        frozen, _ = windows_of(fresh_copy(trained, False))
        changed = PlantOptions(gain_scale=gain, delay_scale=delay)
        base = pi_baseline(changed, case.loops, dt=case.dt)
        re = train(
            changed,
            case.loops,
            case.config(DEFAULT_PRESET, base),
            args.retrain_cycles,
            dt=case.dt,
            **case.training(),
        )
        retrained, _ = windows_of(fresh_copy(net(re), False))
        rows = [
            [
                str(w),
                f3(learn[w]),
                f3(online[w]),
                f3(learn_plain[w]),
                f3(frozen[w]),
                f3(retrained[w]),
                " / ".join(f"{(a / b - 1) * 100:+.0f} %" for a, b in zip(learn[w], frozen[w], strict=True)),
            ]
            for w in range(windows)
        ]
        rep.add(
            f"### gains x{gain:g}, delays x{delay:g}\n",
            table(
                rows,
                [
                    "window",
                    "learning",
                    "learning, no re-commissioning",
                    "learning, detector off",
                    "frozen",
                    "retrained",
                    "learning vs frozen (y1 / y2)",
                ],
            ),
            "",
        )
        worst = learn[1:].max()
        last = learn[-1] / frozen[-1]
        notes.append(
            f"gains x{gain:g} delays x{delay:g}: window {args.adapt_windows} learning/frozen {f2(last)} "
            f"(target <= 0.85), worst window {worst:.3f} x PI (bound 1.1), retrained {f3(retrained[-1])}"
        )
        detector = learned.adapt
        said = (
            f"plant-change detections {detector.detections} (last: {detector.reason})"
            if detector is not None
            else "no detector"
        )
        rc = learned.recommission
        if isinstance(rc, Recommissioner):
            said += (
                f"; re-commissioning: {rc.last or rc.phase} (most simulated samples in one real sample: {rc.max_steps})"
            )
            notes.append(f"  re-commissioning: {rc.adoptions} adoption(s); {rc.last or rc.phase}")
        rep.add(
            f"Worst learning window after the change: {worst:.3f} x PI; supervisor rollbacks {learned.rollbacks}; "
            f"{said}.\n"
        )
        # servo tests on the changed plant: the network after the windows (frozen) vs DMC with the nominal model
        if DMC is not None:
            adapted = learned
            controllers: Controllers = {
                "net after the windows": lambda a=adapted: case.loops.controller(fresh_copy(a, False)),  # type: ignore[misc]
                "frozen (nominal training)": lambda: case.loops.controller(fresh_copy(trained, False)),
                "dmc (nominal model)": lambda: DMC(wood_berry_channels(), case.dt, 2, u_min=-2.0, u_max=2.0),
            }
            servo_case = copy.copy(case)
            servo_case.n_dist = 0  # kinds(): servo only
            changed_plant = [PlantChange(0.0, gain=gain, delay=delay)]
            r, _, _ = evaluate(servo_case, controllers, args.seeds, changed_plant)
            rep.add(f"Servo tests on the changed plant, {args.seed_label}:\n", stats_table(r), "")
            m_net, m_dmc = r["net after the windows"]["servo"].mean(0), r["dmc (nominal model)"]["servo"].mean(0)
            notes.append(f"  servo on the changed plant: adapted net {f3(m_net)} vs nominal-model DMC {f3(m_dmc)}")
        for i in range(2):
            ax = axes[i]
            ax.plot(
                range(windows), learn[:, i], f"C{ci + 2}o-", label=f"learning, x{gain:g}/x{delay:g}" if i == 0 else None
            )
            ax.plot(
                range(windows), frozen[:, i], f"C{ci}s--", label=f"frozen, x{gain:g}/x{delay:g}" if i == 0 else None
            )
            ax.plot(
                range(windows),
                retrained[:, i],
                f"C{ci + 4}^:",
                label=f"retrained, x{gain:g}/x{delay:g}" if i == 0 else None,
            )
    for i in range(2):
        axes[i].axhline(1.1, color="k", lw=0.8, ls="--")
        axes[i].set_title(f"y{i + 1}: ISE / PI-only ISE per 900-min window (change at window 1)", fontsize=9)
        axes[i].set_xlabel("window")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out / "adaptation_windows.png", dpi=100)
    plt.close(fig)
    rep.add("Plot: `adaptation_windows.png`.\n")
    return notes


def robustness_and_long_run(rep: Report, args: argparse.Namespace, wb: dict[str, Any]) -> None:
    case: Case = wb["case"]
    cfg: NeuralConfig = wb["cfg"]
    aug = fresh_copy(net(wb["default"]), True)
    p = case.build()
    before = train(p, case.loops, cfg, 3, dt=case.dt, augment=aug, pattern=case.pattern())
    rollbacks = aug.rollbacks
    rng = np.random.default_rng(42)
    for w in (aug.net.w1, aug.net.w2):
        mask = rng.random(w.shape) < 0.2
        w[mask] = rng.uniform(-cfg.weight_max, cfg.weight_max, size=mask.sum())
    assert before.plant is not None  # the plant as the 3 cycles left it: the run continues
    after = train(before.plant, case.loops, cfg, 10, dt=case.dt, augment=aug, pattern=case.pattern())
    rep.add(
        "## Robustness: 20 % of the weights corrupted mid-run (Wood-Berry, 1 min)\n",
        f"Training pattern; 20 % of W1 and W2 set to random values in +/-{cfg.weight_max}; learning and supervisor on.\n",
        table(
            [[f"before {c.cycle}", f3(c.ratio), c.state] for c in before.cycles]
            + [[f"after {c.cycle}", f3(c.ratio), c.state] for c in after.cycles],
            ["cycle", "ratio to PI", "state"],
        ),
        f"\nSupervisor rollbacks after the corruption: {aug.rollbacks - rollbacks}.\n",
    )
    if not args.long_cycles:
        return
    rows = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharex=True)
    for name, c in (("default", cfg), ("literal", case.config(LITERAL_PRESET))):
        t1 = time.perf_counter()
        # the default as the YAML trains it (a new pattern every cycle), the literal as the paper (one)
        how = case.training() if name == "default" else {"pattern": case.pattern()}
        long = train(case.plant, case.loops, c, args.long_cycles, dt=case.dt, **how)
        ratio = long.ise / long.ise_pi
        rows.append(
            [
                name,
                f3(ratio[-1]),
                f3(ratio.max(axis=0)),
                str(int(np.sum(np.any(ratio > 1.1, axis=1)))),
                f"{max(cy.u_max for cy in long.cycles):.3f}",
                net(long).state.value,
                str(net(long).rollbacks),
                f"{time.perf_counter() - t1:.0f}",
            ]
        )
        for i in range(2):
            axes[i].semilogy(ratio[:, i], label=name)
    for i in range(2):
        axes[i].axhline(1.1, color="k", ls="--", lw=0.8)
        axes[i].set_title(f"y{i + 1}: ISE / PI-only ISE per cycle")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(args.out / "long_run.png", dpi=100)
    plt.close(fig)
    rep.add(
        f"## Long run: {args.long_cycles} training cycles (Wood-Berry, 1 min)\n",
        "Default as its YAML trains it"
        + (f" (a new pattern every {case.pattern_every} cycle(s))" if case.pattern_every else " (one pattern)")
        + ", literal as the paper (one pattern repeated). The ratio of a cycle is to PI alone on that cycle's pattern.\n",
        table(
            rows,
            ["scheme", "last cycle", "worst cycle", "cycles > 1.1 x PI", "max |U|", "state", "rollbacks", "wall s"],
        ),
        "\nPlot: `long_run.png`.\n",
    )


class _Recorder:
    """Passes every step to the network and keeps a copy of its inputs."""

    def __init__(self, aug: NeuralController) -> None:
        self.aug = aug
        self.seen: list[NeuralInputs] = []

    def step(self, inputs: NeuralInputs) -> Any:
        self.seen.append(
            NeuralInputs(**{k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in vars(inputs).items()})  # type: ignore[arg-type]
        )
        return self.aug.step(inputs)


def step_cost(
    case: Case, cfg: NeuralConfig, n: int = 10000, trained: NeuralController | None = None
) -> dict[str, float]:
    """Median step cost on inputs recorded from the training pattern (independent random
    inputs would saturate a network fed with setpoint changes and freeze it). With
    ``trained`` (learning on) the network has what ``train`` recorded, so its credit by
    response, performance guard and plant-change detector run as in the product; without,
    a fresh network of ``cfg`` (credit by delay, guard and detector inactive)."""

    def network() -> NeuralController:
        return fresh_copy(trained, True) if trained is not None else NeuralController(cfg, 2, 1, case.dt)

    rec = _Recorder(network())
    run(case.loops.controller(rec), case.build(), case.pattern())
    inputs = rec.seen
    aug = network()
    frames = [
        Frame(y=i.y, r=i.r, r_next=i.r_next, d=i.d, y_good=np.ones(2, bool), r_good=np.ones(2, bool)) for i in inputs
    ]
    ctl = case.loops.controller(network())

    def times(step: Callable[[Any], Any], items: Sequence[Any]) -> float:
        t = np.empty(n)
        for k in range(n):
            t0 = time.perf_counter_ns()
            step(items[k % len(items)])
            t[k] = time.perf_counter_ns() - t0
        return float(np.median(t)) / 1e3

    return {"augment": times(aug.step, inputs), "controller": times(ctl.update, frames)}


# --------------------------------------------------------------------------- main


def parse(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke run: few cycles and seeds, no long run")
    ap.add_argument(
        "--cycles",
        type=int,
        default=None,
        help="training cycles of 900 min (default: each YAML's neural.training_cycles, 110 unless set)",
    )
    ap.add_argument("--test-seeds", type=int, default=None, help=f"test seeds per kind (default {len(TEST_SEEDS)})")
    ap.add_argument("--long-cycles", type=int, default=None, help="long safety run (default 1000; 0: skip)")
    ap.add_argument("--plants", default="ogunnaike-ray,vinante-luyben", help="other columns from config/ ('' none)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    quick = args.quick
    # None: each column's neural.training_cycles (110 unless its YAML says otherwise)
    args.cycles = args.cycles if args.cycles is not None else (4 if quick else None)
    n_seeds = min(args.test_seeds if args.test_seeds is not None else len(TEST_SEEDS), len(TEST_SEEDS))
    args.seeds = SMOKE_SEEDS if quick else TEST_SEEDS[:n_seeds]
    args.seed_label = (
        f"smoke seeds {SMOKE_SEEDS} (--quick: not the test set)"
        if quick
        else f"test seeds {args.seeds[0]}-{args.seeds[-1]}"
    )
    args.validation_seeds = 1 if quick else len(VALIDATION_SEEDS)
    args.long_cycles = args.long_cycles if args.long_cycles is not None else (0 if quick else 1000)
    args.adapt_windows = 2 if quick else 5
    args.retrain_cycles = 3 if quick else 110
    return args


def main(argv: Sequence[str] | None = None) -> Report:
    args = parse(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    load = os.getloadavg()[0]
    rate_scale = runtime_rate_scale()
    given = [a for a in (sys.argv[1:] if argv is None else argv)]
    command = " ".join(["nice -n 10 python benchmarks/control_quality.py", *given])
    rep = Report()
    rep.add(
        "# Control quality of the Lee & Park neural controller\n",
        f"Command (reproduces every table and plot here): `{command}`\n",
        f"Seeds: training pattern seed {TRAINING_SEED} (adaptation windows: pattern {ADAPT_PATTERN_SEED}); validation test "
        f"seeds {VALIDATION_SEEDS} (all earlier choices were made there); **test seeds {TEST_SEEDS[0]}-"
        f"{TEST_SEEDS[-1]}** ({len(args.seeds)} used per kind{', NOT in this --quick run: smoke seeds ' + str(SMOKE_SEEDS) if args.quick else ''}), first run for this report (retired, never used again: "
        f"{', '.join(f'{RETIRED_TEST_SEEDS[i]}-{RETIRED_TEST_SEEDS[i + 19]}' for i in range(0, len(RETIRED_TEST_SEEDS), 20))}). Every number below is a "
        "ratio of ISE to PI alone on the same plant and scenario, per output; tables give the mean over the test "
        "seeds, the worst test and the 10-90 % spread.\n",
    )
    wb = {dt: wood_berry_section(rep, args, dt, rate_scale) for dt in (1.0, 3.0)}
    others = {}
    for name in [p for p in args.plants.split(",") if p]:
        others[name] = other_plant_section(rep, args, name)
    notes = adaptation_section(rep, args, wb[1.0], rate_scale)
    robustness_and_long_run(rep, args, wb[1.0])
    cost = step_cost(wb[1.0]["case"], wb[1.0]["cfg"], trained=net(wb[1.0]["default"]))
    rep.add(
        "## Cost\n",
        f"Default preset at 1 min, the trained network learning (credit by response, performance guard and "
        f"plant-change detector running, as in the product): neural step {cost['augment']:.1f} us, controller "
        f"step (2 PI + network) {cost['controller']:.1f} us (medians of 10000 steps; load average at the start "
        f"{load:.2f}). benchmarks/step_cost.py measures fresh networks of each preset (nothing recorded: credit "
        "by delay, no guard, no detector).\n",
    )

    # ---- summary against the targets (test seeds only)
    rows = []
    for dt, res in wb.items():
        for name in ("default", "literal"):
            for kind in KINDS:
                s = stats(res["test"][name][kind])
                target: float | None = (
                    {"servo": 0.40, "regulatory": 0.20, "mixed": 0.40}[kind]
                    if (dt == 1.0 and name == "default")
                    else None
                )
                met = "" if target is None else ("met" if np.all(s["mean"] <= target) and s["over1"] == 0 else "missed")
                rows.append(
                    [
                        f"Wood-Berry {dt:g} min",
                        name,
                        kind,
                        f3(s["mean"]),
                        f3(s["worst"]),
                        f"{s['over1']}",
                        "" if target is None else f"<= {target}, none > 1: {met}",
                    ]
                )
    for name, res in others.items():
        for kind, r in res["test"]["default"].items():
            s = stats(r)
            # the target: <= 0.6 on mixed tests (servo where a column has no disturbance), and never
            # above 1.0 on any test of the column
            if kind == ("mixed" if res["case"].n_dist else "servo"):
                met = "met" if np.all(s["mean"] <= 0.6) and s["over1"] == 0 else "missed"
                goal = f"<= 0.6, none > 1: {met}"
            else:
                goal = f"none > 1: {'met' if s['over1'] == 0 else 'missed'}"
            rows.append([name, "default", kind, f3(s["mean"]), f3(s["worst"]), f"{s['over1']}", goal])
    summary = [
        f"## Summary against the targets ({args.seed_label})\n",
        table(rows, ["plant", "preset", "test", "mean", "worst", "tests > 1.0", "target"]),
        "",
        "Adaptation (Wood-Berry 1 min): " + "; ".join(notes) + ".\n",
        f"Wall time of this run: {time.perf_counter() - t_start:.0f} s.\n",
    ]
    rep.md[3:3] = summary  # right after the header
    (out / "control_quality.md").write_text("\n".join(rep.md) + "\n", encoding="utf-8")
    print("\n".join(rep.md))
    return rep


if __name__ == "__main__":
    main()
