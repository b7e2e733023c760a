"""A secured lab (fleet.yaml ``security:``): the files `nxtfleet lab init` writes, and the
router they configure, against real Zenoh sessions: TLS with client certificates,
user/password, and the ACL generated from the fleet."""

from __future__ import annotations

import contextlib
import copy
import json
import queue
import stat
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from helpers import Process, free_port, nxtfleet, wait_for

from nxtfleet.orchestrator import lab
from nxtfleet.orchestrator.config import FleetConfig, load_fleet
from nxtfleet.orchestrator.fleet import Fleet
from nxtfleet.orchestrator.lab import Principal, acl, pki
from nxtfleet.orchestrator.supervisor import Supervisor

FLEET = """\
name: seclab
zenoh: {{listen: [tcp/127.0.0.1:{port}]}}
bricks:
  - {{name: arm, link: "sim:arm", motors: {{A: shoulder}}, program: echo.rxe}}
  - {{name: base, link: "sim:base", motors: {{B: left}}, program: echo.rxe}}
relays:
  - {{from: arm/10, to: base/0}}
choreography:
  - move: {{arm.shoulder: 360@75, base.left: -180@50}}
  - send: {{to: arm/0, message: hello}}
  - wait_message: {{from: base/10, timeout: 5, equals: hello}}
security:
{security}
"""
USERS = """\
  users:
    alice: {bricks: [arm]}
    visitor: {observe: true}
"""


def write_fleet(tmp: Path, security: str = USERS, port: int | None = None) -> Path:
    path = tmp / "fleet.yaml"
    path.write_text(FLEET.format(port=port or free_port(), security=security))
    return path


def open_as(config: Path, change=None) -> zenoh.Session:
    """A session with a lab config file, optionally changed (``change(dict)``) first."""
    data = lab.read_config(config)
    if change is not None:
        data = copy.deepcopy(data)
        change(data)
    return zenoh.open(zenoh.Config.from_json5(json.dumps(data)))


def replies(session: zenoh.Session, key: str, body: object = None, timeout: float = 1.0):
    """[(ok, key, payload)] of a get."""
    payload = None if body is None else json.dumps(body)
    return [(r.ok is not None, str((r.ok or r.err).key_expr) if r.ok else "",
             (r.ok or r.err).payload.to_string()) for r in
            session.get(key, payload=payload, timeout=timeout)]


def collect(session: zenoh.Session, key: str, seconds: float) -> list[tuple[str, str]]:
    got: queue.SimpleQueue[tuple[str, str]] = queue.SimpleQueue()
    sub = session.declare_subscriber(key, lambda s: got.put((str(s.key_expr),
                                                              s.payload.to_string())))
    time.sleep(seconds)
    sub.undeclare()
    out = []
    while not got.empty():
        out.append(got.get())
    return out


@dataclass
class Lab:
    path: Path
    fleet: FleetConfig
    files: lab.LabFiles
    router: zenoh.Session
    orchestrator: zenoh.Session

    def config(self, principal: str) -> Path:
        return lab.config_for(self.fleet, principal)


@contextlib.contextmanager
def lab_running(path: Path, bricks: list[str] | None = None) -> Iterator[Lab]:
    """The lab of the fleet file ``path`` (written afresh): its router in this process, the
    bridges of ``bricks`` (default all) as `nxtfleet bridge -c …` processes, an
    orchestrator session."""
    fleet = load_fleet(path)
    files = lab.init_lab(fleet)
    router = zenoh.open(zenoh.Config.from_file(str(files.configs[lab.ROUTER])))
    bridges: list[Process] = []
    orch = None
    bricks = fleet.brick_names if bricks is None else bricks
    try:
        for brick in bricks:
            link = fleet.brick(brick).link
            bridges.append(Process(nxtfleet(
                "bridge", "--brick", brick, "--link", link, "--battery-rate", "10",
                "-c", str(files.config(Principal.bridge(brick))))))
        for b in bridges:
            proc = b.proc
            assert proc.stdout is not None
            line = proc.stdout.readline()
            assert line.startswith("bridge "), line + (proc.stderr.read() if proc.stderr else "")
        orch = open_as(files.configs[lab.ORCHESTRATOR])
        wait_for(lambda: len([r for r in orch.liveliness().get("nxt/*/@alive/brick",
                                                               timeout=1.0) if r.ok])
                 == len(bricks))
        yield Lab(path, fleet, files, router, orch)
    finally:
        if orch is not None:
            orch.close()
        for b in bridges:
            b.stop()
        router.close()


