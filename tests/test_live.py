"""`nxtfleet up` on a terminal (a pty): the live view, its stop key, the summary at Ctrl-C."""

from __future__ import annotations

import os
import pty
import re
import select
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml
from helpers import ROOT, child_env, free_port, nxtfleet_argv, wait_for

from nxtfleet.bridge.protocol import Mode
from nxtfleet.orchestrator.fleet import Fleet

pytestmark = pytest.mark.long  # tens of seconds: handed out first (tests/conftest.py)

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b[()][A-Z0-9]|\r")


class Terminal:
    """A child on a pseudo-terminal, its screen output read as plain text."""

    def __init__(self, argv: list[str], cwd: Path) -> None:
        self.master, slave = pty.openpty()
        env = child_env(TERM="xterm-256color", COLUMNS="160", LINES="50")
        self.proc = subprocess.Popen(argv, cwd=cwd, env=env, stdin=slave, stdout=slave,
                                     stderr=subprocess.PIPE, start_new_session=True)
        os.close(slave)
        self.text = ""

    def read(self) -> str:
        while select.select([self.master], [], [], 0.05)[0]:
            try:
                data = os.read(self.master, 65536)
            except OSError:  # the child closed its side
                break
            if not data:
                break
            self.text += ANSI.sub("", data.decode(errors="replace"))
        return self.text

    def wait_for(self, pattern: str, timeout: float = 60) -> re.Match[str]:
        return wait_for(lambda: re.search(pattern, self.read()), timeout=timeout)

    def type(self, keys: str) -> None:
        os.write(self.master, keys.encode())

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        os.close(self.master)


def test_live_view_stop_key_and_summary(tmp_path: Path) -> None:
    data = yaml.safe_load((ROOT / "fleet.yaml").read_text())
    data.update(zenoh={"listen": [f"tcp/127.0.0.1:{free_port()}"]}, choreography=[],
                relays=[], telemetry={})
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    term = Terminal(nxtfleet_argv("up", "--no-record", str(path)), tmp_path)
    try:
        term.wait_for(r"s: stop all motors")  # the live table, its keys below it
        for brick in ("arm", "base", "scout"):  # a row each, alive, with a battery
            term.wait_for(rf"{brick}\s*│\s*yes\s*│.*│\s*\d+ mV\s*│", timeout=30)
        term.wait_for(r"arm\s*│.*│\s*\d+\.\d/10 Hz\s*│", timeout=30)  # the rate achieved
        with Fleet.connect(path, name="test") as fleet:
            assert fleet.wait_alive(timeout=30) == set()
            for brick, port in (("arm", "A"), ("base", "B"), ("scout", "A")):
                fleet[brick].motor(port).run(60)
            wait_for(lambda: abs(fleet["base"].motor("B").state()["tacho_count"]) > 20)
            term.type("s")
            term.wait_for(r"stopped 3 bricks")
            for brick, port in (("arm", "A"), ("base", "B"), ("scout", "A")):
                state = fleet[brick].motor(port).state()
                assert state["power"] == 0 and state["mode"] & Mode.BRAKE, (brick, state)
            before = fleet["base"].motor("B").state()["tacho_count"]
            time.sleep(0.3)
            assert fleet["base"].motor("B").state()["tacho_count"] == before
        term.proc.send_signal(signal.SIGINT)
        assert term.proc.wait(timeout=30) == 0, term.proc.stderr.read().decode()
        text = term.read()
        assert "fleet demo: summary" in text and re.search(r"up \d+ s: 0 bridge restarts, "
                                                           r"\d+ events, 1 stops", text), text
    finally:
        term.close()
    assert b"Traceback" not in term.proc.stderr.read()


def test_piped_up_stays_plain_lines(tmp_path: Path) -> None:
    data = yaml.safe_load((ROOT / "fleet.yaml").read_text())
    data.update(zenoh={"listen": [f"tcp/127.0.0.1:{free_port()}"]}, choreography=[],
                relays=[], telemetry={}, bricks=data["bricks"][:1])
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    proc = subprocess.Popen(nxtfleet_argv("up", "--no-record", str(path)), cwd=tmp_path,
                            env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.startswith("running; Ctrl-C to stop"):
                break
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "│" not in out and "\x1b" not in out
