"""The brick's vocabulary, each fact once: ports, mailboxes, sensors by kind, and the
SETOUTPUTSTATE field sets that stop a motor. The table (spec.py), the simulator, the
bridge and the orchestrator read them from here.
"""

from __future__ import annotations

from typing import Any

from .enums import Mode, RegulationMode, RunState, SensorMode, SensorType

# Ports by name; a name's index is the spec's port number.
MOTOR_PORTS = ("A", "B", "C")
SENSOR_PORTS = ("S1", "S2", "S3", "S4")
ALL_MOTORS = 0xFF  # SETOUTPUTSTATE's port for all three outputs

# Mailboxes exist while a program runs: 20 queues of QUEUE_DEPTH messages, a message
# more drops the oldest (c_cmd.h MESSAGE_QUEUE_COUNT, MESSAGES_PER_QUEUE; c_cmd.c
# cCmdMessageWrite). The host writes inboxes 0-9; a program answers in boxes 10-19.
MAILBOXES = 20
QUEUE_DEPTH = 5
INBOXES = range(0, 10)
RESPONSE_BOXES = range(10, 20)

# A sensor of fleet.yaml, by kind: the SETINPUTMODE that makes its readings what the
# kind means (the modes NXT-G gives them).
SENSOR_KINDS: dict[str, tuple[SensorType, SensorMode]] = {
    "touch": (SensorType.SWITCH, SensorMode.BOOLEANMODE),
    "light": (SensorType.LIGHT_INACTIVE, SensorMode.PCTFULLSCALEMODE),
    "light_active": (SensorType.LIGHT_ACTIVE, SensorMode.PCTFULLSCALEMODE),
    "sound": (SensorType.SOUND_DB, SensorMode.PCTFULLSCALEMODE),
    "ultrasonic": (SensorType.LOWSPEED_9V, SensorMode.RAWMODE),
    # the NXT 2.0 colour sensor: the colour it sees (1..6, COLORS), or the light it reads
    # back with one lamp lit, or none (ambient), in percent
    "color": (SensorType.COLORFULL, SensorMode.RAWMODE),
    "color_red": (SensorType.COLORRED, SensorMode.PCTFULLSCALEMODE),
    "color_green": (SensorType.COLORGREEN, SensorMode.PCTFULLSCALEMODE),
    "color_blue": (SensorType.COLORBLUE, SensorMode.PCTFULLSCALEMODE),
    "color_none": (SensorType.COLORNONE, SensorMode.PCTFULLSCALEMODE),
    "raw": (SensorType.CUSTOM, SensorMode.RAWMODE),
}
COLOR_KINDS = tuple(k for k in SENSOR_KINDS if k.startswith("color"))
COLOR_TYPES = (SensorType.COLORFULL, SensorType.COLORRED, SensorType.COLORGREEN,
               SensorType.COLORBLUE, SensorType.COLORNONE)
# COLORFULL's SensorValue: the colour seen (c_input.iom BLACKCOLOR = 1 … WHITECOLOR = 6)
COLORS = {1: "black", 2: "blue", 3: "green", 4: "yellow", 5: "red", 6: "white"}
LS_TYPES = (SensorType.LOWSPEED, SensorType.LOWSPEED_9V)  # an I2C sensor on the port
# The LEGO ultrasonic sensor: I2C address, and the register of its distance in cm
ULTRASONIC_ADDRESS, ULTRASONIC_DISTANCE = 0x02, 0x42

# SETOUTPUTSTATE fields (all but the port) that stop a motor: BRAKE holds it where it is
# (speed-regulated to power 0, d_output.c), FLOAT lets it run down freely.
BRAKE: dict[str, Any] = {
    "power": 0, "mode": Mode.MOTORON | Mode.BRAKE | Mode.REGULATED,
    "regulation_mode": RegulationMode.REGULATION_MODE_MOTOR_SPEED,
    "run_state": RunState.MOTOR_RUN_STATE_RUNNING, "turn_ratio": 0, "tacho_limit": 0}
FLOAT: dict[str, Any] = {
    "power": 0, "mode": Mode(0), "regulation_mode": RegulationMode.REGULATION_MODE_IDLE,
    "run_state": RunState.MOTOR_RUN_STATE_IDLE, "turn_ratio": 0, "tacho_limit": 0}

STOPS = {"brake": BRAKE, "float": FLOAT}


def is_running(wire: dict[str, Any]) -> bool:
    """Does a SETOUTPUTSTATE (its wire fields) set its motor turning?"""
    return (wire["power"] != 0 and bool(wire["mode"] & Mode.MOTORON)
            and wire["run_state"] != RunState.MOTOR_RUN_STATE_IDLE)