@pytest.fixture(scope="module")
def running(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    """The lab of FLEET with USERS, both bridges running."""
    with lab_running(write_fleet(tmp_path_factory.mktemp("lab"))) as running_lab:
        yield running_lab


# --- the files ---------------------------------------------------------------------------


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_lab_files_modes_paths_and_rerun(tmp_path: Path) -> None:
    from cryptography import x509

    fleet = load_fleet(write_fleet(tmp_path))
    files = lab.init_lab(fleet)
    assert files.dir == tmp_path / "lab"
    assert set(files.configs) == {"router", "orchestrator", "bridge-arm", "bridge-base",
                                  "alice", "visitor"}
    assert files.configs["alice"].name == "user-alice.json5"
    assert lab.config_for(fleet, "bridge-arm") == tmp_path / "lab" / "bridge-arm.json5"
    private = [files.ca_key, files.router_key, files.users_file,
               *(k for _, k in files.certs.values()),
               *(c for p, c in files.configs.items() if p != "router")]
    assert all(mode(p) == 0o600 for p in private), {str(p): oct(mode(p)) for p in private}
    passwords = lab.read_passwords(files.users_file)
    assert set(passwords) == {str(p) for p in lab.Lab.of(fleet).principals}
    assert len(set(passwords.values())) == 5

    router = lab.read_config(files.configs["router"])
    assert router["listen"]["endpoints"] == [f"tls/{fleet.zenoh.listen[0][4:]}"
                                             "#tls_handshake_timeout_ms=60000"]
    assert router["transport"]["unicast"] == {"accept_timeout": 3000, "accept_pending": 1024,
                                              "max_sessions": 256}
    assert files.endpoints == [f"tls/{fleet.zenoh.listen[0][4:]}"]  # what clients dial
    tls = router["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and all(Path(tls[k]).is_absolute() for k in
                                              ("listen_certificate", "listen_private_key",
                                               "root_ca_certificate"))
    assert router["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(files.users_file)
    assert router["scouting"]["multicast"]["enabled"] is False
    assert router["adminspace"]["enabled"] is False
    assert router["transport"]["shared_memory"]["enabled"] is False
    assert router["transport"]["link"]["tx"]["lease"] == 3000
    assert router["access_control"]["default_permission"] == "deny"
    bridge = lab.read_config(files.configs["bridge-arm"])
    assert bridge["mode"] == "client" and bridge["connect"]["timeout_ms"] == -1
    assert bridge["transport"]["auth"]["usrpwd"] == {"user": "bridge-arm",
                                                    "password": passwords["bridge-arm"]}
    assert bridge["transport"]["link"]["tls"]["enable_mtls"] is True
    alice = lab.read_config(files.configs["alice"])
    assert "timeout_ms" not in alice["connect"]  # a CLI fails at once when no router is up
    cert = x509.load_pem_x509_certificate(files.certs["alice"][0].read_bytes())
    assert cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value == \
        "alice"

    # again: the CA, certificates and passwords stay; a new --host renews the router's
    # certificate, and every config dials it (the router listens there too)
    again = lab.init_lab(fleet, hosts=["lab-pc.local", "192.168.7.2"])
    assert set(again.written) == {files.router_cert, files.router_key, *again.configs.values()}
    assert all(lab.read_config(c)["connect"]["endpoints"][0].startswith("tls/lab-pc.local:")
               for p, c in again.configs.items() if p != "router")
    assert lab.read_passwords(files.users_file) == passwords
    san = x509.load_pem_x509_certificate(files.router_cert.read_bytes()).extensions \
        .get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "lab-pc.local"}
    assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1",
                                                                        "192.168.7.2"}
    ca = files.ca.read_bytes()
    forced = lab.init_lab(fleet, force=True)
    assert files.ca.read_bytes() != ca and lab.read_passwords(files.users_file) != passwords
    assert files.users_file in forced.written


