"""The simulated brick's firmware semantics (research/nxt.md §2, §5), on a ManualClock.

Each test drives ``SimBrick.handle`` with real telegrams and reads the replies
with the host decoder, so time moves only when a test says so.
"""

from __future__ import annotations

from typing import Any

import pytest

from nxtfleet.bridge.protocol import (
    BY_NAME,
    EmptyMailboxError,
    NoActiveProgramError,
    PendingCommunicationError,
    StatusError,
    command,
    decode_reply,
    encode_request,
)
from nxtfleet.bridge.sim.brick import SimBrick, address_for
from nxtfleet.bridge.sim.clock import ManualClock
from nxtfleet.bridge.sim.wire import PROFILES, Wire, WireDropped

WALL0 = 1_700_000_000_123_456_789


class Sim:
    """A simulated brick on a ManualClock, spoken to in telegrams."""

    def __init__(self, name: str = "SIM", **brick: Any) -> None:
        self.clock = ManualClock(wall_ns=WALL0)
        self.brick = SimBrick(name, clock=self.clock, **brick)

    def raw(self, telegram: bytes) -> bytes | None:
        return self.brick.handle(telegram)

    def call(self, name: str, **fields: Any) -> dict[str, Any]:
        """Send with a reply requested; the decoded reply (StatusError on error)."""
        reply = self.brick.handle(encode_request(name, reply=True, **fields))
        assert reply is not None, f"no reply to {name}"
        return decode_reply(command(name), reply)

    def status(self, name: str, **fields: Any) -> int:
        """The status byte of the reply."""
        reply = self.brick.handle(encode_request(name, reply=True, **fields))
        assert reply is not None
        return reply[2]

    def send(self, name: str, **fields: Any) -> None:
        assert self.brick.handle(encode_request(name, reply=False, **fields)) is None

    def run(self, seconds: float) -> None:
        self.clock.advance(seconds)
        self.brick.advance()

    def motor(self, port: int) -> dict[str, Any]:
        return self.call("get_output_state", port=port)

    def sensor(self, port: int) -> dict[str, Any]:
        return self.call("get_input_values", port=port)

    def touch(self, port: int, pressed: bool, then: float = 0.0) -> None:
        """Press or release a touch sensor now, then let ``then`` seconds pass."""
        self.brick.inputs.set_touch(port, pressed, self.clock.now())
        self.run(then)

    def start(self, program: str = "idle.rxe") -> None:
        self.call("start_program", file_name=program)
        self.run(0.05)
        assert self.call("get_current_program_name") == {"file_name": program}

    def run_until_idle(self, port: int, limit: float = 10.0, step: float = 0.002) -> float:
        """Advance in small steps until the port's run state is IDLE; the time it took."""
        t = 0.0
        while self.motor(port)["run_state"] != 0:
            assert t < limit, f"port {port} never went idle"
            self.run(step)
            t += step
        return t


@pytest.fixture
def sim() -> Sim:
    return Sim()


MOTOR_ON = {"mode": "MOTORON", "run_state": "RUNNING"}


# -- the command interpreter -------------------------------------------------------

VALID: dict[str, dict[str, Any]] = {
    "start_program": {"file_name": "idle.rxe"},
    "stop_program": {},
    "play_sound_file": {"file_name": "! Click.rso"},
    "play_tone": {"frequency": 440, "duration": 100},
    "set_output_state": {"port": 0, "power": 10, "mode": 1, "run_state": 0x20},
    "set_input_mode": {"port": 0, "sensor_type": "SWITCH"},
    "get_output_state": {"port": 1},
    "get_input_values": {"port": 2},
    "reset_input_scaled_value": {"port": 0},
    "message_write": {"inbox": 0, "message": "hi"},
    "reset_motor_position": {"port": 0},
    "get_battery_level": {},
    "stop_sound_playback": {},
    "keep_alive": {},
    "ls_get_status": {"port": 3},
    "ls_write": {"port": 3, "tx_data": b"\x02\x42", "rx_data_length": 1},
    "ls_read": {"port": 3},
    "get_current_program_name": {},
    "message_read": {"remote_inbox": 0},
    "get_firmware_version": {},
    "get_device_info": {},
}

REPLY_SIZES = {"get_output_state": 25, "get_input_values": 16, "get_battery_level": 5,
               "keep_alive": 7, "ls_get_status": 4, "ls_read": 20,
               "get_current_program_name": 23, "message_read": 64, "get_firmware_version": 7,
               "get_device_info": 33}


def test_valid_table_covers_every_command() -> None:
    # the other system commands: tests/test_system_commands.py
    assert set(VALID) == {n for n, c in BY_NAME.items() if not c.system} | {
        "get_firmware_version", "get_device_info"}


@pytest.mark.parametrize("program", [False, True])
@pytest.mark.parametrize("name", sorted(VALID))
def test_reply_lengths_are_byte_exact(sim: Sim, name: str, program: bool) -> None:
    """Whatever the status (success or error), the reply has the firmware's length."""
    if program:
        sim.start()
    sim.call("set_input_mode", port=3, sensor_type="LOWSPEED_9V")
    sim.run(0.05)
    reply = sim.raw(encode_request(name, reply=True, **VALID[name]))
    assert reply is not None
    assert reply[:2] == bytes([0x02, BY_NAME[name].opcode])
    assert len(reply) == REPLY_SIZES.get(name, 3)


@pytest.mark.parametrize("name", sorted(VALID))
def test_no_reply_for_0x80_and_0x81_telegrams(sim: Sim, name: str) -> None:
    telegram = encode_request(name, reply=False, **VALID[name])
    assert telegram[0] in (0x80, 0x81)
    assert sim.raw(telegram) is None
    assert sim.brick.arrivals[-1][1] == telegram  # it did arrive


def test_no_reply_telegrams_still_act(sim: Sim) -> None:
    sim.send("play_tone", frequency=880, duration=50)
    sim.send("set_output_state", port="B", power=30, **MOTOR_ON)
    sim.send("set_input_mode", port=0, sensor_type="SWITCH", sensor_mode="BOOLEAN")
    assert list(sim.brick.tones) == [(880, 50)]
    assert sim.motor(1)["power"] == 30 and sim.motor(1)["run_state"] == 0x20
    assert sim.sensor(0)["sensor_type"] == 0x01 and sim.sensor(0)["sensor_mode"] == 0x20


@pytest.mark.parametrize("telegram", [
    bytes.fromhex("02 0b 00 28 23"), bytes.fromhex("02 13 00 00 01 00") + bytes(58),
    bytes.fromhex("82 0b"), bytes.fromhex("03 0b"), bytes.fromhex("7f 0b"),
    bytes.fromhex("ff 0b"), bytes.fromhex("40 0d"), bytes.fromhex("00"), b"",
])
def test_no_reply_to_replies_and_unknown_types(sim: Sim, telegram: bytes) -> None:
    assert sim.raw(telegram) is None


@pytest.mark.parametrize("opcode", [0x12, 0x14, 0x18, 0x3F, 0x88, 0xFF])
def test_unknown_direct_opcode_is_0xbe_in_3_bytes(sim: Sim, opcode: int) -> None:
    assert sim.raw(bytes([0x00, opcode])) == bytes([0x02, opcode, 0xBE])
    assert sim.raw(bytes([0x80, opcode])) is None
    with pytest.raises(StatusError) as info:
        decode_reply(command("keep_alive"), bytes([0x02, 0x0D, 0xBE]))
    assert info.value.name == "unknown_opcode"


BAD_PORTS = [
    ("00 04 03 32 01 00 00 20 00 00 00 00", 3),  # SETOUTPUTSTATE port 3
    ("00 04 fe 32 01 00 00 20 00 00 00 00", 3),  # 0xFE is not "all"
    ("00 05 04 01 00", 3),
    ("00 06 03", 25),
    ("00 06 ff", 25),  # 0xFF is not accepted by GETOUTPUTSTATE
    ("00 07 04", 16),
    ("00 08 04", 3),
    ("00 0a 03 01", 3),
    ("00 0e 04", 3),  # LSGETSTATUS: 3 bytes, no count byte
    ("00 0f 04 02 01 02 42", 3),
    ("00 10 04", 3),  # LSREAD: 3 bytes
]


