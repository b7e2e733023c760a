"""Telemetry: the periodic jobs of a bridge, queued on the link at the lowest priorities.

A ticker thread runs each job at its rate: motor and sensor state, battery and the LCD
(SAMPLE priority, fitted to the link by budget.py: their rates are targets the link's
measured capacity allows, at most the configured ones), link statistics, KEEPALIVE (well
inside the brick's sleep timer) and the mailbox drain's program poll and sweeps (POLL
priority, never slowed: a message the drain is late for can be lost). A poll still
waiting for the link is not queued again, so late polls coalesce instead of piling up.
An ultrasonic sensor's distance is read over I2C right after its GETINPUTVALUES
(protocol/exchange.py ``ls_query``, one telegram per turn of the queue) and published
with it. ``state/link`` carries each sampled stream's configured, target and achieved
rate (payloads.LinkState).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from ..contract import keys, payloads
from ..protocol import NxtError, StatusError, decode_reply, encode_request
from ..protocol.codec import command
from ..protocol.enums import SensorType
from ..protocol.exchange import ls_query
from ..protocol.jsonio import dumps
from ..protocol.vocab import COLORS, LS_TYPES, ULTRASONIC_ADDRESS, ULTRASONIC_DISTANCE
from .budget import REFIT_S, Budget, Stream
from .clock import now_ns
from .display import DisplayPoll
from .drain import PROGRAM_POLL_S, Drain
from .owner import POLL, SAMPLE, LinkOwner

log = logging.getLogger(__name__)
KEEPALIVE_S = 60.0
DISTANCE = bytes((ULTRASONIC_ADDRESS, ULTRASONIC_DISTANCE))  # LSWRITE: read the distance
JSON = zenoh.Encoding.APPLICATION_JSON
UNBUDGETED = ("drain", "poll")  # the accounts of the jobs that run at their own rates


@dataclass
class Rates:
    """Telemetry rates in Hz (0 turns a stream off)."""

    motor: float = 10.0
    sensor: float = 10.0
    battery: float = 0.2
    link: float = 1.0
    drain: float = 20.0  # mailbox sweeps of response boxes 10-19 per second
    motors: tuple[str, ...] = keys.MOTOR_KEYS
    sensors: tuple[str, ...] = keys.SENSOR_KEYS
    display: float = 0.0  # screen reads per second (display.py; 15 telegrams over USB)


class Telemetry(threading.Thread):
    def __init__(self, session: zenoh.Session, brick: str, owner: LinkOwner, rates: Rates,
                 drain: Drain, stop: threading.Event, share: float | None = None) -> None:
        super().__init__(name="telemetry", daemon=True)
        self.session, self.brick, self.owner, self.rates = session, brick, owner, rates
        self.drain, self.stop = drain, stop
        self._pending: set[str] = set()  # polls queued and not done
        self._lock = threading.Lock()
        r = rates
        self.budget = Budget(
            brick, [Stream("motor", r.motor, len(r.motors)),
                    Stream("sensor", r.sensor, len(r.sensors)),
                    Stream("battery", r.battery), Stream("display", r.display)],
            owner.busy, lambda: owner.stats()["rtt_ms_median"],
            lambda: owner.link.type if owner.link is not None else "?",
            **({} if share is None else {"share": share}))

    def link_up(self) -> None:
        with self._lock:
            self._pending.clear()

    def run(self) -> None:
        jobs = [(name, rate, action) for name, rate, action in self._jobs() if rate > 0]
        if not jobs:
            return
        stop, budget = self.stop, self.budget
        due = [time.monotonic()] * len(jobs)
        refit = 0.0  # the first as soon as the link is up: a guess from its round trips
        while not stop.is_set():
            if not self.owner.up.is_set():  # nothing is due while the link is down
                stop.wait(0.05)
                continue
            now = time.monotonic()
            if now >= refit:
                budget.refit(UNBUDGETED)
                refit = max(refit + REFIT_S, now)
            for i, (name, rate, action) in enumerate(jobs):
                if now >= due[i]:
                    rate = budget.target(name) if name in budget.streams else rate
                    due[i] = max(due[i] + 1 / rate, now)
                    try:
                        action()
                    except Exception:  # a bad sample must not end telemetry
                        log.exception("telemetry step failed")
            wake = min(*due, refit)
            left = wake - time.monotonic()
            if not stop.wait(max(0.001, left)) and left > 0:  # how late this host wakes
                self.owner.lateness.observe(int((time.monotonic() - wake) * 1e9))  # us

    def _jobs(self) -> list[tuple[str, float, Callable[[], None]]]:
        """(stream, rate, action) of every periodic job; telegrams and publishers made once
        here. A stream the budget knows runs at its target instead of the rate."""
        r, brick, drain = self.rates, self.brick, self.drain

        def stream(account: str, name: str, key: str, fields: dict[str, Any],
                   shape: Callable[[dict[str, Any], int], Any]) -> Callable[[], None]:
            pub = self.session.declare_publisher(key, encoding=JSON)
            return self._poller(key, name, fields, lambda values, t_ns, finished: (
                pub.put(dumps(shape(values, t_ns))), finished()), account)

        motors = [stream("motor", "get_output_state", keys.motor(brick, p),
                         {"port": keys.MOTOR_KEYS.index(p)}, payloads.sample) for p in r.motors]
        sensors = [self._sensor_stream(p) for p in r.sensors]
        battery = stream("battery", "get_battery_level", keys.battery(brick), {},
                         lambda v, t_ns: payloads.battery(v["voltage"], t_ns))
        link = self.session.declare_publisher(keys.link(brick), encoding=JSON)
        return [
            ("motor", r.motor, lambda: [poll() for poll in motors]),
            ("sensor", r.sensor, lambda: [poll() for poll in sensors]),
            ("battery", r.battery, battery),
            ("link", r.link, lambda: link.put(dumps(payloads.link_state(
                self.owner.stats(), self.budget.report(), now_ns())))),
            ("keep_alive", 1 / KEEPALIVE_S, self._poller(
                "keep_alive", "keep_alive", {}, lambda _v, _t, finished: finished(), "poll")),
            ("program", 1 / PROGRAM_POLL_S, drain.poll),
            ("drain", r.drain, drain.sweep),
            ("display", r.display, DisplayPoll(self.session, brick, self.owner,
                                               lambda: self.budget.sampled("display"))),
        ]

    def _sensor_stream(self, port: str) -> Callable[[], None]:
        """GETINPUTVALUES of one port; on an LS port (an ultrasonic sensor) also its
        distance, read over I2C right after, published together as ``distance_cm``; a
        colour sensor's colour (COLORFULL) by name too, as ``color``."""
        key = keys.sensor(self.brick, port)
        pub = self.session.declare_publisher(key, encoding=JSON)

        def on_values(values: dict[str, Any], t_ns: int, finished: Callable[[], None]) -> None:
            if values["sensor_type"] == SensorType.COLORFULL and values["valid"]:
                values = {**values, "color": COLORS.get(values["scaled_value"], "none")}
            if values["sensor_type"] not in LS_TYPES:
                pub.put(dumps(payloads.sample(values, t_ns)))
                finished()
                return

            def measured(data: bytes | None, error: Exception | None) -> None:
                extra = {"distance_cm": data[0]} if data else {}  # none if the read failed
                pub.put(dumps(payloads.sample({**values, **extra}, t_ns)))
                finished()

            index = values["port"]
            if not self.owner.run_exchange(SAMPLE, ls_query(index, DISTANCE, 1), measured,
                                           account="sensor"):
                finished()

        return self._poller(key, "get_input_values",
                            {"port": keys.SENSOR_KEYS.index(port)}, on_values, "sensor")

    def _poller(self, tag: str, name: str, fields: dict[str, Any],
                on_values: Callable[[dict[str, Any], int, Callable[[], None]], None],
                account: str) -> Callable[[], None]:
        """A job that polls one command; a poll not finished yet is not queued again.

        ``on_values(values, t_ns, finished)`` gets the decoded reply and the time the
        brick was sampled (the middle of the exchange); it calls ``finished()`` when the
        poll is over (after an exchange that follows it, for the ultrasonic). ``account``:
        the stream whose link time and samples it is (budget.py; "poll" for the rest).
        """
        cmd = command(name)
        telegram = encode_request(name, reply=True, **fields)
        priority = POLL if account == "poll" else SAMPLE

        def finished() -> None:
            with self._lock:
                self._pending.discard(tag)
            self.budget.sampled(account)

        def done(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            if error is not None or reply is None:
                finished()
                return
            try:
                values = decode_reply(cmd, reply)
            except StatusError:
                finished()
                return
            except NxtError as e:
                log.warning("%s: bad reply to %s: %s", self.brick, name, e)
                finished()
                return
            on_values(values, (t0 + t1) // 2, finished)

        def poll() -> None:
            with self._lock:
                if tag in self._pending:
                    return
                self._pending.add(tag)
            if not self.owner.submit(priority, telegram, done, account=account):
                finished()

        return poll
