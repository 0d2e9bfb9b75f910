"""Configuration of the Lee & Park neural augmentation (YAML ``neural:`` block).

``preset: lee-park-2000`` gives the paper's network (10 hidden tanh neurons, alpha 0.2,
beta 10, eta 0.4 at the paper's 3-minute sample period, small seeded random initial
weights); any field given next to the preset overrides it. ``scheme`` picks how the
weights learn:

* ``literal``: the paper as written - raw inputs, plain back-propagation of the target
  signal error, eta per sample, no bound on anything. Kept so the difference can be
  measured; it is not meant for a plant.
* ``safe`` (default): the same network and target signal, plus input scaling by
  engineering spans, the output error expressed in units of alpha, a learning rate
  tied to the sample period, clipped gradient steps, weight decay toward zero, a hard
  bound on every weight, and a performance supervisor (see ``supervisor.py``).

Every duration carries its unit ("3 min"); sizes, lags and signal groups are free so
the same code serves any unit with n loops and m measured disturbances.
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BeforeValidator, Field, model_validator

from edge.schema import StrictModel
from edge.units import Duration, parse_duration

SignalGroup = Literal["y", "u", "r", "r_next", "d", "dr"]
Scheme = Literal["literal", "safe"]
PAPER_SIGNALS: tuple[SignalGroup, ...] = ("y", "u", "r", "r_next", "d")
StateName = Literal["learning", "frozen", "off"]

_NETWORK = {"hidden": 10, "lags": 3, "signals": ["y", "u", "r", "r_next", "d"], "alpha": 0.2, "beta": 10.0, "seed": 0}

# The presets hold no plant data, so they fit any unit with n loops and m measured
# disturbances. Time enters through one rule: lag ages are given in units of ``eta_period``
# (default 3 min, the paper's sample period: set it to the order of the plant's fastest time
# constant / dead time), the learning delay is one sample. A plant's own numbers (per-loop
# dead times as ``learn_delay``, explicit ``lag_times``) go next to the preset in its YAML,
# as config/woodberry-neural.yaml does.
PRESETS: dict[str, dict[str, Any]] = {
    # the paper's numbers and scheme, as written (eta 0.4 per 3-minute sample, lags one sample apart)
    "lee-park-2000": {
        **_NETWORK,
        "scheme": "literal",
        "eta": 0.4,
        "lag_spacing": "1 sample",
        "init_scale": 0.01,
        "init_hidden_scale": None,
    },
    # the same network made safe: the rate that stays stable (see docs/NEURAL.md), lags one
    # eta_period apart at any sample period, weight decay, bounds, clipping and the supervisor
    "lee-park-2000-safe": {
        **_NETWORK,
        "scheme": "safe",
        "eta": 0.001,
        "init_scale": 0.001,
        "init_hidden_scale": 0.02,
    },
    # feedback-error learning of a pure feed-forward (docs/NEURAL.md, "Feed-forward only"):
    # exogenous inputs only (R, R(k+1), D), 8 lags one eta_period apart, a rate 3x the safe
    # preset's, the error of k-1 credited to the inputs one sample older, and little leakage on
    # the disturbance path (its learning does not drift) but more on the setpoint path
    "lee-park-2000-ff": {
        **_NETWORK,
        "signals": ["r", "r_next", "d"],
        "lags": 8,
        "scheme": "safe",
        "eta": 0.003,
        "init_scale": 0.001,
        "init_hidden_scale": 0.02,
        "learn_delay": "1 sample",
        "weight_decay": 2e-5,
        "decay_by_signal": {"r": 3e-4, "r_next": 3e-4},
    },
    # lee-park-2000-ff refined for the first moments after a setpoint change (docs/NEURAL.md):
    # R(k+1) replaced by the announced change R(k+1) - R(k) (a step-onset marker), lags a third
    # of a lag unit apart over the first two and one apart up to seven (lag unit = the largest
    # loop dead time, else eta_period; Wood-Berry at 1 min: 0-6 min every minute, then every
    # 3 min up to 21 min), eta 0.004
    "lee-park-2000-ff2": {
        **_NETWORK,
        "signals": ["r", "d", "dr"],
        "scheme": "safe",
        "eta": 0.004,
        "lag_ages": [0, 1 / 3, 2 / 3, 1, 4 / 3, 5 / 3, 2, 3, 4, 5, 6, 7],
        "init_scale": 0.001,
        "init_hidden_scale": 0.02,
        # each loop's error credited to past inputs through its own closed-loop pulse response
        # (recorded by `edge train`, carried by the checkpoint) over 90 min; until it is
        # recorded, to the inputs of the loop's declared dead time (loops[].dead_time, passed in
        # by the configuration layer as dead_times) less one sample, one sample where none is
        "credit": "response",
        "credit_horizon": "90 min",
        # each output's bound 0.6 x the U span the PI needs on the training pattern (recorded by
        # `edge train`), never below alpha: a loop whose actuator must move 30 x another's gets
        # the range for it (docs/NEURAL.md, fourth round); alpha until recorded
        "output_range": "wider",
        "output_fraction": 0.6,
        "learn_delay": "dead_time",
        "weight_decay": 2e-5,
        "decay_by_signal": {"r": 3e-4},
        # the announced change scaled by sqrt(eta_period / dt) (1 at 3 min, sqrt 3 at 1 min): its
        # path keeps its share of the learning at any sample period (fourth round, validation 1-8)
        "dr_scale": "period",
        # lag ages in units of the largest declared loop dead time (eta_period where none is
        # declared): 3 min on Wood-Berry and Ogunnaike-Ray (= eta_period), 1 min on Vinante-Luyben
        "lag_unit": "dead_time",
    },
}

ONE_SAMPLE = "1 sample"


def _spacing(value: object) -> object:
    """A duration, or one of the rule names (one error message, not one per union member)."""
    if value in ("1 sample", "eta_period"):
        return value
    try:
        return parse_duration(value)
    except ValueError as exc:
        raise ValueError(f"{exc}; or '1 sample', or 'eta_period' (the default)") from None


DEAD_TIME = "dead_time"


def _spacing_unit(value: object) -> object:
    """A duration, or 'eta_period' / 'dead_time' (one error message, not one per union member)."""
    if value in ("eta_period", DEAD_TIME):
        return value
    try:
        seconds = parse_duration(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"must be 'eta_period', 'dead_time' or a duration > 0, got {value!r}") from exc
    if not seconds > 0:
        raise ValueError(f"must be 'eta_period', 'dead_time' or a duration > 0, got {value!r}")
    return seconds


def _dr_scale(value: object) -> object:
    """'period' or a finite number > 0 (one error message, not one per union member)."""
    if value == "period":
        return value
    if isinstance(value, bool) or not isinstance(value, int | float) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"must be 'period' or a number > 0, got {value!r}")
    return float(value)


def _learn_delay(value: object) -> object:
    """A duration, one duration per loop, '1 sample' or 'dead_time'."""
    if value in (ONE_SAMPLE, DEAD_TIME):
        return value
    try:
        return [parse_duration(v) for v in value] if isinstance(value, list) else parse_duration(value)
    except ValueError as exc:
        raise ValueError(f"{exc}; or one duration per loop, '1 sample' or 'dead_time'") from None


LagSpacing = Annotated[float | Literal["1 sample", "eta_period"], BeforeValidator(_spacing)]
DrScale = Annotated[float | Literal["period"], BeforeValidator(_dr_scale)]
LagUnit = Annotated[float | Literal["eta_period", "dead_time"], BeforeValidator(_spacing_unit)]
LearnDelay = Annotated[float | list[float] | Literal["1 sample", "dead_time"], BeforeValidator(_learn_delay)]


class NeuralSetupError(ValueError):
    """A neural setting that does not fit the unit (loop or disturbance count, sample
    period); ``key`` is its path in the ``neural`` block, for a located config error."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key = key


