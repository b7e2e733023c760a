"""Every link kind talks to the simulated brick through its real code path."""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import pytest

from nxtfleet.bridge.client import Brick
from nxtfleet.bridge.link import (
    DEFAULT_TIMEOUT,
    SCHEMES,
    Link,
    LinkLost,
    LinkTimeout,
    LinkURLError,
    check_url,
    open_link,
    parse_url,
    register,
)
from nxtfleet.bridge.protocol import NoActiveProgramError, encode_request
from nxtfleet.bridge.sim.endpoints import PtyEndpoint, TcpEndpoint
from nxtfleet.bridge.sim.registry import wire_for


def exercise(brick: Brick) -> None:
    """A few commands of each kind; asserts on the values the sim gives."""
    assert brick.get_battery_level()["voltage"] == 9000
    assert brick.keep_alive() == {"sleep_time_limit": 600_000}
    fw = brick.get_firmware_version()
    assert (fw["firmware_major"], fw["firmware_minor"]) == (1, 29)
    assert brick.get_device_info()["bt_address"].startswith("00:16:53:")
    brick.set_output_state(port="B", power=50, mode="MOTORON", run_state="RUNNING",
                           tacho_limit=45)
    deadline = time.monotonic() + 5
    while brick.get_output_state(port="B")["run_state"] != 0:
        assert time.monotonic() < deadline, "motor never reached its limit"
        time.sleep(0.01)
    assert brick.get_output_state(port="B")["tacho_count"] >= 45
    with pytest.raises(NoActiveProgramError):
        brick.message_read(remote_inbox=10)


def test_url_parsing() -> None:
    assert parse_url("sim") == ("sim", "", {})
    assert parse_url("sim:arm?profile=usb&seed=3") == ("sim", "arm", {"profile": "usb",
                                                                     "seed": "3"})
    assert parse_url("bt:00:16:53:AA:BB:CC") == ("bt", "00:16:53:AA:BB:CC", {})
    assert parse_url("tcp:127.0.0.1:2727") == ("tcp", "127.0.0.1:2727", {})
    with pytest.raises(LinkURLError, match="unknown kind 'foo'"):
        parse_url("foo:bar")
    with pytest.raises(LinkURLError, match="needs a target"):
        parse_url("serial:")
    with pytest.raises(LinkURLError, match="not a Bluetooth address"):
        open_link("bt:not-an-address")
    with pytest.raises(LinkURLError, match="expected HOST:PORT"):
        open_link("tcp:localhost")
    with pytest.raises(LinkURLError, match=r"unknown option 'colour', did you mean 'color'\? "
                                           r"\(a sim: link takes timeout, profile, seed, "
                                           r"program, journal, color\)"):
        open_link("sim:x?colour=red")


@pytest.mark.parametrize(("url", "message"), [
    ("sim:a?profile=wifi", "unknown profile 'wifi' (expected none, usb, bluetooth)"),
    ("usb:b?timout=2", "unknown option 'timout', did you mean 'timeout'? (a usb: link takes "
                       "timeout, backend)"),
    ("usb:b?backend=nope", "unknown backend 'nope' (expected sim)"),
    ("sim:a?seed=x", "seed='x': expected a whole number"),
    ("tcp:h:1?timeout=soon", "timeout='soon': expected a number"),
    ("serial:/dev/rfcomm0?baud=9600", "unknown option 'baud', did you mean 'baudrate'?"),
    ("bt:00:16:53:AA:BB:CC?channel=one", "channel='one': expected a whole number"),
])
def test_link_options_are_checked_from_each_schemes_declaration(url: str, message: str) -> None:
    """Before anything opens: the scheme's declared options (bridge/link, bridge/sim)."""
    with pytest.raises(LinkURLError) as e:
        check_url(url, backend_checks=False)
    assert str(e.value).startswith(f"link {url!r}: {message}"), e.value
    with pytest.raises(LinkURLError, match=re.escape(message)):
        open_link(url)


def test_the_sim_declares_the_profiles_its_wire_has() -> None:
    from nxtfleet.bridge.sim import PROFILES as DECLARED
    from nxtfleet.bridge.sim.wire import PROFILES

    assert tuple(PROFILES) == DECLARED


def test_a_backend_from_outside_registers_its_scheme(brick_name: str) -> None:
    """The link layer names no backend beyond its own: another package (here a test's,
    as the simulator does for sim:) registers a scheme, and open_link and Brick then
    know it."""
    wire = wire_for(brick_name)

    class WireLink(Link):  # a link straight onto a simulated brick's wire
        scheme = "wire"

        def __init__(self, url: str, target: str, timeout: float = DEFAULT_TIMEOUT) -> None:
            super().__init__(url, timeout)
            self.replies: list[bytes] = []

        def send(self, telegram: bytes) -> None:
            reply = wire.transact(telegram)
            self.replies += [reply] if reply is not None else []

        def recv(self, timeout: float) -> bytes:
            if not self.replies:
                raise LinkTimeout(f"{self.url}: nothing")
            return self.replies.pop(0)

    with pytest.raises(LinkURLError, match="unknown kind 'wire'"):
        parse_url("wire:x")
    register("wire", WireLink, example="ANY")
    try:
        assert list(SCHEMES) == ["sim", "usb", "serial", "bt", "tcp", "wire"]  # sim: first
        with pytest.raises(LinkURLError, match=r"wire: needs a target, e\.g\. wire:ANY"):
            parse_url("wire:")
        with Brick(f"wire:{brick_name}") as brick:
            assert brick.get_device_info()["brick_name"] == brick_name
    finally:
        del SCHEMES["wire"]


