"""Commands as JSON objects (the bridge's Zenoh payloads), both ways.

Request fields are the table's names. Byte fields travel as hex strings
(``tx_data``, ``rx_data``); mailbox messages as ``message`` (UTF-8 text, the
NUL is added) or ``message_hex`` (exact bytes). Replies give numbers, and for
a message both ``message`` (text, undecodable bytes replaced) and
``message_hex``. ``reply`` and ``commander`` are envelope fields, not fields of
the command.

Hostile input gets nowhere: a payload over its cap is refused unread
(``payload_too_large``), and JSON nested deeper than MAX_DEPTH, or that Python's
json cannot take (numbers of thousands of digits), is ``invalid_request``.
"""

from __future__ import annotations

import json
from typing import Any

from .codec import command
from .fields import Data
from .spec import Command
from .status import Refused, ValidationError

ENVELOPE = ("reply", "commander")
MAX_PAYLOAD = 4096  # bytes of one request (JSON or a raw telegram); the largest is ~200
PAYLOAD_CAPS: dict[str, int] = {  # requests allowed more
    "sync": 256 * 1024,  # a fan-out carries every brick's part: ~0.6 KB per brick
    # a whole file as hex: the brick's user flash (122,112 bytes) twice, and the JSON
    "upload_file": 256 * 1024,
}
MAX_DEPTH = 8  # nesting of JSON arrays and objects; a sync request needs 5


def check_size(name: str, size: int) -> None:
    """Refused (``payload_too_large``) when a payload of ``size`` bytes is over its cap."""
    cap = PAYLOAD_CAPS.get(name, MAX_PAYLOAD)
    if size > cap:
        raise Refused("payload_too_large", f"{name}: the payload is {size} bytes; at most "
                      f"{cap} are read")


def loads(name: str, payload: bytes) -> Any:
    """The JSON value of a request payload (checked against its cap); ValidationError for
    anything that is not JSON, nests deeper than MAX_DEPTH, or Python's json refuses."""
    check_size(name, len(payload))
    try:
        body = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValidationError(name, "", f"payload is not JSON: {e}") from None
    except RecursionError:
        raise ValidationError(name, "", f"payload nests deeper than {MAX_DEPTH} "
                              "levels") from None
    except ValueError as e:  # an integer of more digits than int() converts
        raise ValidationError(name, "", f"payload has a number json cannot take: "
                              f"{str(e).split(':')[0]}") from None
    field = _too_deep(body)
    if field is not None:
        raise ValidationError(name, field, f"nests deeper than {MAX_DEPTH} levels")
    return body


def _too_deep(body: Any) -> str | None:
    """The top-level field under which ``body`` nests deeper than MAX_DEPTH ("" for the
    payload itself), or None. Iterative: no recursion for hostile input to exhaust."""
    stack: list[tuple[Any, int, str]] = [(body, 1, "")]
    while stack:
        value, depth, field = stack.pop()
        if not isinstance(value, dict | list):
            continue
        if depth > MAX_DEPTH:
            return field
        items = value.items() if isinstance(value, dict) else enumerate(value)
        stack.extend((v, depth + 1, field or str(k)) for k, v in items)
    return None


def parse_request(name: str, payload: bytes | None) -> tuple[Command, dict[str, Any],
                                                             dict[str, Any]]:
    """(command, fields, envelope) of a JSON request; ValidationError on bad input."""
    cmd = command(name)
    body = loads(name, payload) if payload else {}
    if not isinstance(body, dict):
        raise ValidationError(name, "", f"payload must be a JSON object, got {type(body).__name__}")
    envelope = {k: body.pop(k) for k in ENVELOPE if k in body}
    if "reply" in envelope and not isinstance(envelope["reply"], bool):
        raise ValidationError(name, "reply", "must be true or false")
    if "commander" in envelope and not isinstance(envelope["commander"], str):
        raise ValidationError(name, "commander", "must be a liveliness key expression")
    if "message_hex" in body:
        if "message" in body:
            raise ValidationError(name, "message_hex", "give message or message_hex, not both")
        body["message"] = _hex(name, "message_hex", body.pop("message_hex"))
    for f in cmd.request:
        if isinstance(f, Data) and not f.nul and f.name in body:
            body[f.name] = _hex(name, f.name, body[f.name])
    return cmd, body, envelope


def _hex(command_name: str, field: str, value: Any) -> bytes:
    if not isinstance(value, str):
        raise ValidationError(command_name, field, "must be a hex string")
    try:
        return bytes.fromhex(value)
    except ValueError:
        raise ValidationError(command_name, field, f"{value!r} is not hex") from None


def reply_json(reply: dict[str, Any]) -> dict[str, Any]:
    """A decoded reply as JSON-ready values."""
    out: dict[str, Any] = {}
    for key, value in reply.items():
        if isinstance(value, bytes):
            if key == "message":
                out["message"] = value.decode("utf-8", "replace")
                out["message_hex"] = value.hex()
            else:
                out[key] = value.hex()
        else:
            out[key] = value
    return out


def dumps(obj: dict[str, Any]) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()
