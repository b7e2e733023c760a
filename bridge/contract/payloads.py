"""The JSON shapes that travel between bridges and the orchestrator (DESIGN.md's key table).

Command requests and replies are the protocol table's fields (protocol/jsonio.py); these
are the rest: what a bridge publishes, the synchronized start it is armed with, and an
error. Producers build them with the functions here, consumers read the same names.
"""

from __future__ import annotations

import json
from typing import Any, NotRequired, TypedDict


class Sample(TypedDict):
    """``state/motor/<A|B|C>``, ``state/sensor/<1..4>``: the GETOUTPUTSTATE or GETINPUTVALUES
    reply fields (protocol table), and when the brick was sampled. An ultrasonic sensor
    adds ``distance_cm`` (read over I2C right after, absent if that failed)."""

    t_ns: int


class Battery(TypedDict):
    """``state/battery``."""

    millivolts: int
    t_ns: int


class StreamRate(TypedDict):
    """One telemetry stream's rate in Hz: as configured, as the link's budget allows
    (``target``), and as sampled in the last seconds (``achieved``, None at first)."""

    configured: float
    target: float
    achieved: float | None


class Budget(TypedDict):
    """The part of the link's time the samples may take (``share``), take (``used``), and
    what the drain and keep-alives take beside them (``other``)."""

    share: float
    used: float
    other: float


class TelemetryReport(TypedDict):
    rates: dict[str, StreamRate]  # motor, sensor, battery, display: those that are on
    budget: Budget


class LinkState(TelemetryReport):
    """``state/link``: the link owner's counts (sent, errors, timeouts, reconnects, queue,
    rtt_ms_median, rtt_ms_p99), the telemetry's rates and budget, and when."""

    t_ns: int


SYNC_MAX_LEAD_MS = SYNC_MAX_LATE_MS = 1000.0  # the most ``lead_ms`` and ``max_late_ms``
SYNC_MAX_LATE_DEFAULT_MS = 5.0  # ``max_late_ms`` when a request does not say


class SyncRequest(TypedDict, total=False):
    """``@cmd/sync``: arm ``commands`` (or this brick's part of ``bricks``) for
    ``t_start_ns``, queued at least ``lead_ms`` before it and skipped if it would go out
    more than ``max_late_ms`` after it; ``{"cancel": ID}`` disarms instead."""

    t_start_ns: int
    id: str
    commands: list[dict[str, Any]]
    bricks: dict[str, list[dict[str, Any]]]
    commander: str
    max_late_ms: float
    lead_ms: float
    cancel: str


class SyncAck(TypedDict):
    """The reply to a sync: ``armed`` commands (0: nothing for this brick), and the bridge's
    clock (``now_ns``) so the caller can see how far off it is."""

    id: str | None
    armed: int
    t_start_ns: NotRequired[int]
    fire_ns: NotRequired[int]
    latency_ns: NotRequired[int]
    now_ns: NotRequired[int]


class SyncFired(TypedDict):
    """``event/sync``: ``result`` ``sent`` (with ``t_sent_ns`` … ``late_ns``) or ``failed``
    (with ``error``); ``lead_ns``: how long before ``fire_ns`` it went to the link thread."""

    id: str
    t_start_ns: int
    fire_ns: int
    latency_ns: int
    commands: int
    lead_ns: int
    result: str
    t_sent_ns: NotRequired[int]
    t_last_ns: NotRequired[int]
    late_ns: NotRequired[int]
    error: NotRequired[str]


class StopRequest(TypedDict, total=False):
    """``@cmd/stop``: the lab's stop button. ``programs``: also stop the running program."""

    programs: bool


class Stopped(TypedDict):
    """The reply to a stop, once its telegrams are sent: the motor ports braked, the
    syncs disarmed, and whether a STOPPROGRAM went out first."""

    braked: list[str]
    cancelled_syncs: list[str]
    program_stopped: bool


class Error(TypedDict):
    """Every error reply: ``status`` is the brick's status byte, or None for the bridge's own
    refusals (``error`` names which); ``field`` names a bad request field."""

    status: int | None
    error: str
    message: str
    field: NotRequired[str]


SYNC_FIELDS = frozenset(SyncRequest.__annotations__)


def attachment(t_ns: int, seq: int | None = None) -> bytes:
    """The attachment of a raw payload (a mailbox message, a screen): when it was taken,
    and for a message its number in its box (``seq``, from 1)."""
    body = {"t_ns": t_ns} if seq is None else {"seq": seq, "t_ns": t_ns}
    return json.dumps(body, separators=(",", ":")).encode()


def read_attachment(raw: bytes | None) -> dict[str, int]:
    """``seq`` and ``t_ns`` of an attachment, those it has as integers ({} if unreadable)."""
    try:
        body = json.loads(raw or b"null")
    except ValueError:
        return {}
    if not isinstance(body, dict):
        return {}
    return {k: v for k in ("seq", "t_ns") if isinstance(v := body.get(k), int)
            and not isinstance(v, bool)}


def sample(values: dict[str, Any], t_ns: int) -> dict[str, Any]:
    return {**values, "t_ns": t_ns}


def battery(millivolts: int, t_ns: int) -> Battery:
    return {"millivolts": millivolts, "t_ns": t_ns}


def link_state(stats: dict[str, Any], telemetry: TelemetryReport, t_ns: int) -> LinkState:
    return {**stats, **telemetry, "t_ns": t_ns}  # type: ignore[typeddict-item]


def sync_request(t_start_ns: int, sync_id: str, commander: str | None,
                 bricks: dict[str, list[dict[str, Any]]], lead_ms: float | None = None,
                 max_late_ms: float | None = None) -> SyncRequest:
    """One request fanned out to every bridge: each arms its own part (``lead_ms``: queue
    it at least this long before; ``max_late_ms``: not at all if later than this)."""
    body: SyncRequest = {"t_start_ns": t_start_ns, "id": sync_id, "bricks": bricks}
    if commander is not None:
        body["commander"] = commander
    if lead_ms is not None:
        body["lead_ms"] = lead_ms
    if max_late_ms is not None:
        body["max_late_ms"] = max_late_ms
    return body


def sync_cancel(sync_id: str) -> SyncRequest:
    return {"cancel": sync_id}


def parse_stop(payload: bytes) -> StopRequest:
    """A stop request: empty, or ``{"programs": true|false}``; ValueError otherwise."""
    try:
        body = json.loads(payload or b"{}")
    except ValueError:
        body = None
    if not isinstance(body, dict) or set(body) - {"programs"} or not isinstance(
            body.get("programs", False), bool):
        raise ValueError(f'expected {{"programs": true|false}} or nothing, got {payload[:80]!r}')
    return body  # type: ignore[return-value]
