"""`nxtfleet gateway`: nxt-python (socket backend) drives a bridge's brick through Zenoh.

Processes: `nxtfleet bridge` on a simulated brick, `nxtfleet gateway` connected to
it over a loopback Zenoh endpoint, and nxt-python or a plain socket as the client.
"""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from helpers import (
    BridgeProcess,
    Process,
    client_config,
    free_port,
    nxtfleet,
    start_bridge,
    wait_for,
)

nxt_locator = pytest.importorskip("nxt.locator")
import nxt.error  # noqa: E402
import nxt.motor  # noqa: E402

TIMEOUT = 10.0  # s: generous; nothing here should take more than a fraction of it


@dataclass
class Gateway(Process):
    brick: str
    port: int


def start_gateway(brick: str, endpoint: str, *args: str) -> Gateway:
    """`nxtfleet gateway BRICK -e ENDPOINT` on a free port; waits for its line."""
    port = free_port()
    proc = nxtfleet("gateway", brick, "-e", endpoint, "--port", str(port), *args)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if line.strip() != f"gateway {brick!r} on 127.0.0.1:{port}":
        proc.kill()
        raise RuntimeError(f"gateway did not start: {line}{proc.communicate()[1]}")
    return Gateway(proc, brick, port)


def wait_brick_alive(bridge: BridgeProcess) -> None:
    """The bridge prints its line before its link is up: wait for @alive/brick."""
    with zenoh.open(client_config(bridge.endpoint)) as s:
        deadline = time.monotonic() + TIMEOUT
        key = f"nxt/{bridge.brick}/@alive/brick"
        while not any(r.ok is not None for r in s.liveliness().get(key, timeout=1)):
            assert time.monotonic() < deadline, f"{key} never came"
            time.sleep(0.02)


def connect(gateway: Gateway) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", gateway.port), timeout=TIMEOUT)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def recv_exact(sock: socket.socket, size: int) -> bytes:
    data = b""
    while len(data) < size:
        chunk = sock.recv(size - len(data))
        assert chunk, f"connection closed after {data.hex()}"
        data += chunk
    return data


@pytest.fixture(scope="module")
def bridge() -> Iterator[BridgeProcess]:
    brick = "gw" + uuid.uuid4().hex[:6]
    # no drain: the bridge would otherwise take the echo replies out of boxes 10-19
    bridge = start_bridge(brick, f"sim:{brick}", "--motor-rate", "0", "--sensor-rate", "0",
                          "--drain-rate", "0")
    wait_brick_alive(bridge)
    yield bridge
    bridge.stop()  # its exit code is test_bridge's business


@pytest.fixture(scope="module")
def gateway(bridge: BridgeProcess) -> Iterator[Gateway]:
    gateway = start_gateway(bridge.brick, bridge.endpoint)
    yield gateway
    assert gateway.stop() == 0, gateway.proc.stderr.read()


@pytest.fixture
def nxt_brick(gateway: Gateway) -> Iterator[object]:
    brick = nxt_locator.find(backends=["socket"], server_host="127.0.0.1",
                             server_port=gateway.port, config=None, name=gateway.brick)
    yield brick
    brick.close()


def test_firmware_battery_and_tone(nxt_brick, gateway: Gateway) -> None:
    assert nxt_brick._sock.type == "ipusb"  # the 0x98 answer, from the bridge's info
    protocol, firmware = nxt_brick.get_firmware_version()
    assert protocol == (1, 124) and firmware == (1, 29)
    assert nxt_brick.get_battery_level() == 9000
    name, host, _, _ = nxt_brick.get_device_info()
    assert name == gateway.brick and host.startswith("00:16:53:")
    nxt_brick.play_tone(440, 50)  # a no-reply telegram: must not leave a stray reply behind
    nxt_brick.play_tone_and_wait(880, 10)
    assert nxt_brick.keep_alive() == 600_000


def test_motor_runs(nxt_brick) -> None:
    port = nxt.motor.Port.B
    motor = nxt_brick.get_motor(port)
    before = nxt_brick.get_output_state(port)[7]  # tacho_count
    motor.run(60)
    try:
        deadline = time.monotonic() + TIMEOUT
        while (state := nxt_brick.get_output_state(port))[7] < before + 30:
            assert time.monotonic() < deadline, state
            time.sleep(0.02)
        assert state[1] == 60 and state[5] == nxt.motor.RunState.RUNNING
    finally:
        motor.idle()


