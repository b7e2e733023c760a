"""``bt:AA:BB:CC:DD:EE:FF``: an RFCOMM socket from the standard library (Linux).

The brick listens on RFCOMM channel 1. Pair it first (``bluetoothctl``); no
PyBluez is needed.
"""

from __future__ import annotations

import re
import socket

from .base import DEFAULT_TIMEOUT, LinkLost, LinkURLError
from .stream import FramedLink, SocketLink

ADDRESS = re.compile(r"^([0-9A-Fa-f]{2}:){5}[0-9A-Fa-f]{2}$")


class BluetoothLink(SocketLink, FramedLink):
    scheme = "bt"

    def __init__(self, url: str, target: str, timeout: float = DEFAULT_TIMEOUT,
                 channel: int = 1) -> None:
        if not ADDRESS.match(target):
            raise LinkURLError(f"{url}: {target!r} is not a Bluetooth address "
                               "(bt:00:16:53:AA:BB:CC)")
        family = getattr(socket, "AF_BLUETOOTH", None)
        if family is None:
            raise LinkLost(f"{url}: this Python has no AF_BLUETOOTH sockets (Linux only)")
        try:
            sock = socket.socket(family, socket.SOCK_STREAM, socket.BTPROTO_RFCOMM)
            sock.settimeout(timeout * 5)  # connecting includes the Bluetooth page scan
            sock.connect((target.upper(), int(channel)))
        except OSError as e:
            raise LinkLost(f"{url}: cannot connect: {e}") from e
        SocketLink.__init__(self, url, sock, timeout)
