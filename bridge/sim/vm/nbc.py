"""Compiling NXC with nbc (Debian package `nbc`), for tests and for checking shipped programs.

Nothing at run time needs the compiler: the shipped programs are committed as .rxe.
nbc's default target is the standard 1.28/1.29 firmware.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

MISSING = "nbc (the NXC compiler) is not installed: apt-get install nbc"


class CompileError(Exception):
    """nbc refused the source; the message is its error output."""


def find() -> str | None:
    return shutil.which("nbc")


def compile_file(source: Path, out: Path, options: tuple[str, ...] = ()) -> None:
    """``nbc -O=out source`` (status messages off), CompileError with nbc's errors."""
    exe = find()
    if exe is None:
        raise CompileError(MISSING)
    result = subprocess.run([exe, "-sm-", *options, f"-O={out}", str(source)],
                            capture_output=True,
                            text=True, timeout=120, check=False)
    if result.returncode != 0 or not out.exists():
        text = (result.stderr + result.stdout).strip()
        raise CompileError(f"nbc could not compile {source.name}:\n{text}")


def compile_nxc(source: str, name: str = "program", options: tuple[str, ...] = ()) -> bytes:
    """The .rxe that nbc makes of NXC ``source`` (``options`` such as "-EF" go to nbc)."""
    with tempfile.TemporaryDirectory(prefix="nxc-") as tmp:
        src, out = Path(tmp) / f"{name}.nxc", Path(tmp) / f"{name}.rxe"
        src.write_text(source)
        compile_file(src, out, options)
        return out.read_bytes()
