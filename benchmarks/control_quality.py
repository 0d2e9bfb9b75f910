"""Control-quality benchmark of the Lee & Park neural controller (not a test).

    PYTHONPATH=. python benchmarks/control_quality.py                 # full: 110 cycles, 3 seeds
    PYTHONPATH=. python benchmarks/control_quality.py --cycles 20 --seeds 1 --long-cycles 0   # quick

Writes benchmarks/results/control_quality.md (tables) and PNG plots beside it:
learning curve; held-out servo / regulatory tests (PI alone, untrained network, trained
network, exact-model DMC with feed-forward), the split of U into Uc and Un (the paper's
Figs. 3-5); plant mismatch (gains x1.3, delays x0.7); 20 % of the weights corrupted
mid-run; a long run of the safe and the literal scheme (--long-cycles); step cost and
training wall time. Every ISE is a ratio to PI alone on the same plant and scenario.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from edge.controller import NeuralInputs
from edge.neural import NeuralConfig, NeuralController
from edge.neural.config import SupervisorConfig
from edge.training import pi_baseline, train, wood_berry_loops
from sim.closed_loop import Trajectory, simulate
from sim.plant import FOPDTMatrix, apply_overrides, wood_berry_channels
from sim.plant_config import PlantOptions
from sim.scenarios import regulatory_test, servo_test

try:
    from sim.dmc import DMC
except ImportError:  # pragma: no cover - the DMC section is skipped
    DMC = None

SP, DN = ["r1", "r2"], ["d"]
DEFAULT_PRESET = "lee-park-2000-ff2"
PREVIOUS_PRESET = "lee-park-2000-ff"  # the default before lee-park-2000-ff2, kept as a comparison
OUT = Path(__file__).resolve().parent / "results"
CONFIG = Path(__file__).resolve().parents[1] / "config" / "woodberry-neural.yaml"


def runtime_rate_scale(path: Path = CONFIG) -> float:
    """neural.learning_rate_scale of the shipped config: the rate `edge run` keeps learning at."""
    import yaml

    block = (yaml.safe_load(path.read_text(encoding="utf-8")) or {}).get("neural") or {}
    return float(block.get("learning_rate_scale", 1.0))


def wood_berry_overrides(path: Path = CONFIG) -> dict:
    """What config/woodberry-neural.yaml sets beside its preset: the column's own numbers
    (per-loop learn_delay), which the plant-independent presets do not hold."""
    import yaml

    from edge.config import split_neural

    block = (yaml.safe_load(path.read_text(encoding="utf-8")) or {}).get("neural") or {}
    network = split_neural(block)[1]
    network.pop("preset", None)
    return network


def default_config(**overrides) -> NeuralConfig:  # type: ignore[no-untyped-def]
    """The network of config/woodberry-neural.yaml (its preset and its own numbers)."""
    return NeuralConfig.preset_config(DEFAULT_PRESET, **{**wood_berry_overrides(), **overrides})


def plant(dt: float, gain: float = 1.0, delay: float = 1.0) -> FOPDTMatrix:
    return FOPDTMatrix(apply_overrides(wood_berry_channels(), gain_scale=gain, delay_scale=delay), dt)


def run(ctl, p: FOPDTMatrix, scenario) -> Trajectory:
    return simulate(p, ctl, scenario, int(round(scenario.duration / p.dt)))


def fresh_copy(aug: NeuralController, learning: bool, rate_scale: float = 1.0) -> NeuralController:
    """A copy for one test: history cleared, learning or frozen, at rate_scale x its rate."""
    a = copy.deepcopy(aug)
    a.eta_sample *= rate_scale
    a.bpp.reset()
    a.mark_discontinuity()
    if learning:
        a.enable(learning=True, reason="benchmark")
    else:
        a.enable(learning=False, reason="benchmark")
    return a


def tests(seeds: list[int]):
    return [("servo", s, servo_test(SP, DN, seed=s)) for s in seeds] + [
        ("regulatory", s, regulatory_test(SP, DN, seed=s)) for s in seeds
    ]


def table(rows: list[list[str]], head: list[str]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def fmt(r: np.ndarray) -> str:
    return f"{r[0]:.3f} / {r[1]:.3f}"


class _Recorder:
    """Passes every step to the network and keeps a copy of its inputs."""

    def __init__(self, aug: NeuralController) -> None:
        self.aug, self.seen = aug, []

    def step(self, inputs: NeuralInputs):  # type: ignore[no-untyped-def]
        self.seen.append(
            NeuralInputs(**{k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in vars(inputs).items()})
        )
        return self.aug.step(inputs)


def _recorded_inputs(cfg: NeuralConfig, dt: float) -> list[NeuralInputs]:
    from sim.scenarios import training_pattern

    rec = _Recorder(NeuralController(cfg, 2, 1, dt))
    sc = training_pattern(SP, DN, seed=0, dt=dt)
    run(wood_berry_loops(dt).controller(rec), plant(dt), sc)  # type: ignore[arg-type]
    return rec.seen


def _step_times(step, items: list, n: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Nanoseconds of ``step(item)`` for n calls, cycling through ``items``."""
    times = np.empty(n)
    for k in range(n):
        item = items[k % len(items)]
        t0 = time.perf_counter_ns()
        step(item)
        times[k] = time.perf_counter_ns() - t0
    return times