def test_lab_init_restores_modes_and_up_refuses_readable_secrets(tmp_path: Path) -> None:
    path = write_fleet(tmp_path)
    fleet = load_fleet(path)
    files = lab.init_lab(fleet)
    loose = [files.users_file, files.certs["alice"][1], files.configs["alice"], files.ca_key]
    for p in loose:
        p.chmod(0o644)
    files.router_key.chmod(0o640)
    proc = nxtfleet("up", "--once", "--no-record", str(path))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "Traceback" not in err, out + err
    shown = sorted([*loose, files.router_key])
    assert all(f"{p} (06" in err for p in shown) and "may be read by group or others" in err
    assert f"chmod 600 {' '.join(map(str, sorted(shown, key=lab.secret_files(files.dir).index)))}" \
        in err, err
    assert "waiting for" not in out  # nothing started
    init = nxtfleet("lab", "init", str(path))
    out, err = init.communicate(timeout=60)
    assert init.returncode == 0, out + err
    assert "restored mode 0600 on" in out and "users.txt" in out and "keys/alice.key" in out
    assert all(mode(p) == 0o600 for p in shown), {str(p): oct(mode(p)) for p in shown}
    assert lab.loose_secrets(files.dir) == []
    assert lab.init_lab(fleet).restored == []  # nothing to restore now


def test_lab_check_and_supervisor_argv(tmp_path: Path) -> None:
    path = write_fleet(tmp_path)
    fleet = load_fleet(path)
    with pytest.raises(lab.LabError, match=r"there is no lab in .*nxtfleet lab init"):
        Supervisor(fleet).open_router()
    lab.init_lab(fleet)
    assert lab.check_lab(fleet) == []
    argv = Supervisor(fleet).children["arm"].argv
    assert argv[argv.index("-c") + 1] == str(tmp_path / "lab" / "bridge-arm.json5")
    assert "-e" not in argv and "-m" not in argv[3:]  # [python, -m, nxtfleet, …]
    # a user added since: the router's ACL is stale
    path.write_text(path.read_text().replace("    visitor:", "    bob: {bricks: [base]}\n"
                                             "    visitor:"))
    changed = load_fleet(path)
    with pytest.raises(lab.LabError, match=r"no .*user-bob\.json5"):
        lab.require_lab(changed)
    with pytest.raises(lab.LabError, match=r"ACL in router\.json5"):  # what `up` checks
        Supervisor(changed).open_router()
    with pytest.raises(KeyError, match="unknown principal 'carol'"):
        lab.config_for(fleet, "carol")


def test_acl_rules_name_the_verbatim_subtrees(tmp_path: Path) -> None:
    fleet = load_fleet(write_fleet(tmp_path))
    rules = acl.acl_rules(fleet)
    own = rules["bridge-arm"][0]
    assert own["key_exprs"] == ["nxt/arm/**", "nxt/arm/@cmd/**", "nxt/arm/@alive/**"]
    assert own["flows"] == ["ingress", "egress"]
    alice = {r["id"]: r for r in rules["alice"]}
    assert "put" not in alice["alice"]["messages"]  # receives state, publishes nothing
    assert alice["alice-receive"]["flows"] == ["egress"]
    assert alice["alice-commander"]["key_exprs"] == ["nxtfleet/commander/alice/**"]
    assert not any(m == "query" for r in rules["visitor"] for m in r["messages"])
    subjects = {s["id"]: s for s in acl.access_control(fleet)["subjects"]}
    assert subjects["alice"] == {"id": "alice", "usernames": ["alice"],
                                 "cert_common_names": ["alice"]}


# --- the router with real sessions ---------------------------------------------------------


