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


class SyncRequest(TypedDict, total=False):
    """``@cmd/sync``: arm ``commands`` (or this brick's part of ``bricks``) for
    ``t_start_ns``; ``{"cancel": ID}`` disarms instead."""

    t_start_ns: int
    id: str
    commands: list[dict[str, Any]]
    bricks: dict[str, list[dict[str, Any]]]
    commander: str
    max_late_ms: float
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
    (with ``error``)."""

    id: str
    t_start_ns: int
    fire_ns: int
    latency_ns: int
    commands: int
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


def sync_request(t_start_ns: int, sync_id: str, commander: str | None,
                 bricks: dict[str, list[dict[str, Any]]]) -> SyncRequest:
    """One request fanned out to every bridge: each arms its own part."""
    body: SyncRequest = {"t_start_ns": t_start_ns, "id": sync_id, "bricks": bricks}
    if commander is not None:
        body["commander"] = commander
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
