"""Choices of the fourth round's "adapt" topic (issue 12): learning after the plant changes.

Wood-Berry at 1 min, the trained default network (``lee-park-2000-ff2`` with the settings of
config/woodberry-neural.yaml, 110 cycles of training pattern seed 0). Everything here runs on
data no report uses: adaptation windows on training patterns with seeds 2 and 3 (the
benchmark's report uses a seed no choice has seen), plant changes other than the report's
(gains x1.2 with delays x0.8, gains x0.8, time constants x1.3), and servo / regulatory /
mixed tests on the validation seeds 1-8. Never a test seed.

    nice -n 10 python benchmarks/choices/adapt.py            # everything (a few minutes)
    python benchmarks/choices/adapt.py --quick               # one change, one pattern seed, 3 seeds

Sections: (1) the plant-change detector's largest mismatch per test on the nominal plant
(false detections) and on the changed plants; (2) adaptation windows: the change at window 1,
five 900-min windows, learning at the runtime rate with the detector off, with its boost at
several factors, against the same network frozen and one retrained on the changed plant;
(3) servo tests on the changed plant after the windows against the exact-model DMC that keeps
the nominal model; (4) learning on during ordinary tests (no change) vs frozen. Writes
benchmarks/results/choices_adapt.md.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.control_quality import (
    DEFAULT_PRESET,
    DMC,
    VALIDATION_SEEDS,
    WINDOW,
    Case,
    Controllers,
    _Recorder,
    evaluate,
    f3,
    fresh_copy,
    net,
    run,
    runtime_rate_scale,
    table,
    wood_berry,
)
from edge.neural import NeuralController
from edge.training import pi_baseline, pi_pulse_responses, train
from sim.plant import PlantChange, wood_berry_channels
from sim.plant_config import PlantChangeSpec, PlantOptions

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_adapt.md"
CHANGES: dict[str, dict[str, float]] = {
    "gains x1.2, delays x0.8": {"gain": 1.2, "delay": 0.8},
    "gains x0.8": {"gain": 0.8},
    "time constants x1.3": {"tau": 1.3},
}
PATTERN_SEEDS = (2, 3)
THRESHOLDS = (0.005, 0.01, 0.02, 0.05)  # adapt.threshold candidates
NOISE = (0.01, 0.03)  # measurement noise (std, mol%) on the nominal plant: what raises the residual there
BOOSTS = (0.66, 1.0)  # adapt.rate_scale: the rate after a detection, x the training rate
RUNTIME_RATES = (0.33, 0.1)  # neural.learning_rate_scale: the rate of ordinary operation


def with_adapt(aug: NeuralController, enabled: bool, boost: float | None = None) -> NeuralController:
    """The network with its detector on or off (and another boosted rate), nothing else changed."""
    a = copy.deepcopy(aug)
    assert a.adapt is not None
    a.adapt.reconfigure(
        a.adapt.cfg.model_copy(update={"enabled": enabled, **({"rate_scale": boost} if boost is not None else {})})
    )
    return a


def largest_mismatch(case: Case, aug: NeuralController, kw: dict[str, float], kind: str, seed: int) -> float:
    """The detector's largest mismatch (any loop, any judged window) over one test, network frozen."""
    a = fresh_copy(aug, False)
    assert a.adapt is not None
    seen: list[float] = []
    judge = a.adapt._judge

    def watch() -> Any:
        v = judge()
        if v is not None and np.any(np.isfinite(v.mismatch)):
            seen.append(float(np.nanmax(v.mismatch)))
        return v

    a.adapt._judge = watch  # type: ignore[method-assign]
    kw = dict(kw)
    noise = kw.pop("noise", 0.0)
    floor = kw.pop("floor", 0.0)
    if floor:
        a.adapt.reconfigure(a.adapt.cfg.model_copy(update={"noise_floor": floor}))
    if noise:  # measured noise (seeded per test) on the nominal or the changed plant
        spec = [PlantChangeSpec.model_validate({"at": "0 s", **kw})] if kw else []
        plant = PlantOptions(noise_std=noise, seed=seed, changes=spec).build(case.dt)
    else:
        plant = case.build([PlantChange(0.0, **kw)] if kw else [])
    run(case.loops.controller(a), plant, case.scenario(kind, seed))
    return max(seen) if seen else float("nan")


