"""Users' own programs on a simulated fleet: files preloaded with ``sim:NAME?program=``
or uploaded by ``nxtfleet up`` from ``program: {file: …}``, started by it, talking
through relays, their screens in the recording.

The worked example is programs/examples: master.nxc and slave.nxc, compiled by nbc and
committed as .rxe, and the fleet files beside them: fleet.yaml (preloaded; the README's
"Real programs on a simulated fleet") and deploy.yaml (deployed; "Putting programs on
bricks").
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from helpers import ROOT, free_port, nxtfleet
from test_recorder import lcd, read

from nxtfleet.bridge.sim.vm import nbc
from nxtfleet.orchestrator.config import FleetFileError, load_fleet

pytestmark = pytest.mark.long  # tens of seconds: handed out first (tests/conftest.py)

EXAMPLES = ROOT / "programs" / "examples"


@pytest.mark.skipif(nbc.find() is None, reason=nbc.MISSING)
def test_the_committed_example_programs_are_what_nbc_makes() -> None:
    assert sorted(p.name for p in EXAMPLES.glob("*.nxc")) == ["master.nxc", "slave.nxc"]
    assert nbc.stale(EXAMPLES) == []


@pytest.mark.parametrize("example", ["fleet.yaml", "deploy.yaml"])
def test_the_master_slave_example_runs_preloaded_or_deployed(tmp_path: Path,
                                                             example: str) -> None:
    """up starts each brick's program (preloaded by ``?program=``, or uploaded by up from
    ``program: {file: …}``); "go" reaches the master, three orders the slave and three
    answers the master through the relays; the master says "done". The slave's motor
    turned, and both screens are in the recording as they drew them."""
    data = yaml.safe_load((EXAMPLES / example).read_text())
    data["zenoh"] = {"listen": [f"tcp/127.0.0.1:{free_port()}"]}
    data["telemetry"] = {"record": str(tmp_path / "pair.rrd")}
    (tmp_path / "programs").mkdir()  # the fleet file's paths are relative to it
    for name in ("master.rxe", "slave.rxe"):
        (tmp_path / "programs" / name).write_bytes((EXAMPLES / name).read_bytes())
    for brick in data["bricks"]:
        brick["link"] = brick["link"].replace("program=", "program=programs/")
        if isinstance(brick["program"], dict):
            brick["program"]["file"] = f"programs/{brick['program']['file']}"
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    proc = nxtfleet("up", "--once", str(path), cwd=tmp_path)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, out + err
    assert "3 of 3 steps succeeded" in out and "got 'done'" in out
    for route in ("master/10 -> slave/0", "slave/10 -> master/1"):
        line = next(x for x in out.splitlines() if x.startswith(route))
        assert line.split()[3:6] == ["3", "3", "0"], line  # received, delivered, overflow
    rows = read(tmp_path / "pair.rrd")
    assert [v for _, v in rows["/bricks/master/mailbox/10"]] == ["turn 90", "turn 180",
                                                                 "turn 270"]
    answers = [v for _, v in rows["/bricks/slave/mailbox/10"]]
    assert len(answers) == 3 and all(a.startswith("at ") for a in answers)
    turned = int(answers[-1][3:])
    assert 90 + 180 + 270 <= turned <= 540 + 3 * 25  # RotateMotor's overshoot, 3 times
    assert max(v for _, v in rows["/bricks/slave/tacho/A"]) >= 540 - 25
    # the master's screen, read twice a second, last shows the end of the exchange
    final = lcd({0: "master", 2: "turn 270", 3: answers[-1], 5: "done"})
    assert rows["/bricks/master/display"][-1][1] == final
    # the slave's (over Bluetooth, read when the link has time) is always one of its states
    orders = ["turn 90", "turn 180", "turn 270"]
    states = [lcd({}), lcd({0: "slave"}), *(lcd({0: "slave", 2: o}) for o in orders),
              *(lcd({0: "slave", 2: o, 3: a}) for o, a in zip(orders, answers, strict=True))]
    # a screen is read in chunks while the program may redraw (as a host reads a real
    # brick): a frame is one state, or pieces of successive ones in address order
    seen = [shown(screen, states) for _, screen in rows["/bricks/slave/display"]]
    assert None not in seen and len(seen) >= 2, seen  # nothing else was shown
    assert seen == sorted(seen) and seen[-1] >= 5  # in order, at least one answer shown


def shown(screen: list[int], states: list[list[int]]) -> int | None:
    """The latest state a frame shows, read in the display's byte order (page by page, each
    byte a column of 8 pixels) across redraws: each byte is that of some state, the states
    never going back (state i's first bytes, then state j's, ... for i <= j <= ...); None
    if no such reading exists. Taking the earliest state that fits at each byte is as good
    as any choice: a later one only narrows what can follow."""
    def as_bytes(image: list[int]) -> list[tuple[int, ...]]:
        return [tuple(image[(8 * page + r) * 100 + col] for r in range(8))
                for page in range(8) for col in range(100)]
    frame, options = as_bytes(screen), [as_bytes(state) for state in states]
    j = 0
    for n, byte in enumerate(frame):
        j = next((i for i in range(j, len(options)) if options[i][n] == byte), -1)
        if j < 0:
            return None
    return j


@pytest.fixture
def fleet_dir(tmp_path: Path) -> Path:
    (tmp_path / "line.rxe").write_bytes((ROOT / "programs" / "idle.rxe").read_bytes())
    (tmp_path / "junk.rxe").write_bytes(b"not a program")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "LINE.RXE").write_bytes((ROOT / "programs" / "echo.rxe").read_bytes())
    return tmp_path


def fleet(directory: Path, link: str) -> Path:
    path = directory / "fleet.yaml"
    path.write_text(f"name: f\nbricks:\n  - name: a\n    link: {link}\n")
    return path


def test_program_paths_in_a_sim_link_are_relative_to_the_fleet_file(fleet_dir: Path,
                                                                    tmp_path: Path) -> None:
    (brick,) = load_fleet(fleet(fleet_dir, "sim:a?program=line.rxe&profile=usb")).bricks
    assert brick.link == f"sim:a?program={fleet_dir / 'line.rxe'}&profile=usb"


@pytest.mark.parametrize(("link", "why"), [
    ("sim:a?program=gone.rxe", "cannot read"),
    ("sim:a?program=junk.rxe", "not a program the firmware would run"),
    ("sim:a?program=line.rxe,other/LINE.RXE", "two programs named"),
    ("sim:a?program=line.rxe,", "an empty program path"),
])
def test_a_sim_link_program_that_cannot_be_preloaded_is_refused(fleet_dir: Path, link: str,
                                                                why: str) -> None:
    with pytest.raises(FleetFileError) as info:
        load_fleet(fleet(fleet_dir, link))
    message = str(info.value)
    assert why in message and "fleet.yaml" in message and "link" in message