@pytest.mark.parametrize(("telegram", "size"), BAD_PORTS)
def test_bad_ports_are_0xc0(sim: Sim, telegram: str, size: int) -> None:
    reply = sim.raw(bytes.fromhex(telegram))
    assert reply is not None
    assert reply[2] == 0xC0 and len(reply) == size
    assert reply[3:] == bytes(size - 3)


def test_bad_port_set_output_state_changes_nothing(sim: Sim) -> None:
    sim.raw(bytes.fromhex("00 04 03 32 01 00 00 20 00 00 00 00"))
    assert all(sim.motor(p)["power"] == 0 for p in range(3))


def test_set_output_state_all(sim: Sim) -> None:
    sim.call("set_output_state", port="ALL", power=-20, mode="MOTORON|BRAKE",
             run_state="RUNNING", turn_ratio=7, tacho_limit=90)
    for p in range(3):
        s = sim.motor(p)
        assert (s["port"], s["power"], s["mode"], s["turn_ratio"], s["tacho_limit"]) == (
            p, -20, 3, 7, 90)


# -- outputs -----------------------------------------------------------------------

def test_tacho_limit_running_goes_idle_at_the_limit_and_coasts_past_it(sim: Sim) -> None:
    sim.call("set_output_state", port="A", power=50, tacho_limit=360, **MOTOR_ON)
    took = sim.run_until_idle(0)
    assert 0.70 < took < 0.80  # 360 deg at ~500 deg/s
    at_stop = sim.motor(0)
    assert 360 <= at_stop["tacho_count"] <= 370
    sim.run(0.5)
    after = sim.motor(0)
    assert after["run_state"] == 0
    assert after["tacho_count"] > at_stop["tacho_count"] + 5  # coasted on
    assert 370 < after["tacho_count"] < 420
    # the commanded fields stay as they were sent
    assert (after["power"], after["mode"], after["tacho_limit"]) == (50, 1, 360)


def test_negative_power_limit(sim: Sim) -> None:
    sim.call("set_output_state", port="C", power=-40, tacho_limit=200, **MOTOR_ON)
    sim.run_until_idle(2)
    assert -210 <= sim.motor(2)["tacho_count"] <= -200


def test_second_limited_move_is_relative_to_the_previous_target(sim: Sim) -> None:
    sim.call("set_output_state", port="A", power=50, tacho_limit=360, **MOTOR_ON)
    sim.run_until_idle(0)
    sim.run(0.5)
    first = sim.motor(0)["tacho_count"]
    overshoot = first - 360
    assert overshoot > 5
    sim.call("set_output_state", port="A", power=50, tacho_limit=360, **MOTOR_ON)
    sim.run_until_idle(0)
    sim.run(0.5)
    second = sim.motor(0)["tacho_count"]
    # target 720 (= 360 + 360), not first + 360: the overshoot is not added up
    assert abs(second - (720 + overshoot)) <= 3
    # relative to the actual position it would travel 360 + overshoot this time
    assert second - first < 360 + overshoot / 2


def test_the_target_follows_the_count_only_while_running_unlimited(sim: Sim) -> None:
    """d_output.c dOutputTachoLimitControl re-bases the target each tick of an unlimited
    RUNNING motor: coasting afterwards is not counted, so the next limit is short by it."""
    sim.call("set_output_state", port="A", power=50, tacho_limit=90, **MOTOR_ON)
    sim.run_until_idle(0)
    sim.call("set_output_state", port="A", power=50, **MOTOR_ON)  # limit 0: run forever
    sim.run(0.3)
    at_float = sim.motor(0)["tacho_count"]
    sim.call("set_output_state", port="A", power=0, mode=0, run_state="IDLE")
    sim.run(0.5)
    start = sim.motor(0)["tacho_count"]
    assert start > at_float + 5  # it coasted on
    sim.call("set_output_state", port="A", power=50, tacho_limit=100, **MOTOR_ON)
    sim.run_until_idle(0)
    assert at_float + 98 <= sim.motor(0)["tacho_count"] <= at_float + 106  # the last tick
    assert sim.motor(0)["tacho_count"] < start + 100


def test_running_unlimited_re_bases_the_target_in_the_same_tick(sim: Sim) -> None:
    """RUNNING without a limit, then at once the same with one: the limit counts from where
    the motor is, not from an old target (what a synchronized move sends)."""
    sim.call("set_output_state", port="A", power=50, tacho_limit=360, **MOTOR_ON)
    sim.run_until_idle(0)
    sim.run(0.5)
    start = sim.motor(0)["tacho_count"]
    assert start > 365  # it coasted past 360: the old target lies behind it
    for limit in (0, 100):
        sim.send("set_output_state", port="A", power=50, tacho_limit=limit, **MOTOR_ON)
    sim.run_until_idle(0)
    assert start + 100 <= sim.motor(0)["tacho_count"] <= start + 106


def test_an_idle_or_float_command_does_not_re_base_the_target(sim: Sim) -> None:
    """Limit 0 with IDLE sets MotorRunForever but nothing follows the count: the next limit
    still counts from the previous target (the "motors remember positions" effect)."""
    sim.call("set_output_state", port="A", power=50, tacho_limit=360, **MOTOR_ON)
    sim.run_until_idle(0)
    sim.call("set_output_state", port="A", power=0, mode=0, run_state="IDLE")
    sim.run(0.5)
    overshoot = sim.motor(0)["tacho_count"] - 360
    assert overshoot > 5
    sim.call("set_output_state", port="A", power=50, tacho_limit=360, **MOTOR_ON)
    sim.run_until_idle(0)
    assert 720 <= sim.motor(0)["tacho_count"] <= 726


def test_rampdown_ends_close_to_the_target(sim: Sim) -> None:
    sim.call("set_output_state", port="B", power=50, **MOTOR_ON)
    sim.run(0.5)
    start = sim.motor(1)["tacho_count"]
    sim.call("set_output_state", port="B", power=0, mode="MOTORON", run_state="RAMPDOWN",
             tacho_limit=180)
    sim.run(0.2)
    midway = sim.motor(1)
    assert midway["run_state"] == 0x40 and 0 < midway["tacho_count"] - start < 180
    sim.run_until_idle(1, step=0.01)
    sim.run(0.5)
    assert abs(sim.motor(1)["tacho_count"] - (start + 180)) <= 2


def test_rampup_starts_slow(sim: Sim) -> None:
    sim.call("set_output_state", port="A", power=80, mode="MOTORON", run_state="RAMPUP",
             tacho_limit=720)
    sim.call("set_output_state", port="B", power=80, **MOTOR_ON)
    sim.run(0.2)
    ramping, running = sim.motor(0)["tacho_count"], sim.motor(1)["tacho_count"]
    assert 0 < ramping < running / 2
    sim.run_until_idle(0)
    assert sim.motor(0)["tacho_count"] >= 720


def test_running_without_motoron_reads_back_idle(sim: Sim) -> None:
    """c_output.c cOutputCtrl: without MOTORON the speed is not applied and UPDATE_MODE
    calls dOutputSetSpeed(IDLE): the run state reads IDLE, the fields stay as sent."""
    sim.call("set_output_state", port="B", power=60, mode="BRAKE", run_state="RUNNING")
    s = sim.motor(1)
    assert (s["power"], s["mode"], s["run_state"]) == (60, 2, 0)
    sim.run(0.5)
    assert sim.motor(1)["tacho_count"] == 0  # it never moved
    sim.call("set_output_state", port="B", power=60, **MOTOR_ON)
    sim.run(0.3)
    sim.call("set_output_state", port="B", power=60, mode="BRAKE", run_state="RUNNING")
    before = sim.motor(1)["tacho_count"]
    assert sim.motor(1)["run_state"] == 0
    sim.run(0.5)
    assert sim.motor(1)["tacho_count"] > before + 10  # IDLE coasts, brake or not


def test_without_motoron_a_limit_still_moves_the_target(sim: Sim) -> None:
    """dOutputSetTachoLimit runs whatever the mode, in the direction of the driver's
    speeds; at rest both are 0 and it counts backwards: a following 100 deg move is used
    up by it and ends where it began, while after a forward run it adds up."""
    sim.call("set_output_state", port="A", power=50, mode=0, run_state="RUNNING",
             tacho_limit=100)
    sim.call("set_output_state", port="A", power=50, tacho_limit=100, **MOTOR_ON)
    assert sim.motor(0)["run_state"] == 0 and sim.motor(0)["tacho_count"] == 0
    sim.call("set_output_state", port="B", power=50, tacho_limit=100, **MOTOR_ON)
    sim.run(0.05)
    sim.call("set_output_state", port="B", power=50, mode=0, run_state="RUNNING",
             tacho_limit=100)  # the set speed is still 50: forward
    sim.call("set_output_state", port="B", power=50, tacho_limit=100, **MOTOR_ON)
    sim.run_until_idle(1)
    assert 300 <= sim.motor(1)["tacho_count"] <= 306


