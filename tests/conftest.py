"""Shared fixtures: simulated bricks in process and as `nxtfleet sim` processes, and the
rules that let the suite run on several pytest-xdist workers: a test marked ``alone``
(it loads the machine, or times itself against it) runs while no other does; one marked
``quiet`` (timing-sensitive but light: deadlines, lease windows, rates) runs while no
ordinary test does, beside other quiet ones (QUIET_AT_ONCE of them at once)."""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import pytest
from helpers import SimProcess, start_sim

from nxtfleet.bridge.sim import registry


@pytest.fixture
def brick_name() -> Iterator[str]:
    """A fresh in-process simulated brick name (forgotten afterwards)."""
    name = "t" + uuid.uuid4().hex[:8]
    yield name
    registry.forget(name)


@pytest.fixture
def sim_process(tmp_path: Path) -> Iterator[SimProcess]:
    """`nxtfleet sim` with a pty (symlinked) and a TCP endpoint on a free port."""
    sim = start_sim("SIMPROC", "--pty", str(tmp_path / "nxt.pty"), "--tcp", "127.0.0.1:0")
    yield sim
    sim.stop()


QUIET_AT_ONCE = 6  # quiet tests that may run at once, on as many workers


def _mark(item: pytest.Item | None) -> str | None:
    """``alone``, ``quiet`` or None (an ordinary test)."""
    for name in ("alone", "quiet"):
        if item is not None and item.get_closest_marker(name) is not None:
            return name
    return None


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """For ``--dist loadgroup`` (with ``--no-loadscope-reorder``: xdist hands the groups out
    in this order): each module on one worker (its module fixtures start bridges once), the
    tests marked ``alone`` together on one, so the machine is cleared for them once rather
    than once each. The quiet modules come first, so that they start together on as many
    workers and get their part of the machine over at once; then the alone tests (not
    last: they would hold up the ordinary tests still queued behind them); then the ordinary
    modules, those marked ``long`` (tens of seconds, mostly waiting) first, so that none
    of them ends the run alone, then the others, the most tests first."""
    groups: dict[str, list[pytest.Item]] = {}
    long: set[str] = set()  # groups of modules marked long
    for item in items:
        mark = _mark(item)
        group = "alone" if mark == "alone" else item.nodeid.split("::")[0]
        if mark == "quiet":
            group = "quiet:" + group  # a mixed module's quiet tests go apart from the rest
        groups.setdefault(group, []).append(item)
        item.add_marker(pytest.mark.xdist_group(group))
        if item.get_closest_marker("long") is not None:
            long.add(group)

    def rank(group: str) -> tuple[int, bool, int]:  # (xdist reads a group after the last
        # "@" that follows any "]": no brackets in its name)
        kind = 0 if group.startswith("quiet:") else 1 if group == "alone" else 2
        return kind, group not in long, -len(groups[group])

    items[:] = [item for group in sorted(groups, key=rank) for item in groups[group]]


LOCKS = "NXTFLEET_TEST_LOCKS"  # the run's lock directory, made by the controller


def pytest_configure(config: pytest.Config) -> None:
    if "PYTEST_XDIST_WORKER" not in os.environ:  # workers inherit it
        os.environ[LOCKS] = tempfile.mkdtemp(prefix="nxtfleet-tests-")


def pytest_unconfigure(config: pytest.Config) -> None:
    if "PYTEST_XDIST_WORKER" not in os.environ:
        shutil.rmtree(os.environ.pop(LOCKS), ignore_errors=True)


def _path(name: str) -> Path:
    return Path(os.environ[LOCKS]) / name


class Machine:
    """This worker's hold on the machine. Ordinary tests hold ``lock`` shared; an alone
    test holds ``gate`` and ``lock`` exclusive (the gate, taken first, lets it in before
    new shared holders). The first quiet test to get both holds them for every quiet
    test: the others join it (``quiet`` file: how many run, under the ``mutex`` lock),
    and the owner lets go once none does."""

    def __init__(self) -> None:
        self.held: list[IO[str]] = []  # gate and lock, exclusive: alone, or quiet's owner
        self.joined = False  # a quiet test of this worker counted in the quiet file

    def take_alone(self) -> None:
        if not self.held:
            self.held = [open(_path("gate"), "a"), open(_path("lock"), "a")]  # noqa: SIM115
            for f in self.held:
                fcntl.flock(f, fcntl.LOCK_EX)

    def take_quiet(self) -> None:
        if self.joined:
            return
        gate = None  # held while waiting for the shared holders to finish
        while True:
            with self._quiet() as count:
                if 0 < count.value < QUIET_AT_ONCE:  # an owner holds the machine: join
                    count.value += 1
                    break
                if not count.value:
                    gate = gate or self._try(_path("gate"))
                    lock = gate and self._try(_path("lock"))
                    if lock:  # the shared holders are done: this worker owns the machine
                        self.held, gate = [gate, lock], None
                        count.value = 1
                        break
            time.sleep(0.02)
        if gate is not None:
            gate.close()
        self.joined = True

    def leave_quiet(self) -> None:
        with self._quiet() as count:
            count.value -= 1
        self.joined = False
        while self.held:  # the owner: until the last quiet test of any worker is done
            with self._quiet() as count:
                if not count.value:
                    self.release()
                    return
            time.sleep(0.02)

    def release(self) -> None:
        while self.held:
            self.held.pop().close()  # closing releases the lock

    @staticmethod
    def _try(path: Path) -> IO[str] | None:
        f = open(path, "a")  # noqa: SIM115
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            return None
        return f

    @staticmethod
    @contextlib.contextmanager
    def _quiet():
        """The count of quiet tests running, read and written under the mutex."""
        with open(_path("mutex"), "a") as mutex:
            fcntl.flock(mutex, fcntl.LOCK_EX)
            path = _path("quiet")
            count = _Count(int(path.read_text() or 0) if path.exists() else 0)
            yield count
            path.write_text(str(count.value))


class _Count:
    def __init__(self, value: int) -> None:
        self.value = value


_machine = Machine()


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    """Under xdist: an alone test runs with the machine to itself, kept while the next test
    is alone too; a quiet test while no ordinary test runs, kept while the next is quiet
    too; every other test holds the shared lock. The waits come before the test's setup,
    so no timeout counts them."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        yield
        return
    mark = _mark(item)
    if mark is not None:
        take, leave = {"alone": (_machine.take_alone, _machine.release),
                       "quiet": (_machine.take_quiet, _machine.leave_quiet)}[mark]
        take()
        yield
        if _mark(nextitem) != mark:
            leave()
        return
    with open(_path("gate"), "a") as gate, open(_path("lock"), "a") as lock:
        fcntl.flock(gate, fcntl.LOCK_SH)  # waits while an alone test waits or runs
        fcntl.flock(lock, fcntl.LOCK_SH)
        fcntl.flock(gate, fcntl.LOCK_UN)
        yield


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: three workers per core. Most tests wait (on child processes, leases,
    timers) far more than they compute; the timing-sensitive ones run apart anyway."""
    return 3 * (os.cpu_count() or 1)
