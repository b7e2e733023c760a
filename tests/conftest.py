"""Shared fixtures: simulated bricks in process and as `nxtfleet sim` processes, and the
rule that lets the suite run on several pytest-xdist workers: a test marked ``alone``
(timing-sensitive: deadlines, lease windows, rates under load) runs while no other does."""

from __future__ import annotations

import contextlib
import fcntl
import os
import uuid
from collections.abc import Iterator
from pathlib import Path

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


_exclusive = False  # this worker holds the machine for a whole module


@contextlib.contextmanager
def _hold(factory: pytest.TempPathFactory, alone: bool) -> Iterator[None]:
    """The shared lock, or for ``alone`` the exclusive one; a gate taken first lets a
    waiting ``alone`` holder in before new shared holders."""
    run = factory.getbasetemp().parent  # one directory for all workers of a run
    with open(run / "alone.gate", "a") as gate, open(run / "alone.lock", "a") as lock:
        fcntl.flock(gate, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        fcntl.flock(lock, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        if not alone:
            fcntl.flock(gate, fcntl.LOCK_UN)
        yield


@pytest.fixture(scope="module", autouse=True)
def _module_alone(request: pytest.FixtureRequest,
                  tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """A module marked ``alone`` as a whole holds the machine from its first fixture to its
    last teardown: its tests run back to back, after one wait for the running tests
    rather than one each."""
    global _exclusive
    if "PYTEST_XDIST_WORKER" not in os.environ or not request.node.get_closest_marker("alone"):
        yield
        return
    with _hold(tmp_path_factory, alone=True):
        _exclusive = True
        try:
            yield
        finally:
            _exclusive = False


@pytest.fixture(autouse=True)
def _share_the_machine(request: pytest.FixtureRequest,
                       tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Under xdist every other test holds the shared lock, and one marked ``alone`` the
    exclusive one."""
    if "PYTEST_XDIST_WORKER" not in os.environ or _exclusive:
        yield
        return
    with _hold(tmp_path_factory, alone=request.node.get_closest_marker("alone") is not None):
        yield


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: two workers per core. Most tests wait (on child processes, leases,
    timers) far more than they compute; the timing-sensitive ones run alone anyway."""
    return 2 * (os.cpu_count() or 1)
