"""The mailbox channel, both halves: what a bridge drains from response box 10+k and who
takes it (relays, choreographies, the recorder).

The bridge publishes each message on ``nxt/<brick>/mailbox/<10+k>``: the payload is the
message without its NUL, the attachment ``{"seq": n, "t_ns": t}`` (n counts the box's
messages from 1, t is when the brick gave it up). Drained messages are never dropped
(BLOCK) and never lost in a partition: the publisher keeps the last MAILBOX_CACHE in a
cache from which an advanced subscriber recovers what it missed, in order, by sequence
number; the heartbeat is periodic, since after a partition heals it is what tells a
subscriber that it missed some. A subscriber has no history: nothing from before it
started is replayed, so a restarted relay delivers nothing twice.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh
from zenoh.ext import (
    CacheConfig,
    MissDetectionConfig,
    RecoveryConfig,
    declare_advanced_publisher,
    declare_advanced_subscriber,
)

from . import keys
from .payloads import attachment, read_attachment

MAILBOX_CACHE = 10_000  # drained messages kept per response box for late recovery
HEARTBEAT_S = 1.0


def message_text(data: bytes) -> str | None:
    """A message as text when it is printable UTF-8; None for binary (show it as hex)."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return None
    return text if text.isprintable() else None


def shown(data: bytes) -> str:
    """A message as people read it: its text, or ``hex 00 ff 41`` (never mojibake)."""
    text = message_text(data)
    return text if text is not None else f"hex {data.hex(' ')}"


class Publisher:
    """A bridge's half: one response box's messages, in order."""

    def __init__(self, session: zenoh.Session, brick: str, box: int) -> None:
        self._pub = declare_advanced_publisher(
            session, keys.mailbox(brick, box), congestion_control=zenoh.CongestionControl.BLOCK,
            cache=CacheConfig(max_samples=MAILBOX_CACHE), publisher_detection=True,
            sample_miss_detection=MissDetectionConfig(heartbeat=HEARTBEAT_S))

    def put(self, message: bytes, seq: int, t_ns: int) -> None:
        self._pub.put(message, attachment=attachment(t_ns, seq))

    def undeclare(self) -> None:
        self._pub.undeclare()


@dataclass(frozen=True)
class Message:
    """One drained message as a subscriber gets it; the key and attachment are read when
    asked for (a Zenoh callback only stores it)."""

    key: str
    data: bytes
    raw_attachment: bytes | None = None

    @property
    def brick(self) -> str:
        return self._key.brick

    @property
    def box(self) -> int:
        return self._key.box

    @property
    def seq(self) -> int | None:
        return read_attachment(self.raw_attachment).get("seq")

    @property
    def t_ns(self) -> int | None:
        return read_attachment(self.raw_attachment).get("t_ns")

    @property
    def _key(self) -> keys.Key:
        key = keys.parse(self.key)
        if key is None or key.kind != "mailbox":
            raise ValueError(f"{self.key!r} is not a mailbox key")
        return key


def message(sample: zenoh.Sample) -> Message:
    raw = sample.attachment.to_bytes() if sample.attachment is not None else None
    return Message(str(sample.key_expr), sample.payload.to_bytes(), raw)


def subscriber(session: zenoh.Session, brick: str, box: int | str,
               callback: Callable[[Message], None]) -> Any:
    """The taker's half: every message of ``brick``'s ``box`` (either may be "*"), to
    ``callback`` (a Zenoh callback: it must only enqueue)."""
    return declare_advanced_subscriber(session, keys.mailbox(brick, box),
                                       lambda sample: callback(message(sample)),
                                       recovery=RecoveryConfig(heartbeat=True),
                                       subscriber_detection=True)
