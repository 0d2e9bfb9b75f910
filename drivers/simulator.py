"""The in-process simulator driver: a plant model is just another hardware plugin.

It holds an exact discrete plant (sim.plant) and a scenario (sim.scenarios) and
answers reads and writes like a field device would:

* address = a plant output name (``y1``): the measured output, read-only;
* a manipulated input name (``u1``): written by the controller, read back as held;
* a disturbance name (``d``): the scenario's value, read-only (a measured feed flow);
* a setpoint name (``r1``): the scenario's setpoint, read-only (the operator's SP);
* ``r1.next``: the setpoint one sample ahead (what a DCS with a recipe knows).

The plant advances by the injected clock: on every read it is stepped up to the
current time with the inputs written last held over each step, so with the
simulated clock a run is deterministic and with the wall clock it runs in real time.
Faults can be injected per tag and time window (bad, stale, nan, frozen) to exercise
the controller's fail-safe behaviour.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from drivers.base import Driver, Quality, Reading, StrictModel, TagBinding
from edge.errors import DriverError
from edge.units import Duration
from sim.plant import FOPDTMatrix
from sim.plant_config import PlantOptions
from sim.scenarios import Scenario, parse_scenario_spec


class FaultSpec(StrictModel):
    """Make one tag misbehave from ``start`` to ``end`` (simulated time)."""

    tag: str
    start: Duration
    end: Duration
    kind: Literal["bad", "stale", "nan", "freeze"] = "bad"

    @model_validator(mode="after")
    def _window(self) -> FaultSpec:
        if not self.end > self.start:
            raise ValueError("fault end must be after start")
        return self


class SimulatorOptions(StrictModel):
    plant: PlantOptions = Field(default_factory=PlantOptions)
    scenario: str = Field(default="none", description="servo[:LOOP[:SIZE]], regulatory, training[:SEED], csv:PATH ...")
    setpoints: list[str] | None = Field(default=None, description="scenario setpoint names; default r1..rN")
    step: Duration | None = Field(default=None, description="plant step; default the sample period")
    faults: list[FaultSpec] = Field(default_factory=list)


class SimulatorDriver(Driver):
    options_model = SimulatorOptions

    options: SimulatorOptions

    @classmethod
    def signal_names(cls, options: SimulatorOptions) -> tuple[list[str], list[str], list[str], list[str]]:
        """(outputs, manipulated, disturbances, setpoints) this plant answers to."""
        outs, mvs, dists = options.plant.signal_names()
        sps = options.setpoints or [f"r{i + 1}" for i in range(len(outs))]
        return outs, mvs, dists, sps

    @classmethod
    def check_bindings(cls, options: StrictModel, tags: Sequence[TagBinding]) -> None:
        assert isinstance(options, SimulatorOptions)
        outs, mvs, dists, sps = cls.signal_names(options)
        readable = set(outs) | set(mvs) | set(dists) | set(sps) | {f"{s}.next" for s in sps}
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

    def __init__(self, name: str, options: SimulatorOptions, tags: Sequence[TagBinding], clock) -> None:  # type: ignore[no-untyped-def]
        super().__init__(name, options, tags, clock)
        self.plant: FOPDTMatrix | None = None
        self.scenario: Scenario | None = None
        self._frozen: dict[str, Reading] = {}
        self._last: dict[str, Reading] = {}

    async def connect(self) -> None:
        period = self.sample_period or 60.0
        step = self.options.step or period
        try:
            self.plant = self.options.plant.build(step)
        except ValueError as exc:
            raise DriverError(f"simulator {self.name!r}: cannot build plant: {exc}") from exc
        outs, mvs, dists, sps = self.signal_names(self.options)
        self._outs, self._mvs, self._dists, self._sps = outs, mvs, dists, sps
        self.scenario = parse_scenario_spec(self.options.scenario, sps, dists, dt=period)
        self._u = np.zeros(len(mvs))
        self._t0 = self.clock.now()

    def _advance(self) -> float:
        assert self.plant is not None and self.scenario is not None
        t = self.clock.now() - self._t0
        target = int(math.floor(t / self.plant.dt + 1e-9))
        # bounded: never more steps than the elapsed time asks for
        while self.plant.k < target:
            d = self.scenario.disturbances(self.plant.time)
            self.plant.step(np.concatenate([self._u, d]))
        return t

    def _value(self, address: str, t: float) -> float:
        assert self.plant is not None and self.scenario is not None
        if address in self._outs:
            return float(self.plant.outputs[self._outs.index(address)])
        if address in self._mvs:
            return float(self._u[self._mvs.index(address)])
        if address in self._dists:
            return float(self.scenario.disturbances(t)[self._dists.index(address)])
        if address.endswith(".next"):
            return float(self.scenario.setpoints(t + (self.sample_period or 60.0))[self._sps.index(address[:-5])])
        return float(self.scenario.setpoints(t)[self._sps.index(address)])

    def _fault(self, tag: str, t: float) -> str | None:
        for fault in self.options.faults:
            if fault.tag == tag and fault.start <= t < fault.end:
                return fault.kind
        return None

    async def read(self, tags: Sequence[str]) -> dict[str, Reading]:
        if self.plant is None:
            raise DriverError(f"simulator {self.name!r}: read before connect")
        t = self._advance()
        now = self.clock.now()
        out: dict[str, Reading] = {}
        for name in tags:
            reading = Reading(self._value(self.tags[name].address, t), Quality.GOOD, now)
            kind = self._fault(name, t)
            if kind == "bad":
                reading = Reading(reading.value, Quality.BAD, now)
            elif kind == "nan":
                reading = Reading(math.nan, Quality.GOOD, now)
            elif kind in ("stale", "freeze"):
                # a value that stopped updating: last value and its old timestamp
                held = self._frozen.setdefault(name, self._last.get(name, reading))
                reading = held if kind == "freeze" else Reading(held.value, Quality.STALE, held.timestamp)
            else:
                self._frozen.pop(name, None)
            self._last[name] = reading
            out[name] = reading
        return out

    async def write(self, values: Mapping[str, float]) -> None:
        if self.plant is None:
            raise DriverError(f"simulator {self.name!r}: write before connect")
        self._advance()
        for name, value in values.items():
            tag = self.tags.get(name)
            if tag is None or not tag.writable:
                raise DriverError(f"simulator {self.name!r}: tag {name!r} is not writable")
            if not math.isfinite(value):
                raise DriverError(f"simulator {self.name!r}: refusing non-finite value for {name!r}")
            self._u[self._mvs.index(tag.address)] = float(value)

    async def close(self) -> None:
        """Nothing to release; the plant is kept so a test can inspect it after the run."""
