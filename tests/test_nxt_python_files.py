"""nxt-python, an independent client, manages the files of `nxtfleet sim` over the pty.

nxt-python (GPL-3.0) runs only as a client of a separate simulator process: its
file API (find_files, open_file, file_delete), set_brick_name and IO-map access
through its devfile backend (Bluetooth framing on the pty), and its command-line
tools nxt-push and nxt-screenshot unmodified. The simulator keeps its flash in a
--flash directory, so a restart shows what survives a power cycle.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

nxt_locator = pytest.importorskip("nxt.locator")
import nxt.error  # noqa: E402
from helpers import ROOT, SimProcess, run, start_sim  # noqa: E402

from nxtfleet.bridge.sim.vm.font import GLYPHS, WIDTH  # noqa: E402

DISPLAY = 0x000A0001  # Display.mod, its screen memory at offset 119 (c_display.iom)
PROGRAMS = ROOT / "programs"
SIZES = {n: (PROGRAMS / n).stat().st_size for n in ("echo.rxe", "idle.rxe", "report.rxe")}


class Brick:
    """A simulated brick process and how nxt-python reaches it."""

    def __init__(self, tmp: Path, name: str = "FILES") -> None:
        self.tmp, self.name = tmp, name
        self.link, self.flash = str(tmp / "rfcomm"), str(tmp / "flash")
        self.sim: SimProcess | None = None

    def start(self) -> None:
        self.sim = start_sim(self.name, "--pty", self.link, "--flash", self.flash)

    def stop(self) -> None:
        assert self.sim is not None and self.sim.stop() == 0

    @contextmanager
    def connect(self, name: str | None = None) -> Iterator[object]:
        """nxt-python on the pty; closed afterwards (one client on a pty at a time)."""
        brick = nxt_locator.find(backends=["devfile"], filename=self.link, config=None,
                                 name=name or self.name)
        try:
            yield brick
        finally:
            brick.close()

    def tool(self, tool: str, *args: str, name: str | None = None) -> subprocess.CompletedProcess:
        exe = shutil.which(tool)
        if exe is None:
            pytest.skip(f"{tool} (nxt-python's command-line tool) is not installed")
        return subprocess.run(
            [exe, "--backend", "devfile", "--filename", self.link, "--name", name or self.name,
             "--config-filename", os.devnull, *args],
            capture_output=True, text=True, timeout=60, cwd=self.tmp,
            env={**os.environ, "PYTHONPATH": str(ROOT)})


@pytest.fixture
def sim(tmp_path: Path) -> Iterator[Brick]:
    brick = Brick(tmp_path)
    brick.start()
    yield brick
    brick.stop()


def free_flash(brick: object) -> int:
    return brick.get_device_info()[3]


def sectors(size: int) -> int:
    """research/system-commands.md §3: a file books ceil((size + 34) / 254) sectors."""
    return -(-(size + 34) // 254)


SHIPPED_SECTORS = sum(sectors(size) for size in SIZES.values())


def eventually(check: Callable[[], object], seconds: float = 10.0) -> object:
    """``check()`` until it returns something true (nxt-python errors count as not yet)."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            value = check()
        except nxt.error.DirectProtocolError:
            value = None
        if value:
            return value
        time.sleep(0.01)
    pytest.fail("not in time")


def research_free(sectors: int) -> int:
    """research/system-commands.md §3: 256·n - roundup4(36 + 2(n - 1))."""
    header = 36 + 2 * (sectors - 1)
    return 256 * sectors - (header + -header % 4)


def test_find_files_lists_the_programs_newest_first(sim: Brick) -> None:
    with sim.connect() as brick:
        assert list(brick.find_files()) == [(n, SIZES[n]) for n in (
            "report.rxe", "idle.rxe", "echo.rxe")]  # as nbc compiled them
        assert list(brick.find_files("*.txt")) == []
        assert list(brick.find_files("ECHO.*")) == [("echo.rxe", SIZES["echo.rxe"])]


def test_write_and_read_back_3_kb(sim: Brick) -> None:
    data = os.urandom(3000)
    with sim.connect() as brick:
        before = free_flash(brick)
        with brick.open_file("data.bin", "wb", len(data)) as f:
            f.write(data)
        assert ("data.bin", 3000) in list(brick.find_files())
        with brick.open_file("data.bin", "rb") as f:
            assert f.read() == data
        assert before == research_free(477 - SHIPPED_SECTORS)  # echo, idle and report.rxe
        assert free_flash(brick) == research_free(477 - SHIPPED_SECTORS - sectors(3000))


