"""Every example of the README, run as a user copies it, so a README that drifts fails.

The README's ``sh`` and ``python`` blocks are collected in order (a new block is picked up
by itself); an HTML comment on the line before a block says how to run it:

- no comment: run as it is (a ``sh`` block through ``bash``, a ``python`` block as a
  script, a ``>>>`` session line by line, each output compared);
- ``<!-- readme-test: fleet -->``: with the default fleet.yaml running (one ``nxtfleet up``
  for all such blocks);
- ``<!-- readme-test: daemon -->``: a command that runs until Ctrl-C: it must print its
  first line (or the line its ``# prints: …`` comment names) and keep running, and end
  with exit 0 on SIGINT; a block marked ``client`` right after it runs meanwhile;
- ``<!-- readme-test: skip (REASON) -->``: not runnable here (hardware, root, several hosts).

Each block runs in one temporary copy of the clone (blocks may write files there), with
``nxtfleet`` and ``python`` this tree's, and the README's fixed addresses made private to the
run: ports 7447 and 2727 become free ports, ``/tmp/`` a temporary directory.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import re
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from helpers import ROOT, free_port

from bench.harness import Child, child_env

README = ROOT / "README.md"
MARK = re.compile(r"^<!--\s*readme-test:\s*([a-z-]+)\s*(?:\((.*)\))?\s*-->\s*$")
FENCE = re.compile(r"^```(\w*)\s*$")
KINDS = {"sh": "shell", "bash": "shell", "python": "python"}
MARKS = {"fleet", "daemon", "client", "skip"}
PRINTS = re.compile(r"# prints: (.+)$", re.M)
TIMEOUT = 60.0  # s for one block


@dataclass(frozen=True)
class Block:
    line: int  # of the opening fence
    kind: str  # shell, python or session
    text: str
    mark: str | None = None
    reason: str = ""
    client: Block | None = None  # a daemon's: the next block, run while it is up

    @property
    def id(self) -> str:
        return f"L{self.line}-{self.kind}" + (f"-{self.mark}" if self.mark else "")


def blocks(markdown: str) -> list[Block]:
    """The runnable blocks of a Markdown text, each with the mark on the line before it."""
    found: list[Block] = []
    lines = markdown.splitlines()
    i = 0
    while i < len(lines):
        fence = FENCE.match(lines[i])
        if not fence:
            i += 1
            continue
        end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
        mark = MARK.match(lines[i - 1]) if i else None
        kind = KINDS.get(fence.group(1))
        if mark and mark.group(1) not in MARKS:
            raise ValueError(f"README.md:{i}: unknown readme-test mark {mark.group(1)!r} "
                             f"(expected {', '.join(sorted(MARKS))})")
        if kind:
            text = "\n".join(lines[i + 1:end]) + "\n"
            if kind == "python" and text.startswith(">>>"):
                kind = "session"
            block = Block(i + 1, kind, text, mark.group(1) if mark else None,
                          (mark.group(2) or "") if mark else "")
            if block.mark == "client":
                if not found or found[-1].mark != "daemon" or found[-1].client:
                    raise ValueError(f"README.md:{i}: a client block follows a daemon block")
                found[-1] = dataclasses.replace(found[-1], client=block)
            else:
                found.append(block)
        i = end + 1
    return found


BLOCKS = blocks(README.read_text())


# --- where the blocks run --------------------------------------------------------------------


@dataclass
class Place:
    clone: Path  # a copy of the clone: the working directory
    env: dict[str, str]
    ports: dict[str, str]  # the README's address -> this run's
    tmp: Path

    def adapt(self, block: Block) -> str:
        """The block's text with this run's addresses: the fleet's router for a block that
        uses the fleet, a port of its own for a block that starts its own."""
        own = f"127.0.0.1:{free_port()}"
        text = block.text
        for old, new in self.ports.items():
            text = text.replace(old, new if block.mark == "fleet" or "7447" not in old else own)
        return text.replace("/tmp/", f"{self.tmp}/")


def not_copied(folder: str, names: list[str]) -> set[str]:
    """What a fresh clone lacks: git's files, caches, and the top level's run products."""
    top = {"recordings", "lab", "build", "dist"} if Path(folder) == ROOT else set()
    return {n for n in names if n in top or n in (".git", "__pycache__")
            or n.endswith((".egg-info", "_cache", ".rrd"))}


@pytest.fixture(scope="module")
def place(tmp_path_factory: pytest.TempPathFactory) -> Place:
    base = tmp_path_factory.mktemp("readme")
    clone = base / "clone"
    shutil.copytree(ROOT, clone, symlinks=True, ignore=not_copied)
    bin_dir = base / "bin"  # `nxtfleet` and `python`: this interpreter, this tree
    bin_dir.mkdir()
    for name, argv in (("nxtfleet", f'"{sys.executable}" -m nxtfleet'),
                       ("python", f'"{sys.executable}"')):
        (bin_dir / name).write_text(f'#!/bin/sh\nexec {argv} "$@"\n')
        (bin_dir / name).chmod(0o755)
    (base / "tmp").mkdir()
    router = f"127.0.0.1:{free_port()}"
    with (clone / "fleet.yaml").open("a") as f:  # the default fleet, on this run's port
        f.write(f"\nzenoh:\n  listen: [tcp/{router}]\n")
    env = child_env(PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}", NO_COLOR="1")
    return Place(clone, env, {"127.0.0.1:7447": router, "0.0.0.0:7447": router,
                              "2727": str(free_port())}, base / "tmp")


@pytest.fixture(scope="module")
def fleet(place: Place) -> Iterator[None]:
    """The default fleet.yaml, up (programs started, relay running) until the module ends."""
    up = Child(argv=[sys.executable, "-m", "nxtfleet", "up", "--no-record"], cwd=place.clone)
    try:
        up.expect("running; Ctrl-C to stop", timeout=60)
        config = zenoh.Config()
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("connect/endpoints", f'["tcp/{place.ports["127.0.0.1:7447"]}"]')
        with zenoh.open(config) as session:  # prepared: the fleet's token is up
            assert any(r.ok for r in session.liveliness().get("nxtfleet/fleet/demo", timeout=5))
        yield
    finally:
        up.stop()


# --- running them ----------------------------------------------------------------------------


def run_script(place: Place, block: Block) -> subprocess.CompletedProcess[str]:
    text = place.adapt(block)
    if block.kind == "python":
        script = place.tmp / f"readme_{block.line}.py"
        script.write_text(text)
        argv = [sys.executable, str(script)]
    else:
        argv = ["bash", "-e", "-c", text]
    proc = subprocess.Popen(argv, cwd=place.clone, env=place.env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    finally:  # a block's background jobs (`cmd &`) end with it
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        proc.wait()
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def run_daemon(place: Place, block: Block) -> None:
    """A command that runs until Ctrl-C: its first line (or the one it says it prints),
    still running, its client block run meanwhile, exit 0 on SIGINT."""
    text = place.adapt(block)
    child = Child(argv=["bash", "-c", text], own_session=True, cwd=place.clone,
                  env=place.env)
    try:
        prints = PRINTS.search(text)
        first = child.expect(prints.group(1) if prints else "", timeout=30)[-1]
        assert child.proc.poll() is None, f"exited ({child.proc.returncode}): {child.tail()}"
        if block.client:
            done = run_script(place, block.client)
            assert done.returncode == 0, (f"README.md:{block.client.line}: exit "
                                          f"{done.returncode}\n{done.stdout}\n{done.stderr}")
        os.killpg(child.proc.pid, signal.SIGINT)
        code = child.proc.wait(timeout=15)
        assert code in (0, 130), f"exit {code} on SIGINT after {first!r}: {child.tail()}"
        assert "Traceback" not in child.tail()
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.proc.pid, signal.SIGKILL)
        child.stop()


def examples(session: str) -> Iterator[tuple[int, str, str]]:
    """(line offset, source, expected output) of each ``>>>`` example."""
    lines = session.splitlines()
    i = 0
    while i < len(lines):
        if not lines[i].startswith(">>> "):
            i += 1
            continue
        start, source = i, [lines[i][4:]]
        i += 1
        while i < len(lines) and lines[i].startswith("... "):
            source.append(lines[i][4:])
            i += 1
        expected = []
        while i < len(lines) and lines[i].strip() and not lines[i].startswith(">>> "):
            expected.append(lines[i])
            i += 1
        yield start, "\n".join(source), "\n".join(expected)


def run_session(block: Block) -> None:
    """Each example's value (its repr) or exception (``Type: message``), as the README
    shows it."""
    namespace: dict[str, object] = {}
    for offset, source, expected in examples(block.text):
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            try:
                try:
                    code = compile(source, "<README>", "eval")
                except SyntaxError:
                    exec(compile(source, "<README>", "exec"), namespace)
                else:
                    value = eval(code, namespace)
                    if value is not None:
                        print(repr(value))
            except Exception as e:
                print(f"{type(e).__name__}: {e}")
        got = out.getvalue().rstrip("\n")
        assert got == expected, (f"README.md:{block.line + 1 + offset}: {source}\n"
                                 f"expected: {expected}\ngot:      {got}")


@pytest.mark.parametrize("block", BLOCKS, ids=[b.id for b in BLOCKS])
def test_readme_example(block: Block, request: pytest.FixtureRequest) -> None:
    if block.mark == "skip":
        pytest.skip(block.reason or "marked skip")
    if block.kind == "session":
        run_session(block)
        return
    place: Place = request.getfixturevalue("place")
    if block.mark == "fleet":
        request.getfixturevalue("fleet")
    if block.mark == "daemon":
        run_daemon(place, block)
        return
    done = run_script(place, block)
    assert done.returncode == 0, (f"README.md:{block.line}: exit {done.returncode}\n"
                                  f"{done.stdout}\n{done.stderr}")
    assert "Traceback" not in done.stderr, done.stderr


def test_every_skip_says_why() -> None:
    assert BLOCKS and all(b.reason for b in BLOCKS if b.mark == "skip")


def test_marks_are_read() -> None:
    """The parser against a small README of its own (the oracle: what it says)."""
    text = ("x\n<!-- readme-test: fleet -->\n```python\nprint(1)\n```\n```yaml\na: 1\n```\n"
            "<!-- readme-test: skip (needs a brick) -->\n```sh\nls\n```\n"
            "```python\n>>> 1\n1\n```\n")
    got = [(b.line, b.kind, b.mark, b.reason) for b in blocks(text)]
    assert got == [(3, "python", "fleet", ""), (10, "shell", "skip", "needs a brick"),
                   (13, "session", None, "")]
    with pytest.raises(ValueError, match="unknown readme-test mark 'flet'"):
        blocks("<!-- readme-test: flet -->\n```sh\nls\n```\n")
