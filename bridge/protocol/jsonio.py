"""Commands as JSON objects (the bridge's Zenoh payloads), both ways.

Request fields are the table's names. Byte fields travel as hex strings
(``tx_data``, ``rx_data``); mailbox messages as ``message`` (UTF-8 text, the
NUL is added) or ``message_hex`` (exact bytes). Replies give numbers, and for
a message both ``message`` (text, undecodable bytes replaced) and
``message_hex``. ``reply`` and ``commander`` are envelope fields, not fields of
the command.
"""

from __future__ import annotations

import json
from typing import Any

from .codec import command
from .fields import Data
from .spec import Command
from .status import ValidationError

ENVELOPE = ("reply", "commander")


def parse_request(name: str, payload: bytes | None) -> tuple[Command, dict[str, Any],
                                                             dict[str, Any]]:
    """(command, fields, envelope) of a JSON request; ValidationError on bad input."""
    cmd = command(name)
    if not payload:
        body: Any = {}
    else:
        try:
            body = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValidationError(name, "", f"payload is not JSON: {e}") from None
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
