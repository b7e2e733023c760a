"""Field types of the command table: how one named field goes on the wire.

A field turns a user's value into its wire value (``coerce``, which checks the
spec's range and raises ``ValueError`` with the allowed range), packs and
unpacks wire values, and turns a wire value back into what a caller sees
(``present``). Wire values are ints or bytes; nothing here knows any command.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import Any

from .enums import lookup, names

REQUIRED: Any = object()


@dataclass(frozen=True)
class Field:
    name: str
    size: int
    default: Any = field(default=REQUIRED, kw_only=True)
    hidden: bool = field(default=False, kw_only=True)  # derived: not shown to callers

    def coerce(self, value: Any) -> Any:
        raise NotImplementedError

    def present(self, wire: Any) -> Any:
        return wire

    def pack(self, wire: Any) -> bytes:
        raise NotImplementedError

    def unpack(self, data: bytes, offset: int, ctx: dict[str, Any]) -> tuple[Any, int]:
        raise NotImplementedError

    def describe(self) -> str:
        return ""


@dataclass(frozen=True)
class Int(Field):
    """A little-endian integer (``fmt`` as in struct), range-checked on requests."""

    fmt: str = "B"
    lo: int | None = None
    hi: int | None = None
    enum: type[IntEnum] | type[IntFlag] | None = None
    aliases: tuple[tuple[str, int], ...] = ()  # extra names, e.g. ports "A", "S1"
    open_enum: bool = False  # any number in lo..hi, not only the enum's members

    def __post_init__(self) -> None:
        bits = struct.calcsize(self.fmt) * 8
        signed = self.fmt.islower()
        object.__setattr__(self, "_struct", struct.Struct("<" + self.fmt))
        if self.lo is None:
            object.__setattr__(self, "lo", -(1 << (bits - 1)) if signed else 0)
        if self.hi is None:
            object.__setattr__(self, "hi", (1 << (bits - 1)) - 1 if signed else (1 << bits) - 1)

    def _name_value(self, text: str) -> int:
        for alias, number in self.aliases:
            if text.strip().upper() == alias:
                return number
        if self.enum is not None:
            if issubclass(self.enum, IntFlag) and "|" in text:
                return self._flags(text.split("|"))
            try:
                return lookup(self.enum, text)
            except KeyError:
                pass
        raise ValueError(f"unknown name {text!r}; {self.describe()}")

    def _flags(self, items: list[Any]) -> int:
        value = 0
        for item in items:
            value |= self._name_value(item) if isinstance(item, str) else self._number(item)
        return value

    def _number(self, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ValueError(f"expected an integer, got {value!r}; {self.describe()}")
        return int(value)

    def coerce(self, value: Any) -> int:
        if isinstance(value, str):
            number = self._name_value(value)
        elif isinstance(value, list | tuple) and self.enum is not None and issubclass(
            self.enum, IntFlag
        ):
            number = self._flags(list(value))
        else:
            number = self._number(value)
        if not self.allows(number):
            raise ValueError(f"{number} is out of range; {self.describe()}")
        return number

    def present(self, wire: int) -> int:
        """An enumerated field's member (an int still: JSON shows the number), else the number
        (a value outside the enum, e.g. a sensor mode with its slope bits)."""
        if self.enum is None:
            return wire
        if issubclass(self.enum, IntFlag) or wire in self.enum._value2member_map_:
            return self.enum(wire)
        return wire

    def allows(self, number: int) -> bool:
        if any(number == alias for _, alias in self.aliases):
            return True
        if self.enum is not None and issubclass(self.enum, IntFlag):
            return number & ~sum(self.enum) == 0
        if self.enum is not None and not self.open_enum:
            return number in self.enum._value2member_map_
        return self.lo <= number <= self.hi

    def describe(self) -> str:
        parts = [] if self.enum and not self.open_enum else [f"allowed {self.lo}..{self.hi}"]
        if self.enum is not None:
            kind = "flags" if issubclass(self.enum, IntFlag) else "names"
            parts.append(f"{kind}: {', '.join(names(self.enum))}")
        if self.aliases:
            parts.append("or " + ", ".join(a for a, _ in self.aliases))
        return "; ".join(parts)

    def pack(self, wire: int) -> bytes:
        return self._struct.pack(wire)

    def unpack(self, data: bytes, offset: int, ctx: dict[str, Any]) -> tuple[int, int]:
        return self._struct.unpack_from(data, offset)[0], offset + self.size


def uint(name: str, size: int = 1, lo: int | None = None, hi: int | None = None, **kw: Any) -> Int:
    return Int(name, size, fmt={1: "B", 2: "H", 4: "I"}[size], lo=lo, hi=hi, **kw)


def sint(name: str, size: int = 1, lo: int | None = None, hi: int | None = None, **kw: Any) -> Int:
    return Int(name, size, fmt={1: "b", 2: "h", 4: "i"}[size], lo=lo, hi=hi, **kw)


@dataclass(frozen=True)
class Bool(Int):
    """A UBYTE boolean: requests take true/false (or 0/1), replies give bool."""

    def coerce(self, value: Any) -> int:
        if isinstance(value, bool):
            return int(value)
        if value in (0, 1):
            return int(value)
        raise ValueError(f"expected true or false, got {value!r}")

    def present(self, wire: int) -> bool:
        return wire != 0

    def describe(self) -> str:
        return "allowed true or false"


def boolean(name: str, **kw: Any) -> Bool:
    return Bool(name, 1, fmt="B", **kw)


@dataclass(frozen=True)
class Name(Field):
    """An ASCIIZ string in a fixed, NUL-padded field (file names: 15.3 + NUL)."""

    filename: bool = True

    def coerce(self, value: Any) -> bytes:
        if not isinstance(value, str):
            raise ValueError(f"expected a string, got {value!r}")
        try:
            raw = value.encode("ascii")
        except UnicodeEncodeError:
            raise ValueError(f"{value!r} is not ASCII") from None
        if b"\0" in raw or len(raw) > self.size - 1:
            raise ValueError(f"{value!r} is longer than {self.size - 1} characters or has a NUL")
        if self.filename:
            stem, dot, ext = value.rpartition(".")
            if not dot:
                stem, ext = value, ""
            if not value or len(stem) > 15 or len(ext) > 3:
                raise ValueError(f"{value!r} is not a 15.3 file name")
        return raw

    def present(self, wire: bytes) -> str:
        return wire.split(b"\0", 1)[0].decode("latin-1")

    def pack(self, wire: bytes) -> bytes:
        return wire[: self.size].ljust(self.size, b"\0")

    def unpack(self, data: bytes, offset: int, ctx: dict[str, Any]) -> tuple[bytes, int]:
        return bytes(data[offset : offset + self.size]), offset + self.size

    def describe(self) -> str:
        return "a 15.3 ASCII file name" if self.filename else f"at most {self.size - 1} characters"


@dataclass(frozen=True)
class Address(Field):
    """A Bluetooth address: 6 bytes plus one unused, shown as 00:16:53:AA:BB:CC."""

    def present(self, wire: bytes) -> str:
        return ":".join(f"{b:02X}" for b in wire[:6])

    def coerce(self, value: Any) -> bytes:
        text = str(value).replace(":", "").replace("-", "")
        try:
            raw = bytes.fromhex(text)
        except ValueError:
            raise ValueError(f"{value!r} is not a Bluetooth address") from None
        if len(raw) != 6:
            raise ValueError(f"{value!r} is not a Bluetooth address")
        return raw + b"\0"

    def pack(self, wire: bytes) -> bytes:
        return wire[: self.size].ljust(self.size, b"\0")

    def unpack(self, data: bytes, offset: int, ctx: dict[str, Any]) -> tuple[bytes, int]:
        return bytes(data[offset : offset + self.size]), offset + self.size


@dataclass(frozen=True)
class Length(Int):
    """The count of a Data field (1 or 2 bytes); computed on encode, hidden unless
    ``hidden=False``."""

    of: str = ""


def length(name: str, of: str, hidden: bool = True, size: int = 1) -> Length:
    return Length(name, size, fmt={1: "B", 2: "H"}[size], of=of, hidden=hidden, default=None)


@dataclass(frozen=True)
class Data(Field):
    """Bytes whose count is in a Length field, or that run to the end of the telegram.

    ``size`` is the most bytes a request may carry (on the largest link); ``pad``
    makes the field fixed width (replies: LS data 16, messages 59). ``nul`` means
    the wire form ends in a NUL that callers neither give nor see (mailbox
    messages). ``rest`` means the field is whatever follows, to the end of the
    telegram (WRITE's data; READ's reply, whose width the request chose); with a
    ``length`` too, only that many of those bytes are shown.
    """

    length: str = ""
    pad: int = 0
    nul: bool = False
    rest: bool = False

    def coerce(self, value: Any) -> bytes:
        if isinstance(value, str):
            value = value.encode("utf-8")
        if not isinstance(value, bytes | bytearray):
            raise ValueError(f"expected bytes or text, got {value!r}")
        raw = bytes(value) + (b"\0" if self.nul else b"")
        if len(raw) > self.size or (self.nul and len(raw) < 1):
            most = self.size - (1 if self.nul else 0)
            raise ValueError(f"{len(value)} bytes is too long; at most {most}")
        return raw

    def present(self, wire: bytes) -> bytes:
        if self.nul and wire.endswith(b"\0"):
            return wire[:-1]
        return wire

    def pack(self, wire: bytes) -> bytes:
        return wire.ljust(self.pad, b"\0") if self.pad else wire

    def unpack(self, data: bytes, offset: int, ctx: dict[str, Any]) -> tuple[bytes, int]:
        if self.rest:
            tail = bytes(data[offset:])
            return (tail[: ctx[self.length]] if self.length else tail), max(offset, len(data))
        count = ctx.get(self.length, 0)
        width = self.pad or count
        return bytes(data[offset : offset + min(count, width)]), offset + width

    @property
    def width(self) -> int:
        """Bytes the field always takes: its pad, 0 to the end of a telegram, else its size."""
        return 0 if self.rest else self.pad or self.size

    def describe(self) -> str:
        return f"at most {self.size - (1 if self.nul else 0)} bytes"


@dataclass(frozen=True)
class Const(Field):
    """Fixed bytes the spec prescribes (BOOT's "Let's dance: SAMBA"); never given by callers."""

    value: bytes = b""
    hidden: bool = field(default=True, kw_only=True)

    def pack(self, wire: Any) -> bytes:
        return self.value.ljust(self.size, b"\0")

    def unpack(self, data: bytes, offset: int, ctx: dict[str, Any]) -> tuple[bytes, int]:
        return bytes(data[offset : offset + self.size]), offset + self.size
