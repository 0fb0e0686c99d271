"""Register-map building blocks shared by the Modbus drivers and the Modbus cell simulator.

A map entry says where a signal lives (which of the four Modbus tables, which address, which bit
of a register), which way round it is wired (active low) and how a number is packed (type, word
order). The drivers read and write through these models and the simulator serves the same models,
so driver and simulator agree by construction and a test can swap in a non-default map.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Table = Literal["coil", "discrete_input", "holding_register", "input_register"]
RegisterTable = Literal["holding_register", "input_register"]
WordOrder = Literal["big", "little"]
NumberType = Literal["uint16", "int16", "uint32", "int32", "float32"]

BIT_TABLES: frozenset[str] = frozenset({"coil", "discrete_input"})
WRITABLE_TABLES: frozenset[str] = frozenset({"coil", "holding_register"})

# the most one request may carry (Modbus application protocol spec, 6.1 to 6.4 and 6.12)
MAX_READ: Mapping[str, int] = {"coil": 2000, "discrete_input": 2000, "holding_register": 125, "input_register": 125}
MAX_WRITE_REGISTERS = 123
MAX_WRITE_COILS = 1968

_STRUCT: Mapping[str, str] = {"uint16": "H", "int16": "h", "uint32": "I", "int32": "i", "float32": "f"}

EXCEPTION_NAMES: Mapping[int, str] = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "server device failure",
    5: "acknowledge",
    6: "server device busy",
    8: "memory parity error",
    10: "gateway path unavailable",
    11: "gateway target device failed to respond",
}


class MapModel(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Signal(MapModel):
    """One on/off signal: a coil, a discrete input, or one bit (or the whole) of a register."""

    table: Table = "discrete_input"
    address: int = Field(ge=0, le=65535)  # 0-based protocol address (PLC manuals often count from 1)
    bit: int | None = Field(None, ge=0, le=15)  # register tables only; None: the whole register, non-zero = on
    active_low: bool = False  # wired so that 0 means on (normally-closed contact read as "broken")

    @model_validator(mode="after")
    def _bit_in_registers_only(self) -> "Signal":
        if self.bit is not None and self.table in BIT_TABLES:
            raise ValueError(f"bit applies to register tables only; a {self.table} is a single bit already")
        return self

    def decode(self, raw: bool | int) -> bool:
        """The signal's meaning from the raw coil/input bit or register value."""
        if self.table in BIT_TABLES:
            level = bool(raw)
        elif self.bit is None:
            level = int(raw) != 0
        else:
            level = bool((int(raw) >> self.bit) & 1)
        return level != self.active_low

    def level(self, on: bool) -> bool:
        """The raw level that means ``on`` on this wire."""
        return bool(on) != self.active_low


class Output(Signal):
    """A signal cellctl writes: a coil, or a whole holding register written 1/0."""

    table: Literal["coil", "holding_register"] = "coil"

    @model_validator(mode="after")
    def _whole_register(self) -> "Output":
        if self.bit is not None:
            raise ValueError("an output must be a coil or a whole holding register (bit writes would race the PLC)")
        return self

    def raw(self, on: bool) -> bool | int:
        level = self.level(on)
        return level if self.table == "coil" else int(level)


class Number(MapModel):
    """A number in one or two registers."""

    table: RegisterTable = "holding_register"
    address: int = Field(ge=0, le=65535)
    type: NumberType = "uint16"

    @property
    def width(self) -> int:
        return 2 if self.type in ("uint32", "int32", "float32") else 1

    @model_validator(mode="after")
    def _fits(self) -> "Number":
        if self.address + self.width - 1 > 65535:
            raise ValueError("the value runs past register 65535")
        return self


