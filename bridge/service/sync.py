"""Synchronized start (``@cmd/sync``): telegrams armed for one wall-clock deadline.

``{"t_start_ns": T, "commands": [{"command": "set_output_state", …}, …]}`` is
checked and acknowledged at once; a request fanned out to every bridge gives
each its part as ``"bricks": {BRICK: [commands]}`` (the others ack ``armed: 0``).
The telegrams reach the brick at T: the link thread sends them back to back,
no-reply, at T minus the link's measured one-way latency. They are queued at
SYNC priority a lead before that: LEAD_NS plus the slowest recent exchange plus twice
the worst lateness this process's timed wake-ups have shown lately (timing.py: a
loaded host wakes threads late), at least ``lead_ms`` when the request gives it; the
link thread goes on with shorter jobs until the moment is near (owner.py). A deadline
already past is refused; so is one nearer than the link needs to send on
time (owner.need_ns: its slowest recent exchange and twice the lateness); one the link
thread reaches, or would send, more than ``max_late_ms`` late is not executed but
reported. ``{"cancel": ID}`` disarms. A
bridge holds at most MAX_ARMED syncs, each ``id`` at most MAX_ID characters.
"""

from __future__ import annotations

import itertools
import json
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..contract.payloads import (
    SYNC_FIELDS,
    SYNC_MAX_LATE_DEFAULT_MS,
    SYNC_MAX_LATE_MS,
    SYNC_MAX_LEAD_MS,
    SyncAck,
)
from ..protocol import DIRECT_COMMANDS, Refused, ValidationError, build_request, coerce_fields
from ..protocol.jsonio import loads, parse_request
from .clock import now_ns
from .owner import SYNC, Hold, LinkOwner
from .timing import enter_realtime

LEAD_NS = 60_000_000  # queue at least this long (plus the slowest recent exchange and the
# recent lateness) before firing; the link thread then waits, spinning the last 1.5 ms
MAX_AHEAD_S = 3600  # a deadline further away is a mistake
MAX_COMMANDS = 16
MAX_ARMED = 64  # syncs armed at once on one bridge; more are refused as busy
MAX_ID = 64  # characters of a sync id
_ids = itertools.count(1)


@dataclass
class Armed:
    id: str
    t_start_ns: int
    fire_ns: int
    latency_ns: int
    telegrams: tuple[bytes, ...]
    motions: list[dict[str, Any]]  # SETOUTPUTSTATE wire fields, for the dead-man
    commander: str | None
    max_late_ns: int
    lead_ns: int = 0  # the least lead the request asked for
    armed_ns: int = field(default_factory=now_ns)
    queued_ns: int = 0  # when it went to the link thread
    submitted: bool = field(default=False)
    hold: Hold = field(default_factory=Hold)  # called off even once handed to the link

    def ack(self) -> SyncAck:
        return {"id": self.id, "armed": len(self.telegrams), "t_start_ns": self.t_start_ns,
                "fire_ns": self.fire_ns, "latency_ns": self.latency_ns,
                "now_ns": now_ns()}  # lets the caller compare this host's clock with its own


def parse_sync(payload: bytes) -> dict[str, Any]:
    body = loads("sync", payload or b"null")
    if not isinstance(body, dict):
        raise ValidationError("sync", "", 'expected {"t_start_ns": …, "commands": […]} '
                              'or {"cancel": ID}')
    for key in body:
        if key not in SYNC_FIELDS:
            raise ValidationError("sync", key,
                                  f"unknown field (fields: {', '.join(sorted(SYNC_FIELDS))})")
    for key in ("id", "cancel"):
        if key in body and body[key] is not None:
            body[key] = checked_id(key, body[key])
    return body


