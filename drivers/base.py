"""The driver contract: hardware only reads and writes named values (ros2_control style).

One contract serves every protocol, polled (Modbus) or pushed (OPC UA subscriptions,
CAN frames). The runtime never asks a driver's class; it reads ``capabilities``.

Lifecycle, in this order (``close`` may come at any point and twice):

1. ``__init__(name, options, tags, clock, sample_period)``: no I/O.
2. ``configure()``: validate and resolve what can be resolved without I/O (address
   layout, database lookups); raise ``ConfigError`` naming the tag. ``edge validate``
   runs this step too, so a configuration that validates gets past it at run time.
3. ``await activate()``: connect, subscribe, start periodic transmission. A device that
   is not there yet is not fatal (the controller must start beside a DCS that is still
   booting): reads are BAD and the driver keeps trying. Raise ``DriverError`` only if
   the driver can never work (bad credentials, an untrusted certificate).
4. ``await read(tags)`` / ``await write(values)`` once per sample.
5. ``await deactivate(safe_outputs)``: write the safe outputs, stop transmission,
   unsubscribe. Returns the write results of the safe outputs.
6. ``await close()``: release everything; idempotent.

Promises every driver keeps (``tests/test_driver_contract.py`` checks them):

* ``read`` never raises for a device problem and never blocks much longer than the
  driver's timeout: a dead peer is a BAD reading with a status detail.
* every reading carries a quality, the runtime-clock time of receipt and a short
  status detail (an OPC UA status name, a Modbus exception name, ``rx timeout``);
  a device's own time (OPC UA SourceTimestamp, UTC epoch seconds) travels separately
  in ``source_time`` and is never compared with the runtime clock.
* ``write`` returns one ``WriteResult`` per tag it was given (accepted, or refused with
  the reason) and raises only for a programming error (a tag that is not writable).
* ``close`` is idempotent; after a lost connection the driver reconnects by itself.

Driver-specific settings are validated by the driver's own pydantic models
(``options_model`` for the driver block, ``address_model`` for each tag's address), so
a config error in a third-party driver is still reported with its key and line.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from enum import Enum
from typing import Any, ClassVar

from pydantic import BaseModel

from edge.clock import Clock
from edge.schema import NoOptions, StrictModel

__all__ = [
    "ACCEPTED",
    "Capabilities",
    "Driver",
    "DriverHealth",
    "NoOptions",
    "PushedDriver",
    "Quality",
    "Reading",
    "Resolution",
    "StrictModel",
    "TagBinding",
    "TagError",
    "WriteResult",
    "bad",
    "refused",
]


class Quality(str, Enum):
    """Per-value quality, as OPC and DCS systems know it.

    GOOD: use it. UNCERTAIN: the device doubts it (an OPC UA Uncertain* status, a CAN
    alive counter that repeated); each tag says whether a loop uses, holds or fails safe
    on it. BAD: not usable (comms lost, a device error, a value out of range). STALE: it
    was good but is older than the tag's ``max_age``.
    """

    GOOD = "good"
    UNCERTAIN = "uncertain"
    BAD = "bad"
    STALE = "stale"


@dataclass(frozen=True, slots=True)
class Reading:
    """One value as read.

    ``value`` in driver units; ``timestamp`` the runtime clock at receipt (monotonic or
    simulated seconds); ``status`` a short native detail ('' when there is nothing to
    say); ``source_time`` the device's own time, UTC epoch seconds, when it sends one.
    """

    value: float
    quality: Quality
    timestamp: float
    status: str = ""
    source_time: float | None = None

    def __init__(
        self, value: float, quality: Quality, timestamp: float, status: str = "", source_time: float | None = None
    ) -> None:
        # The same as the __init__ dataclass would write (it keeps a hand-written one), but each
        # field set through its slot directly instead of object.__setattr__: about 0.36 us instead
        # of 0.63 us. Drivers build one Reading per tag per sample (500 per cycle at 1000 Modbus
        # tags), so this is a visible part of a cycle's cost. The instance is as frozen as before.
        _set_value(self, value)
        _set_quality(self, quality)
        _set_timestamp(self, timestamp)
        _set_status(self, status)
        _set_source_time(self, source_time)

    @property
    def usable(self) -> bool:
        return self.quality is Quality.GOOD and math.isfinite(self.value)


#: the slot setters Reading.__init__ uses (the slots exist once @dataclass(slots=True) has built the class)
_set_value, _set_quality, _set_timestamp, _set_status, _set_source_time = (
    Reading.__dict__[f.name].__set__ for f in fields(Reading)
)


def bad(timestamp: float, value: float = math.nan, status: str = "") -> Reading:
    """A bad reading (kept with its last value for display, never for control)."""
    return Reading(value, Quality.BAD, timestamp, status)


@dataclass(frozen=True, slots=True)
class WriteResult:
    """What became of one tag's write: accepted by the device, or refused and why."""

    accepted: bool
    reason: str = ""


