"""Dead-man control: a commander's motors stop whenever the bridge cannot see its token.

Zenoh queries carry no sender identity, so a motion names its commander's
liveliness key (``"commander": "…"``). The first time a commander is named the
bridge subscribes to that token and checks it is alive; each port remembers the
last commander that set it running (a stop, or a motion without a commander,
clears it).

The bridge loses sight of a commander (DESIGN.md, safety rule) when
- its token goes (a liveliness DELETE: the process died, or its session lost the
  network for longer than the lease);
- one of the bridge's own Zenoh transports (to a router or a peer) closes: Zenoh
  drops the tokens it carried without a DELETE (measured, zenoh 1.10), so every
  commander is asked for again (liveliness get) as soon as the session has a
  transport, and after a lease with none they all count as gone;
- the bridge itself did not run for longer than the lease (SIGSTOP, a stalled
  host): its neighbours have expired its session meanwhile, so nothing it saw
  before is trusted.
Then the ports that commander set running are braked (or floated; while the
brick's link is down, as soon as it is back), its armed syncs cancelled, and
``event/dead_man`` is published once the session has had a transport for SETTLE_S.
The watchdog wakes every POLL_S while a commander has ports or syncs (IDLE_S
otherwise), and at once when a transport closes.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any

import zenoh
from zenoh.ext import CacheConfig, MissDetectionConfig, declare_advanced_publisher

from ..contract import keys
from ..protocol import Refused, ValidationError, encode_request
from ..protocol.jsonio import dumps
from ..protocol.vocab import ALL_MOTORS, MOTOR_PORTS, STOPS, is_running
from ..zconf import LEASE_MS
from .clock import now_ns
from .owner import SYNC, LinkOwner
from .sync import SyncScheduler

log = logging.getLogger(__name__)
ACTIONS = (*STOPS, "off")
POLL_S = 0.1  # watchdog period while something is under dead-man control
IDLE_S = 1.0  # ... and while nothing is (it still notices its own freezes)
RECHECK_S = 0.5  # liveliness get of each commander after a transport closed
SETTLE_S = 0.5  # a transport for this long after a loss before events are published
EVENT_CACHE = 64  # dead_man events kept for subscribers that were cut off too
WAKE, TRANSPORT_CLOSED = object(), object()


def stop_telegrams(ports: list[int], action: str) -> tuple[bytes, ...]:
    """No-reply SETOUTPUTSTATE telegrams that brake (hold position) or float ``ports``."""
    return tuple(encode_request("set_output_state", reply=False, port=p, **STOPS[action])
                 for p in ports)


class DeadMan(threading.Thread):
    def __init__(self, session: zenoh.Session, brick: str, owner: LinkOwner,
                 sync: SyncScheduler, action: str, lease_s: float = LEASE_MS / 1000) -> None:
        super().__init__(name="dead-man", daemon=True)
        if action not in ACTIONS:
            raise ValueError(f"dead-man action {action!r}: expected one of {', '.join(ACTIONS)}")
        self.session, self.brick, self.owner, self.sync = session, brick, owner, sync
        self.action, self.lease_s = action, lease_s
        self.ports: dict[int, str] = {}  # port -> commander that set it running
        self._watched: dict[str, Any] = {}  # commander -> liveliness subscriber
        self._unstopped: set[int] = set()  # ports to stop once the link is back
        self._inbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._lock = threading.Lock()
        # watchdog state (its thread only)
        self._unsure_since: float | None = None  # a transport closed: commanders unverified
        self._contact_since = 0.0  # transports since then, none closing
        self._pending: list[dict[str, Any]] = []  # dead_man events not published yet
        self._events: Any = None
        self._transports: Any = None

    # -- the query thread's side -------------------------------------------------------

    def check(self, command: str, commander: str) -> None:
        """Watch ``commander``; ValidationError or Refused unless its token is alive."""
        if any(c in commander for c in "*$?#") or commander.startswith("/"):
            raise ValidationError(command, "commander", f"{commander!r} must be one liveliness "
                                  "key, without wildcards")
        with self._lock:
            if commander in self._watched:
                return
        try:
            sub = self.session.liveliness().declare_subscriber(
                commander, lambda s: self._inbox.put(str(s.key_expr))
                if s.kind == zenoh.SampleKind.DELETE else None)
        except zenoh.ZError as e:
            raise ValidationError(command, "commander", f"{commander!r}: {e}") from None
        if not any(r.ok is not None for r in self.session.liveliness().get(commander,
                                                                         timeout=1.0)):
            sub.undeclare()
            raise Refused("commander_not_alive", f"{command}: no liveliness token "
                          f"{commander!r} is alive; declare it before naming it as commander")
        with self._lock:
            self._watched[commander] = sub

    def motion(self, wire: dict[str, Any], commander: str | None) -> None:
        """Record who runs the ports of a SETOUTPUTSTATE about to be sent (or just fired)."""
        ports = range(len(MOTOR_PORTS)) if wire["port"] == ALL_MOTORS else (wire["port"],)
        with self._lock:
            self._unstopped.difference_update(ports)  # a newer motion takes the port over
            for port in ports:
                if commander is not None and is_running(wire):
                    self.ports[port] = commander
                else:
                    self.ports.pop(port, None)
            lost = (commander is not None and is_running(wire)
                    and commander not in self._watched)
        # a sync that fires after its commander was lost: treat it as gone at once
        self._inbox.put(commander if lost else WAKE)

    def wake(self) -> None:
        """Something came under dead-man control (a sync armed): watch closely from now."""
        self._inbox.put(WAKE)

    def start(self) -> None:
        self._events = declare_advanced_publisher(
            self.session, keys.event(self.brick, "dead_man"),
            encoding=zenoh.Encoding.APPLICATION_JSON,
            cache=CacheConfig(max_samples=EVENT_CACHE), publisher_detection=True,
            sample_miss_detection=MissDetectionConfig())  # sequence numbers: no heartbeat
        self._transports = self.session.info.declare_transport_events_listener(
            lambda e: self._inbox.put(TRANSPORT_CLOSED)
            if e.kind == zenoh.SampleKind.DELETE else None)
        super().start()

    def close(self) -> None:
        self._inbox.put(None)

    # -- the watchdog ------------------------------------------------------------------

    def run(self) -> None:
        idle = min(IDLE_S, self.lease_s / 3)
        last = time.monotonic()
        try:
            while True:
                try:
                    item = self._inbox.get(timeout=POLL_S if self._busy() else idle)
                except queue.Empty:
                    item = WAKE
                if item is None:
                    return
                now = time.monotonic()
                gap, last = now - last, now
                if item is TRANSPORT_CLOSED:
                    self._unsure_since = self._unsure_since or now
                    self._contact_since = now
                elif item is not WAKE:
                    self._lose(item, "token_gone")
                self._watch(now, gap)
        finally:  # undeclared before the session closes: each callback subscriber has a
            # Python thread of its own (zenoh-python's handlers.rs), ended by its undeclare
            with self._lock:
                watched, self._watched = list(self._watched.values()), {}
            for entity in (self._transports, self._events, *watched):
                if entity is not None:
                    entity.undeclare()

    def _busy(self) -> bool:
        with self._lock:
            if self.ports or self._unstopped:
                return True
        return bool(self._pending or self._unsure_since is not None or self.sync.commanders())

    def _watch(self, now: float, gap: float) -> None:
        contact = self._contact()
        if gap > self.lease_s:  # this process was not running: its sessions expired
            log.warning("the bridge did not run for %.1f s (lease %.1f s)", gap, self.lease_s)
            self._lose_all("frozen", gap)
            self._unsure_since, self._contact_since = None, now
        elif not contact and self._unsure_since is None:
            self._unsure_since = now  # no transport, whether or not its closing was reported
        if self._unsure_since is not None:
            if contact:  # each commander still there, seen through what is left? Asked
                # on every wake until the routing has settled (a closing transport may
                # still be listed, and its tokens with it, for a moment)
                self._recheck(now - self._unsure_since)
                if now - self._contact_since >= SETTLE_S:
                    self._unsure_since = None
            elif now - self._unsure_since >= self.lease_s:
                self._lose_all("no_contact", now - self._unsure_since)
        if not contact:
            self._contact_since = now
        with self._lock:
            unstopped, self._unstopped = sorted(self._unstopped), set()
        if unstopped:
            self._stop_ports(unstopped)
        if self._pending and contact and now - self._contact_since >= SETTLE_S:
            self._publish()

    def _contact(self) -> bool:
        try:
            return bool(self.session.info.transports())
        except zenoh.ZError:  # the session is closing
            return False

    def _commanders(self) -> set[str]:
        with self._lock:
            running = set(self.ports.values())
        return running | self.sync.commanders()

    def _recheck(self, unsure_s: float) -> None:
        """A transport closed: ask for every commander at once; those not there are gone."""
        asks = {c: self.session.liveliness().get(c, timeout=RECHECK_S)
                for c in self._commanders()}
        for commander, replies in asks.items():
            if not any(r.ok is not None for r in replies):
                self._lose(commander, "unreachable", unsure_s)

    def _lose_all(self, reason: str, unseen_s: float) -> None:
        """Every commander is gone; those with nothing running are forgotten silently (their
        next command is checked afresh)."""
        commanders = self._commanders()
        for commander in commanders:
            self._lose(commander, reason, unseen_s)
        with self._lock:
            idle = {c: self._watched.pop(c) for c in list(self._watched) if c not in commanders}
        for sub in idle.values():
            sub.undeclare()

    def _lose(self, commander: str, reason: str, unseen_s: float = 0.0) -> None:
        with self._lock:
            sub = self._watched.pop(commander, None)
            ports = sorted(p for p, c in self.ports.items() if c == commander)
            for port in ports:
                del self.ports[port]
        if sub is not None:
            sub.undeclare()
        t_ns = now_ns()
        if ports:
            self._stop_ports(ports)
        cancelled = self.sync.cancel_commander(commander)
        if not (ports or cancelled):  # nothing of it ran: a client that ended, no event
            log.debug("commander %s: %s; nothing of it to stop", commander, reason)
            return
        log.warning("commander %s: %s; %s ports %s, cancelled syncs %s", commander, reason,
                    self.action, [MOTOR_PORTS[p] for p in ports], cancelled)
        self._pending.append({"commander": commander, "reason": reason,
                              "unseen_ms": round(unseen_s * 1e3), "action": self.action,
                              "ports": [MOTOR_PORTS[p] for p in ports],
                              "cancelled_syncs": cancelled, "t_ns": t_ns})

    def _stop_ports(self, ports: list[int]) -> None:
        """Brake or float ``ports`` now, or as soon as the link is back."""
        if self.action == "off":
            return
        if not self.owner.submit(SYNC, stop_telegrams(ports, self.action), lambda *_: None):
            with self._lock:
                self._unstopped.update(ports)

    def _publish(self) -> None:
        for body in self._pending:
            try:
                self._events.put(dumps(body))
            except zenoh.ZError as e:
                log.warning("cannot publish a dead_man event: %s", e)
        self._pending.clear()