def step_cost(dt: float, cfg: NeuralConfig, n: int = 10000) -> dict[str, float]:
    import os

    load = os.getloadavg()[0]
    aug = NeuralController(cfg, 2, 1, dt)
    # inputs as the plant gives them: recorded from PI + this (untrained) network on the training
    # pattern. Independent random signals every sample would saturate a network fed with setpoint
    # changes, its supervisor would freeze it, and the cost measured would not include learning.
    inputs = _recorded_inputs(cfg, dt)
    from edge.controller import Frame

    ctl = wood_berry_loops(dt).controller(NeuralController(cfg, 2, 1, dt))
    frames = [
        Frame(y=i.y, r=i.r, r_next=i.r_next, d=i.d, y_good=np.ones(2, bool), r_good=np.ones(2, bool)) for i in inputs
    ]
    times = _step_times(aug.step, inputs, n)
    times_c = _step_times(ctl.update, frames, n)
    times_p = _step_times(wood_berry_loops(dt).controller().update, frames, n)
    return {
        "augment": float(np.median(times)) / 1e3,
        "controller": float(np.median(times_c)) / 1e3,
        "pi_only": float(np.median(times_p)) / 1e3,
        "load": load,
        "state": aug.state.value,
        "controller_state": ctl.neural.state.value,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=110, help="training cycles of 900 min")
    ap.add_argument("--seeds", type=int, default=3, help="held-out test seeds (1..N)")
    ap.add_argument("--dt", type=float, default=1.0, help="sample period in minutes")
    ap.add_argument("--long-cycles", type=int, default=1000, help="long safety run (0: skip)")
    ap.add_argument("--adapt-cycles", type=int, default=20, help="training cycles on the mismatched plant")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument(
        "--rate-scale",
        type=float,
        default=None,
        help="learning-rate scale of 'trained (learning)' (default: neural.learning_rate_scale of "
        "config/woodberry-neural.yaml, else 1)",
    )
    args = ap.parse_args()
    dt = args.dt * 60.0
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(1, args.seeds + 1))
    loops = wood_berry_loops(dt)
    md: list[str] = [
        "# Control quality of the Lee & Park neural controller\n",
        f"Command: `PYTHONPATH=. python benchmarks/control_quality.py --cycles {args.cycles} "
        f"--seeds {args.seeds} --dt {args.dt:g} --long-cycles {args.long_cycles} "
        f"--adapt-cycles {args.adapt_cycles}"
        + (f" --rate-scale {args.rate_scale:g}" if args.rate_scale is not None else "")
        + "`\n",
        f"Wood-Berry column, sample period {args.dt:g} min, PI tunings of Wood & Berry, outputs "
        f"+/-2 lb/min. ISE ratios are `y1 / y2`, network (or DMC) over PI alone on the same plant "
        f"and scenario; held-out tests use seeds {seeds} (training used seed 0).\n",
    ]
    base = pi_baseline(PlantOptions(), loops, dt=dt)
    # "safe" below is the default preset of config/woodberry-neural.yaml (the feed-forward one);
    # "safe27" the 27-input safe preset it replaced, kept as the comparison
    safe_cfg = default_config(supervisor=SupervisorConfig(baseline=base))
    literal_cfg = NeuralConfig.preset_config("lee-park-2000")
    ff_cfg = NeuralConfig.preset_config("lee-park-2000-safe", supervisor=SupervisorConfig(baseline=base))
    prev_cfg = NeuralConfig.preset_config(PREVIOUS_PRESET, supervisor=SupervisorConfig(baseline=base))
    rate_scale = runtime_rate_scale() if args.rate_scale is None else args.rate_scale

    # -- learning curves -------------------------------------------------------------
    t0 = time.perf_counter()
    safe = train(PlantOptions(), loops, safe_cfg, args.cycles, dt=dt)
    train_wall = time.perf_counter() - t0
    literal = train(PlantOptions(), loops, literal_cfg, args.cycles, dt=dt)
    ff = train(PlantOptions(), loops, ff_cfg, args.cycles, dt=dt)
    prev = train(PlantOptions(), loops, prev_cfg, args.cycles, dt=dt)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharex=True)
    for i, ax in enumerate(axes):
        ax.semilogy(range(1, args.cycles + 1), safe.ise[:, i], label=f"PI + network ({DEFAULT_PRESET})")
        ax.semilogy(range(1, args.cycles + 1), prev.ise[:, i], label=f"PI + network ({PREVIOUS_PRESET})", alpha=0.7)
        ax.semilogy(range(1, args.cycles + 1), ff.ise[:, i], label="PI + network (lee-park-2000-safe)", alpha=0.7)
        ax.semilogy(range(1, args.cycles + 1), literal.ise[:, i], label="PI + network (literal)", alpha=0.7)
        ax.semilogy(range(1, args.cycles + 1), safe.ise_pi[:, i], "k--", label="PI alone")
        ax.set_title(f"ISE of y{i + 1} per 900-min training cycle")
        ax.set_xlabel("cycle")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(out / "learning_curve.png", dpi=110)
    plt.close(fig)
    marks = sorted({1, 10, 25, 50, args.cycles} & set(range(1, args.cycles + 1)))
    md.append("## Learning curve (training pattern, ISE ratio to PI alone of the same cycle)\n")
    md.append(
        f"`default` = `{DEFAULT_PRESET}` (the preset of config/woodberry-neural.yaml), `ff` = "
        f"`{PREVIOUS_PRESET}` (the previous default), `safe27` = `lee-park-2000-safe`, `literal` = `lee-park-2000`.\n"
    )
    md.append(
        table(
            [
                [
                    str(c),
                    fmt(safe.cycles[c - 1].ratio),
                    fmt(prev.cycles[c - 1].ratio),
                    fmt(ff.cycles[c - 1].ratio),
                    fmt(literal.cycles[c - 1].ratio),
                    safe.cycles[c - 1].state,
                ]
                for c in marks
            ],
            ["cycle", "default", "ff", "safe27", "literal", "default state"],
        )
    )
    md.append(
        f"\nDefault preset: {safe.augment.rollbacks} supervisor rollbacks, final state "
        f"{safe.augment.state.value}. Plot: `learning_curve.png`.\n"
    )

    # -- held-out tests ----------------------------------------------------------------
    untrained = NeuralController(safe_cfg, 2, 1, dt)
    untrained.freeze("benchmark")
    rows, ratios = (
        [],
        {
            k: {"servo": [], "regulatory": []}
            for k in ("untrained", "trained", "trained_learning", "ff_trained", "safe27_trained", "dmc")
        },
    )
    example: dict[str, dict[str, Trajectory]] = {}
    for kind, seed, sc in tests(seeds):
        pi = run(loops.controller(), plant(dt), sc)
        res = {
            "untrained": run(loops.controller(fresh_copy(untrained, False)), plant(dt), sc),
            "trained": run(loops.controller(fresh_copy(safe.augment, False)), plant(dt), sc),
            "trained_learning": run(loops.controller(fresh_copy(safe.augment, True, rate_scale)), plant(dt), sc),
            "ff_trained": run(loops.controller(fresh_copy(prev.augment, False)), plant(dt), sc),
            "safe27_trained": run(loops.controller(fresh_copy(ff.augment, False)), plant(dt), sc),
        }
        if DMC is not None:
            res["dmc"] = run(DMC(wood_berry_channels(), dt, 2, u_min=-2.0, u_max=2.0), plant(dt), sc)
        for k, traj in res.items():
            ratios[k][kind].append(traj.ise[:2] / pi.ise[:2])
        if seed == 1:
            example[kind] = {"pi": pi, **res}
        rows.append(
            [kind, str(seed), f"{pi.ise[0]:.3f} / {pi.ise[1]:.3f}"]
            + [fmt(res[k].ise[:2] / pi.ise[:2]) if k in res else "n/a" for k in ratios]
        )
    md.append("## Held-out tests (paper Figs. 3 and 4)\n")
    md.append(
        "Trained = after the training above, frozen; trained (learning) = continues to learn during the "
        f"test at {rate_scale:g} x the training rate (`neural.learning_rate_scale`, what `edge run` uses; "
        f"read from config/woodberry-neural.yaml unless --rate-scale is given); ff trained = the previous default `{PREVIOUS_PRESET}`, frozen; safe27 trained = the 27-input `lee-park-2000-safe` preset after the same training, frozen; DMC = exact model, "
        "measured-disturbance feed-forward (sim/dmc.py defaults).\n"
    )
    md.append(
        table(
            rows,
            [
                "test",
                "seed",
                "PI ISE",
                "untrained",
                "trained",
                "trained (learning)",
                "ff trained",
                "safe27 trained",
                "DMC",
            ],
        )
    )
    means = [
        [k] + [fmt(np.mean(ratios[k][kind], axis=0)) if ratios[k][kind] else "n/a" for kind in ("servo", "regulatory")]
        for k in ratios
    ]
    md.append("\n**Means over seeds (ratio to PI alone):**\n")
    md.append(table(means, ["controller", "servo", "regulatory"]))
    for kind, trajs in example.items():
        fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
        t = trajs["pi"].t / 60.0
        for i in range(2):
            axes[i].plot(t, trajs["pi"].r[:, i], "k:", label="setpoint")
            for k, style in (("pi", "C0"), ("untrained", "C2--"), ("trained", "C3"), ("dmc", "C4-.")):
                if k in trajs:
                    axes[i].plot(t, trajs[k].y[:, i], style, label=k, lw=1.2)
            axes[i].set_ylabel(f"y{i + 1} (mol%)")
        axes[0].legend(ncol=5, fontsize=8)
        axes[2].plot(t, trajs["pi"].d[:, 0], "k", label="feed d")
        axes[2].set_ylabel("d (lb/min)")
        axes[2].set_xlabel("time (min)")
        fig.suptitle(f"Held-out {kind} test, seed 1")
        fig.tight_layout()
        fig.savefig(out / f"heldout_{kind}.png", dpi=110)
        plt.close(fig)
    tr = example["servo"]["trained"]
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    t = tr.t / 60.0
    for i in range(2):
        axes[i].plot(t, tr.u[:, i], "k", label="U")
        axes[i].plot(t, tr.up[:, i] + tr.ui[:, i] + tr.ud[:, i], "C0", label="Uc (PI)")
        axes[i].plot(t, tr.un[:, i], "C3", label="Un (network)")
        axes[i].set_ylabel(f"u{i + 1} (lb/min)")
    axes[0].legend()
    axes[1].set_xlabel("time (min)")
    fig.suptitle("Trained controller, servo test seed 1: U = Uc + Un (paper Fig. 5)")
    fig.tight_layout()
    fig.savefig(out / "u_split.png", dpi=110)
    plt.close(fig)
    share = np.abs(tr.un).sum(axis=0) / (np.abs(tr.un).sum(axis=0) + np.abs(tr.u - tr.un).sum(axis=0))
    md.append(
        f"\nShare of |Un| in |Uc| + |Un| on the servo test (seed 1): u1 {share[0]:.2f}, u2 {share[1]:.2f}. "
        "Plots: `heldout_servo.png`, `heldout_regulatory.png`, `u_split.png`.\n"
    )

    # -- plant mismatch ----------------------------------------------------------------
    for gain, delay in ((1.3, 0.7), (0.7, 1.0)):
        mismatch(md, args, safe, safe_cfg, loops, dt, seeds, gain, delay)
    corruption_and_long_run(md, args, safe, safe_cfg, ff_cfg, literal_cfg, loops, dt, train_wall, prev_cfg)


