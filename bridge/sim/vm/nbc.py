"""Compiling NXC with nbc (Debian package `nbc`), for tests and for checking shipped programs.

Nothing at run time needs the compiler: the shipped programs are committed as .rxe.
nbc's default target is the standard 1.28/1.29 firmware.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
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


def stale(directory: Path) -> list[str]:
    """The .nxc files of ``directory`` whose committed .rxe differs from a fresh compile."""
    out = []
    with tempfile.TemporaryDirectory(prefix="nxc-") as tmp:
        for source in sorted(directory.glob("*.nxc")):
            fresh = Path(tmp) / f"{source.stem}.rxe"
            compile_file(source, fresh)
            committed = source.with_suffix(".rxe")
            if not committed.exists() or committed.read_bytes() != fresh.read_bytes():
                out.append(source.name)
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m nxtfleet.bridge.sim.vm.nbc [--check] DIR``: compile each DIR/*.nxc to its
    .rxe beside it, or (--check) fail if a committed .rxe is not what nbc makes."""
    parser = argparse.ArgumentParser(prog="python -m nxtfleet.bridge.sim.vm.nbc")
    parser.add_argument("directory", type=Path)
    parser.add_argument("--check", action="store_true", help="compare, do not write")
    args = parser.parse_args(argv)
    try:
        if args.check:
            bad = stale(args.directory)
            for name in bad:
                print(f"{args.directory / name}: the committed .rxe is not what nbc makes",
                      file=sys.stderr)
            return 1 if bad else 0
        for source in sorted(args.directory.glob("*.nxc")):
            compile_file(source, source.with_suffix(".rxe"))
        return 0
    except CompileError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
