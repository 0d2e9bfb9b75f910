"""``edge train CONFIG --cycles N``: the paper's training on the simulator, then saved weights.

It repeats the 900-minute Lee & Park pattern (random setpoint steps on every loop plus
random feed steps) back to back on the configuration's simulated plant, as fast as
possible, with the configuration's PI loops and ``neural`` block; with ``--pattern-every N``
(or ``neural.training_pattern_every``; the flag wins) every N cycles run a new pattern
instead (``edge.training.train``); ``--cycles`` defaults to ``neural.training_cycles`` (110,
the paper's, unless the config says otherwise). Every cycle's ISE and the PI-only ISE of the same cycle
(same pattern) are shown as it goes and written to ``learning_curve.csv`` (with the cycle's
pattern index) / ``learning_curve.png``. The weights are saved atomically to
the configured ``neural.checkpoint`` (or ``--checkpoint``), which ``edge run`` loads.

Run again without ``--fresh``, it continues from that checkpoint, and with a new pattern
every N cycles it continues the pattern stream too: the checkpoint records, per ``--seed``,
how many blocks of that seed's stream the weights have trained on (``trained_patterns``), and
the next run starts at the first block not yet trained on, so it learns from new patterns
rather than the first run's again. Block b is the same pattern whatever N is, so a changed
``--pattern-every`` just goes on at that block (a run never resumes a block halfway); another
``--seed`` is another stream and goes on where that seed stopped (block 0 if never used);
``--pattern-every 0`` trains on the seed's own pattern, block 0, as ever. Output bounds and
credit weights stay those the checkpoint has (recorded by the run that made it).
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING

from edge.cli_args import int_in_range
from edge.errors import CheckpointError, ConfigError

if TYPE_CHECKING:
    from edge.neural.augment import NeuralController

log = logging.getLogger("edge.train")


_positive_int = int_in_range(1, 100_000, "cycles")
_pattern_every = int_in_range(0, 100_000, "cycles per pattern", " (0: one pattern for every cycle)")


def add_train_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the neural controller on the simulator (Lee & Park pattern)")
    p.add_argument("config", help="YAML configuration with a simulator driver and a neural block")
    p.add_argument(
        "--cycles",
        type=_positive_int,
        default=None,
        help="900-minute cycles (default: neural.training_cycles of the config, else 110, the paper's)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=1,
        help="seed of the training pattern (default 1); each seed's stream of patterns is continued separately",
    )
    p.add_argument(
        "--pattern-every",
        type=_pattern_every,
        default=None,
        help="a new training pattern every N cycles (the first is --seed's own); 0 repeats one pattern, the "
        "paper's scheme (default: neural.training_pattern_every of the config, else 0); continuing a checkpoint, "
        "the stream goes on at the first pattern it has not trained on",
    )
    p.add_argument("--checkpoint", help="where to save the weights (default: neural.checkpoint of the config)")
    p.add_argument(
        "--fresh", action="store_true", help="ignore an existing checkpoint: new weights, patterns from block 0"
    )
    p.add_argument("--out", help="folder for learning_curve.csv/png (default: the config's run.out_dir)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--sp-amplitude",
        type=_amplitude,
        default=None,
        help="setpoint step size of the pattern: one number or one per loop, comma-separated (default 1)",
    )
    p.add_argument(
        "--d-amplitude",
        type=_amplitude,
        default=None,
        help="disturbance step size of the pattern: one number or one per disturbance (default 0.5)",
    )
    p.set_defaults(handler=cmd_train)


def _amplitude(text: str) -> list[float]:
    """``0.5`` or ``0.1,0.1,1``: finite numbers >= 0 (argparse turns the ValueError into one line)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give a number or comma-separated numbers") from None
    if not values or any(not (math.isfinite(v) and v >= 0) for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: amplitudes must be finite and >= 0")
    return values


def _one_or_each(amplitude: float | list[float]) -> float | list[float]:
    """One number for every signal (``--sp-amplitude 0.5`` parses as a list of one), or a list of one per signal."""
    return amplitude[0] if isinstance(amplitude, list) and len(amplitude) == 1 else amplitude


def cmd_train(args: argparse.Namespace) -> int:
    import sys

    from drivers.simulator import SimulatorOptions
    from edge.config import driver_options, load_config
    from edge.errors import ScenarioError
    from edge.neural.augment import NeuralController
    from edge.neural.checkpoint import load_checkpoint, save_checkpoint
    from edge.training import PILoops, train
    from sim.scenarios import training_pattern

    cfg = load_config(args.config)
    if cfg.neural is None:
        raise ConfigError(f"{args.config}: no 'neural' block: nothing to train")
    sims = [(n, o) for n, o in driver_options(cfg).items() if isinstance(o, SimulatorOptions)]
    if not sims:
        raise ConfigError(f"{args.config}: training needs a simulator driver (the plant model to train on)")
    plant_opts = sims[0][1].plant
    rt = cfg.neural_runtime()
    assert rt is not None
    checkpoint = args.checkpoint or rt.checkpoint
    if checkpoint is None:
        raise ConfigError(f"{args.config}: set neural.checkpoint or pass --checkpoint PATH to keep the weights")
    loops = PILoops.from_config(cfg)  # the PI of `edge run`, every option included
    net_cfg = cfg.neural_network()
    augment = NeuralController(net_cfg, len(cfg.loops), len(cfg.disturbances), cfg.sample_period)
    # the command line's --pattern-every wins over the config's neural.training_pattern_every
    every = args.pattern_every if args.pattern_every is not None else rt.training_pattern_every
    continuing = not args.fresh and Path(checkpoint).exists() and load_checkpoint(checkpoint, augment)
    start = _first_block(checkpoint, augment, args.seed, every) if continuing else 0
    if augment.state.value != "LEARNING":
        # neural.initial_state is how `edge run` starts the network; edge train always learns
        augment.enable(learning=True, reason="edge train")
    # the pattern's step sizes: the command line's, else the simulator's `amplitudes` (the same
    # the config's own scenarios use), whose defaults are the paper's 1 and 0.5
    amp = sims[0][1].amplitudes
    outs, _, dists = plant_opts.signal_names()
    sp_amp = _one_or_each(args.sp_amplitude or amp.setpoints)
    d_amp = _one_or_each(args.d_amplitude or amp.disturbances)
    cycles = args.cycles if args.cycles is not None else rt.training_cycles  # the same for --cycles

    def patterns(index: int):
        try:
            return training_pattern(
                [f"r_{o}" for o in outs[: len(cfg.loops)]],
                dists,
                seed=args.seed,
                index=index,
                dt=cfg.sample_period,
                sp_amplitude=sp_amp,
                d_amplitude=d_amp,
            )
        except ScenarioError as exc:
            raise ConfigError(f"edge train: {exc}") from None

    pattern = None if every else patterns(0)
    if every:
        if start:
            before = f"{args.seed}.0" + (f"-{args.seed}.{start - 1}" if start > 1 else "")
            stream = f"{args.seed}.{start}, {args.seed}.{start + 1}, ... (after {before}; "
        else:
            stream = f"{args.seed}.0 (the pattern of seed {args.seed}), then {args.seed}.1, {args.seed}.2, ... ("
        # the checkpoint's commissioning data are kept (train() records only what the network lacks)
        scales = ": the checkpoint's, else from these patterns" if continuing else " from all of them"
        print(f"a new training pattern every {every} cycle(s): {stream}output bounds and credit weights{scales})")
    _report_dead_times(cfg, plant_opts)
    out_dir = Path(args.out or cfg.run.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    show = not args.no_progress and sys.stderr.isatty()
    bar = task = None
    if show:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        bar = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), transient=False
        )
        task = bar.add_task("training", total=cycles)
        bar.start()

    def progress(cycle, total) -> None:
        ratio = " ".join(f"{r:.2f}" for r in cycle.ratio)
        text = (
            f"cycle {cycle.cycle}/{total}"
            + (f" (pattern {args.seed}.{cycle.pattern})" if every else "")
            + "  ISE "
            + " ".join(f"{v:.2f}" for v in cycle.ise)
            + f"  vs PI x{ratio}  {cycle.state}"
        )
        if bar is not None and task is not None:
            bar.update(task, advance=1, description=text)
        elif cycle.cycle == 1 or cycle.cycle == total or cycle.cycle % 10 == 0:
            print(text, flush=True)

    try:
        result = train(
            plant_opts,
            loops,
            net_cfg,
            cycles,
            seed=args.seed,
            dt=cfg.sample_period,
            augment=augment,
            progress=progress,
            pattern=pattern,
            pattern_every=every,
            patterns=patterns if every else None,
            first_block=start,
        )
    finally:
        if bar is not None:
            bar.stop()
    # blocks start .. the last cycle's are trained on now (--pattern-every 0: block 0, the seed's own)
    done_now = result.cycles[-1].pattern + 1 if result.cycles else start
    augment.trained_patterns[args.seed] = max(augment.trained_patterns.get(args.seed, 0), done_now)
    save_checkpoint(checkpoint, augment, augment.fingerprint)
    names = [lp.pv for lp in cfg.loops]
    _write_curve(out_dir, names, result)
    first, last = result.cycles[0], result.cycles[-1]
    print(
        f"{len(result.cycles)} cycles in {result.wall_seconds:.1f} s; final state {last.state}, "
        f"rollbacks {last.rollbacks}"
    )
    for i, name in enumerate(names):
        # with several patterns two cycles' ISEs are not comparable: each is given with its own PI-only ISE
        was = f" (PI alone {first.ise_pi[i]:.3f}, ratio {first.ratio[i]:.2f})" if every else ""
        print(
            f"ISE {name}: cycle 1 {first.ise[i]:.3f}{was} -> cycle {last.cycle} {last.ise[i]:.3f} "
            f"(PI alone {last.ise_pi[i]:.3f}, ratio {last.ratio[i]:.2f})"
        )
    _report_credit(augment, result, names)
    print(f"weights saved to {checkpoint}; learning curve in {out_dir}/learning_curve.csv and .png")
    return 0


