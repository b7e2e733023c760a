"""The contract between a bridge and its users (bridge/contract): every key built and parsed
in one module, the mailbox channel's two halves over real Zenoh sessions, the payload
shapes both sides read; and the protocol vocabulary they share (protocol/vocab.py)."""

from __future__ import annotations

import json
import queue
import threading

import pytest
import zenoh
from helpers import free_port

from nxtfleet.bridge import zconf
from nxtfleet.bridge.contract import keys, mailbox, payloads
from nxtfleet.bridge.protocol import ValidationError, command, encode_request, vocab
from nxtfleet.bridge.protocol.codec import coerce_fields
from nxtfleet.bridge.protocol.spec import INPUT_NAMES, OUTPUT_NAMES
from nxtfleet.bridge.service.sync import parse_sync


def json_bytes(body: object) -> bytes:
    return json.dumps(body).encode()


@pytest.mark.parametrize(("key", "parts"), [
    (keys.cmd("arm", "get_battery_level"), ("arm", "cmd", "get_battery_level", "")),
    (keys.cmd("*", "sync"), ("*", "cmd", "sync", "")),
    (keys.info("base-2"), ("base-2", "info", "", "")),
    (keys.motor("arm", "B"), ("arm", "state", "motor", "B")),
    (keys.sensor("arm", "4"), ("arm", "state", "sensor", "4")),
    (keys.battery("arm"), ("arm", "state", "battery", "")),
    (keys.link("arm"), ("arm", "state", "link", "")),
    (keys.mailbox("arm", 10), ("arm", "mailbox", "10", "")),
    (keys.event("arm", "dead_man"), ("arm", "event", "dead_man", "")),
    (keys.alive("arm", "bridge"), ("arm", "alive", "bridge", "")),
])
def test_every_key_built_parses_back(key: str, parts: tuple[str, str, str, str]) -> None:
    parsed = keys.parse(key)
    assert parsed is not None and (parsed.brick, parsed.kind, parsed.name, parsed.port) == parts
    assert keys.parse(zenoh.KeyExpr(key)) == parsed  # a KeyExpr as Zenoh hands it over


def test_the_layout_of_the_keys() -> None:
    """DESIGN.md's table, as the bridges serve it (a contract)."""
    assert keys.cmd("arm", "raw") == "nxt/arm/@cmd/raw"
    assert keys.alive("arm", "brick") == "nxt/arm/@alive/brick"
    assert keys.sensor("arm", keys.SENSOR_KEYS[0]) == "nxt/arm/state/sensor/1"
    assert keys.state("*") == "nxt/*/state/**" and keys.mailbox("*", "*") == "nxt/*/mailbox/*"
    assert keys.MOVE_EVENTS == "nxtfleet/event/move" and keys.fleet("lab") == "nxtfleet/fleet/lab"
    assert keys.commander("alice", "cli-1") == "nxtfleet/commander/alice/cli-1"
    assert keys.parse(keys.mailbox("arm", 12)).box == 12


@pytest.mark.parametrize("key", [
    "nxtfleet/event/move", "nxt/arm", "nxt/arm/info/x", "nxt/arm/@cmd", "nxt/arm/nope/x",
    "nxt/ar m/info", "nxt/arm/mailbox/9", "nxt/arm/mailbox/x", "nxt/arm/state/motor/A/x",
    "nxt/arm/event/", "other/arm/info", "",
])
def test_keys_outside_the_layout_parse_to_none(key: str) -> None:
    assert keys.parse(key) is None


def test_port_names_are_one_vocabulary() -> None:
    """The table's port aliases, the key chunks and fleet.yaml's names all come from
    vocab.MOTOR_PORTS / SENSOR_PORTS."""
    assert [n for n, _ in OUTPUT_NAMES] == list(vocab.MOTOR_PORTS) == list(keys.MOTOR_KEYS)
    assert [n for n, _ in INPUT_NAMES] == list(vocab.SENSOR_PORTS)
    assert [f"S{k}" for k in keys.SENSOR_KEYS] == list(vocab.SENSOR_PORTS)
    for i, name in enumerate(vocab.SENSOR_PORTS):
        assert encode_request("get_input_values", port=name) == \
            encode_request("get_input_values", port=i)