def to_registers(value: float, type_: NumberType, word_order: WordOrder) -> list[int]:
    """Big-endian bytes within each register (Modbus); ``word_order`` says which register comes first."""
    fmt = _STRUCT[type_]
    if fmt in "HhIi":
        value = int(round(value))
    try:
        data = struct.pack(">" + fmt, value)
    except struct.error as exc:
        raise ValueError(f"{value!r} does not fit a {type_}: {exc}") from None
    regs = [int.from_bytes(data[i : i + 2], "big") for i in range(0, len(data), 2)]
    return regs[::-1] if word_order == "little" else regs


def from_registers(regs: Sequence[int], type_: NumberType, word_order: WordOrder) -> float | int:
    regs = list(regs)
    if word_order == "little":
        regs = regs[::-1]
    data = b"".join(int(r & 0xFFFF).to_bytes(2, "big") for r in regs)
    (value,) = struct.unpack(">" + _STRUCT[type_], data)
    return value


@dataclass(frozen=True)
class Span:
    """One read request: ``count`` consecutive addresses of one table."""

    table: str
    address: int
    count: int


def plan_reads(items: Iterable[tuple[str, int, int]], max_gap: int = 8) -> list[Span]:
    """Cover (table, address, width) items with as few reads as the per-request limits allow.

    Addresses up to ``max_gap`` apart share a read: one round trip is worth more than a few
    unused addresses, and PLCs answer gaps in a mapped area."""
    by_table: dict[str, list[tuple[int, int]]] = {}
    for table, address, width in items:
        by_table.setdefault(table, []).append((address, address + width))
    spans: list[Span] = []
    for table in sorted(by_table):
        limit = MAX_READ[table]
        start = end = None
        for lo, hi in sorted(by_table[table]):
            if start is None:
                start, end = lo, hi
            elif lo <= end + max_gap and max(end, hi) - start <= limit:
                end = max(end, hi)
            else:
                spans.append(Span(table, start, end - start))
                start, end = lo, hi
        if start is not None:
            spans.append(Span(table, start, end - start))
    return spans


class Image:
    """What a set of reads returned, addressable by table and address."""

    def __init__(self) -> None:
        self._values: dict[tuple[str, int], bool | int] = {}

    def put(self, span: Span, values: Sequence[bool | int]) -> None:
        for i in range(span.count):
            self._values[(span.table, span.address + i)] = values[i]

    def raw(self, table: str, address: int) -> bool | int:
        return self._values[(table, address)]

    def signal(self, s: Signal) -> bool:
        return s.decode(self.raw(s.table, s.address))

    def number(self, n: Number, word_order: WordOrder) -> float | int:
        regs = [int(self.raw(n.table, n.address + i)) for i in range(n.width)]
        return from_registers(regs, n.type, word_order)


def register_runs(writes: Mapping[int, int], limit: int = MAX_WRITE_REGISTERS) -> list[tuple[int, list[int]]]:
    """Group {address: value} into runs of consecutive addresses, each small enough for one write."""
    runs: list[tuple[int, list[int]]] = []
    for address in sorted(writes):
        if runs and runs[-1][0] + len(runs[-1][1]) == address and len(runs[-1][1]) < limit:
            runs[-1][1].append(writes[address])
        else:
            runs.append((address, [writes[address]]))
    return runs


def _cells(item: Signal | Number) -> Iterable[tuple[str, int, int]]:
    width = item.width if isinstance(item, Number) else 1
    bit = item.bit if isinstance(item, Signal) else None
    for a in range(item.address, item.address + width):
        if item.table in BIT_TABLES:
            yield (item.table, a, 0)
        elif bit is None:
            yield from ((item.table, a, b) for b in range(16))
        else:
            yield (item.table, a, bit)


def check_distinct(named: Mapping[str, Signal | Number], what: str) -> None:
    """Refuse a map where two entries claim the same place, a copy-paste slip that is easy to make."""
    seen: dict[tuple[str, int, int], str] = {}
    for name, item in named.items():
        for cell in _cells(item):
            if cell in seen:
                raise ValueError(f"{what}: {name} and {seen[cell]} both use {cell[0]} {cell[1]}")
            seen[cell] = name
