"""The driver interface: hardware only reads and writes named values (ros2_control style).

A driver is built with its own options and the tags bound to it; the runtime then calls
``connect`` once, ``read`` and ``write`` once per sample, and ``close`` at the end.
Every value read carries a quality and a timestamp, so a failed poll (Modbus), a bad
status code (OPC UA) or a frame that stopped arriving (CAN last-value cache) all reach
the controller the same way: as a quality, never as an exception in the loop.

Driver-specific settings are validated by the driver's own pydantic models
(``options_model`` for the driver block, ``address_model`` for each tag's address), so
a config error in a third-party driver is still reported with its key and line.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict

from edge.clock import Clock


class Quality(str, Enum):
    """Per-value quality, as OPC and DCS systems know it."""

    GOOD = "good"
    BAD = "bad"
    STALE = "stale"


@dataclass(frozen=True, slots=True)
class Reading:
    """One value as read: engineering value (driver units), quality, and when it was taken."""

    value: float
    quality: Quality
    timestamp: float

    @property
    def usable(self) -> bool:
        return self.quality is Quality.GOOD and math.isfinite(self.value)


def bad(timestamp: float, value: float = math.nan) -> Reading:
    """A bad reading (kept with its last value for display, never for control)."""
    return Reading(value, Quality.BAD, timestamp)


class StrictModel(BaseModel):
    """Base for config models: unknown keys are errors, not silently ignored."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class NoOptions(StrictModel):
    """A driver without driver-level options."""


@dataclass(frozen=True)
class TagBinding:
    """A tag as a driver sees it: its name, its validated address and whether it is written."""

    name: str
    address: Any
    writable: bool


class Driver(ABC):
    """Base class of every I/O driver. Subclasses register by name (see ``drivers``)."""

    options_model: ClassVar[type[BaseModel]] = NoOptions
    address_model: ClassVar[type[BaseModel] | None] = None  # None: the address is a plain string

    def __init__(self, name: str, options: BaseModel, tags: Sequence[TagBinding], clock: Clock) -> None:
        self.name = name
        self.options = options
        self.tags = {t.name: t for t in tags}
        self.clock = clock
        #: the controller's sample period in seconds, set by the runtime before connect()
        #: (a simulator steps its plant with it; a poller may size its timeouts by it)
        self.sample_period: float | None = None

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
        """Cross-tag checks at config time (overlaps, unknown names); raise ValueError."""

    @abstractmethod
    async def connect(self) -> None:
        """Open the connection. Raise DriverError only if the driver can never work."""

    @abstractmethod
    async def read(self, tags: Sequence[str]) -> dict[str, Reading]:
        """Read the named tags. Never raises for a device problem: returns bad quality."""

    @abstractmethod
    async def write(self, values: Mapping[str, float]) -> None:
        """Write the named outputs (finite, within limits). Raise DriverError on failure."""

    @abstractmethod
    async def close(self) -> None:
        """Release the connection; safe to call twice."""
