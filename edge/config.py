"""The configuration schema and its loader.

One YAML file describes a deployment: the sample period, the drivers (by registry name,
with their own validated options), the tags (signal name -> driver address, scaling,
limits, staleness), the loops (PV / SP / OUT tags, ISA tunings, limits, fail-safe) and
the disturbances the neural controller sees. Every duration carries its unit.

Errors are collected and reported as ``FILE:LINE: key.path: message``, one line each,
raised as a single ConfigError; the CLI prints it and exits with code 2.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, PrivateAttr, ValidationError, field_validator, model_validator

from drivers import available_drivers, load_driver_class
from drivers.base import Driver, Resolution, TagBinding, TagError
from edge.errors import ConfigError
from edge.face.config import FaceConfig
from edge.schema import StrictModel
from edge.sparkplug.config import SparkplugConfig
from edge.trend import TrendOptions
from edge.units import Duration, Rate
from edge.yaml_lines import KeyPath, format_path, line_of, load_yaml_with_lines

Limits = tuple[float, float]


def _check_limits(value: Limits | None) -> Limits | None:
    if value is None:
        return value
    lo, hi = value
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError("limits must be finite numbers [lo, hi]")
    if not lo < hi:
        raise ValueError(f"limits [lo, hi] need lo < hi, got [{lo:g}, {hi:g}]")
    return value


class ScaleConfig(StrictModel):
    """Raw -> engineering units: ``eu = raw * gain + offset``, or a raw range mapped to an EU range."""

    gain: float | None = None
    offset: float | None = None
    raw: Limits | None = None
    eu: Limits | None = None

    @model_validator(mode="after")
    def _one_form(self) -> ScaleConfig:
        linear = self.gain is not None or self.offset is not None
        ranged = self.raw is not None or self.eu is not None
        if linear and ranged:
            raise ValueError("use either gain/offset or raw/eu ranges, not both")
        if ranged and (self.raw is None or self.eu is None):
            raise ValueError("a range scale needs both 'raw' and 'eu'")
        if self.raw is not None and self.raw[0] == self.raw[1]:
            raise ValueError("raw range must not be empty")
        if self.gain is not None and (self.gain == 0 or not math.isfinite(self.gain)):
            raise ValueError("gain must be finite and non-zero")
        return self

    def coefficients(self) -> tuple[float, float]:
        """(gain, offset) of ``eu = raw * gain + offset``."""
        if self.raw is not None and self.eu is not None:
            gain = (self.eu[1] - self.eu[0]) / (self.raw[1] - self.raw[0])
            return gain, self.eu[0] - self.raw[0] * gain
        return (1.0 if self.gain is None else self.gain), (0.0 if self.offset is None else self.offset)


class TagConfig(StrictModel):
    """One named signal: where it lives, how to scale it, what values are valid."""

    driver: str
    address: Any
    writable: bool = False
    limits: Limits | None = Field(default=None, description="inputs: valid range (outside: bad); outputs: write limits")
    scale: ScaleConfig | None = None
    unit: str | None = None
    max_age: Duration | None = Field(default=None, description="a good value older than this is stale")
    max_age_by: Literal["receipt", "source"] = Field(
        default="receipt",
        description="age from the time of receipt, or from the device's own timestamp (needs run.clocks_in_sync)",
    )
    uncertain: Literal["use", "hold", "failsafe"] = Field(
        default="failsafe",
        description="an UNCERTAIN value: use it, hold the last good value (up to max_age), or fail safe",
    )
    readback: bool = Field(default=False, description="outputs: read the value the device holds each sample")
    readback_tolerance: float | None = Field(
        default=None,
        gt=0,
        description="outputs: |held - written| above this is an alarm; default from the device's resolution "
        "(half a count of an integer register, through the scale) and at least 1e-4 of the limits' span",
    )
    max_failed_writes: int = Field(
        default=3,
        ge=1,
        le=1_000_000,
        description="outputs: this many refused writes in a row put the loop in fail-safe",
    )
    frozen_after: Duration | None = Field(
        default=None,
        description="unchanged this long while the loop moves its output: UNCERTAIN, twice as long: BAD (edge/frozen.py)",
    )
    description: str | None = None

    _limits = field_validator("limits")(_check_limits)

    @field_validator("frozen_after")
    @classmethod
    def _frozen_positive(cls, value: float | None) -> float | None:
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError("frozen_after must be > 0")
        return value

    @model_validator(mode="after")
    def _output_keys(self) -> TagConfig:
        if self.readback and not self.writable:
            raise ValueError("readback applies to outputs (writable: true) only")
        return self

    @property
    def is_read(self) -> bool:
        """Read each sample: every input, and an output with readback."""
        return not self.writable or self.readback

    #: how finely the device holds the value, in EU (half-step, relative): set by parse_config
    #: from the driver's ``resolution`` (drivers/base.py) and the tag's scale
    _held_within: tuple[float, float] = PrivateAttr(default=(0.0, 0.0))

    def tolerance(self, written: float = 0.0) -> float:
        """The readback tolerance (EU) at a written value: ``readback_tolerance`` when set;
        else the larger of 1e-4 of the limits' span (1e-6 without limits) and what writing
        and reading back through the device's data type may change: half a step of its
        resolution (an int16 register: half a count, times the scale's gain), its relative
        rounding (float32: 2**-24 of the raw value) and the scaling's float arithmetic."""
        if self.readback_tolerance is not None:
            return self.readback_tolerance
        floor = 1e-6 if self.limits is None else 1e-4 * (self.limits[1] - self.limits[0])
        return max(floor, self._rounding_bound(written))

    def _rounding_bound(self, written: float) -> float:
        half_step, relative = self._held_within
        offset = self.scale.coefficients()[1] if self.scale is not None else 0.0
        arithmetic = 4.0 * sys.float_info.epsilon * (abs(written) + abs(offset) + half_step)
        return half_step + relative * abs(written - offset) + arithmetic


class DriverConfig(StrictModel):
    type: str
    options: dict[str, Any] = Field(default_factory=dict)
    peer: Literal["device", "lockstep-simulator"] = Field(
        default="device",
        description="what is behind a driver with a wire: a device (a plant: real time, the wall clock), or a "
        "lockstep simulator (edge sim serve --lockstep: it advances one sample per write, so the run may "
        "use the simulated clock)",
    )


class FailSafeConfig(StrictModel):
    """What a loop writes while its PV or SP is bad or stale, and at shutdown."""

    action: Literal["hold", "value"] = "hold"
    value: float | None = None

    @model_validator(mode="after")
    def _value_given(self) -> FailSafeConfig:
        if self.action == "value" and (self.value is None or not math.isfinite(self.value)):
            raise ValueError("action 'value' needs a finite 'value'")
        return self


class StartupConfig(StrictModel):
    """How a loop takes its output at start and after a reconnect of its output's driver
    (docs/CONFIG.md, "Start and restart"). With a usable readback of the OUT tag the loop
    always starts from the value the device holds; this says what it does without one."""

    without_readback: Literal["hold", "initial_output"] = Field(
        default="hold",
        description="no readback configured, or the readback not GOOD: 'hold' writes nothing (loop state INIT) "
        "until the readback is GOOD or an operator releases the loop; 'initial_output' starts from initial_output "
        "(after a reconnect: from the last output), as before readback initialisation",
    )


class LoopConfig(StrictModel):
    """One PID loop: PV tag -> OUT tag, setpoint from a tag or a constant."""

    name: str
    pv: str
    sp: str | float
    sp_next: str | None = Field(default=None, description="tag with the next setpoint, when the DCS knows it")
    out: str
    kc: float
    ti: Duration
    td: Duration = 0.0
    setpoint_weight: float = Field(default=1.0, ge=0.0, le=1.0)
    derivative_filter: float = Field(default=10.0, gt=0.0, description="N: derivative filter time = td / N")
    tracking_time: Duration | None = Field(default=None, description="anti-windup Tt; default ti")
    anti_windup: bool = True
    out_limits: Limits | None = Field(default=None, description="default: the OUT tag's limits")
    rate_limit: Rate | None = Field(default=None, description="max output change, e.g. '0.05 /min'")
    mode: Literal["AUTO", "MAN"] = "AUTO"
    mode_tag: str | None = Field(default=None, description="tag: >= 0.5 AUTO, < 0.5 MAN (operator on the DCS)")
    manual_tag: str | None = Field(default=None, description="tag with the operator's MAN output")
    initial_output: float = 0.0
    failsafe: FailSafeConfig = Field(default_factory=FailSafeConfig)
    startup: StartupConfig = Field(default_factory=StartupConfig, description="start and restart without a readback")
    dead_time: Duration | None = Field(
        default=None,
        ge=0,
        description="dead time from OUT to PV, as a commissioning bump test shows it (`edge train` reports the "
        "simulator's); the neural preset's learning delay is derived from it (docs/NEURAL.md)",
    )

    _limits = field_validator("out_limits")(_check_limits)

    @field_validator("kc")
    @classmethod
    def _kc_nonzero(cls, kc: float) -> float:
        if kc == 0 or not math.isfinite(kc):
            raise ValueError("kc must be finite and non-zero (its sign sets the action)")
        return kc

    @field_validator("ti")
    @classmethod
    def _ti_positive(cls, ti: float) -> float:
        if ti <= 0:
            raise ValueError("ti must be > 0")
        return ti


class RunConfig(StrictModel):
    """How ``edge run`` behaves unless the command line says otherwise."""

    duration: Duration | None = Field(default=None, description="default: the scenario's length, else until stopped")
    clock: Literal["auto", "wall", "simulated"] = Field(
        default="auto", description="auto: simulated when every driver is in-process, else wall"
    )
    speed: float | None = Field(default=None, ge=0, description="simulated clock: 0/None as fast as possible")
    out_dir: str = "runs/latest"
    progress: bool = True
    metrics_port: int | None = Field(default=None, ge=0, le=65535, description="Prometheus endpoint; off by default")
    metrics_host: str = Field(default="127.0.0.1", description="address the metrics endpoint binds to")
    metrics_allow_remote: bool = Field(
        default=False, description="allow a non-loopback metrics_host (no authentication: put a proxy in front)"
    )
    clocks_in_sync: bool = Field(
        default=False, description="the devices' clocks and this PC's are synchronised (allows max_age_by: source)"
    )
    audit_file: str | None = Field(default=None, description="append every operator command as a JSON line here")
    trend: TrendOptions = Field(default_factory=TrendOptions, description="rolling trend files in out_dir")
    watchdog: list[str] = Field(
        default_factory=list,
        description="tags (a device's sample counter) whose BAD puts every loop of that driver in fail-safe",
    )


class NeuralRuntimeConfig(StrictModel):
    """The runtime side of the ``neural`` block: operator tags, checkpoints, how it is trained.

    These keys sit in the same ``neural:`` mapping as the network's own settings
    (``edge.neural.config.NeuralConfig``); they are split off before that schema sees
    the rest, because they are about wiring, persistence and training, not about the
    network (so they are not in its checkpoint fingerprint either).
    """

    enable_tag: str | None = Field(
        default=None, description="DCS tag: rising to >= 0.5 switches the network on, falling below 0.5 switches it off"
    )
    learn_tag: str | None = Field(default=None, description="DCS tag: >= 0.5 learning, < 0.5 frozen (on changes)")
    checkpoint: str | None = Field(
        default=None,
        description="weights file: loaded at start when compatible, saved every checkpoint_interval and at shutdown",
    )
    checkpoint_interval: Duration = Field(default=3600.0, description="simulated or wall time between saves")
    learning_rate_scale: float = Field(
        default=1.0,
        gt=0,
        le=1,
        description="edge run learns at this fraction of the training rate (eta); "
        "below 1 a trained network adapts without refitting itself to the latest pattern",
    )
    training_pattern_every: int = Field(
        default=0,
        ge=0,
        le=100_000,
        description="edge train: a new training pattern every this many cycles; "
        "0 (default) repeats one pattern for every cycle, the paper's scheme (edge train --pattern-every wins)",
    )
    training_cycles: int = Field(
        default=110,
        ge=1,
        le=100_000,
        description="edge train: 900-minute cycles to train (default 110, the paper's; edge train --cycles wins)",
    )

    @field_validator("checkpoint_interval")
    @classmethod
    def _interval_positive(cls, value: float) -> float:
        if value <= 0:
            raise ValueError("checkpoint_interval must be > 0")
        return value


NEURAL_RUNTIME_KEYS = frozenset(NeuralRuntimeConfig.model_fields)


def split_neural(section: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(runtime keys, network keys) of a ``neural`` mapping."""
    runtime = {k: v for k, v in section.items() if k in NEURAL_RUNTIME_KEYS}
    network = {k: v for k, v in section.items() if k not in NEURAL_RUNTIME_KEYS}
    return runtime, network


class AppConfig(StrictModel):
    sample_period: Duration = 60.0
    drivers: dict[str, DriverConfig]
    tags: dict[str, TagConfig]
    loops: list[LoopConfig] = Field(min_length=1)
    disturbances: list[str] = Field(default_factory=list)
    run: RunConfig = Field(default_factory=RunConfig)
    neural: dict[str, Any] | None = None
    face: FaceConfig | None = Field(default=None, description="the controller's own OPC UA server (docs/FACE.md)")
    sparkplug: SparkplugConfig | None = Field(default=None, description="Sparkplug B edge node (docs/SPARKPLUG.md)")

    @field_validator("sample_period")
    @classmethod
    def _period_positive(cls, period: float) -> float:
        if period <= 0:
            raise ValueError("sample_period must be > 0")
        return period

    # filled by parse_config: where the file came from and the validated driver options
    _source: str = PrivateAttr(default="<memory>")
    _driver_options: dict[str, Any] = PrivateAttr(default_factory=dict)
    _lines: dict[KeyPath, int] = PrivateAttr(default_factory=dict)

    @property
    def source(self) -> str:
        return self._source

    def locate(self, path: KeyPath, message: str) -> str:
        """``FILE:LINE: key.path: message`` for a problem found after parsing (build time)."""
        line = line_of(path, self._lines)
        where = f"{self._source}:{line}" if line is not None else self._source
        return f"{where}: {format_path(path)}: {message}"

    def neural_runtime(self) -> NeuralRuntimeConfig | None:
        if self.neural is None:
            return None
        return NeuralRuntimeConfig.model_validate(split_neural(self.neural)[0])

    def neural_network(self) -> Any:
        """The validated ``edge.neural.config.NeuralConfig`` (None without a ``neural`` block)."""
        if self.neural is None:
            return None
        from edge.neural.config import NeuralConfig

        return NeuralConfig.model_validate({**self.loop_dead_times(), **split_neural(self.neural)[1]})

    def loop_dead_times(self) -> dict[str, Any]:
        """``{"dead_times": [...]}`` from the loops' declared ``dead_time`` (None where not
        declared), for the neural block: the control logic never sees the plant model, so
        the configuration passes these numbers in (empty when no loop declares one)."""
        times = [None if loop.dead_time is None else f"{loop.dead_time!r} s" for loop in self.loops]
        return {"dead_times": times} if any(t is not None for t in times) else {}

    def loop_out_limits(self, loop: LoopConfig) -> Limits:
        if loop.out_limits is not None:
            return loop.out_limits
        tag_limits = self.tags[loop.out].limits
        assert tag_limits is not None  # enforced by cross-checks
        return tag_limits


class _Problems:
    """Collects located errors so one run of validate reports all of them."""

    def __init__(self, source: str, lines: dict[KeyPath, int]) -> None:
        self.source, self.lines, self.items = source, lines, []  # type: ignore[var-annotated]

    def add(self, path: KeyPath, message: str) -> None:
        line = line_of(path, self.lines)
        where = f"{self.source}:{line}" if line is not None else self.source
        self.items.append(f"{where}: {format_path(path)}: {message}")

    def add_validation(self, prefix: KeyPath, exc: ValidationError) -> None:
        for err in exc.errors():
            loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith(("function-", "tagged-"))))
            msg = err["msg"].removeprefix("Value error, ")
            if err["type"] == "missing":
                msg = "required key is missing"
            elif err["type"] == "extra_forbidden":
                msg = "unknown key (check the spelling; see docs/CONFIG.md)"
            self.add(prefix + loc, msg)

    def raise_if_any(self) -> None:
        if self.items:
            head = f"{len(self.items)} configuration error(s):" if len(self.items) > 1 else "configuration error:"
            raise ConfigError("\n".join([head, *self.items]))


def _cross_check(cfg: AppConfig, p: _Problems) -> dict[str, Any]:
    """Checks that span sections; returns validated driver options by driver name."""
    tags = cfg.tags
    driver_options: dict[str, Any] = {}
    for name, drv in cfg.drivers.items():
        if drv.type not in available_drivers():
            p.add(
                ("drivers", name, "type"),
                f"unknown driver type {drv.type!r}; available: {', '.join(available_drivers())}",
            )
            continue
        try:
            cls = load_driver_class(drv.type)
        except ConfigError as exc:
            p.add(("drivers", name, "type"), str(exc))
            continue
        try:
            driver_options[name] = cls.options_model.model_validate(drv.options)
        except ValidationError as exc:
            p.add_validation(("drivers", name, "options"), exc)
    bindings: dict[str, list[TagBinding]] = {}
    for tname, tag in tags.items():
        if tag.driver not in cfg.drivers:
            p.add(("tags", tname, "driver"), f"driver {tag.driver!r} is not defined under 'drivers'")
            continue
        if tag.driver not in driver_options:
            continue
        cls = load_driver_class(cfg.drivers[tag.driver].type)
        try:
            address = cls.validate_address(tag.address)
        except ValidationError as exc:
            p.add_validation(("tags", tname, "address"), exc)
            continue
        except ValueError as exc:
            p.add(("tags", tname, "address"), str(exc))
            continue
        bindings.setdefault(tag.driver, []).append(TagBinding(tname, address, tag.writable, tag.is_read, tag.max_age))
    for dname, binds in bindings.items():
        cls = load_driver_class(cfg.drivers[dname].type)
        try:
            cls.check_bindings(driver_options[dname], binds)
            declared = cls.default_limits(driver_options[dname], binds)
        except TagError as exc:  # the tags' lines, not the driver's
            for tname, message in exc.problems:
                p.add(("tags", tname, "address") if tname in tags else ("drivers", dname), message)
            continue
        except ValueError as exc:
            p.add(("drivers", dname), str(exc))
            continue
        for tname, (lo, hi) in declared.items():  # the device's declared range, in EU
            tag = tags[tname]
            if tag.limits is None:
                gain, offset = tag.scale.coefficients() if tag.scale is not None else (1.0, 0.0)
                a, b = sorted((lo * gain + offset, hi * gain + offset))
                tags[tname] = tag.model_copy(update={"limits": (a, b)})
        _note_resolutions(cfg, dname, cls, driver_options[dname], binds, p)

    def need_tag(path: KeyPath, name: str | None, *, writable: bool = False) -> None:
        if name is None:
            return
        if name not in tags:
            p.add(path, f"tag {name!r} is used but not defined under 'tags'")
        elif writable and not tags[name].writable:
            p.add(path, f"tag {name!r} is written by the controller but not declared 'writable: true'")
        elif not writable and not tags[name].is_read:
            p.add(
                path,
                f"tag {name!r} is read here but is an output (writable: true) that is never read; "
                "use an input tag, or set 'readback: true' on it",
            )

    seen_outputs: dict[str, int] = {}
    seen_names: set[str] = set()
    for i, loop in enumerate(cfg.loops):
        base: KeyPath = ("loops", i)
        if loop.name in seen_names:
            p.add(base + ("name",), f"loop name {loop.name!r} is used twice")
        seen_names.add(loop.name)
        need_tag(base + ("pv",), loop.pv)
        if isinstance(loop.sp, str):
            need_tag(base + ("sp",), loop.sp)
        need_tag(base + ("sp_next",), loop.sp_next)
        need_tag(base + ("out",), loop.out, writable=True)
        need_tag(base + ("mode_tag",), loop.mode_tag)
        need_tag(base + ("manual_tag",), loop.manual_tag)
        if loop.out in seen_outputs:
            p.add(base + ("out",), f"output tag {loop.out!r} is already driven by loops[{seen_outputs[loop.out]}]")
        seen_outputs[loop.out] = i
        out_tag = tags.get(loop.out)
        tag_limits = out_tag.limits if out_tag is not None else None
        limits = loop.out_limits or tag_limits
        if limits is None and out_tag is not None:
            p.add(base + ("out_limits",), f"no output limits: set out_limits here or limits on tag {loop.out!r}")
        elif limits is not None:
            if (
                tag_limits is not None
                and loop.out_limits is not None
                and not (tag_limits[0] <= limits[0] and limits[1] <= tag_limits[1])
            ):
                p.add(
                    base + ("out_limits",),
                    f"out_limits {list(limits)} exceed tag {loop.out!r} limits {list(tag_limits)}",
                )
            if not limits[0] <= loop.initial_output <= limits[1]:
                p.add(base + ("initial_output",), f"initial_output {loop.initial_output:g} is outside {list(limits)}")
            fs = loop.failsafe
            if fs.action == "value" and fs.value is not None and not limits[0] <= fs.value <= limits[1]:
                p.add(
                    base + ("failsafe", "value"),
                    f"fail-safe value {fs.value:g} is outside the output limits {list(limits)}",
                )
    for j, dname in enumerate(cfg.disturbances):
        need_tag(("disturbances", j), dname)
    for j, wname in enumerate(cfg.run.watchdog):
        need_tag(("run", "watchdog", j), wname)
    for tname, tag in tags.items():
        if tag.max_age_by == "source" and not cfg.run.clocks_in_sync:
            p.add(
                ("tags", tname, "max_age_by"),
                "age by the device's timestamp needs 'run.clocks_in_sync: true' (the clocks must be synchronised)",
            )
        if tag.max_age_by == "source" and tag.max_age is None:
            p.add(("tags", tname, "max_age_by"), "max_age_by has no effect without max_age")
    _check_io_budget(cfg, driver_options, p)
    _check_readback_tolerances(cfg, p)
    _check_clock(cfg, p)
    if cfg.face is not None:
        _check_face(cfg, p)
    if cfg.sparkplug is not None:
        from edge.sparkplug.metrics import metric_names, writable_names

        loops = [lp.name for lp in cfg.loops]
        for path, message in cfg.sparkplug.problems(cfg.tags, metric_names(loops, cfg.drivers), writable_names(loops)):
            p.add(path, message)
    if not _is_loopback(cfg.run.metrics_host) and not cfg.run.metrics_allow_remote:
        p.add(
            ("run", "metrics_host"),
            f"{cfg.run.metrics_host!r} is not a loopback address: the metrics endpoint has no authentication; "
            "set 'metrics_allow_remote: true' to serve it anyway (better: a reverse proxy with authentication)",
        )
    return driver_options


def _note_resolutions(
    cfg: AppConfig, dname: str, cls: type[Driver], options: Any, binds: list[TagBinding], p: _Problems
) -> None:
    """Each tag's device resolution (driver units, ``Driver.resolution``) in EU, for its
    default readback tolerance (``TagConfig.tolerance``)."""
    try:
        resolutions: dict[str, Resolution] = cls.resolution(options, binds)
    except ValueError as exc:  # TagError included: a (third-party) driver's problem, located at it
        p.add(("drivers", dname), str(exc))
        return
    for name, res in resolutions.items():
        if name not in cfg.tags:
            continue
        tag = cfg.tags[name]
        gain = tag.scale.coefficients()[0] if tag.scale is not None else 1.0
        tag._held_within = (0.5 * res.step * abs(gain), res.relative)


def _check_readback_tolerances(cfg: AppConfig, p: _Problems) -> None:
    """A readback tolerance below half a step of what the device holds calls the register's
    own rounding a mismatch: nuisance alarms (an int16 register scaled to 0.024 EU a count
    under the old default of 0.01 EU alarmed on 10 of 60 samples of a ramping output,
    tests/test_config_traps.py; issue 21 counted 21 in a short run)."""
    for name, tag in cfg.tags.items():
        half_step = tag._held_within[0]
        if tag.readback and tag.readback_tolerance is not None and tag.readback_tolerance < half_step:
            p.add(
                ("tags", name, "readback_tolerance"),
                f"{tag.readback_tolerance:g} is below half a step of what the device holds ({half_step:.6g} EU: "
                f"its data type through the scale): every write's rounding would raise the readback alarm; "
                f"use at least {tag._rounding_bound(max(map(abs, tag.limits or (0.0,)))):.6g}, or leave it out "
                "(the default follows the resolution)",
            )


ClockMode = Literal["wall", "simulated"]


def _in_process(cfg: AppConfig) -> dict[str, bool]:
    """Per driver: in-process (no wire), by its ``capabilities``; a driver whose class cannot
    be loaded is left out (reported as such elsewhere)."""
    out = {}
    for name, drv in cfg.drivers.items():
        try:
            out[name] = load_driver_class(drv.type).capabilities.in_process
        except ConfigError:
            continue
    return out


def _wired_drivers(cfg: AppConfig) -> list[str]:
    """Drivers with a wire (not in-process)."""
    return [name for name, in_process in _in_process(cfg).items() if not in_process]


def clock_mode(cfg: AppConfig) -> tuple[ClockMode, str]:
    """The clock a run of ``cfg`` uses and why (for messages): ``run.clock``, or for
    ``auto`` simulated when every driver is in-process (no wire), else wall."""
    if cfg.run.clock != "auto":
        return cfg.run.clock, f"run.clock: {cfg.run.clock}"
    wired = _wired_drivers(cfg)
    if not wired:
        return "simulated", "run.clock: auto, every driver in-process"
    listed = ", ".join(f"{n!r} ({cfg.drivers[n].type})" for n in wired)
    return "wall", f"run.clock: auto, and driver {listed} talks to a device"


def _check_clock(cfg: AppConfig, p: _Problems) -> None:
    """The simulated clock only where nothing real is behind the wire, and a speed only on
    the simulated clock. The simulated clock runs its samples back to back: against a
    device, 20 samples wrote its outputs 20 times in 0.15 s (issue 21). It is right only
    for a driver whose peer advances with the writes, which the configuration says
    (``peer: lockstep-simulator``); the driver's class is never asked, only its capabilities."""
    wired = _wired_drivers(cfg)
    for name, in_process in _in_process(cfg).items():
        if in_process and cfg.drivers[name].peer != "device":
            drv = cfg.drivers[name]
            p.add(("drivers", name, "peer"), f"driver {name!r} ({drv.type}) is in-process: it has no peer to declare")
    if cfg.run.clock == "simulated":
        for name in wired:
            if cfg.drivers[name].peer == "lockstep-simulator":
                continue
            p.add(
                ("run", "clock"),
                f"the simulated clock runs samples back to back (as fast as the I/O answers), but driver {name!r} "
                f"({cfg.drivers[name].type}) talks to a device, which would get a burst of writes: use "
                "'clock: wall' for a device, or, for a lockstep plant server (edge sim serve --lockstep), declare "
                f"'drivers.{name}.peer: lockstep-simulator'",
            )
    mode, why = clock_mode(cfg)
    if cfg.run.speed is not None and mode == "wall":
        p.add(
            ("run", "speed"),
            f"speed applies to the simulated clock only, and this run is on the wall clock ({why}): "
            "a device's samples follow real time; remove 'speed'",
        )


def speed_argument_error(cfg: AppConfig, speed: float | None) -> str | None:
    """Why ``--speed`` cannot apply to a run of ``cfg`` (one line), or None. Refused, not
    warned about: asking for a speed-up says the user believes the run is simulated; on the
    wall clock it talks to a device in real time, and the run must stop before any I/O."""
    mode, why = clock_mode(cfg)
    if speed is None or mode == "simulated":
        return None
    return (
        f"{cfg.source}: --speed {speed:g} applies to the simulated clock only, and this run is on the wall "
        f"clock ({why}): it runs in real time against the device; drop --speed"
    )


def _check_face(cfg: AppConfig, p: _Problems) -> None:
    """The face's references to loops and tags (its own keys are checked by FaceConfig)."""
    assert cfg.face is not None
    names = {lp.name for lp in cfg.loops}
    for loop in cfg.face.shed:
        if loop not in names:
            p.add(("face", "shed", loop), f"no loop named {loop!r}; loops: {', '.join(sorted(names))}")
    hb = cfg.face.heartbeat
    if hb is not None and hb.tag is not None and hb.tag not in cfg.tags:
        p.add(("face", "heartbeat", "tag"), f"tag {hb.tag!r} is used but not defined under 'tags'")
    if hb is not None and hb.write_tag is not None:
        tag = cfg.tags.get(hb.write_tag)
        if tag is None or not tag.writable:
            p.add(("face", "heartbeat", "write_tag"), f"tag {hb.write_tag!r} must be defined with 'writable: true'")
        elif hb.write_tag in {lp.out for lp in cfg.loops}:
            p.add(("face", "heartbeat", "write_tag"), f"tag {hb.write_tag!r} is a loop's output")
    if not _is_loopback(cfg.face.host):
        import logging

        logging.getLogger("edge.config").warning(
            "face.host %r is not a loopback address: the face is reachable from the network", cfg.face.host
        )


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _check_io_budget(cfg: AppConfig, driver_options: dict[str, Any], p: _Problems) -> None:
    """A sample's I/O must fit its period: drivers run concurrently, each a read then a write."""
    for name, opts in driver_options.items():
        budget = load_driver_class(cfg.drivers[name].type).cycle_budget(opts)
        if budget is not None and budget >= cfg.sample_period:
            p.add(
                ("drivers", name, "options"),
                f"one read plus one write may take {budget:g} s (its timeouts), not less than the sample "
                f"period {cfg.sample_period:g} s: shorten the timeout or lengthen the period",
            )


def parse_config(data: Any, lines: dict[KeyPath, int] | None = None, source: str = "<memory>") -> AppConfig:
    """Validate already-loaded YAML data; raise ConfigError listing every problem with its line."""
    p = _Problems(source, lines or {})
    if not isinstance(data, dict):
        p.add((), "the file must be a mapping with sample_period, drivers, tags and loops")
        p.raise_if_any()
    try:
        cfg = AppConfig.model_validate(data)
    except ValidationError as exc:
        p.add_validation((), exc)
        p.raise_if_any()
        raise AssertionError("unreachable") from exc
    options = _cross_check(cfg, p)
    if cfg.neural is not None:
        _check_neural(cfg, p)
    p.raise_if_any()
    cfg._driver_options = options
    cfg._source = source
    cfg._lines = dict(lines or {})
    return cfg


def _check_neural(cfg: AppConfig, p: _Problems) -> None:
    """Validate the ``neural`` section: runtime keys here, the rest by the network's schema,
    then build the neural controller exactly as ``edge run`` does (sizes of this unit, its
    sample period), so a setting that validates also runs; a failure is a located error."""
    from edge.neural.augment import NeuralController
    from edge.neural.config import NeuralConfig, NeuralSetupError

    assert cfg.neural is not None
    runtime, network = split_neural(cfg.neural)
    try:
        rt = NeuralRuntimeConfig.model_validate(runtime)
    except ValidationError as exc:
        p.add_validation(("neural",), exc)
    else:
        for key in ("enable_tag", "learn_tag"):
            name = getattr(rt, key)
            if name is not None and name not in cfg.tags:
                p.add(("neural", key), f"tag {name!r} is used but not defined under 'tags'")
    try:
        net = NeuralConfig.model_validate({**cfg.loop_dead_times(), **network})
    except ValidationError as exc:
        p.add_validation(("neural",), exc)
        return
    try:
        NeuralController(net, len(cfg.loops), len(cfg.disturbances), cfg.sample_period)
    except NeuralSetupError as exc:
        p.add(("neural", *exc.key.split(".")), str(exc))
    except ValueError as exc:
        p.add(("neural",), f"the neural controller cannot be built for this unit: {exc}")


def load_config(path: str | Path) -> AppConfig:
    """Load and validate a YAML configuration file."""
    data, lines = load_yaml_with_lines(path)
    return parse_config(data, lines, str(path))


def driver_options(cfg: AppConfig) -> dict[str, Any]:
    """Validated options object of every driver (set by parse_config)."""
    return cfg._driver_options


def tag_bindings(cfg: AppConfig, driver: str) -> list[TagBinding]:
    """The tags bound to one driver, with validated addresses."""
    cls = load_driver_class(cfg.drivers[driver].type)
    return [
        TagBinding(name, cls.validate_address(tag.address), tag.writable, tag.is_read, tag.max_age)
        for name, tag in cfg.tags.items()
        if tag.driver == driver
    ]