ACCEPTED = WriteResult(True)


def refused(reason: str) -> WriteResult:
    return WriteResult(False, reason)


class TagError(ValueError):
    """A config-time problem of named tags (``check_bindings``): the config loader points
    each problem at its tag's ``address`` line instead of the driver's. ``problems``:
    (tag, message) pairs; ``tag``: the first tag."""

    def __init__(self, tag: str, message: str, *, more: Sequence[tuple[str, str]] = ()) -> None:
        self.problems = [(tag, message), *more]
        self.tag = tag
        super().__init__("; ".join(m for _, m in self.problems))


@dataclass(frozen=True)
class TagBinding:
    """A tag as a driver sees it.

    ``readable``: the driver is asked to read it (every input; an output only with
    ``readback``). ``max_age``: a pushed value older than this is STALE (None: never).
    """

    name: str
    address: Any
    writable: bool = False
    readable: bool = True
    max_age: float | None = None


@dataclass(frozen=True)
class Capabilities:
    """What the runtime may know about a driver, instead of asking for its class.

    ``in_process``: no wire at all (a simulator); a run whose drivers are all in-process
    may use the simulated clock, a driver with a wire only when the configuration declares
    its peer a lockstep simulator (``drivers.NAME.peer: lockstep-simulator``): against a
    device the simulated clock would run the samples back to back, writing each time.
    ``advances_with_clock``: the process behind it moves with the runtime clock and has a
    natural length (a simulated scenario), reported by ``run_length()``. ``pushes``: input arrives by itself (a subscription, a bus);
    ``read`` answers from a cache without I/O.
    """

    in_process: bool = False
    advances_with_clock: bool = False
    pushes: bool = False


@dataclass(frozen=True)
class Resolution:
    """How finely the device holds a tag's value, in driver (raw) units: a value written is
    held within ``step / 2 + relative * |value|`` of it. An integer register or a scaled CAN
    signal holds whole steps (``step``: 1 count, the signal's factor; the driver rounds to
    the nearest); a float32 value is rounded to 24 bits (``relative`` 2**-24). The tag layer
    derives its default readback tolerance from it (docs/CONFIG.md, ``readback_tolerance``)
    without knowing the protocol. ``Resolution()``: held exactly (as written)."""

    step: float = 0.0
    relative: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.step) and self.step >= 0 and math.isfinite(self.relative) and self.relative >= 0):
            raise ValueError("a resolution's step and relative error must be finite and >= 0")


@dataclass
class DriverHealth:
    """A driver's connection state and counters, for the snapshot, metrics and summary."""

    state: str = "inactive"  # inactive | connecting | connected | disconnected | closed
    last_error: str | None = None
    counters: dict[str, int] = field(default_factory=dict)

    @property
    def connected(self) -> bool:
        return self.state == "connected"


