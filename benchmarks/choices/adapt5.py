"""Choices of the fifth round's "adapt" topic (issue 12): how far can learning after a plant change go?

Wood-Berry at 1 min, the trained default network (``lee-park-2000-ff2`` with the settings of
config/woodberry-neural.yaml, 110 cycles of training pattern seed 0), as in round 4's
benchmarks/choices/adapt.py, whose structure this reuses. Everything here runs on data no report
uses: adaptation windows on training patterns 2 and 3, the round-4 validation changes (gains x1.2
with delays x0.8, gains x0.8, time constants x1.3; not the report's x1.3 / x0.7 or x0.7), and
ordinary tests on the validation seeds 1-8. Never a test seed, never a pattern >= 2000.

    nice -n 10 python benchmarks/choices/adapt5.py --big                 # sections 1-6 (about 10 min)
    nice -n 10 python benchmarks/choices/adapt5.py --sections detector-or \
        --out benchmarks/results/choices_adapt5_detector.md              # section 7 (about 1 min)
    python benchmarks/choices/adapt5.py --sections ceiling --quick       # one change, one pattern

Sections: ``ceiling`` - what a network of this architecture can reach on the changed plant at all:
frozen, retrained from fresh weights on the changed plant, the trained network fine-tuned offline on
the changed plant (on the training pattern, and in-sample on the window pattern itself, for many
cycles); ``mech`` - mechanisms for online learning after a detection against round 4's boost;
``servo`` - servo tests on the changed plant after the windows vs the nominal-model DMC;
``ordinary`` - no change (validation tests, noiseless and noisy); ``cost`` - per-sample cost;
``plants`` - the adapter on Wood-Berry 3 min, Ogunnaike-Ray, Vinante-Luyben without a change;
``detector-or`` - why the detector fires on Ogunnaike-Ray's nominal plant.
Writes benchmarks/results/choices_adapt5.md (``--out``).
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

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
    from_config,
    net,
    run,
    runtime_rate_scale,
    table,
    wood_berry,
)
from edge.neural import NeuralController
from edge.neural.adapt import ResidualAdapter
from edge.training import adapt_responses, pi_baseline, train
from sim.plant import PlantChange, wood_berry_channels
from sim.plant_config import PlantOptions

OUT = Path(__file__).resolve().parents[1] / "results" / "choices_adapt5.md"
CHANGES: dict[str, dict[str, float]] = {
    "gains x1.2, delays x0.8": {"gain": 1.2, "delay": 0.8},
    "gains x0.8": {"gain": 0.8},
    "time constants x1.3": {"tau": 1.3},
}
# larger validation changes (still not the report's x1.3 / x0.7 or x0.7): does the ceiling grow with the change?
BIG_CHANGES: dict[str, dict[str, float]] = {
    "gains x1.4, delays x0.6": {"gain": 1.4, "delay": 0.6},
    "gains x0.6": {"gain": 0.6},
}
PATTERN_SEEDS = (2, 3)
SECTIONS = ("ceiling", "mech", "servo", "ordinary", "cost", "plants", "detector-or")
DEFAULT_SECTIONS = SECTIONS[:-1]  # detector-or: its own results file


def with_adapt(aug: NeuralController, enabled: bool, **update: float) -> NeuralController:
    """The network with its detector on or off (and other detector settings), nothing else changed."""
    a = copy.deepcopy(aug)
    assert a.adapt is not None
    a.adapt.reconfigure(a.adapt.cfg.model_copy(update={"enabled": enabled, **update}))
    return a


def windows_of(case: Case, aug: NeuralController, kw: dict[str, float], seed: int, windows: int) -> np.ndarray:
    """ISE / PI ratio per 900-min window (windows + 1 of them), the change at the start of window 1."""
    r = train(
        case.build([PlantChange(WINDOW, **kw)]),
        case.loops,
        aug.cfg,
        windows + 1,
        dt=case.dt,
        augment=aug,
        pattern=case.pattern(seed),
    )
    return r.ise / r.ise_pi


def frozen_last(case: Case, aug: NeuralController, kw: dict[str, float], seed: int) -> np.ndarray:
    """The network frozen on the changed plant: its (periodic) window after the change."""
    return windows_of(case, with_adapt(fresh_copy(aug, False), False), kw, seed, 2)[-1]


def pct(a: np.ndarray, b: np.ndarray) -> str:
    return " / ".join(f"{(x / y - 1) * 100:+.0f}" for x, y in zip(a, b, strict=True))


def fine_tune(
    case: Case, aug: NeuralController, kw: dict[str, float], pattern_seed: int, cycles: int, rate: float
) -> tuple[NeuralController, np.ndarray]:
    """Continue learning offline on the changed plant (detector off) at ``rate`` x the training
    rate for ``cycles`` cycles of training pattern ``pattern_seed``; the network and its
    per-cycle ratios (learning on during the cycle)."""
    a = with_adapt(fresh_copy(aug, True, rate), False)
    r = train(
        case.build([PlantChange(0.0, **kw)]),
        case.loops,
        a.cfg,
        cycles,
        dt=case.dt,
        augment=a,
        pattern=case.pattern(pattern_seed),
    )
    return a, r.ise / r.ise_pi


def ceiling(
    case: Case,
    trained: NeuralController,
    changes: dict[str, dict[str, float]],
    pattern_seeds: Sequence[int],
    cycles: int,
    long: int,
) -> list[str]:
    """What this network can reach on the changed plant: frozen, retrained from fresh weights
    (``cycles`` on the changed plant, training pattern 0), fine-tuned offline from the trained
    weights on the changed plant (training pattern 0, ``long`` cycles at the training rate), and
    fine-tuned in-sample on the window pattern itself (``long`` cycles at 1.0 and at 0.33): the
    best any online learning on that repeated pattern could hope for. Also the same in-sample
    fine-tuning on the *nominal* plant, which says how much is refitting the pattern, not adapting."""
    rows, curves = [], []
    for cname, kw in changes.items():
        changed = PlantOptions(
            gain_scale=kw.get("gain", 1.0), tau_scale=kw.get("tau", 1.0), delay_scale=kw.get("delay", 1.0)
        )
        re = net(
            train(
                changed,
                case.loops,
                case.config(DEFAULT_PRESET, pi_baseline(changed, case.loops, dt=case.dt)),
                cycles,
                dt=case.dt,
                pattern=case.pattern(),
            )
        )
        ft0, _ = fine_tune(case, trained, kw, 0, long, 1.0)
        for seed in pattern_seeds:
            fr = frozen_last(case, trained, kw, seed)
            re_w = frozen_last(case, re, kw, seed)
            ft0_w = frozen_last(case, ft0, kw, seed)
            row = [cname, str(seed), f3(fr), pct(re_w, fr), pct(ft0_w, fr)]
            for rate in (1.0, 0.33):
                ins, curve = fine_tune(case, trained, kw, seed, long, rate)
                ins_w = frozen_last(case, ins, kw, seed)
                best = curve.min(axis=0)
                row += [pct(ins_w, fr), pct(best, fr)]
                curves.append(
                    [cname, str(seed), f"{rate:g}"]
                    + [pct(curve[min(k, long - 1)], fr) for k in (0, 2, 4, 9, 19, long - 1)]
                )
            nom, _ = fine_tune(case, trained, {}, seed, long, 1.0)
            row.append(pct(frozen_last(case, nom, kw, seed), fr))
            rows.append(row)
            print(row, flush=True)
    head = [
        "change",
        "pattern",
        "frozen",
        f"retrained ({cycles} cycles, pattern 0)",
        f"fine-tuned {long} cycles, pattern 0, rate 1.0",
        f"in-sample {long} cycles 1.0, frozen after",
        "in-sample 1.0, best cycle",
        f"in-sample {long} cycles 0.33, frozen after",
        "in-sample 0.33, best cycle",
        "in-sample 1.0 on the NOMINAL plant, then frozen on the changed one",
    ]
    return [
        "## 1. Ceiling: what this network reaches on the changed plant\n",
        "Frozen: the window after the change, ISE / PI `y1 / y2`; every other column: % vs frozen "
        '(negative is better) on the same window of the changed plant. "In-sample": fine-tuned offline '
        "on the changed plant on the window pattern itself (the pattern the windows repeat), detector off; "
        '"best cycle": the best cycle of that run, learning on (per output, so an optimistic bound).\n',
        table(rows, head),
        "",
        "In-sample learning curves (learning on during the cycle), % vs frozen, cycles 1, 3, 5, 10, 20, last:\n",
        table(curves, ["change", "pattern", "rate", "1", "3", "5", "10", "20", str(long)]),
        "",
    ]


class AdapterNet:
    """Experiment: a linear residual adapter on the network's own inputs, added to its output.

    Un = N(x) + A [x, 1]; A starts at zero and learns (normalised LMS on the credited error
    the network's step gets) only while ``adapt`` reports a detection boost, the base network
    learning at ``base_rate`` x its step (0: frozen) meanwhile. Wraps the Network interface the
    controller uses; rollbacks restore the base weights only (an experiment, not the product)."""

    def __init__(self, aug: NeuralController, mu: float, base_rate: float, always: bool = False) -> None:
        self.base, self.aug, self.mu, self.base_rate, self.always = aug.net, aug, mu, base_rate, always
        self.a = np.zeros((self.base.n_out, self.base.n_in + 1))
        self.out = np.zeros(self.base.n_out)

    def __getattr__(self, name: str) -> object:
        return getattr(self.base, name)

    def forward(self, x: np.ndarray) -> np.ndarray:
        o = self.base.forward(x)
        np.add(o, self.a @ self.base.xb, out=self.out)
        np.clip(self.out, -self.base.alpha, self.base.alpha, out=self.out)
        return self.out

    def descend(self, eta: float, error: np.ndarray, clip: float | None = None) -> float:
        ad = self.aug.adapt
        boosting = ad is not None and ad.boost_left > 0
        norm = 0.0
        if self.base_rate > 0 or not boosting:
            norm = self.base.descend(eta * (self.base_rate if boosting else 1.0), error, clip)
        if boosting or (self.always and ad is not None and ad.detections):
            xb = self.base.xb
            self.a += (self.mu / float(xb @ xb)) * np.outer(error, xb)
        return norm


def without_adapter(aug: NeuralController) -> NeuralController:
    """The network as round 4 left it: the boost, no residual adapter."""
    a = copy.deepcopy(aug)
    a.adapter = None
    return a


def with_adapter_rate(aug: NeuralController, rate: float) -> NeuralController:
    """The product's residual adapter (``neural.adapt.adapter_rate``) at another step."""
    a = copy.deepcopy(aug)
    a.adapter = ResidualAdapter(a.n_loops, a.bpp.n_inputs, rate, a.cfg.weight_max)
    return a


def with_adapter(aug: NeuralController, mu: float, base_rate: float, always: bool = False) -> NeuralController:
    """The experiment's wrapper (before the product had one), on the network without the product's."""
    a = without_adapter(aug)
    a.net = AdapterNet(a, mu, base_rate, always)  # type: ignore[assignment]
    return a


def with_schedule(aug: NeuralController, start: float, end: float) -> NeuralController:
    """Experiment: during the boost the rate falls linearly from ``start`` to ``end`` x the
    training rate (``end`` may be below the runtime rate: learn, then settle); the runtime
    rate again once it is over."""
    a = without_adapter(aug)
    ad = a.adapt
    assert ad is not None

    def rate() -> float:
        assert ad is not None
        if ad.boost_left <= 0:
            return a.eta_sample
        f = ad.boost_left / ad.boost_samples  # 1 at the detection, 0 at the end
        return (end + (start - end) * f) * a.eta_train

    a.learning_rate = rate  # type: ignore[method-assign]
    return a


def with_phases(aug: NeuralController, phases: Sequence[tuple[float, float]]) -> NeuralController:
    """Experiment: after a detection, ``(windows, rate x the training rate)`` phases one after
    the other (a rate may be below the runtime rate, 0 = settle frozen); the runtime rate after."""
    total = sum(w for w, _ in phases) * WINDOW
    a = with_adapt(without_adapter(aug), True, duration=total)
    ad = a.adapt
    assert ad is not None

    def rate() -> float:
        assert ad is not None
        if ad.boost_left <= 0:
            return a.eta_sample
        elapsed = (ad.boost_samples - ad.boost_left) * a.dt
        end = 0.0
        for w, r in phases:
            end += w * WINDOW
            if elapsed < end:
                return r * a.eta_train
        return a.eta_sample

    learn = a._learn_by_response

    def settle_or_learn(err: np.ndarray) -> None:
        # a rate of 0 is a true freeze: no weight decay either (the ring of errors keeps going)
        if rate() > 0:
            learn(err)
            return
        keep = a.decay_keep, a._decay_w1
        a.decay_keep, a._decay_w1 = 1.0, 1.0
        learn(err)
        a.decay_keep, a._decay_w1 = keep

    a.learning_rate = rate  # type: ignore[method-assign]
    a._learn_by_response = settle_or_learn  # type: ignore[method-assign]
    return a


MECHS: dict[str, Callable[[NeuralController], NeuralController]] = {
    "1.0 x 4 windows": lambda a: with_phases(a, [(4, 1.0)]),
    "0.66 x 4 windows": lambda a: with_phases(a, [(4, 0.66)]),
    "1.0 x 4 windows, then 0 x 1": lambda a: with_phases(a, [(4, 1.0), (1, 0.0)]),
    "1.0 x 4 windows, then 0 x 3": lambda a: with_phases(a, [(4, 1.0), (3, 0.0)]),
    "1.0 x 3 windows, 0.33 x 1, then 0 x 1": lambda a: with_phases(a, [(3, 1.0), (1, 0.33), (1, 0.0)]),
    "schedule 1.0 -> 0.33": lambda a: with_schedule(a, 1.0, 0.33),
    "schedule 1.0 -> 0": lambda a: with_schedule(a, 1.0, 0.0),
    "schedule 0.66 -> 0": lambda a: with_schedule(a, 0.66, 0.0),
    "round 4 (0.33, then 0.66 x 5 windows)": without_adapter,
    "0.33, then 1.0": lambda a: with_adapt(without_adapter(a), True, rate_scale=1.0),
    "woodberry-neural.yaml: round 4 + adapter 0.01": lambda a: a,
    "round 4 + adapter 0.005": lambda a: with_adapter_rate(a, 0.005),
    "round 4 + adapter 0.02": lambda a: with_adapter_rate(a, 0.02),
    "adapter mu 0.003, base frozen": lambda a: with_adapter(a, 0.003, 0.0),
    "adapter mu 0.01, base frozen": lambda a: with_adapter(a, 0.01, 0.0),
    "adapter mu 0.03, base frozen": lambda a: with_adapter(a, 0.03, 0.0),
    "adapter mu 0.01, base 0.66": lambda a: with_adapter(a, 0.01, 1.0),
    "adapter mu 0.03, base 0.66": lambda a: with_adapter(a, 0.03, 1.0),
    "adapter mu 0.1, base 0.66": lambda a: with_adapter(a, 0.1, 1.0),
    "adapter mu 0.3, base 0.66": lambda a: with_adapter(a, 0.3, 1.0),
    "adapter mu 0.1, base frozen": lambda a: with_adapter(a, 0.1, 0.0),
}


def mechanisms(
    case: Case,
    trained: NeuralController,
    changes: dict[str, dict[str, float]],
    pattern_seeds: Sequence[int],
    windows: int,
    rate: float,
    only: Sequence[str],
) -> list[str]:
    """Online learning after the change (at window 1, detector on, runtime rate before it):
    each mechanism's windows; last window and the best window vs the same network frozen."""
    rows, md = [], []
    names = [k for k in MECHS if not only or any(o in k for o in only)]
    gains: dict[tuple[str, str], list[np.ndarray]] = {}  # (group, mechanism) -> [w5 %, w_last %, worst] rows
    for cname, kw in changes.items():
        for seed in pattern_seeds:
            fr = windows_of(case, with_adapt(fresh_copy(trained, False), False), kw, seed, windows)
            res = {"frozen": fr}
            for name in names:
                a = MECHS[name](fresh_copy(trained, True, rate))
                res[name] = windows_of(case, a, kw, seed, windows)
                w = res[name]
                group = "validation changes" if cname in CHANGES else "larger changes"
                gains.setdefault((group, name), []).append(
                    np.concatenate([(w[5] / fr[5] - 1) * 100, (w[-1] / fr[-1] - 1) * 100, [w[1:].max()]])
                )
                rows.append(
                    [
                        cname,
                        str(seed),
                        name,
                        pct(w[5], fr[5]),
                        pct(w[-1], fr[-1]),
                        f"{w[1:].max():.3f}",
                        str(a.rollbacks),
                    ]
                )
            md += [
                f"### {cname}, pattern {seed}: windows (change at window 1)\n",
                table([[str(w)] + [f3(r[w]) for r in res.values()] for w in range(windows + 1)], ["window", *res]),
                "",
            ]
            print("\n".join(md[-3:]), flush=True)
    summary = []
    for (group, name), v in gains.items():
        arr = np.array(v)
        summary.append(
            [
                group,
                name,
                f"{arr[:, 0].mean():+.1f} / {arr[:, 1].mean():+.1f}",
                f"{arr[:, 0].max():+.0f} / {arr[:, 1].max():+.0f}",
                f"{arr[:, 2].mean():+.1f} / {arr[:, 3].mean():+.1f}",
                f"{arr[:, 4].max():.3f}",
                str(len(v)),
            ]
        )
    return [
        "## 2. Mechanisms: online learning after the change\n",
        "Summary over changes x patterns (mean % vs frozen; negative is better):\n",
        table(
            summary,
            [
                "changes",
                "mechanism",
                "window 5, mean",
                "window 5, least gain",
                f"window {windows}, mean",
                "worst window x PI",
                "cases",
            ],
        ),
        "",
        table(
            rows,
            [
                "change",
                "pattern",
                "mechanism",
                "window 5 vs frozen, %",
                f"window {windows} vs frozen, %",
                "worst window x PI",
                "rollbacks",
            ],
        ),
        "",
        *md,
    ]


def frozen_maker(case: Case, aug: NeuralController) -> Callable[[], object]:
    """A maker of PI + a frozen fresh copy of ``aug`` (one per test)."""
    return lambda: case.loops.controller(fresh_copy(aug, False))


def servo_after(
    case: Case,
    trained: NeuralController,
    changes: dict[str, dict[str, float]],
    seed: int,
    windows: int,
    rate: float,
    seeds: Sequence[int],
) -> list[str]:
    """Servo tests on the changed plant (validation seeds) with the networks after the windows of
    pattern ``seed`` (frozen for the test) against the exact-model DMC that keeps the nominal model."""
    rows = []
    for cname, kw in changes.items():
        after: dict[str, NeuralController] = {"frozen": with_adapt(fresh_copy(trained, False), False)}
        for name in ("round 4 (0.33, then 0.66 x 5 windows)", "woodberry-neural.yaml: round 4 + adapter 0.01"):
            a = MECHS[name](fresh_copy(trained, True, rate))
            windows_of(case, a, kw, seed, windows)
            after[name] = a
        servo_case = copy.copy(case)
        servo_case.n_dist = 0
        ctls: Controllers = {k: frozen_maker(case, a) for k, a in after.items()}
        if DMC is not None:
            ctls["dmc (nominal model)"] = lambda: DMC(wood_berry_channels(), case.dt, 2, u_min=-2.0, u_max=2.0)
        r, _, _ = evaluate(servo_case, ctls, seeds, [PlantChange(0.0, **kw)])
        rows += [[cname, k, f3(v["servo"].mean(0)), f3(v["servo"].max(0))] for k, v in r.items()]
        print(rows[-1], flush=True)
    return [
        f"## 3. Servo tests on the changed plant after {windows} windows of pattern {seed} (networks frozen for "
        "the test), validation seeds\n",
        table(rows, ["change", "controller", "mean", "worst"]),
        "",
    ]


def ordinary(case: Case, trained: NeuralController, rate: float, seeds: Sequence[int]) -> list[str]:
    """No plant change: validation tests (servo, regulatory, mixed) frozen, learning as round 4
    left it, and with the adapter; then the same on a noisy nominal plant (noise 0.03 with its
    noise floor: the setting where round 4 saw false detections), where a false boost lets the
    adapter learn on an unchanged plant."""
    ctls: Controllers = {
        "frozen": lambda: case.loops.controller(fresh_copy(trained, False)),
        "learning, round 4": lambda: case.loops.controller(without_adapter(fresh_copy(trained, True, rate))),
        "learning, woodberry-neural.yaml (adapter 0.01)": lambda: case.loops.controller(
            fresh_copy(trained, True, rate)
        ),
    }
    r, _, _ = evaluate(case, ctls, seeds)
    rows = [["noiseless", k, kind, f3(v[kind].mean(0)), f3(v[kind].max(0))] for k, v in r.items() for kind in v]
    noise = 0.03
    makers: dict[str, Callable[[], NeuralController]] = {
        "frozen": lambda: fresh_copy(trained, False),
        "learning, round 4": lambda: without_adapter(fresh_copy(trained, True, rate)),
        "learning, woodberry-neural.yaml (adapter 0.01)": lambda: fresh_copy(trained, True, rate),
    }
    for kind in case.kinds():
        res: dict[str, list[np.ndarray]] = {k: [] for k in makers}
        boosts: dict[str, int] = dict.fromkeys(makers, 0)
        for seed in seeds:
            sc = case.scenario(kind, seed)
            pi = run(case.loops.controller(), PlantOptions(noise_std=noise, seed=seed).build(case.dt), sc)
            for k, make in makers.items():
                a = with_adapt(make(), True, noise_floor=noise * noise)
                traj = run(case.loops.controller(a), PlantOptions(noise_std=noise, seed=seed).build(case.dt), sc)
                res[k].append(traj.ise[:2] / pi.ise[:2])
                assert a.adapt is not None
                boosts[k] += a.adapt.detections
        for k, v in res.items():
            arr = np.array(v)
            plant = f"noise {noise:g}, floor {noise * noise:g} ({boosts[k]} false detections)"
            rows.append([plant, k, kind, f3(arr.mean(0)), f3(arr.max(0))])
    return [
        "## 4. Ordinary tests (no plant change), validation seeds\n",
        table(rows, ["plant", "controller", "test", "mean", "worst"]),
        "",
    ]


def plants(cycles: int, rate: float, seeds: Sequence[int]) -> list[str]:
    """The adapter on the other cases of the preset rule (Wood-Berry 3 min, Ogunnaike-Ray,
    Vinante-Luyben), no plant change: learning with and without it on the validation tests, the
    detections and the adapter's updates (it learns only during a boost)."""
    rows = []
    for name in ("wood-berry-3min", "ogunnaike-ray", "vinante-luyben"):
        case = wood_berry(180.0) if name == "wood-berry-3min" else from_config(name)
        cfg = case.config(DEFAULT_PRESET, pi_baseline(case.plant, case.loops, dt=case.dt))
        trained = net(train(case.plant, case.loops, cfg, cycles, dt=case.dt, pattern=case.pattern()))
        made: dict[str, list[NeuralController]] = {"round 4": [], "adapter 0.01": []}

        def maker(
            key: str, tr: NeuralController = trained, c: Case = case, m: dict[str, list[NeuralController]] = made
        ) -> Callable[[], object]:
            def make() -> object:
                a = fresh_copy(tr, True, rate)
                a = without_adapter(a) if key == "round 4" else with_adapter_rate(a, 0.01)
                assert a.adapt is not None  # armed, as `edge run` starts from a checkpoint (not the state train left)
                a.adapt.armed, a.adapt.detections, a.adapt.boost_left = True, 0, 0
                m[key].append(a)
                return c.loops.controller(a)

            return make

        r, _, _ = evaluate(case, {k: maker(k) for k in made}, seeds)
        for kind in case.kinds():
            a, b = r["round 4"][kind], r["adapter 0.01"][kind]
            rows.append([name, kind, f3(a.mean(0)), f3(b.mean(0)), f"{np.abs(a - b).max():.1e}"])
        nets = made["adapter 0.01"]
        det = sum(x.adapt.detections for x in nets if x.adapt is not None)
        upd = sum(x.adapter.updates for x in nets if x.adapter is not None)
        rows.append([name, f"all {len(nets)} tests", f"detections {det}", f"adapter updates {upd}", ""])
        print(rows[-1], flush=True)
    return [
        f"## 6. Other cases, no plant change: learning at the runtime rate, validation seeds ({cycles} training cycles)\n",
        table(rows, ["case", "test", "round 4, mean", "with the adapter 0.01, mean", "largest difference"]),
        "",
    ]


def detector_or(cycles: int, seeds: Sequence[int]) -> list[str]:
    """Why the detector fires on Ogunnaike-Ray's nominal plant (section 6): its recorded responses
    (``adapt.response_time``, 300 min) have not settled; the largest mismatch per test (frozen
    network, detector armed) with 300- and 1200-min responses."""
    case = from_config("ogunnaike-ray")
    cfg = case.config(DEFAULT_PRESET, pi_baseline(case.plant, case.loops, dt=case.dt))
    trained = net(train(case.plant, case.loops, cfg, cycles, dt=case.dt, pattern=case.pattern()))
    rows = []
    for minutes in (300, 1200):
        h = adapt_responses(case.plant.build(case.dt), case.loops, dt=case.dt, duration=minutes * 60.0)
        tail = float(np.abs(h[:, :, -1]).max() / np.abs(h).max())
        for kind in case.kinds():
            worst = []
            for seed in seeds:
                a = fresh_copy(trained, False)
                assert a.adapt is not None
                a.adapt.reconfigure(a.adapt.cfg.model_copy(update={"response_time": minutes * 60.0}))
                a.adapt.set_responses(h, "simulator")
                a.adapt.armed, a.adapt.detections = True, 0
                seen: list[float] = []
                judge = a.adapt._judge

                def watch(judge: Callable[[], object] = judge, seen: list[float] = seen) -> object:
                    v = judge()
                    m = getattr(v, "mismatch", None)
                    if m is not None and np.any(np.isfinite(m)):
                        seen.append(float(np.nanmax(m)))
                    return v

                a.adapt._judge = watch  # type: ignore[method-assign,assignment]
                run(case.loops.controller(a), case.build(), case.scenario(kind, seed))
                worst.append(max(seen) if seen else float("nan"))
            w = np.array(worst)
            rows.append(
                [f"{minutes} min", f"{tail:.2f}", kind, f"{np.nanmax(w):.3g}", f"{int(np.sum(w > 0.05))} / {len(w)}"]
            )
        print(rows[-1], flush=True)
    return [
        f"## 7. Ogunnaike-Ray, nominal plant: the detector's largest mismatch per test ({cycles} training cycles)\n",
        table(rows, ["responses", "last sample / peak (settled?)", "test", "largest mismatch", "detected at 0.05"]),
        "",
    ]


def cost(case: Case, trained: NeuralController, kw: dict[str, float], n: int = 10000) -> list[str]:
    """Per-sample cost (median, the same recorded inputs, alternating) of the network after a
    detection with its adapter learning vs the same without the adapter."""
    rec = _Recorder(fresh_copy(trained, True, 1.0))
    run(case.loops.controller(rec), case.build([PlantChange(0.0, **kw)]), case.pattern(2))
    inputs = rec.seen
    nets = {"boost, adapter learning": rec.aug, "boost, no adapter": without_adapter(rec.aug)}
    samples: dict[str, list[float]] = {k: [] for k in nets}
    for a in nets.values():
        assert a.adapt is not None
        a.adapt.boost_left = 10 * n  # keep the boost on for the measurement
    for k in range(n):
        for name, a in nets.items():
            t = time.perf_counter_ns()
            a.step(inputs[k % len(inputs)])
            samples[name].append((time.perf_counter_ns() - t) / 1e3)
    return [
        "## 5. Cost per sample (learning, boost active)\n",
        table([[k, f"{np.median(v):.1f}"] for k, v in samples.items()], ["network", "neural step, median us"]),
        "",
    ]


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one change, one pattern seed, validation seeds 1-3")
    ap.add_argument("--cycles", type=int, default=110, help="training cycles of the default network")
    ap.add_argument("--long", type=int, default=40, help="cycles of the offline fine-tuning oracles")
    ap.add_argument("--windows", type=int, default=7, help="windows after the change (the target is window 5)")
    ap.add_argument("--sections", default=",".join(DEFAULT_SECTIONS), help=f"comma-separated subset of {SECTIONS}")
    ap.add_argument("--big", action="store_true", help=f"also the larger validation changes {list(BIG_CHANGES)}")
    ap.add_argument("--big-only", action="store_true", help="only the larger validation changes")
    ap.add_argument("--only", nargs="*", default=[], help="mechanisms whose name contains one of these")
    ap.add_argument("--out", type=Path, default=OUT)
    return ap.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> None:
    args = parse(argv)
    sections = set(args.sections.split(","))
    if sections - set(SECTIONS):
        raise SystemExit(f"unknown sections {sorted(sections - set(SECTIONS))}; choose from {SECTIONS}")
    t0 = time.perf_counter()
    case = wood_berry(60.0)
    rate = runtime_rate_scale()
    pool = {**CHANGES, **BIG_CHANGES} if args.big else CHANGES
    changes = dict(list(pool.items())[:1]) if args.quick else pool
    if args.big_only:
        changes = BIG_CHANGES
    pattern_seeds = PATTERN_SEEDS[:1] if args.quick else PATTERN_SEEDS
    seeds = VALIDATION_SEEDS[:3] if args.quick else VALIDATION_SEEDS
    base = pi_baseline(case.plant, case.loops, dt=case.dt)
    cfg = case.config(DEFAULT_PRESET, base)
    trained = net(train(case.plant, case.loops, cfg, args.cycles, dt=case.dt, pattern=case.pattern()))
    assert trained.adapt is not None and trained.adapter is not None, "config/woodberry-neural.yaml sets the adapter"
    acfg = trained.adapt.cfg
    command = " ".join(["nice -n 10 python benchmarks/choices/adapt5.py", *(argv or sys.argv[1:])])
    md = [
        "# Choices: learning after the plant changes, fifth round (issue 12, adapt)\n",
        f"Command: `{command}`\n",
        f"Wood-Berry 1 min, `{DEFAULT_PRESET}` + config/woodberry-neural.yaml, trained {args.cycles} cycles on "
        f"training pattern seed 0. Runtime rate {rate:g} x the training rate. Detector defaults: threshold "
        f"{acfg.threshold:g}, after a detection learning at {acfg.rate_scale:g} x the training rate for "
        f"{acfg.duration / 60:g} min, residual adapter step {acfg.adapter_rate:g} (config/woodberry-neural.yaml; "
        f"the code's default is 0). Adaptation windows on training patterns {list(pattern_seeds)}; tests on "
        f"validation seeds {seeds}. Ratios ISE / PI alone, `y1 / y2`.\n",
    ]
    steps: dict[str, Callable[[], list[str]]] = {
        "ceiling": lambda: ceiling(case, trained, changes, pattern_seeds, args.cycles, args.long),
        "mech": lambda: mechanisms(case, trained, changes, pattern_seeds, args.windows, rate, args.only),
        "servo": lambda: servo_after(case, trained, changes, pattern_seeds[0], 5, rate, seeds),
        "ordinary": lambda: ordinary(case, trained, rate, seeds),
        "cost": lambda: cost(case, trained, next(iter(changes.values()))),
        "plants": lambda: plants(args.cycles, rate, seeds),
        "detector-or": lambda: detector_or(args.cycles, seeds),
    }
    for name in SECTIONS:
        if name in sections and name in steps:
            md += steps[name]()
            print("\n".join(md[-8:]), flush=True)
    md.append(f"Wall time: {time.perf_counter() - t0:.0f} s.\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(md) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