def mismatch(md, args, safe, safe_cfg, loops, dt, seeds, gain, delay) -> None:  # type: ignore[no-untyped-def]
    md.append(f"## Plant mismatch: gains x{gain:g}, delays x{delay:g}\n")
    mm = PlantOptions(gain_scale=gain, delay_scale=delay)
    adapted = (
        train(mm, loops, safe_cfg, args.adapt_cycles, dt=dt, augment=fresh_copy(safe.augment, True))
        if args.adapt_cycles
        else None
    )
    rows, acc = [], {"net_learning": [], "net_adapted": [], "dmc": []}
    for kind, seed, sc in tests(seeds):
        pi = run(loops.controller(), plant(dt, gain, delay), sc)
        res = {"net_learning": run(loops.controller(fresh_copy(safe.augment, True)), plant(dt, gain, delay), sc)}
        if adapted is not None:
            res["net_adapted"] = run(loops.controller(fresh_copy(adapted.augment, True)), plant(dt, gain, delay), sc)
        if DMC is not None:
            res["dmc"] = run(DMC(wood_berry_channels(), dt, 2, u_min=-2.0, u_max=2.0), plant(dt, gain, delay), sc)
        for k, traj in res.items():
            acc[k].append(traj.ise[:2] / pi.ise[:2])
        rows.append(
            [kind, str(seed), f"{pi.ise[0]:.3f} / {pi.ise[1]:.3f}"]
            + [fmt(res[k].ise[:2] / pi.ise[:2]) if k in res else "n/a" for k in acc]
        )
    md.append(
        "Network trained on the nominal plant, learning during the test at the full training rate; 'adapted' = after "
        f"{args.adapt_cycles} more training cycles on the mismatched plant; DMC with the nominal model.\n"
    )
    md.append(table(rows, ["test", "seed", "PI ISE", "net (learning)", "net (adapted)", "DMC nominal model"]))
    md.append("\nMeans: " + ", ".join(f"{k} {fmt(np.mean(v, axis=0))}" for k, v in acc.items() if v) + "\n")


