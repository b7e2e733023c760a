"""The fleet on one Rerun timeline: state, events and mailboxes, recorded and live.

Zenoh callbacks only append raw samples to a bounded queue. A flusher thread,
every ``period`` seconds, decodes what arrived, groups it by entity and sends
each entity's rows with one ``send_columns`` call: the cost per sample stays
near a microsecond and a slow sink can never stall Zenoh (past ``MAX_QUEUED``
samples are counted as dropped). The timeline ``wall_time`` is the bridge's
sample time, not the time a sample reached us.

Entities (one plot per parent in the blueprint):

    bricks/<b>/tacho/<A|B|C>      TachoCount (deg)          bricks/<b>/power/<A|B|C>
    bricks/<b>/run_state/<port>   StateChange, on change    bricks/<b>/sensor/<1..4>  scaled
    bricks/<b>/sensor/<p>/distance  an ultrasonic sensor's distance (cm)
    bricks/<b>/sensor/<p>/color   a colour sensor's colour (black … white), on change
    bricks/<b>/battery            millivolts                bricks/<b>/link/rtt  median ms
    bricks/<b>/events             TextLog (link, sync, dead-man, commands)
    bricks/<b>/mailbox/<10..19>   TextLog of each drained message
    bricks/<b>/display            the LCD, a 100 x 64 image (when the bridge reads it)
    fleet/skew_ms, fleet/move_s   one row per synchronized move; fleet/events TextLog

The file (recording.py: filters, rotation, each file compacted when closed) has a recording
stream of its own, the live sinks (gRPC, a spawned viewer) another, with the same recording
id. A write that fails (a full disk: rrdfile.py) is seen at the next batch, reported once
through ``on_file_error`` and in ``file_error``; the fleet and the live sinks go on, the
file keeps the whole batches written until then.
"""

from __future__ import annotations

import collections
import json
import logging
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import zenoh

from nxtfleet.bridge.contract import keys, payloads
from nxtfleet.bridge.contract.keys import MOVE_EVENTS
from nxtfleet.bridge.contract.mailbox import shown
from nxtfleet.bridge.protocol import RunState

from .recording import RecordingFiles, Rotation
from .viewer import end as end_viewer

log = logging.getLogger(__name__)
APPLICATION = "nxtfleet"
MAX_QUEUED = 1_000_000
FLUSH_S = 2.0  # each batch is flushed to the file sink within this (else counted late)
RUN_STATES = {s.value: s.name.removeprefix("MOTOR_RUN_STATE_") for s in RunState}
RUN_COLORS = [0x808080FF, 0xE0A000FF, 0x20A020FF, 0x2060E0FF]
LCD_W, LCD_H = 100, 64  # Display.mod's Normal[8][100]: 8 pages of 100 columns, bit 0 on top
LCD_ON, LCD_OFF = 0, 255  # a set pixel is dark, as on the brick
SUBSCRIPTIONS = (keys.state("*"), keys.event("*", "**"), keys.mailbox("*", "*"), MOVE_EVENTS)


@dataclass
class RecorderStats:
    received: int = 0
    logged: int = 0
    dropped: int = 0  # queue full, or undecodable
    batches: int = 0
    latency_ms: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=10_000))  # sample -> sink


@dataclass
class Columns:
    """Rows of one entity waiting for the next send_columns."""

    kind: str  # scalar | state | text | image
    times: list[int] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)
    levels: list[str] = field(default_factory=list)


