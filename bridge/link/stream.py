"""Links over byte streams: Bluetooth framing (serial, RFCOMM) and raw TCP."""

from __future__ import annotations

import socket
import struct
import time
from abc import abstractmethod

from ..protocol.codec import lookup_opcode
from ..protocol.framing import frame
from ..protocol.spec import MAX_TELEGRAM, REPLY
from .base import Link, LinkLost, LinkTimeout


class StreamLink(Link):
    """A link whose transport reads some bytes at a time."""

    @abstractmethod
    def _write(self, data: bytes) -> None: ...

    @abstractmethod
    def _read_some(self, limit: int, timeout: float) -> bytes:
        """Up to ``limit`` bytes; b"" on timeout; LinkLost at end of stream."""

    def _read_exact(self, count: int, deadline: float) -> bytes:
        data = bytearray()
        while len(data) < count:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise LinkTimeout(f"{self.url}: reply incomplete after {self.timeout:g} s "
                                  f"({len(data)} of {count} bytes)")
            data += self._read_some(count - len(data), remaining)
        return bytes(data)


class FramedLink(StreamLink):
    """Bluetooth framing: two bytes of little-endian length before each telegram."""

    type = "bluetooth"

    def send(self, telegram: bytes) -> None:
        self._write(frame(telegram))  # one write: prefix and telegram together

    def recv(self, timeout: float) -> bytes:
        deadline = time.monotonic() + timeout
        (size,) = struct.unpack("<H", self._read_exact(2, deadline))
        if not 0 < size <= 2 * MAX_TELEGRAM:
            raise LinkLost(f"{self.url}: bad length prefix {size}: stream out of step")
        return self._read_exact(size, deadline)


class SocketLink(StreamLink):
    """A connected socket as transport."""

    def __init__(self, url: str, sock: socket.socket, timeout: float) -> None:
        super().__init__(url, timeout)
        self.sock = sock

    def _write(self, data: bytes) -> None:
        try:
            self.sock.sendall(data)
        except OSError as e:
            raise LinkLost(f"{self.url}: {e}") from e

    def _read_some(self, limit: int, timeout: float) -> bytes:
        self.sock.settimeout(timeout)
        try:
            data = self.sock.recv(limit)
        except TimeoutError:
            return b""
        except OSError as e:
            raise LinkLost(f"{self.url}: {e}") from e
        if not data:
            raise LinkLost(f"{self.url}: connection closed by the other end")
        return data

    def close(self) -> None:
        super().close()
        self.sock.close()


def reply_length(head: bytes) -> int | None:
    """Length of the reply whose first three bytes are ``head`` (None: unknown opcode)."""
    if head[0] != REPLY:
        return None
    for type_byte in (0x00, 0x01):
        cmd = lookup_opcode(type_byte, head[1])
        if cmd is not None:
            return 3 if head[2] and head[2] in cmd.short_error else cmd.reply_size
    return None
