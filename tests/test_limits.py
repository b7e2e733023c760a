"""Hostile and careless input at a bridge gets a clear error and costs it nothing: payload
caps checked before anything is read, nesting and huge numbers refused at parse time,
bounded syncs, and the destructive system commands gated (issue 10 §3, §4).

Real processes: `nxtfleet bridge` on a simulated brick whose journal says what reached
the firmware, and a plain Zenoh client.
"""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from helpers import BridgeProcess, call, client_config, nxtfleet, start_bridge, wait_for

from nxtfleet.bridge.protocol import COMMANDS, command, destructive, encode_reply
from nxtfleet.bridge.protocol.jsonio import MAX_DEPTH, MAX_PAYLOAD, PAYLOAD_CAPS
from nxtfleet.bridge.service.sync import MAX_ARMED, MAX_ID

QUIET = ("--motor-rate", "0", "--sensor-rate", "0", "--battery-rate", "0", "--link-rate", "0",
         "--drain-rate", "0")
DESTRUCTIVE = {"delete_user_flash": "01a0", "boot": "0197", "bluetooth_factory_reset": "01a4"}
# what the firmware answers them over Bluetooth (c_comm.c cCommInterpreteCmd: BOOT and
# BTFACTORYRESET only over USB, 8A otherwise); a USB brick would really enter SAM-BA
OVER_BLUETOOTH = {"delete_user_flash": 0x00, "boot": 0x8A, "bluetooth_factory_reset": 0x8A}


@pytest.fixture(scope="module")
def bricks(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, BridgeProcess]]:
    """"plain": a default bridge; "allowed": one started with --allow-destructive, on a
    Bluetooth link."""
    tmp = tmp_path_factory.mktemp("limits")
    procs = {}
    for kind, link, args in (("plain", "", ()),
                             ("allowed", "&profile=bluetooth", ("--allow-destructive",))):
        brick = f"{kind[:2]}{uuid.uuid4().hex[:6]}"
        procs[kind] = start_bridge(brick, f"sim:{brick}?journal={tmp / brick}{link}", *QUIET,
                                   *args)
        procs[kind].journal = tmp / brick  # type: ignore[attr-defined]
    yield procs
    codes = {kind: bridge.stop() for kind, bridge in procs.items()}  # all, before any check
    assert codes == {kind: 0 for kind in procs}
    for bridge in procs.values():
        assert bridge.proc.stderr is not None
        err = bridge.proc.stderr.read()
        assert "Traceback" not in err and "internal_error" not in err, err


@pytest.fixture(scope="module")
def session(bricks: dict[str, BridgeProcess]) -> Iterator[zenoh.Session]:
    config = client_config(bricks["plain"].endpoint)
    config.insert_json5("connect/endpoints", json.dumps([b.endpoint for b in bricks.values()]))
    with zenoh.open(config) as s:
        for bridge in bricks.values():
            wait_for(lambda b=bridge: call(s, b.brick, "get_battery_level", {})[0], timeout=20)
        yield s


def error(session: zenoh.Session, brick: str, name: str, body: object) -> dict:
    ok, payload = call(session, brick, name, body)
    assert not ok, payload
    return json.loads(payload)


def opcodes(journal: Path) -> set[str]:
    """The type and opcode bytes (hex) of every telegram that reached the brick."""
    return {line.split()[1][:4] for line in journal.read_text().splitlines() if line.strip()}


