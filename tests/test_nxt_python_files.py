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
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

nxt_locator = pytest.importorskip("nxt.locator")
import nxt.error  # noqa: E402
from helpers import ROOT, SimProcess, run, start_sim  # noqa: E402

from nxtfleet.bridge.sim.system import rxe_image  # noqa: E402

DISPLAY = 0x000A0001  # Display.mod, its screen memory at offset 119 (c_display.iom)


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


def research_free(sectors: int) -> int:
    """research/system-commands.md §3: 256·n - roundup4(36 + 2(n - 1))."""
    header = 36 + 2 * (sectors - 1)
    return 256 * sectors - (header + -header % 4)


def test_find_files_lists_the_programs_newest_first(sim: Brick) -> None:
    with sim.connect() as brick:
        assert list(brick.find_files()) == [("report.rxe", 300), ("idle.rxe", 166),
                                            ("echo.rxe", 428)]
        assert list(brick.find_files("*.txt")) == []
        assert list(brick.find_files("ECHO.*")) == [("echo.rxe", 428)]


def test_write_and_read_back_3_kb(sim: Brick) -> None:
    data = os.urandom(3000)
    with sim.connect() as brick:
        before = free_flash(brick)
        with brick.open_file("data.bin", "wb", len(data)) as f:
            f.write(data)
        assert ("data.bin", 3000) in list(brick.find_files())
        with brick.open_file("data.bin", "rb") as f:
            assert f.read() == data
        assert before == research_free(477 - 2 - 1 - 2)  # echo, idle and report.rxe
        assert free_flash(brick) == research_free(472 - 12)  # ceil((3000 + 34) / 254) = 12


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
        assert list(brick.find_files()) == [("report.rxe", 300), ("idle.rxe", 166)]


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


def test_nxt_push_unmodified_over_the_pty(sim: Brick) -> None:
    program = rxe_image(3001)
    (sim.tmp / "line.rxe").write_bytes(program)
    done = sim.tool("nxt-push", "line.rxe")
    assert done.returncode == 0, done.stderr
    done = sim.tool("nxt-push", "line.rxe")  # again: nxt-push deletes, then writes
    assert done.returncode == 0, done.stderr
    with sim.connect() as brick:
        assert list(brick.find_files("line.rxe")) == [("line.rxe", 3001)]
        with brick.open_file("line.rxe", "rb") as f:
            assert f.read() == program
        brick.start_program("line.rxe")  # runs (as an idle program: no bytecode is executed)
        deadline = time.monotonic() + 10  # the UI starts it a few ms later (loaded host)
        while True:
            try:
                assert brick.get_current_program_name() == "line.rxe"
                break
            except nxt.error.NoActiveProgramError:
                if time.monotonic() > deadline:
                    pytest.fail("line.rxe never ran")
                time.sleep(0.01)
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


def test_the_flash_directory_is_refused_when_unusable(tmp_path: Path) -> None:
    (tmp_path / "flash.json").write_text("not json")
    proc = run(tmp_path, "sim", "--flash", str(tmp_path), timeout=30)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert "flash.json: not readable as a flash image" in proc.stderr
    assert "Traceback" not in proc.stderr
