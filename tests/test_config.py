"""The fleet file loader: the default fleet.yaml, and the exact message of each mistake."""

from __future__ import annotations

import socket
import textwrap
from pathlib import Path

import pytest
from helpers import TWO_BRICKS, free_port

from nxtfleet.bridge.service.budget import SHARE
from nxtfleet.orchestrator.config import (
    BrickSpec,
    FleetConfig,
    FleetFileError,
    Move,
    MoveTarget,
    Rates,
    Relay,
    Send,
    SensorSpec,
    Tone,
    Wait,
    WaitMessage,
    load_choreography,
    load_fleet,
    parse_move,
    parse_move_target,
)

ROOT = Path(__file__).resolve().parent.parent

# Two bricks; the mistakes added after them count their lines from its end.
BRICKS = TWO_BRICKS


def write(tmp_path: Path, text: str, name: str = "fleet.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def error_of(tmp_path: Path, text: str) -> str:
    path = write(tmp_path, text)
    with pytest.raises(FleetFileError) as info:
        load_fleet(path)
    return str(info.value).replace(str(path), "fleet.yaml")


# --- the default fleet ---------------------------------------------------------------------


def test_default_fleet_yaml_loads() -> None:
    fleet = load_fleet(ROOT / "fleet.yaml")
    assert fleet.name == "demo"
    assert [b.name for b in fleet.bricks] == ["arm", "base", "scout"]
    assert [b.link for b in fleet.bricks] == \
        ["sim:arm", "sim:base?profile=usb", "sim:scout?profile=bluetooth"]
    arm, base, scout = fleet.bricks
    assert arm.motors == {"A": "shoulder", "B": "elbow"}
    assert arm.sensors == {"S1": SensorSpec(kind="touch", role="touch"),
                           "S4": SensorSpec(kind="ultrasonic", role="ultrasonic")}
    assert base.motors == {"B": "left", "C": "right"}
    assert scout.motors == {"A": "turret"}
    assert scout.sensors == {"S4": SensorSpec(kind="ultrasonic", role="ultrasonic")}
    assert (arm.program, base.program, scout.program) == ("echo.rxe", "echo.rxe", None)
    assert arm.rates == Rates(motor=10, sensor=10, battery=0.2, link=1, drain=20, display=1)
    assert scout.rates.display == 0  # the LCD is read only where a fleet asks for it
    assert arm.role_port("elbow") == "B" and arm.role_port("ultrasonic") == "S4"
    assert fleet.brick("base") is base
    assert fleet.relays == [Relay(from_brick="arm", from_box=10, to_brick="base", to_box=0)]
    assert fleet.telemetry.record == "recordings/{fleet}-{time}.rrd"
    assert not fleet.telemetry.serve and not fleet.telemetry.spawn
    assert fleet.zenoh.mode == "peer" and fleet.zenoh.listen == ["tcp/127.0.0.1:7447"]
    assert fleet.zenoh.connect == [] and fleet.zenoh.config is None
    assert fleet.choreography == [
        Move(targets=[MoveTarget(brick="arm", port="A", degrees=360, power=75),
                      MoveTarget(brick="base", port="B", degrees=-180, power=50),
                      MoveTarget(brick="scout", port="A", degrees=90, power=40)]),
        Wait(seconds=0.2),
        Tone(brick="arm", frequency=440, duration=200),
        Send(brick="arm", inbox=0, message="hello"),
        WaitMessage(brick="base", box=10, timeout=5, equals="hello"),
        Move(targets=[MoveTarget(brick="arm", port="A", degrees=-360, power=75),
                      MoveTarget(brick="base", port="B", degrees=180, power=50)]),
    ]
    move = fleet.choreography[0]
    assert isinstance(move, Move)
    assert (move.finish, move.sync, move.timeout) == ("brake", False, 10)


def test_defaults_and_short_forms(tmp_path: Path) -> None:
    fleet = load_fleet(write(tmp_path, """\
        name: t
        zenoh:
          mode: client
          connect: tcp/10.0.0.1:7447
        bricks:
          - name: a
            link: sim
            sensors: {1: touch, 4: {kind: light, role: floor}}
            rates: {battery: 0}
        relays:
        choreography:
          - move: {a.A: +90@10, a.C: -90@10}
            finish: coast
            sync: true
            timeout: 3
            lead_ms: 80
            max_late_ms: 20
        """))
    assert fleet.zenoh.connect == ["tcp/10.0.0.1:7447"]
    assert fleet.relays == [] and fleet.telemetry.record is None
    a = fleet.bricks[0]
    assert a.motors == {} and a.sensors["S4"] == SensorSpec(kind="light", role="floor")
    assert a.sensors["S1"].role == "touch" and a.rates.battery == 0 and a.rates.motor == 10
    assert fleet.choreography == [
        Move(targets=[MoveTarget(brick="a", port="A", degrees=90, power=10),
                      MoveTarget(brick="a", port="C", degrees=-90, power=10)],
             finish="coast", sync=True, timeout=3, lead_ms=80, max_late_ms=20)]
    assert isinstance(a, BrickSpec) and isinstance(fleet, FleetConfig)


def test_a_program_file_relative_to_the_fleet_file(tmp_path: Path) -> None:
    (tmp_path / "programs").mkdir()
    (tmp_path / "programs" / "line.rxe").write_bytes(b"x")
    path = write(tmp_path, """\
        name: f
        bricks:
          - {name: a, link: sim, program: {file: programs/line.rxe}}
          - {name: b, link: sim, program: echo.rxe}
        """)
    a, b = load_fleet(path).bricks
    assert a.program.file == tmp_path / "programs" / "line.rxe"
    assert (a.program_name, b.program_name) == ("line.rxe", "echo.rxe")


def test_zenoh_config_relative_to_the_fleet_file(tmp_path: Path) -> None:
    (tmp_path / "z.json5").write_text("{}")
    fleet = load_fleet(write(tmp_path, BRICKS + "zenoh: {config: z.json5}\n"))
    assert fleet.zenoh.config == tmp_path / "z.json5"


# --- mistakes after the two bricks: one row each --------------------------------------------

AFTER = BRICKS.count("\n")  # a row's lines count from the end of BRICKS: line 1 is AFTER + 1
KNOWN = "(expected name, zenoh, bricks, relays, telemetry, choreography, security)"
KINDS = ("(expected touch, light, light_active, sound, ultrasonic, color, color_red, "
         "color_green, color_blue, color_none, raw)")
STEPS = "move, wait, tone, send, wait_message"
NEEDS_A_PATH = "; give a path inside it, or an absolute path"


def reserved(user: str) -> str:
    return (f"user name {user!r} is reserved: router, orchestrator, ca, bridge-<brick> and the "
            "fleet's name are nxtfleet's own principals and lab files; pick another")


# (what, text added after BRICKS, [(line within the added text, "FIELD: message"), ...])
MISTAKES = [
    ("unknown top-level key", "relay: []\n", [
        (1, f"relay: unknown field 'relay', did you mean 'relays'? {KNOWN}")]),
    ("missing link", "  - name: scout\n", [(1, "bricks[2].link: required field is missing")]),
    ("link scheme", "  - name: scout\n    link: usbx:scout\n", [
        (2, "bricks[2].link: unknown link scheme 'usbx' (expected sim, usb, serial, bt, tcp)")]),
    ("tcp, bt and serial links", """\
  - name: scout
    link: tcp:localhost
  - name: far
    link: bt:00:16:53
  - name: wire
    link: "serial:"
""", [(2, "bricks[2].link: 'localhost' is not HOST:PORT, e.g. tcp:127.0.0.1:2727"),
      (4, "bricks[3].link: '00:16:53' is not a Bluetooth address, e.g. bt:00:16:53:AA:BB:CC"),
      (6, "bricks[4].link: serial: needs a target, e.g. serial:/dev/rfcomm0")]),
    ("link options, per scheme", """\
  - name: scout
    link: sim:scout?profile=wifi
  - name: wire
    link: usb:wire?timout=2
""", [(2, "bricks[2].link: unknown profile 'wifi' (expected none, usb, bluetooth)"),
      (4, "bricks[3].link: unknown option 'timout', did you mean 'timeout'? (a usb: link "
          "takes timeout, backend)")]),
    ("duplicate brick", "  - name: arm\n    link: sim:other\n", [
        (1, "bricks[2].name: duplicate brick name 'arm' (bricks[0] has it)")]),
    ("brick name", "  - name: my arm\n    link: sim\n", [
        (1, "bricks[2].name: 'my arm' is not a name: use letters, digits, '_' and '-' only")]),
    ("motor port", "  - name: s\n    link: sim\n    motors: {D: turret}\n", [
        (3, "bricks[2].motors.D: unknown motor port 'D' (expected A, B, C)")]),
    ("sensor port", "  - name: s\n    link: sim\n    sensors: {S5: touch}\n", [
        (3, "bricks[2].sensors.S5: unknown sensor port 'S5' (expected S1, S2, S3, S4 or 1..4)")]),
    ("sensor kind", """\
  - name: s
    link: sim
    sensors:
      S1: tuch
      2: {kind: infrared}
""", [(4, f"bricks[2].sensors.S1.kind: unknown sensor kind 'tuch' {KINDS}"),
      (5, f"bricks[2].sensors.2.kind: unknown sensor kind 'infrared' {KINDS}")]),
    ("duplicate role", """\
  - name: s
    link: sim
    motors: {A: wheel, B: wheel}
    sensors: {S1: touch, S2: touch, S3: {kind: light, role: A}}
""", [(3, "bricks[2].motors.B: duplicate role 'wheel' (already the role of port A)"),
      (4, "bricks[2].sensors.S2: duplicate role 'touch' (already the role of port S1)"),
      (4, "bricks[2].sensors.S3: role 'A' is a port name; pick another")]),
    ("rates", """\
    rates:
      motor: -1
      sensor: fast
      drain: 500
      batery: 1
""", [(2, "bricks[1].rates.motor: must be between 0 and 200 Hz, got -1"),
      (3, "bricks[1].rates.sensor: expected a number, got 'fast'"),
      (4, "bricks[1].rates.drain: must be between 0 and 200 Hz, got 500"),
      (5, "bricks[1].rates.batery: unknown field 'batery', did you mean 'battery'? "
          "(expected motor, sensor, battery, link, drain, display, share)")]),
    ("program", "    program: a-very-long-program.rxe\n", [
        (1, "bricks[1].program: 'a-very-long-program.rxe' is not an NXT file name: up to 15 "
            "letters, digits, '_' or '-', a dot and up to 3 more, e.g. echo.rxe")]),
    ("program file", """\
    program: {file: /nonexistent/line.rxe}
  - name: c
    link: sim
    program: {file: /nonexistent/a-very-long-program.rxe}
  - name: d
    link: sim
    program: {files: line.rxe}
""", [(1, "bricks[1].program.file: no such file: /nonexistent/line.rxe"),
      (4, "bricks[2].program.file: 'a-very-long-program.rxe' is not an NXT file name: up to "
          "15 letters, digits, '_' or '-', a dot and up to 3 more, e.g. echo.rxe"),
      (7, "bricks[3].program.file: required field is missing"),
      (7, "bricks[3].program.files: unknown field 'files'")]),
    ("relays", """\
relays:
  - {from: arm/10, to: scout/0}
  - {from: arm/3, to: base/12}
  - {from: arm10, to: base/0}
  - {from: arm/11}
""", [(2, "relays[0].to: unknown brick 'scout' (declared: arm, base)"),  # though [1] is bad
      (3, "relays[1].from: box 3 is not a response box (10..19)"),
      (3, "relays[1].to: box 12 is not an inbox (0..9)"),
      (4, "relays[2].from: bad box address 'arm10': expected BRICK/BOX, e.g. arm/10"),
      (5, "relays[3].to: required field is missing")]),
    ("relay to an undeclared brick", "relays:\n  - {from: arm/10, to: scout/0}\n", [
        (2, "relays[0].to: unknown brick 'scout' (declared: arm, base)")]),
    ("duplicate relay", """\
relays:
  - {from: arm/10, to: base/0}
  - {from: arm/11, to: arm/1}
  - {from: arm/10, to: base/0}
""", [(4, "relays[2]: duplicate relay arm/10 -> base/0 (relays[0] has it)")]),
    ("move spec", """\
choreography:
  - move: {arm.A: 360x75, arm.B: 0@50, base.B: 90@120, base.C: 90}
""", [(2, "choreography[0].move['arm.A']: bad move '360x75': expected DEGREES@POWER, "
          "e.g. 360@75"),
      (2, "choreography[0].move['arm.B']: bad move '0@50': degrees must not be 0 (the sign "
          "gives the direction)"),
      (2, "choreography[0].move['base.B']: bad move '90@120': power must be between 1 and "
          "100, got 120"),
      (2, "choreography[0].move['base.C']: bad move 90: expected DEGREES@POWER, e.g. 360@75")]),
    ("move on an undeclared brick", """\
choreography:
  - wait: 1
  - move:
      arm.A: 360@75
      bsae.B: 90@50
""", [(5, "choreography[1].move['bsae.B']: unknown brick 'bsae', did you mean 'base'? "
          "(declared: arm, base)")]),
    ("move on an unknown role", """\
choreography:
  - move: {arm.wrist: 360@75, arm.touch: 10@10, base.left: 1@1, base.B: 1@1, base: 1@1}
""", [(2, "choreography[0].move['arm.wrist']: brick 'arm' has no motor 'wrist' (ports A, B, "
          "C or roles shoulder, elbow)"),
      (2, "choreography[0].move['arm.touch']: 'touch' is a sensor of brick 'arm', not a "
          "motor"),
      (2, "choreography[0].move['base.B']: 'base.B' is the same motor as 'base.left' "
          "(base.B)"),
      (2, "choreography[0].move.base: bad move target 'base': expected BRICK.PORT or "
          "BRICK.ROLE, e.g. arm.A")]),
    ("step kind", """\
choreography:
  - wait: 1
  - jump: 3
  - {move: {arm.A: 1@1}, wait: 1}
  - {move: {arm.A: 1@1}, finish: stop, timeot: 3}
""", [(3, f"choreography[1]: unknown step kind 'jump' (expected {STEPS})"),
      (4, f"choreography[2].wait: a step has exactly one of {STEPS}; this one also has "
          "'move'"),
      (5, "choreography[3].finish: unknown finish 'stop' (expected brake, coast, ramp)"),
      (5, "choreography[3].timeot: unknown field 'timeot', did you mean 'timeout'? "
          "(expected move, finish, sync, timeout, lead_ms, max_late_ms)")]),
    ("tone", """\
choreography:
  - tone: {brick: arm, frequency: 100}
  - tone: {brick: scout, frequency: 440, duration: 200}
""", [(2, "choreography[0].tone.frequency: must be between 200 and 14000 Hz, got 100"),
      (3, "choreography[1].tone.brick: unknown brick 'scout' (declared: arm, base)")]),
    ("messages and boxes", f"""\
choreography:
  - send: {{to: base/0, message: "{'x' * 59}"}}
  - send: {{to: base/10, message: hi}}
  - wait_message: {{from: base/0}}
""", [(2, "choreography[0].send.message: message is 59 bytes in UTF-8; a mailbox message "
          "holds at most 58"),
      (3, "choreography[1].send.to: box 10 is not an inbox (0..9)"),
      (4, "choreography[2].wait_message.from: box 0 is not a response box (10..19)")]),
    ("duplicate YAML key", "name: u\n", [(1, "name: duplicate key 'name' (first at line 1)")]),
    ("telemetry", """\
telemetry:
  record: "recordings/{flet}.rrd"
  serve: maybe
""", [(2, "telemetry.record: unknown placeholder {flet} in 'recordings/{flet}.rrd' (expected "
          "{fleet}, {time})"),
      (3, "telemetry.serve: expected true or false, got 'maybe'")]),
    ("rotation and filters", """\
telemetry:
  rotate: {keep: 3}
  filter:
    include: [bricks/arm/**, "bricks//x"]
    exclude: [power/*]
""", [(2, "telemetry.rotate: rotate needs max_mib, max_seconds or both"),
      (4, "telemetry.filter.include[1]: 'bricks//x' is not an entity path pattern: parts "
          "separated by one '/', e.g. bricks/arm/** or bricks/*/power/*"),
      (5, "telemetry.filter.exclude[0]: 'power/*' matches no entity: paths start with bricks/ "
          "or fleet/, e.g. bricks/arm/**")]),
    ("rotation limits", "telemetry:\n  rotate: {max_mib: 0, max_seconds: 60, keep: 0}\n", [
        (2, "telemetry.rotate.max_mib: must be more than 0, got 0"),
        (2, "telemetry.rotate.keep: must be between 1 and 9999, got 0")]),
    *[(f"record {record}", f"telemetry: {{record: {record!r}}}\n",
       [(1, f"telemetry.record: {message}")]) for record, message in [
        ("r/{fleet:>99999999}.rrd", "placeholder {fleet:>99999999} in "
                                    "'r/{fleet:>99999999}.rrd' has a format; write {fleet} "
                                    "as it is"),
        ("{time!r}.rrd", "placeholder {time!r} in '{time!r}.rrd' has a format; write {time} "
                         "as it is"),
        ("{fleet.__class__}.rrd", "unknown placeholder {fleet.__class__} in "
                                  "'{fleet.__class__}.rrd' (expected {fleet}, {time})"),
        ("{fleet[0]}.rrd", "unknown placeholder {fleet[0]} in '{fleet[0]}.rrd' (expected "
                           "{fleet}, {time})"),
        ("../../etc/{fleet}.rrd", "'../../etc/{fleet}.rrd' climbs out of the fleet file's "
                                  f"directory with '..'{NEEDS_A_PATH}"),
        ("rec/../../x.rrd", "'rec/../../x.rrd' climbs out of the fleet file's directory with "
                            f"'..'{NEEDS_A_PATH}")]],
    ("mutual without tls", "security:\n  tls: false\n  mutual: true\n", [
        (3, "security.mutual: mutual (client certificates) needs tls: true")]),
    ("user of an undeclared brick", "security:\n  users:\n    alice: {bricks: [arm, bsae]}\n", [
        (3, "security.users.alice.bricks[1]: unknown brick 'bsae', did you mean 'base'? "
            "(declared: arm, base)")]),
    ("users", """\
security:
  users:
    bob: {}
    carol: {bricks: [arm], observe: true}
    orchestrator: {observe: true}
    bridge-arm: {observe: true}
    "two words": {observe: true}
  dirr: x
""", [(3, "security.users.bob: a user needs bricks (e.g. {bricks: [arm]}) or observe: true"),
      (4, "security.users.carol.observe: a user either commands bricks or observes, not "
          "both: drop bricks or observe"),
      (5, f"security.users.orchestrator: {reserved('orchestrator')}"),
      (6, f"security.users.bridge-arm: {reserved('bridge-arm')}"),
      (7, "security.users['two words']: 'two words' is not a user name: use letters, "
          "digits, '_' and '-' only"),
      (8, "security.dirr: unknown field 'dirr', did you mean 'dir'? (expected dir, tls, "
          "mutual, users)")]),
    ("security not a mapping", "security: true\n", [
        (1, "security: expected a mapping, got true")]),
    # a user named like a principal or a lab file would overwrite it (router.json5,
    # keys/ca.*) or share its commander tokens (the fleet's name): refused, without case
    ("reserved user names", """\
security:
  users:
    router: {observe: true}
    CA: {observe: true}
    T: {bricks: [arm]}
    Bridge-x: {observe: true}
    t-2: {bricks: [arm]}
""", [(3, f"security.users.router: {reserved('router')}"),
      (4, f"security.users.CA: {reserved('CA')}"),
      (5, f"security.users.T: {reserved('T')}"),  # fleet t
      (6, f"security.users.Bridge-x: {reserved('Bridge-x')}")]),
    ("writer field and an observer's destructive", """\
relays:
  - {from: arm/10, to: base/0, writers: [carol, bob, alice]}
  - {from: arm/11, to: base/1, writer: [alice]}
security:
  users:
    alice: {bricks: [arm]}
    bob: {bricks: [base]}
    eve: {observe: true, destructive: true}
""", [(3, "relays[1].writer: unknown field 'writer' (expected from, to, writers)"),
      (8, "security.users.eve.destructive: destructive commands go to a user's own bricks: "
          "give it bricks")]),
    ("writers", """\
relays:
  - {from: arm/10, to: base/0, writers: [carol, bob, alice]}
security:
  users:
    alice: {bricks: [arm]}
    bob: {bricks: [base]}
""", [(2, "relays[0].writers[0]: unknown user 'carol' (security.users: alice, bob)"),
      (2, "relays[0].writers[1]: 'bob' does not command 'arm', so it writes nothing there "
          "(security.users.bob.bricks)")]),
    ("writers without security", "relays: [{from: arm/10, to: base/0, writers: alice}]\n", [
        (1, "relays[0].writers[0]: writers are users of the lab's ACL: the fleet has no "
            "security section")]),
]


def after_bricks(errors: list[tuple[int, str]]) -> str:
    return "\n".join(f"fleet.yaml:{AFTER + line}: {message}" for line, message in errors)


@pytest.mark.parametrize(("added", "errors"), [m[1:] for m in MISTAKES],
                         ids=[m[0] for m in MISTAKES])
def test_a_mistake_after_the_bricks(tmp_path: Path, added: str,
                                    errors: list[tuple[int, str]]) -> None:
    assert error_of(tmp_path, BRICKS + added) == after_bricks(errors)


def test_zenoh_mistakes(tmp_path: Path) -> None:
    """The Zenoh config file is named relative to the fleet file."""
    assert error_of(tmp_path, BRICKS + """\
zenoh:
  mode: router
  listen: tcp:127.0.0.1:7447
  config: zenoh.json5
""") == after_bricks([
        (2, "zenoh.mode: unknown Zenoh mode 'router' (expected peer, client)"),
        (3, "zenoh.listen[0]: 'tcp:127.0.0.1:7447' is not a Zenoh endpoint PROTOCOL/ADDRESS, "
            "e.g. tcp/127.0.0.1:7447"),
        (4, f"zenoh.config: no such file: {tmp_path / 'zenoh.json5'}")])


def test_security_excludes_a_zenoh_config_file(tmp_path: Path) -> None:
    (tmp_path / "z.json5").write_text("{}")
    assert error_of(tmp_path, BRICKS + "zenoh: {config: z.json5}\nsecurity: {}\n") == \
        after_bricks([(2, "security: security generates the Zenoh config files (nxtfleet lab "
                          "init); drop zenoh.config or the security section")])


# --- whole files: lines as they are -------------------------------------------------------

FILES = [
    ("unknown brick key", """\
name: t
bricks:
  - name: arm
    link: sim:arm
    moters: {A: shoulder}
""", "fleet.yaml:5: bricks[0].moters: unknown field 'moters', did you mean 'motors'? "
     "(expected name, link, motors, sensors, rates, program, host)"),
    ("YAML syntax: indentation", "name: t\nbricks:\n  - name: arm\n   link: sim\n",
     "fleet.yaml:4: invalid YAML: expected <block end>, but found '<block mapping start>' "
     "(while parsing a block collection at line 3)"),
    ("YAML syntax: flow", "name: t\nbricks: [{name: arm, link: sim}\n",
     "fleet.yaml:3: invalid YAML: expected ',' or ']', but got '<stream end>' (while parsing "
     "a flow sequence at line 2)"),
    ("empty", "# nothing yet\n",
     "fleet.yaml:1: the file is empty; a fleet needs at least a name and bricks"),
    ("not a mapping", "- arm\n- base\n", "fleet.yaml:1: expected a mapping, got a list"),
    ("bricks a mapping", "name: t\nbricks:\n  arm: {link: sim}\n",
     "fleet.yaml:2: bricks: expected a list, got a mapping"),
    ("no bricks", "name: t\nbricks: []\n",
     "fleet.yaml:2: bricks: a fleet needs at least one brick"),
    ("bricks missing", "name: t\n", "fleet.yaml:1: bricks: required field is missing"),
]


@pytest.mark.parametrize(("text", "message"), [f[1:] for f in FILES], ids=[f[0] for f in FILES])
def test_a_mistaken_file(tmp_path: Path, text: str, message: str) -> None:
    assert error_of(tmp_path, text) == message


def test_an_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(FleetFileError) as info:
        load_fleet(tmp_path / "missing.yaml")
    assert str(info.value) == f"{tmp_path / 'missing.yaml'}: cannot read: No such file or directory"


# --- hostile files: each is one line, at once, with nothing built ------------------------

LAUGHS = f"a: &a [{','.join(['lol'] * 9)}]\n" + "".join(  # "billion laughs": 9**9 lols
    f"{c}: &{c} [{','.join([f'*{p}'] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi", strict=True))