class SupervisorConfig(StrictModel):
    """Performance supervisor: rolling ISE against a PI-only reference (see supervisor.py).

    ``baseline`` is the PI-only ISE per unit step squared, one row per loop, one column
    per setpoint then per disturbance (output units^2 * min per input unit^2), measured
    at commissioning with the network off (bump tests) or computed on the simulator by
    ``edge.training.pi_baseline``. Without a baseline the supervisor only
    watches for divergence (saturated output, runaway weights), not for performance.
    """

    enabled: bool = True
    window: Duration = Field(default=900 * 60.0, description="rolling window of the ISE comparison")
    check_every: Duration = Field(default=60 * 60.0, description="how often the window is judged")
    baseline: list[list[float]] | None = None
    noise_floor: float | list[float] = Field(default=0.0, ge=0, description="PI-only ISE per minute with no excitation")
    min_reference: float = Field(
        default=0.05, gt=0, description="judge a window only when the PI reference ISE exceeds this"
    )
    calibrate: bool = Field(
        default=True, description="divide ratios by those of the first judged windows (network still ~PI)"
    )
    calibrate_windows: int = Field(
        default=16,
        ge=1,
        description="judged windows (one per check_every) whose largest ratio per loop is the calibration",
    )
    degrade_ratio: float = Field(default=1.25, gt=0, description="ISE / PI reference above this on any loop: roll back")
    good_ratio: float = Field(
        default=0.9, gt=0, description="ISE / PI reference below this on every loop: keep as last good"
    )
    max_rollbacks: int = Field(
        default=3, ge=1, description="rollbacks within ``strike_memory`` windows before freezing"
    )
    strike_memory: int = Field(default=10, ge=1)
    saturation_limit: float = Field(default=0.98, gt=0, le=1, description="|Un|/alpha above this counts as saturated")
    saturation_fraction: float = Field(
        default=0.5, gt=0, le=1, description="saturated share of a window that means divergence"
    )