@pytest.mark.parametrize("run_state", ["RAMPUP", "RAMPDOWN"])
def test_ramps_with_limit_0_end_at_once(sim: Sim, run_state: str) -> None:
    """The ramps compare the count with the stale target even without a limit
    (dOutputRampUpFunction, dOutputRampDownFunction): at or past it they end in the same
    tick (cOutputCtrl runs dOutputCtrl after applying the command) instead of ramping
    forever, so the next telegram already reads IDLE."""
    sim.call("set_output_state", port="A", power=70, **MOTOR_ON)  # target follows the count
    sim.run(0.3)
    sim.call("set_output_state", port="A", power=20 if run_state == "RAMPDOWN" else 90,
             mode="MOTORON", run_state=run_state)
    assert sim.motor(0)["run_state"] == 0


def test_rampup_with_limit_0_from_rest_ends_at_once_with_a_kick(sim: Sim) -> None:
    sim.call("set_output_state", port="C", power=50, mode="MOTORON", run_state="RAMPUP")
    assert sim.motor(2)["run_state"] == 0
    sim.run(0.5)
    # the drive was set to 50 and then decayed by one unit per ms (dOutputMotorIdleControl)
    assert 0 < sim.motor(2)["tacho_count"] < 30


def test_rampup_starts_from_the_current_power(sim: Sim) -> None:
    """dOutputSetSpeed keeps MotorTargetSpeed: a ramp from a running motor starts at its
    power, not at MIN_MOVEMENT_POWER."""
    fresh, running = Sim(), Sim()
    running.call("set_output_state", port="A", power=60, **MOTOR_ON)
    running.run(0.5)
    for s in (fresh, running):
        s.call("set_output_state", port="A", power=80, mode="MOTORON", run_state="RAMPUP",
               tacho_limit=2000)
    starts = [s.motor(0)["tacho_count"] for s in (fresh, running)]
    for s in (fresh, running):
        s.run(0.2)
    moved = [s.motor(0)["tacho_count"] - start for s, start in zip((fresh, running), starts,
                                                                    strict=True)]
    assert moved[0] < 40 and moved[1] > 100  # ~10-15 against ~60-65 units of power


def test_rampup_at_or_above_the_power_is_running_at_once(sim: Sim) -> None:
    sim.call("set_output_state", port="A", power=60, **MOTOR_ON)
    sim.run(0.5)
    sim.call("set_output_state", port="A", power=40, mode="MOTORON", run_state="RAMPUP",
             tacho_limit=300)
    s = sim.motor(0)
    assert (s["run_state"], s["power"]) == (0x20, 40)
    before = s["tacho_count"]
    sim.run(0.2)
    assert sim.motor(0)["tacho_count"] - before == pytest.approx(120, abs=6)  # still 60
    sim.run_until_idle(0)


def test_rampdown_from_rest_is_running_and_never_moves(sim: Sim) -> None:
    """dOutputSetSpeed: RAMPDOWN to a power at or above MotorSetSpeed (0 at rest) becomes
    RUNNING with the speeds unchanged, and a set speed of 0 never reaches a limit."""
    sim.call("set_output_state", port="A", power=50, mode="MOTORON|REGULATED",
             regulation_mode="MOTOR_SPEED", run_state="RAMPDOWN", tacho_limit=180)
    sim.run(1.0)
    s = sim.motor(0)
    assert (s["run_state"], s["tacho_count"]) == (0x20, 0)


def test_reset_motor_position(sim: Sim) -> None:
    sim.call("set_output_state", port="A", power=50, tacho_limit=100, **MOTOR_ON)
    sim.run_until_idle(0)
    sim.run(0.5)
    s = sim.motor(0)
    count = s["tacho_count"]
    assert s["block_tacho_count"] == s["rotation_count"] == count > 100
    sim.call("reset_motor_position", port="A", relative=True)
    s = sim.motor(0)
    assert (s["tacho_count"], s["block_tacho_count"], s["rotation_count"]) == (count, 0, count)
    sim.call("set_output_state", port="A", power=50, tacho_limit=100, **MOTOR_ON)
    sim.run_until_idle(0)
    sim.run(0.5)
    s = sim.motor(0)
    moved = s["tacho_count"] - count
    assert s["block_tacho_count"] == moved and s["rotation_count"] == s["tacho_count"]
    sim.call("reset_motor_position", port="A", relative=False)
    s2 = sim.motor(0)
    assert (s2["tacho_count"], s2["block_tacho_count"], s2["rotation_count"]) == (
        s["tacho_count"], moved, 0)


@pytest.mark.parametrize("power", [10, 30, 75, 100, -60])
def test_speed_is_about_10_degrees_per_second_per_unit_of_power(sim: Sim, power: int) -> None:
    sim.call("set_output_state", port="C", power=power, **MOTOR_ON)
    sim.run(0.2)  # settle
    before = sim.motor(2)["tacho_count"]
    sim.run(1.0)
    speed = sim.motor(2)["tacho_count"] - before
    assert speed == pytest.approx(10 * power, rel=0.02, abs=2)


def test_unregulated_motor_slows_with_the_battery_regulated_does_not() -> None:
    speeds = {}
    for mv in (9000, 7200):
        for mode in ("MOTORON", "MOTORON|REGULATED"):
            s = Sim(battery_mv=mv)
            s.call("set_output_state", port="A", power=40, mode=mode,
                   regulation_mode="MOTOR_SPEED", run_state="RUNNING")
            s.run(0.3)
            before = s.motor(0)["tacho_count"]
            s.run(1.0)
            speeds[mv, mode] = s.motor(0)["tacho_count"] - before
    assert speeds[9000, "MOTORON"] == pytest.approx(400, abs=4)
    assert speeds[7200, "MOTORON"] == pytest.approx(400 * 7200 / 9000, abs=4)
    assert speeds[7200, "MOTORON|REGULATED"] == pytest.approx(400, abs=4)
    assert speeds[9000, "MOTORON|REGULATED"] == pytest.approx(400, abs=4)


def test_battery_drains_with_motor_use() -> None:
    busy, idle = Sim(), Sim()
    busy.call("set_output_state", port="ALL", power=100, **MOTOR_ON)
    for s in (busy, idle):
        s.run(10.0)
    assert idle.call("get_battery_level")["voltage"] == 9000
    assert busy.call("get_battery_level")["voltage"] < 9000 - 5


def sync_pair(sim: Sim, turn: int, tacho_limit: int = 0, power: int = 50) -> None:
    for port in ("A", "B"):
        sim.call("set_output_state", port=port, power=power, mode="MOTORON|REGULATED",
                 regulation_mode="REGULATION_MODE_MOTOR_SYNC", turn_ratio=turn,
                 run_state="RUNNING", tacho_limit=tacho_limit)


def counts(sim: Sim) -> tuple[int, int]:
    return sim.motor(0)["tacho_count"], sim.motor(1)["tacho_count"]


def test_sync_turn_0_moves_both_equally(sim: Sim) -> None:
    sync_pair(sim, 0)
    sim.run(1.0)
    a, b = counts(sim)
    assert a == b and a == pytest.approx(500, rel=0.05)


@pytest.mark.parametrize(("turn", "stopped"), [(50, 0), (-50, 1)])
def test_sync_turn_50_stops_one_motor(sim: Sim, turn: int, stopped: int) -> None:
    sync_pair(sim, turn)
    sim.run(1.0)
    c = counts(sim)
    assert abs(c[stopped]) <= 1
    assert c[1 - stopped] == pytest.approx(500, rel=0.05)


@pytest.mark.parametrize(("turn", "reversed_"), [(100, 0), (-100, 1)])
def test_sync_turn_100_reverses_one_motor(sim: Sim, turn: int, reversed_: int) -> None:
    sync_pair(sim, turn)
    sim.run(1.0)
    c = counts(sim)
    assert c[reversed_] < -400 and c[1 - reversed_] > 400
    assert abs(c[0] + c[1]) <= 2


