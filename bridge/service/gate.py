"""What a bridge lets through besides checked JSON commands: raw telegrams, and the
destructive system commands (``Command.destructive`` in the protocol table).

``@cmd/raw`` takes any direct or system command except a destructive one, which is
always ``forbidden`` there: Zenoh's ACL sees keys, not payloads, so a lab can allow
a principal such a command only through its own key,
``nxt/<brick>/@cmd/delete_user_flash`` (``boot``, ``bluetooth_factory_reset``),
served only by a bridge started with ``--allow-destructive``. Its payload is the
JSON request (JSON reply) or the telegram itself (raw reply).
"""

from __future__ import annotations

from ..contract import keys
from ..protocol import BY_NAME, Command, Refused, ValidationError, destructive, telegram_limit
from ..protocol.spec import MAX_TELEGRAM, NO_REPLY, SYSTEM

FLAG = "--allow-destructive"
EFFECTS = {  # what each would do to a real brick (c_comm.c cCommInterpreteCmd)
    # DELETEUSERFLASH -> c_loader.c cLoaderFileRq: dLoaderDeleteAllFiles
    "delete_user_flash": "erases every file on the brick (programs, sounds, data)",
    # BOOTCMD over USB: IOCtrl PowerOn = BOOT, SAM-BA; the firmware must be flashed again
    "boot": "puts the brick into SAM-BA boot mode, after which it must be re-flashed",
    # BTFACTORYRESET over USB: cCommReq(FACTORYRESET)
    "bluetooth_factory_reset": "resets the brick's Bluetooth settings (pairings, name) to "
                               "the factory's",
}


def what(cmd: Command, type_byte: int = SYSTEM) -> str:
    """``DELETE_USER_FLASH (0x01 0xA0) erases every file …``: for refusals and logs."""
    effect = EFFECTS.get(cmd.name, "destroys what the brick holds")
    return f"{cmd.spec_name} (0x{type_byte:02X} 0x{cmd.opcode:02X}) {effect}"


def raw_telegram(brick: str, payload: bytes, link_type: str | None = None) -> bytes:
    """``payload`` as a telegram for ``@cmd/raw``, or why not: at most what the link
    carries (64 bytes, or 128 over Bluetooth: nxt-python's 121-byte WRITEs)."""
    limit = telegram_limit(link_type)
    if not 2 <= len(payload) <= limit:
        raise ValidationError("raw", "", f"a telegram is 2..{limit} bytes on "
                              f"{f'a {link_type} link' if link_type else 'every link'}, "
                              f"got {len(payload)}")
    if payload[0] & ~NO_REPLY not in (0x00, 0x01):
        raise ValidationError("raw", "", f"type byte 0x{payload[0]:02X} is not a command "
                                         "(0x00, 0x01, 0x80, 0x81)")
    cmd = destructive(payload)
    if cmd is not None:
        raise Refused("forbidden", f"{what(cmd, payload[0])}: never sent through @cmd/raw; "
                      f"send it to {keys.cmd(brick, cmd.name)} (served by a bridge started "
                      f"with {FLAG})")
    return payload


def destructive_request(brick: str, name: str, payload: bytes, allowed: bool) -> bytes | None:
    """For ``@cmd/<name>`` of a destructive command: ``forbidden`` unless ``allowed``; the
    payload when it is that command's telegram (answered raw). None otherwise: a JSON
    request, or not a destructive command, goes the usual way."""
    cmd = BY_NAME.get(name)
    if cmd is None or not cmd.destructive:
        return None
    if not allowed:
        raise Refused("forbidden", f"{what(cmd)}: this bridge refuses it (start it with "
                      f"{FLAG} to allow it on {keys.cmd(brick, name)})")
    if payload[:1] not in (bytes((SYSTEM,)), bytes((SYSTEM | NO_REPLY,))):
        return None
    if destructive(payload) is not cmd or len(payload) > MAX_TELEGRAM:
        raise ValidationError(name, "", f"the payload is not a {cmd.spec_name} telegram "
                              f"(01 {cmd.opcode:02X} …) nor a JSON object")
    return payload
