"""The lab's ACL against principals that try what they may not (issue 10 §2, §3), with a real
router, real bridge processes and real sessions: commander tokens each principal's own,
a bridge answering only for its brick, destructive commands and relay sources kept to
those fleet.yaml names, "denied" told apart from "down", and a router that still admits
users while hundreds of idle sockets are held."""

from __future__ import annotations

import json
import queue
import re
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from helpers import ROOT, client_config, free_port, nxtfleet, run, start_bridge, wait_for
from test_security import Lab, lab_running, open_as, replies

from nxtfleet.orchestrator import lab
from nxtfleet.orchestrator.config import load_fleet
from nxtfleet.orchestrator.fleet import Fleet
from nxtfleet.orchestrator.lab import acl
from nxtfleet.orchestrator.remote import Denied, NoReply

pytestmark = pytest.mark.long  # tens of seconds: handed out first (tests/conftest.py)

LAB3 = """\
name: lab3
zenoh: {{listen: [tcp/127.0.0.1:{port}]}}
bricks:
  - {{name: arm, link: "sim:arm3", motors: {{A: shoulder}}}}
  - {{name: base, link: "sim:base3", motors: {{B: left}}}}
  - {{name: gone, link: "sim:gone3"}}
relays:
  - {{from: arm/10, to: base/0, writers: [alice-x]}}
security:
  users:
    alice: {{bricks: [arm]}}
    alice-x: {{bricks: [arm], destructive: true}}
    carol: {{bricks: [arm, base]}}
    visitor: {{observe: true}}
"""


