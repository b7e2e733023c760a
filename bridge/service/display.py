"""Each brick's LCD on Zenoh: ``nxt/<brick>/state/display``.

The screen is Display.mod's ``Normal[8][100]`` (c_display.iom: 800 bytes at offset
119 of its IO map; byte [page][x] holds column x of rows 8p .. 8p + 7 of page p, bit 0
on top), what a program draws and what nxt-python's nxt-screenshot reads. One read
is READ IO MAP in chunks as large as the link carries (protocol/exchange.py
``read_io_map``), each a telemetry sample, the lowest priority of the link's queue, so
commands still go out between two chunks. A screen still being read is not asked for
again. The 800 raw bytes are published with an attachment ``{"t_ns": …}``, the middle
of the read.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import zenoh

from ..contract import keys, payloads
from ..link import LinkError
from ..protocol.exchange import read_io_map
from .clock import now_ns
from .owner import SAMPLE, LinkOwner

log = logging.getLogger(__name__)
DISPLAY_ID, NORMAL_OFFSET, NORMAL_SIZE = 0x000A0001, 119, 800


class DisplayPoll:
    """The periodic job: one screen read, chunk after chunk, then one publication."""

    def __init__(self, session: zenoh.Session, brick: str, owner: LinkOwner,
                 sampled: Callable[[], None] = lambda: None) -> None:
        self.owner, self.brick, self.sampled = owner, brick, sampled
        self.pub = session.declare_publisher(keys.display(brick),
                                             encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM)
        self._lock = threading.Lock()
        self._reading = False

    def __call__(self) -> None:
        with self._lock:
            if self._reading:
                return
            self._reading = True
        link = self.owner.link
        t0 = now_ns()

        def done(screen: bytes | None, error: Exception | None) -> None:
            with self._lock:
                self._reading = False
            self.sampled()
            if screen is not None:
                self.pub.put(screen, attachment=payloads.attachment((t0 + now_ns()) // 2))
            elif error is not None and not isinstance(error, LinkError):
                # a brick without Display.mod's map, a garbled reply
                log.debug("%s: display read failed: %s", self.brick, error)

        screen = read_io_map(DISPLAY_ID, NORMAL_OFFSET, NORMAL_SIZE,
                             link.type if link is not None else "usb")
        if not self.owner.run_exchange(SAMPLE, screen, done, account="display"):
            with self._lock:
                self._reading = False