def test_sync_needs_both_motors(sim: Sim) -> None:
    """One motor in sync mode alone turns at its own speed, with no partner to follow."""
    sim.call("set_output_state", port="A", power=50, mode="MOTORON|REGULATED",
             regulation_mode="MOTOR_SYNC", turn_ratio=50, run_state="RUNNING")
    sim.run(1.0)
    assert sim.motor(0)["tacho_count"] == pytest.approx(500, rel=0.05)


def test_sync_pair_with_limit_stops_together(sim: Sim) -> None:
    sync_pair(sim, 0, tacho_limit=300)
    sim.run_until_idle(0)
    assert sim.motor(1)["run_state"] == 0
    a, b = counts(sim)
    assert 300 <= a <= 310 and abs(a - b) <= 1


def test_a_sync_motor_without_a_partner_ignores_its_limit(sim: Sim) -> None:
    """dOutputSyncTachoLimitControl finds no pair and checks nothing."""
    sim.call("set_output_state", port="A", power=50, mode="MOTORON|REGULATED",
             regulation_mode="MOTOR_SYNC", run_state="RUNNING", tacho_limit=100)
    sim.run(1.0)
    assert sim.motor(0)["run_state"] == 0x20 and sim.motor(0)["tacho_count"] > 400


def test_a_sync_pair_ends_at_once_when_the_partner_has_no_limit(sim: Sim) -> None:
    """Turn 0: the pair stops when either motor is at its target, and an unlimited
    partner's target is its count: limiting one motor of a running pair stops both."""
    sync_pair(sim, 0)
    sim.run(0.3)
    sim.call("set_output_state", port="A", power=50, mode="MOTORON|REGULATED",
             regulation_mode="MOTOR_SYNC", run_state="RUNNING", tacho_limit=500)
    assert sim.motor(0)["run_state"] == 0 and sim.motor(1)["run_state"] == 0


def test_power_0_running_regulated_holds(sim: Sim) -> None:
    sim.call("set_output_state", port="A", power=50, **MOTOR_ON)
    sim.run(0.5)
    before = sim.motor(0)["tacho_count"]
    sim.call("set_output_state", port="A", power=0, mode="MOTORON|BRAKE|REGULATED",
             regulation_mode="MOTOR_SPEED", run_state="RUNNING")
    sim.run(0.5)
    held = sim.motor(0)
    assert abs(held["tacho_count"] - before) <= 2
    assert held["run_state"] == 0x20
    # a coasting motor, for comparison, rolls on well past where it was told to stop
    sim.call("set_output_state", port="A", power=50, **MOTOR_ON)
    sim.run(0.5)
    before = sim.motor(0)["tacho_count"]
    sim.call("set_output_state", port="A", power=0, mode=0, run_state="IDLE")
    sim.run(0.5)
    assert sim.motor(0)["tacho_count"] - before > 10


def test_motor_time_is_not_lost_between_sub_tick_calls(sim: Sim) -> None:
    """Telegrams every half tick: the motor still moves at its speed."""
    sim.call("set_output_state", port="A", power=50, **MOTOR_ON)
    for _ in range(1000):
        sim.run(0.0005)
    assert sim.motor(0)["tacho_count"] == pytest.approx(243, abs=3)  # 0.5 s incl. spin-up


def test_motor_time_with_float_steps() -> None:
    """1 ms steps on a float clock move the motor as far as one 1 s step does."""
    fine, coarse = Sim(), Sim()
    for s in (fine, coarse):
        s.call("set_output_state", port="A", power=50, tacho_limit=1000, **MOTOR_ON)
    for _ in range(1000):
        fine.run(0.001)
    coarse.run(1.0)
    assert abs(fine.motor(0)["tacho_count"] - coarse.motor(0)["tacho_count"]) <= 1


# -- inputs ------------------------------------------------------------------------

def test_sensor_type_and_mode_are_reported(sim: Sim) -> None:
    sim.call("set_input_mode", port="S3", sensor_type="LIGHT_ACTIVE",
             sensor_mode="PCTFULLSCALEMODE")
    s = sim.sensor(2)
    assert (s["port"], s["sensor_type"], s["sensor_mode"], s["calibrated"]) == (
        2, 0x05, 0x80, False)


@pytest.mark.parametrize(("sensor_type", "delay"), [
    ("SWITCH", 0.020), ("LIGHT_ACTIVE", 0.020), ("LOWSPEED_9V", 0.020), ("SOUND_DB", 0.300),
    ("SOUND_DBA", 0.300),
])
def test_data_invalid_after_set_input_mode(sim: Sim, sensor_type: str, delay: float) -> None:
    sim.run(1.0)
    assert sim.sensor(0)["valid"] is True
    sim.call("set_input_mode", port=0, sensor_type=sensor_type)
    assert sim.sensor(0)["valid"] is False
    sim.run(delay - 0.002)
    assert sim.sensor(0)["valid"] is False
    sim.run(0.004)
    assert sim.sensor(0)["valid"] is True


def test_same_type_set_input_mode_is_valid_in_the_same_tick(sim: Sim) -> None:
    """SETINPUTMODE sets InvalidData in cComm; cInputCtrl runs later in the same tick
    (m_sched.c order) and, with no wait running, clears it: no later telegram sees it."""
    sim.call("set_input_mode", port=0, sensor_type="SWITCH")
    sim.run(0.05)
    sim.call("set_input_mode", port=0, sensor_type="SWITCH", sensor_mode="BOOLEAN")
    assert sim.sensor(0)["valid"] is True


def test_same_type_set_input_mode_does_not_cut_a_wait_short(sim: Sim) -> None:
    sim.call("set_input_mode", port=0, sensor_type="SOUND_DB")
    sim.run(0.1)
    sim.call("set_input_mode", port=0, sensor_type="SOUND_DB", sensor_mode="PCTFULLSCALE")
    assert sim.sensor(0)["valid"] is False
    sim.run(0.19)
    assert sim.sensor(0)["valid"] is False  # still the type change's 300 ms
    sim.run(0.011)
    assert sim.sensor(0)["valid"] is True


@pytest.mark.parametrize("new_type", ["SWITCH", "ANGLE"])
def test_set_input_mode_keeps_the_counter(sim: Sim, new_type: str) -> None:
    """cInputCtrl clears only its edge variables on a type change; SensorValue is reset by
    RESETINPUTSCALEDVALUE or a program start, never by SETINPUTMODE."""
    sim.call("set_input_mode", port=0, sensor_type="SWITCH", sensor_mode="TRANSITIONCNT")
    sim.run(0.05)
    for pressed in (True, False):
        sim.touch(0, pressed, then=0.11)
    assert sim.sensor(0)["scaled_value"] == 2
    sim.call("set_input_mode", port=0, sensor_type=new_type, sensor_mode="TRANSITIONCNT")
    sim.run(0.05)
    assert sim.sensor(0)["scaled_value"] == 2
    sim.touch(0, True, then=0.11)
    assert sim.sensor(0)["scaled_value"] == 3  # counting on from where it was


def test_touch_sensor_boolean_mode(sim: Sim) -> None:
    sim.call("set_input_mode", port="S1", sensor_type="SWITCH", sensor_mode="BOOLEANMODE")
    sim.run(0.05)
    s = sim.sensor(0)
    assert s["valid"] and s["scaled_value"] == 0 and s["raw_value"] == 1023
    sim.brick.inputs.set_touch(0, True)
    s = sim.sensor(0)
    assert s["scaled_value"] == 1 and s["raw_value"] < 460
    sim.brick.inputs.set_touch(0, False)
    assert sim.sensor(0)["scaled_value"] == 0


def test_boolean_threshold_is_the_firmwares(sim: Sim) -> None:
    """c_input.h: above 45 % (460) false, otherwise true, with no hysteresis band."""
    sim.call("set_input_mode", port=0, sensor_type="SWITCH", sensor_mode="BOOLEAN")
    sim.run(0.05)
    for raw, expected in [(460, 1), (461, 0), (100, 1), (500, 0), (1023, 0), (0, 1)]:
        sim.brick.inputs.set_raw(0, raw)
        assert sim.sensor(0)["scaled_value"] == expected, raw


@pytest.mark.parametrize("percent", [0, 1, 40, 55, 99, 100])
def test_light_percent(sim: Sim, percent: int) -> None:
    sim.call("set_input_mode", port=1, sensor_type="LIGHT_ACTIVE", sensor_mode="PCTFULLSCALE")
    sim.run(0.05)
    sim.brick.inputs.set_light(1, percent)
    assert sim.sensor(1)["scaled_value"] == percent


