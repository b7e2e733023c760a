"""The bridge: one brick on the Zenoh network (keys in keys.py).

Threads: the link owner (owner.py) runs every exchange with the brick; one
query thread takes commands off a FIFO channel, checks them and queues them
(bad input is answered at once); a ticker queues telemetry polls (a poll
still pending is not queued again), KEEPALIVE and the mailbox drain
(drain.py). Replies, publications and errors are sent from the link thread
right after the exchange, so no Zenoh callback ever does I/O.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from nxtfleet import __version__

from . import keys
from .clock import now_ns
from .deadman import DeadMan, is_running, stop_telegrams
from .display import DisplayPoll
from .drain import PROGRAM_POLL_S, Drain
from .gate import destructive_request, raw_telegram
from .link import Link
from .owner import MOTOR, POLL, SYNC, USER, LinkOwner, later
from .protocol import (
    NxtError,
    Refused,
    StatusError,
    build_request,
    coerce_fields,
    decode_reply,
    encode_request,
)
from .protocol.codec import command
from .protocol.jsonio import check_size, dumps, parse_request, reply_json
from .sync import Armed, SyncScheduler
from .tool import CommandError
from .zconf import LEASE_MS

log = logging.getLogger(__name__)
MOTOR_COMMANDS = {"set_output_state", "reset_motor_position"}
MAX_QUEUED = 512  # user commands waiting for the link; more are refused as busy
KEEPALIVE_S = 60.0
LS_TYPES = (0x0A, 0x0B)  # LOWSPEED, LOWSPEED_9V: an I2C sensor (the ultrasonic)
LS_STATUS, LS_READ = command("ls_get_status"), command("ls_read")
LS_TELEGRAMS = [(encode_request("ls_write", reply=True, port=p, tx_data=bytes([0x02, 0x42]),
                                rx_data_length=1),
                 encode_request("ls_get_status", port=p), encode_request("ls_read", port=p))
                for p in range(4)]
LS_POLL_S, LS_TRIES = 0.002, 25  # an I2C byte takes a few ms on the wire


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
    display: float = 0.0  # screen reads per second (display.py; 15 telegrams over USB)


def error_json(error: Exception) -> bytes:
    if isinstance(error, NxtError):
        return dumps(error.to_json())
    return dumps({"status": None, "error": "internal_error", "message": str(error)})


class Bridge:
    def __init__(self, session: zenoh.Session, brick: str, link_url: str,
                 rates: Rates | None = None, timeout: float = 1.0, dead_man: str = "brake",
                 on_exit: str = "brake", allow_destructive: bool = False,
                 lease_s: float = LEASE_MS / 1000) -> None:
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
        self.input_modes: dict[int, dict[str, int]] = {}  # re-applied after a reconnect
        self._pending: set[str] = set()  # telemetry polls queued and not done
        self._brick_token: Any = None
        self._lock = threading.Lock()
        self.drain = Drain(session, self.brick, self.owner, self._event, self.rates.drain > 0)

    # -- lifecycle -----------------------------------------------------------------

    def refuse_duplicate(self) -> None:
        """CommandError if another bridge holds this brick's ``@alive/bridge`` token."""
        replies = self.session.liveliness().get(keys.alive(self.brick, "bridge"), timeout=1.0)
        if any(r.ok is not None for r in replies):
            raise CommandError(f"another bridge already serves brick {self.brick!r} "
                               f"({keys.alive(self.brick, 'bridge')} is alive)")

    def start(self) -> None:
        self.refuse_duplicate()
        self._bridge_token = self.session.liveliness().declare_token(
            keys.alive(self.brick, "bridge"))
        self._cmds = self.session.declare_queryable(keys.cmd(self.brick),
                                                    zenoh.handlers.FifoChannel(4096))
        self._info = self.session.declare_queryable(keys.info(self.brick),
                                                    zenoh.handlers.FifoChannel(64))
        self.owner.start()
        self.deadman.start()
        self.sync.start()
        self._threads = [threading.Thread(target=t, name=t.__name__, daemon=True)
                         for t in (self._serve_commands, self._serve_info, self._tick)]
        for thread in self._threads:
            thread.start()

    def stop(self) -> None:
        """Stop serving; motors braked or floated first unless ``on_exit`` is ``leave``."""
        self.stop_event.set()
        self.sync.close()
        self.deadman.close()
        if self.on_exit != "leave":
            sent = threading.Event()
            if self.owner.submit(SYNC, stop_telegrams([0, 1, 2], self.on_exit),
                                 lambda *_: sent.set()):
                sent.wait(2.0)
        self.owner.stop()
        # end every thread before the session closes: one still inside a Zenoh call
        # while the interpreter shuts down aborts the process
        for queryable in (getattr(self, "_cmds", None), getattr(self, "_info", None)):
            if queryable is not None:
                queryable.undeclare()
        for thread in [*getattr(self, "_threads", []), self.sync, self.deadman]:
            if thread.is_alive():
                thread.join(timeout=2.0)

    # -- link up / down (run on the link thread) --------------------------------------

    def _link_up(self, link: Link) -> None:
        def ask(name: str) -> dict[str, Any]:  # timed: the first latency figures for sync
            t0 = time.perf_counter()
            reply = link.transact(encode_request(name)) or b""
            self.owner.rtts.append((time.perf_counter() - t0) * 1e3)
            return decode_reply(command(name), reply)

        fw, dev = ask("get_firmware_version"), ask("get_device_info")
        for port, mode in list(self.input_modes.items()):  # the query thread may add some
            link.transact(encode_request("set_input_mode", reply=False, port=port, **mode))
        self.info.update(link_type=link.type, firmware=fw, device=dev)
        with self._lock:
            self._pending.clear()
        self._brick_token = self.session.liveliness().declare_token(
            keys.alive(self.brick, "brick"))
        self._event("link_up", {"link": self.url, "type": link.type})
        self.drain.link_up()

    def _link_down(self, error: Exception) -> None:
        if self._brick_token is not None:
            self._brick_token.undeclare()
            self._brick_token = None
        self._event("link_lost", {"error": str(error)})

    def _event(self, kind: str, body: dict[str, Any]) -> None:
        self.session.put(keys.event(self.brick, kind), dumps({**body, "t_ns": now_ns()}),
                         encoding=zenoh.Encoding.APPLICATION_JSON)

    # -- commands ------------------------------------------------------------------

    def _serve_commands(self) -> None:
        while True:
            try:
                query = self._cmds.handler.recv()  # the handler: undeclare may run meanwhile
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
        raw = name == "raw"  # raw bytes in and out
        try:
            check_size(name, len(query.payload) if query.payload is not None else 0)
            payload = query.payload.to_bytes() if query.payload is not None else b""
            if name == "sync":
                if not self.owner.up.is_set():
                    raise self._link_down_error()
                ack = self.sync.arm(payload, lambda c: self.deadman.check("sync", c))
                self.deadman.wake()
                with query:
                    query.reply(keys.cmd(self.brick, name), dumps(ack),
                                encoding=zenoh.Encoding.APPLICATION_JSON)
                return
            gated = destructive_request(self.brick, name, payload, self.allow_destructive)
            if raw or gated is not None:  # a destructive command's own telegram: raw too
                telegram, priority, raw = gated or raw_telegram(self.brick, payload), USER, True
            else:
                cmd, fields, envelope = parse_request(name, payload)
                wire = coerce_fields(cmd, fields)
                telegram = build_request(cmd, wire, envelope.get("reply"))
                priority = MOTOR if name in MOTOR_COMMANDS else USER
                commander = envelope.get("commander")
                if commander is not None and (name != "set_output_state" or is_running(wire)):
                    self.deadman.check(name, commander)  # a stop is never refused
                if name == "set_output_state":
                    self.deadman.motion(wire, commander)
                if name == "set_input_mode":  # remembered, to re-apply after a reconnect
                    self.input_modes[wire["port"]] = {"sensor_type": wire["sensor_type"],
                                                      "sensor_mode": wire["sensor_mode"]}
            if priority == USER and self.owner.depth() >= MAX_QUEUED:
                raise Refused("busy", f"{MAX_QUEUED} commands already wait for the link")
        except NxtError as e:
            with query:
                query.reply_err(error_json(e))
            return

        key = keys.cmd(self.brick, name)  # its own key: a wildcard query gets one reply each

        def done(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            self.drain.observe(telegram, reply)  # does a program run? (the drain's cue)
            with query:
                if error is not None:
                    query.reply_err(error_json(error))
                elif raw:
                    query.reply(key, reply or b"")
                else:
                    try:
                        out = (b"{}" if reply is None
                               else dumps(reply_json(decode_reply(command(name), reply))))
                    except NxtError as e:
                        query.reply_err(error_json(e))
                        return
                    query.reply(key, out, encoding=zenoh.Encoding.APPLICATION_JSON)

        if not self.owner.submit(priority, telegram, done):
            with query:
                query.reply_err(error_json(self._link_down_error()))

    def _link_down_error(self) -> Refused:
        return Refused("link_down", f"brick {self.brick!r} is not connected ({self.url}); "
                       "reconnecting")

    # -- synchronized starts and dead-man (events from their threads) ------------------

    def _sync_fired(self, armed: Armed, t0: int, t1: int, error: Exception | None) -> None:
        body: dict[str, Any] = {"id": armed.id, "t_start_ns": armed.t_start_ns,
                                "fire_ns": armed.fire_ns, "latency_ns": armed.latency_ns,
                                "commands": len(armed.telegrams)}
        if error is None:
            for wire in armed.motions:
                self.deadman.motion(wire, armed.commander)
            body.update(result="sent", t_sent_ns=t0, t_last_ns=t1, late_ns=t0 - armed.fire_ns)
        else:
            body.update(result="failed", error=str(error))
        self._event("sync", body)

    def _serve_info(self) -> None:
        while True:
            try:
                query = self._info.handler.recv()
            except zenoh.ZError:
                return
            with query:
                body = {**self.info, "alive": self.owner.up.is_set(),
                        "link_stats": self.owner.stats()}
                query.reply(keys.info(self.brick), dumps(body),
                            encoding=zenoh.Encoding.APPLICATION_JSON)

    # -- telemetry, keepalive, mailbox drain ----------------------------------------

    def _polls(self) -> list[tuple[float, Callable[[], None]]]:
        """(rate, action) of every periodic job; telegrams and publishers made once here."""
        r, brick = self.rates, self.brick

        def stream(name: str, key: str, port: str | None = None,
                   shape: Callable[[dict[str, Any]], dict[str, Any]] = dict) -> Callable[[], None]:
            pub = self.session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON)
            fields = {} if port is None else {"port": port}
            return self._poller(key, name, fields, lambda values, t_ns: pub.put(
                dumps({**shape(values), "t_ns": t_ns})))

        motors = [stream("get_output_state", keys.motor(brick, p), p) for p in r.motors]
        sensors = [self._sensor_stream(p) for p in r.sensors]
        battery = stream("get_battery_level", keys.battery(brick),
                         shape=lambda v: {"millivolts": v["voltage"]})
        link = self.session.declare_publisher(keys.link(brick),
                                              encoding=zenoh.Encoding.APPLICATION_JSON)
        return [
            (r.motor, lambda: [poll() for poll in motors]),
            (r.sensor, lambda: [poll() for poll in sensors]),
            (r.battery, battery),
            (r.link, lambda: link.put(dumps({**self.owner.stats(), "t_ns": now_ns()}))),
            (1 / KEEPALIVE_S, self._poller("keep_alive", "keep_alive", {}, lambda *_: None)),
            (1 / PROGRAM_POLL_S, self.drain.poll),
            (r.drain, self.drain.sweep),
            (r.display, DisplayPoll(self.session, brick, self.owner)),
        ]

    def _sensor_stream(self, port: str) -> Callable[[], None]:
        """GETINPUTVALUES of one port; on an LS port (an ultrasonic sensor) also its
        distance, read over I2C right after, published together as ``distance_cm``."""
        pub = self.session.declare_publisher(keys.sensor(self.brick, port),
                                             encoding=zenoh.Encoding.APPLICATION_JSON)
        index = int(port) - 1

        def on_values(values: dict[str, Any], t_ns: int) -> None:
            if values["sensor_type"] not in LS_TYPES:
                pub.put(dumps({**values, "t_ns": t_ns}))
                return
            self._distance(index, lambda cm: pub.put(dumps(
                {**values, **({} if cm is None else {"distance_cm": cm}), "t_ns": t_ns})))

        return self._poller(keys.sensor(self.brick, port), "get_input_values",
                            {"port": index}, on_values)

    def _distance(self, port: int, then: Callable[[int | None], None]) -> None:
        """One I2C read of the ultrasonic sensor's distance (address 0x02, register 0x42):
        LSWRITE, LSGETSTATUS until the byte is there (checked every LS_POLL_S), LSREAD."""
        def fail(*_: Any) -> None:
            then(None)

        def read(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            try:
                data = decode_reply(LS_READ, reply or b"")["rx_data"]
            except NxtError:
                data = b""
            then(data[-1] if error is None and data else None)

        def status(tries: int) -> None:
            def done(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
                try:
                    ready = decode_reply(LS_STATUS, reply or b"")["bytes_ready"]
                except NxtError:  # 0x20 pending; anything else ends the attempt below
                    ready = 0
                if error is None and ready >= 1:
                    self.owner.submit(POLL, LS_TELEGRAMS[port][2], read) or fail()
                elif error is None and tries > 0:
                    later(LS_POLL_S, status, tries - 1)
                else:
                    fail()
            self.owner.submit(POLL, LS_TELEGRAMS[port][1], done) or fail()

        def written(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            try:
                decode_reply(command("ls_write"), reply or b"")
            except NxtError:
                fail()
                return
            if error is not None:
                fail()
            else:
                later(LS_POLL_S, status, LS_TRIES)

        self.owner.submit(POLL, LS_TELEGRAMS[port][0], written) or fail()

    def _tick(self) -> None:
        streams = [(rate, action) for rate, action in self._polls() if rate > 0]
        if not streams:
            return
        due = [time.monotonic()] * len(streams)
        while not self.stop_event.is_set():
            if not self.owner.up.is_set():  # nothing is due while the link is down
                self.stop_event.wait(0.05)
                continue
            now = time.monotonic()
            for i, (rate, action) in enumerate(streams):
                if now >= due[i]:
                    due[i] = max(due[i] + 1 / rate, now)
                    try:
                        action()
                    except Exception:  # a bad sample must not end telemetry
                        log.exception("telemetry step failed")
            self.stop_event.wait(max(0.001, min(due) - time.monotonic()))

    def _poller(self, tag: str, name: str, fields: dict[str, Any],
                on_values: Callable[[dict[str, Any], int], None],
                on_status: Callable[[Any, int], None] | None = None) -> Callable[[], None]:
        """A job that polls one command; a poll still waiting for the link is not queued again.

        ``on_values(values, t_ns)`` gets the decoded reply and the time the brick was
        sampled (the middle of the exchange); ``on_status`` a brick's StatusError.
        """
        cmd = command(name)
        telegram = encode_request(name, reply=True, **fields)

        def done(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            with self._lock:
                self._pending.discard(tag)
            if error is not None or reply is None:
                return
            try:
                values = decode_reply(cmd, reply)
            except StatusError as e:
                if on_status is not None:
                    on_status(e, t1)
                return
            except NxtError as e:
                log.warning("%s: bad reply to %s: %s", self.brick, name, e)
                return
            on_values(values, (t0 + t1) // 2)

        def poll() -> None:
            with self._lock:
                if tag in self._pending:
                    return
                self._pending.add(tag)
            if not self.owner.submit(POLL, telegram, done):
                with self._lock:
                    self._pending.discard(tag)

        return poll


__all__ = ["Bridge", "Rates"]