def echoed(brick, box: int, local: int) -> tuple:
    """MESSAGEREAD once echo.rxe (on the VM, looking at its inboxes every 20 ms) has moved
    the message into ``box``."""
    deadline = time.monotonic() + TIMEOUT
    while True:
        try:
            return brick.message_read(box, local, True)
        except nxt.error.EmptyMailboxError:
            assert time.monotonic() < deadline
            time.sleep(0.005)


def test_mailbox_through_echo(nxt_brick) -> None:
    nxt_brick.start_program("echo.rxe")
    try:
        deadline = time.monotonic() + TIMEOUT
        while True:
            try:
                assert nxt_brick.get_current_program_name() == "echo.rxe"
                break
            except nxt.error.NoActiveProgramError:
                assert time.monotonic() < deadline
                time.sleep(0.01)
        for k in (0, 4, 9):
            nxt_brick.message_write(k, f"hello {k}".encode())
            assert echoed(nxt_brick, 10 + k, k) == (k, f"hello {k}".encode() + b"\0")
        with pytest.raises(nxt.error.EmptyMailboxError):  # a brick status passes through
            nxt_brick.message_read(14, 4, True)
    finally:
        nxt_brick.stop_program()


def test_two_clients_at_once(gateway: Gateway) -> None:
    bricks = [nxt_locator.find(backends=["socket"], server_host="127.0.0.1",
                               server_port=gateway.port, config=None) for _ in range(2)]
    try:
        for _ in range(5):  # millivolts; the motor test may have drained a few
            assert all(8000 < b.get_battery_level() <= 9000 for b in bricks)
    finally:
        for b in bricks:
            b.close()


def test_coalesced_telegrams_get_both_replies(gateway: Gateway) -> None:
    with connect(gateway) as sock:
        sock.sendall(b"\x98")
        assert recv_exact(sock, 3) == b"usb"
        # GETBATTERYLEVEL (reply 5 bytes) and a no-reply PLAYTONE, then KEEPALIVE (7 bytes)
        sock.sendall(b"\x00\x0b" + b"\x80\x03\xb8\x01\x32\x00" + b"\x00\x0d")
        assert recv_exact(sock, 5)[:3] == b"\x02\x0b\x00"
        assert recv_exact(sock, 7)[:3] == b"\x02\x0d\x00"
        sock.sendall(b"\x99")
        assert sock.recv(16) == b""  # goodbye: the gateway hangs up


def test_unknown_opcode_gets_an_error_reply(gateway: Gateway) -> None:
    with connect(gateway) as sock:
        sock.sendall(b"\x00\x55")  # forwarded; the brick says unknown opcode
        assert recv_exact(sock, 3) == b"\x02\x55\xbe"
        sock.sendall(b"\x05\x0b")  # not a command type: the bridge refuses it (reply_err)
        assert recv_exact(sock, 3) == b"\x02\x0b\xbf"  # insane packet
        sock.sendall(b"\x00\x0b")  # and the connection still works
        assert recv_exact(sock, 5)[:3] == b"\x02\x0b\x00"


def test_bridge_gone_gives_padded_error_replies() -> None:
    brick = "gw" + uuid.uuid4().hex[:6]
    bridge = start_bridge(brick, f"sim:{brick}", "--motor-rate", "0", "--sensor-rate", "0")
    gateway = start_gateway(brick, bridge.endpoint, "--timeout", "2")
    try:
        wait_brick_alive(bridge)
        client = nxt_locator.find(backends=["socket"], server_host="127.0.0.1",
                                  server_port=gateway.port, config=None)
        assert client.get_battery_level() == 9000
        bridge.stop()
        with pytest.raises(nxt.error.DirectProtocolError, match="communication bus error"):
            client.get_battery_level()
        client.close()
        with connect(gateway) as sock:
            sock.sendall(b"\x00\x06\x01")  # GETOUTPUTSTATE B: 25 bytes, even as an error
            assert recv_exact(sock, 25) == b"\x02\x06\xdd" + bytes(22)
    finally:
        bridge.stop()
        assert gateway.stop() == 0
    assert "no bridge answered" in gateway.proc.stderr.read()