def test_an_existing_name_is_file_exists_and_nothing_is_overwritten(sim: Brick) -> None:
    with sim.connect() as brick:
        with brick.open_file("keep.txt", "wb", 4) as f:
            f.write(b"kept")
        for name in ("keep.txt", "KEEP.TXT"):
            with pytest.raises(nxt.error.FileExistsError):
                brick.open_file(name, "wb", 3)
        with brick.open_file("keep.txt", "rb") as f:
            assert f.read() == b"kept"


def test_delete_then_file_not_found(sim: Brick) -> None:
    with sim.connect() as brick:
        assert brick.file_delete("echo.rxe") == "echo.rxe"
        with pytest.raises(nxt.error.FileNotFoundError):
            brick.open_file("echo.rxe", "rb")
        with pytest.raises(nxt.error.FileNotFoundError):
            brick.file_delete("echo.rxe")
        assert list(brick.find_files()) == [(n, SIZES[n]) for n in ("report.rxe", "idle.rxe")]


def test_a_file_larger_than_the_flash_is_refused_with_nothing_left_behind(sim: Brick) -> None:
    with sim.connect() as brick:
        files, free = list(brick.find_files()), free_flash(brick)
        with pytest.raises(nxt.error.SystemProtocolError, match=r"[Nn]o space"):
            brick.open_file("huge.bin", "wb", 200_000)
        assert list(brick.find_files()) == files and free_flash(brick) == free
        with brick.open_file("next.bin", "wb", 10) as f:  # no handle or buffer was leaked
            f.write(bytes(10))


def test_set_brick_name_shows_in_device_info_and_survives_a_restart(sim: Brick) -> None:
    with sim.connect() as brick:
        brick.set_brick_name("renamed")
        assert brick.get_device_info()[0] == "renamed"
        with brick.open_file("kept.txt", "wb", 5) as f:
            f.write(b"still")
    sim.stop()
    sim.start()  # a power cycle: the name and the files are back
    with sim.connect(name="renamed") as brick:
        assert brick.get_device_info()[0] == "renamed"
        with brick.open_file("kept.txt", "rb") as f:
            assert f.read() == b"still"


def test_nxt_push_unmodified_over_the_pty_and_the_program_runs(sim: Brick) -> None:
    program = (PROGRAMS / "echo.rxe").read_bytes()  # a real program, under another name
    (sim.tmp / "line.rxe").write_bytes(program)
    done = sim.tool("nxt-push", "line.rxe")
    assert done.returncode == 0, done.stderr
    done = sim.tool("nxt-push", "line.rxe")  # again: nxt-push deletes, then writes
    assert done.returncode == 0, done.stderr
    with sim.connect() as brick:
        assert list(brick.find_files("line.rxe")) == [("line.rxe", len(program))]
        with brick.open_file("line.rxe", "rb") as f:
            assert f.read() == program
        brick.start_program("line.rxe")
        eventually(lambda: brick.get_current_program_name() == "line.rxe")
        brick.message_write(2, b"pushed")  # the VM runs it: the echo answers in box 12
        assert eventually(lambda: brick.message_read(12, 0, True)) == (0, b"pushed\0")
        with pytest.raises(nxt.error.SystemProtocolError, match="file is busy"):
            brick.file_delete("line.rxe")  # a running program holds its file open
        brick.stop_program()


def test_nxt_screenshot_unmodified_reads_the_display(sim: Brick) -> None:
    pytest.importorskip("PIL")
    from PIL import Image

    with sim.connect() as brick:
        assert brick.write_io_map(DISPLAY, 119, b"\xff" * 50) == (DISPLAY, 50)  # rows 0-7
        brick.write_io_map(DISPLAY, 119 + 7 * 100 + 99, b"\x80")  # row 63, column 99
    done = sim.tool("nxt-screenshot", "screen.png")
    assert done.returncode == 0, done.stderr
    image = Image.open(sim.tmp / "screen.png").convert("L")
    assert image.size == (100, 64)
    on, off = image.getpixel((10, 3)), image.getpixel((10, 20))
    assert on != off
    assert image.getpixel((60, 3)) == off  # only the first 50 columns of page 0
    assert image.getpixel((99, 63)) == on and image.getpixel((98, 63)) == off


def glyphs(text: str, band: int) -> set[tuple[int, int]]:
    """The pixels (x, y from the top) the firmware's font sets for ``text`` drawn from
    column 0 in 8-row text band ``band``."""
    on = set()
    for i, ch in enumerate(text):
        for col in range(WIDTH):
            bits = GLYPHS[(ord(ch) - 0x20) * WIDTH + col]
            on |= {(i * WIDTH + col, 8 * band + r) for r in range(8) if bits >> r & 1}
    return on


