"""The programs a simulated brick holds, and the sounds it knows.

The shipped programs are the nbc-compiled .rxe files of ``programs/`` (the package
``nxtfleet.programs``, read with importlib.resources): a new brick's flash holds them
at their real sizes, and STARTPROGRAM runs whatever .rxe the flash holds on the VM
(runner.py, vm/). ``read_program`` checks a user's .rxe before a brick is preloaded
with it (``nxtfleet sim --program FILE``, ``sim:NAME?program=PATH``).
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import cache
from importlib import resources
from pathlib import Path

from ..protocol.spec import file_name
from ..protocol.status import describe
from .flash import OK, Flash
from .flashlayout import matches, search_key
from .vm.errors import RxeError
from .vm.rxe import parse

PACKAGE = "nxtfleet.programs"


@cache
def _shipped() -> tuple[tuple[str, bytes], ...]:
    files = resources.files(PACKAGE)
    return tuple((f.name, f.read_bytes()) for f in sorted(files.iterdir(), key=lambda f: f.name)
                 if f.name.endswith(".rxe") and f.is_file())


def shipped() -> dict[str, bytes]:
    """The shipped programs by file name (echo.rxe, idle.rxe, report.rxe …), in the order a
    new brick's flash stores them (so FINDFIRST lists the last one first)."""
    return dict(_shipped())


def read_program(path: str | Path) -> tuple[str, bytes]:
    """(name on the brick, content) of an .rxe file to preload; ValueError saying why not:
    unreadable, a name the brick cannot hold (15.3, ending in .rxe), or a file the
    firmware would refuse to run (c_cmd.c cCmdActivateProgram's checks, vm/rxe.py)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ValueError(f"cannot read {path}: {e.strerror or e}") from None
    try:
        file_name().coerce(path.name)
    except ValueError as e:
        raise ValueError(f"{path}: {e} (the brick keeps names of up to 15.3 characters)") \
            from None
    if not path.name.lower().endswith(".rxe"):
        raise ValueError(f"{path}: not an .rxe file (the brick runs only .rxe programs)")
    try:
        parse(data)
    except RxeError as e:
        raise ValueError(f"{path}: not a program the firmware would run: {e}") from None
    return path.name, data


def read_programs(paths: str, base: Path | None = None) -> dict[str, bytes]:
    """The .rxe files of a comma-separated list of paths (relative ones from ``base``, else
    the working directory), by their names on the brick; ValueError naming the bad one."""
    out: dict[str, bytes] = {}
    for text in paths.split(","):
        path = Path(text.strip()).expanduser()
        if not text.strip():
            raise ValueError("an empty program path")
        name, data = read_program(path if base is None or path.is_absolute() else base / path)
        if name.lower() in (n.lower() for n in out):
            raise ValueError(f"two programs named {name} (the brick's names ignore case)")
        out[name] = data
    return out


def preload(flash: Flash, files: Mapping[str, bytes]) -> None:
    """Store each file, replacing one of the same name as nxt-push does (DELETE, then
    OPEN WRITE, WRITE, CLOSE); ValueError saying why one cannot be stored."""
    for name, data in files.items():
        if flash.get(name) is not None:
            status = flash.delete(name)
            if status != OK:
                raise ValueError(f"cannot replace {name!r}: {describe(status)[1].lower()}")
        flash.store(name, data)


# The firmware's own sound files and how long each plays: data bytes / sample rate from
# the .rso headers in LEGO 1.29's AT91SAM7S256/Resource/FIRMWARE VERSION (8 kHz each).
SOUND_SECONDS = {"! Click.rso": 221 / 8000, "! Startup.rso": 4076 / 8000,
                 "! Attention.rso": 873 / 8000, "Woops.rso": 2224 / 8000}
SOUNDS = tuple(SOUND_SECONDS)


def find_file(pattern: str, names: list[str]) -> str | None:
    """The first of ``names`` a FINDFIRST of ``pattern`` matches, as LEGO 1.29's loader
    does it (flash.py: d_loader.c dLoaderInsertSearchStr, dLoaderCheckName); None: not
    found, or longer than FILENAME_LENGTH (dLoaderFind: ILLEGALFILENAME)."""
    if len(pattern) > 19:
        return None
    key = search_key(pattern)
    return next((n for n in names if matches(n, key)), None)