def test_raw_mode_and_time_varying_environment(sim: Sim) -> None:
    sim.call("set_input_mode", port=2, sensor_type="ANGLE", sensor_mode="RAW")
    sim.run(0.05)
    sim.brick.inputs.set_raw(2, lambda t: 100 + int(t * 100))
    s = sim.sensor(2)
    assert s["raw_value"] == s["normalized_value"] == s["scaled_value"] == 105
    sim.run(1.0)
    assert sim.sensor(2)["raw_value"] == 205


# c_input.c cInputCalcFullScale, worked out by hand from its macros for these readings:
# (type, raw) -> normalized; percent = normalized * 100 // 1023
FULL_SCALE_CASES = [
    ("LIGHT_ACTIVE", 150, 1023), ("LIGHT_ACTIVE", 200, 1023), ("LIGHT_ACTIVE", 540, 523),
    ("LIGHT_INACTIVE", 900, 0), ("LIGHT_INACTIVE", 1023, 0),
    ("REFLECTION", 476, 1023), ("REFLECTION", 600, 721), ("REFLECTION", 900, 0),
    ("SOUND_DB", 162, 1023), ("SOUND_DBA", 500, 616), ("SOUND_DB", 1023, 0),
    ("SWITCH", 600, 600), ("ANGLE", 77, 77),
]


