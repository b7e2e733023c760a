"""``nxtfleet up``'s live view on a terminal: one row per brick (alive, link, battery, the
motor telemetry rate achieved from ``state/link``'s rates, restarts, last event), a stop
key, and a summary at the end.

Zenoh callbacks only enqueue; the view's own loop (the main thread) drains the queue,
redraws with rich's Live a few times a second and acts on the keys read from the terminal
(``s`` brakes every motor of the fleet, ``q`` ends ``up`` as Ctrl-C does). Piped, ``up``
prints its plain lines and none of this runs.
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import queue
import select
import sys
import termios
import threading
import time
import tty
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import zenoh
from rich.live import Live
from rich.table import Table

from nxtfleet.bridge.contract import keys

from . import ui
from .config import FleetConfig
from .fleet import Fleet
from .supervisor import Supervisor

REDRAW_S = 0.25
RATE_WINDOW_S = 5.0  # the achieved motor rate: samples in this window
KEYS = "s: stop all motors   q: quit"


@dataclass
class BrickView:
    battery_mv: int | None = None
    rtt_ms: float | None = None
    rates: dict[str, Any] | None = None  # state/link's per-stream rates (the budget's)
    motor_samples: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=4096))
    last_event: str = "-"
    events: int = 0


class LiveView:
    def __init__(self, fleet: Fleet, config: FleetConfig, sup: Supervisor) -> None:
        self.fleet, self.config, self.sup = fleet, config, sup
        self.bricks = {b.name: BrickView() for b in config.bricks}
        self.stops = 0
        self.note = ""  # what the last key did
        self._samples: queue.SimpleQueue[tuple[float, str, bytes]] = queue.SimpleQueue()
        self._keys: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._t0 = time.monotonic()
        session = fleet.session
        self._subs = [session.declare_subscriber(k, self._on_sample)
                      for k in (keys.state("*"), keys.event("*", "*"))]

    def _on_sample(self, sample: zenoh.Sample) -> None:  # Zenoh callback: enqueue only
        self._samples.put((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))

    # -- the loop ------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        with _keys_from_terminal(self._keys, stop), Live(
                self.render(), console=ui.console, refresh_per_second=1 / REDRAW_S,
                transient=False) as live:
            while not stop.wait(REDRAW_S):
                self._drain()
                self._act(stop)
                live.update(self.render())
        self.close()
        self.summary()

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()

    def _drain(self) -> None:
        while True:
            try:
                t, key, payload = self._samples.get_nowait()
            except queue.Empty:
                return
            parsed = keys.parse(key)
            view = self.bricks.get(parsed.brick) if parsed else None
            if view is None or parsed is None:
                continue
            if parsed.kind == "event":
                view.events += 1
                view.last_event = f"{time.strftime('%H:%M:%S')} {parsed.name}"
                continue
            if parsed.name == "motor":
                view.motor_samples.append(t)
                continue
            if parsed.name not in ("battery", "link"):
                continue
            try:
                body = json.loads(payload)
            except ValueError:
                continue
            if parsed.name == "battery":
                view.battery_mv = body.get("millivolts")
            else:
                view.rtt_ms = body.get("rtt_ms_median")
                rates = body.get("rates")
                view.rates = rates if isinstance(rates, dict) else None

    def _act(self, stop: threading.Event) -> None:
        while True:
            try:
                key = self._keys.get_nowait()
            except queue.Empty:
                return
            if key in ("q", "Q"):
                stop.set()
            elif key in ("s", "S", " "):
                result = self.fleet.stop()
                self.stops += 1
                failed = f"; not stopped: {', '.join(result.failed)}" if result.failed else ""
                self.note = (f"{time.strftime('%H:%M:%S')} stopped "
                             f"{len(result.stopped)} bricks{failed}")

    # -- what it shows -------------------------------------------------------------------

    def rate(self, name: str) -> str:
        view, spec = self.bricks[name], self.config.brick(name)
        motor = (view.rates or {}).get("motor")
        if isinstance(motor, dict) and motor.get("configured"):  # the bridge's own account
            got = motor["achieved"] if motor.get("achieved") is not None else motor["target"]
            return f"{got:.1f}/{motor['configured']:g} Hz"
        ports = max(1, len(spec.motors))
        now = time.monotonic()
        recent = [t for t in view.motor_samples if now - t <= RATE_WINDOW_S]
        window = min(RATE_WINDOW_S, now - self._t0)
        if not spec.motors or spec.rates.motor == 0 or window < 1.0:
            return "-"
        return f"{len(recent) / ports / window:.1f}/{spec.rates.motor:g} Hz"

    def rows(self) -> list[list[str]]:
        roster = self.fleet.roster()
        rows = []
        for spec in self.config.bricks:
            view, tokens = self.bricks[spec.name], roster.get(spec.name, set())
            child = self.sup.children.get(spec.name)
            alive = "yes" if {"bridge", "brick"} <= tokens else (
                "link down" if "bridge" in tokens else "down")
            rtt = f" {view.rtt_ms:.1f} ms" if isinstance(view.rtt_ms, int | float) else ""
            rows.append([spec.name, alive, f"{spec.link}{rtt}",
                         f"{view.battery_mv} mV" if view.battery_mv is not None else "-",
                         self.rate(spec.name), str(child.restarts if child else "-"),
                         view.last_event])
        return rows

    COLUMNS = ("brick", "alive", "link", "battery", "motor rate", "restarts", "last event")

    def render(self) -> Table:
        up = time.monotonic() - self._t0
        table = Table(title=f"fleet {self.config.name}: up {up:.0f} s", caption=(
            f"{KEYS}   {self.note}".rstrip()), caption_justify="left")
        for c in self.COLUMNS:
            table.add_column(c)
        for row in self.rows():
            table.add_row(*row, style=None if row[1] == "yes" else "red")
        return table

    def summary(self) -> None:
        self._drain()
        restarts = sum(c.restarts for c in self.sup.children.values())
        events = sum(v.events for v in self.bricks.values())
        ui.table(f"fleet {self.config.name}: summary", self.COLUMNS, self.rows())
        ui.say(f"up {time.monotonic() - self._t0:.0f} s: {restarts} bridge restarts, "
               f"{events} events, {self.stops} stops")


@contextlib.contextmanager
def _keys_from_terminal(out: queue.SimpleQueue[str], stop: threading.Event) -> Iterator[None]:
    """Keys typed on the terminal, one by one (cbreak mode, restored on the way out)."""
    if not sys.stdin.isatty():
        yield
        return
    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    done = threading.Event()

    def read() -> None:
        while not done.is_set() and not stop.is_set():
            ready, _, _ = select.select([fd], [], [], 0.2)
            if ready:
                data = os.read(fd, 32)
                if not data:
                    return
                for ch in data.decode(errors="ignore"):
                    out.put(ch)

    tty.setcbreak(fd)
    reader = threading.Thread(target=read, name="keys", daemon=True)
    reader.start()
    try:
        yield
    finally:
        done.set()
        reader.join(timeout=1)
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)
