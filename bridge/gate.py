"""What a bridge lets through to its brick besides JSON commands: raw telegrams, and the
destructive system commands (spec.DESTRUCTIVE), each on its own key.

``@cmd/raw`` takes any direct or system command except a destructive one, which is
always ``forbidden`` there: Zenoh's ACL sees keys, not payloads, so a lab can allow
a principal such a command only through its own key,
``nxt/<brick>/@cmd/delete_user_flash`` (``boot``, ``bluetooth_factory_reset``),
served only by a bridge started with ``--allow-destructive``. Its payload is ``{}``
(JSON reply) or the telegram itself (raw reply).
"""

from __future__ import annotations

from . import keys
from .protocol import DESTRUCTIVE_BY_NAME, Refused, ValidationError, destructive
from .protocol.jsonio import loads
from .protocol.spec import MAX_TELEGRAM, NO_REPLY, SYSTEM, Destructive
from .protocol.status import status_error

FLAG = "--allow-destructive"


def raw_telegram(brick: str, payload: bytes) -> bytes:
    """``payload`` as a telegram for ``@cmd/raw``, or why not."""
    if not 2 <= len(payload) <= MAX_TELEGRAM:
        raise ValidationError("raw", "", f"a telegram is 2..{MAX_TELEGRAM} bytes, "
                                         f"got {len(payload)}")
    if payload[0] & ~NO_REPLY not in (0x00, 0x01):
        raise ValidationError("raw", "", f"type byte 0x{payload[0]:02X} is not a command "
                                         "(0x00, 0x01, 0x80, 0x81)")
    command = destructive(payload)
    if command is not None:
        raise Refused("forbidden", f"{what(command, payload[0])}: never sent through "
                      f"@cmd/raw; send it to {keys.cmd(brick, command.name)} (served by a "
                      f"bridge started with {FLAG})")
    return payload


def destructive_telegram(brick: str, name: str, payload: bytes,
                         allowed: bool) -> tuple[bytes, bool]:
    """(telegram, the payload was that telegram) for ``@cmd/<name>`` of a destructive
    command; ``forbidden`` unless ``allowed``."""
    command = DESTRUCTIVE_BY_NAME[name]
    if not allowed:
        raise Refused("forbidden", f"{what(command)}: this bridge refuses it (start it with "
                      f"{FLAG} to allow it on {keys.cmd(brick, name)})")
    if payload[:1] in (bytes([SYSTEM]), bytes([SYSTEM | NO_REPLY])):
        if destructive(payload) is not command or len(payload) > MAX_TELEGRAM:
            raise ValidationError(name, "", f"the payload is not a {command.spec_name} "
                                  f"telegram (01 {command.opcode:02X} …)")
        return payload, True
    body = loads(name, payload) if payload else {}
    if (not isinstance(body, dict) or set(body) - {"reply"}
            or not isinstance(body.get("reply", True), bool)):
        raise ValidationError(name, "", 'the payload is {} (or {"reply": false}), or the '
                              "telegram itself")
    type_byte = SYSTEM if body.get("reply", True) else SYSTEM | NO_REPLY
    return bytes((type_byte, command.opcode)) + command.request, False


def destructive_reply(name: str, reply: bytes) -> bytes:
    """The JSON reply to a destructive command's reply telegram (a StatusError if not 0)."""
    if len(reply) < 3:
        raise Refused("protocol_error", f"{name}: a reply of {len(reply)} bytes")
    if reply[2]:
        raise status_error(reply[2], name)
    return b"{}"


def what(command: Destructive, type_byte: int = SYSTEM) -> str:
    """``DELETE USER FLASH (0x01 0xA0) erases every file …``: for refusals and logs."""
    return (f"{command.spec_name} (0x{type_byte:02X} 0x{command.opcode:02X}) "
            f"{command.effect}")