def bricks_yaml(n: int) -> str:
    return "name: big\nbricks:\n" + "".join(f"  - {{name: b{i}, link: sim}}\n"
                                              for i in range(n))


@pytest.mark.parametrize(("text", "message"), [
    (LAUGHS, "fleet.yaml:6: more than 100000 values once aliases are expanded (an alias "
             "stands for all it refers to; a fleet file needs few)"),
    ("x: &x {a: 1, b: 2}\n" + "".join(f"m{i}: &m{i} {{<<: [*{'x' if i == 0 else f'm{i-1}'}, "
                                       f"*{'x' if i == 0 else f'm{i-1}'}]}}\n"
                                       for i in range(40)),
     "fleet.yaml:14: more than 100000 values once aliases are expanded (an alias stands for "
     "all it refers to; a fleet file needs few)"),
    ("name: t\nbricks: " + "[" * 5000 + "\n", "fleet.yaml:2: nested more than 32 levels deep"),
    ("name: t\nbricks:\n  - {name: arm,\x00 link: sim}\n",
     "fleet.yaml:3: invalid YAML: unacceptable character #x0000: special characters are not "
     "allowed"),
    (bricks_yaml(300), "fleet.yaml:259: more than 256 bricks (a fleet has at most 256; split "
                       "it into several fleets)"),
    (bricks_yaml(20_000), "fleet.yaml:9080: the file is larger than 256 KiB, the most a fleet "
                          "file may be"),
], ids=["billion-laughs", "merge-key-bomb", "5000-brackets", "nul-byte", "300-bricks",
        "20000-bricks"])
