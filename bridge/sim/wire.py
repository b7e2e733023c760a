"""What lies between a host and the simulated firmware: latency and faults.

Every endpoint (in-process link, pty, TCP, pyusb backend) passes telegrams
through one ``Wire``. A latency profile models the link (``usb``: ~1 ms each
way; ``bluetooth``: ~30 ms whenever the direction of traffic switches, so a
request and its reply cost ~60 ms while a stream of no-reply telegrams flows),
with seeded jitter. Faults are injected here: drop the link, stall the brick,
add delay, garble reply bytes.
"""

from __future__ import annotations

import random
import threading
from dataclasses import dataclass

from .brick import SimBrick


@dataclass(frozen=True)
class Profile:
    name: str
    one_way: float = 0.0  # s, same direction as the last traffic
    switch: float = 0.0  # s, extra when the direction of traffic changes
    jitter: float = 0.0  # s, uniform 0..jitter added to each direction
    link_type: str = "usb"


PROFILES = {
    "none": Profile("none"),
    "usb": Profile("usb", one_way=0.0008, jitter=0.0004, link_type="usb"),
    "bluetooth": Profile("bluetooth", one_way=0.002, switch=0.028, jitter=0.004,
                         link_type="bluetooth"),
}


class WireDropped(ConnectionError):
    """The link to the simulated brick is gone (dropped, or the brick switched off)."""


class Wire:
    def __init__(self, brick: SimBrick, profile: str | Profile = "none", seed: int = 0) -> None:
        self.brick = brick
        self.profile = PROFILES[profile] if isinstance(profile, str) else profile
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._last_out = False  # direction of the last traffic: True = host -> brick
        self.dropped = False
        self.stall_until = 0.0
        self.extra_delay = 0.0
        self.garble_count = 0
        self.changed = threading.Condition()  # notified when dropped / restored

    # -- faults ----------------------------------------------------------------

    def drop(self) -> None:
        with self.changed:
            self.dropped = True
            self.changed.notify_all()
        with self.brick.lock:  # a pulled USB cable closes what was opened over USB
            self.brick.system.usb_unplugged()

    def restore(self) -> None:
        with self.changed:
            self.dropped = False
            self.brick.wake()
            self.changed.notify_all()

    def stall(self, seconds: float) -> None:
        """The brick ignores every telegram for ``seconds`` (busy firmware)."""
        self.stall_until = self.brick.clock.now() + seconds

    def delay(self, seconds: float) -> None:
        """Add ``seconds`` to each direction of every exchange (0 removes it)."""
        self.extra_delay = seconds

    def garble(self, count: int = 1) -> None:
        """Flip one byte in each of the next ``count`` replies."""
        self.garble_count += count

    @property
    def up(self) -> bool:
        return not self.dropped and self.brick.awake

    # -- traffic ---------------------------------------------------------------

    def _latency(self, outbound: bool) -> float:
        p = self.profile
        t = p.one_way + (p.switch if outbound != self._last_out else 0.0)
        self._last_out = outbound
        return t + (self._rng.uniform(0, p.jitter) if p.jitter else 0.0) + self.extra_delay

    def transact(self, telegram: bytes, link: str | None = None) -> bytes | None:
        """Deliver one telegram; the reply the host receives, or None.

        ``link``: "usb" or "bluetooth", what the brick sees it arrive on (an endpoint's
        own kind); by default the profile's link type.
        """
        with self._lock:
            if not self.up:
                raise WireDropped(f"sim brick {self.brick.name!r} is not connected")
            clock = self.brick.clock
            clock.sleep(self._latency(True))
            if clock.now() < self.stall_until:
                return None  # a stalled brick neither acts on nor answers what it gets
            reply = self.brick.handle(telegram, link or self.profile.link_type)
            if not self.brick.awake:
                raise WireDropped(f"sim brick {self.brick.name!r} switched itself off")
            if reply is None:
                return None
            clock.sleep(self._latency(False))
            if self.garble_count:
                self.garble_count -= 1
                i = self._rng.randrange(len(reply))
                reply = reply[:i] + bytes([reply[i] ^ 0xFF]) + reply[i + 1:]
            return reply
