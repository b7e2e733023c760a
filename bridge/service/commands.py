"""The bridge's commands: ``nxt/<brick>/@cmd/<command>``, ``@cmd/raw``, ``@cmd/sync``,
``@cmd/stop``.

One thread takes queries off a FIFO channel, checks them and queues their telegrams on
the link (bad input is answered at once, never queued); the reply is sent from the link
thread right after the exchange, so no Zenoh callback does I/O.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import zenoh

from ..contract import keys, payloads
from ..protocol import (
    NxtError,
    Refused,
    ValidationError,
    build_request,
    coerce_fields,
    decode_reply,
    encode_request,
)
from ..protocol.codec import command
from ..protocol.jsonio import check_size, dumps, parse_request, reply_json
from ..protocol.vocab import ALL_MOTORS, BRAKE, MOTOR_PORTS, is_running
from .deadman import DeadMan, stop_telegrams
from .drain import Drain
from .files import OPERATIONS as FILE_OPERATIONS
from .files import Files
from .gate import destructive_request, raw_telegram
from .owner import MOTOR, SYNC, USER, LinkOwner
from .sync import SyncScheduler

log = logging.getLogger(__name__)
MOTOR_COMMANDS = {"set_output_state", "reset_motor_position"}
MAX_QUEUED = 512  # user commands waiting for the link; more are refused as busy
JSON = zenoh.Encoding.APPLICATION_JSON


def error_json(error: Exception) -> bytes:
    if isinstance(error, NxtError):
        return dumps(error.to_json())
    return dumps({"status": None, "error": "internal_error", "message": str(error)})


def link_down_error(brick: str, url: str) -> Refused:
    return Refused("link_down", f"brick {brick!r} is not connected ({url}); reconnecting")


def refuse(query: zenoh.Query, error: Exception) -> None:
    with query:
        query.reply_err(error_json(error))


class Commands:
    """Serves one brick's ``@cmd/*`` queryable: checked, then queued on its link."""

    def __init__(self, brick: str, owner: LinkOwner, sync: SyncScheduler, deadman: DeadMan,
                 drain: Drain, files: Files, allow_destructive: bool = False) -> None:
        self.brick, self.owner, self.sync, self.deadman = brick, owner, sync, deadman
        self.drain, self.files, self.allow_destructive = drain, files, allow_destructive
        self.input_modes: dict[int, dict[str, int]] = {}  # re-applied after a reconnect
        self._queryable: Any = None
        self._thread = threading.Thread(target=self._serve, name="commands", daemon=True)

    def start(self, session: zenoh.Session) -> None:
        self._queryable = session.declare_queryable(keys.cmd(self.brick),
                                                    zenoh.handlers.FifoChannel(4096))
        self._thread.start()

    def close(self, timeout: float = 2.0) -> None:
        """Undeclare and end the thread (before the session closes)."""
        if self._queryable is not None:
            self._queryable.undeclare()
        if self._thread.is_alive():
            self._thread.join(timeout)

    def _serve(self) -> None:
        while True:
            try:
                query = self._queryable.handler.recv()  # the handler: undeclare may run meanwhile
            except zenoh.ZError:
                return  # session closed
            try:
                self._command(query)
            except Exception as e:  # never let one query stop the service
                log.exception("query %s failed", query.key_expr)
                with query:
                    query.reply_err(error_json(e))

    def _stop(self, query: zenoh.Query, payload: bytes) -> None:
        """The stop button: disarm every sync, then (a STOPPROGRAM first with ``programs``,
        so no program turns a motor again) brake all three motors, at the link's top
        priority, ahead of anything queued. Answered once the telegrams are out."""
        try:
            programs = payloads.parse_stop(payload).get("programs", False)
        except ValueError as e:
            raise ValidationError("stop", "", str(e)) from None
        if not self.owner.up.is_set():
            raise link_down_error(self.brick, self.owner.url)
        cancelled = self.sync.cancel_all()
        self.deadman.motion({"port": ALL_MOTORS, **BRAKE}, None)  # no commander holds a port
        telegrams = stop_telegrams(list(range(len(MOTOR_PORTS))), "brake")
        if programs:
            telegrams = (encode_request("stop_program", reply=False), *telegrams)
        reply: payloads.Stopped = {"braked": list(MOTOR_PORTS), "cancelled_syncs": cancelled,
                                   "program_stopped": programs}

        def done(_: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            with query:
                if error is not None:
                    query.reply_err(error_json(error))
                else:
                    query.reply(keys.cmd(self.brick, "stop"), dumps(reply), encoding=JSON)

        if not self.owner.submit(SYNC, telegrams, done):
            raise link_down_error(self.brick, self.owner.url)

    def _command(self, query: zenoh.Query) -> None:
        key = keys.parse(query.key_expr)
        name = key.name if key is not None else ""
        deadman = self.deadman
        try:
            check_size(name, len(query.payload) if query.payload is not None else 0)
            payload = query.payload.to_bytes() if query.payload is not None else b""
            if name == "sync":
                if not self.owner.up.is_set():
                    raise link_down_error(self.brick, self.owner.url)
                ack = self.sync.arm(payload, lambda c: deadman.check("sync", c))
                deadman.wake()
                with query:
                    query.reply(keys.cmd(self.brick, name), dumps(ack), encoding=JSON)
                return
            if name == "stop":
                self._stop(query, payload)
                return
            if name in FILE_OPERATIONS:  # whole files: an exchange on the link (files.py)
                self.files.serve(query, name, payload, refuse,
                                 lambda: link_down_error(self.brick, self.owner.url))
                return
            link_type = self.owner.link_type()  # telegrams as large as the link carries
            raw = name == "raw"  # raw bytes in and out
            gated = destructive_request(self.brick, name, payload, self.allow_destructive)
            if raw or gated is not None:  # a destructive command's own telegram: raw too
                telegram, priority, raw = (gated or raw_telegram(self.brick, payload, link_type),
                                           USER, True)
            else:
                cmd, fields, envelope = parse_request(name, payload)
                wire = coerce_fields(cmd, fields)
                telegram = build_request(cmd, wire, envelope.get("reply"), link_type)
                priority = MOTOR if name in MOTOR_COMMANDS else USER
                commander = envelope.get("commander")
                if commander is not None and (name != "set_output_state" or is_running(wire)):
                    deadman.check(name, commander)  # a stop is never refused
                if name == "set_output_state":
                    deadman.motion(wire, commander)
                if name == "set_input_mode":  # remembered, to re-apply after a reconnect
                    self.input_modes[wire["port"]] = {"sensor_type": wire["sensor_type"],
                                                      "sensor_mode": wire["sensor_mode"]}
            if priority == USER and self.owner.depth() >= MAX_QUEUED:
                raise Refused("busy", f"{MAX_QUEUED} commands already wait for the link")
        except NxtError as e:
            refuse(query, e)
            return
        self.files.forget(telegram)  # a file it may change is no longer known

        reply_key = keys.cmd(self.brick, name)  # its own key: a wildcard query gets one each

        def done(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            self.drain.observe(telegram, reply)  # does a program run? (its cue)
            with query:
                if error is not None:
                    query.reply_err(error_json(error))
                elif raw:
                    query.reply(reply_key, reply or b"")
                else:
                    try:
                        out = (b"{}" if reply is None
                               else dumps(reply_json(decode_reply(command(name), reply))))
                    except NxtError as e:
                        query.reply_err(error_json(e))
                        return
                    query.reply(reply_key, out, encoding=JSON)

        if not self.owner.submit(priority, telegram, done):
            with query:
                query.reply_err(error_json(link_down_error(self.brick, self.owner.url)))
