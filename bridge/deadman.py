"""Dead-man control: the motors a commander started stop when its liveliness token goes.

Zenoh queries carry no sender identity, so a motion names its commander's
liveliness key (``"commander": "…"``). The first time a commander is named the
bridge subscribes to that token and checks it is alive; each port remembers the
last commander that set it running (a stop, or a motion without a commander,
clears it). When the token disappears (the process died, or its session lost
the network for longer than the lease) those ports are braked or floated.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from .owner import SYNC, LinkOwner
from .protocol import Mode, Refused, RunState, ValidationError, encode_request

log = logging.getLogger(__name__)
ACTIONS = ("brake", "float", "off")
ALL_PORTS = 0xFF


def stop_telegrams(ports: list[int], action: str) -> tuple[bytes, ...]:
    """No-reply SETOUTPUTSTATE telegrams that brake (hold position) or float ``ports``."""
    if action == "brake":
        fields = dict(power=0, mode=["MOTORON", "BRAKE", "REGULATED"],
                      regulation_mode="MOTOR_SPEED", run_state="RUNNING")
    else:
        fields = dict(power=0, mode=0, regulation_mode="IDLE", run_state="IDLE")
    return tuple(encode_request("set_output_state", reply=False, port=p, turn_ratio=0,
                                tacho_limit=0, **fields) for p in ports)


def is_running(wire: dict[str, Any]) -> bool:
    """Does this SETOUTPUTSTATE set its motor turning?"""
    return (wire["power"] != 0 and bool(wire["mode"] & Mode.MOTORON)
            and wire["run_state"] != RunState.MOTOR_RUN_STATE_IDLE)


class DeadMan(threading.Thread):
    def __init__(self, session: zenoh.Session, owner: LinkOwner, action: str,
                 on_stop: Callable[[str, list[int]], None]) -> None:
        super().__init__(name="dead-man", daemon=True)
        if action not in ACTIONS:
            raise ValueError(f"dead-man action {action!r}: expected one of {', '.join(ACTIONS)}")
        self.session, self.owner, self.action, self.on_stop = session, owner, action, on_stop
        self.ports: dict[int, str] = {}  # port -> commander that set it running
        self._watched: dict[str, Any] = {}  # commander -> liveliness subscriber
        self._gone: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._lock = threading.Lock()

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
                commander, lambda s: self._gone.put(str(s.key_expr))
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
        """Record who runs the ports of a SETOUTPUTSTATE about to be sent."""
        ports = (0, 1, 2) if wire["port"] == ALL_PORTS else (wire["port"],)
        with self._lock:
            for port in ports:
                if commander is not None and is_running(wire):
                    self.ports[port] = commander
                else:
                    self.ports.pop(port, None)

    def close(self) -> None:
        self._gone.put(None)

    def run(self) -> None:
        while (commander := self._gone.get()) is not None:
            with self._lock:
                sub = self._watched.pop(commander, None)
                ports = sorted(p for p, c in self.ports.items() if c == commander)
                for port in ports:
                    del self.ports[port]
            if sub is not None:
                sub.undeclare()
            (log.warning if ports else log.info)("commander %s is gone; %s ports %s",
                                                 commander, self.action, ports)
            if ports and self.action != "off":
                self.owner.submit(SYNC, stop_telegrams(ports, self.action), lambda *_: None)
            self.on_stop(commander, ports)
