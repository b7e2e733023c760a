"""``serial:PATH``: a serial device such as /dev/rfcomm0, with Bluetooth framing.

Opened through pyserial's ``serial_for_url``, so its URL handlers work too
(``serial:socket://host:port``, ``serial:loop://``).
"""

from __future__ import annotations

import serial

try:
    from termios import error as TermiosError  # flush() on a vanished pty: EIO
except ImportError:  # not on Windows
    TermiosError = OSError

from .base import DEFAULT_TIMEOUT, LinkLost
from .stream import FramedLink


class SerialLink(FramedLink):
    scheme = "serial"

    def __init__(self, url: str, target: str, timeout: float = DEFAULT_TIMEOUT,
                 baudrate: int = 115200) -> None:
        super().__init__(url, timeout)
        if not target:
            raise LinkLost(f"{url}: no device path (serial:/dev/rfcomm0)")
        try:
            self.port = serial.serial_for_url(target, baudrate=int(baudrate), timeout=timeout,
                                              write_timeout=timeout, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as e:
            raise LinkLost(f"{url}: cannot open {target}: {e}") from e

    def _write(self, data: bytes) -> None:
        try:
            self.port.write(data)
            self.port.flush()
        except (serial.SerialException, OSError, TermiosError) as e:
            raise LinkLost(f"{self.url}: {e}") from e

    def _read_some(self, limit: int, timeout: float) -> bytes:
        try:
            self.port.timeout = timeout
            return self.port.read(limit)
        except (serial.SerialException, OSError, TypeError) as e:
            # pyserial raises SerialException (or TypeError from a closed fd) when the
            # device goes away, e.g. the rfcomm link drops or the pty master closes.
            raise LinkLost(f"{self.url}: {e}") from e

    def close(self) -> None:
        super().close()
        self.port.close()