def test_link_type_comes_from_the_bridge() -> None:
    brick = "gw" + uuid.uuid4().hex[:6]
    bridge = start_bridge(brick, f"sim:{brick}?profile=bluetooth", "--motor-rate", "0",
                          "--sensor-rate", "0", "--battery-rate", "0")
    gateway = start_gateway(brick, bridge.endpoint)
    try:
        wait_brick_alive(bridge)
        with connect(gateway) as sock:
            sock.sendall(b"\x98")
            assert recv_exact(sock, 9) == b"bluetooth"
    finally:
        assert gateway.stop() == 0, gateway.proc.stderr.read()
        bridge.stop()


def threads(pid: int) -> int:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(status.split("Threads:")[1].split()[0])


def test_connections_beyond_the_cap_are_hung_up_on(bridge: BridgeProcess) -> None:
    """40 idle connections to a gateway capped at 4: 36 are hung up on at once, no thread
    is made for them, one warning is logged, and a client gets in once one leaves."""
    gateway = start_gateway(bridge.brick, bridge.endpoint, "--max-clients", "4")
    held: list[socket.socket] = []
    try:
        before = threads(gateway.proc.pid)
        held = [connect(gateway) for _ in range(40)]
        hung_up = 0
        for sock in held:
            sock.settimeout(0.5)
            with contextlib.suppress(TimeoutError):  # a timeout: served, it idles
                hung_up += sock.recv(1) == b""
        assert hung_up == 36
        assert threads(gateway.proc.pid) <= before + 4 + 4  # slack: Zenoh starts its own lazily
        for sock in held:
            sock.close()
        held = []

        def served() -> bool:  # the gateway frees a slot once it has read the close
            try:  # hung up on (at the handshake, or after it): the four were not all gone
                client = nxt_locator.find(backends=["socket"], server_host="127.0.0.1",
                                          server_port=gateway.port, config=None)
            except (BrokenPipeError, ConnectionResetError):
                return False
            try:
                return client.get_battery_level() > 0
            except (BrokenPipeError, ConnectionResetError):
                return False
            finally:
                client.close()

        wait_for(served, timeout=10)
    finally:
        for sock in held:
            sock.close()
        assert gateway.stop() == 0
    assert gateway.proc.stderr.read().count("hanging up on more") == 1


DESTRUCTIVE = {"delete_user_flash": b"\x01\xa0", "boot": b"\x01\x97Let's dance: SAMBA\x00",
               "bluetooth_factory_reset": b"\x01\xa4"}


def test_destructive_telegrams_need_both_flags(tmp_path) -> None:
    """nxt-python's delete_user_flash, boot and bluetooth_factory_reset through the gateway:
    refused (02 op 8A, which nxt-python raises) unless the gateway and the bridge both run
    with --allow-destructive; only then do the telegrams reach the brick. The brick is on
    a Bluetooth link, over which the firmware itself refuses BOOT and the factory reset
    (8A too) but does delete the user flash."""
    procs: list[Process] = []
    args = ("--motor-rate", "0", "--sensor-rate", "0", "--battery-rate", "0")
    try:
        plain = start_bridge("gd1", f"sim:gd1?journal={tmp_path / 'gd1'}&profile=bluetooth",
                             *args)
        allowed = start_bridge("gd2", f"sim:gd2?journal={tmp_path / 'gd2'}&profile=bluetooth",
                               *args, "--allow-destructive")
        procs += [plain, allowed]
        for bridge in (plain, allowed):
            wait_brick_alive(bridge)
        cases = [(start_gateway("gd1", plain.endpoint), False),
                 (start_gateway("gd1", plain.endpoint, "--allow-destructive"), False),
                 (start_gateway("gd2", allowed.endpoint), False),
                 (start_gateway("gd2", allowed.endpoint, "--allow-destructive"), True)]
        procs += [g for g, _ in cases]
        for gateway, passes in cases:
            client = nxt_locator.find(backends=["socket"], server_host="127.0.0.1",
                                      server_port=gateway.port, config=None)
            if passes:
                client.delete_user_flash()
            else:
                with pytest.raises(nxt.error.ProtocolError, match="ndefined"):
                    client.delete_user_flash()
            with pytest.raises(nxt.error.ProtocolError, match="ndefined"):
                client.boot(sure=True)
            with pytest.raises(nxt.error.ProtocolError, match="ndefined"):
                client.bluetooth_factory_reset()
            assert client.get_battery_level() > 0  # the connection still works
            client.close()
        with connect(cases[0][0]) as sock:  # the raw replies, of the firmware's lengths
            for telegram in DESTRUCTIVE.values():
                sock.sendall(telegram)
                size = 7 if telegram[1] == 0x97 else 3
                assert recv_exact(sock, size) == bytes((2, telegram[1], 0x8A)).ljust(size, b"\0")
    finally:
        for proc in procs:
            proc.stop()
    refused = (tmp_path / "gd1").read_text()
    assert refused and not any(f" {t}{op}" in refused for t in ("01", "81")
                               for op in ("a0", "97", "a4"))
    sent = (tmp_path / "gd2").read_text()
    assert all(f" {t.hex()}" in sent for t in DESTRUCTIVE.values())
    assert "refused DELETE_USER_FLASH (0x01 0xA0)" in procs[2].proc.stderr.read()


