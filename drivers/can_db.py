"""The CAN driver's configuration and its database side: options, tag addresses, and
the resolution of tags to cantools messages and signals (config time, no bus I/O).

Everything about a frame's layout comes from the database file (DBC, KCD, SYM, ARXML:
whatever ``cantools.database.load_file`` reads): scaling, offset, sign, byte order,
multiplexing, units, ranges, start values and ``GenMsgCycleTime``. Nothing is decoded
by hand; ``MessageCodec`` only adds the optional end-to-end signals (alive counter and
CRC, see ``drivers.can_e2e``) around cantools' own encode and decode.

The plant node (``sim.can_node``) uses the same codec, so both ends agree.
"""

from __future__ import annotations

import difflib
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from drivers.base import TagError
from drivers.can_e2e import CRC_ALGORITHMS
from edge.schema import StrictModel
from edge.units import Duration

__all__ = [
    "CanAddress",
    "Recorder",
    "CanOptions",
    "E2EOptions",
    "MessageCodec",
    "Plan",
    "SyncOptions",
    "load_database",
    "resolve",
]


class CanAddress(StrictModel):
    """A tag's address: one signal of one database message."""

    message: str = Field(min_length=1)
    signal: str = Field(min_length=1)


class E2EOptions(StrictModel):
    """End-to-end signals of one message (either or both)."""

    counter: str | None = None  # alive counter signal: a repeat or a jump makes the values UNCERTAIN
    crc: str | None = None  # CRC signal: a mismatch makes the values BAD
    crc_algorithm: Literal["sae-j1850"] = "sae-j1850"

    @model_validator(mode="after")
    def _something(self) -> E2EOptions:
        if self.counter is None and self.crc is None:
            raise ValueError("give `counter`, `crc` or both")
        return self


class SyncOptions(StrictModel):
    """Wait in each read until ``signal`` of ``message`` has changed since the previous read.

    For a node that answers every command with a new sample (the lockstep plant node
    sends its sample counter ``K`` last): the read then sees that sample, and a
    hardware-in-the-loop run is deterministic. The wait is bounded by ``timeout``; after
    it the read answers from the cache as usual (old values go STALE, then BAD).

    ``echo`` (optional): a signal of the same message in which the node echoes the alive
    counter of the command it answers (``WB_Status.CmdAlive``). A read then waits for the
    sample that answers the command frame this driver sent last: a changed ``signal`` is
    not enough, since a node that answers late (the previous command's sample arriving
    after the next command) changes it too, to an older sample."""

    message: str
    signal: str
    echo: str | None = None
    timeout: Duration = 2.0