@pytest.mark.parametrize(("sensor_type", "raw", "normalized"), FULL_SCALE_CASES)
def test_values_are_offset_and_inverted_as_c_input_computes_them(
        sim: Sim, sensor_type: str, raw: int, normalized: int) -> None:
    for mode, scaled in (("RAW", normalized), ("PCTFULLSCALE", normalized * 100 // 1023)):
        sim.call("set_input_mode", port=1, sensor_type=sensor_type, sensor_mode=mode)
        sim.run(0.4)
        sim.brick.inputs.set_raw(1, raw, sim.clock.now())
        s = sim.sensor(1)
        assert (s["raw_value"], s["normalized_value"], s["scaled_value"],
                s["calibrated_value"]) == (raw, normalized, scaled, normalized)


def test_switch_in_percent_mode_is_not_inverted(sim: Sim) -> None:
    sim.call("set_input_mode", port=0, sensor_type="SWITCH", sensor_mode="PCTFULLSCALE")
    sim.run(0.05)
    sim.touch(0, False)
    assert sim.sensor(0)["scaled_value"] == 100  # released: 1023, full scale
    sim.touch(0, True)
    assert sim.sensor(0)["scaled_value"] == 183 * 100 // 1023


@pytest.mark.parametrize(("mode", "normalized", "scaled"), [
    ("CELSIUS", 400, 400 * 900 // 1023 - 200), ("CELSIUS", 0, -200),
    ("FAHRENHEIT", 500, (500 * 900 // 1023 - 200) * 180 // 100 + 320),
    # a negative Celsius value (-113) goes through the firmware's 32-bit unsigned arithmetic
    # and is stored in 16 bits
    ("FAHRENHEIT", 100, (180 * (2**32 - 113)) % 2**32 // 100 + 320 - 2**16 * 655),
])
def test_temperature_modes_as_the_firmware_computes_them(sim: Sim, mode: str, normalized: int,
                                                         scaled: int) -> None:
    sim.call("set_input_mode", port=0, sensor_type="ANGLE", sensor_mode=mode)
    sim.run(0.05)
    sim.brick.inputs.set_raw(0, normalized, sim.clock.now())
    assert sim.sensor(0)["scaled_value"] == scaled


@pytest.mark.parametrize("sensor_type", ["NO_SENSOR", "LOWSPEED_9V"])
def test_types_that_compute_nothing_keep_their_last_values(sim: Sim, sensor_type: str) -> None:
    sim.call("set_input_mode", port=0, sensor_type="SWITCH", sensor_mode="RAW")
    sim.run(0.05)
    sim.brick.inputs.set_raw(0, 321, sim.clock.now())
    assert sim.sensor(0)["scaled_value"] == 321
    sim.call("set_input_mode", port=0, sensor_type=sensor_type, sensor_mode="RAW")
    sim.run(0.05)
    sim.brick.inputs.set_raw(0, 700, sim.clock.now())
    s = sim.sensor(0)
    assert (s["valid"], s["raw_value"], s["normalized_value"], s["scaled_value"]) == (
        True, 321, 321, 321)


def test_colour_types_stay_invalid_without_a_colour_sensor(sim: Sim) -> None:
    """c_input.c: in SENSOROFF the InvalidTimer is reloaded each tick until a colour sensor
    answers, and none is plugged in here (tests/test_colour.py plugs one in)."""
    sim.call("set_input_mode", port=0, sensor_type="COLORFULL")
    sim.run(2.0)
    assert sim.sensor(0)["valid"] is False


def test_transition_counter_and_reset_input_scaled_value(sim: Sim) -> None:
    sim.call("set_input_mode", port=0, sensor_type="SWITCH", sensor_mode="TRANSITIONCNTMODE")
    sim.run(0.05)
    for pressed in (True, False, True):
        sim.touch(0, pressed, then=0.11)
    assert sim.sensor(0)["scaled_value"] == 3
    sim.call("reset_input_scaled_value", port=0)
    assert sim.sensor(0)["scaled_value"] == 0
    sim.touch(0, False)
    assert sim.sensor(0)["scaled_value"] == 1


def test_counted_edges_are_debounced_for_100_ms(sim: Sim) -> None:
    """c_input.c cInputCalcSensorValue: DEBOUNCERELOAD ticks after a counted edge, edges
    are not counted (the state still follows them)."""
    sim.call("set_input_mode", port=0, sensor_type="SWITCH", sensor_mode="TRANSITIONCNTMODE")
    sim.run(0.05)
    sim.touch(0, True, then=0.05)
    sim.touch(0, False, then=0.03)  # within the 100 ms: lost
    assert sim.sensor(0)["scaled_value"] == 1
    sim.run(0.05)
    sim.touch(0, True)
    assert sim.sensor(0)["scaled_value"] == 2


def test_period_counter(sim: Sim) -> None:
    sim.call("set_input_mode", port=0, sensor_type="SWITCH", sensor_mode="PERIODCOUNTERMODE")
    sim.run(0.05)
    for pressed in (True, False, True, False):
        sim.touch(0, pressed, then=0.11)
    assert sim.sensor(0)["scaled_value"] == 2


# -- low speed (I2C): the ultrasonic sensor on S4 ----------------------------------------

def us_port(sim: Sim, sensor_type: str = "LOWSPEED_9V") -> None:
    sim.call("set_input_mode", port="S4", sensor_type=sensor_type, sensor_mode="RAW")
    sim.run(0.05)


def test_ultrasonic_distance(sim: Sim) -> None:
    us_port(sim)
    sim.brick.ultrasonic.distance_cm = 42
    assert sim.call("ls_write", port=3, tx_data=bytes([0x02, 0x42]), rx_data_length=1) == {}
    with pytest.raises(PendingCommunicationError):
        sim.call("ls_get_status", port=3)
    assert sim.raw(encode_request("ls_get_status", port=3)) == bytes.fromhex("02 0e 20 00")
    with pytest.raises(PendingCommunicationError):
        sim.call("ls_read", port=3)
    sim.run(0.01)
    assert sim.call("ls_get_status", port=3) == {"bytes_ready": 1}
    assert sim.call("ls_read", port=3) == {"bytes_read": 1, "rx_data": bytes([42])}
    assert sim.call("ls_get_status", port=3) == {"bytes_ready": 0}


def test_ultrasonic_identity(sim: Sim) -> None:
    us_port(sim)
    for register, text in ((0x08, b"LEGO"), (0x10, b"Sonar")):
        sim.call("ls_write", port=3, tx_data=bytes([0x02, register]), rx_data_length=8)
        sim.run(0.02)
        data = sim.call("ls_read", port=3)["rx_data"]
        assert data == text.ljust(8, b"\0")


def test_ls_bytes_pile_up_until_read(sim: Sim) -> None:
    us_port(sim)
    for cm in (10, 20):
        sim.brick.ultrasonic.distance_cm = cm
        sim.call("ls_write", port=3, tx_data=bytes([0x02, 0x42]), rx_data_length=1)
        sim.run(0.01)
    assert sim.call("ls_get_status", port=3) == {"bytes_ready": 2}
    assert sim.call("ls_read", port=3)["rx_data"] == bytes([10, 20])


def test_ls_write_while_busy_is_0xe0(sim: Sim) -> None:
    us_port(sim)
    sim.call("ls_write", port=3, tx_data=bytes([0x02, 0x42]), rx_data_length=1)
    assert sim.status("ls_write", port=3, tx_data=bytes([0x02, 0x42]), rx_data_length=1) == 0xE0
    sim.run(0.01)
    assert sim.status("ls_write", port=3, tx_data=bytes([0x02, 0x42]), rx_data_length=1) == 0


@pytest.mark.parametrize("sensor_type", ["NO_SENSOR", "SWITCH", "LIGHT_ACTIVE"])
def test_ls_on_a_port_not_set_to_lowspeed_is_0xe0(sim: Sim, sensor_type: str) -> None:
    us_port(sim, sensor_type)
    assert sim.status("ls_write", port=3, tx_data=bytes([0x02, 0x42]), rx_data_length=1) == 0xE0
    assert sim.status("ls_get_status", port=3) == 0xE0
    assert sim.status("ls_read", port=3) == 0xE0


def test_ls_before_the_port_is_valid_is_0xe0(sim: Sim) -> None:
    sim.call("set_input_mode", port=3, sensor_type="LOWSPEED_9V")
    assert sim.status("ls_write", port=3, tx_data=b"\x02\x42", rx_data_length=1) == 0xE0
    sim.run(0.021)
    assert sim.status("ls_write", port=3, tx_data=b"\x02\x42", rx_data_length=1) == 0


def test_ultrasonic_without_9v_is_a_bus_error(sim: Sim) -> None:
    us_port(sim, "LOWSPEED")
    assert sim.status("ls_write", port=3, tx_data=bytes([0x02, 0x42]), rx_data_length=1) == 0
    sim.run(0.01)
    assert sim.status("ls_get_status", port=3) == 0xDD
    reply = sim.raw(encode_request("ls_read", port=3))
    assert reply is not None and reply[2] == 0xDD and len(reply) == 20
    # an LSWRITE is accepted again after an error
    assert sim.status("ls_write", port=3, tx_data=bytes([0x02, 0x42]), rx_data_length=1) == 0


def test_ls_without_a_device_or_at_a_wrong_address_is_a_bus_error(sim: Sim) -> None:
    sim.call("set_input_mode", port=0, sensor_type="LOWSPEED_9V")
    us_port(sim)
    sim.call("ls_write", port=0, tx_data=bytes([0x02, 0x42]), rx_data_length=1)
    sim.call("ls_write", port=3, tx_data=bytes([0x04, 0x42]), rx_data_length=1)
    sim.run(0.01)
    assert sim.status("ls_get_status", port=0) == 0xDD
    assert sim.status("ls_get_status", port=3) == 0xDD


def test_ls_sizes_over_16_are_0xed(sim: Sim) -> None:
    us_port(sim)
    assert sim.raw(bytes.fromhex("00 0f 03 01 11 02")) == bytes.fromhex("02 0f ed")
    assert sim.raw(bytes.fromhex("00 0f 03 11 01") + bytes(17)) == bytes.fromhex("02 0f ed")


def test_ls_write_register(sim: Sim) -> None:
    us_port(sim)
    sim.call("ls_write", port=3, tx_data=bytes([0x02, 0x41, 0x01]), rx_data_length=0)
    sim.run(0.01)
    assert sim.brick.ultrasonic.registers[0x41] == 0x01
    assert sim.call("ls_get_status", port=3) == {"bytes_ready": 0}


def read_distance(sim: Sim, then: float = 0.01) -> None:
    assert sim.status("ls_write", port=3, tx_data=bytes([0x02, 0x42]), rx_data_length=1) == 0
    sim.run(then)


def test_ls_get_status_reports_its_count_with_an_error(sim: Sim) -> None:
    """RC_LS_GET_STATUS puts cCmdLSCalcBytesReady in the reply whatever the status."""
    us_port(sim)
    read_distance(sim)
    read_distance(sim)
    sim.call("set_input_mode", port="S4", sensor_type="SWITCH")
    assert sim.raw(encode_request("ls_get_status", port=3)) == bytes.fromhex("02 0e e0 02")
    reply = sim.raw(encode_request("ls_read", port=3))
    assert reply == bytes.fromhex("02 10 e0 02") + bytes(16)  # counted, not read
    us_port(sim, "LOWSPEED")  # no 9 V: the next transaction is a bus error
    read_distance(sim)
    assert sim.raw(encode_request("ls_get_status", port=3)) == bytes.fromhex("02 0e dd 02")
    us_port(sim)
    read_distance(sim)  # accepted again after the error, and the bytes are still there
    assert sim.call("ls_read", port=3)["rx_data"] == bytes([255, 255, 255])


def test_ls_write_is_accepted_on_any_port_in_error(sim: Sim) -> None:
    """cCmdLSWrite: (LS && valid && IDLE) || ERROR, so an ERROR channel takes a write even
    when the port is no longer a low-speed port; c_lowspeed then fails it again."""
    us_port(sim, "LOWSPEED")
    read_distance(sim)
    assert sim.status("ls_get_status", port=3) == 0xDD
    sim.call("set_input_mode", port="S4", sensor_type="SWITCH")
    for _ in range(3):  # accepted, failed again in the same tick (LOWSPEED_INIT), accepted…
        assert sim.status("ls_write", port=3, tx_data=b"\x02\x42", rx_data_length=1) == 0
        assert sim.status("ls_get_status", port=3) == 0xE0
    us_port(sim)
    assert sim.status("ls_get_status", port=3) == 0xDD  # what the SWITCH port made of it


def test_16_unread_ls_bytes_count_as_0(sim: Sim) -> None:
    """The 16-byte ring of 1.29 (cCmdLSCalcBytesReady: InPtr - OutPtr, wrapped)."""
    us_port(sim)
    sim.brick.ultrasonic.distance_cm = 9
    for _ in range(2):
        sim.call("ls_write", port=3, tx_data=bytes([0x02, 0x42]), rx_data_length=8)
        sim.run(0.02)
    assert sim.call("ls_get_status", port=3) == {"bytes_ready": 0}
    assert sim.call("ls_read", port=3) == {"bytes_read": 0, "rx_data": b""}
    read_distance(sim)  # a 17th byte: one is ready, and it overwrote the oldest
    assert sim.call("ls_read", port=3) == {"bytes_read": 1, "rx_data": bytes([9])}


def test_ls_read_while_pending_drains_earlier_bytes_with_status_0(sim: Sim) -> None:
    """RC_LS_READ reads when the status is not an error: 0x20 pending is not one."""
    us_port(sim)
    sim.brick.ultrasonic.distance_cm = 33
    read_distance(sim)
    read_distance(sim, then=0)  # the second one is still on the wire
    assert sim.status("ls_get_status", port=3) == 0x20
    assert sim.call("ls_read", port=3) == {"bytes_read": 1, "rx_data": bytes([33])}
    sim.run(0.01)
    assert sim.call("ls_read", port=3) == {"bytes_read": 1, "rx_data": bytes([33])}


def test_set_input_mode_keeps_the_ls_buffer(sim: Sim) -> None:
    us_port(sim)
    sim.brick.ultrasonic.distance_cm = 12
    read_distance(sim)
    us_port(sim, "LOWSPEED")
    us_port(sim)
    assert sim.call("ls_read", port=3)["rx_data"] == bytes([12])


def test_changing_an_ls_port_away_mid_transaction_is_a_bus_error(sim: Sim) -> None:
    us_port(sim)
    read_distance(sim, then=0)
    sim.call("set_input_mode", port="S4", sensor_type="SWITCH")
    us_port(sim)
    assert sim.status("ls_get_status", port=3) == 0xDD


# -- mailboxes -------------------------------------------------------------------

def test_mailboxes_need_a_running_program(sim: Sim) -> None:
    with pytest.raises(NoActiveProgramError):
        sim.call("message_write", inbox=0, message="x")
    with pytest.raises(NoActiveProgramError):
        sim.call("message_read", remote_inbox=10)


def test_mailbox_order_of_checks(sim: Sim) -> None:
    # write checks the queue id before the program; read checks the program first
    assert sim.raw(bytes.fromhex("00 09 14 02 78 00")) == bytes.fromhex("02 09 ee")
    reply = sim.raw(bytes.fromhex("00 13 14 00 01"))
    assert reply is not None and reply[2] == 0xEC and len(reply) == 64
    sim.start()
    reply = sim.raw(bytes.fromhex("00 13 14 05 01"))
    assert reply == bytes.fromhex("02 13 ee 05 00") + bytes(59)
    reply = sim.raw(bytes.fromhex("00 13 03 07 01"))
    assert reply == bytes.fromhex("02 13 40 07 00") + bytes(59)


def test_empty_mailbox(sim: Sim) -> None:
    sim.start()
    with pytest.raises(EmptyMailboxError):
        sim.call("message_read", remote_inbox=0)


@pytest.mark.parametrize("telegram", [
    "00 09 00 00 00",  # size 0
    "00 09 00 02 78 79",  # no NUL at the end
    "00 09 00 3c" + " 78" * 59 + " 00",  # size 60 > 59
])
def test_message_write_bad_size_is_0xc0(sim: Sim, telegram: str) -> None:
    sim.start()
    assert sim.raw(bytes.fromhex(telegram)) == bytes.fromhex("02 09 c0")


def test_queue_of_5_drops_the_oldest(sim: Sim) -> None:
    sim.start()
    for i in range(7):
        sim.call("message_write", inbox=2, message=f"m{i}")
    assert sim.brick.dropped[2] == 2
    assert sum(sim.brick.dropped) == 2
    got = [sim.call("message_read", remote_inbox=2, remove=True)["message"] for _ in range(5)]
    assert got == [b"m2", b"m3", b"m4", b"m5", b"m6"]
    with pytest.raises(EmptyMailboxError):
        sim.call("message_read", remote_inbox=2, remove=True)


def test_peek_and_remove(sim: Sim) -> None:
    sim.start()
    sim.call("message_write", inbox=4, message="first")
    sim.call("message_write", inbox=4, message="second")
    peek = sim.call("message_read", remote_inbox=4, local_inbox=1, remove=False)
    assert peek == {"local_inbox": 1, "message": b"first"}
    assert sim.call("message_read", remote_inbox=4)["message"] == b"first"
    assert sim.call("message_read", remote_inbox=4, remove=True)["message"] == b"first"
    assert sim.call("message_read", remote_inbox=4, remove=True)["message"] == b"second"
    with pytest.raises(EmptyMailboxError):
        sim.call("message_read", remote_inbox=4)


def test_message_read_reply_layout(sim: Sim) -> None:
    sim.start()
    sim.call("message_write", inbox=0, message="hello!")
    reply = sim.raw(encode_request("message_read", remote_inbox=0, local_inbox=0, remove=True))
    assert reply == bytes.fromhex("02 13 00 00 07") + b"hello!\0" + bytes(52)


def test_a_host_may_plant_a_response_in_boxes_10_to_19(sim: Sim) -> None:
    sim.start()
    assert sim.raw(bytes.fromhex("00 09 0d 03 6f 6b 00")) == bytes.fromhex("02 09 00")
    assert sim.call("message_read", remote_inbox=13, remove=True)["message"] == b"ok"


def slave_reply(status: int, box: int, data: bytes, size: int | None = None) -> bytes:
    """A MESSAGEREAD reply as a slave brick sends it to its master."""
    size = len(data) if size is None else size
    return bytes([0x02, 0x13, status, box, size]) + data.ljust(59, b"\0")


def test_a_slaves_message_read_reply_is_queued_locally(sim: Sim) -> None:
    sim.start()
    assert sim.raw(slave_reply(0, 4, b"hi\0")) is None  # a reply is never answered
    assert sim.call("message_read", remote_inbox=4, remove=True)["message"] == b"hi"


@pytest.mark.parametrize("telegram", [
    slave_reply(0x40, 4, b""),  # an error status
    slave_reply(0, 4, b"hi\0", size=0),  # size 0
    slave_reply(0, 4, b"hi!", size=3),  # no NUL
    slave_reply(0, 4, b"x" * 59 + b"\0", size=60)[:64],  # too long
    slave_reply(0, 20, b"hi\0"),  # no such queue
    bytes.fromhex("02 0b 00 28 23"),  # replies to other commands are ignored
])
def test_bad_slave_replies_are_dropped(sim: Sim, telegram: bytes) -> None:
    sim.start()
    assert sim.raw(telegram) is None
    assert all(len(box) == 0 for box in sim.brick.mailboxes)


def test_slave_reply_without_a_program_is_dropped(sim: Sim) -> None:
    sim.raw(slave_reply(0, 4, b"hi\0"))
    sim.start()
    with pytest.raises(EmptyMailboxError):
        sim.call("message_read", remote_inbox=4)


# -- programs (echo.rxe on the VM looks at its inboxes every 20 ms) -------------------

ECHO_S = 0.03  # more than a round of its polling


@pytest.mark.parametrize("k", range(10))
def test_echo_copies_inbox_k_to_response_box_k_plus_10(sim: Sim, k: int) -> None:
    sim.start("echo.rxe")
    sim.call("message_write", inbox=k, message=f"to box {k}")
    sim.run(ECHO_S)
    assert sim.call("message_read", remote_inbox=k + 10, local_inbox=k, remove=True) == {
        "local_inbox": k, "message": f"to box {k}".encode()}
    with pytest.raises(EmptyMailboxError):
        sim.call("message_read", remote_inbox=k)  # the program took it


@pytest.mark.parametrize("payload", [b"\x00", b"\x00\x01\x00\xff", bytes(range(58)),
                                     "h\u00e9llo \u2713".encode()])
def test_echo_keeps_binary_messages_unchanged(sim: Sim, payload: bytes) -> None:
    sim.start("echo.rxe")
    sim.call("message_write", inbox=3, message=payload)
    sim.run(ECHO_S)
    assert sim.call("message_read", remote_inbox=13, remove=True)["message"] == payload


def test_echo_takes_slave_replies_too(sim: Sim) -> None:
    sim.start("echo.rxe")
    sim.raw(slave_reply(0, 2, b"relayed\0"))
    sim.run(ECHO_S)
    assert sim.call("message_read", remote_inbox=12, remove=True)["message"] == b"relayed"


def test_echo_response_box_overflow_is_counted(sim: Sim) -> None:
    sim.start("echo.rxe")
    for i in range(8):
        sim.call("message_write", inbox=0, message=str(i))
        sim.run(ECHO_S)
    assert sim.brick.dropped[10] == 3 and sim.brick.dropped[0] == 0
    assert sim.call("message_read", remote_inbox=10, remove=True)["message"] == b"3"


def test_sounds_and_tones(sim: Sim) -> None:
    assert sim.status("play_sound_file", file_name="! Click.rso") == 0
    assert sim.status("play_sound_file", loop=True, file_name="missing.rso") == 0xC0
    assert sim.status("stop_sound_playback") == 0
    sim.call("play_tone", frequency=200, duration=10)
    sim.send("play_tone", frequency=14000, duration=500)
    assert list(sim.brick.tones) == [(200, 10), (14000, 500)]


# -- sleep, battery, identity, arrivals ----------------------------------------------

def test_keep_alive_returns_the_sleep_time_limit() -> None:
    assert Sim().call("keep_alive") == {"sleep_time_limit": 600_000}
    assert Sim(sleep_minutes=2).call("keep_alive") == {"sleep_time_limit": 120_000}
    assert Sim(sleep_minutes=0).call("keep_alive") == {"sleep_time_limit": 0}


def test_brick_sleeps_after_10_minutes_without_keep_alive(sim: Sim) -> None:
    sim.run(599.0)
    assert sim.brick.awake and sim.call("get_battery_level")["voltage"] == 9000
    sim.run(2.0)
    assert sim.brick.awake is False
    assert sim.raw(encode_request("keep_alive")) is None  # silent now
    sim.brick.wake()
    assert sim.call("keep_alive") == {"sleep_time_limit": 600_000}


def test_keep_alive_every_few_minutes_keeps_it_awake(sim: Sim) -> None:
    for _ in range(10):  # 40 minutes
        sim.run(240.0)
        assert sim.call("keep_alive")["sleep_time_limit"] == 600_000
    assert sim.brick.awake


def test_other_commands_do_not_reset_the_sleep_timer(sim: Sim) -> None:
    sim.start()  # a program start does reset it, a running program does not
    for _ in range(10):
        sim.run(60.0)
        sim.raw(encode_request("get_battery_level"))
        sim.raw(encode_request("message_write", inbox=0, message="x"))
    sim.run(1.0)
    assert sim.brick.awake is False


def test_sleep_minutes_0_never_sleeps() -> None:
    sim = Sim(sleep_minutes=0)
    sim.run(24 * 3600.0)
    assert sim.brick.awake and sim.call("get_battery_level")["voltage"] == 9000


def test_battery_level_in_millivolts() -> None:
    assert Sim().raw(encode_request("get_battery_level")) == bytes.fromhex("02 0b 00 28 23")
    assert Sim(battery_mv=7400).call("get_battery_level") == {"voltage": 7400}


def test_firmware_version(sim: Sim) -> None:
    assert sim.raw(bytes.fromhex("01 88")) == bytes.fromhex("02 88 00 7C 01 1D 01")
    assert sim.raw(bytes.fromhex("81 88")) is None


def test_device_info() -> None:
    sim = Sim("ArmBrick")
    reply = sim.raw(bytes.fromhex("01 9b"))
    assert reply is not None and len(reply) == 33
    assert reply[:3] == bytes.fromhex("02 9b 00")
    assert reply[3:18] == b"ArmBrick".ljust(15, b"\0")
    assert reply[18:21] == bytes.fromhex("00 16 53") and reply[24] == 0
    info = sim.call("get_device_info")
    assert info["brick_name"] == "ArmBrick"
    assert info["bt_address"].startswith("00:16:53:") and len(info["bt_address"]) == 17
    assert info["bt_address"] == Sim("ArmBrick").call("get_device_info")["bt_address"]
    assert info["bt_address"] != Sim("Other").call("get_device_info")["bt_address"]
    assert address_for("ArmBrick") == bytes.fromhex(info["bt_address"].replace(":", ""))


def test_device_info_name_and_address_options() -> None:
    sim = Sim("A_very_long_brick_name", address=bytes.fromhex("0016530a0b0c"))
    info = sim.call("get_device_info")
    assert info["brick_name"] == "A_very_long_bri"  # 15 characters
    assert info["bt_address"] == "00:16:53:0A:0B:0C"


def test_arrivals_are_recorded_with_the_clocks_wall_time(sim: Sim) -> None:
    sim.run(1.5)
    sim.send("play_tone", frequency=440, duration=10)
    sim.run(0.25)
    sim.call("keep_alive")
    sim.raw(b"\x03\x00")
    times = [t for t, _ in sim.brick.arrivals]
    assert times == [WALL0 + 1_500_000_000, WALL0 + 1_750_000_000, WALL0 + 1_750_000_000]
    assert sim.brick.arrivals[0][1] == bytes.fromhex("80 03 b8 01 0a 00")
    assert sim.brick.arrivals_of("keep_alive") == [WALL0 + 1_750_000_000]
    assert sim.brick.arrivals_of(command("play_tone")) == [WALL0 + 1_500_000_000]


# -- the wire: latency profiles and faults ------------------------------------------

def make_wire(profile: str = "none", seed: int = 0) -> Wire:
    return Wire(SimBrick("W", clock=ManualClock()), profile, seed)


BATTERY = encode_request("get_battery_level")
TONE = encode_request("play_tone", frequency=440, duration=10)


def timed(wire: Wire, telegram: bytes) -> tuple[bytes | None, float]:
    t0 = wire.brick.clock.now()
    reply = wire.transact(telegram)
    return reply, wire.brick.clock.now() - t0


def test_profile_none_costs_no_time() -> None:
    wire = make_wire()
    reply, took = timed(wire, BATTERY)
    assert reply == bytes.fromhex("02 0b 00 28 23") and took == 0.0


def test_drop_and_restore() -> None:
    wire = make_wire()
    wire.drop()
    assert not wire.up
    with pytest.raises(WireDropped):
        wire.transact(BATTERY)
    assert len(wire.brick.arrivals) == 0  # nothing reached the brick
    wire.restore()
    assert wire.up and wire.transact(BATTERY) == bytes.fromhex("02 0b 00 28 23")


def test_stall() -> None:
    wire = make_wire()
    wire.stall(0.5)
    assert wire.transact(BATTERY) is None
    assert len(wire.brick.arrivals) == 0  # a stalled brick does not even see it
    wire.brick.clock.advance(0.5)
    assert wire.transact(BATTERY) == bytes.fromhex("02 0b 00 28 23")


def test_garble_changes_one_byte() -> None:
    wire = make_wire(seed=5)
    good = wire.transact(BATTERY)
    wire.garble()
    bad = wire.transact(BATTERY)
    assert good is not None and bad is not None and len(bad) == len(good)
    assert sum(x != y for x, y in zip(good, bad, strict=True)) == 1
    assert wire.transact(BATTERY) == good  # only the next reply
    wire.garble(2)
    assert wire.transact(BATTERY) != good and wire.transact(BATTERY) != good
    assert wire.transact(BATTERY) == good


def test_delay() -> None:
    wire = make_wire()
    wire.delay(0.05)
    _, took = timed(wire, BATTERY)
    assert took == pytest.approx(0.10)  # each direction
    _, took = timed(wire, TONE)
    assert took == pytest.approx(0.05)  # no reply: one direction only
    wire.delay(0)
    assert timed(wire, BATTERY)[1] == 0.0


def test_sleeping_brick_drops_the_wire() -> None:
    wire = make_wire()
    wire.brick.clock.advance(601.0)
    with pytest.raises(WireDropped):
        wire.transact(BATTERY)
    assert not wire.up
    wire.restore()  # the button: the brick is on again
    assert wire.transact(BATTERY) is not None


def test_usb_profile() -> None:
    wire = make_wire("usb")
    for _ in range(20):
        _, took = timed(wire, BATTERY)
        assert 2 * 0.0008 <= took <= 2 * 0.0012 + 1e-9
    _, took = timed(wire, TONE)
    assert 0.0008 <= took <= 0.0012 + 1e-9


def test_bluetooth_request_and_reply_pay_two_direction_switches() -> None:
    wire = make_wire("bluetooth")
    for _ in range(20):
        _, took = timed(wire, BATTERY)
        assert took >= 2 * 0.028 + 2 * 0.002
        assert took <= 2 * (0.028 + 0.002 + 0.004) + 1e-9


def test_bluetooth_no_reply_stream_pays_the_switch_once() -> None:
    wire = make_wire("bluetooth")
    wire.transact(BATTERY)  # the last traffic came from the brick
    _, first = timed(wire, TONE)
    _, second = timed(wire, TONE)
    _, third = timed(wire, TONE)
    assert first >= 0.030
    assert second < 0.028 and third < 0.028
    assert 0.002 <= second <= 0.006 + 1e-9
    # the next request goes the same way as the tones; only its reply switches direction
    _, took = timed(wire, BATTERY)
    assert 0.028 + 0.004 <= took <= 0.028 + 0.004 + 0.008 + 1e-9


def test_profiles_are_seeded() -> None:
    runs = []
    for _ in range(2):
        wire = make_wire("bluetooth", seed=7)
        runs.append([timed(wire, BATTERY)[1] for _ in range(5)])
    assert runs[0] == runs[1]
    other = make_wire("bluetooth", seed=8)
    assert [timed(other, BATTERY)[1] for _ in range(5)] != runs[0]


def test_profile_link_types() -> None:
    assert PROFILES["usb"].link_type == "usb"
    assert PROFILES["bluetooth"].link_type == "bluetooth"


@pytest.mark.parametrize("mode,stops_within", [("MOTORON|BRAKE", 0.02), ("MOTORON", None)])
def test_power_0_brakes_with_brake_and_floats_without(sim: Sim, mode: str,
                                                      stops_within: float | None) -> None:
    sim.send("set_output_state", port=0, power=100, **MOTOR_ON)
    sim.run(0.5)
    sim.send("set_output_state", port=0, power=0, mode=mode, run_state="RUNNING")
    start = sim.motor(0)["tacho_count"]
    sim.run(0.02)
    after = sim.motor(0)["tacho_count"] - start
    sim.run(0.5)
    total = sim.motor(0)["tacho_count"] - start
    if stops_within:  # braked: no more than a few degrees, and then it stays
        assert after < 10 and total == after
    else:  # floating: it runs down over tens of milliseconds, well past the braked case
        assert after >= 10 and total > after
