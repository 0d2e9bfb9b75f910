"""The per-sample Snapshot: everything an observer may want to know about one sample.

The runtime builds one Snapshot at the end of every sample (after the outputs were
written) and hands it to each registered observer: the trend, the metrics, the
progress bar, an OPC UA server face. Observers only read it; adding one needs no change
in the runtime. Snapshots are immutable and hold plain values, so an observer may keep
one (a server face publishing it from its own task) without copying.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

from drivers.base import DriverHealth, Quality


@dataclass(frozen=True, slots=True)
class TagState:
    """One tag as read this sample, in engineering units, with its quality."""

    value: float
    quality: Quality
    status: str
    timestamp: float  # runtime clock at receipt
    source_time: float | None = None  # the device's UTC time, when it sends one


@dataclass(frozen=True, slots=True)
class Alarm:
    """An active alarm: a stable key (to clear it by), its text and when it was raised."""

    key: str
    text: str
    since: float  # run time, seconds


@dataclass(frozen=True, slots=True)
class LoopSnapshot:
    name: str
    mode: str  # AUTO | MAN | FAILSAFE | INIT (nothing written: out and its parts NaN)
    failsafe_reason: str  # '' unless FAILSAFE (why) or INIT (what it waits for)
    requested_mode: str  # AUTO | MAN: what the operator asked for (FAILSAFE overrides it)
    sp: float
    pv: float
    out: float
    up: float
    ui: float
    ud: float
    un: float
    pv_tag: str
    sp_tag: str | None
    out_tag: str
    pv_quality: Quality
    sp_quality: Quality
    out_limits: tuple[float, float]
    kc: float
    ti: float  # seconds
    td: float  # seconds
    write_failures: int  # consecutive refused writes of OUT
    # how the loop took its output this sample ('' if it did not): readback, readback equal,
    # release, manual, policy (at start and after a reconnect of its driver; edge.controller)
    initialised: str = ""


@dataclass(frozen=True, slots=True)
class NetworkSnapshot:
    state: str  # NONE (not configured) | OFF | FROZEN | LEARNING
    reason: str
    share: tuple[float, ...]  # Un per loop as applied
    updates: int
    rollbacks: int
    last_checkpoint: float | None  # run time of the last save, seconds
    # the performance guard (edge/neural/guard.py): judging (responses, enabled, not suspended),
    # and per loop at its last check the actual / predicted PI-only ISE and the level (1.0 the
    # trip line). Empty before its first check or without a guard, NaN for a loop not judged;
    # read them with ``loop_values``, which gives one value per loop, NaN where unknown
    guard_active: bool = False
    guard_ratio: tuple[float, ...] = ()
    guard_level: tuple[float, ...] = ()
    # re-commissioning after a detected plant change (edge/recommission.py): its phase (idle,
    # recording, working; "" when none is attached), copies adopted since the start, and what
    # the last re-commissioning did ("" before any)
    recommission_phase: str = ""
    recommission_adoptions: int = 0
    recommission_last: str = ""


def loop_values(values: tuple[float, ...], n: int) -> list[float]:
    """``n`` values, one per loop, NaN where ``values`` has none (a NetworkSnapshot's guard
    fields: empty before the guard's first check or without a guard)."""
    return [*values[:n], *([math.nan] * (n - len(values)))]


@dataclass(frozen=True, slots=True)
class Health:
    sample: int  # k
    cycle_time: float  # seconds the sample's work took (read to write)
    lateness: float  # sample start minus its deadline, seconds
    overruns: int
    skipped: int
    drivers: Mapping[str, DriverHealth]
    alarms: tuple[Alarm, ...]


@dataclass(frozen=True, slots=True)
class Snapshot:
    k: int
    t: float  # run time of the sample's deadline, seconds from the start of the run
    period: float  # sample period, seconds
    tags: Mapping[str, TagState]
    loops: tuple[LoopSnapshot, ...]
    disturbances: tuple[str, ...]
    network: NetworkSnapshot
    health: Health
    wall_time: float = field(default=0.0)  # UTC epoch seconds when the snapshot was made


class Observer(Protocol):
    """Receives every Snapshot. ``on_snapshot`` runs in the control task: keep it short
    and never raise (the runtime logs and drops an observer that raises)."""

    def on_snapshot(self, snap: Snapshot) -> None: ...

    def close(self) -> None:
        """The run ended (flush files, stop servers)."""
        ...
