"""What the edge node publishes: the Sparkplug metrics, their definitions and each sample's values.

Pure (no MQTT, no protobuf): the definitions come from the configuration (so ``edge
validate`` can check a name), the values from the Snapshot. Datatypes are Sparkplug B's
numbers (the specification's ``DataType`` enum); ``edge.sparkplug.payload`` puts both into
protobuf messages.

Report by exception (``Exceptions``): a numeric metric is published when it moved more
than its deadband since it was last published (or turned null / non-null), anything
else when it changed; ``Health/Sample`` changes every sample, so every sample has a
DDATA (a host sees the edge is alive and which sample each value belongs to).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from drivers.base import Quality
from edge.snapshot import Snapshot, loop_values

# Sparkplug B DataType numbers (specification 3.0, "DataType"), the ones used here
UINT32, UINT64, DOUBLE, BOOLEAN, STRING = 7, 8, 10, 11, 12

Value = float | int | bool | str | None  # None: published with is_null


@dataclass(frozen=True, slots=True)
class MetricDef:
    """One metric: its name (``/``-separated folders), alias (unique in the edge node),
    datatype, engineering unit and limits (DBIRTH properties ``engUnit``, ``engLow``, ``engHigh``)."""

    name: str
    alias: int
    datatype: int
    unit: str | None = None
    low: float | None = None
    high: float | None = None


NODE_METRICS: tuple[tuple[str, int], ...] = (
    ("bdSeq", UINT64),
    ("Node Control/Rebirth", BOOLEAN),
    ("Store/Buffered", UINT64),  # samples waiting in store-and-forward
    ("Store/Dropped", UINT64),  # samples dropped: buffer full or too old, or the publisher's queue full
)

# per loop: (suffix, datatype, which unit / limits: "pv", "out" or None)
_LOOP: tuple[tuple[str, int, str | None], ...] = (
    ("PV", DOUBLE, "pv"),
    ("SP", DOUBLE, "pv"),
    ("OUT", DOUBLE, "out"),
    ("OUT_P", DOUBLE, "out_unit"),
    ("OUT_I", DOUBLE, "out_unit"),
    ("OUT_D", DOUBLE, "out_unit"),
    ("OUT_N", DOUBLE, "out_unit"),  # the network's share Un
    ("MODE", STRING, None),
    ("RequestedMode", STRING, None),
    ("FailsafeReason", STRING, None),
    ("PVQuality", STRING, None),
    ("SPQuality", STRING, None),
    ("GuardLevel", DOUBLE, None),  # the performance guard's level, 1.0 the trip line
    ("WriteFailures", UINT32, None),
)
WRITABLE = ("SP", "MODE", "OUT")  # what a DCMD may write, when the config names it

_UNIT: tuple[tuple[str, int], ...] = (
    ("Network/State", STRING),
    ("Network/Reason", STRING),
    ("Network/Updates", UINT64),
    ("Network/Rollbacks", UINT64),
    ("Network/GuardActive", BOOLEAN),
    ("Health/Sample", UINT64),
    ("Health/CycleTime", DOUBLE),
    ("Health/Lateness", DOUBLE),
    ("Health/Overruns", UINT64),
    ("Health/Skipped", UINT64),
    ("Alarms/Active", UINT32),
    ("Alarms/Text", STRING),  # one "key: text" line per active alarm
)


@dataclass(frozen=True)
class LoopInfo:
    name: str
    pv_tag: str
    sp_tag: str | None
    out_tag: str
    pv_unit: str | None
    pv_limits: tuple[float, float] | None
    out_unit: str | None
    out_limits: tuple[float, float]


def device_metrics(loops: Sequence[LoopInfo], drivers: Iterable[str]) -> list[MetricDef]:
    """Every metric of the unit's device, aliases after the node's (unique in the edge node)."""
    defs: list[MetricDef] = []
    alias = len(NODE_METRICS)

    def add(name: str, datatype: int, unit: str | None = None, limits: tuple[float, float] | None = None) -> None:
        nonlocal alias
        alias += 1
        lo, hi = limits if limits is not None else (None, None)
        defs.append(MetricDef(name, alias, datatype, unit, lo, hi))

    for lp in loops:
        for suffix, datatype, kind in _LOOP:
            if kind == "pv":
                add(f"Loops/{lp.name}/{suffix}", datatype, lp.pv_unit, lp.pv_limits)
            elif kind == "out":
                add(f"Loops/{lp.name}/{suffix}", datatype, lp.out_unit, lp.out_limits)
            elif kind == "out_unit":
                add(f"Loops/{lp.name}/{suffix}", datatype, lp.out_unit)
            else:
                add(f"Loops/{lp.name}/{suffix}", datatype)
    for name, datatype in _UNIT:
        add(name, datatype, "s" if name in ("Health/CycleTime", "Health/Lateness") else None)
    for d in drivers:
        add(f"Health/Drivers/{d}/Connected", BOOLEAN)
        add(f"Health/Drivers/{d}/State", STRING)
    return defs


def node_metrics() -> list[MetricDef]:
    return [MetricDef(name, i + 1, dt) for i, (name, dt) in enumerate(NODE_METRICS)]


def metric_names(loops: Iterable[str], drivers: Iterable[str]) -> list[str]:
    """The device's metric names for these loop and driver names (for ``edge validate``:
    names do not depend on units or limits)."""
    infos = [LoopInfo(name, "", None, "", None, None, None, (math.nan, math.nan)) for name in loops]
    return [m.name for m in device_metrics(infos, drivers)]


def writable_names(loops: Iterable[str]) -> list[str]:
    return [f"Loops/{name}/{w}" for name in loops for w in WRITABLE]


def _num(value: float, usable: bool = True) -> float | None:
    return float(value) if usable and math.isfinite(value) else None


def sample_values(snap: Snapshot, drivers: Sequence[str]) -> list[Value]:
    """The device metrics' values of one sample, in ``device_metrics`` order. A BAD PV or
    SP, and any non-finite number, is None (published as is_null, never as a number)."""
    values: list[Value] = []
    levels = loop_values(snap.network.guard_level, len(snap.loops))
    for lp, level in zip(snap.loops, levels):
        values += [
            _num(lp.pv, lp.pv_quality is not Quality.BAD),
            _num(lp.sp, lp.sp_quality is not Quality.BAD),
            _num(lp.out),
            _num(lp.up),
            _num(lp.ui),
            _num(lp.ud),
            _num(lp.un),
            lp.mode,
            lp.requested_mode,
            lp.failsafe_reason,
            lp.pv_quality.value,
            lp.sp_quality.value,
            _num(level),
            int(lp.write_failures),
        ]
    net, h = snap.network, snap.health
    values += [
        net.state,
        net.reason,
        int(net.updates),
        int(net.rollbacks),
        bool(net.guard_active),
        int(snap.k),
        _num(h.cycle_time),
        _num(h.lateness),
        int(h.overruns),
        int(h.skipped),
        len(h.alarms),
        "\n".join(f"{a.key}: {a.text}" for a in h.alarms),
    ]
    for d in drivers:
        dh = h.drivers.get(d)
        values += [dh.connected if dh is not None else False, dh.state if dh is not None else "unknown"]
    return values


def deadband_list(
    defs: Sequence[MetricDef], loops: Sequence[LoopInfo], default: float, by_key: dict[str, float]
) -> list[float]:
    """Each metric's deadband: by metric name, else by the tag it shows (PV, SP, OUT), else ``default``."""
    tag_of: dict[str, str] = {}
    for lp in loops:
        tag_of[f"Loops/{lp.name}/PV"] = lp.pv_tag
        if lp.sp_tag is not None:
            tag_of[f"Loops/{lp.name}/SP"] = lp.sp_tag
        tag_of[f"Loops/{lp.name}/OUT"] = lp.out_tag
    out = []
    for m in defs:
        if m.name in by_key:
            out.append(by_key[m.name])
        elif m.name in tag_of and tag_of[m.name] in by_key:
            out.append(by_key[tag_of[m.name]])
        else:
            out.append(default if m.datatype == DOUBLE else 0.0)
    return out


class Exceptions:
    """Report by exception: which values differ from the last published ones by more than
    their deadband. ``reset`` forgets them (a birth publishes everything)."""

    def __init__(self, deadbands: Sequence[float]) -> None:
        self.deadbands = list(deadbands)
        self.last: list[Value] | None = None

    def reset(self, values: Sequence[Value]) -> None:
        self.last = list(values)

    def changes(self, values: Sequence[Value]) -> list[int]:
        """Indices of the values to publish; they become the last published."""
        last = self.last
        if last is None:
            self.last = list(values)
            return list(range(len(values)))
        out = []
        for i, (new, old) in enumerate(zip(values, last)):
            if new == old:
                continue
            if isinstance(new, float) and isinstance(old, float) and abs(new - old) <= self.deadbands[i]:
                continue
            out.append(i)
            last[i] = new
        return out