def test_no_or_wrong_password_is_refused(running: Lab) -> None:
    alice = running.config("alice")

    def no_auth(d: dict) -> None:
        del d["transport"]["auth"]

    def wrong(d: dict) -> None:
        d["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"

    def other_user(d: dict) -> None:  # alice's password under another name
        d["transport"]["auth"]["usrpwd"]["user"] = "orchestrator"

    for change in (no_auth, wrong, other_user):
        with pytest.raises(zenoh.ZError):
            open_as(alice, change)


def test_a_certificate_from_another_ca_is_refused(running: Lab, tmp_path: Path) -> None:
    ca, ca_key = pki.make_ca("elsewhere")
    cert, key = pki.issue(ca, ca_key, "alice", "elsewhere")
    (tmp_path / "a.pem").write_bytes(pki.cert_pem(cert))
    (tmp_path / "a.key").write_bytes(pki.key_pem(key))
    (tmp_path / "ca.pem").write_bytes(pki.cert_pem(ca))

    def foreign_cert(d: dict) -> None:
        d["transport"]["link"]["tls"] |= {"connect_certificate": str(tmp_path / "a.pem"),
                                          "connect_private_key": str(tmp_path / "a.key")}

    def no_cert(d: dict) -> None:
        for k in ("connect_certificate", "connect_private_key", "enable_mtls"):
            del d["transport"]["link"]["tls"][k]

    def foreign_router(d: dict) -> None:  # the client does not trust the router
        d["transport"]["link"]["tls"]["root_ca_certificate"] = str(tmp_path / "ca.pem")

    def plain_tcp(d: dict) -> None:
        d["connect"]["endpoints"] = [e.replace("tls/", "tcp/") for e in
                                     d["connect"]["endpoints"]]

    for change in (foreign_cert, no_cert, foreign_router, plain_tcp):
        with pytest.raises(zenoh.ZError):
            open_as(running.config("alice"), change)


def test_certificate_and_password_must_be_the_same_principal(running: Lab) -> None:
    """alice's certificate with the orchestrator's password: connected, allowed nothing."""
    password = lab.read_passwords(running.files.users_file)["orchestrator"]

    def as_orchestrator(d: dict) -> None:
        d["transport"]["auth"]["usrpwd"] = {"user": "orchestrator", "password": password}

    with open_as(running.config("alice"), as_orchestrator) as s:
        assert replies(s, "nxt/arm/@cmd/get_battery_level") == []
        assert collect(s, "nxt/**", 0.5) == []


def test_student_commands_only_its_brick(running: Lab) -> None:
    with open_as(running.config("alice")) as s:
        [(ok, key, payload)] = replies(s, "nxt/arm/@cmd/get_battery_level", {}, timeout=5)
        assert ok and key == "nxt/arm/@cmd/get_battery_level" and json.loads(payload)["voltage"]
        assert replies(s, "nxt/arm/info", timeout=5)[0][0]
        assert replies(s, "nxt/base/@cmd/get_battery_level", {}) == []
        assert replies(s, "nxt/base/@cmd/play_tone", {"frequency": 440, "duration": 10}) == []
        assert replies(s, "nxt/base/info") == []
        assert replies(s, "nxt/*/@cmd/sync", {"t_start_ns": time.time_ns() + 10**9,
                                              "commands": []}) == []  # no fan-out for users
        seen = {k for k, _ in collect(s, "nxt/**", 0.6)}
        assert "nxt/arm/state/battery" in seen and not any(k.startswith("nxt/base/")
                                                           for k in seen), seen
        tokens = {str(r.ok.key_expr) for r in s.liveliness().get("nxt/*/@alive/*", timeout=1)
                  if r.ok}
        assert tokens == {"nxt/arm/@alive/bridge", "nxt/arm/@alive/brick"}
        s.put("nxt/arm/state/battery", "forged")  # dropped: a user publishes nothing
        s.put("nxtfleet/event/move", "forged")


def test_student_fleet_commander_token_is_honoured(running: Lab) -> None:
    """Fleet.connect as alice names its commander alice-…; the bridge's dead-man sees it
    and stops alice's motor when alice goes."""
    orch = running.orchestrator
    with Fleet.connect(running.path, name="cli", principal="alice", timeout=5) as fleet:
        assert fleet.commander.startswith("nxtfleet/commander/alice/cli-")
        assert fleet.wait_alive(["arm"], timeout=10) == set()
        assert set(fleet.roster()) == {"arm"}  # base is invisible to alice
        fleet["arm"].motor("shoulder").run(50, tacho_limit=100000)
        wait_for(lambda: json.loads(replies(orch, "nxt/arm/@cmd/get_output_state",
                                            {"port": "A"}, 5)[0][2])["power"] == 50)
    state = wait_for(lambda: (lambda st: st if st["power"] == 0 else None)(
        json.loads(replies(orch, "nxt/arm/@cmd/get_output_state", {"port": "A"}, 5)[0][2])))
    assert state["mode"] & 0x02  # BRAKE: the bridge's dead-man stopped it
    # the same with the config file named instead (the principal is the file's user)
    with Fleet.connect(running.fleet, config_file=running.config("alice"), timeout=5) as f:
        assert f.commander.startswith("nxtfleet/commander/alice/client-")
        f["arm"].motor("A").run(30, tacho_limit=10)


def test_bridge_cannot_publish_for_another_brick(running: Lab) -> None:
    got: queue.SimpleQueue[str] = queue.SimpleQueue()
    orch = running.orchestrator
    subs = [orch.declare_subscriber(k, lambda s: got.put(str(s.key_expr))
                                    if s.payload.to_string().startswith("forged") else None)
            for k in ("nxt/**", "nxtfleet/**")]
    try:
        with open_as(running.config("bridge-arm")) as arm, \
                open_as(running.config("visitor")) as visitor, \
                open_as(running.config("alice")) as alice:
            time.sleep(0.3)  # the subscribers reach the router
            arm.put("nxt/base/state/battery", "forged by bridge-arm")
            arm.put("nxtfleet/event/move", "forged by bridge-arm")
            visitor.put("nxt/arm/state/battery", "forged by visitor")
            alice.put("nxt/arm/state/battery", "forged by alice")
            arm.put("nxt/arm/state/battery", "forged by bridge-arm on its own key")
            assert wait_for(lambda: not got.empty(), timeout=5)
            time.sleep(0.3)
            keys = []
            while not got.empty():
                keys.append(got.get())
            assert keys == ["nxt/arm/state/battery"]
            # nor serve another brick's commands
            fake = arm.declare_queryable("nxt/base/@cmd/get_firmware_version",
                                         lambda q: q.reply(q.key_expr, "forged"))
            time.sleep(0.3)
            answers = [p for _, _, p in replies(orch, "nxt/base/@cmd/get_firmware_version",
                                                {}, 5)]
            fake.undeclare()
            assert "forged" not in answers and len(answers) == 1
            # nor say another brick is alive
            token = arm.liveliness().declare_token("nxt/base/@alive/forged")
            time.sleep(0.3)
            tokens = {str(r.ok.key_expr) for r in
                      orch.liveliness().get("nxt/*/@alive/*", timeout=1) if r.ok}
            token.undeclare()
            assert tokens == {f"nxt/{b}/@alive/{w}" for b in ("arm", "base")
                              for w in ("bridge", "brick")}
    finally:
        for sub in subs:
            sub.undeclare()


def test_a_second_bridge_for_a_brick_is_refused_through_the_acl(running: Lab) -> None:
    """The bridge's duplicate check (a liveliness get on its own @alive/bridge) works
    under the ACL."""
    proc = nxtfleet("bridge", "--brick", "arm", "--link", "sim:arm2", "-c",
                    str(running.config("bridge-arm")))
    out, err = proc.communicate(timeout=30)
    assert proc.returncode != 0 and "another bridge already serves brick 'arm'" in err, \
        out + err


def test_observer_subscribes_only(running: Lab) -> None:
    with open_as(running.config("visitor")) as s:
        seen = {k for k, _ in collect(s, "nxt/*/state/battery", 0.6)}
        assert seen == {"nxt/arm/state/battery", "nxt/base/state/battery"}
        tokens = {str(r.ok.key_expr) for r in s.liveliness().get("nxt/*/@alive/*", timeout=1)
                  if r.ok}
        assert len(tokens) == 4
        assert replies(s, "nxt/arm/@cmd/get_battery_level", {}) == []
        assert replies(s, "nxt/arm/info") == []


def test_orchestrator_moves_the_fleet(running: Lab) -> None:
    """The synchronized start fans out as one query on nxt/*/@cmd/sync."""
    with Fleet.connect(running.path, name="test", timeout=5) as fleet:
        assert fleet.wait_alive(timeout=10) == set()
        result = fleet.move(["arm.shoulder=90@80", "base.left=-90@80"])
        assert result.ok, result


@pytest.mark.parametrize("security", ["  tls: false\n" + USERS, "  mutual: false\n" + USERS],
                         ids=["usrpwd-only", "tls-without-client-certs"])
def test_lab_without_tls_or_client_certificates(tmp_path: Path, security: str) -> None:
    fleet = load_fleet(write_fleet(tmp_path, security))
    files = lab.init_lab(fleet)
    tls = fleet.security is not None and fleet.security.tls
    assert files.endpoints[0].startswith("tls/" if tls else "tcp/")
    assert not any(p.exists() for p, _ in files.certs.values())
    with zenoh.open(zenoh.Config.from_file(str(files.configs[lab.ROUTER]))), \
            open_as(files.configs["bridge-arm"]) as bridge, \
            open_as(files.configs["alice"]) as alice:
        q = bridge.declare_queryable("nxt/arm/@cmd/keep_alive",
                                     lambda q: q.reply(q.key_expr, '{"sleep_time_limit": 1}'))
        other = bridge.declare_queryable("nxt/base/@cmd/keep_alive",
                                         lambda q: q.reply(q.key_expr, "forged"))
        time.sleep(0.3)
        assert [p for _, _, p in replies(alice, "nxt/arm/@cmd/keep_alive", timeout=5)] == \
            ['{"sleep_time_limit": 1}']
        assert replies(alice, "nxt/base/@cmd/keep_alive") == []
        q.undeclare()
        other.undeclare()
        with pytest.raises(zenoh.ZError):
            open_as(files.configs["alice"],
                    lambda d: d["transport"]["auth"]["usrpwd"].update(password="wrong"))


# --- nxtfleet up ---------------------------------------------------------------------------


def test_up_once_on_a_secured_fleet(tmp_path: Path) -> None:
    path = write_fleet(tmp_path)
    proc = nxtfleet("up", "--once", "--no-record", str(path))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and "nxtfleet lab init" in err, out + err
    init = nxtfleet("lab", "init", str(path))
    out, err = init.communicate(timeout=60)
    assert init.returncode == 0 and "users.txt" in out and "router.json5" in out, out + err
    proc = nxtfleet("up", "--once", "--no-record", str(path))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, out + err
    assert "3 of 3 steps succeeded" in out and "got 'hello'" in out, out
    assert "Traceback" not in err


def test_lab_init_command_table(tmp_path: Path) -> None:
    path = write_fleet(tmp_path, security="  dir: secrets\n" + USERS)
    proc = nxtfleet("lab", "init", str(path), "--host", "lab-pc.local")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert str(tmp_path / "secrets") in out and "user-alice.json5" in out
    assert "passwords are in" in out and "written" in out
    proc = nxtfleet("lab", "init", str(path), "--host", "lab-pc.local")
    out, _ = proc.communicate(timeout=60)
    assert " written" not in out and out.count(" kept") == 15, out  # nothing changed


def test_a_secured_lab_host_runs_its_bridges_over_tls(tmp_path: Path) -> None:
    path = write_fleet(tmp_path)
    path.write_text(path.read_text().replace('link: "sim:base",',
                                             'link: "sim:base", host: lab1,'))
    init = nxtfleet("lab", "init", str(path))
    assert init.communicate(timeout=60) and init.returncode == 0
    host = nxtfleet("up", str(path), "--host", "lab1", cwd=tmp_path)
    try:
        # base's bridge connects to the orchestrator's TLS router with its own key
        proc = nxtfleet("up", "--once", "--no-record", str(path), cwd=tmp_path)
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, out + err
        assert "3 of 3 steps succeeded" in out and "got 'hello'" in out, out
    finally:
        host.terminate()
        out, err = host.communicate(timeout=30)
    assert host.returncode == 0, out + err
    assert "connecting over TLS" in out
