"""``nxtfleet demo``: the fleet file's bricks, driven directly over their links.

A small honest end-to-end run until the orchestrator exists: open every brick
of the fleet, set its sensors, run its first motor to a tacho limit, wait for
the move to end, read the sensors, and print one table. Bricks run in
parallel threads; nothing is faked: each step is a direct command on a link.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from bridge.client import Brick
from bridge.link import open_link
from bridge.protocol import NxtError

from . import ui
from .config import BrickSpec, FleetFileError, load_fleet

DEGREES, POWER = 360, 75
ULTRASONIC, TOUCH = "ultrasonic", "touch"


def load_bricks(path: Path) -> list[BrickSpec]:
    try:
        return load_fleet(path).bricks
    except FleetFileError as e:
        raise SystemExit(str(e)) from None


def exercise(spec: BrickSpec) -> dict[str, Any]:
    t0 = time.monotonic()
    result: dict[str, Any] = {"brick": spec.name, "link": spec.link}
    try:
        with Brick(open_link(spec.link)) as brick:
            fw = brick.get_firmware_version()
            result["firmware"] = f"{fw['firmware_major']}.{fw['firmware_minor']:02d}"
            result["battery"] = f"{brick.get_battery_level()['voltage']} mV"
            sensors = {port: sensor.kind for port, sensor in spec.sensors.items()}
            for port, kind in sensors.items():
                kind_type = "LOWSPEED_9V" if kind == ULTRASONIC else "SWITCH"
                mode = "RAWMODE" if kind == ULTRASONIC else "BOOLEANMODE"
                brick.set_input_mode(port=port, sensor_type=kind_type, sensor_mode=mode)
            port = next(iter(spec.motors), "A")
            brick.reset_motor_position(port=port, relative=False)
            start = brick.get_output_state(port=port)["rotation_count"]
            brick.set_output_state(port=port, power=POWER, mode=["MOTORON", "REGULATED"],
                                   regulation_mode="MOTOR_SPEED", run_state="RUNNING",
                                   tacho_limit=DEGREES)
            deadline = time.monotonic() + 10
            while brick.get_output_state(port=port)["run_state"] != 0:
                if time.monotonic() > deadline:
                    raise NxtError(f"motor {port} did not reach its limit in 10 s")
                time.sleep(0.02)
            time.sleep(0.2)  # let it coast to a stop
            end = brick.get_output_state(port=port)["rotation_count"]
            result["move"] = f"{port} {end - start:+d}° (limit {DEGREES})"
            time.sleep(0.03)  # sensor data is valid ~20 ms after SETINPUTMODE
            readings = []
            for sensor_port, kind in sensors.items():
                if kind == ULTRASONIC:
                    cm = brick.ls_query(sensor_port, bytes([0x02, 0x42]), 1)[0]
                    readings.append(f"{sensor_port} {cm} cm")
                else:
                    pressed = brick.get_input_values(port=sensor_port)["scaled_value"]
                    readings.append(f"{sensor_port} {'pressed' if pressed else 'released'}")
            result["sensors"] = ", ".join(readings) or "-"
            result["result"] = "ok"
    except NxtError as e:
        result["result"] = f"failed: {e}"
    result["time"] = f"{time.monotonic() - t0:.2f} s"
    return result


def run(fleet: Path) -> int:
    bricks = load_bricks(fleet)
    ui.say(f"nxtfleet demo: {len(bricks)} bricks from {fleet}")
    with ThreadPoolExecutor(max_workers=len(bricks)) as pool:
        results = list(pool.map(exercise, bricks))
    columns = ["brick", "link", "firmware", "battery", "move", "sensors", "time", "result"]
    ui.table("nxtfleet demo", columns, [[r.get(c, "-") for c in columns] for r in results])
    ok = sum(r["result"] == "ok" for r in results)
    ui.say(f"{ok} of {len(results)} bricks completed their move")
    return 0 if ok == len(results) else 1
