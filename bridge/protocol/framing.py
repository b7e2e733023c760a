"""Bluetooth framing: a two-byte little-endian length before every telegram."""

from __future__ import annotations

import struct

from .spec import MAX_TELEGRAM
from .status import ProtocolError

_LEN = struct.Struct("<H")


def frame(telegram: bytes) -> bytes:
    return _LEN.pack(len(telegram)) + telegram


class Deframer:
    """Split a byte stream into telegrams by their length prefix."""

    def __init__(self, limit: int = 2 * MAX_TELEGRAM) -> None:
        self._buf = bytearray()
        self.limit = limit

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        out = []
        while len(self._buf) >= 2:
            (size,) = _LEN.unpack_from(self._buf)
            if size == 0 or size > self.limit:
                if out:
                    break  # hand over the good telegrams first; the next feed reports this
                bad = bytes(self._buf[:2])
                del self._buf[:2]
                raise ProtocolError(f"bad Bluetooth length prefix {bad.hex()} ({size} bytes)")
            if len(self._buf) < 2 + size:
                break
            out.append(bytes(self._buf[2 : 2 + size]))
            del self._buf[: 2 + size]
        return out

    def pending(self) -> int:
        return len(self._buf)