class GuardConfig(StrictModel):
    """Performance guard: network off when it makes control worse than PI alone (see guard.py).

    ``responses`` is PI-only closed-loop error responses to unit steps (loop x (setpoints +
    disturbances) x samples), recorded at commissioning with the network off; ``edge train``
    records them on the simulator (``edge.training.pi_step_responses``) and the checkpoint
    carries them. Without responses the guard does nothing (and says so in ``status``).
    """

    enabled: bool = True
    trip_ratio: float = Field(
        default=1.0, gt=0, description="network off when a loop's ISE exceeds this x the PI-only prediction"
    )
    window: Duration = Field(default=900 * 60.0, description="rolling window of the comparison")
    check_every: Duration = Field(default=10 * 60.0, description="how often the window is judged")
    hold_off: Duration = Field(
        default=0.0, description="no verdict this long after a (re)start (the first transients are no verdict)"
    )
    tolerance: float = Field(
        default=1.0,
        ge=0,
        description="trip only when the excess over trip_ratio x the prediction also exceeds this fraction of the "
        "PI-only ISE the window's steps would cost if each were isolated (a short transient excess is no verdict)",
    )
    floor: float = Field(
        default=0.05,  # chosen on validation seeds 1-40 (benchmarks/choices/floor7.py, docs/NEURAL.md)
        ge=0,
        description="trip only when the excess also exceeds this fraction of the PI-only ISE of a setpoint step of "
        "the loop's span (span.r): an excess too small to matter on the loop's own scale is no verdict",
    )
    rest_d: float | list[float] = Field(
        default=0.0,
        description="measured disturbances at rest (the nominal operating point of deviation variables): a D away "
        "from it at the guard's first sample counts as a step",
    )
    response_time: Duration = Field(
        default=300 * 60.0, description="length of the recorded step responses (PI-only settling time)"
    )
    persist: int = Field(
        default=1,
        ge=1,
        description="trip only when a loop has been judged worse on this many checks in a row (1: at the first)",
    )


