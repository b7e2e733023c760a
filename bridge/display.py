"""Each brick's LCD on Zenoh: ``nxt/<brick>/state/display``.

The screen is Display.mod's ``Normal[8][100]`` (c_display.iom: 800 bytes at offset
119 of its IO map; byte [page][x] holds column x of rows 8p .. 8p + 7 of page p, bit 0
on top), what a program draws and what nxt-python's nxt-screenshot reads. One read
is READ IO MAP in chunks as large as the link carries (TELEGRAM_LIMITS less the
reply's 9 bytes: 55 over USB, 119 over Bluetooth), each a telemetry poll, the lowest
priority of the link's queue, so commands still go out between two chunks. A screen
still being read is not asked for again. The 800 raw bytes are published with a JSON
attachment ``{"t_ns": …}``, the middle of the read.
"""

from __future__ import annotations

import logging
import threading

import zenoh

from . import keys
from .owner import POLL, LinkOwner
from .protocol import NxtError, decode_reply, encode_request
from .protocol.codec import command
from .protocol.jsonio import dumps
from .protocol.spec import TELEGRAM_LIMITS

log = logging.getLogger(__name__)
DISPLAY_ID, NORMAL_OFFSET, NORMAL_SIZE = 0x000A0001, 119, 800
READ_IO_MAP = command("read_io_map")


def chunks(link_type: str) -> list[tuple[bytes, int]]:
    """The READ IO MAP telegrams that read the screen over a link of this type, each with
    the number of bytes it asks for."""
    size = TELEGRAM_LIMITS[link_type] - READ_IO_MAP.reply_size
    counts = [(at, min(size, NORMAL_SIZE - at)) for at in range(0, NORMAL_SIZE, size)]
    return [(encode_request("read_io_map", link_type=link_type, module_id=DISPLAY_ID,
                            offset=NORMAL_OFFSET + at, bytes_to_read=n), n) for at, n in counts]


class DisplayPoll:
    """The periodic job: one screen read, chunk after chunk, then one publication."""

    def __init__(self, session: zenoh.Session, brick: str, owner: LinkOwner) -> None:
        self.owner, self.brick = owner, brick
        self.pub = session.declare_publisher(keys.display(brick),
                                             encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM)
        self._telegrams = {kind: chunks(kind) for kind in TELEGRAM_LIMITS}
        self._lock = threading.Lock()
        self._reading = False

    def __call__(self) -> None:
        with self._lock:
            if self._reading:
                return
            self._reading = True
        link = self.owner.link
        telegrams = self._telegrams.get(link.type if link is not None else "usb",
                                        self._telegrams["usb"])
        self._read(telegrams, 0, bytearray(), 0)

    def _read(self, telegrams: list[tuple[bytes, int]], i: int, screen: bytearray,
              first_ns: int) -> None:
        telegram, want = telegrams[i]

        def done(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            try:
                data = b"" if error is not None else decode_reply(READ_IO_MAP, reply or b"")[
                    "data"]
            except NxtError as e:  # a brick without Display.mod's map, a garbled reply
                log.debug("%s: display read failed: %s", self.brick, e)
                data = b""
            if len(data) != want:
                self._finished()
                return
            screen.extend(data)
            if i + 1 < len(telegrams):
                self._read(telegrams, i + 1, screen, first_ns or t0)
                return
            self.pub.put(bytes(screen), attachment=dumps({"t_ns": ((first_ns or t0) + t1) // 2}))
            self._finished()

        if not self.owner.submit(POLL, telegram, done):
            self._finished()

    def _finished(self) -> None:
        with self._lock:
            self._reading = False
