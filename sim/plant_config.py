"""The YAML description of a simulated plant, shared by the simulator driver and the
plant servers (Modbus, OPC UA, CAN), so every protocol serves the same model.

Either a named preset (``model: wood-berry``) or a general matrix (``channels``) whose
entries are FOPDT (``{gain, tau, delay}``) or any proper rational transfer function with
dead time (``{num, den, delay, time_unit}``), then optional per-channel overrides (``overrides: {y1.u1: {gain: 14}}``)
and global scale factors for mismatch studies, optional plant changes mid-run
(``changes: [{at: 900 min, gain: 1.3, delay: 0.7}]``, factors on the nominal plant), and
optional seeded measurement noise.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from edge.schema import StrictModel
from edge.units import Duration
from sim.plant import FOPDT, PRESETS, Channel, FOPDTMatrix, PlantChange, RationalTF, apply_overrides

PRESET_NAMES = {"wood-berry": (("y1", "y2"), ("u1", "u2"), ("d",))}
#: Declared range of each manipulated input of a preset, in the plant's deviation units, by
#: position. Wood-Berry: reflux and steam deviations from their nominal 1.95 and 1.71 lb/min
#: (a flow cannot go below zero; the same span upward).
PRESET_INPUT_LIMITS: dict[str, tuple[tuple[float, float], ...]] = {"wood-berry": ((-1.95, 1.95), (-1.71, 1.71))}


class ChannelSpec(StrictModel):
    """One channel: FOPDT ``{gain: 12.8, tau: 16.7 min, delay: 1 min}``, or a proper rational
    transfer function ``{num: [10.1, 0.87], den: [73.1, 22.7, 1], delay: 1 min, time_unit: 1 min}``
    (coefficients in descending powers of s, s in 1 / time_unit)."""

    gain: float | None = None
    tau: Duration | None = None
    delay: Duration = 0.0
    num: list[float] | None = None
    den: list[float] | None = None
    time_unit: Duration | None = Field(default=None, description="the time unit of s in num / den")

    @model_validator(mode="after")
    def _positive(self) -> ChannelSpec:
        rational = self.num is not None or self.den is not None
        if rational:
            if self.num is None or self.den is None or self.time_unit is None:
                raise ValueError("a rational channel needs num, den and time_unit (e.g. 1 min)")
            if self.gain is not None or self.tau is not None:
                raise ValueError("give either gain / tau (FOPDT) or num / den (rational), not both")
            if not self.time_unit > 0:
                raise ValueError("time_unit must be > 0")
            try:
                self.channel()
            except ValueError as exc:
                raise ValueError(str(exc)) from None
        elif self.gain is None or self.tau is None:
            raise ValueError("an FOPDT channel needs gain and tau (or give num, den and time_unit)")
        if (self.tau is not None and self.tau < 0) or self.delay < 0:
            raise ValueError("tau and delay must be >= 0")
        return self

    def channel(self) -> Channel:
        """The plant channel, times in seconds."""
        if self.num is not None and self.den is not None and self.time_unit is not None:
            return RationalTF(tuple(self.num), tuple(self.den), 0.0).scaled(tau=self.time_unit)._with_delay(self.delay)
        assert self.gain is not None and self.tau is not None
        return FOPDT(self.gain, self.tau, self.delay)


class PlantChangeSpec(StrictModel):
    """From ``at`` on, the plant's gains / time constants / delays are nominal x these factors."""

    at: Duration
    gain: float = Field(default=1.0, gt=0)
    tau: float = Field(default=1.0, gt=0)
    delay: float = Field(default=1.0, gt=0)

    @model_validator(mode="after")
    def _at(self) -> PlantChangeSpec:
        if self.at < 0:
            raise ValueError("a plant change's 'at' must be >= 0")
        return self


class ChannelOverride(StrictModel):
    """Replace some fields of one channel: ``{gain: 14.0}`` or ``{delay: 1.3 min}``."""

    gain: float | None = None
    tau: Duration | None = None
    delay: Duration | None = None


