"""The bridge as a real process, spoken to by a plain Zenoh client (only zenoh imported)."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from helpers import ROOT, call, client_config, run, start_bridge, start_sim, wait_for

ALL_COMMANDS = [
    ("get_firmware_version", {}, {"protocol_minor", "protocol_major", "firmware_minor",
                                  "firmware_major"}),
    ("get_device_info", {}, {"brick_name", "bt_address", "signal_strength", "free_flash"}),
    ("play_tone", {"frequency": 440, "duration": 50, "reply": True}, set()),
    ("play_sound_file", {"loop": False, "file_name": "! Click.rso", "reply": True}, set()),
    ("stop_sound_playback", {}, set()),
    ("set_input_mode", {"port": "S4", "sensor_type": "LOWSPEED_9V", "sensor_mode": "RAWMODE",
                        "reply": True}, set()),
    ("set_output_state", {"port": "A", "power": 60, "mode": ["MOTORON", "REGULATED"],
                          "regulation_mode": "MOTOR_SPEED", "run_state": "RUNNING",
                          "tacho_limit": 90, "reply": True}, set()),
    ("get_output_state", {"port": "A"}, {"port", "power", "mode", "regulation_mode",
                                         "turn_ratio", "run_state", "tacho_limit",
                                         "tacho_count", "block_tacho_count", "rotation_count"}),
    ("get_input_values", {"port": 0}, {"port", "valid", "calibrated", "sensor_type",
                                       "sensor_mode", "raw_value", "normalized_value",
                                       "scaled_value", "calibrated_value"}),
    ("reset_input_scaled_value", {"port": 1}, set()),
    ("reset_motor_position", {"port": "A", "relative": True}, set()),
    ("get_battery_level", {}, {"voltage"}),
    ("keep_alive", {}, {"sleep_time_limit"}),
    ("ls_write", {"port": 3, "tx_data": "0242", "rx_data_length": 1}, set()),
    ("ls_get_status", {"port": 3}, {"bytes_ready"}),
    ("ls_read", {"port": 3}, {"bytes_read", "rx_data"}),
    ("start_program", {"file_name": "echo.rxe"}, set()),
    ("get_current_program_name", {}, {"file_name"}),
    ("message_write", {"inbox": 1, "message": "hi"}, set()),
    ("message_read", {"remote_inbox": 11, "local_inbox": 1, "remove": True},  # echo: 1 -> 11
     {"local_inbox", "message", "message_hex"}),
    ("stop_program", {}, set()),
]


@pytest.fixture(params=["sim", "serial", "tcp", "usb"])
def bridge_link(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sim":
        yield "sim:b1"
    elif request.param == "usb":
        yield "usb:b1?backend=sim"
    else:
        sim = start_sim("b1", "--pty", str(tmp_path / "pty"), "--tcp", "127.0.0.1:0")
        yield f"serial:{tmp_path / 'pty'}" if request.param == "serial" else f"tcp:{sim.tcp}"
        sim.stop()


def test_every_command_on_every_link(bridge_link: str) -> None:
    bridge = start_bridge("b1", bridge_link, "--motor-rate", "0", "--sensor-rate", "0",
                          "--drain-rate", "0")  # message_read below reads box 11 itself
    try:
        with zenoh.open(client_config(bridge.endpoint)) as s:
            wait_for(lambda: list(s.liveliness().get("nxt/b1/@alive/brick", timeout=1)))
            for name, body, fields in ALL_COMMANDS:
                if name in ("get_current_program_name", "message_write"):
                    wait_for(lambda: call(s, "b1", "get_current_program_name", {})[0])
                if name in ("ls_write", "ls_get_status"):
                    time.sleep(0.05)  # data valid 20 ms after SETINPUTMODE; I2C takes ms
                if name == "message_read":
                    time.sleep(0.05)  # echo.rxe looks at its inboxes every 20 ms
                ok, payload = call(s, "b1", name, body)
                assert ok, (name, payload)
                reply = json.loads(payload)
                assert set(reply) == fields, (name, reply)
                if name == "message_read":
                    assert reply["message"] == "hi" and reply["message_hex"] == "6869"
                if name == "get_current_program_name":
                    assert reply["file_name"] == "echo.rxe"
    finally:
        assert bridge.stop() == 0


@pytest.fixture(scope="module")
def bridge() -> Iterator[tuple[zenoh.Session, str]]:
    b = start_bridge("b2", "sim:b2", "--motor-rate", "20", "--sensor-rate", "5")
    with zenoh.open(client_config(b.endpoint)) as s:
        wait_for(lambda: list(s.liveliness().get("nxt/b2/@alive/brick", timeout=1)))
        yield s, b.endpoint
    assert b.stop() == 0


BAD = [
    ("get_output_state", b"not json", None, "not JSON"),
    ("get_output_state", json.dumps([1, 2]).encode(), None, "JSON object"),
    ("get_output_state", json.dumps({"port": "Q"}).encode(), "port", "unknown name"),
    ("get_output_state", json.dumps({"port": True}).encode(), "port", "integer"),
    ("set_output_state", json.dumps({"port": 0, "power": 101, "mode": 1,
                                     "run_state": 32}).encode(), "power", "-100..100"),
    ("set_output_state", json.dumps({"port": 0}).encode(), "power", "missing"),
    ("play_tone", json.dumps({"frequency": 20, "duration": 1}).encode(), "frequency",
     "200..14000"),
    ("message_write", json.dumps({"inbox": 0, "message": "x" * 59}).encode(), "message",
     "at most 58"),
    ("message_write", json.dumps({"inbox": 0, "message_hex": "zz"}).encode(), "message_hex",
     "not hex"),
    ("ls_write", json.dumps({"port": 0, "tx_data": "00" * 17}).encode(), "tx_data",
     "at most 16"),
    ("get_battery_level", json.dumps({"colour": 1}).encode(), "colour", "unknown field"),
    ("frobnicate", b"{}", "", "unknown command"),
    ("raw", bytes(65), "", "2..64"),
    ("raw", b"\x02\x0b", "", "not a command"),
    ("get_output_state", json.dumps({"port": 0, "reply": "yes"}).encode(), "reply",
     "true or false"),
]


@pytest.mark.parametrize("name,payload,field,text", BAD)
def test_bad_input_gets_a_specific_error(bridge, name: str, payload: bytes, field: str | None,
                                         text: str) -> None:
    s, _ = bridge
    ok, body = call(s, "b2", name, payload)
    assert not ok
    error = json.loads(body)
    assert error["status"] is None and text in error["message"], error
    if field is not None:
        assert error["field"] == field


def test_brick_status_is_reply_err_with_the_status(bridge) -> None:
    s, _ = bridge
    ok, body = call(s, "b2", "message_read", {"remote_inbox": 10})
    assert not ok
    assert json.loads(body)["status"] == 0xEC and json.loads(body)["error"] == "no_active_program"


def test_flood_of_queries_is_all_answered(bridge) -> None:
    """Thousands of queries at once: each gets an answer, and the bridge keeps serving."""
    s, _ = bridge
    pending = [s.get("nxt/b2/@cmd/get_battery_level", payload=b"{}", timeout=30)
               for _ in range(2000)]
    pending += [s.get("nxt/b2/@cmd/get_battery_level", payload=b"oops", timeout=30)
                for _ in range(500)]
    answers = [list(handler) for handler in pending]
    assert all(len(a) == 1 for a in answers)
    good = [a[0] for a in answers[:2000]]
    assert all(r.ok is not None or b"busy" in r.err.payload.to_bytes() for r in good)
    assert sum(r.ok is not None for r in good) > 0
    assert all(r.err is not None and b"not JSON" in r.err.payload.to_bytes()
               for a in answers[2000:] for r in a)
    ok, body = call(s, "b2", "get_battery_level", {})
    assert ok and json.loads(body) == {"voltage": 9000}


def test_wildcards_never_reach_commands(bridge) -> None:
    s, _ = bridge
    sub = s.declare_subscriber("nxt/**")
    replies = list(s.get("nxt/**", timeout=2))
    assert [str(r.ok.key_expr) for r in replies if r.ok] == ["nxt/b2/info"]
    call(s, "b2", "play_tone", {"frequency": 440, "duration": 10})  # a command goes by
    time.sleep(0.3)
    keys_seen = set()
    while (sample := sub.try_recv()) is not None:
        keys_seen.add(str(sample.key_expr))
    assert keys_seen and not any("@" in k for k in keys_seen)
    assert "nxt/b2/state/motor/A" in keys_seen
    sub.undeclare()


def test_telemetry_is_stamped_with_the_sample_time(bridge) -> None:
    s, _ = bridge
    sub = s.declare_subscriber("nxt/b2/state/motor/B")
    samples = [json.loads(sub.recv().payload.to_bytes()) for _ in range(5)]
    stamps = [x["t_ns"] for x in samples]
    assert stamps == sorted(stamps) and abs(stamps[-1] - time.time_ns()) < 5e9
    assert samples[0]["port"] == 1
    sub.undeclare()


def test_mailbox_echo_in_order_exactly_once(bridge) -> None:
    s, _ = bridge
    sub = s.declare_subscriber("nxt/b2/mailbox/*")
    assert call(s, "b2", "start_program", {"file_name": "echo.rxe"})[0]
    wait_for(lambda: call(s, "b2", "get_current_program_name", {})[0])
    wait_for(lambda: call(s, "b2", "message_write", {"inbox": 9, "message": "warmup"})[0])
    assert sub.recv().payload.to_bytes() == b"warmup"
    n = 200
    for i in range(n):  # a steady stream within the drain rate: none may be lost
        ok, body = call(s, "b2", "message_write", {"inbox": i % 3, "message": f"msg {i}"})
        assert ok, body
        time.sleep(0.005)
    got: dict[str, list[bytes]] = {}
    deadline = time.monotonic() + 20
    while sum(map(len, got.values())) < n and time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.01)
            continue
        got.setdefault(str(sample.key_expr), []).append(sample.payload.to_bytes())
    for k in range(3):
        expected = [f"msg {i}".encode() for i in range(n) if i % 3 == k]
        assert got[f"nxt/b2/mailbox/{10 + k}"] == expected
    time.sleep(0.3)
    assert sub.try_recv() is None  # exactly once: nothing more
    call(s, "b2", "stop_program", {})
    sub.undeclare()


def test_duplicate_bridge_is_refused(bridge) -> None:
    _, endpoint = bridge
    proc = run(ROOT, "bridge", "--brick", "b2", "--link", "sim:x", "-e", endpoint, timeout=30)
    assert proc.returncode != 0
    assert "another bridge already serves brick 'b2'" in proc.stderr


def test_sigterm_exits_cleanly_within_a_second() -> None:
    b = start_bridge("b3", "sim:b3")
    t0 = time.monotonic()
    assert b.stop(timeout=5) == 0
    assert time.monotonic() - t0 < 1.0


def test_an_ultrasonic_port_publishes_its_distance() -> None:
    bridge = start_bridge("us1", "sim:us1", "--motor-rate", "0", "--sensor-rate", "20",
                          "--sensors", "4")
    try:
        with zenoh.open(client_config(bridge.endpoint)) as s:
            samples = s.declare_subscriber("nxt/us1/state/sensor/4",
                                           zenoh.handlers.FifoChannel(256))
            wait_for(lambda: call(s, "us1", "set_input_mode", {
                "port": "S4", "sensor_type": "LOWSPEED_9V", "sensor_mode": "RAWMODE",
                "reply": True})[0])
            for _ in range(100):  # the I2C read follows GETINPUTVALUES, same sample
                body = json.loads(samples.recv().payload.to_bytes())
                if "distance_cm" in body:
                    break
            assert body["distance_cm"] == 255 and body["sensor_type"] == 0x0B  # sees nothing
    finally:
        bridge.stop()