class RecommissionConfig(StrictModel):
    """Re-commissioning after a detected plant change (``edge.recommission``).

    When the plant-change detector fires, the plant is recorded for ``record``; the nominal
    model's factors (every channel's gain, one factor on every time constant, one on every delay)
    are fitted to the record, commissioning is recorded again on the fitted model and a copy of
    the network trains ``cycles`` cycles there, ``steps_per_sample`` simulated samples per real
    sample (the work per sample stays bounded); the live network takes the copy's weights only
    if the copy beats it on every loop on a check pattern on the fitted model. Needs the plant
    model (the configuration's simulator) and the PI loops; without them it stays idle.
    """

    # off by default: it needs the plant model (a simulator driver); the other values were chosen on
    # training patterns 2-3 with the validation changes (docs/NEURAL.md, "Eighth round")
    enabled: bool = False
    record: Duration = Field(
        default=300 * 60.0, description="how long the plant is recorded after a detection before the fit"
    )
    cycles: int = Field(default=40, ge=1, le=1000, description="training cycles of the copy on the fitted model")
    steps_per_sample: int = Field(
        default=100, ge=1, le=100_000, description="simulated samples of that work per real sample"
    )

    @model_validator(mode="after")
    def _record(self) -> RecommissionConfig:
        if not self.record > 0:
            raise ValueError("adapt.recommission.record must be > 0")
        return self


class AdaptConfig(StrictModel):
    """Plant-change detector and learning-rate boost (see adapt.py).

    ``responses`` come from commissioning: the guard's PI-only step responses plus each
    loop's PI-only error response to a step of its Un (``edge.training`` records both on the
    simulator; the checkpoint carries them). Without them the detector does nothing.
    ``enabled: false`` switches it off: learning then stays at the runtime rate.
    """

    enabled: bool = True
    threshold: float = Field(
        default=0.05,
        gt=0,
        description="a plant change is detected when a loop's residual ISE (actual error minus the error the "
        "recorded responses predict) exceeds this fraction of the PI-only ISE of the window's steps",
    )
    rate_scale: float = Field(
        default=0.66,  # chosen on training patterns 2-3 and other changes (docs/NEURAL.md, "Adaptation")
        gt=0,
        le=1,
        description="learning rate after a detection, as a fraction of the training rate (the runtime's "
        "learning_rate_scale when that is higher): never above the rate the supervisor saw in training",
    )
    duration: Duration = Field(default=4500 * 60.0, description="how long the boosted rate lasts after a detection")
    adapter_rate: float = Field(
        # off by default: in round 5 the detector fired on Ogunnaike-Ray's ordinary tests (no change),
        # where the adapter is then not neutral; that came from step responses recorded with a unit
        # step that saturated the PI (fixed since: 0 of 120 validation tests fire, choices_detector7.md),
        # but the adapter was not validated there again; config/woodberry-neural.yaml sets 0.01, chosen
        # on training patterns 2-3 and other changes (docs/neural/round5-adapt.md)
        default=0.0,
        ge=0,
        le=0.05,  # 0.1 measured unstable (up to 8.6 x PI in a window)
        description="step of the residual adapter (a linear correction on the network's inputs, normalised "
        "LMS) learned only during the boost after a detection; 0 switches it off",
    )
    window: Duration = Field(default=300 * 60.0, description="rolling window of the residual")
    check_every: Duration = Field(default=10 * 60.0, description="how often the window is judged")
    hold_off: Duration = Field(
        default=300 * 60.0, description="no verdict this long after a (re)start (the unknown history flushes)"
    )
    rest_d: float | list[float] = Field(
        default=0.0, description="measured disturbances at rest: a D away from it at the first sample is a step"
    )
    noise_floor: float | list[float] = Field(
        default=0.0,
        description="residual ISE per minute that measurement noise alone gives (one value or one per loop; "
        "about the noise variance), subtracted before the comparison",
    )
    response_time: Duration = Field(default=300 * 60.0, description="length of the recorded step responses")
    recommission: RecommissionConfig = Field(default_factory=RecommissionConfig)

    @model_validator(mode="after")
    def _durations(self) -> AdaptConfig:
        for name in ("duration", "window", "check_every", "response_time"):
            if not getattr(self, name) > 0:
                raise ValueError(f"adapt.{name} must be > 0")
        if self.hold_off < 0:
            raise ValueError("adapt.hold_off must be >= 0")
        if self.window < self.check_every:
            raise ValueError("adapt.window must be at least adapt.check_every")
        floors = self.noise_floor if isinstance(self.noise_floor, list) else [self.noise_floor]
        if not floors or any(not v >= 0 for v in floors):
            raise ValueError("adapt.noise_floor must be >= 0 (one value or one per loop)")
        return self