class Driver(ABC):
    """Base class of every I/O driver. Subclasses register by name (see ``drivers``)."""

    options_model: ClassVar[type[BaseModel]] = NoOptions
    address_model: ClassVar[type[BaseModel] | None] = None  # None: the address is a plain string
    capabilities: ClassVar[Capabilities] = Capabilities()

    def __init__(
        self, name: str, options: BaseModel, tags: Sequence[TagBinding], clock: Clock, sample_period: float
    ) -> None:
        if not sample_period > 0:
            raise ValueError("sample_period must be > 0")
        self.name = name
        self.options = options
        self.tags = {t.name: t for t in tags}
        self.clock = clock
        #: the controller's sample period in seconds (a simulator steps its plant with it,
        #: a subscription derives its sampling interval from it)
        self.sample_period = float(sample_period)
        self._health = DriverHealth()

    # ------------------------------------------------------------ config time (no I/O)

    @classmethod
    def validate_address(cls, raw: Any) -> Any:
        """Validate one tag's address; raises pydantic.ValidationError or ValueError."""
        if cls.address_model is None:
            if not isinstance(raw, str) or not raw.strip():
                raise ValueError("address must be a non-empty string")
            return raw.strip()
        return cls.address_model.model_validate(raw)

    @classmethod
    def check_bindings(cls, options: BaseModel, tags: Sequence[TagBinding]) -> None:
        """Cross-tag checks at config time (overlaps, unknown names); raise ValueError, or
        TagError when the problem belongs to named tags."""

    @classmethod
    def default_limits(cls, options: BaseModel, tags: Sequence[TagBinding]) -> dict[str, tuple[float, float]]:
        """Valid ranges (driver units) the device declares for some tags, e.g. a CAN
        signal's min/max in the database; a tag without ``limits`` takes them."""
        return {}

    @classmethod
    def resolution(cls, options: BaseModel, tags: Sequence[TagBinding]) -> dict[str, Resolution]:
        """How finely the device holds each output's value (driver units), from its data type
        (an int16 register: 1 count; float32: 24 bits); a tag not listed is held as written.
        The readback check never calls a difference a mismatch that the type's rounding makes."""
        return {}

    @classmethod
    def cycle_budget(cls, options: BaseModel) -> float | None:
        """The longest (real seconds) one read plus one write may block, from the options
        (its timeouts); the runtime checks it against the sample period. None: no wire."""
        return None

    def configure(self) -> None:
        """Resolve what can be resolved without I/O; raise ConfigError naming the tag."""

    # ------------------------------------------------------------ run time

    @abstractmethod
    async def activate(self) -> None:
        """Connect, subscribe, start transmission. Raise DriverError only if it can never work."""

    @abstractmethod
    async def read(self, tags: Sequence[str]) -> dict[str, Reading]:
        """Read the named tags. Never raises for a device problem: returns a quality."""

    @abstractmethod
    async def write(self, values: Mapping[str, float]) -> dict[str, WriteResult]:
        """Write the named outputs (finite, within limits); one result per tag."""

    async def deactivate(self, safe_outputs: Mapping[str, float]) -> dict[str, WriteResult]:
        """Write the safe outputs, then stop whatever runs in the background."""
        return await self.write(safe_outputs) if safe_outputs else {}

    @abstractmethod
    async def close(self) -> None:
        """Release the connection; safe to call twice."""

    # ------------------------------------------------------------ what the runtime may ask

    def health(self) -> DriverHealth:
        """Connection state, last error and counters (connects, timeouts, refused writes...)."""
        return self._health

    def run_length(self) -> float | None:
        """Seconds the process behind this driver naturally runs (a scenario), else None."""
        return None


class PushedDriver(Driver):
    """A driver whose input arrives by itself: a background receiver task (a subscription
    callback, a bus notifier) calls ``publish``; ``read`` answers from the last-value
    cache without I/O, marking a value older than its tag's ``max_age`` STALE and a tag
    that never received anything BAD ('no data yet')."""

    capabilities: ClassVar[Capabilities] = Capabilities(pushes=True)

    def __init__(
        self, name: str, options: BaseModel, tags: Sequence[TagBinding], clock: Clock, sample_period: float
    ) -> None:
        super().__init__(name, options, tags, clock, sample_period)
        self._cache: dict[str, Reading] = {}

    def publish(
        self,
        tag: str,
        value: float,
        quality: Quality = Quality.GOOD,
        status: str = "",
        source_time: float | None = None,
    ) -> None:
        """Store a received value with the runtime clock's time of receipt."""
        self._cache[tag] = Reading(float(value), quality, self.clock.now(), status, source_time)

    def invalidate(self, tags: Sequence[str] | None, status: str) -> None:
        """Mark cached values BAD (connection lost): last value kept for display."""
        now = self.clock.now()
        for name in self.tags if tags is None else tags:
            last = self._cache.get(name)
            self._cache[name] = Reading(math.nan if last is None else last.value, Quality.BAD, now, status)

    def cached(self, tag: str) -> Reading | None:
        return self._cache.get(tag)

    async def read(self, tags: Sequence[str]) -> dict[str, Reading]:
        now = self.clock.now()
        out: dict[str, Reading] = {}
        for name in tags:
            reading = self._cache.get(name)
            if reading is None:
                out[name] = bad(now, status="no data yet")
                continue
            max_age = self.tags[name].max_age if name in self.tags else None
            age = now - reading.timestamp
            if reading.quality in (Quality.GOOD, Quality.UNCERTAIN) and max_age is not None and age > max_age:
                reading = Reading(
                    reading.value, Quality.STALE, reading.timestamp, f"no update for {age:.3g} s", reading.source_time
                )
            out[name] = reading
        return out
