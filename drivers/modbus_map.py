"""Modbus addresses, data types and request planning: pure logic, no network.

A tag's address names a table (holding / input registers, coils / discrete inputs), a
0-based address, a data type and, for multi-register types, the order of the 16-bit
words and of the two bytes inside each word. Devices disagree on both orders (the
classic "ABCD / CDAB / BADC / DCBA" float layouts), so both are configurable per tag.

Values cross the driver boundary as floats (raw numbers; edge/io.py scales them). The
64-bit integer types are deliberately not offered: a float holds integers exactly only
up to 2**53, so they could not round-trip to the bit.

Planning groups the tags of one cycle into as few requests as the address map allows:
per (device, table), sorted by address, neighbours are merged while the gap of unused
registers between them is at most ``max_gap`` and the request stays within the
protocol limits (125 registers / 2000 bits per read, 123 registers / 1968 bits per
write). Writes are merged only when strictly contiguous, since writing a gap would
overwrite registers the controller does not own.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Literal, cast

from pydantic import Field, model_validator
from pymodbus.client import ModbusBaseClient

from drivers.base import TagError
from edge.schema import StrictModel

Table = Literal["holding", "input", "coil", "discrete"]
DataTypeName = Literal["int16", "uint16", "int32", "uint32", "float32", "float64", "bool"]
Order = Literal["big", "little"]

REGISTER_TABLES: frozenset[str] = frozenset({"holding", "input"})
BIT_TABLES: frozenset[str] = frozenset({"coil", "discrete"})
WRITABLE_TABLES: frozenset[str] = frozenset({"holding", "coil"})

MAX_READ_REGISTERS = 125  # Modbus spec, FC03/FC04
MAX_READ_BITS = 2000  # FC01/FC02
MAX_WRITE_REGISTERS = 123  # FC16
MAX_WRITE_BITS = 1968  # FC15
LAST_ADDRESS = 65535

_DT = ModbusBaseClient.DATATYPE
DATATYPES: dict[str, ModbusBaseClient.DATATYPE] = {
    "int16": _DT.INT16,
    "uint16": _DT.UINT16,
    "int32": _DT.INT32,
    "uint32": _DT.UINT32,
    "float32": _DT.FLOAT32,
    "float64": _DT.FLOAT64,
}
FLOAT_TYPES: frozenset[str] = frozenset({"float32", "float64"})
#: significant bits of each float type (a value is held within 2**-bits of itself, relative)
FLOAT_BITS: dict[str, int] = {"float32": 24, "float64": 53}
FLOAT_MAX: dict[str, float] = {"float32": 3.4028234663852886e38, "float64": sys.float_info.max}
WIDTH: dict[str, int] = {"int16": 1, "uint16": 1, "int32": 2, "uint32": 2, "float32": 2, "float64": 4, "bool": 1}
INT_RANGE: dict[str, tuple[int, int]] = {
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
}


class ModbusAddress(StrictModel):
    """One tag's place in a Modbus device.

    ``{table: holding, address: 0, type: float32, word_order: big, byte_order: big}``;
    ``device_id`` overrides the driver's default for gateways with several devices.
    """

    table: Table
    address: int = Field(ge=0, le=LAST_ADDRESS, description="0-based protocol address (not the 4xxxx notation)")
    type: DataTypeName | None = Field(default=None, description="required for registers; coils/discrete are bool")
    word_order: Order = Field(default="big", description="big: most significant word first (pymodbus word_order)")
    byte_order: Order = Field(default="big", description="big: most significant byte first within each word")
    device_id: int | None = Field(default=None, ge=0, le=255, description="default: the driver's device_id")

    @model_validator(mode="before")
    @classmethod
    def _bits_are_bool(cls, data: object) -> object:
        if isinstance(data, dict) and data.get("table") in BIT_TABLES and data.get("type") is None:
            return {**data, "type": "bool"}
        return data

    @model_validator(mode="after")
    def _consistent(self) -> ModbusAddress:
        if self.type is None:
            raise ValueError(f"a {self.table} register needs a 'type' (one of {', '.join(DATATYPES)})")
        if self.table in BIT_TABLES and self.type != "bool":
            raise ValueError(f"{self.table} holds single bits: type must be 'bool', not {self.type!r}")
        if self.table in REGISTER_TABLES and self.type == "bool":
            raise ValueError(f"type 'bool' is for coil/discrete tables; a {self.table} register needs a numeric type")
        if self.end > LAST_ADDRESS:
            raise ValueError(
                f"{self.type} at address {self.address} needs {self.width} registers and runs past {LAST_ADDRESS}"
            )
        return self

    @property
    def width(self) -> int:
        """Registers (or bits) the value occupies."""
        return WIDTH[self.type or "bool"]

    @property
    def end(self) -> int:
        """Last address occupied (inclusive)."""
        return self.address + self.width - 1

    @property
    def is_bits(self) -> bool:
        return self.table in BIT_TABLES

    def describe(self) -> str:
        return f"{self.table}[{self.address}..{self.end}] {self.type}"


# ---------------------------------------------------------------- value codec


def _swap_bytes(registers: Iterable[int]) -> list[int]:
    """Exchange the two bytes of every 16-bit register (pymodbus converts words only)."""
    return [((r & 0xFF) << 8) | (r >> 8) for r in registers]


def decode(registers: Sequence[int], addr: ModbusAddress) -> float:
    """Registers as received -> the tag's raw value as a float (NaN stays NaN)."""
    regs = list(registers)
    if addr.byte_order == "little":
        regs = _swap_bytes(regs)
    value = ModbusBaseClient.convert_from_registers(regs, DATATYPES[addr.type or ""], word_order=addr.word_order)
    return float(value)  # type: ignore[arg-type]


