"""Keeping every brick of a running fleet prepared: its program on it (``program: {file:
…}`` is uploaded where missing or different) and running, its sensor modes set, again
whenever its link comes (back) up (``nxtfleet up``)."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

from nxtfleet.bridge.protocol import NxtError
from nxtfleet.bridge.protocol.vocab import SENSOR_KINDS

from . import ui
from .config import BrickSpec, FleetConfig, ProgramFile
from .deploy import check_file, push_brick
from .fleet import Fleet
from .program import ensure_program

log = logging.getLogger(__name__)


def prepare(fleet: Fleet, spec: BrickSpec) -> None:
    """The brick's configured program running (program.py), then the sensor modes of the
    fleet file: the firmware resets every input when a program starts, so modes come
    second."""
    brick = fleet[spec.name]
    if isinstance(spec.program, ProgramFile):  # uploaded where missing or different
        pushed = push_brick(brick, [check_file(spec.program.file)])[0]
        if not pushed.ok:
            raise NxtError(f"{spec.name}: cannot upload {spec.program.file}: {pushed.error}")
        if pushed.result != "skipped":
            ui.say(f"{spec.name}: {spec.program.name} {pushed.result} "
                   f"({pushed.size} bytes, {pushed.seconds:.2f} s)")
    if spec.program_name:
        ensure_program(brick, spec.program_name)
    for port, sensor in spec.sensors.items():
        sensor_type, mode = SENSOR_KINDS[sensor.kind]
        brick.set_input_mode(port=port, sensor_type=sensor_type, sensor_mode=mode, reply=True)


class Keeper(threading.Thread):
    """Prepares each brick whenever its link comes (back) up: after a bridge restart or a
    reconnect the brick may have lost its program, and a new bridge its sensor modes. A
    brick that cannot be prepared is tried again every RETRY_S."""

    RETRY_S = 5.0

    def __init__(self, fleet: Fleet, config: FleetConfig) -> None:
        super().__init__(name="keeper", daemon=True)
        self.fleet, self.config = fleet, config
        self.prepared: set[str] = set()
        self.revived = 0
        self._failed: dict[str, float] = {}  # brick -> when preparing it last failed
        self._halt = threading.Event()

    def prepare_as_alive(self, timeout: float,
                         alive: Callable[[str], None] = lambda name: None,
                         lost: Callable[[], set[str]] = set) -> set[str]:
        """Each brick prepared as soon as it is alive (``alive(name)`` first), all in
        parallel: a program start takes up to seconds, and with many bricks the first are
        prepared while the last still start. The bricks not alive after ``timeout``, or
        as soon as every missing one is ``lost()`` (its bridge will not come); an
        NxtError naming each brick that could not be prepared."""
        specs = {b.name: b for b in self.config.bricks}
        jobs: dict[str, Future[str | None]] = {}

        def progress(now: set[str]) -> None:  # under the fleet's lock: only submits
            for name in sorted(now - jobs.keys()):
                alive(name)
                jobs[name] = pool.submit(self._prepare, specs[name])

        with ThreadPoolExecutor(max(1, len(specs)), thread_name_prefix="prepare") as pool:
            missing = self.fleet.wait_alive(specs, timeout, progress, lost=lost)
        if errors := [e for job in jobs.values() if (e := job.result())]:
            raise NxtError("; ".join(errors))
        return missing

    def _prepare(self, spec: BrickSpec) -> str | None:
        try:
            prepare(self.fleet, spec)
        except NxtError as e:
            self._failed[spec.name] = time.monotonic()
            message = str(e) if spec.name in str(e) else f"{spec.name}: {e}"
            log.warning("cannot prepare %s", message)
            return message
        self.prepared.add(spec.name)
        self._failed.pop(spec.name, None)
        return None

    def run(self) -> None:
        while not self._halt.wait(0.2):
            alive = self.fleet.alive()
            self.prepared &= alive  # a brick that went down is prepared again when back
            for spec in self.config.bricks:
                if (spec.name in alive and spec.name not in self.prepared
                        and time.monotonic() - self._failed.get(spec.name, -1e9)
                        >= self.RETRY_S):
                    self.revived += 1
                    self._prepare(spec)

    def stop(self) -> None:
        """Stop, once the brick being prepared (if any) is done with."""
        self._halt.set()
        if self.is_alive():
            self.join(timeout=10)