def _first_block(checkpoint: str, augment: NeuralController, seed: int, every: int) -> int:
    """After ``load_checkpoint``: the checkpoint's count of pattern blocks trained on, put on the
    augment (saved again with the new count), and the first block of this run: the first block of
    ``seed``'s stream not yet trained on (``--pattern-every 0``: 0, the seed's own pattern)."""
    from edge.neural.checkpoint import read_checkpoint, trained_patterns

    try:  # loaded, so readable; an invalid record is an error here: which patterns come next?
        augment.trained_patterns = trained_patterns(read_checkpoint(checkpoint)[0], checkpoint)
    except CheckpointError as exc:
        raise CheckpointError(f"{exc}: cannot tell which patterns come next; --fresh starts over") from None
    first = augment.trained_patterns.get(seed, 0) if every else 0
    what = f"patterns from block {first} ({seed}.{first})" if every else f"the pattern of seed {seed} (block 0)"
    print(f"continuing from {checkpoint}: {what}")
    return first


def _report_credit(augment, result, names) -> None:
    """The recorded data the network learns and acts with: its output bounds and, from the
    pulse-response matrix, how much of each Un_j's effect its own loop sees (docs/NEURAL.md)."""
    from edge.training import own_shares, pi_action_energy, pi_pulse_responses

    if not augment.safe:
        return
    bounds = " / ".join(f"{a:.3g}" for a in augment.alpha)
    print(f"network output bounds {bounds} ({augment.cfg.output_range}, {augment.output_range_source})")
    if augment.credit_raw is not None and augment.credit_energy is not None:
        h, e = augment.credit_raw, augment.credit_energy
    else:
        plant, loops = result.plant, result.loops
        if plant is None or loops is None or result.pattern is None:
            return
        h = pi_pulse_responses(plant, loops, horizon=augment.cfg.credit_horizon, full=True)
        e = pi_action_energy(plant, loops, result.pattern)
    shares = own_shares(h, e)
    text = " / ".join(f"{name} {v:.2f}" for name, v in zip(names, shares))
    # far below 0.5: learning loop by loop does not see most of what that Un does (credit: coupled)
    print(f"credit {augment.cfg.credit}; own loop's share of each Un's effect: {text}")


