"""Sparkplug B payloads built with the protobuf classes generated from ``sparkplug_b.proto``.

No hand-written encoding: each message is a ``sparkplug_b_pb2.Payload`` filled field by
field and serialised by protobuf. Births carry every metric with name, alias, datatype,
value and the ``engUnit`` / ``engLow`` / ``engHigh`` properties; data messages carry
aliases only (the host learnt the names from the birth). Timestamps are UTC epoch
milliseconds, the sample's own time (``Snapshot.wall_time``), so a replayed sample keeps
the time it was taken.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from edge.errors import EdgeError

try:
    from edge.sparkplug import sparkplug_b_pb2 as pb
except ImportError:  # google.protobuf missing: one line from the CLI, not a traceback
    raise EdgeError(
        "the sparkplug block needs paho-mqtt and protobuf: pip install -c constraints.txt -e '.[sparkplug]'"
    ) from None
from edge.sparkplug.metrics import BOOLEAN, DOUBLE, STRING, UINT32, UINT64, MetricDef, Value

Payload = pb.Payload


def _set_value(metric: pb.Payload.Metric, datatype: int, value: Value) -> None:
    if value is None:
        metric.is_null = True
    elif datatype == DOUBLE:
        metric.double_value = float(value)
    elif datatype == STRING:
        metric.string_value = str(value)
    elif datatype == BOOLEAN:
        metric.boolean_value = bool(value)
    elif datatype == UINT64:
        metric.long_value = int(value)
    elif datatype == UINT32:
        metric.int_value = int(value)
    else:  # pragma: no cover - every MetricDef uses one of the above
        raise ValueError(f"datatype {datatype} is not published by this edge node")


def _properties(metric: pb.Payload.Metric, m: MetricDef) -> None:
    if m.unit is not None:
        metric.properties.keys.append("engUnit")
        metric.properties.values.add(type=STRING, string_value=m.unit)
    for key, bound in (("engLow", m.low), ("engHigh", m.high)):
        if bound is not None:
            metric.properties.keys.append(key)
            metric.properties.values.add(type=DOUBLE, double_value=float(bound))


def birth(defs: Sequence[MetricDef], values: Sequence[Value], seq: int, timestamp_ms: int) -> bytes:
    """An NBIRTH or DBIRTH: every metric with name, alias, datatype, properties and value."""
    p = Payload(timestamp=timestamp_ms, seq=seq)
    for m, v in zip(defs, values):
        metric = p.metrics.add(name=m.name, alias=m.alias, timestamp=timestamp_ms, datatype=m.datatype)
        _properties(metric, m)
        _set_value(metric, m.datatype, v)
    return p.SerializeToString()


@dataclass(frozen=True, slots=True)
class Change:
    """One metric's new value at a sample (by its definition)."""

    metric: MetricDef
    value: Value


def data(changes: Iterable[Change], seq: int, timestamp_ms: int, *, historical: bool = False) -> bytes:
    """An NDATA or DDATA: the changed metrics by alias, each with the sample's time;
    ``historical``: replayed from store-and-forward (``is_historical`` on every metric)."""
    p = Payload(timestamp=timestamp_ms, seq=seq)
    for c in changes:
        metric = p.metrics.add(alias=c.metric.alias, timestamp=timestamp_ms, datatype=c.metric.datatype)
        if historical:
            metric.is_historical = True
        _set_value(metric, c.metric.datatype, c.value)
    return p.SerializeToString()


def with_seq(data: bytes, seq: int) -> bytes:
    """A stored payload with its ``seq`` set (store-and-forward numbers it when it is replayed)."""
    p = Payload.FromString(data)
    p.seq = seq
    return p.SerializeToString()


def death(bd_seq: int, timestamp_ms: int) -> bytes:
    """The NDEATH (the MQTT will): bdSeq only, the same as the NBIRTH it ends; no seq."""
    p = Payload(timestamp=timestamp_ms)
    p.metrics.add(name="bdSeq", timestamp=timestamp_ms, datatype=UINT64, long_value=bd_seq)
    return p.SerializeToString()


@dataclass(frozen=True, slots=True)
class Written:
    """One metric of an NCMD / DCMD: its name (from the alias if the host sent only that)
    and the value in the field its datatype uses; ``problem`` when it cannot be read."""

    name: str
    value: Value
    problem: str = ""


def commands(raw: bytes, by_alias: dict[int, MetricDef], by_name: dict[str, MetricDef]) -> list[Written]:
    """The metrics of an NCMD / DCMD payload. Raises ValueError when it is not a Sparkplug payload."""
    try:
        p = Payload.FromString(raw)
    except Exception as exc:  # protobuf's DecodeError
        raise ValueError(f"not a Sparkplug B payload: {exc}") from None
    out = []
    for metric in p.metrics:
        m = by_name.get(metric.name) if metric.name else by_alias.get(metric.alias)
        name = metric.name or (m.name if m is not None else f"alias {metric.alias}")
        if m is None:
            out.append(Written(name, None, "no such metric"))
            continue
        field = metric.WhichOneof("value")
        if metric.is_null or field is None:
            out.append(Written(name, None, "no value"))
            continue
        out.append(Written(name, getattr(metric, field)))
    return out