def lcd_image(screen: bytes) -> np.ndarray:
    """The brick's screen (``nxt/<b>/state/display``, 800 bytes) as a 64 x 100 grey image."""
    if len(screen) != LCD_W * LCD_H // 8:
        raise ValueError(f"a screen is {LCD_W * LCD_H // 8} bytes, not {len(screen)}")
    pages = np.frombuffer(screen, dtype=np.uint8).reshape(LCD_H // 8, 1, LCD_W)
    bits = np.unpackbits(pages, axis=1, bitorder="little").reshape(LCD_H, LCD_W)
    return np.where(bits, LCD_ON, LCD_OFF).astype(np.uint8)


def blueprint(bricks: list[str]) -> rrb.Blueprint:
    window = rrb.VisibleTimeRange("wall_time",
                                  start=rrb.TimeRangeBoundary.cursor_relative(seconds=-20.0),
                                  end=rrb.TimeRangeBoundary.cursor_relative())

    def series(b: str, what: str, name: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=f"/bricks/{b}/{what}", name=name, time_ranges=[window])

    tabs = [rrb.Grid(series(b, "tacho", "tacho (deg)"), series(b, "power", "power (%)"),
                     series(b, "sensor", "sensors"), series(b, "battery", "battery (mV)"),
                     series(b, "link", "link rtt (ms)"),
                     rrb.StateTimelineView(origin=f"/bricks/{b}/run_state", name="run state"),
                     rrb.TextLogView(origin=f"/bricks/{b}/events", name="events"),
                     rrb.TextLogView(origin=f"/bricks/{b}/mailbox", name="mailboxes"),
                     rrb.Spatial2DView(origin=f"/bricks/{b}/display", name="LCD"),
                     grid_columns=2, name=b) for b in bricks]
    fleet = rrb.Grid(rrb.TimeSeriesView(origin="/fleet/skew_ms", name="start skew (ms)"),
                     rrb.TimeSeriesView(origin="/fleet/move_s", name="move duration (s)"),
                     rrb.TextLogView(origin="/fleet/events", name="moves"),
                     rrb.TextLogView(origin="/bricks", name="all events and messages"),
                     grid_columns=2, name="fleet")
    return rrb.Blueprint(rrb.Tabs(*tabs, fleet),
                         rrb.TimePanel(timeline="wall_time"), collapse_panels=True)


class Recorder(threading.Thread):
    """``on_file_error(message)`` is called once, on this thread, if the file fails."""

    def __init__(self, session: zenoh.Session, fleet: str, bricks: list[str],
                 path: Path | None, serve: tuple[str, int] | None = None,
                 spawn: bool = False, period: float = 0.5,
                 on_file_error: Callable[[str], None] | None = None,
                 rotation: Rotation | None = None, include: tuple[str, ...] = (),
                 exclude: tuple[str, ...] = (), compact: bool = True) -> None:
        super().__init__(name="recorder", daemon=True)
        self.session, self.period, self.fleet, self.bricks = session, period, fleet, bricks
        self.on_file_error = on_file_error
        self.stats = RecorderStats()
        self.recording_id = f"{fleet}-{time.strftime('%Y%m%d-%H%M%S')}"
        self.grpc_url: str | None = None
        self.web_viewer: subprocess.Popen[bytes] | None = None  # set by whoever serves it
        live: list[Any] = []
        if serve is not None:
            grpc = rr.GrpcServerSink(bind_ip=serve[0], port=serve[1],
                                     server_memory_limit="256MiB")
            self.grpc_url = grpc.uri
            live.append(grpc)
        self.live = self._stream(live, spawn) if live or spawn else None
        self.files = None if path is None else RecordingFiles(
            path, self._stream, rotation, include, exclude, compact, self._file_failed)
        self._queue: collections.deque[tuple[str, bytes, bytes | None]] = collections.deque()
        self._last_state: dict[str, str] = {}
        self._halt = threading.Event()
        self._subs = [session.declare_subscriber(k, self._on_sample) for k in SUBSCRIPTIONS]

    def _stream(self, sinks: list[Any], spawn: bool = False) -> rr.RecordingStream:
        """A recording stream to ``sinks`` (and a spawned viewer) with the static data."""
        rec = rr.RecordingStream(APPLICATION, recording_id=self.recording_id)
        rec.set_log_time_enabled(False)
        rec.send_recording_name(f"fleet {self.fleet}")
        if spawn:
            rec.spawn(connect=False)
            sinks = [*sinks, rr.GrpcSink()]
        rec.set_sinks(*sinks, default_blueprint=blueprint(self.bricks))
        for b in self.bricks:
            self._static(rec, b)
        for entity in ("fleet/skew_ms", "fleet/move_s"):  # one point per move, not a line
            rec.log(entity, rr.SeriesPoints(markers="circle", marker_sizes=6.0), static=True)
        return rec

    # what the file holds (None without one)
    @property
    def path(self) -> Path | None:
        return None if self.files is None else self.files.path

    @property
    def file_error(self) -> str | None:
        return None if self.files is None else self.files.error

    @property
    def file_samples(self) -> int:
        return 0 if self.files is None else self.files.samples

    def kept(self) -> str:
        """What the failed file holds, e.g. '812 samples, up to 16:10:02.481'."""
        return "nothing" if self.files is None else self.files.kept()

    @staticmethod
    def _static(rec: rr.RecordingStream, brick: str) -> None:
        rec.log(f"bricks/{brick}/display", rr.Image.from_fields(
            format=rr.components.ImageFormat(width=LCD_W, height=LCD_H, color_model="L",
                                             channel_datatype="U8"),
            magnification_filter="Nearest"), static=True)  # each sample: only the pixels
        for port in keys.MOTOR_KEYS:
            rec.log(f"bricks/{brick}/run_state/{port}", rr.StateConfiguration(
                values=list(RUN_STATES.values()), labels=list(RUN_STATES.values()),
                colors=np.array(RUN_COLORS, dtype=np.uint32)), static=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:  # Zenoh callback: enqueue only
        self.stats.received += 1
        if len(self._queue) >= MAX_QUEUED:
            self.stats.dropped += 1
            return
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        self._queue.append((str(sample.key_expr), sample.payload.to_bytes(), attachment))

    # -- flushing ----------------------------------------------------------------------

    def run(self) -> None:
        while not self._halt.wait(self.period):
            self.flush()
        self.flush()

    def stop(self) -> None:
        """Unsubscribe, log what is queued, and close the recording (footer written)."""
        for sub in self._subs:
            sub.undeclare()
        self._halt.set()
        self.join(timeout=10)
        if self.live is not None:
            try:
                self.live.flush(timeout_sec=10)
            except RuntimeError as e:  # a sink that cannot keep up: what it has is kept
                log.warning("recorder: %s", e)
            self.live.disconnect()
        if self.files is not None:
            self.files.close()
        if self.web_viewer is not None:
            end_viewer(self.web_viewer)

    def flush(self) -> None:
        batch: dict[str, Columns] = {}
        times: list[int] = []
        while self._queue:
            key, payload, attachment = self._queue.popleft()
            try:
                times.extend(self._decode(key, payload, attachment, batch))
            except (ValueError, KeyError, TypeError) as e:
                self.stats.dropped += 1
                log.debug("recorder: cannot decode %s: %s", key, e)
        for entity, cols in batch.items():
            self._send(entity, cols)
        if self.files is not None:
            self.files.flushed(times, FLUSH_S)
        if times:
            now = time.time_ns()
            self.stats.latency_ms.extend((now - t) / 1e6 for t in times)
            self.stats.logged += len(times)
            self.stats.batches += 1

    def _file_failed(self, error: str) -> None:
        if self.on_file_error is not None:
            live = ", the live viewer" if self.grpc_url or self.web_viewer else ""
            self.on_file_error(f"recording: {error}; the fleet{live} and its telemetry go on; "
                               f"the file keeps {self.kept()}")

    def _send(self, entity: str, cols: Columns) -> None:
        order = np.argsort(np.array(cols.times, dtype=np.int64), kind="stable")
        stamps = np.array(cols.times, dtype="datetime64[ns]")[order]
        index = [rr.TimeColumn("wall_time", timestamp=stamps)]
        values = [cols.values[i] for i in order]
        if cols.kind == "scalar":
            columns = rr.Scalars.columns(scalars=np.array(values, dtype=np.float64))
        elif cols.kind == "state":
            columns = rr.StateChange.columns(state=values)
        elif cols.kind == "image":
            columns = rr.Image.columns(buffer=np.stack(values).reshape(len(values), -1))
        else:
            columns = rr.TextLog.columns(text=values, level=[cols.levels[i] for i in order])
        if self.live is not None:
            self.live.send_columns(entity, indexes=index, columns=columns)
        if self.files is not None:
            self.files.send(entity, index, columns)

    def _decode(self, key: str, payload: bytes, attachment: bytes | None,
                batch: dict[str, Columns]) -> list[int]:
        """Rows for one sample added to ``batch``; the sample times it carried."""
        def add(entity: str, kind: str, t: int, value: Any, level: str = "INFO") -> None:
            cols = batch.setdefault(entity, Columns(kind))
            cols.times.append(t)
            cols.values.append(value)
            cols.levels.append(level)

        if key == MOVE_EVENTS:
            body = json.loads(payload)
            t = int(body["t_start_ns"])
            if body.get("skew_ms") is not None:
                add("fleet/skew_ms", "scalar", t, body["skew_ms"])
            if body.get("ok"):
                add("fleet/move_s", "scalar", t, body["duration_s"])
            add("fleet/events", "text", t, f"move {body.get('id')} {' '.join(body['bricks'])}: "
                f"{'ok' if body.get('ok') else 'failed: ' + str(body.get('error'))}",
                "INFO" if body.get("ok") else "ERROR")
            return [t]
        parsed = keys.parse(key)
        if parsed is None:
            raise ValueError(f"not a brick key: {key!r}")
        base, kind, what, port = f"bricks/{parsed.brick}", parsed.kind, parsed.name, parsed.port
        if kind == "mailbox":
            t = payloads.read_attachment(attachment).get("t_ns") or time.time_ns()
            add(f"{base}/mailbox/{what}", "text", t, shown(payload))  # binary: as hex
            return [t]
        if (kind, what) == ("state", "display"):  # raw screen bytes, the time attached
            t = payloads.read_attachment(attachment).get("t_ns") or time.time_ns()
            add(f"{base}/display", "image", t, lcd_image(payload))
            return [t]
        body = json.loads(payload)
        t = int(body.pop("t_ns"))
        if kind == "event":
            alarming = what == "link_lost" or (what == "dead_man" and body.get("ports"))
            level = "WARN" if alarming else "INFO"
            add(f"{base}/events", "text", t, f"{what} {json.dumps(body)}", level)
            return [t]
        if what == "motor":
            add(f"{base}/tacho/{port}", "scalar", t, body["tacho_count"])
            add(f"{base}/power/{port}", "scalar", t, body["power"])
            state = RUN_STATES.get(body["run_state"], str(body["run_state"]))
            entity = f"{base}/run_state/{port}"
            if self._last_state.get(entity) != state:
                self._last_state[entity] = state
                add(entity, "state", t, state)
        elif what == "sensor":
            add(f"{base}/sensor/{port}", "scalar", t, body["scaled_value"])
            if "distance_cm" in body:  # an ultrasonic sensor, read over I2C by the bridge
                add(f"{base}/sensor/{port}/distance", "scalar", t, body["distance_cm"])
            if "color" in body:  # a colour sensor's colour, by name, on change
                entity = f"{base}/sensor/{port}/color"
                if self._last_state.get(entity) != body["color"]:
                    self._last_state[entity] = body["color"]
                    add(entity, "state", t, body["color"])
        elif what == "battery":
            add(f"{base}/battery", "scalar", t, body["millivolts"])
        elif what == "link":
            if body.get("rtt_ms_median") is not None:
                add(f"{base}/link/rtt", "scalar", t, body["rtt_ms_median"])
        else:
            raise ValueError(f"unknown state {what!r}")
        return [t]