class PlantOptions(StrictModel):
    """A simulated plant: preset or general FOPDT matrix, overrides, scales, noise."""

    model: Literal["wood-berry"] | None = "wood-berry"
    outputs: list[str] | None = None
    manipulated: list[str] | None = None
    disturbances: list[str] | None = None
    channels: list[list[ChannelSpec | None]] | None = Field(
        default=None, description="rows: outputs; columns: manipulated inputs then disturbances"
    )
    overrides: dict[str, ChannelOverride] = Field(default_factory=dict, description="'OUTPUT.INPUT' -> fields")
    gain_scale: float = Field(default=1.0, gt=0)
    tau_scale: float = Field(default=1.0, gt=0)
    delay_scale: float = Field(default=1.0, gt=0)
    noise_std: float | list[float] = 0.0
    seed: int | None = 0
    input_limits: dict[str, tuple[float, float]] | None = Field(
        default=None,
        description="per manipulated input [low, high]; default: the preset's (none for channels); {}: unbounded",
    )
    changes: list[PlantChangeSpec] = Field(
        default_factory=list, description="plant parameter changes mid-run (factors on the nominal plant)"
    )

    @model_validator(mode="after")
    def _consistent(self) -> PlantOptions:
        if self.channels is None and self.model is None:
            raise ValueError("give either 'model' (a preset) or 'channels' (an FOPDT matrix)")
        outs, mvs, dists = self.signal_names()
        if self.channels is not None:
            if len(self.channels) != len(outs):
                raise ValueError(f"channels has {len(self.channels)} rows but {len(outs)} outputs are named")
            for row in self.channels:
                if len(row) != len(mvs) + len(dists):
                    raise ValueError(
                        f"each channels row needs {len(mvs) + len(dists)} entries (manipulated then disturbances)"
                    )
        inputs = [*mvs, *dists]
        for key in self.overrides:
            out, _, inp = key.partition(".")
            if out not in outs or inp not in inputs:
                raise ValueError(f"override key {key!r} must be OUTPUT.INPUT with OUTPUT in {outs}, INPUT in {inputs}")
        if len(set(outs + inputs)) != len(outs) + len(inputs):
            raise ValueError("output and input names must be unique")
        noise = self.noise_std if isinstance(self.noise_std, list) else [self.noise_std]
        if any(n < 0 for n in noise) or (isinstance(self.noise_std, list) and len(noise) != len(outs)):
            raise ValueError("noise_std must be >= 0, one number or one per output")
        for name, (lo, hi) in (self.input_limits or {}).items():
            if name not in mvs:
                raise ValueError(f"input_limits key {name!r} is not a manipulated input ({', '.join(mvs)})")
            if not lo < hi:
                raise ValueError(f"input_limits.{name}: need low < high, got [{lo:g}, {hi:g}]")
        return self

    def limits(self) -> dict[str, tuple[float, float]]:
        """The declared range of each bounded manipulated input (plant servers refuse writes
        outside it): ``input_limits`` if given, else the preset's, else none."""
        if self.input_limits is not None:
            return dict(self.input_limits)
        if self.channels is None and self.model is not None:
            return dict(zip(self.signal_names()[1], PRESET_INPUT_LIMITS.get(self.model, ())))
        return {}

    def signal_names(self) -> tuple[list[str], list[str], list[str]]:
        """(outputs, manipulated inputs, disturbance inputs)."""
        p_out: tuple[str, ...]
        p_mv: tuple[str, ...]
        p_d: tuple[str, ...]
        if self.channels is None and self.model is not None:
            p_out, p_mv, p_d = PRESET_NAMES[self.model]
        else:
            n_out = len(self.channels or [])
            n_in = len(self.channels[0]) if self.channels else 0
            n_d = len(self.disturbances or [])
            p_out = tuple(f"y{i + 1}" for i in range(n_out))
            p_mv = tuple(f"u{j + 1}" for j in range(n_in - n_d))
            p_d = ()
        return (list(self.outputs or p_out), list(self.manipulated or p_mv), list(self.disturbances or p_d))

    def build(self, dt: float) -> FOPDTMatrix:
        """The plant, discretised exactly at sample period ``dt`` seconds."""
        outs, mvs, dists = self.signal_names()
        inputs = [*mvs, *dists]
        if self.channels is not None:
            channels: list[list[Channel | None]] = [
                [None if c is None else c.channel() for c in row] for row in self.channels
            ]
        else:
            channels = [list(row) for row in PRESETS[self.model]()]  # type: ignore[index]
        overrides = {}
        for key, ov in self.overrides.items():
            out, _, inp = key.partition(".")
            overrides[(outs.index(out), inputs.index(inp))] = ov.model_dump(exclude_none=True)
        channels = apply_overrides(
            channels, overrides, gain_scale=self.gain_scale, tau_scale=self.tau_scale, delay_scale=self.delay_scale
        )
        return FOPDTMatrix(
            channels,
            dt,
            output_names=outs,
            input_names=inputs,
            noise_std=self.noise_std,
            seed=self.seed,
            changes=[PlantChange(c.at, c.gain, c.tau, c.delay) for c in self.changes],
        )
