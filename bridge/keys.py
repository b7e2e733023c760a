"""The Zenoh key layout (DESIGN.md, a contract): every key a bridge serves or publishes.

``@`` chunks are verbatim in Zenoh: ``nxt/**`` never reaches ``@cmd`` or ``@alive``.
A lab or site prefix comes from the session's ``namespace`` setting, not from here.
"""

from __future__ import annotations

import re

ROOT = "nxt"
BRICK_NAME = re.compile(r"^[A-Za-z0-9_-]+$")
MOTOR_PORTS = ("A", "B", "C")
SENSOR_PORTS = ("1", "2", "3", "4")
RESPONSE_BOXES = range(10, 20)


def check_brick(name: str) -> str:
    if not BRICK_NAME.match(name):
        raise ValueError(f"brick name {name!r}: use letters, digits, '_' and '-' only")
    return name


def cmd(brick: str, command: str = "*") -> str:
    return f"{ROOT}/{brick}/@cmd/{command}"


def info(brick: str) -> str:
    return f"{ROOT}/{brick}/info"


def motor(brick: str, port: str) -> str:
    return f"{ROOT}/{brick}/state/motor/{port}"


def sensor(brick: str, port: str) -> str:
    return f"{ROOT}/{brick}/state/sensor/{port}"


def battery(brick: str) -> str:
    return f"{ROOT}/{brick}/state/battery"


def display(brick: str) -> str:
    """The LCD: Display.mod's 800-byte screen, raw (bridge/display.py)."""
    return f"{ROOT}/{brick}/state/display"


def link(brick: str) -> str:
    return f"{ROOT}/{brick}/state/link"


def mailbox(brick: str, box: int | str) -> str:
    return f"{ROOT}/{brick}/mailbox/{box}"


def event(brick: str, kind: str) -> str:
    return f"{ROOT}/{brick}/event/{kind}"


def alive(brick: str, what: str) -> str:
    """Liveliness tokens: ``bridge`` (the process is up), ``brick`` (the link answers)."""
    return f"{ROOT}/{brick}/@alive/{what}"
