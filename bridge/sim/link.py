"""``sim`` / ``sim:NAME``: a simulated brick inside this process (a link backend the
simulator registers: __init__.py).

``?program=PATH[,PATH…]`` preloads .rxe files into the brick's flash when this process
makes the brick (the first link to it), ``?color=PORT[,PORT…]`` plugs NXT 2.0 colour
sensors into it; ``profile`` and ``seed`` choose its link model.
"""

from __future__ import annotations

import collections
import threading
from typing import Any

from ..link.base import DEFAULT_TIMEOUT, Link, LinkLost, LinkTimeout, LinkURLError
from .brick import colour_ports
from .programs import read_programs
from .registry import known, wire_for
from .wire import WireDropped


class SimLink(Link):
    scheme = "sim"

    def __init__(self, url: str, target: str = "", timeout: float = DEFAULT_TIMEOUT,
                 profile: str = "none", seed: int = 0, program: str = "", color: str = "",
                 **brick: Any) -> None:
        super().__init__(url, timeout)
        name = target or "NXT"
        try:  # the files go into a new brick only (a reconnect finds it as it was)
            programs = read_programs(program) if program and not known(name) else {}
            self.wire = wire_for(name, profile=profile, seed=int(seed), programs=programs,
                                 color=color, **brick)
        except ValueError as e:
            raise LinkURLError(f"{url}: {e}") from None
        self.brick = self.wire.brick
        if not self.wire.up:  # as an unplugged USB brick or a switched-off BT one
            raise LinkLost(f"{url}: sim brick {self.brick.name!r} is not connected")
        self.type = self.wire.profile.link_type
        self._replies: collections.deque[bytes] = collections.deque()
        self._arrived = threading.Condition()

    @classmethod
    def check_options(cls, target: str, options: dict[str, str]) -> None:
        if options.get("program"):
            read_programs(options["program"])
        if options.get("color"):
            colour_ports(options["color"])

    def program_ending(self) -> dict[str, object] | None:
        with self.brick.lock:
            ending = self.brick.runner.ending
        return None if ending is None else ending.to_json()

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
