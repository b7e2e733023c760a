"""nxt-server, the protocol of nxt-python's socket backend, and its server side.

A client sends 0x98 and gets the brick's link type as ASCII (``usb`` or
``bluetooth``, no framing); then raw telegrams flow unframed in both
directions, and 0x99 says goodbye. A TCP stream may coalesce telegrams, so
they are split by their length from the command table (``request_length``);
each reply goes out in one ``sendall`` (nxt-python reads a reply with one
``recv``). The client is the ``tcp:`` link (link/tcp.py); the server serves the
simulator's TCP endpoint and ``nxtfleet gateway``. Not a link: it is how a stream of
this protocol is cut into telegrams, like framing.py for Bluetooth.
"""

from __future__ import annotations

import socket
from collections.abc import Callable

from .codec import request_length
from .spec import MAX_TELEGRAM, TELEGRAM_LIMITS

HELLO, BYE = 0x98, 0x99
POLL = 0.05  # s between checks of ``keep_going`` while a client is quiet

Transact = Callable[[bytes], "bytes | None"]  # a telegram -> its reply (None: no reply)


def consume(buf: bytearray, transact: Transact, link_type: Callable[[], str],
            send: Callable[[bytes], object]) -> bool:
    """Handle every whole telegram at the start of ``buf`` (removed from it).

    False when the client said goodbye. An incomplete telegram stays in ``buf``
    until more bytes arrive.
    """
    while buf:
        if buf[0] == HELLO:
            send(link_type().encode("ascii"))
            del buf[:1]
            continue
        if buf[0] == BYE:
            return False
        size = request_length(bytes(buf), TELEGRAM_LIMITS.get(link_type(), MAX_TELEGRAM))
        if size is None:
            return True
        telegram = bytes(buf[:size])
        del buf[:size]
        reply = transact(telegram)
        if reply is not None:
            send(reply)
    return True


def serve_client(conn: socket.socket, transact: Transact, link_type: Callable[[], str],
                 keep_going: Callable[[], bool] = lambda: True) -> None:
    """Serve one connected client until it says goodbye, hangs up or ``keep_going()`` is False.

    Exceptions of ``transact`` and socket errors propagate; closing ``conn`` is the
    caller's business.
    """
    buf = bytearray()
    conn.settimeout(POLL)
    while keep_going():
        try:
            data = conn.recv(4096)
        except TimeoutError:
            continue
        if not data:
            return
        buf += data
        if not consume(buf, transact, link_type, conn.sendall):
            return
