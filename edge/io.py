"""The tag layer between drivers and the controller.

Drivers speak raw numbers at addresses; the controller speaks engineering units by
tag name. This layer does, for every driver alike:

* scaling (raw <-> EU);
* input quality: a GOOD or UNCERTAIN value that is non-finite or outside the tag's
  limits is BAD; one older than ``max_age`` (by receipt time, or by the device's own
  time where the tag asks and the clocks are in sync) is STALE; the status detail says
  which rule fired;
* the last guard on writes: finite and inside the tag's limits, or refused here and
  never sent;
* per-tag write results: refusals are counted per tag (consecutive and total), logged
  when a tag starts or stops being refused (not every sample), and an accepted write
  remembers the value for the readback check;
* a driver that raises becomes BAD readings / refused writes, never a crashed loop.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

from drivers.base import Driver, Quality, Reading, WriteResult, refused
from edge.clock import Clock
from edge.config import AppConfig, TagConfig
from edge.errors import DriverError

log = logging.getLogger("edge.io")


@dataclass
class IOStats:
    read_errors: int = 0  # driver read calls that raised
    write_errors: int = 0  # driver write calls that raised
    refused_writes: int = 0  # tag writes refused (by this guard or by the device)
    bad_reads: dict[str, int] = field(default_factory=dict)  # per tag: readings that were not GOOD
    refused_by_tag: dict[str, int] = field(default_factory=dict)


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
        self._reads_by_driver: dict[str, list[str]] = {}
        for name, tag in cfg.tags.items():
            if tag.is_read:
                self._reads_by_driver.setdefault(tag.driver, []).append(name)
        #: consecutive refused writes per output tag, and the last reason
        self.consecutive_refusals: dict[str, int] = {n: 0 for n, t in cfg.tags.items() if t.writable}
        self.last_refusal: dict[str, str] = {}
        #: the last value each output tag accepted (EU), for the readback check
        self.last_written: dict[str, float] = {}

    # ------------------------------------------------------------ lifecycle

    async def activate(self) -> None:
        """Activate every driver; the first DriverError (can never work) is raised."""
        results = await asyncio.gather(*(d.activate() for d in self.drivers.values()), return_exceptions=True)
        for result in results:
            if isinstance(result, BaseException):
                raise result

    async def deactivate(self, safe_outputs: Mapping[str, float]) -> dict[str, WriteResult]:
        """Each driver writes its share of the safe outputs and stops its background work."""
        per_driver, results = self._prepare(safe_outputs)

        async def one(dname: str, batch: dict[str, float]) -> dict[str, WriteResult]:
            try:
                return await self.drivers[dname].deactivate(batch)
            except Exception as exc:
                log.warning("driver %s: deactivate failed: %s", dname, exc)
                return {n: refused(f"deactivate failed: {exc}") for n in batch}

        names = list(self.drivers)
        for batch_results in await asyncio.gather(*(one(d, per_driver.get(d, {})) for d in names)):
            results.update(batch_results)
        return results

    async def close(self) -> None:
        results = await asyncio.gather(*(d.close() for d in self.drivers.values()), return_exceptions=True)
        for name, result in zip(self.drivers, results):
            if isinstance(result, BaseException):
                log.warning("driver %s: close failed: %s", name, result)

    # ------------------------------------------------------------ read

    def _qualify(self, name: str, tag: TagConfig, raw: Reading, now: float) -> Reading:
        gain, offset = self._coeff[name]
        value = raw.value * gain + offset if math.isfinite(raw.value) else math.nan
        quality, status = raw.quality, raw.status
        if quality in (Quality.GOOD, Quality.UNCERTAIN):
            if not math.isfinite(value):
                quality, status = Quality.BAD, "not a finite number"
            elif tag.limits is not None and not tag.limits[0] <= value <= tag.limits[1]:
                quality, status = Quality.BAD, f"{value:.6g} outside limits [{tag.limits[0]:g}, {tag.limits[1]:g}]"
            elif tag.max_age is not None:
                if tag.max_age_by == "source" and raw.source_time is not None:
                    age = time.time() - raw.source_time
                else:
                    age = now - raw.timestamp
                if age > tag.max_age:
                    quality, status = Quality.STALE, f"age {age:.3g} s > max_age {tag.max_age:g} s"
        if quality is not Quality.GOOD:
            self.stats.bad_reads[name] = self.stats.bad_reads.get(name, 0) + 1
        return Reading(value, quality, raw.timestamp, status, raw.source_time)

    async def _read_driver(self, dname: str, names: list[str]) -> dict[str, Reading]:
        try:
            return await self.drivers[dname].read(names)
        except Exception as exc:
            self.stats.read_errors += 1
            if isinstance(exc, DriverError):
                log.warning("driver %s: read failed: %s", dname, exc)
            else:
                log.exception("driver %s: unexpected error in read: %s", dname, exc)
            now = self.clock.now()
            return {n: Reading(math.nan, Quality.BAD, now, f"driver error: {exc}") for n in names}

    async def read_inputs(self) -> dict[str, Reading]:
        """Every tag that is read (inputs, and outputs with readback), in EU, with quality;
        one concurrent read per driver."""
        names = list(self._reads_by_driver.items())
        results = await asyncio.gather(*(self._read_driver(d, tags) for d, tags in names))
        now = self.clock.now()
        out: dict[str, Reading] = {}
        for (_, tags), raw in zip(names, results):
            for name in tags:
                reading = raw.get(name) or Reading(math.nan, Quality.BAD, now, "driver gave no value")
                out[name] = self._qualify(name, self.cfg.tags[name], reading, now)
        return out

    def readback_mismatches(self, readings: Mapping[str, Reading]) -> dict[str, tuple[float, float]]:
        """Outputs with readback whose held value differs from the last accepted write by
        more than the tag's tolerance at that value: {tag: (held, written)}. Unusable readings are not
        compared (their quality already says so)."""
        out: dict[str, tuple[float, float]] = {}
        for name, written in self.last_written.items():
            tag = self.cfg.tags[name]
            reading = readings.get(name)
            if not tag.readback or reading is None or not reading.usable:
                continue
            if abs(reading.value - written) > tag.tolerance(written):
                out[name] = (reading.value, written)
        return out

    # ------------------------------------------------------------ write

    def _prepare(self, values: Mapping[str, float]) -> tuple[dict[str, dict[str, float]], dict[str, WriteResult]]:
        """Guard and scale: raw values per driver, and the refusals decided here."""
        per_driver: dict[str, dict[str, float]] = {}
        results: dict[str, WriteResult] = {}
        for name, value in values.items():
            tag = self.cfg.tags[name]
            if not math.isfinite(value):
                results[name] = refused(f"not a finite number ({value!r})")
            elif tag.limits is not None and not tag.limits[0] <= value <= tag.limits[1]:
                results[name] = refused(f"{value:.6g} outside limits [{tag.limits[0]:g}, {tag.limits[1]:g}]")
            else:
                gain, offset = self._coeff[name]
                per_driver.setdefault(tag.driver, {})[name] = (value - offset) / gain
        return per_driver, results

    async def _write_driver(self, dname: str, batch: dict[str, float]) -> dict[str, WriteResult]:
        try:
            answered = await self.drivers[dname].write(batch)
        except Exception as exc:
            self.stats.write_errors += 1
            if isinstance(exc, DriverError):
                log.warning("driver %s: write failed: %s", dname, exc)
            else:
                log.exception("driver %s: unexpected error in write: %s", dname, exc)
            return {n: refused(f"driver error: {exc}") for n in batch}
        return {n: answered.get(n) or refused("driver gave no result") for n in batch}

    async def write_outputs(self, values: Mapping[str, float]) -> dict[str, WriteResult]:
        """Write EU values; one result per tag. Refusals (by the guard here or by the device)
        are counted per tag and logged when a tag starts and stops being refused."""
        per_driver, results = self._prepare(values)
        batches = list(per_driver.items())
        for answered in await asyncio.gather(*(self._write_driver(d, b) for d, b in batches)):
            results.update(answered)
        for name, result in results.items():
            self._tally(name, result, values[name])
        return results

    def _tally(self, name: str, result: WriteResult, value: float) -> None:
        before = self.consecutive_refusals.get(name, 0)
        if result.accepted:
            self.last_written[name] = value
            if before:
                log.info("write of %s accepted again after %d refusal(s)", name, before)
            self.consecutive_refusals[name] = 0
            self.last_refusal.pop(name, None)
            return
        self.stats.refused_writes += 1
        self.stats.refused_by_tag[name] = self.stats.refused_by_tag.get(name, 0) + 1
        self.consecutive_refusals[name] = before + 1
        if self.last_refusal.get(name) != result.reason:
            fields = {"event": "write_refused", "tag": name, "reason": result.reason}  # edge/logs.py
            log.warning("write of %s = %.6g refused: %s", name, value, result.reason, extra=fields)
        self.last_refusal[name] = result.reason