def checked_id(field: str, value: Any) -> str:
    """A sync id: a string (or an integer) of at most MAX_ID characters."""
    if isinstance(value, bool) or not isinstance(value, str | int):
        raise ValidationError("sync", field, "must be a string")
    text = str(value)  # json has refused integers of more than 4300 digits
    if not 1 <= len(text) <= MAX_ID:
        raise ValidationError("sync", field, f"must be 1..{MAX_ID} characters")
    return text


def milliseconds(body: dict[str, Any], name: str, default: float, most: float) -> float:
    """A request's field in milliseconds, 0..``most``; ``default`` when absent."""
    value = body.get(name, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= most:
        raise ValidationError("sync", name, f"a number of milliseconds, 0..{most:g}")
    return value


def compile_commands(items: Any) -> tuple[tuple[bytes, ...], list[dict[str, Any]]]:
    """(no-reply telegrams, SETOUTPUTSTATE wire fields) of a sync's command list."""
    if not isinstance(items, list) or not 1 <= len(items) <= MAX_COMMANDS:
        raise ValidationError("sync", "commands", f"a list of 1..{MAX_COMMANDS} commands")
    telegrams, motions = [], []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or not isinstance(item.get("command"), str):
            raise ValidationError("sync", f"commands[{i}]", 'an object with "command": NAME')
        item = dict(item)
        name = item.pop("command")
        if name not in DIRECT_COMMANDS:
            raise ValidationError("sync", f"commands[{i}].command", f"{name!r} is not a direct "
                                  "command")
        cmd, fields, envelope = parse_request(name, json.dumps(item).encode())
        if envelope:
            raise ValidationError("sync", f"commands[{i}]", f"{', '.join(envelope)} belong to "
                                  "the sync request, not to one command")
        wire = coerce_fields(cmd, fields)
        telegrams.append(build_request(cmd, wire, reply=False))
        if name == "set_output_state":
            motions.append(wire)
    return tuple(telegrams), motions


class SyncScheduler(threading.Thread):
    """Holds armed syncs and hands each to the link thread shortly before it fires."""

    def __init__(self, brick: str, owner: LinkOwner,
                 on_fired: Callable[[Armed, int, int, Exception | None], None]) -> None:
        super().__init__(name="sync", daemon=True)
        self.brick, self.owner, self.on_fired = brick, owner, on_fired
        self.armed: dict[str, Armed] = {}
        self._wake = threading.Condition()
        self._closed = False

    def arm(self, payload: bytes, commander_check: Callable[[str], None]) -> dict[str, Any]:
        """Check and arm a sync request, or cancel one; the ack (query thread)."""
        body = parse_sync(payload)
        if "cancel" in body:
            return {"id": body["cancel"], "cancelled": self.cancel(body["cancel"])}
        t_start = body.get("t_start_ns")
        if not isinstance(t_start, int) or isinstance(t_start, bool):
            raise ValidationError("sync", "t_start_ns", "an integer: Unix time in nanoseconds")
        max_late = milliseconds(body, "max_late_ms", SYNC_MAX_LATE_DEFAULT_MS, SYNC_MAX_LATE_MS)
        lead = milliseconds(body, "lead_ms", 0, SYNC_MAX_LEAD_MS)
        items = body.get("commands")
        if "bricks" in body:  # one request fanned out to many bridges: take our part
            if items is not None or not isinstance(body["bricks"], dict):
                raise ValidationError("sync", "bricks", 'an object {BRICK: [commands]}, '
                                      'instead of "commands"')
            if self.brick not in body["bricks"]:
                return {"id": body.get("id"), "armed": 0}
            items = body["bricks"][self.brick]
        telegrams, motions = compile_commands(items)
        commander = body.get("commander")
        if commander is not None:
            if not isinstance(commander, str):
                raise ValidationError("sync", "commander", "must be a liveliness key expression")
            commander_check(commander)
        latency = self.owner.one_way_ns()
        now = now_ns()
        fire = t_start - latency
        if fire <= now:
            raise Refused("deadline_passed", f"sync: t_start_ns is {(now - fire) / 1e6:.3f} ms "
                          f"in the past (link one-way latency {latency / 1e6:.3f} ms); "
                          "pick a later deadline")
        if fire - now < (need := self.owner.need_ns()):  # the link could not make it
            raise Refused("deadline_passed", f"sync: t_start_ns is {(fire - now) / 1e6:.1f} ms "
                          f"away, and this link needs {need / 1e6:.1f} ms to send on time (its "
                          "slowest recent exchange and twice its recent lateness); pick a "
                          "later deadline")
        if t_start - now > MAX_AHEAD_S * 1e9:
            raise ValidationError("sync", "t_start_ns", f"more than {MAX_AHEAD_S} s ahead; "
                                  "is it in nanoseconds?")
        sync_id = body.get("id") or f"sync-{next(_ids)}"
        armed = Armed(sync_id, t_start, fire, latency, telegrams, motions, commander,
                      int(max_late * 1e6), int(lead * 1e6))
        with self._wake:
            if sync_id in self.armed:
                raise Refused("duplicate_id", f"sync: {sync_id!r} is already armed")
            if len(self.armed) >= MAX_ARMED:
                raise Refused("busy", f"sync: {MAX_ARMED} syncs are already armed on this "
                              "bridge; cancel some or wait for them to fire")
            self.armed[sync_id] = armed
            self._wake.notify()
        return armed.ack()

    def cancel(self, sync_id: str) -> bool:
        """Disarm; False when unknown or already sent. One handed to the link is called
        off there (its Hold) and reported as failed: cancelled."""
        with self._wake:
            armed = self.armed.get(sync_id)
            if armed is None:
                return False
            if not armed.submitted:
                del self.armed[sync_id]
                return True
        return armed.hold.cancel()

    def commanders(self) -> set[str]:
        """The commanders of the syncs armed (the dead-man watches them)."""
        with self._wake:
            return {a.commander for a in self.armed.values() if a.commander is not None}

    def cancel_commander(self, commander: str) -> list[str]:
        with self._wake:
            ids = [a.id for a in self.armed.values() if a.commander == commander]
        return [i for i in ids if self.cancel(i)]

    def cancel_all(self) -> list[str]:
        """Disarm every sync not yet sent (a stop); their ids."""
        with self._wake:
            ids = list(self.armed)
        return [i for i in ids if self.cancel(i)]

    def close(self) -> None:
        with self._wake:
            self._closed = True
            self._wake.notify()

    def lead_ns(self, armed: Armed) -> int:
        """How long before its fire time a sync goes to the link thread."""
        own = LEAD_NS + self.owner.job_ns() + 2 * self.owner.lateness.worst_ns()
        return max(own, armed.lead_ns)

    def run(self) -> None:
        enter_realtime()  # a sync handed to the link late is late (timing.py)
        with self._wake:
            while not self._closed:
                waiting = [a for a in self.armed.values() if not a.submitted]
                if not waiting:
                    self._wake.wait()
                    continue
                armed = min(waiting, key=lambda a: a.fire_ns)
                due = armed.fire_ns - self.lead_ns(armed)
                left = due - now_ns()
                if left > 0:
                    self._wake.wait(left / 1e9)
                    continue
                if armed.armed_ns < due:  # this thread meant to wake at ``due``
                    self.owner.lateness.observe(-left)
                armed.submitted, armed.queued_ns = True, now_ns()
                self._submit(armed)

    def _submit(self, armed: Armed) -> None:
        def done(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            with self._wake:
                self.armed.pop(armed.id, None)
            self.on_fired(armed, t0, t1, error)

        if not self.owner.submit(SYNC, armed.telegrams, done, at_ns=armed.fire_ns,
                                 max_late_ns=armed.max_late_ns, hold=armed.hold):
            self.armed.pop(armed.id, None)
            self.on_fired(armed, 0, 0, Refused("link_down", "the link went down before the "
                                               "deadline"))


__all__ = ["Armed", "SyncScheduler"]
