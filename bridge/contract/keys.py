"""The Zenoh key layout (DESIGN.md, a contract): every key nxtfleet serves, publishes or
declares is built here, and every key a process receives is parsed here (``parse``).

``@`` chunks are verbatim in Zenoh: ``nxt/**`` never reaches ``@cmd`` or ``@alive``.
A lab or site prefix comes from the session's ``namespace`` setting, not from here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from ..protocol.vocab import MOTOR_PORTS, RESPONSE_BOXES, SENSOR_PORTS

ROOT = "nxt"  # one brick's keys: nxt/<brick>/…
FLEET = "nxtfleet"  # the fleet's own keys, no brick's
NAME = re.compile(r"^[A-Za-z0-9_-]+$")  # a name that is one key chunk (brick, principal)
BRICK_NAME = NAME
BOX = re.compile(r"^([A-Za-z0-9_-]+)/(\d+)$")  # a mailbox as people write it: arm/10
# The key chunks of the ports: motors by letter, sensors by number (state/sensor/1)
MOTOR_KEYS = MOTOR_PORTS
SENSOR_KEYS = tuple(name.removeprefix("S") for name in SENSOR_PORTS)
# kinds of brick keys (the chunk after the brick), and their chunk
KINDS = {"cmd": "@cmd", "info": "info", "state": "state", "mailbox": "mailbox",
         "event": "event", "alive": "@alive"}
_KIND_OF = {chunk: kind for kind, chunk in KINDS.items()}

MOVE_EVENTS = f"{FLEET}/event/move"  # every synchronized move's outcome
COMMANDER_ROOT = f"{FLEET}/commander"  # <principal>/<name>: a commander's liveliness token
FLEET_ROOT = f"{FLEET}/fleet"  # <fleet name>: nxtfleet up's token, the fleet is up


def check_brick(name: str) -> str:
    if not NAME.match(name):
        raise ValueError(f"brick name {name!r}: use letters, digits, '_' and '-' only")
    return name


# -- one brick's keys (``brick`` may be "*" in a subscription or a fan-out) -------------

def cmd(brick: str, command: str = "*") -> str:
    return f"{ROOT}/{brick}/@cmd/{command}"


def info(brick: str) -> str:
    return f"{ROOT}/{brick}/info"


def state(brick: str, what: str = "**") -> str:
    return f"{ROOT}/{brick}/state/{what}"


def motor(brick: str, port: str) -> str:
    return state(brick, f"motor/{port}")


def sensor(brick: str, port: str) -> str:
    return state(brick, f"sensor/{port}")


def battery(brick: str) -> str:
    return state(brick, "battery")


def display(brick: str) -> str:
    """The LCD: Display.mod's 800-byte screen, raw (service/display.py)."""
    return state(brick, "display")


def link(brick: str) -> str:
    return state(brick, "link")


def mailbox(brick: str, box: int | str) -> str:
    return f"{ROOT}/{brick}/mailbox/{box}"


def event(brick: str, kind: str) -> str:
    return f"{ROOT}/{brick}/event/{kind}"


def alive(brick: str, what: str) -> str:
    """Liveliness tokens: ``bridge`` (the process is up), ``brick`` (the link answers)."""
    return f"{ROOT}/{brick}/@alive/{what}"


# -- the fleet's keys -------------------------------------------------------------------

def commander(principal: str, name: str) -> str:
    """A commander's liveliness token: only ``principal`` may declare it in a lab."""
    return f"{COMMANDER_ROOT}/{principal}/{name}"


def fleet(name: str) -> str:
    return f"{FLEET_ROOT}/{name}"


# -- parsing ----------------------------------------------------------------------------

@dataclass(frozen=True)
class Key:
    """A brick key taken apart: ``nxt/arm/state/motor/A`` is brick ``arm``, kind ``state``,
    name ``motor``, port ``A``; ``nxt/arm/mailbox/10`` kind ``mailbox``, name ``10``."""

    brick: str
    kind: str  # a key of KINDS
    name: str  # the command, state, box, event kind or token; "" for info
    port: str = ""  # state/motor/<port>, state/sensor/<port>

    @property
    def box(self) -> int:
        """A mailbox key's response box (10-19)."""
        return int(self.name)


def parse(key: object) -> Key | None:
    """The parts of a brick key (a ``str`` or a ``zenoh.KeyExpr``), or of a key expression
    for every brick (``nxt/*/@cmd/sync``: brick ``*``); None for any key that is not one of
    the layout's (another root, an unknown kind, a bad brick or box)."""
    chunks = str(key).split("/")
    if len(chunks) < 3 or chunks[0] != ROOT or not (chunks[1] == "*" or NAME.match(chunks[1])):
        return None
    brick, kind, rest = chunks[1], _KIND_OF.get(chunks[2]), chunks[3:]
    if kind is None or (kind == "info") != (not rest) or "" in rest:
        return None
    if kind == "state" and len(rest) == 2:
        return Key(brick, kind, rest[0], rest[1])
    if len(rest) > 1:
        return None
    name = rest[0] if rest else ""
    if kind == "mailbox" and not (name.isdigit() and int(name) in RESPONSE_BOXES):
        return None
    return Key(brick, kind, name)