class EncodeError(ValueError):
    """A value that cannot be represented in the tag's data type."""


def to_number(value: float, addr: ModbusAddress) -> int | float:
    """A finite raw value as the tag's type holds it: integers rounded to nearest and
    range-checked, floats checked for overflow. EncodeError if it cannot be represented."""
    if not math.isfinite(value):
        raise EncodeError(f"refusing to write non-finite value {value!r}")
    kind = addr.type or ""
    if kind in INT_RANGE:
        number = int(round(value))
        lo, hi = INT_RANGE[kind]
        if not lo <= number <= hi:
            raise EncodeError(f"{value:g} does not fit {kind} [{lo}, {hi}]")
        return number
    if kind == "float32" and abs(value) > FLOAT_MAX["float32"]:
        raise EncodeError(f"{value:g} overflows float32")
    return float(value)


def value_check(addr: ModbusAddress) -> Callable[[float], int | float | bool]:
    """One output tag's check and conversion of a value to write, made once per tag: ``encode_bit``
    for a coil, else ``to_number``, with a float tag's usual case (finite and in range) settled
    by one comparison. A write checks every output every sample; this keeps the tag's type out
    of that loop. Raises EncodeError (or TypeError / ValueError for a value that is no number)."""
    if addr.is_bits:
        return encode_bit
    limit = FLOAT_MAX.get(addr.type or "")
    if limit is None:  # an integer type: rounded and range-checked by to_number
        return lambda value: to_number(float(value), addr)

    def check(value: float) -> float:
        number = float(value)
        if -limit <= number <= limit:  # False for NaN and the infinities
            return number
        return to_number(number, addr)  # raises the reason

    return check


def _to_registers(numbers: list[int | float], addr: ModbusAddress) -> list[int]:
    """Checked numbers of one type and layout -> registers, in one pymodbus call."""
    regs = ModbusBaseClient.convert_to_registers(numbers, DATATYPES[addr.type or ""], word_order=addr.word_order)
    return _swap_bytes(regs) if addr.byte_order == "little" else regs


def encode(value: float, addr: ModbusAddress) -> list[int]:
    """A finite raw value -> registers to send (see ``to_number``)."""
    return _to_registers([to_number(value, addr)], addr)


def encode_bit(value: float) -> bool:
    """A coil value: 0 or 1 after rounding; anything else is a configuration/scaling mistake."""
    if not math.isfinite(value):
        raise EncodeError(f"refusing to write non-finite value {value!r}")
    rounded = round(value)
    if rounded not in (0, 1):
        raise EncodeError(f"a coil takes 0 or 1, got {value:g}")
    return bool(rounded)


# ---------------------------------------------------------------- request planning


@dataclass(frozen=True)
class Slot:
    """One tag inside a request: its name, offset from the request start, width, address."""

    name: str
    offset: int
    addr: ModbusAddress


@dataclass(frozen=True)
class Block:
    """One Modbus request: a table range on one device and the tags it carries."""

    device_id: int
    table: str
    start: int
    count: int
    slots: tuple[Slot, ...]

    @property
    def is_bits(self) -> bool:
        return self.table in BIT_TABLES

    @property
    def has_gaps(self) -> bool:
        covered = sum(s.addr.width for s in self.slots)
        return covered < self.count

    def describe(self) -> str:
        return f"device {self.device_id} {self.table}[{self.start}..{self.start + self.count - 1}]"

    @cached_property
    def names(self) -> tuple[str, ...]:
        """The tags it carries, in address order."""
        return tuple(slot.name for slot in self.slots)

    @cached_property
    def runs(self) -> tuple[tuple[Slot, ...], ...]:
        """The slots as runs of back-to-back tags of one type, word and byte order: each run
        is converted by one pymodbus call (it converts a list of values at once)."""
        runs: list[list[Slot]] = []
        for slot in self.slots:
            if runs:
                prev = runs[-1][-1]
                a, b = prev.addr, slot.addr
                same = (a.type, a.word_order, a.byte_order) == (b.type, b.word_order, b.byte_order)
                if same and slot.offset == prev.offset + a.width:
                    runs[-1].append(slot)
                    continue
            runs.append([slot])
        return tuple(tuple(run) for run in runs)


