"""The tag layer between drivers and the controller.

Drivers speak raw numbers at addresses; the controller speaks engineering units by
tag name. This layer does, for every driver alike: scaling (raw <-> EU), input quality
(non-finite or outside the tag's limits: bad; a good value older than ``max_age``:
stale), the last guard on writes (finite and inside the tag's limits, or not written),
and it turns a driver that raises into bad quality instead of a crashed loop.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from drivers.base import Driver, Quality, Reading
from edge.clock import Clock
from edge.config import AppConfig, TagConfig
from edge.errors import DriverError, EdgeError

log = logging.getLogger("edge.io")


@dataclass
class IOStats:
    read_errors: int = 0
    write_errors: int = 0
    refused_writes: int = 0
    bad_reads: dict[str, int] = field(default_factory=dict)


class TagIO:
    """Reads input tags and writes output tags across all drivers, in EU, with quality."""

    def __init__(self, cfg: AppConfig, drivers: Mapping[str, Driver], clock: Clock) -> None:
        self.cfg = cfg
        self.drivers = dict(drivers)
        self.clock = clock
        self.stats = IOStats()
        self._coeff = {
            name: (tag.scale.coefficients() if tag.scale is not None else (1.0, 0.0)) for name, tag in cfg.tags.items()
        }
        self._inputs_by_driver: dict[str, list[str]] = {}
        for name, tag in cfg.tags.items():
            if not tag.writable:
                self._inputs_by_driver.setdefault(tag.driver, []).append(name)

    async def connect(self) -> None:
        await asyncio.gather(*(d.connect() for d in self.drivers.values()))

    async def close(self) -> None:
        results = await asyncio.gather(*(d.close() for d in self.drivers.values()), return_exceptions=True)
        for name, result in zip(self.drivers, results):
            if isinstance(result, BaseException):
                log.warning("driver %s: close failed: %s", name, result)

    def _qualify(self, name: str, tag: TagConfig, raw: Reading, now: float) -> Reading:
        gain, offset = self._coeff[name]
        value = raw.value * gain + offset if math.isfinite(raw.value) else math.nan
        quality = raw.quality
        if quality is Quality.GOOD:
            if not math.isfinite(value) or (tag.limits is not None and not tag.limits[0] <= value <= tag.limits[1]):
                quality = Quality.BAD
            elif tag.max_age is not None and now - raw.timestamp > tag.max_age:
                quality = Quality.STALE
        if quality is not Quality.GOOD:
            self.stats.bad_reads[name] = self.stats.bad_reads.get(name, 0) + 1
        return Reading(value, quality, raw.timestamp)

    async def _read_driver(self, dname: str, names: list[str]) -> dict[str, Reading]:
        try:
            return await self.drivers[dname].read(names)
        except EdgeError as exc:
            self.stats.read_errors += 1
            log.warning("driver %s: read failed: %s", dname, exc)
        except Exception as exc:  # a driver bug must not stop the plant's control
            self.stats.read_errors += 1
            log.exception("driver %s: unexpected error in read: %s", dname, exc)
        now = self.clock.now()
        return {n: Reading(math.nan, Quality.BAD, now) for n in names}

    async def read_inputs(self) -> dict[str, Reading]:
        """All non-writable tags, in EU, with quality; one concurrent read per driver."""
        names = list(self._inputs_by_driver.items())
        results = await asyncio.gather(*(self._read_driver(d, tags) for d, tags in names))
        now = self.clock.now()
        out: dict[str, Reading] = {}
        for (_, tags), raw in zip(names, results):
            for name in tags:
                reading = raw.get(name, Reading(math.nan, Quality.BAD, now))
                out[name] = self._qualify(name, self.cfg.tags[name], reading, now)
        return out

    def _to_raw(self, name: str, value: float) -> float | None:
        tag = self.cfg.tags[name]
        if not math.isfinite(value) or (tag.limits is not None and not tag.limits[0] <= value <= tag.limits[1]):
            self.stats.refused_writes += 1
            log.error("refused to write %r = %r: not finite or outside limits %s", name, value, tag.limits)
            return None
        gain, offset = self._coeff[name]
        return (value - offset) / gain

    async def write_outputs(self, values: Mapping[str, float]) -> bool:
        """Write EU values; returns False if any driver failed (logged, counted)."""
        per_driver: dict[str, dict[str, float]] = {}
        for name, value in values.items():
            raw = self._to_raw(name, value)
            if raw is not None:
                per_driver.setdefault(self.cfg.tags[name].driver, {})[name] = raw
        ok = True

        async def one(dname: str, batch: dict[str, float]) -> None:
            nonlocal ok
            try:
                await self.drivers[dname].write(batch)
            except DriverError as exc:
                ok = False
                self.stats.write_errors += 1
                log.warning("driver %s: write failed: %s", dname, exc)
            except Exception as exc:
                ok = False
                self.stats.write_errors += 1
                log.exception("driver %s: unexpected error in write: %s", dname, exc)

        await asyncio.gather(*(one(d, b) for d, b in per_driver.items()))
        return ok
