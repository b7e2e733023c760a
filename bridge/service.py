"""The bridge: one brick on the Zenoh network (keys in keys.py).

Threads: the link owner (owner.py) runs every exchange with the brick; one
query thread takes commands off a FIFO channel, checks them and queues them
(bad input is answered at once); a ticker queues telemetry polls (a poll
still pending is not queued again), KEEPALIVE and the mailbox drain. Replies,
publications and errors are sent from the link thread right after the
exchange, so no Zenoh callback ever does I/O.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from . import keys
from .link import Link
from .owner import MOTOR, POLL, USER, LinkOwner
from .protocol import (
    NxtError,
    StatusError,
    ValidationError,
    coerce_fields,
    decode_reply,
    encode_request,
)
from .protocol.codec import command
from .protocol.jsonio import dumps, parse_request, reply_json
from .protocol.spec import MAX_TELEGRAM, NO_REPLY

log = logging.getLogger(__name__)
VERSION = "0.1.0"
MOTOR_COMMANDS = {"set_output_state", "reset_motor_position"}
MAX_QUEUED = 512  # user commands waiting for the link; more are refused as busy
KEEPALIVE_S = 60.0
NO_PROGRAM, EMPTY = 0xEC, 0x40
POLLS = {"motor": "get_output_state", "sensor": "get_input_values",
         "battery": "get_battery_level", "keep_alive": "keep_alive",
         "program": "get_current_program_name"}


@dataclass
class Rates:
    """Telemetry rates in Hz (0 turns a stream off)."""

    motor: float = 10.0
    sensor: float = 10.0
    battery: float = 0.2
    link: float = 1.0
    drain: float = 20.0  # mailbox sweeps of response boxes 10-19 per second
    motors: tuple[str, ...] = keys.MOTOR_PORTS
    sensors: tuple[str, ...] = keys.SENSOR_PORTS


def error_json(error: Exception) -> bytes:
    if isinstance(error, NxtError):
        return dumps(error.to_json())
    return dumps({"status": None, "error": "internal_error", "message": str(error)})


class Bridge:
    def __init__(self, session: zenoh.Session, brick: str, link_url: str,
                 rates: Rates | None = None, timeout: float = 1.0) -> None:
        self.session, self.brick, self.url = session, keys.check_brick(brick), link_url
        self.rates = rates or Rates()
        self.owner = LinkOwner(link_url, self._link_up, self._link_down, timeout)
        self.stop_event = threading.Event()
        self.info: dict[str, Any] = {"brick": brick, "link": link_url, "bridge": VERSION}
        self.input_modes: dict[int, dict[str, int]] = {}  # re-applied after a reconnect
        self._pending: set[str] = set()  # telemetry polls queued and not done
        self._brick_token: Any = None
        self._lock = threading.Lock()
        self._program_running = False
        self._threads: list[threading.Thread] = []

    # -- lifecycle -----------------------------------------------------------------

    def refuse_duplicate(self) -> None:
        """SystemExit if another bridge holds this brick's ``@alive/bridge`` token."""
        replies = self.session.liveliness().get(keys.alive(self.brick, "bridge"), timeout=1.0)
        if any(r.ok is not None for r in replies):
            raise SystemExit(f"nxtfleet bridge: another bridge already serves brick "
                             f"{self.brick!r} ({keys.alive(self.brick, 'bridge')} is alive)")

    def start(self) -> None:
        self.refuse_duplicate()
        self._bridge_token = self.session.liveliness().declare_token(
            keys.alive(self.brick, "bridge"))
        self._cmds = self.session.declare_queryable(keys.cmd(self.brick),
                                                    zenoh.handlers.FifoChannel(4096))
        self._info = self.session.declare_queryable(keys.info(self.brick),
                                                    zenoh.handlers.FifoChannel(64))
        self.owner.start()
        for target in (self._serve_commands, self._serve_info, self._tick):
            t = threading.Thread(target=target, name=target.__name__, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self.stop_event.set()
        self.owner.stop()

    # -- link up / down (run on the link thread) --------------------------------------

    def _link_up(self, link: Link) -> None:
        fw = decode_reply(command("get_firmware_version"),
                          link.transact(encode_request("get_firmware_version")) or b"")
        dev = decode_reply(command("get_device_info"),
                           link.transact(encode_request("get_device_info")) or b"")
        for port, mode in self.input_modes.items():
            link.transact(encode_request("set_input_mode", reply=False, port=port, **mode))
        self.info.update(link_type=link.type, firmware=fw, device=dev)
        with self._lock:
            self._pending.clear()
        self._brick_token = self.session.liveliness().declare_token(
            keys.alive(self.brick, "brick"))
        self._event("link_up", {"link": self.url, "type": link.type})

    def _link_down(self, error: Exception) -> None:
        if self._brick_token is not None:
            self._brick_token.undeclare()
            self._brick_token = None
        self._event("link_lost", {"error": str(error)})

    def _event(self, kind: str, body: dict[str, Any]) -> None:
        self.session.put(keys.event(self.brick, kind), dumps({**body, "t_ns": time.time_ns()}),
                         encoding=zenoh.Encoding.APPLICATION_JSON)

    # -- commands ------------------------------------------------------------------

    def _serve_commands(self) -> None:
        while True:
            try:
                query = self._cmds.recv()
            except zenoh.ZError:
                return  # session closed
            try:
                self._command(query)
            except Exception as e:  # never let one query stop the service
                log.exception("query %s failed", query.key_expr)
                with query:
                    query.reply_err(error_json(e))

    def _command(self, query: zenoh.Query) -> None:
        name = str(query.key_expr).rsplit("/", 1)[-1]
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            if name == "raw":
                telegram, priority = self._raw_telegram(payload), USER
            elif name == "sync":
                raise ValidationError("sync", "", "synchronized start is not available yet")
            else:
                cmd, fields, envelope = parse_request(name, payload)
                telegram = encode_request(name, reply=envelope.get("reply"), **fields)
                priority = MOTOR if name in MOTOR_COMMANDS else USER
                if name == "set_input_mode":
                    wire = coerce_fields(cmd, fields)
                    self.input_modes[wire["port"]] = {"sensor_type": wire["sensor_type"],
                                                      "sensor_mode": wire["sensor_mode"]}
        except ValidationError as e:
            with query:
                query.reply_err(error_json(e))
            return
        if priority == USER and self.owner.depth() >= MAX_QUEUED:
            with query:
                query.reply_err(dumps({"status": None, "error": "busy", "message":
                                       f"{MAX_QUEUED} commands already wait for the link"}))
            return

        def done(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            with query:
                if error is not None:
                    query.reply_err(error_json(error))
                elif name == "raw":
                    query.reply(query.key_expr, reply or b"")
                elif reply is None:
                    query.reply(query.key_expr, b"{}", encoding=zenoh.Encoding.APPLICATION_JSON)
                else:
                    try:
                        out = dumps(reply_json(decode_reply(command(name), reply)))
                    except NxtError as e:
                        query.reply_err(error_json(e))
                        return
                    query.reply(query.key_expr, out, encoding=zenoh.Encoding.APPLICATION_JSON)

        if not self.owner.submit(priority, telegram, done):
            with query:
                query.reply_err(dumps({"status": None, "error": "link_down",
                                       "message": f"brick {self.brick!r} is not connected "
                                                  f"({self.url}); reconnecting"}))

    @staticmethod
    def _raw_telegram(payload: bytes) -> bytes:
        if not 2 <= len(payload) <= MAX_TELEGRAM:
            raise ValidationError("raw", "", f"a telegram is 2..{MAX_TELEGRAM} bytes, "
                                             f"got {len(payload)}")
        if payload[0] & ~NO_REPLY not in (0x00, 0x01):
            raise ValidationError("raw", "", f"type byte 0x{payload[0]:02X} is not a command "
                                             "(0x00, 0x01, 0x80, 0x81)")
        return payload

    def _serve_info(self) -> None:
        while True:
            try:
                query = self._info.recv()
            except zenoh.ZError:
                return
            with query:
                body = {**self.info, "alive": self.owner.up.is_set(),
                        "link_stats": self.owner.stats()}
                query.reply(keys.info(self.brick), json.dumps(body),
                            encoding=zenoh.Encoding.APPLICATION_JSON)

    # -- telemetry, keepalive, mailbox drain ----------------------------------------

    def _tick(self) -> None:
        r = self.rates
        streams: list[tuple[float, Any]] = [
            (r.motor, lambda: [self._poll("motor", p) for p in r.motors]),
            (r.sensor, lambda: [self._poll("sensor", p) for p in r.sensors]),
            (r.battery, lambda: self._poll("battery", "")),
            (r.link, self._publish_link),
            (1 / KEEPALIVE_S, lambda: self._poll("keep_alive", "")),
            (1.0, lambda: self._poll("program", "")),
            (r.drain, self._drain),
        ]
        due = [time.monotonic()] * len(streams)
        while not self.stop_event.is_set():
            now = time.monotonic()
            for i, (rate, action) in enumerate(streams):
                if rate > 0 and now >= due[i]:
                    due[i] = max(due[i] + 1 / rate, now)
                    if self.owner.up.is_set():
                        try:
                            action()
                        except Exception:  # a bad sample must not end telemetry
                            log.exception("telemetry step failed")
            self.stop_event.wait(max(0.001, min(due) - time.monotonic()))

    def _poll(self, kind: str, port: str) -> None:
        tag = f"{kind}/{port}"
        with self._lock:
            if tag in self._pending:
                return  # the last poll has not run yet: coalesce
            self._pending.add(tag)
        name = POLLS[kind]
        fields = {"port": port} if kind == "motor" else {"port": f"S{port}"} \
            if kind == "sensor" else {}

        def done(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            with self._lock:
                self._pending.discard(tag)
            if error is not None or reply is None:
                return
            try:
                values = decode_reply(command(name), reply)
            except StatusError as e:
                if kind == "program":
                    self._program_running = e.status != NO_PROGRAM and self._program_running
                return
            except NxtError:
                return
            if kind == "program":
                self._program_running = True
                return
            sample = {**values, "t_ns": (t0 + t1) // 2}
            key = {"motor": keys.motor(self.brick, port), "sensor": keys.sensor(self.brick, port),
                   "battery": keys.battery(self.brick)}.get(kind)
            if kind == "battery":
                sample = {"millivolts": values["voltage"], "t_ns": sample["t_ns"]}
            if key:
                self.session.put(key, dumps(sample), encoding=zenoh.Encoding.APPLICATION_JSON)

        self.owner.submit(POLL, encode_request(name, reply=True, **fields), done)

    def _publish_link(self) -> None:
        self.session.put(keys.link(self.brick),
                         dumps({**self.owner.stats(), "t_ns": time.time_ns()}),
                         encoding=zenoh.Encoding.APPLICATION_JSON)

    def _drain(self) -> None:
        """One sweep of response boxes 10-19 (MESSAGEREAD remote 10+k -> local k, remove)."""
        if not self._program_running:
            return
        with self._lock:
            if "drain" in self._pending:
                return
            self._pending.add("drain")
        self._drain_box(0)

    def _drain_box(self, k: int) -> None:
        telegram = encode_request("message_read", remote_inbox=10 + k, local_inbox=k,
                                  remove=True)

        def done(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            if error is not None or reply is None:
                self._end_drain()
                return
            try:
                message = decode_reply(command("message_read"), reply)["message"]
            except StatusError as e:
                if e.status == NO_PROGRAM:
                    self._program_running = False
                    self._end_drain()
                elif k < 9:
                    self._drain_box(k + 1)
                else:
                    self._end_drain()
                return
            except NxtError:
                self._end_drain()
                return
            self.session.put(keys.mailbox(self.brick, 10 + k), message,
                             attachment=str(t1).encode())
            self._drain_box(k)  # the same box again until it is empty: keeps order

        if not self.owner.submit(POLL, telegram, done):
            self._end_drain()

    def _end_drain(self) -> None:
        with self._lock:
            self._pending.discard("drain")


__all__ = ["Bridge", "Rates"]