def corruption_and_long_run(
    md,
    args,
    safe,
    safe_cfg,
    safe27_cfg,
    literal_cfg,
    loops,
    dt,
    train_wall,  # type: ignore[no-untyped-def]
    prev_cfg,
) -> None:  # type: ignore[no-untyped-def]
    out: Path = args.out
    # -- weight corruption -------------------------------------------------------------
    md.append("## Robustness: 20 % of the weights corrupted mid-run\n")
    aug = fresh_copy(safe.augment, True)
    p = plant(dt)
    before = train(p, loops, safe_cfg, 3, dt=dt, augment=aug)
    rollbacks_before = aug.rollbacks
    rng = np.random.default_rng(42)
    for w in (aug.net.w1, aug.net.w2):
        mask = rng.random(w.shape) < 0.2
        w[mask] = rng.uniform(-safe_cfg.weight_max, safe_cfg.weight_max, size=mask.sum())
    after = train(before.plant, loops, safe_cfg, 10, dt=dt, augment=aug)
    rows = [[f"before {c.cycle}", fmt(c.ratio), c.state] for c in before.cycles]
    rows += [[f"after {c.cycle}", fmt(c.ratio), c.state] for c in after.cycles]
    md.append(
        "Training pattern, cycles before and after 20 % of W1 and W2 were set to random values in "
        f"+/-weight_max ({safe_cfg.weight_max}); learning and the supervisor stay on.\n"
    )
    md.append(table(rows, ["cycle", "ratio to PI", "state"]))
    md.append(f"\nSupervisor rollbacks after the corruption: {aug.rollbacks - rollbacks_before}.\n")

    # -- long run ------------------------------------------------------------------------
    if args.long_cycles:
        md.append(f"## Long run: {args.long_cycles} training cycles\n")
        rows = []
        fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharex=True)
        for name, cfg in (
            (DEFAULT_PRESET, safe_cfg),
            (PREVIOUS_PRESET, prev_cfg),
            ("lee-park-2000-safe", safe27_cfg),
            ("literal", literal_cfg),
        ):
            t1 = time.perf_counter()
            long = train(PlantOptions(), loops, cfg, args.long_cycles, dt=dt)
            ratio = long.ise / long.ise_pi
            worst = ratio.max(axis=0)
            over = int(np.sum(np.any(ratio > 1.1, axis=1)))
            rows.append(
                [
                    name,
                    fmt(ratio[-1]),
                    fmt(worst),
                    str(over),
                    f"{max(c.u_max for c in long.cycles):.3f}",
                    f"{max(c.y_max for c in long.cycles):.3f}",
                    long.augment.state.value,
                    str(long.augment.rollbacks),
                    f"{time.perf_counter() - t1:.0f}",
                ]
            )
            for i in range(2):
                axes[i].semilogy(ratio[:, i], label=name)
        for i in range(2):
            axes[i].axhline(1.1, color="k", ls="--", lw=0.8)
            axes[i].set_title(f"y{i + 1}: ISE / PI-only ISE per cycle")
            axes[i].set_xlabel("cycle")
        axes[0].legend()
        fig.tight_layout()
        fig.savefig(out / "long_run.png", dpi=110)
        plt.close(fig)
        md.append(
            table(
                rows,
                [
                    "scheme",
                    "last cycle",
                    "worst cycle",
                    "cycles > 1.1 x PI",
                    "max |U|",
                    "max |Y|",
                    "final state",
                    "rollbacks",
                    "wall s",
                ],
            )
        )
        md.append(
            "\nPI outputs are clamped to +/-2 lb/min by the PID, so U never leaves its limits; max |Y| is the "
            "largest deviation of a composition in the run. Plot: `long_run.png`.\n"
        )

    # -- cost ------------------------------------------------------------------------------
    cost = step_cost(dt, NeuralConfig())  # the 27-10-2 network the target is stated for
    cost_ff = step_cost(dt, default_config())
    cost_prev = step_cost(dt, NeuralConfig.preset_config(PREVIOUS_PRESET))
    size = lambda c: f"{NeuralController(c, 2, 1, dt).bpp.n_inputs}-{c.hidden}-2"  # noqa: E731
    md.append("## Cost\n")
    md.append(
        table(
            [
                ["neural step (learn + forward, 27-10-2), median", f"{cost['augment']:.1f} us"],
                ["controller step: 2 PI + neural, median", f"{cost['controller']:.1f} us"],
                ["controller step: 2 PI alone, median", f"{cost['pi_only']:.1f} us"],
                [
                    f"neural step, {DEFAULT_PRESET} ({size(safe_cfg)}, learn delays 1 / 2 samples), median",
                    f"{cost_ff['augment']:.1f} us",
                ],
                [f"controller step: 2 PI + {DEFAULT_PRESET}, median", f"{cost_ff['controller']:.1f} us"],
                [
                    f"neural step, {PREVIOUS_PRESET} ({size(prev_cfg)}, learn delay 1 sample), median",
                    f"{cost_prev['augment']:.1f} us",
                ],
                [f"training, {args.cycles} cycles at {args.dt:g} min (incl. PI-only shadow)", f"{train_wall:.1f} s"],
            ],
            ["what", "measured"],
        )
    )
    md.append("")
    states = {cost["state"], cost_ff["state"], cost_prev["state"]}
    md.append(
        f"\nStep costs: median of 10000 steps replaying inputs recorded on the training pattern, one run; "
        f"load average before the run {cost['load']:.2f}; network state after the timing {'/'.join(sorted(states))}.\n"
    )
    (out / "control_quality.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    print("\n".join(md))


if __name__ == "__main__":
    main()