def _group(
    items: Iterable[tuple[str, ModbusAddress]], default_device: int
) -> dict[tuple[int, str], list[tuple[str, ModbusAddress]]]:
    groups: dict[tuple[int, str], list[tuple[str, ModbusAddress]]] = {}
    for name, addr in items:
        device = default_device if addr.device_id is None else addr.device_id
        groups.setdefault((device, addr.table), []).append((name, addr))
    for members in groups.values():
        members.sort(key=lambda item: item[1].address)
    return groups


def _merge(device: int, table: str, members: list[tuple[str, ModbusAddress]], max_gap: int, limit: int) -> list[Block]:
    blocks: list[Block] = []
    current: list[tuple[str, ModbusAddress]] = []
    start = end = 0
    for name, addr in members:
        if current and addr.address - end - 1 <= max_gap and addr.end - start + 1 <= limit:
            current.append((name, addr))
            end = max(end, addr.end)
            continue
        if current:
            blocks.append(_block(device, table, start, end, current))
        current, start, end = [(name, addr)], addr.address, addr.end
    if current:
        blocks.append(_block(device, table, start, end, current))
    return blocks


def _block(device: int, table: str, start: int, end: int, members: list[tuple[str, ModbusAddress]]) -> Block:
    slots = tuple(Slot(name, addr.address - start, addr) for name, addr in members)
    return Block(device, table, start, end - start + 1, slots)


def plan_reads(items: Iterable[tuple[str, ModbusAddress]], default_device: int, max_gap: int) -> list[Block]:
    """Read requests covering every tag, merged across gaps of at most ``max_gap``."""
    blocks: list[Block] = []
    for (device, table), members in sorted(_group(items, default_device).items()):
        limit = MAX_READ_BITS if table in BIT_TABLES else MAX_READ_REGISTERS
        blocks.extend(_merge(device, table, members, max_gap, limit))
    return blocks


def plan_writes(items: Iterable[tuple[str, ModbusAddress]], default_device: int) -> list[Block]:
    """Write requests: only strictly contiguous tags share a request."""
    blocks: list[Block] = []
    for (device, table), members in sorted(_group(items, default_device).items()):
        limit = MAX_WRITE_BITS if table in BIT_TABLES else MAX_WRITE_REGISTERS
        blocks.extend(_merge(device, table, members, 0, limit))
    return blocks


def split_at_gaps(block: Block) -> list[Block]:
    """The same tags as gap-free requests (for devices that refuse reads of unmapped registers)."""
    members = [(s.name, s.addr) for s in block.slots]
    return _merge(block.device_id, block.table, members, 0, block.count)


def check_layout(items: Sequence[tuple[str, ModbusAddress, bool]], default_device: int) -> None:
    """Config-time checks across tags: writes only to writable tables, no two tags share a register.

    Raises TagError (a ValueError) naming the tags involved; each problem belongs to the
    later tag (the one to move).
    """
    problems: list[tuple[str, str]] = []
    for name, addr, writable in items:
        if writable and addr.table not in WRITABLE_TABLES:
            problems.append(
                (name, f"tag {name!r} is writable but {addr.table} is a read-only table (write to holding or coil)")
            )
    groups = _group(((n, a) for n, a, _ in items), default_device)
    for (device, table), members in sorted(groups.items()):
        reach_name, reach_end = None, -1
        for name, addr in members:
            if addr.address <= reach_end:
                problems.append(
                    (
                        name,
                        f"tags {reach_name!r} and {name!r} overlap on device {device} {table} "
                        f"(address {addr.address} is already used by {reach_name!r})",
                    )
                )
            if addr.end > reach_end:
                reach_name, reach_end = name, addr.end
    if problems:
        (tag, message), *more = problems
        raise TagError(tag, message, more=more)


# ---------------------------------------------------------------- block codec


def decode_block(block: Block, data: Sequence[int] | Sequence[bool]) -> list[float]:
    """The raw value of every tag of a read block, in ``block.names`` order, from the
    registers or bits received."""
    if block.is_bits:
        return [1.0 if data[slot.offset] else 0.0 for slot in block.slots]
    out: list[float] = []
    for run in block.runs:
        first = run[0]
        regs: Sequence[int] = data[first.offset : first.offset + first.addr.width * len(run)]
        if first.addr.byte_order == "little":
            regs = _swap_bytes(regs)
        values = ModbusBaseClient.convert_from_registers(
            regs, DATATYPES[first.addr.type or ""], word_order=first.addr.word_order
        )
        numbers = cast("list[float]", values if isinstance(values, list) else [values])  # one value comes bare
        # floats come out of pymodbus (struct.unpack) as floats already; integers are made floats
        out += numbers if first.addr.type in FLOAT_TYPES else map(float, numbers)
    return out


def encode_block(block: Block, numbers: Mapping[str, int | float | bool]) -> list[int] | list[bool]:
    """The payload of a write block from its tags' checked values (``to_number`` / ``encode_bit``)."""
    if block.is_bits:
        return [bool(numbers[name]) for name in block.names]
    payload: list[int] = []
    for run in block.runs:
        payload += _to_registers([numbers[slot.name] for slot in run], run[0].addr)
    return payload
