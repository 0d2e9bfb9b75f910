"""One simulated plant and its scenario, stepped sample by sample: the part that the
in-process simulator driver and every plant server (Modbus, OPC UA, CAN) share, so each
protocol serves exactly the same process.

It holds the exact discrete plant (``sim.plant``), the scenario (``sim.scenarios``),
the manipulated inputs as last written (held over each step), and answers every signal
by name: the outputs ``y*``, the inputs ``u*`` as held, the disturbances, the
setpoints ``r*`` and ``r*.next`` (one sample ahead), and the sample counter ``k``.

``Lockstep`` is the servers' rule for deterministic hardware-in-the-loop runs: the
plant advances one sample each time every manipulated input has been written.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from edge.errors import ConfigError
from sim.plant import FOPDTMatrix
from sim.plant_config import PlantOptions
from sim.scenarios import Scenario, ScenarioSpec, parse_scenario_spec


class PlantHost:
    """A plant + scenario with named signals, advanced by whole samples or up to a time."""

    def __init__(
        self,
        plant: PlantOptions,
        scenario: str | ScenarioSpec,
        sample_period: float,
        *,
        setpoints: Sequence[str] | None = None,
        step: float | None = None,
        max_samples: int | None = None,
    ) -> None:
        if not sample_period > 0:
            raise ConfigError("sample period must be > 0")
        self.period = float(sample_period)
        step = float(step or sample_period)
        ratio = self.period / step
        if not (step > 0 and abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1):
            raise ConfigError(f"plant step {step:g} s must divide the sample period {self.period:g} s")
        self.steps_per_sample = int(round(ratio))
        self.max_samples = max_samples
        outs, mvs, dists = plant.signal_names()
        self.outputs = list(outs)
        self.manipulated = list(mvs)
        self.disturbances = list(dists)
        self.setpoints = list(setpoints or [f"r{i + 1}" for i in range(len(outs))])
        try:
            self.plant: FOPDTMatrix = plant.build(step)
        except ValueError as exc:
            raise ConfigError(f"cannot build plant: {exc}") from exc
        spec = scenario if isinstance(scenario, ScenarioSpec) else ScenarioSpec(scenario)
        self.scenario: Scenario = parse_scenario_spec(
            spec.spec,
            self.setpoints,
            self.disturbances,
            dt=self.period,
            sp_amplitude=spec.sp_amplitude,
            d_amplitude=spec.d_amplitude,
        )
        self.u = np.zeros(len(mvs))
        #: declared range of each bounded manipulated input (``PlantOptions.limits``)
        self.input_limits = plant.limits()

    # ------------------------------------------------------------ names

    @property
    def readable(self) -> list[str]:
        """Every signal name ``value`` answers (plus ``k``)."""
        return [
            *self.outputs,
            *self.manipulated,
            *self.disturbances,
            *self.setpoints,
            *(f"{s}.next" for s in self.setpoints),
        ]

    # ------------------------------------------------------------ time

    @property
    def k(self) -> int:
        """Whole samples advanced."""
        return self.plant.k // self.steps_per_sample

    @property
    def time(self) -> float:
        """Plant time in seconds (a whole number of plant steps)."""
        return self.plant.time

    @property
    def finished(self) -> bool:
        return self.max_samples is not None and self.k >= self.max_samples

    def _step_once(self) -> None:
        d = self.scenario.disturbances(self.plant.time)
        self.plant.step(np.concatenate([self.u, d]))

    def advance(self) -> None:
        """One sample: the inputs as last written and the scenario's D held over it."""
        if self.finished:
            return
        for _ in range(self.steps_per_sample):
            self._step_once()

    def advance_to(self, t: float) -> None:
        """Step until plant time reaches ``t`` (bounded by the elapsed time it asks for)."""
        target = int(math.floor(t / self.plant.dt + 1e-9))
        while self.plant.k < target:
            self._step_once()

    # ------------------------------------------------------------ signals

    def set_input(self, name: str, value: float) -> None:
        """Hold a manipulated input from now on; ValueError for an unknown name or a
        non-finite value (the plant never takes one)."""
        if name not in self.manipulated:
            raise ValueError(f"{name!r} is not a manipulated input ({', '.join(self.manipulated)})")
        if not math.isfinite(value):
            raise ValueError(f"non-finite value for {name!r}")
        self.u[self.manipulated.index(name)] = float(value)

    def check_input(self, name: str, value: float) -> None:
        """ValueError (with the reason) for a value the plant must not take: an unknown
        input, a non-finite value, or one outside the input's declared limits. Plant
        servers call it before accepting a client's write."""
        if name not in self.manipulated:
            raise ValueError(f"{name!r} is not a manipulated input ({', '.join(self.manipulated)})")
        if not math.isfinite(value):
            raise ValueError(f"non-finite value {value!r} for {name!r}")
        limits = self.input_limits.get(name)
        if limits is not None and not limits[0] <= value <= limits[1]:
            raise ValueError(f"{name} = {value:g} is outside its limits [{limits[0]:g}, {limits[1]:g}]")

    def value(self, name: str, t: float | None = None) -> float:
        """A signal's value now (the scenario's at time ``t`` when given)."""
        t = self.time if t is None else t
        if name in self.outputs:
            return float(self.plant.outputs[self.outputs.index(name)])
        if name in self.manipulated:
            return float(self.u[self.manipulated.index(name)])
        if name in self.disturbances:
            return float(self.scenario.disturbances(t)[self.disturbances.index(name)])
        if name.endswith(".next") and name[:-5] in self.setpoints:
            return float(self.scenario.setpoints(t + self.period)[self.setpoints.index(name[:-5])])
        if name in self.setpoints:
            return float(self.scenario.setpoints(t)[self.setpoints.index(name)])
        if name == "k":
            return float(self.k)
        raise KeyError(name)

    def values(self) -> dict[str, float]:
        """Every readable signal and ``k``, at the plant's current time."""
        out = {name: self.value(name) for name in self.readable}
        out["k"] = float(self.k)
        return out


class Lockstep:
    """Advance a PlantHost one sample each time every manipulated input was written."""

    def __init__(self, host: PlantHost) -> None:
        self.host = host
        self._pending: set[str] = set()

    def written(self, names: Iterable[str]) -> bool:
        """Note writes; advance (and return True) once all inputs were written since the last."""
        self._pending.update(names)
        if self._pending.issuperset(self.host.manipulated):
            self._pending.clear()
            self.host.advance()
            return True
        return False
