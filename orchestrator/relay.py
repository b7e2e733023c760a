"""Mailbox relays: every message of ``brick/10+k`` into ``other/j``, in order, once.

The source bridge drains its brick's response box and publishes each message
(congestion control BLOCK, a sequence number in the attachment). A relay takes
them off a subscriber queue and writes them with MESSAGEWRITE, checked, into
the target inbox. The firmware keeps only 5 messages per inbox and silently
drops the oldest, so the relay never lets more than 5 of its messages wait
there: when 5 may still be unread it peeks at the inbox (MESSAGEREAD without
remove) and, by matching the head against what it wrote, learns how many the
program consumed. A message that finds the inbox full waits in the relay and
is counted as ``overflow``; nothing is lost. This assumes the relay is the
only writer of that inbox. Without a program on the target (0xEC) messages
wait too (``held``) and go as soon as one runs.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from dataclasses import dataclass, field

import zenoh

from nxtfleet.bridge.contract import mailbox
from nxtfleet.bridge.protocol import EmptyMailboxError, NoActiveProgramError, NxtError
from nxtfleet.bridge.protocol.vocab import QUEUE_DEPTH

from .config import Relay
from .remote import query

log = logging.getLogger(__name__)


RETRY_S = 0.02


@dataclass
class RelayStats:
    received: int = 0
    delivered: int = 0
    overflow: int = 0  # messages that found the target inbox full and waited
    held: int = 0  # waits because no program ran on the target
    gaps: int = 0  # messages missing from the source's sequence (lost before the relay)
    errors: int = 0
    last_error: str = ""
    seen: dict[str, int] = field(default_factory=dict)

    def backlog(self) -> int:
        return self.received - self.delivered


class RelayWorker(threading.Thread):
    def __init__(self, session: zenoh.Session, route: Relay, timeout: float = 5.0) -> None:
        super().__init__(name=f"relay {route}", daemon=True)
        self.session, self.route, self.timeout = session, route, timeout
        self.stats = RelayStats()
        self._queue: collections.deque[mailbox.Message] = collections.deque()
        self._ready = threading.Event()
        self._halt = threading.Event()
        self._unread: collections.deque[bytes] = collections.deque()  # ours, maybe unread
        self._last_seq = 0
        self._sub = mailbox.subscriber(session, route.from_brick, route.from_box,
                                       self._on_message)

    def _on_message(self, message: mailbox.Message) -> None:  # Zenoh callback: enqueue only
        self._queue.append(message)
        self.stats.received += 1
        self._ready.set()

    def _count_gap(self, seq: int | None) -> None:
        """Messages missing from the source's sequence numbers (worker thread)."""
        if seq is not None:
            if self._last_seq and seq > self._last_seq + 1:
                self.stats.gaps += seq - self._last_seq - 1
            self._last_seq = seq

    def stop(self) -> None:
        self._halt.set()
        self._ready.set()
        self._sub.undeclare()
        self.join(timeout=5)

    def drain(self, timeout: float) -> bool:
        """Wait until everything received so far is delivered; False on timeout."""
        deadline = time.monotonic() + timeout
        while self._queue and time.monotonic() < deadline:
            time.sleep(0.01)
        return not self._queue

    def run(self) -> None:
        while not self._halt.is_set():
            if not self._queue:
                self._ready.wait(0.5)
                self._ready.clear()
                continue
            message = self._queue[0].data
            try:
                if len(self._unread) >= QUEUE_DEPTH and not self._room():
                    self.stats.overflow += 1
                    self._wait_for_room()
                    continue
                self._write(message)
            except NoActiveProgramError:
                self.stats.held += 1
                self._unread.clear()  # a new program starts with empty queues
                self._halt.wait(RETRY_S * 10)
                continue
            except zenoh.ZError:  # the session closed under us: the fleet is stopping
                return
            except NxtError as e:
                self.stats.errors += 1
                self.stats.last_error = str(e)
                log.warning("relay %s: %s (retrying)", self.route, e)
                self._halt.wait(RETRY_S * 10)
                continue
            self._count_gap(self._queue.popleft().seq)
            self._unread.append(message)
            self.stats.delivered += 1

    def _write(self, message: bytes) -> None:
        query(self.session, self.route.to_brick, "message_write",
              {"inbox": self.route.to_box, "message_hex": message.hex(), "reply": True},
              self.timeout)

    def _room(self) -> bool:
        """Peek at the target inbox; True when fewer than 5 of our messages remain unread."""
        try:
            out = query(self.session, self.route.to_brick, "message_read",
                        {"remote_inbox": self.route.to_box, "local_inbox": self.route.to_box,
                         "remove": False}, self.timeout)
        except EmptyMailboxError:
            self._unread.clear()
            return True
        head = bytes.fromhex(json.loads(out)["message_hex"])
        if head in self._unread:  # everything before its first match has been read
            while self._unread[0] != head:
                self._unread.popleft()
        return len(self._unread) < QUEUE_DEPTH

    def _wait_for_room(self) -> None:
        while not self._halt.is_set() and not self._room():
            self._halt.wait(RETRY_S)