@pytest.mark.parametrize("kind", sorted(vocab.SENSOR_KINDS))
def test_every_sensor_kind_is_a_valid_input_mode(kind: str) -> None:
    sensor_type, sensor_mode = vocab.SENSOR_KINDS[kind]
    wire = coerce_fields(command("set_input_mode"), {"port": 0, "sensor_type": sensor_type,
                                                     "sensor_mode": sensor_mode})
    assert (wire["sensor_type"], wire["sensor_mode"]) == (sensor_type, sensor_mode)


def test_the_stops_stop_and_a_run_runs() -> None:
    for name, fields in vocab.STOPS.items():
        wire = coerce_fields(command("set_output_state"), {"port": 0, **fields})
        assert not vocab.is_running(wire), name
    run = coerce_fields(command("set_output_state"), {
        "port": 0, "power": 50, "mode": ["MOTORON"], "run_state": "RUNNING"})
    assert vocab.is_running(run)
    assert vocab.STOPS["brake"]["mode"] & 0x02 and not vocab.STOPS["float"]["mode"]


def test_a_sync_request_built_for_the_bridge_is_what_it_accepts() -> None:
    body = payloads.sync_request(123, "move-1", "nxtfleet/commander/orchestrator/x",
                                 {"arm": [{"command": "play_tone", "frequency": 440,
                                           "duration": 10}]})
    assert parse_sync(json_bytes(body)) == body
    assert parse_sync(json_bytes(payloads.sync_cancel("move-1"))) == {"cancel": "move-1"}
    with pytest.raises(ValidationError, match="fields: " + ", ".join(sorted(payloads.SYNC_FIELDS))):
        parse_sync(b'{"t_start_ns": 1, "when": 2}')


@pytest.mark.parametrize(("raw", "read"), [
    (payloads.attachment(123, seq=7), {"seq": 7, "t_ns": 123}),
    (payloads.attachment(123), {"t_ns": 123}),
    (b'{"seq": 3}', {"seq": 3}), (b'{"seq": true, "t_ns": "x"}', {}), (b"[1]", {}),
    (b"\xff", {}), (b"", {}), (None, {}),
])
def test_an_attachment_is_read_without_trusting_it(raw: bytes | None, read: dict) -> None:
    assert payloads.read_attachment(raw) == read


def test_the_mailbox_channel_end_to_end() -> None:
    """A bridge's publisher and a relay's subscriber, each in its own Zenoh session: every
    message in order with its sequence number, time and source."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got: queue.SimpleQueue[mailbox.Message] = queue.SimpleQueue()
    routed = threading.Event()
    with zenoh.open(zconf.make_config(listen=[endpoint])) as bridge_side, \
            zenoh.open(zconf.make_config(connect=[endpoint])) as relay_side:
        sub = mailbox.subscriber(relay_side, "arm", 11, got.put)
        probe = relay_side.declare_subscriber("test/probe", lambda s: routed.set())
        pub = mailbox.Publisher(bridge_side, "arm", 11)
        for _ in range(200):  # declarations in order: the probe routed, the mailbox too
            bridge_side.put("test/probe", b"")
            if routed.wait(0.05):
                break
        assert routed.is_set(), "the sessions never connected"
        for seq, text in enumerate((b"one", b"two", b"three"), 1):
            pub.put(text, seq, 1000 + seq)
        messages = [got.get(timeout=10) for _ in range(3)]
        pub.undeclare()
        probe.undeclare()
        sub.undeclare()
    assert [(m.brick, m.box, m.data, m.seq, m.t_ns) for m in messages] == [
        ("arm", 11, b"one", 1, 1001), ("arm", 11, b"two", 2, 1002),
        ("arm", 11, b"three", 3, 1003)]
