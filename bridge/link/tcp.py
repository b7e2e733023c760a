"""``tcp:HOST:PORT``: the nxt-server protocol of nxt-python's socket backend.

On connect the client sends 0x98 and the server answers the brick's link
type (``usb`` or ``bluetooth``); then raw telegrams flow without framing, and
0x99 says goodbye. Replies are read by their length from the command table
(for READ, READ IO MAP and POLL COMMAND from what the request asked for), so
several replies arriving in one segment are never confused.
"""

from __future__ import annotations

import contextlib
import socket
import time

from ..protocol import Status, expected_reply_length
from ..protocol.codec import command
from ..protocol.nxtserver import BYE, HELLO
from .base import DEFAULT_TIMEOUT, LinkLost, LinkTimeout, LinkURLError
from .stream import SocketLink, reply_length

POLL_COMMAND, REFUSED = command("poll_command").opcode, Status.UNDEFINED_ERROR  # no data
UNKNOWN_GRACE = 0.02  # s to collect a reply whose length the table does not know


def split_host_port(url: str, target: str, listen: bool = False) -> tuple[str, int]:
    """(host, port) of HOST:PORT; port 0 (any free one) only for a server's ``listen``."""
    host, sep, port = target.rpartition(":")
    if not sep or not host or not port.isdigit() or not int(not listen) <= int(port) < 65536:
        raise LinkURLError(f"{url}: expected HOST:PORT, e.g. 127.0.0.1:2727")
    return host.strip("[]"), int(port)


class TcpLink(SocketLink):
    scheme = "tcp"

    def __init__(self, url: str, target: str, timeout: float = DEFAULT_TIMEOUT) -> None:
        host, port = split_host_port(url, target)
        try:
            sock = socket.create_connection((host, port), timeout=timeout)
        except OSError as e:
            raise LinkLost(f"{url}: cannot connect: {e}") from e
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        super().__init__(url, sock, timeout)
        self._write(bytes((HELLO,)))
        answer = self._read_some(16, timeout)
        if not answer:
            raise LinkLost(f"{url}: server did not answer the 0x98 greeting")
        kind = answer.decode("ascii", "replace")
        self.type = "bluetooth" if "bluetooth" in kind else "usb"
        self._asked: tuple[int, int | None] = (-1, None)  # opcode sent last, its reply size

    def send(self, telegram: bytes) -> None:
        self._asked = (telegram[1], expected_reply_length(telegram, self.type))
        self._write(telegram)

    def recv(self, timeout: float) -> bytes:
        deadline = time.monotonic() + timeout
        head = self._read_exact(3, deadline)
        size = reply_length(head)
        opcode, expected = self._asked
        if size not in (None, 3) and head[1] == opcode and expected is not None \
                and not (head[1] == POLL_COMMAND and head[2] == REFUSED):
            size = expected  # READ, READ IO MAP, POLL COMMAND: the bytes asked for, any status
        if size is None:  # unknown opcode: take what arrives in a short grace period
            rest = self._read_some(64, min(UNKNOWN_GRACE, max(0.0, deadline - time.monotonic())))
            return head + rest
        return head + self._read_exact(size - 3, deadline)

    def close(self) -> None:
        if not self.closed:
            with contextlib.suppress(OSError):
                self.sock.sendall(bytes((BYE,)))
        super().close()


__all__ = ["LinkTimeout", "TcpLink"]