def test_hostile_fleet_files(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "fleet.yaml"
    path.write_bytes(text.encode())
    with pytest.raises(FleetFileError) as info:
        load_fleet(path)
    assert str(info.value).replace(str(path), "fleet.yaml") == message


def test_hostile_fleet_files_are_refused_by_the_cli(tmp_path: Path) -> None:
    """`nxtfleet up` and `lab init`: the one line on stderr, exit 2, nothing started."""
    from helpers import nxtfleet

    port = free_port()
    path = tmp_path / "fleet.yaml"
    assert len(LAUGHS) < 400
    path.write_text(f"zenoh: {{listen: [tcp/127.0.0.1:{port}]}}\n" + LAUGHS)
    for command in (["up", str(path)], ["up", "--once", str(path)], ["lab", "init", str(path)],
                    ["status", "--fleet", str(path)]):
        proc = nxtfleet(*command, cwd=tmp_path)
        out, err = proc.communicate(timeout=60)
        assert (proc.returncode, out) == (2, ""), (command, out, err)
        prog = f"nxtfleet {command[0]}"
        assert err == f"{prog}: {path}:7: more than 100000 values once aliases are " \
                      "expanded (an alias stands for all it refers to; a fleet file needs " \
                      "few)\n", err
        assert not (tmp_path / "lab").exists()
    with socket.socket() as s:  # no router was started on the fleet's port
        s.bind(("127.0.0.1", port))


def test_a_special_file_is_read_no_further_than_the_limit(tmp_path: Path) -> None:
    with pytest.raises(FleetFileError) as info:
        load_fleet("/dev/zero")
    assert str(info.value) == "/dev/zero:1: the file is larger than 256 KiB, the most a " \
                              "fleet file may be"


def test_brick_limit_holds_for_a_fleet_built_in_python() -> None:
    bricks = [{"name": f"b{i}", "link": "sim"} for i in range(257)]
    with pytest.raises(ValueError, match="257 bricks; a fleet has at most 256"):
        FleetConfig.model_validate({"name": "t", "bricks": bricks})
    assert len(FleetConfig.model_validate({"name": "t", "bricks": bricks[:256]}).bricks) == 256


def test_recording_path_is_relative_to_the_fleet_file(tmp_path: Path) -> None:
    from datetime import datetime

    (tmp_path / "sub").mkdir()
    when = datetime(2026, 1, 2, 3, 4, 5)
    fleet = load_fleet(write(tmp_path / "sub", BRICKS + "telemetry: {record: "
                                                        "'rec/{fleet}-{time}.rrd'}\n"))
    assert fleet.telemetry.record_path("t", when) == tmp_path / "sub/rec/t-20260102-030405.rrd"
    absolute = load_fleet(write(tmp_path, BRICKS + f"telemetry: {{record: "
                                                   f"'{tmp_path}/{{fleet}}.rrd'}}\n"))
    assert absolute.telemetry.record_path("t", when) == tmp_path / "t.rrd"
    assert load_fleet(ROOT / "fleet.yaml").telemetry.record_path("demo", when) == \
        ROOT / "recordings/demo-20260102-030405.rrd"


def test_multiple_errors_sorted_by_line(tmp_path: Path) -> None:
    assert error_of(tmp_path, """\
        name: t
        choreography:
          - move: {arm.A: 360@75, nobody.A: 1@1}
          - wait: soon
        bricks:
          - name: arm
            link: sim:arm
            motors: {A: shoulder}
            rates: {motor: "10"}
          - name: base
            link: usbx
        relays:
          - {from: arm/10, to: base/10}
        extra: 1
        """) == (
        "fleet.yaml:3: choreography[0].move['nobody.A']: unknown brick 'nobody' "
        "(declared: arm, base)\n"
        "fleet.yaml:4: choreography[1].wait: expected a number, got 'soon'\n"
        "fleet.yaml:9: bricks[0].rates.motor: expected a number, got '10'\n"
        "fleet.yaml:11: bricks[1].link: unknown link scheme 'usbx' "
        "(expected sim, usb, serial, bt, tcp)\n"
        "fleet.yaml:13: relays[0].to: box 10 is not an inbox (0..9)\n"
        "fleet.yaml:14: extra: unknown field 'extra' "
        "(expected name, zenoh, bricks, relays, telemetry, choreography, security)")
    with pytest.raises(FleetFileError) as info:
        load_fleet(tmp_path / "fleet.yaml")
    assert [e.line for e in info.value.errors] == [3, 4, 9, 11, 13, 14]
    assert isinstance(info.value, ValueError)


# --- references across items ---------------------------------------------------------------


def test_a_broken_brick_hides_nothing_of_the_others(tmp_path: Path) -> None:
    """Each brick is read on its own: arm's roles and base's name still count."""
    assert error_of(tmp_path, BRICKS.replace("link: sim:base", "link: usbx") + """\
relays: [{from: arm/10, to: scout/0}]
choreography:
  - move: {arm.wrist: 1@1, base.left: 1@1}
""") == after_bricks([
        (-1, "bricks[1].link: unknown link scheme 'usbx' (expected sim, usb, serial, bt, tcp)"),
        (1, "relays[0].to: unknown brick 'scout' (declared: arm, base)"),
        (3, "choreography[0].move['arm.wrist']: brick 'arm' has no motor 'wrist' (ports A, B, "
            "C or roles shoulder, elbow)")])


def test_unreadable_bricks_add_no_noise(tmp_path: Path) -> None:
    """Without a list of bricks nothing can be checked against them: one error, not ten."""
    assert error_of(tmp_path, """\
name: t
bricks: {arm: {link: sim}}
relays: [{from: arm/10, to: base/0}]
choreography:
  - move: {arm.shoulder: 1@1}
  - tone: {brick: base, frequency: 440}
security: {users: {alice: {bricks: [arm]}}}
choreography: null
""") == ("fleet.yaml:2: bricks: expected a list, got a mapping\n"
         "fleet.yaml:8: choreography: duplicate key 'choreography' (first at line 4)")
    assert load_fleet(write(tmp_path, BRICKS + "choreography: null\n")).choreography == []


def test_a_fleet_built_in_python_is_checked_alike() -> None:
    bricks = [{"name": "arm", "link": "sim", "motors": {"A": "shoulder"}}]
    with pytest.raises(ValueError, match=r"unknown brick 'base' \(declared: arm\)"):
        FleetConfig.model_validate({"name": "t", "bricks": bricks,
                                    "choreography": [Tone(brick="base", frequency=440)]})
    fleet = FleetConfig.model_validate({"name": "t", "bricks": bricks, "choreography": [
        {"move": {"arm.shoulder": "90@50"}}, Wait(seconds=1)]})
    assert fleet.choreography == [
        Move(targets=[MoveTarget(brick="arm", port="A", degrees=90, power=50)]), Wait(seconds=1)]


# --- choreography files ------------------------------------------------------------------


def test_load_choreography_both_forms(tmp_path: Path) -> None:
    fleet = load_fleet(write(tmp_path, BRICKS))
    listed = write(tmp_path, "- move: {arm.elbow: 90@30}\n- wait: 1\n", "a.yaml")
    mapped = write(tmp_path, "steps:\n  - move: {arm.elbow: 90@30}\n  - wait: 1\n", "b.yaml")
    expected = [Move(targets=[MoveTarget(brick="arm", port="B", degrees=90, power=30)]),
                Wait(seconds=1)]
    assert load_choreography(listed, fleet) == expected
    assert load_choreography(mapped, fleet) == expected


def test_load_choreography_errors(tmp_path: Path) -> None:
    fleet = load_fleet(write(tmp_path, BRICKS))
    path = write(tmp_path, "steps:\n  - move: {arm.wrist: 90@30}\n  - tone: {brick: x}\n"
                           "loop: true\n", "c.yaml")
    with pytest.raises(FleetFileError) as info:
        load_choreography(path, fleet)
    assert str(info.value) == "\n".join([
        f"{path}:2: steps[0].move['arm.wrist']: brick 'arm' has no motor 'wrist' "
        "(ports A, B, C or roles shoulder, elbow)",
        f"{path}:3: steps[1].tone.brick: unknown brick 'x' (declared: arm, base)",
        f"{path}:3: steps[1].tone.frequency: required field is missing",
        f"{path}:4: loop: unknown field 'loop' (expected steps)"])
    path = write(tmp_path, "- move: {arm.wrist: 90@30}\n- tone: {brick: x}\n", "d.yaml")
    with pytest.raises(FleetFileError) as info:
        load_choreography(path, fleet)
    assert str(info.value) == "\n".join([
        f"{path}:1: [0].move['arm.wrist']: brick 'arm' has no motor 'wrist' "
        "(ports A, B, C or roles shoulder, elbow)",
        f"{path}:2: [1].tone.brick: unknown brick 'x' (declared: arm, base)",
        f"{path}:2: [1].tone.frequency: required field is missing"])


# --- the CLI's move arguments ------------------------------------------------------------


def test_parse_move_target_good() -> None:
    fleet = load_fleet(ROOT / "fleet.yaml")
    assert parse_move_target("arm.A=360@75", fleet) == \
        Move(targets=[MoveTarget(brick="arm", port="A", degrees=360, power=75)])
    assert parse_move_target("base.left=-180@50", fleet, finish="coast").targets == \
        [MoveTarget(brick="base", port="B", degrees=-180, power=50)]
    assert parse_move_target("scout.C=+5@1", None).targets == \
        [MoveTarget(brick="scout", port="C", degrees=5, power=1)]
    move = parse_move(["arm.shoulder=360@75", "base.B=-180@50"], fleet, finish="coast",
                      timeout=3)
    assert move == Move(targets=[MoveTarget(brick="arm", port="A", degrees=360, power=75),
                                 MoveTarget(brick="base", port="B", degrees=-180, power=50)],
                        finish="coast", timeout=3)
    assert parse_move_target("arm.shoulder=360@75 base.B=-180@50", fleet, finish="coast",
                             timeout=3) == move
    assert str(move.targets[1]) == "base.B=-180@50"
    # the same Move as a fleet file gives
    assert move.targets == load_fleet(ROOT / "fleet.yaml").choreography[0].targets[:2]


@pytest.mark.parametrize(("text", "message"), [
    ("arm.A", "'arm.A': expected BRICK.PORT=DEGREES@POWER, e.g. arm.A=360@75"),
    ("arm.A=360", "'arm.A=360': bad move '360': expected DEGREES@POWER, e.g. 360@75"),
    ("arm.A=0@75", "'arm.A=0@75': bad move '0@75': degrees must not be 0 (the sign gives "
                   "the direction)"),
    ("arm.A=10@0", "'arm.A=10@0': bad move '10@0': power must be between 1 and 100, got 0"),
    ("arm.wrist=10@10", "'arm.wrist=10@10': brick 'arm' has no motor 'wrist' "
                        "(ports A, B, C or roles shoulder, elbow)"),
    ("arn.A=10@10", "'arn.A=10@10': unknown brick 'arn', did you mean 'arm'? "
                    "(declared: arm, base, scout)"),
    ("arm=10@10", "'arm=10@10': bad move target 'arm': expected BRICK.PORT or BRICK.ROLE, "
                  "e.g. arm.A"),
])
def test_parse_move_target_bad(text: str, message: str) -> None:
    fleet = load_fleet(ROOT / "fleet.yaml")
    with pytest.raises(ValueError) as info:
        parse_move_target(text, fleet)
    assert str(info.value) == message


def test_parse_move_bad() -> None:
    fleet = load_fleet(ROOT / "fleet.yaml")
    with pytest.raises(ValueError, match=r"^a move needs at least one motor"):
        parse_move_target("", fleet)
    with pytest.raises(ValueError, match=r"^'arm.shoulder=1@1': motor 'shoulder': a role "
                                         r"needs the fleet file; use a port A, B or C$"):
        parse_move_target("arm.shoulder=1@1", None)
    with pytest.raises(ValueError, match=r"^finish: unknown finish 'stop'"):
        parse_move_target("arm.A=1@1", fleet, finish="stop")
    with pytest.raises(ValueError, match=r"^motor arm\.A appears twice in the move$"):
        parse_move(["arm.A=1@1", "arm.shoulder=2@2"], fleet)
    with pytest.raises(ValueError, match=r"^sync: sync needs exactly two motors"):
        parse_move(["arm.A=1@1"], fleet, sync=True)
    with pytest.raises(ValueError, match=r"^timeout: must be more than 0, got 0$"):
        parse_move(["arm.A=1@1"], fleet, timeout=0)
    with pytest.raises(ValueError, match=r"^max_late_ms: must be between 0 and 1000 ms, "
                                         r"got 2000$"):
        parse_move(["arm.A=1@1"], fleet, max_late_ms=2000)
    with pytest.raises(ValueError, match=r"^lead_ms: must be between 0 and 1000 ms"):
        parse_move(["arm.A=1@1"], fleet, lead_ms=-5)


# --- security ---------------------------------------------------------------------------------


def test_security_defaults_and_users(tmp_path: Path) -> None:
    fleet = load_fleet(write(tmp_path, BRICKS + """\
security:
  users:
    alice: {bricks: [arm]}
    bob: {bricks: base}
    visitor: {observe: true}
"""))
    s = fleet.security
    assert s is not None and s.dir == tmp_path / "lab" and s.tls and s.mutual and s.mtls
    assert s.users["alice"].bricks == ["arm"] and s.users["bob"].bricks == ["base"]
    assert s.users["visitor"].observe and s.users["visitor"].bricks == []
    assert load_fleet(write(tmp_path, BRICKS)).security is None
    assert load_fleet(write(tmp_path, BRICKS + "security:\n")).security is None
    other = load_fleet(write(tmp_path, BRICKS + "security: {dir: /srv/lab, mutual: false}\n"))
    assert other.security is not None and other.security.dir == Path("/srv/lab")
    assert other.security.tls and not other.security.mtls
    plain = load_fleet(write(tmp_path, BRICKS + "security: {tls: false}\n")).security
    assert plain is not None and not plain.tls and not plain.mtls  # mutual: default, unused


def test_destructive_users_and_relay_writers(tmp_path: Path) -> None:
    fleet = load_fleet(write(tmp_path, BRICKS + """\
relays:
  - {from: arm/10, to: base/0, writers: [alice]}
  - {from: base/10, to: arm/1}
security:
  users:
    alice: {bricks: [arm], destructive: true}
    bob: {bricks: [arm, base]}
"""))
    assert fleet.relays[0].writers == ["alice"] and fleet.relays[1].writers == []
    assert fleet.security is not None and fleet.security.users["alice"].destructive
    assert not fleet.security.users["bob"].destructive


@pytest.mark.parametrize(("field", "value", "flag", "given", "default", "bad", "match"), [
    ("share", 0.3, "--telemetry-share", "0.3", str(SHARE), 2,
     r"rates\.share: must be between 0\.05 and 1"),
    ("display", 2, "--display-rate", "2.0", "0.0", -1, "display"),  # off unless asked
])
def test_a_fleet_file_sets_a_rate_per_brick(tmp_path: Path, field: str, value: float,
                                            flag: str, given: str, default: str,
                                            bad: float, match: str) -> None:
    """A brick's ``rates:`` reaches its bridge's command line; the other brick keeps the
    default; an out-of-range value is a fleet-file error naming the field."""
    from nxtfleet.orchestrator.supervisor import bridge_argv

    path = tmp_path / "fleet.yaml"
    path.write_text(f"name: f\nbricks:\n  - {{name: a, link: sim:a, rates: {{{field}: {value}}}}}\n"
                    "  - {name: b, link: sim:b}\n")
    a, b = load_fleet(path).bricks
    argv_a, argv_b = bridge_argv(a, [], None), bridge_argv(b, [], None)
    assert argv_a[argv_a.index(flag) + 1] == given
    assert argv_b[argv_b.index(flag) + 1] == default
    path.write_text(f"name: f\nbricks:\n  - {{name: a, link: sim:a, rates: {{{field}: {bad}}}}}\n")
    with pytest.raises(FleetFileError, match=match):
        load_fleet(path)
