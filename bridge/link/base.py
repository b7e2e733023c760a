"""The one interface every link implements: send a telegram, get its reply.

A link carries telegrams without any Bluetooth prefix; framing is the
backend's business. Every read has a timeout. Lost links raise ``LinkLost``
(the bridge reconnects), replies that do not come raise ``LinkTimeout``.
"""

from __future__ import annotations

import logging
import threading
import time
from abc import ABC, abstractmethod
from types import TracebackType
from typing import TypeVar

from ..protocol import wants_reply
from ..protocol.exchange import Exchange, Expired, Pause
from ..protocol.spec import REPLY
from ..protocol.status import NxtError

log = logging.getLogger(__name__)
T = TypeVar("T")

DEFAULT_TIMEOUT = 1.0  # s; pyusb's own default, and 15 Bluetooth round trips


class LinkError(NxtError):
    """Something is wrong with the link to a brick."""

    def to_json(self) -> dict[str, object]:
        return {"status": None, "error": "link_error", "message": str(self)}


class LinkLost(LinkError):
    """The link is gone: unplugged, out of range, closed, or the brick is off."""

    def to_json(self) -> dict[str, object]:
        return {"status": None, "error": "link_lost", "message": str(self)}


class LinkTimeout(LinkError):
    """No reply within the timeout."""

    def to_json(self) -> dict[str, object]:
        return {"status": None, "error": "link_timeout", "message": str(self)}


class LinkURLError(NxtError, ValueError):
    """A link URL that names no backend or does not parse."""


class Link(ABC):
    """A connection to one brick. Thread-safe: one exchange at a time."""

    scheme: str = ""
    type: str = "usb"  # "usb" or "bluetooth": what the brick sees (timing, nxt-server)

    def __init__(self, url: str, timeout: float = DEFAULT_TIMEOUT) -> None:
        self.url = url
        self.timeout = float(timeout)
        self._lock = threading.Lock()
        self.closed = False

    @classmethod
    def check_options(cls, target: str, options: dict[str, str]) -> None:
        """ValueError if the URL's options cannot work (checked before the link is opened);
        most links take any options they accept as keywords."""
        return None

    @abstractmethod
    def send(self, telegram: bytes) -> None:
        """Put one telegram on the link."""

    @abstractmethod
    def recv(self, timeout: float) -> bytes:
        """The next reply telegram; LinkTimeout after ``timeout`` seconds."""

    def close(self) -> None:
        self.closed = True

    def program_ending(self) -> dict[str, object] | None:
        """How the brick's last program ended, beyond the protocol's ProgStatus: a simulated
        brick knows ``program``, ``status``, and for PROG_ERROR ``error``, ``clump`` and
        ``pc``. None where the link cannot know (a real brick)."""
        return None

    def transact(self, telegram: bytes, timeout: float | None = None) -> bytes | None:
        """Send a telegram and return its reply (None for 0x80/0x81 telegrams).

        Replies to earlier exchanges that timed out are discarded: a reply must
        carry this telegram's opcode.
        """
        limit = self.timeout if timeout is None else timeout
        deadline = time.monotonic() + limit
        with self._lock:
            if self.closed:
                raise LinkLost(f"{self.url}: link is closed")
            self.send(telegram)
            if not wants_reply(telegram):
                return None
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise LinkTimeout(f"{self.url}: no reply to opcode 0x{telegram[1]:02X} "
                                      f"within {limit:g} s")
                reply = self.recv(remaining)
                if len(reply) >= 2 and reply[0] == REPLY and reply[1] == telegram[1]:
                    return reply
                log.warning("%s: discarding stray reply %s", self.url, reply.hex())

    def run(self, exchange: Exchange[T]) -> T:
        """Run a step-wise exchange (protocol/exchange.py) straight through; its result.
        A link error is thrown into it (as the bridge's link thread does), so it may clean
        up before it ends; an exchange out of time is a LinkTimeout."""
        value: bytes | None = None
        error: LinkError | None = None
        try:
            while True:
                step = exchange.send(value) if error is None else exchange.throw(error)
                value, error = None, None
                if isinstance(step, Pause):
                    time.sleep(step.seconds)
                    continue
                try:
                    value = self.transact(step)
                except LinkError as e:  # the exchange may clean up, or it ends
                    error = e
        except StopIteration as done:
            return done.value
        except Expired as e:
            raise LinkTimeout(f"{self.url}: {e}") from None
        finally:
            exchange.close()

    def __enter__(self) -> Link:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url}>"
