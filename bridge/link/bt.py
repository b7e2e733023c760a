"""``bt:AA:BB:CC:DD:EE:FF``: an RFCOMM socket from the standard library (Linux).

The brick listens on RFCOMM channel 1. Pair it first (``bluetoothctl``); no
PyBluez is needed.
"""

from __future__ import annotations

import re
import socket

from .base import DEFAULT_TIMEOUT, LinkLost, LinkURLError
from .stream import FramedLink, SocketLink

NO_BLUETOOTH = ("this Python has no Bluetooth sockets (socket.AF_BLUETOOTH: Linux, with "
                "Python built against the BlueZ headers, libbluetooth-dev); pair the brick "
                "and bind a serial device instead (rfcomm bind 0 ADDRESS) for "
                "serial:/dev/rfcomm0")
ADDRESS = re.compile(r"^([0-9A-Fa-f]{2}:){5}[0-9A-Fa-f]{2}$")


class BluetoothLink(SocketLink, FramedLink):
    scheme = "bt"

    @classmethod
    def check_options(cls, target: str, options: dict[str, str]) -> None:
        """No Bluetooth sockets in this Python is for good: said before the link is tried."""
        if getattr(socket, "AF_BLUETOOTH", None) is None:
            raise ValueError(NO_BLUETOOTH)

    def __init__(self, url: str, target: str, timeout: float = DEFAULT_TIMEOUT,
                 channel: int = 1) -> None:
        if not ADDRESS.match(target):
            raise LinkURLError(f"{url}: {target!r} is not a Bluetooth address "
                               "(bt:00:16:53:AA:BB:CC)")
        family = getattr(socket, "AF_BLUETOOTH", None)
        if family is None:
            raise LinkLost(f"{url}: {NO_BLUETOOTH}")
        try:
            sock = socket.socket(family, socket.SOCK_STREAM, socket.BTPROTO_RFCOMM)
        except OSError as e:  # built with it, but the kernel has no Bluetooth (or RFCOMM)
            raise LinkLost(f"{url}: cannot make an RFCOMM socket: {e.strerror} (is this "
                           "kernel's Bluetooth support loaded? modprobe bluetooth rfcomm; "
                           "or bind a serial device with rfcomm and use serial:/dev/rfcomm0)"
                           ) from e
        try:
            sock.settimeout(timeout * 5)  # connecting includes the Bluetooth page scan
            sock.connect((target.upper(), int(channel)))
        except OSError as e:
            raise LinkLost(f"{url}: cannot connect: {e}") from e
        SocketLink.__init__(self, url, sock, timeout)