def frozen_copy(case: Case, aug: NeuralController) -> Any:
    """A maker of PI + a frozen fresh copy of ``aug`` (one per test)."""
    return lambda: case.loops.controller(fresh_copy(aug, False))


def windows_of(
    case: Case, aug: NeuralController, kw: dict[str, float], seed: int, windows: int
) -> tuple[np.ndarray, NeuralController]:
    """ISE / PI ratio per 900-min window, the change at the start of window 1."""
    r = train(
        case.build([PlantChange(WINDOW, **kw)]),
        case.loops,
        aug.cfg,
        windows + 1,
        dt=case.dt,
        augment=aug,
        pattern=case.pattern(seed),
    )
    return r.ise / r.ise_pi, aug


def causes(
    case: Case,
    trained: NeuralController,
    changes: dict[str, dict[str, float]],
    pattern_seeds: Sequence[int],
    windows: int,
) -> list[str]:
    """Learning from window 0 at fixed rates (x the training rate), with the credit responses
    re-recorded on the changed plant (an oracle: a unit could only estimate them) and without
    weight decay; the detector off throughout. Last window vs frozen, %."""
    rows = []
    for cname, kw in changes.items():
        changed = case.build([PlantChange(0.0, **kw)])
        h_new = pi_pulse_responses(changed, case.loops, horizon=trained.cfg.credit_horizon)
        for seed in pattern_seeds:
            frozen, _ = windows_of(case, with_adapt(fresh_copy(trained, False), False), kw, seed, windows)
            row = [cname, str(seed)]
            first = []
            for scale, oracle, no_decay in ((0.33, False, False), (1.0, False, False), (3.0, False, False),
                                            (1.0, True, False), (1.0, False, True)):  # fmt: skip
                a = with_adapt(fresh_copy(trained, True, scale), False)
                if oracle:
                    a.set_credit_responses(h_new, "changed plant (oracle)")
                if no_decay:
                    a.decay_keep, a._decay_w1 = 1.0, 1.0
                w, _ = windows_of(case, a, kw, seed, windows)
                gain = (w[-1] / frozen[-1] - 1) * 100
                row.append(f"{gain[0]:+.0f} / {gain[1]:+.0f} ({a.rollbacks} rb)")
                first.append(w[0].max())
            row.append(f"{frozen[0].max():.3f}; " + ", ".join(f"{v:.2f}" for v in first[:3]))
            rows.append(row)
    head = ["change", "pattern", "0.33", "1.0", "3.0", "1.0, credit re-recorded (oracle)", "1.0, no decay"]
    return [
        "## 0. Why learning gains little: fixed rates from window 0, detector off\n",
        "Last window vs frozen, % `y1 / y2` (supervisor rollbacks); last column: window 0 (nominal plant, a new "
        "pattern), worst output x PI: frozen; at 0.33, 1.0, 3.0.\n",
        table(rows, head + ["window 0: frozen; 0.33, 1.0, 3.0"]),
        "",
    ]