@pytest.fixture(scope="module")
def lab3(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    """Fleet lab3: arm and base running, gone declared but without a bridge."""
    path = tmp_path_factory.mktemp("lab3") / "fleet.yaml"
    path.write_text(LAB3.format(port=free_port()))
    with lab_running(path, ["arm", "base"]) as running_lab:
        yield running_lab


def output_state(session: zenoh.Session, brick: str, port: str) -> dict:
    [(ok, _, payload)] = replies(session, f"nxt/{brick}/@cmd/get_output_state", {"port": port},
                                 timeout=5)
    assert ok, payload
    return json.loads(payload)


# --- commander tokens -------------------------------------------------------------------


def test_a_copied_commander_token_does_not_keep_motors_alive(lab3: Lab) -> None:
    """alice copies alice-x's commander token (once `alice-$*` covered `alice-x-…`), and
    the orchestrator's: the router drops both, so alice-x's motor is braked when alice-x
    goes."""
    orch = lab3.orchestrator
    events: queue.SimpleQueue[dict] = queue.SimpleQueue()
    sub = orch.declare_subscriber("nxt/arm/event/dead_man",
                                  lambda s: events.put(json.loads(s.payload.to_bytes())))
    holder = Fleet.connect(lab3.path, name="cli", principal="alice-x", timeout=5)
    with Fleet.connect(lab3.path, name="copy", principal="alice", timeout=5) as alice, \
            Fleet.connect(lab3.path, name="cli", timeout=5) as orchestrator:
        assert holder.commander.startswith("nxtfleet/commander/alice-x/cli-")
        assert orchestrator.commander.startswith("nxtfleet/commander/orchestrator/cli-")
        copies = [alice.session.liveliness().declare_token(k)
                  for k in (holder.commander, orchestrator.commander)]
        time.sleep(0.5)  # the copies reach the router (and are dropped there)
        seen = {str(r.ok.key_expr) for r in orch.liveliness().get("nxtfleet/commander/**",
                                                                   timeout=2) if r.ok}
        assert seen == {holder.commander, orchestrator.commander, alice.commander}
        holder["arm"].motor("shoulder").run(50)  # no limit, alice-x commanding
        wait_for(lambda: output_state(orch, "arm", "A")["power"] == 50)
        holder.close()  # alice-x goes; alice's copy must not keep the motor running
        event = events.get(timeout=15)
        assert event["commander"] == holder.commander and event["ports"] == ["A"]
        state = output_state(orch, "arm", "A")
        assert state["power"] == 0 and state["mode"] & 0x02, state  # BRAKE
        for token in copies:
            token.undeclare()
    sub.undeclare()


def test_observers_see_no_commander_tokens(lab3: Lab) -> None:
    with Fleet.connect(lab3.path, name="watched", timeout=5) as orchestrator, \
            open_as(lab3.config("visitor")) as visitor, open_as(lab3.config("alice")) as alice:
        assert wait_for(lambda: orchestrator.commander in {
            str(r.ok.key_expr) for r in lab3.orchestrator.liveliness().get(
                "nxtfleet/commander/**", timeout=1) if r.ok})
        for who in (visitor, alice):
            assert [r for r in who.liveliness().get("nxtfleet/**", timeout=1) if r.ok] == []
        roster = {str(r.ok.key_expr) for r in visitor.liveliness().get("nxt/*/@alive/*",
                                                                       timeout=1) if r.ok}
        assert roster == {f"nxt/{b}/@alive/{w}" for b in ("arm", "base")
                          for w in ("bridge", "brick")}


# --- a bridge answers for its own brick only ------------------------------------------------


def test_bridge_credentials_cannot_answer_for_another_brick(lab3: Lab) -> None:
    """A second session with bridge-arm's credentials answers the sync fan-out under
    nxt/base/@cmd/sync: the router drops the reply (reply is allowed on arm's keys only)."""
    with open_as(lab3.config("bridge-arm")) as rogue:
        forged = rogue.declare_queryable(
            "nxt/arm/@cmd/sync", lambda q: q.reply("nxt/base/@cmd/sync", '{"armed": 1}'))
        time.sleep(0.3)
        got = [(str(r.ok.key_expr), str(r.replier_id.zid)) for r in lab3.orchestrator.get(
            "nxt/*/@cmd/sync", payload=json.dumps({"cancel": "none"}),
            target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
            timeout=3) if r.ok is not None]
        forged.undeclare()
        assert str(rogue.info.zid()) not in {zid for _, zid in got}, got
        assert sorted(k for k, _ in got) == ["nxt/arm/@cmd/sync", "nxt/base/@cmd/sync"]


def test_an_ack_from_another_session_fails_the_move(tmp_path: Path) -> None:
    """Without an ACL anyone can reply under nxt/base/@cmd/sync: the move takes an ack only
    from the session that answers nxt/base/info, refuses the move and cancels the rest."""
    bridges = [start_bridge(b, f"sim:{b}ack") for b in ("arm", "base")]
    try:
        config = client_config(bridges[0].endpoint)
        config.insert_json5("connect/endpoints", json.dumps([b.endpoint for b in bridges]))
        with zenoh.open(config) as session, zenoh.open(config) as rogue:
            rogue_q = rogue.declare_queryable("nxt/*/@cmd/sync", lambda q: q.reply(
                "nxt/base/@cmd/sync", json.dumps({"armed": 1, "now_ns": time.time_ns()})))
            fleet = Fleet(session, timeout=5)
            assert fleet.wait_alive(["arm", "base"], timeout=15) == set()
            before = fleet["arm"].get_output_state(port="A")["tacho_count"]
            result = fleet.move(["arm.A=360@75", "base.A=360@75"])
            assert not result.ok and "an ack for base came from session" in str(result.error)
            assert str(rogue.info.zid()) in str(result.error) and "nothing moved" in \
                str(result.error)
            time.sleep(0.6)  # past the planned start: the cancelled arm must not run
            assert fleet["arm"].get_output_state(port="A")["tacho_count"] == before
            rogue_q.undeclare()
            assert fleet.move(["arm.A=90@75", "base.A=90@75"]).ok  # the real acks: fine
            fleet.close()
    finally:
        for b in bridges:
            b.stop()


# --- destructive commands and relay sources -----------------------------------------------


def test_destructive_commands_only_for_users_marked_so(lab3: Lab) -> None:
    for command in acl.DESTRUCTIVE:
        key = f"nxt/arm/@cmd/{command}"
        with open_as(lab3.config("alice-x")) as allowed:
            assert len(replies(allowed, key, {}, timeout=5)) == 1  # reaches arm's bridge
            assert replies(allowed, f"nxt/base/@cmd/{command}", {}) == []  # not hers
        for who in ("alice", "carol", "orchestrator", "bridge-arm"):
            with open_as(lab3.config(who)) as session:
                assert replies(session, key, {}) == [], who
                assert replies(session, f"nxt/*/@cmd/{command}", {}) == [], who
    with Fleet.connect(lab3.path, principal="alice", timeout=5) as alice, \
            pytest.raises(Denied, match=r"alice may not query nxt/arm/@cmd/boot: boot is "
                                        r"destructive: only a user marked destructive"):
        alice["arm"].call("boot")


def test_relay_source_inboxes_only_for_named_writers(lab3: Lab) -> None:
    """arm/10 is relayed to base: alice (arm only, not a writer) may not write arm's
    inboxes, so she cannot reach base through arm's program; alice-x (a writer) and carol
    (commands base too) may."""
    with Fleet.connect(lab3.path, principal="alice", timeout=5) as alice:
        assert alice["arm"].get_battery_level()["voltage"] > 0  # still commands arm
        with pytest.raises(Denied, match=r"a relay carries arm's messages to a brick alice "
                                         r"does not command; name alice in that relay's "
                                         r"writers"):
            alice.send("arm", 0, "to base, through arm")
        assert replies(alice.session, "nxt/arm/@cmd/message_write",
                       {"inbox": 0, "message": "x"}) == []
        assert replies(alice.session, "nxt/arm/@cmd/raw", None) == []
    for writer in ("alice-x", "carol"):
        with open_as(lab3.config(writer)) as session:
            [(ok, _, payload)] = replies(session, "nxt/arm/@cmd/message_write",
                                         {"inbox": 0, "message": "x"}, timeout=5)
            assert not ok and json.loads(payload)["error"] == "no_active_program", payload


# --- denied, down, no such brick ------------------------------------------------------------


def cli(lab3: Lab, *args: str, principal: str = "orchestrator") -> subprocess.CompletedProcess:
    return run(ROOT, *args, "--fleet", str(lab3.path), NXTFLEET_PRINCIPAL=principal)


def test_denied_is_not_down(lab3: Lab) -> None:
    """A query the ACL denies gets no reply at once, like a brick nobody serves: the API and
    the CLI say "denied" (and for what), "down" or "unknown brick", each its own."""
    with Fleet.connect(lab3.path, principal="alice", timeout=5) as alice:
        t0 = time.monotonic()
        with pytest.raises(Denied) as denied:
            alice["base"].get_battery_level()
        assert time.monotonic() - t0 < 5  # not the timeout: nothing was waited for
        assert denied.value.brick == "base" and str(denied.value) == (
            "denied by the lab's ACL: alice may not query "
            "nxt/base/@cmd/get_battery_level: alice commands arm only (security.users.alice."
            "bricks)")
        with pytest.raises(Denied, match="synchronized moves"):
            alice.move(["arm.shoulder=90@50"])
    with Fleet.connect(lab3.path, timeout=1) as orchestrator:
        with pytest.raises(NoReply):
            orchestrator["gone"].get_battery_level()
        with pytest.raises(KeyError, match="unknown brick 'ghost'"):
            orchestrator["ghost"]

    status = cli(lab3, "status", principal="alice")  # only the bricks alice may see
    assert status.returncode == 0, status.stderr
    rows = {line.split()[0]: line.split()[1] for line in status.stdout.splitlines()[2:]
            if line.split() and not line.split()[0].endswith(":")}  # rows, not notes
    assert rows == {"arm": "yes"}, status.stdout
    assert "denied" not in status.stdout
    assert re.match(r"fleet \S+ at tls/127\.0\.0\.1:\d+\n", status.stdout), status.stdout
    for args, message in [
            (("status", "base"), "nxtfleet status: denied by the lab's ACL: alice may not "
                                 "query nxt/base/info: alice commands arm only"),
            (("send", "base", "0", "hi"), "nxtfleet send: denied by the lab's ACL: alice may "
                                          "not query nxt/base/info"),
            (("move", "arm.shoulder=90@50"), "nxtfleet move: denied by the lab's ACL: alice "
                                             "may not query nxt/*/@cmd/sync: synchronized "
                                             "moves (nxt/*/@cmd/sync) are the orchestrator's"),
            (("listen", "base/10"), "nxtfleet listen: denied by the lab's ACL: alice receives "
                                    "nothing on nxt/base/mailbox/10: alice commands arm only "
                                    "(security.users.alice.bricks)")]:
        done = cli(lab3, *args, principal="alice")
        assert done.returncode == 1 and done.stderr.startswith(message), done.stderr
    own = cli(lab3, "listen", "arm", "--duration", "1", principal="alice")  # hers: listened to
    assert own.returncode == 0 and "listening on nxt/arm/mailbox/*" in own.stderr, own.stderr
    # the router is the oracle of what listen refused: a raw key expression (not checked)
    # gets alice arm's state and nothing of base's
    raw = cli(lab3, "listen", "nxt/*/state/**", "--count", "20", "--duration", "20",
              principal="alice")
    assert raw.returncode == 0, raw.stderr
    seen = {line.split()[1].split("/")[1] for line in raw.stdout.splitlines()}
    assert seen == {"arm"}, raw.stdout
    control = cli(lab3, "listen", "nxt/base/state/**", "--count", "1", "--duration", "20")
    assert control.returncode == 0, control.stderr  # base publishes: the orchestrator sees it
    down = cli(lab3, "send", "gone", "0", "hi", "--timeout", "1")
    assert down.returncode == 1 and "brick 'gone' is down: no bridge answered within 1 s" \
        in down.stderr, down.stderr
    gone = cli(lab3, "status", "gone", "--timeout", "1")
    assert gone.returncode == 1 and ["gone", "down"] in [line.split()[:2] for line in
                                                          gone.stdout.splitlines()]
    unknown = cli(lab3, "send", "ghost", "0", "hi")
    assert unknown.returncode == 2 and "unknown brick 'ghost'" in unknown.stderr


# --- unauthenticated connections ------------------------------------------------------------


def probe(config: Path) -> float:
    """Seconds for a user to connect and have a query answered; ZError if it cannot."""
    t0 = time.monotonic()
    with open_as(config) as session:
        assert [r for r in session.get("nxt/arm/@cmd/keep_alive", timeout=5) if r.ok]
    return time.monotonic() - t0


@pytest.mark.parametrize(("security", "hold_s"), [("  tls: false\n", 0.5), ("", 11.0)],
                         ids=["tcp-usrpwd", "tls-mtls"])
def test_users_connect_while_300_idle_sockets_are_held(tmp_path: Path, security: str,
                                                       hold_s: float) -> None:
    """300 TCP connections that never authenticate: with Zenoh's defaults a TCP lab
    refused every user while they were pending (100 slots, 10 s), and a TLS lab stopped
    admitting anyone once their handshakes timed out (10 s, then 100 ms per failure).
    With the lab's bounds a user still connects and gets an answer."""
    path = tmp_path / "fleet.yaml"
    port = free_port()
    path.write_text(f"name: idle\nzenoh: {{listen: [tcp/127.0.0.1:{port}]}}\n"
                    "bricks: [{name: arm, link: sim}]\n"
                    f"security:\n{security}  users:\n    alice: {{bricks: [arm]}}\n")
    files = lab.init_lab(load_fleet(path))
    router = nxtfleet("router", "-c", str(files.configs[lab.ROUTER]))
    sockets: list[socket.socket] = []
    try:
        assert router.stdout is not None and "router listening" in router.stdout.readline()
        with open_as(files.configs["bridge-arm"]) as bridge:
            bridge.declare_queryable("nxt/arm/@cmd/keep_alive",
                                     lambda q: q.reply(q.key_expr, '{"sleep_time_limit": 1}'))
            probe(files.configs["alice"])
            sockets = [socket.create_connection(("127.0.0.1", port)) for _ in range(300)]
            held = time.monotonic()
            time.sleep(hold_s)  # the TLS case: past Zenoh's default handshake timeout
            probe(files.configs["alice"])
            assert time.monotonic() - held < 20
    finally:
        for s in sockets:
            s.close()
        router.terminate()
        router.communicate(timeout=30)
