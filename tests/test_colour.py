"""The NXT 2.0 colour sensor: the simulator's (checked against LEGO 1.29 c_input.c worked by
hand), as a sensor kind of fleet.yaml, in the telemetry and in the recording."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
import zenoh
from helpers import client_config, free_port, nxtfleet, run
from test_recorder import read
from test_sim import Sim

from nxtfleet.bridge.sim.inputs import ColourSensor, classify


@pytest.fixture
def sim() -> Sim:
    return Sim(color="1,S3")  # colour sensors in ports 1 and 3, as ?color=1,S3 plugs them


# Calibrated (red, green, blue, blank) -> colour, each worked through c_input.c
# cInputCalcSensorValues' COLORFULL tree by hand, at the edges of its thresholds.
@pytest.mark.parametrize(("readings", "colour"), [
    # red dominant
    ((64, 10, 10, 200), 1),     # red < 65: black
    ((109, 10, 10, 39), 1),     # red < 110 with the background < 40: black
    ((109, 10, 10, 40), 5),     # background 40: 2*10 - 10/4 = 18 < 109: red
    ((300, 200, 100, 200), 4),  # 100 + 25 + 12 = 137 < 200 and 2*200 > 300: yellow
    ((300, 170, 170, 200), 5),  # not yellow (233 > 170); 340 - 42 = 298 < 300: red
    ((300, 172, 170, 200), 6),  # 344 - 43 = 301, not < 300; nothing dark: white
    ((100, 60, 60, 200), 1),    # not yellow, 120 - 15 = 105 not < 100; green < 70: black
    # green dominant (red not above blue)
    ((100, 300, 10, 200), 4),   # 2*10 < 100: yellow
    ((100, 300, 200, 200), 3),  # 100 + 25 = 125 < 300: green
    ((260, 300, 260, 200), 6),  # 260 + 65 = 325, not < 300 either way: white
    ((60, 70, 60, 200), 1),     # 75 not < 70 either way; red < 70: black
    # blue dominant
    ((10, 20, 47, 200), 1),     # blue < 48: black
    ((100, 100, 151, 200), 2),  # 100*48 >> 5 = 150 < 151 for red and green: blue
    ((100, 200, 210, 200), 2),  # green: 300 > 210, but red*58 >> 5 = 181 < 210: blue
    ((150, 190, 200, 200), 2),  # 271, 344 not < 200; 150 + 18 = 168 < 200: blue
    ((140, 140, 150, 200), 6),  # 253 not < 150; 157 not < 150: white
    ((59, 90, 100, 200), 1),    # 88 < 100 but 135 not; 106, 163 not < 100; red < 60: black
])
def test_classify_follows_the_firmware(readings: tuple[int, int, int, int], colour: int
                                       ) -> None:
    assert classify(*readings) == colour


def test_colourfull_sees_the_colour_once_valid(sim: Sim) -> None:
    sim.call("set_input_mode", port=0, sensor_type="COLORFULL", sensor_mode="RAWMODE")
    sim.run(0.398)  # c_input.c INVALID_RELOAD_COLOR: 400 ticks
    assert sim.sensor(0)["valid"] is False
    sim.run(0.004)
    values = sim.sensor(0)
    assert values["valid"] is True and values["scaled_value"] == 6  # white, the default
    for surface, colour in [("black", 1), ("blue", 2), ("green", 3), ("yellow", 4),
                            ("red", 5)]:
        sim.brick.colour[0].see(surface)
        assert sim.sensor(0)["scaled_value"] == colour, surface
    assert (values["raw_value"], values["normalized_value"]) == (0, 0)  # Colors[] has them


def test_lamp_modes_read_the_light_back_on_the_colour_scale(sim: Sim) -> None:
    sim.brick.colour[2].see((500, 300, 100, 71))
    for lamp, ad in [("COLORRED", 500), ("COLORGREEN", 300), ("COLORBLUE", 100),
                     ("COLORNONE", 71)]:
        sim.call("set_input_mode", port=2, sensor_type=lamp, sensor_mode="PCTFULLSCALEMODE")
        sim.run(0.5)
        v = sim.sensor(2)
        # cInputCalcFullScale(ad, COLORSENSORBGMIN 71, COLORSENSORBGPCTDYN 93, FALSE)
        normalized = min(max(ad - 71, 0) * 100 // 93, 1023)
        assert (v["valid"], v["raw_value"], v["normalized_value"]) == (True, ad, normalized)
        assert v["scaled_value"] == normalized * 100 // 1023, lamp


def test_a_port_without_a_colour_sensor_stays_invalid(sim: Sim) -> None:
    sim.call("set_input_mode", port=1, sensor_type="COLORFULL")
    sim.run(2.0)
    assert sim.sensor(1)["valid"] is False


def test_colour_surfaces_are_what_they_are_named() -> None:
    for surface, colour in [("black", 1), ("blue", 2), ("green", 3), ("yellow", 4),
                            ("red", 5), ("white", 6)]:
        assert classify(*ColourSensor(surface).calibrated()) == colour


def test_a_colour_sensor_in_fleet_yaml_reaches_telemetry_and_the_recording(
        tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    (tmp_path / "fleet.yaml").write_text(yaml.safe_dump({
        "name": "colour", "zenoh": {"listen": [endpoint]},
        "bricks": [{"name": "eye", "link": "sim:eye", "motors": {"A": "arm"},
                    "sensors": {"S3": "color", "S2": "color_red"}}],
        "choreography": [{"wait": 1.5}], "telemetry": {"record": "eye.rrd"}}))
    proc = nxtfleet("up", "--once", "fleet.yaml", cwd=tmp_path)
    samples: list[dict] = []
    try:
        with zenoh.open(client_config(endpoint)) as s:
            sub = s.declare_subscriber("nxt/eye/state/sensor/*", lambda x: samples.append(
                (str(x.key_expr), json.loads(x.payload.to_bytes()))))
            out, err = proc.communicate(timeout=120)
            sub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out + err
    seen = {k: v for k, v in samples if v["valid"]}
    assert seen["nxt/eye/state/sensor/3"]["color"] == "white"  # COLORFULL, by name
    assert seen["nxt/eye/state/sensor/3"]["scaled_value"] == 6
    red = seen["nxt/eye/state/sensor/2"]  # the red lamp off white: (620 - 71) * 100 // 93
    assert red["raw_value"] == 620 and red["normalized_value"] == 590 and "color" not in red
    rows = read(tmp_path / "eye.rrd")
    assert [v for _, v in rows["/bricks/eye/sensor/3/color"]] == ["white"]  # on change
    assert rows["/bricks/eye/sensor/2"] and {v for _, v in rows["/bricks/eye/sensor/2"]} >= {57}


def test_a_bad_colour_port_is_a_fleet_file_error(tmp_path: Path) -> None:
    (tmp_path / "fleet.yaml").write_text("name: c\nbricks:\n  - {name: e, link: 'sim:e?color=9'}\n")
    out = run(tmp_path, "up", "fleet.yaml")
    assert out.returncode == 2 and "'9' is not a sensor port (1..4)" in out.stderr, out.stderr
