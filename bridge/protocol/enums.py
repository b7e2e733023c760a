"""Enumerations of the direct-command spec, with the spec's names.

Every enumerated or bit-field request value accepts a number, a spec name
(``"REGULATION_MODE_MOTOR_SYNC"``), the name without its common prefix or
suffix (``"MOTOR_SYNC"``, ``"RUNNING"``, ``"RAW"``), and for bit-fields a
list of names or ``"MOTORON|BRAKE"``. Decoded replies carry the members (ints, so JSON
shows numbers), or a plain number for a value the enumeration does not name.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag


class Mode(IntFlag):
    MOTORON = 0x01
    BRAKE = 0x02
    REGULATED = 0x04


class RegulationMode(IntEnum):
    REGULATION_MODE_IDLE = 0x00
    REGULATION_MODE_MOTOR_SPEED = 0x01
    REGULATION_MODE_MOTOR_SYNC = 0x02


class RunState(IntEnum):
    MOTOR_RUN_STATE_IDLE = 0x00
    MOTOR_RUN_STATE_RAMPUP = 0x10
    MOTOR_RUN_STATE_RUNNING = 0x20
    MOTOR_RUN_STATE_RAMPDOWN = 0x40


class SensorType(IntEnum):
    NO_SENSOR = 0x00
    SWITCH = 0x01
    TEMPERATURE = 0x02
    REFLECTION = 0x03
    ANGLE = 0x04
    LIGHT_ACTIVE = 0x05
    LIGHT_INACTIVE = 0x06
    SOUND_DB = 0x07
    SOUND_DBA = 0x08
    CUSTOM = 0x09
    LOWSPEED = 0x0A
    LOWSPEED_9V = 0x0B
    # Firmware 1.29 adds these after the spec's NO_OF_SENSOR_TYPES (0x0C).
    HIGHSPEED = 0x0C
    COLORFULL = 0x0D
    COLORRED = 0x0E
    COLORGREEN = 0x0F
    COLORBLUE = 0x10
    COLORNONE = 0x11


class SensorMode(IntEnum):
    """The top three bits of the mode byte; the low five are the slope."""

    RAWMODE = 0x00
    BOOLEANMODE = 0x20
    TRANSITIONCNTMODE = 0x40
    PERIODCOUNTERMODE = 0x60
    PCTFULLSCALEMODE = 0x80
    CELSIUSMODE = 0xA0
    FAHRENHEITMODE = 0xC0
    ANGLESTEPSMODE = 0xE0


SLOPEMASK = 0x1F
MODEMASK = 0xE0

# Short forms a user may type: the prefix or suffix the spec repeats on every name.
_AFFIXES: dict[type, tuple[str, str]] = {
    RegulationMode: ("REGULATION_MODE_", ""),
    RunState: ("MOTOR_RUN_STATE_", ""),
    SensorMode: ("", "MODE"),
}


def lookup(enum: type[IntEnum] | type[IntFlag], name: str) -> int:
    """The value of ``name`` in ``enum``; KeyError when it names nothing."""
    key = name.strip().upper().replace("-", "_")
    prefix, suffix = _AFFIXES.get(enum, ("", ""))
    for candidate in (key, prefix + key, key + suffix, prefix + key + suffix):
        if candidate in enum.__members__:
            return int(enum.__members__[candidate])
    raise KeyError(name)


def names(enum: type[IntEnum] | type[IntFlag]) -> list[str]:
    return list(enum.__members__)