class CanOptions(StrictModel):
    """Options of a ``type: can`` driver (docs/CAN.md)."""

    database: str = Field(min_length=1)
    interface: str = "virtual"  # any python-can interface: socketcan, pcan, kvaser, vector, remote, virtual, ...
    channel: str | int | None = None
    bitrate: int | None = Field(default=None, gt=0)
    fd: bool = False
    data_bitrate: int | None = Field(default=None, gt=0)
    bus_options: dict[str, Any] = Field(default_factory=dict)  # further python-can Bus keyword arguments
    node: str | None = None  # this controller's node in the database: checks which messages it may send
    tx: Literal["on_write", "periodic"] = "on_write"
    stale_cycles: float = Field(default=3.0, gt=0)  # default max_age: this many GenMsgCycleTime
    bad_cycles: float = Field(default=10.0, gt=0)  # BAD ('rx timeout') after this many (scaled with max_age)
    send_timeout: Duration = 0.05
    reconnect_min: Duration = 0.5
    reconnect_max: Duration = 10.0
    e2e: dict[str, E2EOptions] = Field(default_factory=dict)  # message name -> its end-to-end signals
    sync: SyncOptions | None = None
    record: str | None = None  # write the bus traffic with python-can's writer for the suffix (.blf .asc .log ...)

    @model_validator(mode="after")
    def _check(self) -> CanOptions:
        if self.bad_cycles < self.stale_cycles:
            raise ValueError("bad_cycles must be >= stale_cycles (a value goes STALE first, then BAD)")
        if self.reconnect_max < self.reconnect_min:
            raise ValueError("reconnect_max must be >= reconnect_min")
        reserved = {"interface", "channel", "bitrate", "fd", "data_bitrate"} & set(self.bus_options)
        if reserved:
            raise ValueError(f"bus_options: set {', '.join(sorted(reserved))} as driver options, not here")
        return self

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``can.Bus``."""
        kw: dict[str, Any] = {"interface": self.interface, **self.bus_options}
        if self.channel is not None:
            kw["channel"] = self.channel
        if self.bitrate is not None:
            kw["bitrate"] = self.bitrate
        if self.fd:
            kw["fd"] = True
            if self.data_bitrate is not None:
                kw["data_bitrate"] = self.data_bitrate
        return kw


log = logging.getLogger("edge.can")


class Recorder:
    """The bus traffic to a file with python-can's writer for the suffix (``can.Logger``:
    .blf, .asc, .log, .csv, .trc, ...), as a Notifier listener that never breaks the
    receive path (a frame the writer cannot store is counted and logged once) and that
    outlives a Notifier (``Notifier.stop`` calls ``stop``; the file closes in ``close``)."""

    def __init__(self, path: str) -> None:
        import can

        self.path = path
        self._writer = can.Logger(path)
        self.errors = 0

    def __call__(self, msg: Any) -> None:
        try:
            self._writer.on_message_received(msg)
        except Exception as exc:  # a writer's format limit must not stop the Notifier thread
            self.errors += 1
            if self.errors == 1:
                log.warning("recording %s: a frame could not be written (%s); counting further ones", self.path, exc)

    def stop(self) -> None:
        """Called by ``Notifier.stop``: the file stays open for the next Notifier."""

    def close(self) -> None:
        self._writer.stop()


def load_database(path: str) -> Any:
    """Load a database with cantools (strict: overlapping signals are an error)."""
    import cantools

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"database {path!r}: no such file")
    try:
        return cantools.database.load_file(str(p), strict=True)
    except Exception as exc:  # cantools raises several parser error types
        raise ValueError(f"database {path!r} cannot be loaded: {exc}") from exc


def _suggest(name: str, names: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, names, n=3)
    return f" (did you mean {', '.join(close)}?)" if close else f" (has: {', '.join(sorted(names)[:12])})"


def _start_value(signal: Any) -> float:
    """The signal's start value (GenSigStartValue) in physical units; 0 raw if none."""
    raw = signal.raw_initial if signal.raw_initial is not None else 0
    value = float(signal.raw_to_scaled(raw, False))
    if signal.minimum is not None and value < signal.minimum:
        value = float(signal.minimum)
    if signal.maximum is not None and value > signal.maximum:
        value = float(signal.maximum)
    return value


def _tolerance(signal: Any, bound: float) -> float:
    """Slack of a range check: a millionth of a scale step, and float32 rounding of the
    bound itself for a float signal (a float32 maximum of 1e30 is sent as 1.0000000150e30)."""
    return abs(signal.scale) * 1e-6 + (abs(bound) * 2.0**-23 if signal.is_float else 0.0)


