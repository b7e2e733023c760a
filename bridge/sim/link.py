"""``sim`` / ``sim:NAME``: a simulated brick inside this process (a link backend the
simulator registers: __init__.py)."""

from __future__ import annotations

import collections
import threading
from typing import Any

from ..link.base import DEFAULT_TIMEOUT, Link, LinkLost, LinkTimeout
from .registry import wire_for
from .wire import WireDropped


class SimLink(Link):
    scheme = "sim"

    def __init__(self, url: str, target: str = "", timeout: float = DEFAULT_TIMEOUT,
                 profile: str = "none", seed: int = 0, **brick: Any) -> None:
        super().__init__(url, timeout)
        self.wire = wire_for(target or "NXT", profile=profile, seed=int(seed), **brick)
        self.brick = self.wire.brick
        if not self.wire.up:  # as an unplugged USB brick or a switched-off BT one
            raise LinkLost(f"{url}: sim brick {self.brick.name!r} is not connected")
        self.type = self.wire.profile.link_type
        self._replies: collections.deque[bytes] = collections.deque()
        self._arrived = threading.Condition()

    def send(self, telegram: bytes) -> None:
        try:
            reply = self.wire.transact(telegram)
        except WireDropped as e:
            raise LinkLost(f"{self.url}: {e}") from e
        if reply is not None:
            with self._arrived:
                self._replies.append(reply)
                self._arrived.notify()

    def recv(self, timeout: float) -> bytes:
        with self._arrived:
            if not self._arrived.wait_for(lambda: self._replies, timeout):
                if not self.wire.up:
                    raise LinkLost(f"{self.url}: sim brick is not connected")
                raise LinkTimeout(f"{self.url}: no reply within {timeout:.3g} s")
            return self._replies.popleft()
