"""Choices of the fourth round's "coupled" topic (issue 12): how the neural controller's
error is credited on strongly coupled columns. Validation seeds only (1-8), training
pattern seed 0; never a test seed.

    nice -n 10 python benchmarks/choices/coupled.py                 # every variant, every column
    python benchmarks/choices/coupled.py --plants ogunnaike-ray --variants response,coupled

For each column (Wood-Berry 1 min, Ogunnaike-Ray, Vinante-Luyben, from their config/ YAMLs)
and each credit variant it trains the default preset (``lee-park-2000-ff2`` plus what the
YAML sets) for ``--cycles`` cycles of the training pattern, then runs the frozen network
with its performance guard on (the product's default) on the validation seeds of every test
kind the column has. Ratios are ISE / PI-alone ISE per output; the table gives the mean,
the worst test and how many tests have any output above 1.0. Writes
benchmarks/results/choices_coupled.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.control_quality import (
    DEFAULT_PRESET,
    GUARD_TRIPS,
    VALIDATION_SEEDS,
    Case,
    Controllers,
    _Recorder,
    evaluate,
    fresh_copy,
    from_config,
    net,
    run,
    wood_berry,
)
from edge.neural import NeuralConfig, NeuralController
from edge.training import pi_action_energy, pi_baseline, pi_pulse_responses, train

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_coupled.md"
PLANTS = ("wood-berry-1min", "ogunnaike-ray", "vinante-luyben")
EXTRA_PLANTS = ("wood-berry-3min",)  # only when asked for: the paper's period
# what each variant sets beside the preset (and the YAML)
VARIANTS: dict[str, dict[str, Any]] = {
    # the preset before this round: each loop's own pulse response, one alpha
    "response": {"credit": "response", "output_range": "alpha"},
    # the whole matrix, errors weighted by the PI-only P + D energy, one alpha
    "coupled": {"credit": "coupled", "output_range": "alpha"},
    # each output's bound from the PI's U span on the training pattern (fraction of it)
    "response, range 0.6": {"credit": "response", "output_range": "pattern", "output_fraction": 0.6},
    "coupled, range 0.6": {"credit": "coupled", "output_range": "pattern", "output_fraction": 0.6},
    "coupled, range 0.3": {"credit": "coupled", "output_range": "pattern", "output_fraction": 0.3},
    "coupled, range 1.0": {"credit": "coupled", "output_range": "pattern", "output_fraction": 1.0},
    # the same bound, never below the configured alpha
    "response, wider 0.6": {"credit": "response", "output_range": "wider", "output_fraction": 0.6},
    "coupled, wider 0.6": {"credit": "coupled", "output_range": "wider", "output_fraction": 0.6},
    "coupled, wider 0.4": {"credit": "coupled", "output_range": "wider", "output_fraction": 0.4},
    "coupled, wider 1.0": {"credit": "coupled", "output_range": "wider", "output_fraction": 1.0},
    "coupled, wider 0.6, 60 min": {
        "credit": "coupled",
        "output_range": "wider",
        "output_fraction": 0.6,
        "credit_horizon": "60 min",
    },
    "coupled, wider 0.6, 120 min": {
        "credit": "coupled",
        "output_range": "wider",
        "output_fraction": 0.6,
        "credit_horizon": "120 min",
    },
}
# experiments on the coupled credit, not options of the product: the recorded matrix altered
# before training (see ``prepared``), or a longer training; each on top of "coupled, wider 0.6"
EXPERIMENTS: dict[str, dict[str, Any]] = {
    "coupled, own-response scaling": {"alter": "own"},  # cross terms at their full weight
    "coupled, average with diagonal": {"alter": "average"},
    "coupled, energies from response norms": {"alter": "norm-energy"},  # E_i = sum_j ||H_ij||^2
    "coupled, range 0.6, 330 cycles": {"cycles": 330, "settings": VARIANTS["coupled, range 0.6"]},
    # a static decoupler from the open-loop bump-test gain matrix K: Un = K^-1 diag(K) V, the
    # network's output V_j meant to move y_j only (at steady state); credit through V's responses
    "decoupled V, response": {"decouple": True, "settings": VARIANTS["response, wider 0.6"]},
    "decoupled V, coupled": {"decouple": True},
}
for _name in EXPERIMENTS:
    VARIANTS[_name] = EXPERIMENTS[_name].get("settings", VARIANTS["coupled, wider 0.6"])


# what runs without --variants: every variant on the 3 x 3 column, the main ones on the others
MAIN = ["response", "coupled", "response, range 0.6", "response, wider 0.6", "coupled, wider 0.6"]
DEFAULT_VARIANTS = {
    "wood-berry-1min": MAIN,
    "vinante-luyben": MAIN,
    "ogunnaike-ray": list(VARIANTS),
    "wood-berry-3min": ["response", "response, wider 0.6"],
}


def case_of(name: str) -> Case:
    if name.startswith("wood-berry-"):
        return wood_berry(60.0 * float(name.removeprefix("wood-berry-").removesuffix("min")))
    return from_config(name)


def f3(v: np.ndarray) -> str:
    return " / ".join(f"{x:.3f}" for x in v)


def learning_step_us(case: Case, aug: NeuralController, n: int = 3000) -> float:
    """Median cost of one learning step (network acting and learning, credit included) on
    inputs recorded from the training pattern."""
    rec = _Recorder(fresh_copy(aug, True))
    run(case.loops.controller(rec), case.build(), case.pattern())
    a = fresh_copy(aug, True)
    t = np.empty(min(n, len(rec.seen)))
    for k in range(len(t)):
        t0 = time.perf_counter_ns()
        a.step(rec.seen[k])
        t[k] = time.perf_counter_ns() - t0
    return float(np.median(t)) / 1e3


def gain_matrix(case: Case, settle: float = 600 * 60.0) -> np.ndarray:
    """Open-loop steady-state gains u_j -> y_i from a unit step on each u_j (a bump test)."""
    n = case.n_loops
    k = np.zeros((n, n))
    for j in range(n):
        p = case.build()
        p.reset()
        u = np.zeros(p.n_inputs)
        u[j] = 1.0
        for _ in range(int(round(settle / case.dt))):
            y = p.step(u)
        k[:, j] = y[:n]
    return k


class Decoupled:
    """The network's outputs V mapped to Un = D V (D = K^-1 diag K), and the Un(k-1) it is told
    mapped back, so its target signal stays Up + Ud (an experiment, not a product option)."""

    def __init__(self, aug: NeuralController, d: np.ndarray) -> None:
        object.__setattr__(self, "aug", aug)
        object.__setattr__(self, "d", d)
        object.__setattr__(self, "d_inv", np.linalg.inv(d))

    def step(self, inputs: Any) -> np.ndarray | None:
        inputs.un_prev = self.d_inv @ inputs.un_prev
        v = self.aug.step(inputs)
        return None if v is None else self.d @ v

    def __getattr__(self, name: str) -> Any:
        return getattr(self.aug, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self.aug, name, value)


def decoupled(case: Case, cfg: NeuralConfig) -> tuple[NeuralController, np.ndarray]:
    """A fresh network with its credit and bounds recorded in V (Un = D V)."""
    k = gain_matrix(case)
    d = np.linalg.inv(k) @ np.diag(np.diag(k))
    p = case.build()
    aug = NeuralController(cfg, case.n_loops, case.n_dist, case.dt)
    h = np.einsum("ikm,kj->ijm", pi_pulse_responses(p, case.loops, horizon=cfg.credit_horizon, full=True), d)
    e = pi_action_energy(p, case.loops, case.pattern())
    n = case.n_loops
    aug.set_credit_responses(h if cfg.credit == "coupled" else h[np.arange(n), np.arange(n)], "simulator", energy=e)
    traj = run(case.loops.controller(), case.build(), case.pattern())
    v = traj.u[:, :n] @ np.linalg.inv(d).T
    aug.set_output_range(np.abs(v - v[0]).max(axis=0), "simulator")
    return aug, d


def prepared(case: Case, cfg: NeuralConfig, alter: str) -> NeuralController:
    """A fresh network whose coupled credit matrix is altered before training (experiments)."""
    p = case.build()
    aug = NeuralController(cfg, case.n_loops, case.n_dist, case.dt)
    h = pi_pulse_responses(p, case.loops, horizon=cfg.credit_horizon, full=True)
    e = pi_action_energy(p, case.loops, case.pattern())
    if alter == "norm-energy":
        e = (h * h).sum(axis=(1, 2))
    aug.set_credit_responses(h, "simulator", energy=e)
    m, n = aug.credit_matrix, case.n_loops
    assert m is not None and aug.credit_responses is not None
    idx = np.arange(n)
    if alter == "own":
        # the own loop's term exactly the diagonal rule, the others at their relative weight
        own = np.sqrt((h[idx, idx] ** 2).sum(axis=1))
        aug.credit_matrix = np.ascontiguousarray(
            (-h * (e[None, :] / (e[:, None] * own[None, :]))[:, :, None]).transpose(2, 0, 1)
        )
    elif alter == "average":
        diag = np.zeros_like(m)
        diag[:, idx, idx] = aug.credit_responses.T
        aug.credit_matrix = 0.5 * (m + diag)
    return aug


def run_variant(case: Case, variant: str, cycles: int, seeds: Sequence[int]) -> dict[str, Any]:
    base = pi_baseline(case.plant, case.loops, dt=case.dt)
    cfg = case.config(DEFAULT_PRESET, base, **VARIANTS[variant])
    exp = EXPERIMENTS.get(variant, {})
    cycles = int(exp.get("cycles", cycles))
    aug = prepared(case, cfg, exp["alter"]) if "alter" in exp else None
    d = None
    if exp.get("decouple"):
        aug, d = decoupled(case, cfg)
    t0 = time.perf_counter()
    wrapped = Decoupled(aug, d) if aug is not None and d is not None else aug
    res = train(case.plant, case.loops, cfg, cycles, dt=case.dt, pattern=case.pattern(), augment=wrapped)  # type: ignore[arg-type]
    wall = time.perf_counter() - t0
    if d is not None:
        res.augment = aug

    def make() -> Any:
        copy = fresh_copy(net(res), False)
        return case.loops.controller(Decoupled(copy, d) if d is not None else copy)

    controllers: Controllers = {variant: make}
    GUARD_TRIPS.clear()
    ratios, _, _ = evaluate(case, controllers, seeds)
    trips = GUARD_TRIPS.get((case.name, variant), 0)
    ratio_curve = np.array([c.ratio for c in res.cycles])
    cost = learning_step_us(case, net(res))
    return {
        "ratios": ratios[variant],
        "train_s": wall,
        "cycles": len(res.cycles),
        "rollbacks": net(res).rollbacks,
        "state": net(res).state.value,
        "worst_cycle": float(ratio_curve.max()) if len(ratio_curve) else float("nan"),
        "last_cycle": ratio_curve[-1] if len(ratio_curve) else np.array([]),
        "trips": trips,
        "cost": cost,
    }


def parse(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", default=",".join(PLANTS), help="columns to run (comma-separated)")
    ap.add_argument("--variants", default="", help="variants (';'-separated; default: DEFAULT_VARIANTS)")
    ap.add_argument("--cycles", type=int, default=110, help="training cycles of 900 min")
    ap.add_argument("--seeds", type=int, default=len(VALIDATION_SEEDS), help="validation seeds per kind (1-8)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    args.plants = [p for p in args.plants.split(",") if p]
    args.variants = [v.strip() for v in args.variants.split(";") if v.strip()]
    for v in args.variants:
        if v not in VARIANTS:
            ap.error(f"unknown variant {v!r} (known: {', '.join(VARIANTS)})")
    for p in args.plants:
        if p not in PLANTS + EXTRA_PLANTS:
            ap.error(f"unknown plant {p!r} (known: {', '.join(PLANTS + EXTRA_PLANTS)})")
    return args


def main(argv: Sequence[str] | None = None) -> None:
    args = parse(argv)
    seeds = VALIDATION_SEEDS[: args.seeds]
    t0 = time.perf_counter()
    lines = [
        "# Choices, fourth round: credit on coupled columns (validation seeds only)\n",
        "Command: `" + " ".join(["nice -n 10 python benchmarks/choices/coupled.py", *sys.argv[1:]]) + "`\n",
        f"Validation seeds {seeds}, training pattern seed 0, {args.cycles} cycles; frozen network, guard on. "
        "Ratios ISE / PI-alone ISE per output (`y1 / y2 / ...`): mean over the seeds, worst test, tests with "
        "any output above 1.0.\n",
    ]
    for plant in args.plants:
        case = case_of(plant)
        lines.append(f"## {plant}\n")
        rows = [
            "| variant | test | mean | worst | tests > 1.0 |",
            "|---|---|---|---|---|",
        ]
        notes = []
        for variant in args.variants or DEFAULT_VARIANTS[plant]:
            r = run_variant(case, variant, args.cycles, seeds)
            for kind, arr in r["ratios"].items():
                over = int(np.sum(np.any(arr > 1.0, axis=1)))
                rows.append(
                    f"| {variant} | {kind} | {f3(arr.mean(axis=0))} | {f3(arr.max(axis=0))} | {over} / {len(arr)} |"
                )
            notes.append(
                f"- {variant}: training {r['cycles']} cycles {r['train_s']:.1f} s, {r['rollbacks']} rollbacks, final state {r['state']}, "
                f"worst training cycle {r['worst_cycle']:.3f} x PI, last {f3(r['last_cycle'])}; guard tripped in "
                f"{r['trips']} tests; learning step {r['cost']:.1f} us (median)"
            )
            print(plant, variant, {k: f3(a.mean(axis=0)) for k, a in r["ratios"].items()}, flush=True)
        lines += rows + [""] + notes + [""]
    lines.append(f"Wall time {time.perf_counter() - t0:.0f} s.\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines), encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
