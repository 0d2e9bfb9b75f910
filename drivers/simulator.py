"""The in-process simulator driver: a plant model is just another hardware plugin.

It holds an exact discrete plant (sim.plant) and a scenario (sim.scenarios) and
answers reads and writes like a field device would:

* address = a plant output name (``y1``): the measured output, read-only;
* a manipulated input name (``u1``): written by the controller, read back as held;
* a disturbance name (``d``): the scenario's value, read-only (a measured feed flow);
* a setpoint name (``r1``): the scenario's setpoint, read-only (the operator's SP);
* ``r1.next``: the setpoint one sample ahead (what a DCS with a recipe knows).

The plant (``sim.plant_host.PlantHost``, shared with the plant servers) advances by the
injected clock: on every read it is stepped up to the current time with the inputs
written last held over each step, so with the simulated clock a run is deterministic and
with the wall clock it runs in real time.
Faults can be injected per tag and time window to exercise the controller's fail-safe
behaviour: on reads ``bad``, ``stale``, ``nan``, ``freeze`` (the value stops changing)
and ``uncertain`` (the device doubts the value); on writes ``refuse`` (the device
refuses the write) and ``ignore`` (it acknowledges but keeps the old value, which a
``readback`` tag shows).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Literal

from pydantic import BaseModel, Field, field_validator, model_validator

from drivers.base import ACCEPTED, Capabilities, Driver, Quality, Reading, TagBinding, WriteResult, refused
from edge.clock import Clock
from edge.errors import ConfigError, DriverError, ScenarioError
from edge.schema import StrictModel
from edge.units import Duration
from sim.plant_config import PlantOptions
from sim.plant_host import PlantHost
from sim.scenarios import ScenarioSpec


class FaultSpec(StrictModel):
    """Make one tag misbehave from ``start`` to ``end`` (simulated time)."""

    tag: str
    start: Duration
    end: Duration
    kind: Literal["bad", "stale", "nan", "freeze", "uncertain", "refuse", "ignore"] = "bad"

    @model_validator(mode="after")
    def _window(self) -> FaultSpec:
        if not self.end > self.start:
            raise ValueError("fault end must be after start")
        return self


class ScenarioAmplitudes(StrictModel):
    """Step sizes of the random scenarios (training and the three tests): +/- this per
    setpoint and per disturbance, one number for all or one per signal."""

    setpoints: float | list[float] = Field(default=1.0, description="setpoint steps within +/- this")
    disturbances: float | list[float] = Field(default=0.5, description="disturbance steps within +/- this")

    @field_validator("setpoints", "disturbances")
    @classmethod
    def _finite(cls, v: float | list[float]) -> float | list[float]:
        values = v if isinstance(v, list) else [v]
        if not values or any(not (math.isfinite(a) and a >= 0) for a in values):
            raise ValueError(f"amplitudes must be finite numbers >= 0, got {v!r}")
        return v


class SimulatorOptions(StrictModel):
    plant: PlantOptions = Field(default_factory=PlantOptions)
    scenario: str = Field(default="none", description="servo[:LOOP[:SIZE]], regulatory, training[:SEED], csv:PATH ...")
    amplitudes: ScenarioAmplitudes = Field(
        default_factory=ScenarioAmplitudes, description="step sizes of training:SEED and the *-test:SEED scenarios"
    )
    setpoints: list[str] | None = Field(default=None, description="scenario setpoint names; default r1..rN")
    step: Duration | None = Field(default=None, description="plant step; default the sample period")
    faults: list[FaultSpec] = Field(default_factory=list)

    @model_validator(mode="after")
    def _amplitudes_per_signal(self) -> SimulatorOptions:
        """A list of amplitudes has one per setpoint (disturbance): said here, with the key,
        rather than when the scenario is built."""
        outs, _, dists = self.plant.signal_names()
        n_sp = len(self.setpoints or outs)
        for key, value, n in (
            ("setpoints", self.amplitudes.setpoints, n_sp),
            ("disturbances", self.amplitudes.disturbances, len(dists)),
        ):
            if isinstance(value, list) and len(value) != n:
                raise ValueError(f"amplitudes.{key}: {len(value)} values for {n} {key}; give one number or {n}")
        return self

    def scenario_spec(self, spec: str | None = None) -> ScenarioSpec:
        """The scenario (``spec`` overrides the configured one, as ``edge run --scenario``) with its amplitudes."""
        a = self.amplitudes
        return ScenarioSpec(spec or self.scenario, a.setpoints, a.disturbances)


class SimulatorDriver(Driver):
    options_model = SimulatorOptions
    capabilities = Capabilities(in_process=True, advances_with_clock=True)

    options: SimulatorOptions

    @classmethod
    def signal_names(cls, options: SimulatorOptions) -> tuple[list[str], list[str], list[str], list[str]]:
        """(outputs, manipulated, disturbances, setpoints) this plant answers to."""
        outs, mvs, dists = options.plant.signal_names()
        sps = options.setpoints or [f"r{i + 1}" for i in range(len(outs))]
        return outs, mvs, dists, sps

    @classmethod
    def check_bindings(cls, options: BaseModel, tags: Sequence[TagBinding]) -> None:
        assert isinstance(options, SimulatorOptions)
        outs, mvs, dists, sps = cls.signal_names(options)
        readable = set(outs) | set(mvs) | set(dists) | set(sps) | {f"{s}.next" for s in sps} | {"k"}
        for tag in tags:
            if tag.address not in readable:
                raise ValueError(
                    f"tag {tag.name!r}: address {tag.address!r} is not a signal of the simulated plant "
                    f"(known: {', '.join(sorted(readable))})"
                )
            if tag.writable and tag.address not in mvs:
                raise ValueError(f"tag {tag.name!r}: only manipulated inputs ({', '.join(mvs)}) can be written")
        names = {t.name for t in tags}
        for fault in options.faults:
            if fault.tag not in names:
                raise ValueError(f"fault on unknown tag {fault.tag!r}")

    def __init__(
        self, name: str, options: SimulatorOptions, tags: Sequence[TagBinding], clock: Clock, sample_period: float
    ) -> None:
        super().__init__(name, options, tags, clock, sample_period)
        self.host: PlantHost | None = None
        self._frozen: dict[str, Reading] = {}
        self._last: dict[str, Reading] = {}
        self._t0 = 0.0

    def configure(self) -> None:
        """Build the plant and the scenario now, so a bad plant or scenario is a config error."""
        try:
            self.host = PlantHost(
                self.options.plant,
                self.options.scenario_spec(),
                self.sample_period,
                setpoints=self.options.setpoints,
                step=self.options.step,
            )
        except ConfigError as exc:
            raise ConfigError(f"simulator {self.name!r}: {exc}") from exc
        except ScenarioError:
            raise

    async def activate(self) -> None:
        if self.host is None:
            self.configure()
        self._t0 = self.clock.now()
        self._health.state = "connected"

    def run_length(self) -> float | None:
        if self.host is None or self.host.scenario.name == "none":
            return None
        return self.host.scenario.duration

    def _advance(self) -> float:
        assert self.host is not None
        t = self.clock.now() - self._t0
        self.host.advance_to(t)
        return t

    def _fault(self, tag: str, t: float) -> str | None:
        for fault in self.options.faults:
            if fault.tag == tag and fault.start <= t < fault.end:
                return fault.kind
        return None

    async def read(self, tags: Sequence[str]) -> dict[str, Reading]:
        if self.host is None or self._health.state != "connected":
            raise DriverError(f"simulator {self.name!r}: read before activate")
        t = self._advance()
        now = self.clock.now()
        out: dict[str, Reading] = {}
        for name in tags:
            reading = Reading(self.host.value(self.tags[name].address, t), Quality.GOOD, now)
            kind = self._fault(name, t)
            if kind == "bad":
                reading = Reading(reading.value, Quality.BAD, now, "injected fault")
            elif kind == "nan":
                reading = Reading(math.nan, Quality.GOOD, now)
            elif kind == "uncertain":
                reading = Reading(reading.value, Quality.UNCERTAIN, now, "injected: uncertain")
            elif kind in ("stale", "freeze"):
                # a value that stopped updating: last value and its old timestamp
                held = self._frozen.setdefault(name, self._last.get(name, reading))
                reading = held if kind == "freeze" else Reading(held.value, Quality.STALE, held.timestamp)
            else:
                self._frozen.pop(name, None)
            self._last[name] = reading
            out[name] = reading
        return out

    async def write(self, values: Mapping[str, float]) -> dict[str, WriteResult]:
        if self.host is None or self._health.state != "connected":
            return {name: refused("not active") for name in values}
        t = self._advance()
        results: dict[str, WriteResult] = {}
        for name, value in values.items():
            tag = self.tags.get(name)
            if tag is None or not tag.writable:
                raise DriverError(f"simulator {self.name!r}: tag {name!r} is not writable")
            kind = self._fault(name, t)
            if kind == "refuse":
                results[name] = refused("injected: device refused the write")
                continue
            if kind == "ignore":
                results[name] = ACCEPTED  # acknowledged, not applied
                continue
            try:
                self.host.set_input(tag.address, float(value))
            except ValueError as exc:
                results[name] = refused(str(exc))
            else:
                results[name] = ACCEPTED
        return results

    async def close(self) -> None:
        """Nothing to release; the plant is kept so a test can inspect it after the run."""
        self._health.state = "closed"