def cost(case: Case, trained: NeuralController, n: int = 10000, cycles: int = 20) -> list[str]:
    """Per-sample cost of the detector (medians, the same recorded inputs, alternating) and
    the training time with and without it."""
    rec = _Recorder(fresh_copy(trained, True, 0.33))
    run(case.loops.controller(rec), case.build(), case.pattern(2))
    inputs = rec.seen
    nets = {
        "detector on": fresh_copy(trained, True, 0.33),
        "detector off": with_adapt(fresh_copy(trained, True, 0.33), False),
    }
    samples: dict[str, list[float]] = {k: [] for k in nets}
    for k in range(n):
        for name, a in nets.items():
            t = time.perf_counter_ns()
            a.step(inputs[k % len(inputs)])
            samples[name].append((time.perf_counter_ns() - t) / 1e3)
    walls: dict[str, float] = {}
    for name, enabled in (("detector on", True), ("detector off", False)):
        cfg = case.config(DEFAULT_PRESET, pi_baseline(case.plant, case.loops, dt=case.dt), adapt={"enabled": enabled})
        start = time.perf_counter()
        train(case.plant, case.loops, cfg, cycles, dt=case.dt, pattern=case.pattern())
        walls[name] = time.perf_counter() - start
    return [
        "## 5. Cost\n",
        table(
            [[k, f"{np.median(v):.1f}", f"{walls[k]:.1f}"] for k, v in samples.items()],
            ["network", "neural step, median us", f"training {cycles} cycles, s (recording included)"],
        ),
        "",
    ]


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one change, one pattern seed, validation seeds 1-3")
    ap.add_argument("--cycles", type=int, default=110, help="training cycles of the default network")
    ap.add_argument("--windows", type=int, default=5)
    ap.add_argument("--out", type=Path, default=OUT)
    return ap.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> None:
    args = parse(argv)
    t0 = time.perf_counter()
    case = wood_berry(60.0)
    rate = runtime_rate_scale()
    changes = dict(list(CHANGES.items())[:1]) if args.quick else CHANGES
    pattern_seeds = PATTERN_SEEDS[:1] if args.quick else PATTERN_SEEDS
    seeds = VALIDATION_SEEDS[:3] if args.quick else VALIDATION_SEEDS
    base = pi_baseline(case.plant, case.loops, dt=case.dt)
    cfg = case.config(DEFAULT_PRESET, base)
    trained = net(train(case.plant, case.loops, cfg, args.cycles, dt=case.dt, pattern=case.pattern()))
    assert trained.adapt is not None
    acfg = trained.adapt.cfg
    md = [
        "# Choices: learning after the plant changes (issue 12, adapt)\n",
        f"Command: `nice -n 10 python benchmarks/choices/adapt.py{' --quick' if args.quick else ''}`\n",
        f"Wood-Berry 1 min, `{DEFAULT_PRESET}` + config/woodberry-neural.yaml, trained {args.cycles} cycles on "
        f"training pattern seed 0. Runtime rate {rate:g} x the training rate. Detector defaults: threshold "
        f"{acfg.threshold:g}, window {acfg.window / 60:g} min, hold-off {acfg.hold_off / 60:g} min, after a "
        f"detection learning at {acfg.rate_scale:g} x the training rate for {acfg.duration / 60:g} min. Adaptation windows on "
        f"training patterns {list(pattern_seeds)}; tests on validation seeds {seeds}. Ratios ISE / PI alone, "
        "`y1 / y2`.\n",
    ]

    # (0) why learning gains little: rates, oracle credit responses, no decay (detector off)
    md += causes(case, trained, changes, pattern_seeds, args.windows)

    # (1) the detector's mismatch: nominal (false detections) and changed plants
    rows = []
    plants: list[tuple[str, dict[str, float]]] = [("nominal", {})]
    plants += [(f"nominal, noise {v:g}", {"noise": v}) for v in NOISE]
    # the floor a commissioning engineer would set: the noise variance (residual ISE per minute)
    plants += [(f"nominal, noise {v:g}, noise_floor {v * v:g}", {"noise": v, "floor": v * v}) for v in NOISE]
    plants += list(changes.items())
    v = NOISE[0]
    plants += [
        (f"{k}, noise {v:g}, noise_floor {v * v:g}", {**kw, "noise": v, "floor": v * v}) for k, kw in changes.items()
    ]
    for name, kw in plants:
        for kind in case.kinds():
            m = np.array([largest_mismatch(case, trained, kw, kind, s) for s in seeds])
            rows.append(
                [name, kind, f"{np.nanmin(m):.3g}", f"{np.nanmax(m):.3g}"]
                + [f"{int(np.sum(m > t))} / {len(m)}" for t in THRESHOLDS]
            )
    md += [
        "## 1. Detector: largest mismatch per test (residual ISE / PI-only ISE of the steps), frozen network\n",
        table(rows, ["plant", "test", "smallest", "largest"] + [f"detected at {t:g}" for t in THRESHOLDS]),
        "",
    ]
    print("\n".join(md), flush=True)

    # (2) adaptation windows, (3) servo tests on the changed plant after them
    summary = []
    variants: dict[str, tuple[bool, float, float | None]] = {"frozen": (False, 1.0, None)}
    for rr in RUNTIME_RATES:
        variants[f"learning {rr:g}, detector off"] = (True, rr, None)
        variants.update({f"learning {rr:g}, then {b:g}": (True, rr, b) for b in BOOSTS})
    for cname, kw in changes.items():
        changed = PlantOptions(
            gain_scale=kw.get("gain", 1.0), tau_scale=kw.get("tau", 1.0), delay_scale=kw.get("delay", 1.0)
        )
        re = train(
            changed,
            case.loops,
            case.config(DEFAULT_PRESET, pi_baseline(changed, case.loops, dt=case.dt)),
            args.cycles,
            dt=case.dt,
            pattern=case.pattern(),
        )
        for seed in pattern_seeds:
            res: dict[str, np.ndarray] = {}
            after: dict[str, NeuralController] = {}
            for vname, (learning, scale, boost) in variants.items():
                a = with_adapt(fresh_copy(trained, learning, scale), boost is not None, boost)
                res[vname], after[vname] = windows_of(case, a, kw, seed, args.windows)
            res["retrained"], _ = windows_of(
                case, with_adapt(fresh_copy(net(re), False), False), kw, seed, args.windows
            )
            fr = res["frozen"]
            head = ["window"] + list(res)
            rows = [[str(w)] + [f3(r[w]) for r in res.values()] for w in range(args.windows + 1)]
            last = [
                ["vs frozen, last window"]
                + [
                    " / ".join(f"{(a / b - 1) * 100:+.0f} %" for a, b in zip(r[-1], fr[-1], strict=True))
                    for r in res.values()
                ],
                ["worst window after the change"] + [f"{r[1:].max():.3f}" for r in res.values()],
            ]
            md += [
                f"## 2. {cname}, training pattern seed {seed}: windows (change at window 1)\n",
                table(rows + last, head),
                "",
            ]
            for vname, a in after.items():
                assert a.adapt is not None
                md.append(f"- {vname}: detections {a.adapt.detections}, rollbacks {a.rollbacks}, state {a.state.value}")
            md.append("")
            summary.append(
                [cname, str(seed)]
                + [
                    " / ".join(f"{(a / b - 1) * 100:+.0f}" for a, b in zip(r[-1], fr[-1], strict=True))
                    for r in res.values()
                ][1:]
            )
            # servo tests on the changed plant: the networks after the windows vs DMC (nominal model)
            if seed == pattern_seeds[0]:
                servo_case = copy.copy(case)
                servo_case.n_dist = 0
                ctls: Controllers = {k: frozen_copy(case, a) for k, a in after.items()}
                if DMC is not None:
                    ctls["dmc (nominal model)"] = lambda: DMC(wood_berry_channels(), case.dt, 2, u_min=-2.0, u_max=2.0)
                r, _, _ = evaluate(servo_case, ctls, seeds, [PlantChange(0.0, **kw)])
                md += [
                    f"Servo tests on the changed plant ({cname}), validation seeds, after the windows of pattern {seed} "
                    "(networks frozen for the test):\n",
                    table(
                        [[k, f3(v["servo"].mean(0)), f3(v["servo"].max(0))] for k, v in r.items()],
                        ["controller", "mean", "worst"],
                    ),
                    "",
                ]
            print("\n".join(md[-40:]), flush=True)
    md += [
        "## Summary: last window vs frozen, % (`y1 / y2`; negative is better)\n",
        table(summary, ["change", "pattern"] + [k for k in variants if k != "frozen"] + ["retrained"]),
        "",
    ]

    # (4) ordinary tests, no change: learning (detector on / off) vs frozen
    ctls = {"frozen": frozen_copy(case, trained)}
    for rr in RUNTIME_RATES:
        ctls[f"learning {rr:g}, detector off"] = lambda rr=rr: case.loops.controller(  # type: ignore[misc]
            with_adapt(fresh_copy(trained, True, rr), False)
        )
        ctls[f"learning {rr:g}, detector on"] = lambda rr=rr: case.loops.controller(  # type: ignore[misc]
            fresh_copy(trained, True, rr)
        )
    r, _, _ = evaluate(case, ctls, seeds)
    rows = [[k, kind, f3(v[kind].mean(0)), f3(v[kind].max(0))] for k, v in r.items() for kind in v]
    md += [
        "## 4. Ordinary tests (no plant change), validation seeds\n",
        table(rows, ["controller", "test", "mean", "worst"]),
        "",
    ]
    md += cost(case, trained)
    md.append(f"Wall time: {time.perf_counter() - t0:.0f} s.\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(md) + "\n", encoding="utf-8")
    print("\n".join(md[-12:]))


if __name__ == "__main__":
    main()
