"""Fourth round, topic "servo": Wood-Berry servo with ``lee-park-2000-ff2`` (issue 12).

Trains the default preset and variants of it (the network's inputs, lags, eta, hidden size,
training budget, leakage on the setpoint path) on training pattern seed 0 and evaluates each
trained network, frozen with the guard on (the product's default), on the validation seeds
1-8 (``VALIDATION_SEEDS``): servo, regulatory and mixed, ratio to PI alone, at 1 and 3 min.
Never a test seed. Writes ``benchmarks/results/choices_servo.md``.

    nice -n 10 python benchmarks/choices/servo.py            # every variant
    nice -n 10 python benchmarks/choices/servo.py --only base,cycles220
    nice -n 10 python benchmarks/choices/servo.py --quick    # 2 validation seeds, 20 cycles (smoke)
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.control_quality import (
    DEFAULT_PRESET,
    VALIDATION_SEEDS,
    Case,
    evaluate,
    fresh_copy,
    from_config,
    net,
    run,
    wood_berry,
)
from edge.training import pi_baseline, train

LAGS = [0, 1 / 3, 2 / 3, 1, 4 / 3, 5 / 3, 2, 3, 4, 5, 6, 7]  # the preset's lag_ages
OUT = Path(__file__).resolve().parents[1] / "results" / "choices_servo.md"
CYCLES = 110


@dataclass
class Variant:
    """A preset variant: settings beside the preset, and training cycles."""

    name: str
    note: str
    settings: dict[str, Any] = field(default_factory=dict)
    cycles: int = CYCLES
    periods: tuple[float, ...] = (1.0, 3.0)


OLD = {"dr_scale": 1.0, "lag_unit": "eta_period"}  # lee-park-2000-ff2 as shipped before this round
VARIANTS: list[Variant] = [
    Variant("before", "`lee-park-2000-ff2` before this round (`dr_scale` 1), 110 cycles", OLD),
    Variant(
        "ff2",
        "**`lee-park-2000-ff2` now**: `dr_scale: period` (sqrt(eta_period / dt): 1.73 at 1 min, 1 at 3 min), "
        "`lag_unit: dead_time` (the largest declared loop dead time: 3 min on Wood-Berry)",
    ),
    # what limits servo: training budget
    Variant("before-c220", "before, 220 training cycles", OLD, cycles=220),
    Variant("before-c440", "before, 440 training cycles", OLD, cycles=440, periods=(1.0,)),
    Variant("ff2-c220", "ff2, 220 training cycles", cycles=220),
    # rate, leakage, size
    Variant("eta6", "before, eta 0.006 (was 0.004)", {**OLD, "eta": 0.006}),
    Variant("eta8", "before, eta 0.008", {**OLD, "eta": 0.008}, periods=(1.0,)),
    Variant("rdecay1e-4", "before, decay on the r path 1e-4 (was 3e-4)", {**OLD, "decay_by_signal": {"r": 1e-4}}),
    Variant("rdecay0", "before, r path decays like the rest (2e-5)", {**OLD, "decay_by_signal": {}}, periods=(1.0,)),
    Variant(
        "rdecay1e-4-eta6", "before, r decay 1e-4, eta 0.006", {**OLD, "decay_by_signal": {"r": 1e-4}, "eta": 0.006}
    ),
    Variant("wdecay0", "before, no decay except 3e-4 on r", {**OLD, "weight_decay": 0.0}, periods=(1.0,)),
    Variant("ff2-rd1e-4", "ff2, r decay 1e-4", {"decay_by_signal": {"r": 1e-4}}),
    Variant("hidden20", "before, 20 hidden", {**OLD, "hidden": 20}, periods=(1.0,)),
    # input scaling: the step-onset path (dr) against the levels (r)
    Variant("dr2", "dr_scale 2 (any period)", {"dr_scale": 2.0}),
    Variant("dr3", "dr_scale 3", {"dr_scale": 3.0}, periods=(1.0,)),
    Variant("dr4", "dr_scale 4", {"dr_scale": 4.0}, periods=(1.0,)),
    Variant("dr2-c220", "dr_scale 2, 220 cycles", {"dr_scale": 2.0}, cycles=220, periods=(1.0,)),
    Variant(
        "dr2-rd1e-4", "dr_scale 2, r decay 1e-4", {"dr_scale": 2.0, "decay_by_signal": {"r": 1e-4}}, periods=(1.0,)
    ),
    Variant("dr2-eta3", "dr_scale 2, eta 0.003", {"dr_scale": 2.0, "eta": 0.003}, periods=(1.0,)),
    Variant("dr2-h20", "dr_scale 2, 20 hidden", {"dr_scale": 2.0, "hidden": 20}, periods=(1.0,)),
    Variant(
        "r-span2",
        "before, span.r 2 (levels half as large, dr kept)",
        {**OLD, "span": {"r": 2.0, "dr": 1.0}},
        periods=(1.0,),
    ),
    Variant(
        "r-span0.5", "before, span.r 0.5 (levels and dr twice as large)", {**OLD, "span": {"r": 0.5}}, periods=(1.0,)
    ),
    # the output bound (the paper's actuator constraint): is Un clipped at alpha?
    Variant("dr3-alpha0.3", "dr_scale 3, alpha 0.3", {"dr_scale": 3.0, "alpha": 0.3}, periods=(1.0,)),
    Variant("dr3-alpha0.4", "dr_scale 3, alpha 0.4", {"dr_scale": 3.0, "alpha": 0.4}, periods=(1.0,)),
    Variant("dr3-alpha0.3-0.2", "dr_scale 3, alpha [0.3, 0.2]", {"dr_scale": 3.0, "alpha": [0.3, 0.2]}, periods=(1.0,)),
    # lags
    Variant(
        "lags-dense9",
        "before, lags every 1/3 up to 3 eta_periods, then 4-7",
        {**OLD, "lag_ages": [i / 3 for i in range(10)] + [4, 5, 6, 7]},
    ),
    Variant("lags-long", "before, lags up to 10 eta_periods", {**OLD, "lag_ages": LAGS + [8, 9, 10]}, periods=(1.0,)),
    # the lag unit: fixed (eta_period, 3 min) or derived from the loops' declared dead times
    Variant("unit-eta", "ff2 with the fixed rule `lag_unit: eta_period` (3 min)", {"lag_unit": "eta_period"}),
    Variant("unit-mean-dt", "ff2, lag unit 2 min (the mean of the loops' dead times)", {"lag_unit": "2 min"}),
    Variant("unit-min-dt", "ff2, lag unit 1 min (the smallest dead time)", {"lag_unit": "1 min"}),
    Variant("unit-4.5", "ff2, lag unit 4.5 min", {"lag_unit": "4.5 min"}),
    # the network's initial weights
    Variant("before-seed1", "before, network init seed 1", {**OLD, "seed": 1}),
    Variant("ff2-seed1", "ff2, network init seed 1", {"seed": 1}),
    Variant("before-seed2", "before, network init seed 2", {**OLD, "seed": 2}, periods=(1.0,)),
    Variant("ff2-seed2", "ff2, network init seed 2", {"seed": 2}, periods=(1.0,)),
]


OTHER = ("vinante-luyben", "ogunnaike-ray")  # lag_unit on the other columns (their configs' period)


@dataclass
class Row:
    variant: str
    period: float
    ratios: dict[str, np.ndarray]
    train_s: float
    worst_cycle: float
    last_cycle: np.ndarray
    rollbacks: int
    state: str
    extra: dict[str, Any] = field(default_factory=dict)


def run_variant(
    v: Variant, dt_min: float, seeds: Sequence[int], cycles: int | None = None, plant: str = "wood-berry"
) -> Row:
    case: Case = wood_berry(dt_min * 60.0) if plant == "wood-berry" else from_config(plant)
    base = pi_baseline(case.plant, case.loops, dt=case.dt)
    cfg = case.config(DEFAULT_PRESET, base, **v.settings)
    n = cycles if cycles is not None else v.cycles
    t0 = time.perf_counter()
    res = train(case.plant, case.loops, cfg, n, dt=case.dt, pattern=case.pattern())
    wall = time.perf_counter() - t0
    trained = net(res)
    controllers: dict[str, Callable[[], Any]] = {"net": lambda: case.loops.controller(fresh_copy(trained, False))}
    ratios, _, _ = evaluate(case, controllers, seeds)
    worst = max(float(np.max(c.ratio)) for c in res.cycles)
    name = v.name if plant == "wood-berry" else f"{plant}: {v.name}"
    row = Row(
        name, case.dt / 60.0, ratios["net"], wall, worst, res.cycles[-1].ratio, trained.rollbacks, trained.state.value
    )
    row.extra["net"] = trained
    return row


def dead_time_floor(dt_min: float, seeds: Sequence[int]) -> np.ndarray:
    """Share of PI's servo ISE no action after a step's announcement can reach, per output.

    The network learns a causal feed-forward that sees a step one sample ahead (R(k+1)); an
    action at that sample reaches loop i's output only after its dead time (1 / 3 min on
    Wood-Berry), so the error of the first floor(dead time / dt) samples at the new setpoint
    is the PI's whatever Un does: a lower bound on the servo ratio of any such feed-forward,
    whatever its size. (It leaves out the bound |Un| <= alpha and the cross channels.)
    """
    case = wood_berry(dt_min * 60.0)
    dead = (1.0, 3.0)  # the loops' declared dead times in config/woodberry-neural.yaml
    shares = []
    for seed in seeds:
        pi = run(case.loops.controller(), case.build(), case.scenario("servo", seed))
        e2 = ((pi.r - pi.y)[:, :2]) ** 2
        mask = np.zeros_like(e2, dtype=bool)
        for k, change in enumerate(np.diff(pi.r[:, :2], axis=0)):
            for i in range(2):
                if change[i] != 0:
                    mask[k + 1 : k + 1 + int(np.floor(dead[i] / dt_min + 1e-9)), i] = True
        shares.append((e2 * mask).sum(axis=0) / e2.sum(axis=0))
    return np.mean(shares, axis=0)


def diagnose(trained: Any, dt_min: float, seeds: Sequence[int]) -> list[str]:
    """Where the servo error of a trained network is, and whether Un is at its bound there."""
    case = wood_berry(dt_min * 60.0)
    early = int(round(5.0 / dt_min))  # the first 5 min after a step of the loop's own setpoint
    ise = np.zeros((2, 2, 2))  # [net / pi, loop, early / later]
    at_bound_kick, at_bound_all, kicks, samples = np.zeros(2), np.zeros(2), np.zeros(2), 0
    largest = np.zeros(2)
    alpha = np.asarray(trained.alpha)
    for seed in seeds:
        sc = case.scenario("servo", seed)
        pi = run(case.loops.controller(), case.build(), sc)
        nn = run(case.loops.controller(fresh_copy(trained, False)), case.build(), sc)
        bound = np.abs(nn.un[:, :2]) >= 0.9 * alpha
        at_bound_all += bound.sum(axis=0)
        largest = np.maximum(largest, np.abs(nn.un[:, :2]).max(axis=0) / alpha)
        samples += len(nn.t)
        change = np.diff(nn.r[:, :2], axis=0)
        for i in range(2):
            steps = [k + 1 for k in range(len(change)) if change[k, i] != 0] + [len(nn.t)]
            for s0, s1 in zip(steps, steps[1:]):
                for j, tr in enumerate((nn, pi)):
                    e2 = (tr.r[:, i] - tr.y[:, i]) ** 2
                    ise[j, i, 0] += e2[s0 : min(s1, s0 + early)].sum()
                    ise[j, i, 1] += e2[min(s1, s0 + early) : s1].sum()
                at_bound_kick[i] += bound[s0 - 1 : s0 + 2, i].sum()  # the announcement and the 2 samples after
                kicks[i] += 3
    lines = [
        f"Where the servo error is ({dt_min:g} min, the network of the row named, validation servo tests): "
        "ISE of each output from the first sample at its own new setpoint to 5 min later, and from then to the "
        "next own step, network / PI alone; share of samples with |Un| >= 0.9 alpha in the 3 samples from a step's "
        "announcement vs in all samples.\n",
        "| output | first 5 min: net / PI (ratio) | later: net / PI (ratio) | share of the net's ISE in the first 5 min "
        "| \\|Un\\| >= 0.9 alpha: after an own step / overall | largest \\|Un\\| / alpha |",
        "|---|---|---|---|---|---|",
    ]
    for i in range(2):
        n0, n1, p0, p1 = ise[0, i, 0], ise[0, i, 1], ise[1, i, 0], ise[1, i, 1]
        lines.append(
            f"| y{i + 1} | {n0:.1f} / {p0:.1f} ({n0 / p0:.3f}) | {n1:.1f} / {p1:.1f} ({n1 / p1:.3f}) | "
            f"{n0 / (n0 + n1):.2f} | {at_bound_kick[i] / kicks[i]:.2f} / {at_bound_all[i] / samples:.3f} | {largest[i]:.2f} |"
        )
    return lines


def f3(v: np.ndarray) -> str:
    return " / ".join(f"{x:.3f}" for x in v)


def kind(r: Row, name: str) -> str:
    return f3(r.ratios[name].mean(0)) if name in r.ratios else "-"


def table(rows: list[Row], notes: dict[str, str]) -> str:
    head = "| variant | period | servo | regulatory | mixed | tests > 1.0 | worst val. test | worst / last training cycle | train s | note |"
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        allr = np.concatenate([r.ratios[k] for k in r.ratios])
        over = int(np.sum(np.any(allr > 1.0, axis=1)))
        lines.append(
            f"| {r.variant} | {r.period:g} min | {kind(r, 'servo')} | {kind(r, 'regulatory')} | "
            f"{kind(r, 'mixed')} | {over} of {allr.shape[0]} | {allr.max():.3f} | "
            f"{r.worst_cycle:.3f} / {f3(r.last_cycle)} ({r.rollbacks} rb, {r.state}) | {r.train_s:.1f} | {notes.get(r.variant, '')} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="", help="comma-separated variant names (default: all)")
    ap.add_argument("--periods", default="", help="comma-separated sample periods in min (default: each variant's)")
    ap.add_argument("--other", action="store_true", help="also the lag_unit variants on the other two columns")
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 validation seeds, 20 cycles")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    chosen = [v for v in VARIANTS if not args.only or v.name in args.only.split(",")]
    seeds = VALIDATION_SEEDS[:2] if args.quick else VALIDATION_SEEDS
    t0 = time.perf_counter()
    rows: list[Row] = []
    for v in chosen:
        periods = tuple(float(p) for p in args.periods.split(",")) if args.periods else v.periods
        for p in periods:
            row = run_variant(v, p, seeds, 20 if args.quick else None)
            rows.append(row)
            print(table([row], {}).splitlines()[-1], flush=True)
    if args.other or not args.only:
        for plant in OTHER:
            for v in VARIANTS:
                if v.name in ("before", "ff2", "unit-eta"):
                    row = run_variant(v, 1.0, seeds, 20 if args.quick else None, plant=plant)
                    rows.append(row)
                    print(table([row], {}).splitlines()[-1], flush=True)
    floors = {p: dead_time_floor(p, seeds) for p in (1.0, 3.0)}
    diag: list[str] = []
    for r in rows:
        if r.variant in ("before", "ff2") and r.period == 1.0:
            diag += [f"**{r.variant}**:\n", *diagnose(r.extra["net"], 1.0, seeds), ""]
    wall = time.perf_counter() - t0
    cmd = "nice -n 10 python benchmarks/choices/servo.py " + " ".join(argv if argv is not None else sys.argv[1:])
    notes = {v.name: v.note for v in chosen}
    text = [
        "# Choices for the servo topic (issue 12, fourth round)\n",
        f"Command: `{cmd.strip()}`; wall time {wall:.0f} s. Wood-Berry, training pattern seed 0, trained "
        f"network frozen with the guard on, validation seeds {list(seeds)} (servo, regulatory, mixed); ratio of ISE "
        "to PI alone, mean over the seeds, `y1 / y2`. No test seed is run.\n",
        table(rows, notes),
        "",
        "Dead-time floor of the servo ratio (share of PI's servo ISE in the samples no action after a step's "
        "announcement can reach: the first floor(dead time / dt) samples at the new setpoint, dead times 1 / 3 min; "
        "any causal feed-forward with one sample of preview, of any size, stays above it): "
        + "; ".join(f"{p:g} min {f3(v)}" for p, v in floors.items())
        + ".",
        "",
        *diag,
        "Other columns (`ogunnaike-ray` mixed/servo/regulatory as its benchmark; `vinante-luyben` servo only): "
        "rows named `plant: variant` above; for `vinante-luyben` only the servo column is a test (the others repeat it).",
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(text), encoding="utf-8")
    print(f"wrote {args.out} ({wall:.0f} s)")


if __name__ == "__main__":
    main()