def test_sim_link(brick_name: str) -> None:
    with Brick(open_link(f"sim:{brick_name}")) as brick:
        exercise(brick)


def test_serial_link_over_pty(brick_name: str, tmp_path: Path) -> None:
    link = tmp_path / "rfcomm0"
    with PtyEndpoint(wire_for(brick_name), str(link)) as endpoint:
        assert os.readlink(link) == endpoint.path
        with Brick(open_link(f"serial:{link}")) as brick:
            assert brick.link.type == "bluetooth"
            exercise(brick)


def test_tcp_link(brick_name: str) -> None:
    with TcpEndpoint(wire_for(brick_name, profile="bluetooth"), port=0) as server, \
            Brick(open_link(f"tcp:127.0.0.1:{server.port}")) as brick:
        assert brick.link.type == "bluetooth"  # from the 0x98 greeting
        exercise(brick)


@pytest.mark.parametrize("profile", ["usb", "bluetooth"])
def test_tcp_link_reads_replies_that_carry_what_was_asked(brick_name: str,
                                                          profile: str) -> None:
    """READ IO MAP's reply holds the bytes asked for (clamped per link), whatever its
    status: the reader takes them all, and the next reply is not confused."""
    with TcpEndpoint(wire_for(brick_name, profile=profile), port=0) as server, \
            open_link(f"tcp:127.0.0.1:{server.port}") as link:
        most = 64 - 9 if profile == "usb" else 128 - 9
        asks = [(0x000A0001, 119, most), (0x00010001, 28, 1), (0x000B0001, 5000, 4)]
        for module, offset, count in asks:
            reply = link.transact(encode_request("read_io_map", link_type=profile,
                                                 module_id=module, offset=offset,
                                                 bytes_to_read=count))
            assert len(reply) == 9 + count and reply[2] == (0x91 if offset == 5000 else 0)
        assert link.transact(encode_request("get_battery_level")) == bytes.fromhex("020b002823")


def test_tcp_endpoint_splits_coalesced_telegrams(brick_name: str) -> None:
    """Two no-reply PLAYTONEs and a GETBATTERYLEVEL in one segment: one reply, no hang."""
    import socket

    wire = wire_for(brick_name)
    with TcpEndpoint(wire, port=0) as server, \
            socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
        s.sendall(encode_request("play_tone", frequency=880, duration=10)
                  + encode_request("play_tone", frequency=440, duration=10)
                  + encode_request("get_battery_level"))
        reply = s.recv(64)
        assert reply == bytes([0x02, 0x0B, 0x00]) + (9000).to_bytes(2, "little")
        assert list(wire.brick.tones) == [(880, 10), (440, 10)]


@pytest.mark.parametrize("kind", ["sim", "serial", "tcp"])
def test_lost_link_raises_within_timeout(brick_name: str, tmp_path: Path, kind: str) -> None:
    wire = wire_for(brick_name)
    endpoint = (PtyEndpoint(wire, str(tmp_path / "pty")) if kind == "serial"
                else TcpEndpoint(wire, port=0) if kind == "tcp" else None)
    url = {"sim": f"sim:{brick_name}", "serial": f"serial:{tmp_path / 'pty'}",
           "tcp": f"tcp:127.0.0.1:{getattr(endpoint, 'port', 0)}"}[kind]
    if endpoint:
        endpoint.start()
    try:
        with Brick(open_link(url, timeout=0.5)) as brick:
            brick.get_battery_level()
            wire.drop()
            t0 = time.monotonic()
            with pytest.raises(LinkLost):
                brick.get_battery_level()
            assert time.monotonic() - t0 < 2.0
        wire.restore()
        deadline = time.monotonic() + 5
        while True:  # the pty comes back under the same symlink, the server accepts again
            try:
                with Brick(open_link(url, timeout=0.5)) as brick:
                    assert brick.get_battery_level()["voltage"] == 9000
                break
            except LinkLost:
                assert time.monotonic() < deadline
                time.sleep(0.05)
    finally:
        if endpoint:
            endpoint.close()


def test_stalled_brick_times_out(brick_name: str) -> None:
    wire = wire_for(brick_name)
    with Brick(open_link(f"sim:{brick_name}", timeout=0.2)) as brick:
        wire.stall(5)
        t0 = time.monotonic()
        with pytest.raises(LinkTimeout):
            brick.get_battery_level()
        assert time.monotonic() - t0 < 1.0


def test_sim_process_pty_and_tcp(sim_process, tmp_path: Path) -> None:
    """`nxtfleet sim --pty LINK --tcp HOST:PORT` serves both at once, one brick behind both."""
    link = tmp_path / "nxt.pty"
    assert os.readlink(link) == sim_process.pty
    with Brick(open_link(f"serial:{link}")) as via_pty, \
            Brick(open_link(f"tcp:{sim_process.tcp}")) as via_tcp:
        assert via_pty.get_device_info()["brick_name"] == "SIMPROC"
        via_tcp.set_output_state(port="A", power=20, mode="MOTORON", run_state="RUNNING",
                                 reply=True)  # in order across the two connections
        via_pty.set_output_state(port="A", power=0, mode="MOTORON|BRAKE", run_state="RUNNING",
                                 reply=True)  # wait for it: 0x80 telegrams return at once
        assert via_tcp.get_output_state(port="A")["power"] == 0  # the same firmware
    assert sim_process.stop() == 0  # SIGTERM: clean exit


def test_sim_cli_rejects_a_bad_tcp_address() -> None:

    from helpers import ROOT, run

    proc = run(ROOT, "sim", "--tcp", "nowhere", timeout=30)
    assert proc.returncode == 2 and "expected HOST:PORT" in proc.stderr