class NeuralConfig(StrictModel):
    """The ``neural:`` block. The defaults are the ``lee-park-2000-safe`` preset."""

    preset: Literal["lee-park-2000", "lee-park-2000-safe", "lee-park-2000-ff", "lee-park-2000-ff2"] | None = None
    scheme: Scheme = "safe"
    initial_state: StateName = "learning"
    hidden: int = Field(default=10, ge=1, le=1000)
    lags: int = Field(default=3, ge=1, le=100)
    lag_spacing: LagSpacing = Field(
        default="eta_period", description="time between lags: a duration, '1 sample' or 'eta_period' (default)"
    )
    lag_ages: list[float] | None = Field(
        default=None,
        description="ages of the lags in eta_periods, first 0 (the presets' plant-independent form of "
        "lag_times); overrides lags and lag_spacing",
    )
    lag_unit: LagUnit = Field(
        default="eta_period",
        description="time unit of lag_ages: 'eta_period' (default), 'dead_time' (the largest of the loops' "
        "dead_times; eta_period where none is declared) or a duration",
    )
    lag_times: list[Duration] | None = Field(
        default=None,
        description="explicit ages of the lags, first 0 (e.g. dense 1-min lags after a change, sparse "
        "ones further back); overrides lag_ages, lags and lag_spacing",
    )
    signals: list[SignalGroup] = Field(default_factory=lambda: list(PAPER_SIGNALS), min_length=1)
    alpha: float | list[float] = Field(default=0.2, description="output bound per loop (actuator constraint)")
    beta: float = Field(default=10.0, gt=0, description="activation slope: F(x) = alpha*tanh(beta*x)")
    eta: float = Field(default=0.001, ge=0, description="learning coefficient per eta_period")
    eta_period: Duration = Field(default=180.0, description="sample period eta refers to (the paper: 3 min)")
    init_scale: float = Field(default=0.001, ge=0, description="initial output-layer weights uniform in +/- this")
    init_hidden_scale: float | None = Field(
        default=0.02, ge=0, description="initial hidden-layer weights (default: init_scale)"
    )
    seed: int = 0
    center: dict[Literal["y", "u", "r", "d"], float | list[float]] = Field(default_factory=dict)
    span: dict[Literal["y", "u", "r", "d", "dr"], float | list[float]] = Field(
        default_factory=dict, description="engineering span per signal; dr (setpoint change) defaults to r's"
    )
    dr_scale: DrScale = Field(
        default=1.0,
        description="safe scheme: gain on the dr input (after its span): a number, or 'period' for "
        "sqrt(eta_period / sample period), which keeps the step-onset path's share of the learning per unit time "
        "independent of the sample period (1 at eta_period)",
    )
    ff_horizon: float = Field(
        default=0.0,
        ge=0,
        le=100,
        description="safe scheme: a linear feed-forward path on the announced setpoint change beside the network "
        "(feedforward.py): one tap every sample over this many lag units (lag_unit); 0 (default): no such path",
    )
    ff_bound: float = Field(
        default=1.0, gt=0, le=10, description="the feed-forward path's output bound, a fraction of each output's bound"
    )
    ff_rate: float = Field(
        default=1.0,
        ge=0,
        description="the feed-forward path's learning rate per update, a multiple of eta (per eta_period) at any "
        "sample period: each tap learns once per setpoint step",
    )
    ff_decay: float | None = Field(
        default=None,
        ge=0,
        lt=1,
        description="the feed-forward path's weight decay per eta_period (default: weight_decay)",
    )
    # safe scheme
    learn_delay: LearnDelay = Field(
        default=0.0,
        description="safe scheme: credit the error of k-1 to the inputs of this long before "
        "(the loop's dead time: the error cannot have been caused by newer inputs); one, one per loop, "
        "'1 sample', or 'dead_time' (each loop's entry of dead_times, one sample where it has none)",
    )
    credit: Literal["delay", "response", "coupled"] = Field(
        default="delay",
        description="safe scheme: how a loop's error is credited to past inputs: 'delay' (to the inputs of "
        "learn_delay before), 'response' (to the inputs of credit_horizon before, the error filtered through "
        "the loop's own PI-only closed-loop pulse response, recorded at commissioning; 'delay' until recorded) "
        "or 'coupled' (every loop's error through the whole pulse-response matrix, each loop's error weighted "
        "by its PI-only P + D energy on the training pattern, so the step descends sum_i ISE_i / ISE_PI,i; "
        "'response' with the diagonal, or 'delay', until recorded)",
    )
    credit_horizon: Duration = Field(default=30 * 60.0, description="length of the credit pulse responses")
    credit_decouple: float | None = Field(
        default=None,
        ge=0,
        description="credit 'coupled' only: decouple the credited errors (a damped Gauss-Newton step: the "
        "Un pulse that would best have reduced every loop's weighted error, through the inverse of the "
        "recorded responses' Gram matrix G + this x diag G); none: off; large: plain 'coupled'; unchanged "
        "when the plant is not coupled",
    )
    output_range: Literal["alpha", "pattern", "wider"] = Field(
        default="alpha",
        description="safe scheme: each output's bound: 'alpha' (as configured), 'pattern' (output_fraction "
        "x the largest |U_j - U_j(0)| PI alone needs on the training pattern, recorded by `edge train` and "
        "carried by the checkpoint; alpha until recorded) or 'wider' (the larger of the two, alpha a floor); "
        "the learning step is kept the same in units of the bound",
    )
    output_fraction: float = Field(
        default=0.6, gt=0, le=10, description="output_range 'pattern': the bound as a fraction of the PI's U span"
    )
    dead_times: list[Duration | None] | None = Field(
        default=None,
        description="each loop's dead time (OUT -> PV), None where unknown; the configuration layer fills it "
        "from loops[].dead_time, so the presets hold no plant numbers",
    )
    decay_by_signal: dict[SignalGroup, float] = Field(
        default_factory=dict,
        description="safe scheme: weight_decay of the hidden weights fed by these "
        "signal groups (the rest, and the output layer, use weight_decay)",
    )
    weight_max: float = Field(default=0.3, gt=0, description="bound on |w| (safe scheme)")
    weight_decay: float = Field(default=1e-4, ge=0, description="fraction of each weight removed per eta_period")
    grad_clip: float = Field(default=10.0, gt=0, description="bound on the norm of one learning step's gradient")
    error_clip: float = Field(default=1.0, gt=0, description="bound on |T-O|/alpha per output (safe scheme)")
    supervisor: SupervisorConfig = Field(default_factory=SupervisorConfig)
    guard: GuardConfig = Field(default_factory=GuardConfig)
    adapt: AdaptConfig = Field(default_factory=AdaptConfig)

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("preset") is not None:
            preset = PRESETS.get(data["preset"])
            if preset is None:
                return data  # the Literal check reports the unknown name
            return {**preset, **data}
        return data

    @model_validator(mode="after")
    def _check(self) -> NeuralConfig:
        alphas = self.alpha if isinstance(self.alpha, list) else [self.alpha]
        if not alphas or any(not a > 0 for a in alphas):
            raise ValueError("alpha must be > 0 (one number or one per loop)")
        if self.eta_period <= 0:
            raise ValueError("eta_period must be > 0")
        if len(set(self.signals)) != len(self.signals):
            raise ValueError("signals must not repeat")
        for name, table in (("center", self.center), ("span", self.span)):
            for key, value in table.items():
                values = value if isinstance(value, list) else [value]
                if name == "span" and any(not v > 0 for v in values):
                    raise ValueError(f"span.{key} must be > 0")
        for name, ages in (("lag_times", self.lag_times), ("lag_ages", self.lag_ages)):
            if ages is not None and (not ages or min(ages) != 0):
                raise ValueError(f"{name} must be non-empty, >= 0 and include 0 (the current sample)")
        if self.supervisor.good_ratio > self.supervisor.degrade_ratio:
            raise ValueError("supervisor.good_ratio must not exceed supervisor.degrade_ratio")
        if self.credit_decouple is not None and self.credit != "coupled":
            raise ValueError(f"credit_decouple needs credit 'coupled' (credit is {self.credit!r})")
        return self

    @classmethod
    def preset_config(cls, name: str = "lee-park-2000-safe", **overrides: Any) -> NeuralConfig:
        """The named preset with overrides, e.g. ``NeuralConfig.preset_config(scheme="literal")``."""
        return cls.model_validate({"preset": name, **overrides})

    def spacing_samples(self, dt: float) -> int:
        """Lag spacing in samples at period dt (at least one)."""
        if self.lag_spacing == ONE_SAMPLE:
            return 1
        spacing = self.eta_period if self.lag_spacing == "eta_period" else float(self.lag_spacing)
        return max(1, int(round(spacing / dt)))

    def lag_offsets(self, dt: float) -> list[int]:
        """Age of every lag in samples at period dt: ``lag_times`` or ``lag_ages`` rounded
        (duplicates dropped), else n * spacing."""
        if self.lag_times is not None:
            return sorted({int(round(t / dt)) for t in self.lag_times})
        if self.lag_ages is not None:
            unit = self.lag_unit_seconds()
            return sorted({int(round(a * unit / dt)) for a in self.lag_ages})
        step = self.spacing_samples(dt)
        return [n * step for n in range(self.lags)]

    def lag_unit_seconds(self) -> float:
        """The time unit of ``lag_ages`` in seconds (``lag_unit``)."""
        if self.lag_unit == "eta_period":
            return float(self.eta_period)
        if self.lag_unit == DEAD_TIME:
            known = [t for t in (self.dead_times or []) if t is not None and t > 0]
            return float(max(known)) if known else float(self.eta_period)
        return float(self.lag_unit)

    def dr_gain_at(self, dt: float) -> float:
        """The gain on the dr input at sample period dt (``dr_scale``).

        Why 'period' is sqrt(eta_period / dt): a setpoint level is an input at every sample, the
        announced change only in the one sample before a step, whatever the period; so at a
        period eta_period / n the level path takes part in n times as many learning steps per
        unit time as at eta_period and the dr path in the same number. A gain g on an input
        scales its first-layer learning step by g squared, so g = sqrt(n) restores the two paths'
        ratio the presets were tuned with at eta_period (docs/neural/round4-servo.md).
        """
        if self.dr_scale == "period":
            return math.sqrt(self.eta_period / dt)
        return float(self.dr_scale)

    def ff_taps(self, dt: float) -> int:
        """Taps of the feed-forward path at period dt (0: no path): one per sample over
        ``ff_horizon`` lag units, the current sample included."""
        if self.scheme != "safe" or not self.ff_horizon > 0:
            return 0
        return int(round(self.ff_horizon * self.lag_unit_seconds() / dt)) + 1

    def n_lags(self, dt: float) -> int:
        return len(self.lag_offsets(dt))

    def learn_delay_samples(self, n_loops: int, dt: float) -> list[int]:
        """Each loop's learning delay in samples (0 in the literal scheme: the paper has none)."""
        if self.scheme != "safe":
            return [0] * n_loops
        if self.learn_delay == DEAD_TIME:
            known = self.dead_times or [None] * n_loops
            if len(known) != n_loops:
                raise NeuralSetupError(
                    "dead_times", f"dead_times needs one entry per loop ({n_loops}), got {len(known)}"
                )
            # the loop's dead time less one sample, never less than one sample (the error of
            # k-1 cannot have been caused by the input of k-1 itself); one sample where it is
            # not known. "Less one sample" was chosen on validation seeds over the dead time
            # itself (docs/NEURAL.md, "Learning delay from the dead times")
            return [1 if t is None else max(1, int(np.rint(t / dt)) - 1) for t in known]
        if isinstance(self.learn_delay, str):  # "1 sample"
            return [1] * n_loops
        delays: list[float] = self.learn_delay if isinstance(self.learn_delay, list) else [self.learn_delay] * n_loops
        if len(delays) != n_loops:
            raise NeuralSetupError(
                "learn_delay", f"learn_delay needs one duration or {n_loops} (one per loop), got {len(delays)}"
            )
        if any(d < 0 for d in delays):
            raise NeuralSetupError("learn_delay", "learn_delay must be >= 0")
        # a non-zero delay never rounds to zero samples: at a period longer than the delay the
        # error of k-1 still cannot have been caused by the input of k-1 itself (docs/NEURAL.md,
        # "Sample period": [1 min, 2 min] at 3 min gave [0, 1] and froze; [1, 1] is measured better)
        return [max(1, int(np.rint(d / dt))) if d > 0 else 0 for d in delays]

    def fingerprint(self, n_loops: int, n_disturbances: int, dt: float) -> str:
        """Hash of everything that gives the weights their meaning.

        A checkpoint is only loaded when this matches: the network structure, the
        scaling of its inputs and outputs, and the sample period (lags are in samples).
        Learning-rate and supervisor settings do not change the meaning of weights and
        are left out, so they can be retuned without losing a trained network.
        """
        meaning = {
            "hidden": self.hidden,
            "lags": self.lags,
            "lag_spacing": self.spacing_samples(dt),
            "signals": sorted(self.signals),
            "alpha": self.alpha,
            "beta": self.beta,
            "center": self.center,
            "span": self.span,
            "scheme_inputs": self.scheme,
            "n_loops": n_loops,
            "n_disturbances": n_disturbances,
            "dt": dt,
        }
        if self.output_range != "alpha":  # only then: earlier fingerprints stay
            meaning["output_range"] = [self.output_range, self.output_fraction]
        if self.lag_times is not None or self.lag_ages is not None:  # only then: uniform-lag fingerprints stay
            meaning["lag_offsets"] = self.lag_offsets(dt)
        gain = self.dr_gain_at(dt) if self.scheme == "safe" and "dr" in self.signals else 1.0
        if gain != 1.0:  # only then: older checkpoints keep their fingerprint
            meaning["dr_gain"] = round(gain, 12)
        if self.ff_taps(dt):  # only then: checkpoints without the path keep their fingerprint
            meaning["ff"] = [self.ff_taps(dt), self.ff_bound]
        text = json.dumps(meaning, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]