class MessageCodec:
    """One database message with its optional end-to-end signals: cantools encodes and
    decodes, this adds the counter on send and the CRC on both sides."""

    def __init__(self, message: Any, e2e: E2EOptions | None = None) -> None:
        self.message = message
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.is_extended: bool = message.is_extended_frame
        self.is_fd: bool = bool(message.is_fd)
        self.cycle_time: float | None = message.cycle_time / 1000.0 if message.cycle_time else None
        self.signals = {s.name: s for s in message.signals}
        self.counter = e2e.counter if e2e else None
        self.crc = e2e.crc if e2e else None
        self._crc_fn = CRC_ALGORITHMS[e2e.crc_algorithm] if e2e else None
        self.modulus = 0
        if self.counter is not None:
            sig = self.signals[self.counter]
            self.modulus = int(sig.maximum) + 1 if sig.maximum is not None else 1 << sig.length
        #: values a sender starts from: every signal's database start value
        self.start_values: dict[str, float] = {s.name: _start_value(s) for s in message.signals}
        self._next_count = 0

    @property
    def next_count(self) -> int:
        """The alive counter the next encoded frame carries."""
        return self._next_count

    @property
    def multiplexed(self) -> bool:
        return bool(self.message.is_multiplexed())

    def encode(self, values: Mapping[str, float], advance: bool = True) -> bytes:
        """Encode a full set of signal values; the counter advances (unless ``advance`` is
        False: a frame that a periodic task re-encodes before sending), the CRC is filled in.
        Raises cantools' EncodeError for a value outside its signal's range."""
        data = dict(values)
        if self.counter is not None:
            data[self.counter] = self._next_count
            if advance:
                self._next_count = (self._next_count + 1) % self.modulus
        if self.crc is not None and self._crc_fn is not None:
            data[self.crc] = 0
            payload = self.message.encode(data, strict=True)
            data[self.crc] = self._crc_fn(payload)
        return bytes(self.message.encode(data, strict=True))

    def decode(self, payload: bytes | bytearray) -> dict[str, float]:
        """Decode a payload (numbers, no choice names). Raises ValueError with the reason for a
        wrong length, an undecodable multiplexer, a value outside its range or a CRC mismatch."""
        if len(payload) != self.message.length:
            raise ValueError(f"length {len(payload)}, expected {self.message.length}")
        try:
            decoded = self.message.decode(bytes(payload), decode_choices=False, allow_excess=False)
        except Exception as exc:  # cantools DecodeError and friends
            raise ValueError(f"does not decode: {exc}") from exc
        values = {k: float(v) for k, v in decoded.items()}
        if self.crc is not None and self._crc_fn is not None:
            got = int(values[self.crc])
            payload0 = self.message.encode({**values, self.crc: 0}, strict=False)
            want = self._crc_fn(payload0)
            if got != want:
                raise ValueError(f"CRC mismatch (got 0x{got:02X}, computed 0x{want:02X})")
        for name, value in values.items():
            sig = self.signals[name]
            if not math.isfinite(value):
                raise ValueError(f"{name} is not finite")
            if (sig.minimum is not None and value < sig.minimum - _tolerance(sig, sig.minimum)) or (
                sig.maximum is not None and value > sig.maximum + _tolerance(sig, sig.maximum)
            ):
                raise ValueError(f"{name}={value:g} outside [{sig.minimum:g}, {sig.maximum:g}]")
        return values


@dataclass
class Plan:
    """Tags resolved against the database: which messages are received and which sent."""

    database: Any
    rx: dict[int, MessageCodec] = field(default_factory=dict)  # by frame id
    tx: dict[str, MessageCodec] = field(default_factory=dict)  # by message name
    rx_tags: dict[int, dict[str, list[str]]] = field(default_factory=dict)  # frame id -> signal -> tags
    tx_tags: dict[str, dict[str, str]] = field(default_factory=dict)  # message -> signal -> tag
    address: dict[str, CanAddress] = field(default_factory=dict)  # tag -> address
    sync: tuple[int, str] | None = None  # frame id and signal of the sync option
    sync_echo: tuple[str, str] | None = None  # the sync message's echo signal, and the command message it echoes