def rss_kb(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise AssertionError(field)


def test_a_payload_over_its_cap_is_refused_unread(bricks, session) -> None:
    brick = bricks["plain"].brick
    for name, cap in (("set_output_state", MAX_PAYLOAD), ("raw", MAX_PAYLOAD),
                      ("sync", PAYLOAD_CAPS["sync"])):
        e = error(session, brick, name, b" " * (cap + 1))
        assert e["status"] is None and e["error"] == "payload_too_large"
        assert f"at most {cap}" in e["message"] and name in e["message"]
    # a sync of 16 bricks' parts is well inside its cap (the fan-out carries them all)
    parts = {f"b{i}": [{"command": "set_output_state", "port": p, "power": 50,
                        "mode": ["MOTORON", "REGULATED", "BRAKE"], "regulation_mode": "MOTOR_SYNC",
                        "run_state": "RUNNING", "tacho_limit": 3600} for p in "ABC"]
             for i in range(16)}
    body = {"t_start_ns": time.time_ns() + int(2e9), "bricks": parts}
    assert len(json.dumps(body)) > MAX_PAYLOAD
    ok, payload = call(session, brick, "sync", body)
    assert ok and json.loads(payload)["armed"] == 0  # not this brick's part: nothing armed


def test_a_flood_of_huge_payloads_costs_the_bridge_no_memory(bricks, session) -> None:
    """Five 20 MB sync payloads: Zenoh drops each before it is reassembled (over
    1 MiB), the queries time out, and the bridge answers the next command at once."""
    bridge = bricks["plain"]
    before = rss_kb(bridge.proc.pid, "VmRSS")
    flood = b'{"t_start_ns": 1, "commands": [' + b"0," * 10_000_000 + b"0]}"
    pending = [session.get(f"nxt/{bridge.brick}/@cmd/sync", payload=flood, timeout=3)
               for _ in range(5)]
    answered = [r for replies in pending for r in replies if r.ok is not None]
    assert answered == []
    ok, payload = call(session, bridge.brick, "get_battery_level", {})
    assert ok and json.loads(payload)["voltage"] > 0
    grew = (rss_kb(bridge.proc.pid, "VmHWM") - before) / 1024
    print(f"bridge RSS before {before / 1024:.0f} MB, peak growth under the flood {grew:.0f} MB")
    assert grew < 64


def test_deep_nesting_and_huge_numbers_are_invalid_requests(bricks, session) -> None:
    brick = bricks["plain"].brick
    deep = "[" * (MAX_DEPTH + 2) + "]" * (MAX_DEPTH + 2)
    e = error(session, brick, "set_output_state", f'{{"port": {deep}}}'.encode())
    assert e["error"] == "invalid_request" and e["field"] == "port"
    assert f"deeper than {MAX_DEPTH}" in e["message"]
    e = error(session, brick, "get_output_state", b"[" * 3000)  # beyond what json can parse
    assert e["error"] == "invalid_request" and "deeper" in e["message"]
    e = error(session, brick, "get_output_state", f'{{"port": {10 ** 300}}}'.encode())
    assert e["error"] == "invalid_request" and e["field"] == "port"
    e = error(session, brick, "set_output_state", b'{"port": 0, "power": 1e999}')
    assert e["error"] == "invalid_request" and e["field"] == "power"
    e = error(session, brick, "sync", f'{{"t_start_ns": {"9" * 5000}}}'.encode())
    assert e["error"] == "invalid_request" and "number" in e["message"]
    stop = [{"command": "set_output_state", "port": "B", "power": 0, "mode": 0,
             "run_state": "IDLE"}]
    e = error(session, brick, "sync", {"t_start_ns": 10 ** 4000, "commands": stop})
    assert e["error"] == "invalid_request" and e["field"] == "t_start_ns"


def test_armed_syncs_and_their_ids_are_bounded(bricks, session) -> None:
    brick = bricks["plain"].brick
    t_start = time.time_ns() + int(600e9)  # far enough never to fire during the test
    stop = [{"command": "set_output_state", "port": "B", "power": 0, "mode": 0,
             "run_state": "IDLE"}]
    e = error(session, brick, "sync", {"t_start_ns": t_start, "commands": stop,
                                       "id": "x" * (MAX_ID + 1)})
    assert e["error"] == "invalid_request" and e["field"] == "id"
    e = error(session, brick, "sync", {"cancel": {"nested": ["id"]}})
    assert e["error"] == "invalid_request" and e["field"] == "cancel"
    ids = [f"bound-{i}" for i in range(MAX_ARMED)]
    try:
        for sync_id in ids:
            ok, payload = call(session, brick, "sync", {"t_start_ns": t_start, "id": sync_id,
                                                        "commands": stop})
            assert ok, payload
        e = error(session, brick, "sync", {"t_start_ns": t_start, "commands": stop})
        assert e["error"] == "busy" and str(MAX_ARMED) in e["message"]
    finally:
        for sync_id in ids:
            call(session, brick, "sync", {"cancel": sync_id})
    ok, payload = call(session, brick, "sync", {"t_start_ns": t_start, "commands": stop,
                                                "id": "after"})
    assert ok, payload  # room again once they are cancelled
    call(session, brick, "sync", {"cancel": "after"})


def test_a_stop_is_never_refused_for_its_commander(bricks, session) -> None:
    """A brake naming a commander the bridge cannot see (an aborted move's retry while
    the commander's token has not reached it again) goes through; a run does not."""
    brick, nobody = bricks["plain"].brick, "nxtfleet/commander/nobody"
    motion = {"port": "A", "mode": ["MOTORON", "BRAKE", "REGULATED"],
              "regulation_mode": "MOTOR_SPEED", "run_state": "RUNNING", "commander": nobody}
    ok, payload = call(session, brick, "set_output_state", {**motion, "power": 0})
    assert ok, payload
    e = error(session, brick, "set_output_state", {**motion, "power": 50})
    assert e["error"] == "commander_not_alive"


@pytest.mark.parametrize("name", DESTRUCTIVE)
def test_destructive_telegrams_are_forbidden_on_raw(bricks, session, name: str) -> None:
    for kind in ("plain", "allowed"):  # even a bridge that allows them: their own key only
        bridge = bricks[kind]
        for type_byte in ("01", "81"):
            telegram = bytes.fromhex(type_byte + DESTRUCTIVE[name][2:])
            e = error(session, bridge.brick, "raw", telegram)
            assert e["status"] is None and e["error"] == "forbidden"
            assert f"0x{DESTRUCTIVE[name][2:].upper()}" in e["message"]
            assert f"nxt/{bridge.brick}/@cmd/{name}" in e["message"]
        assert DESTRUCTIVE[name] not in opcodes(bridge.journal)
        assert "81" + DESTRUCTIVE[name][2:] not in opcodes(bridge.journal)


@pytest.mark.parametrize("name", DESTRUCTIVE)
def test_destructive_commands_need_the_flag_and_their_own_key(bricks, session, name) -> None:
    plain, allowed = bricks["plain"], bricks["allowed"]
    telegram = bytes.fromhex(DESTRUCTIVE[name])
    for payload in ({}, telegram):
        e = error(session, plain.brick, name, payload)
        assert e["error"] == "forbidden" and "--allow-destructive" in e["message"]
    assert DESTRUCTIVE[name] not in opcodes(plain.journal)
    # allowed: sent, and answered as the firmware does over Bluetooth
    status = OVER_BLUETOOTH[name]
    ok, payload = call(session, allowed.brick, name, {})
    assert ok == (status == 0) and (json.loads(payload) == {} if ok else
                                    json.loads(payload)["status"] == status)
    ok, reply = call(session, allowed.brick, name, telegram)
    assert ok and reply == encode_reply(command(name), status)
    assert DESTRUCTIVE[name] in opcodes(allowed.journal)
    e = error(session, allowed.brick, name, {"port": 1})
    assert e["error"] == "invalid_request"
    e = error(session, allowed.brick, name, bytes.fromhex("01a1"))  # another system command
    assert e["error"] == "invalid_request"


def test_the_destructive_commands_are_one_table_keyed_by_opcode() -> None:
    flagged = [c for c in COMMANDS if c.destructive]
    assert {d.name: f"01{d.opcode:02x}" for d in flagged} == DESTRUCTIVE
    for d in flagged:
        assert destructive(bytes((0x01, d.opcode))) is d
        assert destructive(bytes((0x81, d.opcode))) is d
        assert destructive(bytes((0x00, d.opcode))) is None  # a direct command's opcode
        assert destructive(bytes((0x02, d.opcode, 0x00))) is None  # a reply
    assert destructive(b"\x01") is None and destructive(b"\x01\x9b") is None


def test_a_missing_zenoh_config_is_one_line_and_exit_2(tmp_path: Path) -> None:
    proc = nxtfleet("bridge", "--brick", "cfg", "--link", "sim:cfg", "-c",
                    str(tmp_path / "none.json5"))
    err = proc.communicate(timeout=30)[1]
    assert proc.returncode == 2 and "Traceback" not in err
    assert err.startswith("nxtfleet bridge: cannot open the Zenoh session") and "none.json5" in err