def _report_dead_times(cfg, plant_opts) -> None:
    """Each loop's dead time by an open-loop bump test on the simulator, beside the declared
    ``dead_time`` the neural learning delay is derived from (docs/NEURAL.md)."""
    from edge.training import estimate_dead_times

    found = estimate_dead_times(plant_opts, len(cfg.loops), dt=cfg.sample_period)
    for loop, t in zip(cfg.loops, found):
        declared = loop.dead_time
        if declared is None:
            note = "none declared: the learning delay is one sample; set loops[].dead_time"
        elif t <= declared < t + cfg.sample_period:
            note = f"declared {declared / 60:g} min: agrees to one sample"
        else:
            note = f"declared {declared / 60:g} min: DISAGREES with the bump test"
            log.warning("loop %s: declared dead_time %g min, bump test %g min", loop.name, declared / 60, t / 60)
        print(f"loop {loop.name}: bump-test dead time {t / 60:g} min ({note})")


def _write_curve(out_dir: Path, names: list[str], result) -> None:
    with (out_dir / "learning_curve.csv").open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(
            ["cycle", *[f"ise_{n}" for n in names], *[f"ise_pi_{n}" for n in names], "state", "rollbacks", "pattern"]
        )
        for c in result.cycles:
            w.writerow(
                [
                    c.cycle,
                    *[f"{v:.6g}" for v in c.ise],
                    *[f"{v:.6g}" for v in c.ise_pi],
                    c.state,
                    c.rollbacks,
                    c.pattern,
                ]
            )
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        cycles = [c.cycle for c in result.cycles]
        for i, n in enumerate(names):
            (line,) = ax.plot(cycles, [c.ise[i] for c in result.cycles], label=f"{n}: PI + network")
            pi = [c.ise_pi[i] for c in result.cycles]
            if not all(math.isnan(v) for v in pi):
                ax.plot(cycles, pi, "--", color=line.get_color(), lw=0.8, label=f"{n}: PI alone")
        ax.set_xlabel("training cycle (900 min each)")
        ax.set_ylabel("ISE per cycle")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out_dir / "learning_curve.png", dpi=110)
        plt.close(fig)
    except Exception as exc:  # a plot is a convenience
        log.warning("could not draw learning_curve.png: %s", exc)