def resolve(options: CanOptions, tags: Sequence[Any]) -> Plan:
    """Resolve every tag (``TagBinding``-like: name, address, writable) against the
    database; TagError (a ValueError) naming the tag for anything the database lacks or forbids."""
    db = load_database(options.database)
    names = [m.name for m in db.messages]
    plan = Plan(db)
    by_name: dict[str, Any] = {}

    def message(name: str, where: str, tag: str | None = None) -> Any:
        try:
            return db.get_message_by_name(name)
        except KeyError:
            text = f"{where}: message {name!r} is not in {options.database}{_suggest(name, names)}"
            raise (TagError(tag, text) if tag is not None else ValueError(text)) from None

    for msg_name, prot in options.e2e.items():
        m = message(msg_name, f"e2e.{msg_name}")
        sigs = [s.name for s in m.signals]
        for sig in (prot.counter, prot.crc):
            if sig is not None and sig not in sigs:
                raise ValueError(f"e2e.{msg_name}: signal {sig!r} is not in {msg_name}{_suggest(sig, sigs)}")
        if prot.crc is not None and m.get_signal_by_name(prot.crc).length != 8:
            raise ValueError(f"e2e.{msg_name}: CRC signal {prot.crc!r} must be 8 bits for CRC-8")

    seen: dict[tuple[str, str], str] = {}
    for tag in tags:
        addr = tag.address if isinstance(tag.address, CanAddress) else CanAddress.model_validate(tag.address)
        where = f"tag {tag.name!r}"
        m = message(addr.message, where, tag.name)
        sigs = [s.name for s in m.signals]
        if addr.signal not in sigs:
            raise TagError(
                tag.name,
                f"{where}: signal {addr.signal!r} is not in message {addr.message}{_suggest(addr.signal, sigs)}",
            )
        e2e = options.e2e.get(m.name)
        if e2e is not None and addr.signal in (e2e.counter, e2e.crc):
            raise TagError(tag.name, f"{where}: {addr.signal} is {m.name}'s end-to-end signal; the driver owns it")
        key = (m.name, addr.signal)
        if key in seen and (tag.writable or tags_writable(tags, seen[key])):
            raise TagError(tag.name, f"{where}: {m.name}.{addr.signal} is already written by tag {seen[key]!r}")
        seen.setdefault(key, tag.name)
        other = by_name.get(m.name)
        if other is not None and other[1] != bool(tag.writable):
            raise TagError(
                tag.name,
                f"{where}: message {m.name} is both sent (writable tag) and received (tag {other[0]!r}); "
                "a message goes one way",
            )
        by_name.setdefault(m.name, (tag.name, bool(tag.writable)))
        plan.address[tag.name] = addr
        codec = plan.tx.get(m.name) or next((c for c in plan.rx.values() if c.name == m.name), None)
        if codec is None:
            codec = MessageCodec(m, e2e)
        if tag.writable:
            if options.node is not None and m.senders and options.node not in m.senders:
                raise TagError(
                    tag.name, f"{where}: message {m.name} is sent by {', '.join(m.senders)}, not by node {options.node}"
                )
            if codec.multiplexed:
                raise TagError(
                    tag.name, f"{where}: sending multiplexed message {m.name} is not supported (receiving is)"
                )
            plan.tx[m.name] = codec
            plan.tx_tags.setdefault(m.name, {})[addr.signal] = tag.name
        else:
            if options.node is not None and options.node in m.senders:
                raise TagError(
                    tag.name, f"{where}: message {m.name} is sent by this node ({options.node}); it is not received"
                )
            plan.rx[m.frame_id] = codec
            plan.rx_tags.setdefault(m.frame_id, {}).setdefault(addr.signal, []).append(tag.name)

    used = [*plan.tx.values(), *plan.rx.values()]
    for codec in used:  # frame ids must be unique among the messages in use
        clash = [
            m.name for m in db.messages if m.frame_id == codec.frame_id and m.is_extended_frame == codec.is_extended
        ]
        if len(clash) > 1:
            raise ValueError(
                f"message {codec.name}: frame id 0x{codec.frame_id:X} is shared with {', '.join(c for c in clash if c != codec.name)}"
            )

    if options.sync is not None:
        m = message(options.sync.message, "sync")
        sigs = [s.name for s in m.signals]
        if options.sync.signal not in sigs:
            raise ValueError(
                f"sync: signal {options.sync.signal!r} is not in {m.name}{_suggest(options.sync.signal, sigs)}"
            )
        if m.frame_id not in plan.rx:
            plan.rx[m.frame_id] = MessageCodec(m, options.e2e.get(m.name))
            plan.rx_tags.setdefault(m.frame_id, {})
        plan.sync = (m.frame_id, options.sync.signal)
        if options.sync.echo is not None:
            if options.sync.echo not in sigs:
                raise ValueError(
                    f"sync: echo {options.sync.echo!r} is not in {m.name}{_suggest(options.sync.echo, sigs)}"
                )
            if options.tx == "periodic":
                raise ValueError("sync: echo needs tx: on_write (one command frame per sample)")
            counted = [c.name for c in plan.tx.values() if c.counter is not None]
            if len(counted) != 1:
                raise ValueError(
                    "sync: echo needs exactly one sent message with an e2e alive counter (the command it echoes), "
                    f"got {len(counted)}{': ' + ', '.join(counted) if counted else ''}"
                )
            plan.sync_echo = (options.sync.echo, counted[0])
    return plan


def tags_writable(tags: Sequence[Any], name: str) -> bool:
    return any(t.name == name and t.writable for t in tags)