def test_nxt_screenshot_shows_what_a_program_drew(sim: Brick) -> None:
    """echo.rxe writes its name on line 1 and how many messages it echoed on line 3."""
    pytest.importorskip("PIL")
    from PIL import Image

    with sim.connect() as brick:
        brick.start_program("echo.rxe")
        eventually(lambda: brick.get_current_program_name() == "echo.rxe")
        for k in (0, 1):
            brick.message_write(k, b"hi")
            eventually(lambda k=k: brick.message_read(10 + k, 0, True))
    done = sim.tool("nxt-screenshot", "screen.png")
    assert done.returncode == 0, done.stderr
    image = Image.open(sim.tmp / "screen.png").convert("L")
    assert image.size == (100, 64)
    want = glyphs("echo.rxe", 0) | glyphs("2", 2)
    on = image.getpixel(next(iter(want)))
    got = {(x, y) for x in range(100) for y in range(64) if image.getpixel((x, y)) == on}
    assert got == want


def test_the_flash_directory_is_refused_when_unusable(tmp_path: Path) -> None:
    (tmp_path / "flash.json").write_text("not json")
    proc = run(tmp_path, "sim", "--flash", str(tmp_path), timeout=30)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert "flash.json: not readable as a flash image" in proc.stderr
    assert "Traceback" not in proc.stderr


# -- nxtfleet sim --program FILE ------------------------------------------------------------

def test_program_preloads_the_flash_and_stays_with_it(tmp_path: Path) -> None:
    mine = tmp_path / "mine.rxe"
    mine.write_bytes((PROGRAMS / "echo.rxe").read_bytes())
    brick = Brick(tmp_path)
    brick.sim = start_sim(brick.name, "--pty", brick.link, "--flash", brick.flash,
                          "--program", str(mine))
    with brick.connect() as nxt:
        assert ("mine.rxe", mine.stat().st_size) in list(nxt.find_files())
        nxt.start_program("mine.rxe")
        eventually(lambda: nxt.get_current_program_name() == "mine.rxe")
        nxt.message_write(5, b"preloaded")
        assert eventually(lambda: nxt.message_read(15, 0, True)) == (0, b"preloaded\0")
        nxt.stop_program()
    brick.stop()
    brick.start()  # without --program: the flash kept it
    with brick.connect() as nxt:
        assert list(nxt.find_files("mine.rxe")) == [("mine.rxe", mine.stat().st_size)]
    brick.stop()


def full_flash(directory: Path) -> None:
    """A --flash image holding one data file that leaves less than a program's room."""
    from nxtfleet.bridge.sim.flash import Flash
    from nxtfleet.bridge.sim.flashstore import FlashStore

    flash = Flash()
    status, handle = flash.open_write("big.dat", flash.free_user_flash - 200, "data")
    assert status == 0 and flash.close(handle)[0] == 0
    FlashStore(directory).save("FULL", flash)


@pytest.mark.parametrize(("make", "why"), [
    (lambda d: None, "cannot read"),
    (lambda d: (d / "p.rxe").write_bytes(b"MindstormsNXT\0\0\x05 not really"),
     "not a program the firmware would run"),
    (lambda d: (d / "p.rxe").write_bytes(b""), "not a program the firmware would run"),
    (lambda d: full_flash(d / "flash"), "no space"),
])
def test_program_refused_with_a_reason(tmp_path: Path, make, why: str) -> None:
    if why == "no space":
        (tmp_path / "p.rxe").write_bytes((PROGRAMS / "echo.rxe").read_bytes())
    make(tmp_path)
    proc = run(tmp_path, "sim", "--flash", str(tmp_path / "flash"), "--program",
               str(tmp_path / "p.rxe"), timeout=30)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.startswith("nxtfleet sim: --program: ") and why in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(("name", "why"), [("program.nxc", "not an .rxe file"),
                                           ("sixteen_letters_.rxe", "15.3")])
def test_program_names_the_brick_cannot_run_are_refused(tmp_path: Path, name: str,
                                                        why: str) -> None:
    (tmp_path / name).write_bytes((PROGRAMS / "idle.rxe").read_bytes())
    proc = run(tmp_path, "sim", "--program", name, timeout=30)
    assert proc.returncode == 2 and why in proc.stderr and "Traceback" not in proc.stderr