def test_no_bridge_exits_1_with_a_clear_message() -> None:
    """Nothing serves the brick: it says what it waits for, then gives up after --wait with
    a run-time failure (exit 1), not a usage error."""
    brick = "gw" + uuid.uuid4().hex[:6]
    proc = nxtfleet("gateway", brick, "-e", f"tcp/127.0.0.1:{free_port()}",
                    "--port", str(free_port()), "--wait", "3")
    out, err = proc.communicate(timeout=TIMEOUT)
    assert proc.returncode == 1, (out, err)
    assert f"waiting up to 3 s for its bridge (nxt/{brick}/@alive/bridge)" in err
    assert f"no bridge serves brick {brick!r} after 3 s" in err
    assert f"nxt/{brick}/@alive/bridge" in err
    assert "gateway" not in out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_exits_0(bridge: BridgeProcess, sig: signal.Signals) -> None:
    gateway = start_gateway(bridge.brick, bridge.endpoint)
    with connect(gateway) as sock:  # a connected client does not hold the exit up
        sock.sendall(b"\x98")
        assert recv_exact(sock, 3) == b"usb"
        gateway.proc.send_signal(sig)
        assert gateway.proc.wait(timeout=TIMEOUT) == 0
        assert sock.recv(16) == b""


def test_info_says_link_type(bridge: BridgeProcess) -> None:
    """What the gateway relies on: the bridge's info carries link_type."""
    with zenoh.open(client_config(bridge.endpoint)) as s:
        replies = list(s.get(f"nxt/{bridge.brick}/info", timeout=TIMEOUT))
        assert json.loads(replies[0].ok.payload.to_bytes())["link_type"] == "usb"


def test_error_replies_in_process() -> None:
    """Gateway.transact against queryables that fail or never answer (one session, no TCP)."""
    from nxtfleet.bridge.gateway import Gateway as GatewayServer

    def fail(queryable) -> None:  # the bridge's error shapes: a brick status, or none
        while True:
            try:
                query = queryable.recv()
            except zenoh.ZError:
                return  # session closed
            with query:
                opcode = query.payload.to_bytes()[1]
                query.reply_err(json.dumps({"status": 0xEC if opcode in (0x09, 0x13) else None,
                                            "error": "link_down", "message": "gone"}))

    config = zenoh.Config()
    config.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(config) as s:
        silent = GatewayServer(s, "silent", port=0, timeout=0.3)
        failing = GatewayServer(s, "failing", port=0, timeout=TIMEOUT)
        _never_answered = s.declare_queryable("nxt/silent/@cmd/raw")
        server = threading.Thread(target=fail, args=(s.declare_queryable("nxt/failing/@cmd/raw"),))
        server.start()
        try:
            assert silent.transact(b"\x00\x0b") == b"\x02\x0b\xdd\x00\x00"  # timed out
            assert silent.transact(b"\x80\x03\xb8\x01\x32\x00") is None  # no reply wanted
            assert silent.fetch_link_type() == "usb"  # no info queryable: the fallback
            assert failing.transact(b"\x00\x0b") == b"\x02\x0b\xdd\x00\x00"  # link_down
            assert failing.transact(b"\x00\x09\x01\x02hi\x00") == b"\x02\x09\xec"
            reply = failing.transact(b"\x00\x13\x0a\x00\x01")  # MESSAGEREAD: padded to 64
            assert reply[:3] == b"\x02\x13\xec" and len(reply) == 64
        finally:
            silent.close()
            failing.close()
    server.join(TIMEOUT)
