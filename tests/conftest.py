"""Shared fixtures: simulated bricks in process and as `nxtfleet sim` processes, and the
rule that lets the suite run on several pytest-xdist workers: a test marked ``alone``
(timing-sensitive: deadlines, lease windows, rates under load) runs while no other does."""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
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


def _alone(node: pytest.Item | pytest.Module | None) -> bool:
    return node is not None and node.get_closest_marker("alone") is not None


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """For ``--dist loadgroup``: each module on one worker (its module fixtures start bridges
    once), and all the tests marked ``alone`` on one worker, one after the other, so the
    machine is cleared for them once rather than once each."""
    for item in items:
        item.add_marker(pytest.mark.xdist_group("alone" if _alone(item)
                                                else item.nodeid.split("::")[0]))


LOCKS = "NXTFLEET_TEST_LOCKS"  # the run's lock directory, made by the controller


def pytest_configure(config: pytest.Config) -> None:
    if "PYTEST_XDIST_WORKER" not in os.environ:  # workers inherit it
        os.environ[LOCKS] = tempfile.mkdtemp(prefix="nxtfleet-tests-")


def pytest_unconfigure(config: pytest.Config) -> None:
    if "PYTEST_XDIST_WORKER" not in os.environ:
        shutil.rmtree(os.environ.pop(LOCKS), ignore_errors=True)


_held: list[IO[str]] = []  # this worker's exclusive hold on the machine, while it has one


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    """Under xdist a test marked ``alone`` runs with the machine to itself, kept while the
    next test is ``alone`` too; every other test holds the shared lock. A gate taken
    first lets a waiting ``alone`` test in before new shared holders. The waits come
    before the test's setup, so no timeout counts them."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        yield
        return
    gate_path, lock_path = (Path(os.environ[LOCKS]) / n for n in ("gate", "lock"))
    if _alone(item):
        if not _held:
            _held.extend((open(gate_path, "a"), open(lock_path, "a")))  # noqa: SIM115
            for f in _held:
                fcntl.flock(f, fcntl.LOCK_EX)
        yield
        if not _alone(nextitem):
            while _held:
                _held.pop().close()  # closing releases the lock
        return
    with open(gate_path, "a") as gate, open(lock_path, "a") as lock:
        fcntl.flock(gate, fcntl.LOCK_SH)  # waits while an alone test waits or runs
        fcntl.flock(lock, fcntl.LOCK_SH)
        fcntl.flock(gate, fcntl.LOCK_UN)
        yield


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: two workers per core. Most tests wait (on child processes, leases,
    timers) far more than they compute; the timing-sensitive ones run alone anyway."""
    return 2 * (os.cpu_count() or 1)
