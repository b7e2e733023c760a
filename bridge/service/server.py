"""The bridge: one brick on the Zenoh network (keys: contract/keys.py).

Its parts, one concern each: the link owner (owner.py) runs every exchange with the
brick; the commands (commands.py), synchronized starts (sync.py) and the dead-man
(deadman.py) feed it; telemetry (telemetry.py) and the mailbox drain (drain.py) poll
through it. This module starts and stops them, answers ``info``, and publishes what
happens to the link as events.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from typing import Any

import zenoh

from ..._version import __version__
from ...tool import CommandError
from ..contract import keys
from ..contract.payloads import SyncFired
from ..link import Link
from ..protocol import decode_reply, encode_request
from ..protocol.codec import command
from ..protocol.jsonio import dumps
from ..protocol.vocab import MOTOR_PORTS
from ..zconf import LEASE_MS
from .clock import now_ns
from .commands import Commands
from .deadman import DeadMan, stop_telegrams
from .drain import Drain
from .files import Files
from .owner import SYNC, LinkOwner
from .sync import Armed, SyncScheduler
from .telemetry import Rates, Telemetry

log = logging.getLogger(__name__)
JSON = zenoh.Encoding.APPLICATION_JSON
STOP_S = 3.0  # stop() is done within this (a supervisor kills a bridge after 5 s)
STOP_MOTORS_S = 2.0  # of which at most this for the brake (or float) to go out


class Bridge:
    def __init__(self, session: zenoh.Session, brick: str, link_url: str,
                 rates: Rates | None = None, timeout: float = 1.0, dead_man: str = "brake",
                 on_exit: str = "brake", allow_destructive: bool = False,
                 lease_s: float = LEASE_MS / 1000, share: float | None = None) -> None:
        self.session, self.brick, self.url = session, keys.check_brick(brick), link_url
        self.rates = rates or Rates()
        self.on_exit = on_exit  # brake | float | leave: the motors when the bridge stops
        self.allow_destructive = allow_destructive  # DELETE USER FLASH, BOOT… on their keys
        self.owner = LinkOwner(link_url, self._link_up, self._link_down, timeout)
        self.sync = SyncScheduler(self.brick, self.owner, self._sync_fired)
        self.deadman = DeadMan(session, self.brick, self.owner, self.sync, dead_man, lease_s)
        self.stop_event = threading.Event()
        self.info: dict[str, Any] = {"brick": brick, "link": link_url, "bridge": __version__,
                                     "pid": os.getpid()}
        self._brick_token: Any = None
        self._started = False
        self.drain = Drain(session, self.brick, self.owner, self.event, self.rates.drain > 0)
        self.files = Files(self.brick, self.owner, self.event)
        self.commands = Commands(self.brick, self.owner, self.sync, self.deadman, self.drain,
                                 self.files, allow_destructive)
        self.telemetry = Telemetry(session, self.brick, self.owner, self.rates, self.drain,
                                   self.stop_event, share)

    # -- lifecycle -----------------------------------------------------------------

    def refuse_duplicate(self) -> None:
        """CommandError if another bridge holds this brick's ``@alive/bridge`` token."""
        replies = self.session.liveliness().get(keys.alive(self.brick, "bridge"), timeout=1.0)
        if any(r.ok is not None for r in replies):
            raise CommandError(f"another bridge already serves brick {self.brick!r} "
                               f"({keys.alive(self.brick, 'bridge')} is alive)")

    def start(self) -> None:
        self.refuse_duplicate()
        self._started = True
        self._bridge_token = self.session.liveliness().declare_token(
            keys.alive(self.brick, "bridge"))
        self._info = self.session.declare_queryable(keys.info(self.brick),
                                                    zenoh.handlers.FifoChannel(64))
        self.commands.start(self.session)
        self.owner.start()
        self.deadman.start()
        self.sync.start()
        self._info_thread = threading.Thread(target=self._serve_info, name="info", daemon=True)
        self._info_thread.start()
        self.telemetry.start()

    def stop(self) -> None:
        """Stop serving within STOP_S, in an order that leaves no motor running by mistake:
        commands and syncs end first, then the motors are braked or floated (``on_exit``;
        ``leave`` leaves them), ``event/stopped`` says how that went and every thread of
        the bridge has ended: the session can close (a thread still inside a Zenoh call
        when the interpreter finalizes aborts the process)."""
        self.stop_event.set()
        if not self._started:  # refused as a duplicate: nothing of it runs
            return
        deadline = time.monotonic() + STOP_S

        def left() -> float:
            return max(0.0, deadline - time.monotonic())

        self.commands.close(left())  # no command after the brake
        self.sync.close()
        self.deadman.close()
        body = self._stop_motors(min(STOP_MOTORS_S, left()))
        self.owner.stop(left())
        if getattr(self, "_info", None) is not None:
            self._info.undeclare()
        for thread in (getattr(self, "_info_thread", None), self.telemetry, self.sync,
                       self.deadman):
            if thread is not None and thread.is_alive():
                thread.join(left())
        self.event("stopped", body, final=True)

    def _stop_motors(self, timeout: float) -> dict[str, Any]:
        """Brake or float every motor (``on_exit``): ``event/stopped``'s body."""
        body: dict[str, Any] = {"on_exit": self.on_exit, "result": "left"}
        if self.on_exit == "leave":
            return body
        sent = threading.Event()

        def done(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            body.update(result="sent" if error is None else "failed")
            if error is not None:
                body["error"] = str(error)
            sent.set()

        telegrams = stop_telegrams(list(range(len(MOTOR_PORTS))), self.on_exit)
        if not self.owner.submit(SYNC, telegrams, done):
            body.update(result="failed", error="the link is down")
        elif not sent.wait(timeout):
            body.update(result="failed", error=f"not sent within {timeout:.3g} s")
        return dict(body)

    # -- link up / down (run on the link thread) --------------------------------------

    def _link_up(self, link: Link) -> None:
        def ask(name: str) -> dict[str, Any]:  # timed: the first latency figures for sync
            t0 = time.perf_counter()
            reply = link.transact(encode_request(name)) or b""
            self.owner.rtts.append((time.perf_counter() - t0) * 1e3)
            return decode_reply(command(name), reply)

        fw, dev = ask("get_firmware_version"), ask("get_device_info")
        modes = self.commands.input_modes
        for port, mode in list(modes.items()):  # the query thread may add some
            link.transact(encode_request("set_input_mode", reply=False, port=port, **mode))
        self.info.update(link_type=link.type, firmware=fw, device=dev)
        self.files.link_up(link)  # what an upload cut off by the lost link left
        self.telemetry.link_up()
        self._brick_token = self.session.liveliness().declare_token(
            keys.alive(self.brick, "brick"))
        self.event("link_up", {"link": self.url, "type": link.type})
        self.drain.link_up()

    def _link_down(self, error: Exception) -> None:
        if self._brick_token is not None:
            self._brick_token.undeclare()
            self._brick_token = None
        self.event("link_lost", {"error": str(error)})

    def event(self, kind: str, body: dict[str, Any], final: bool = False) -> None:
        """``event/<kind>``; ``final``: the bridge's last word, sent at once and never
        dropped for congestion (the session closes next)."""
        extra = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": True} \
            if final else {}
        self.session.put(keys.event(self.brick, kind), dumps({**body, "t_ns": now_ns()}),
                         encoding=JSON, **extra)

    # -- synchronized starts (events from their thread), info ---------------------------

    def _sync_fired(self, armed: Armed, t0: int, t1: int, error: Exception | None) -> None:
        body: SyncFired = {"id": armed.id, "t_start_ns": armed.t_start_ns,
                           "fire_ns": armed.fire_ns, "latency_ns": armed.latency_ns,
                           "commands": len(armed.telegrams),
                           "lead_ns": armed.fire_ns - armed.queued_ns,
                           "result": "sent" if error is None else "failed"}
        if error is None:
            for wire in armed.motions:
                self.deadman.motion(wire, armed.commander)
            body.update(t_sent_ns=t0, t_last_ns=t1, late_ns=t0 - armed.fire_ns)
        else:
            body["error"] = str(error)
        self.event("sync", dict(body))

    def _serve_info(self) -> None:
        while True:
            try:
                query = self._info.handler.recv()
            except zenoh.ZError:
                return
            with query:
                body = {**self.info, "alive": self.owner.up.is_set(),
                        "link_stats": self.owner.stats(), "scheduling": self.owner.scheduling,
                        "telemetry": self.telemetry.budget.report()}
                query.reply(keys.info(self.brick), dumps(body), encoding=JSON)


__all__ = ["Bridge", "Rates"]
