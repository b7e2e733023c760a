"""The mailbox drain: response boxes 10-19 while a program runs, and its start and end.

On the firmware the 20 queues exist exactly while a program is active: they are
made empty when it starts and destroyed in the tick after it ends, whatever they
still hold (c_cmd.c cCmdActivateProgram, cCmdDeactivateProgram). So the drain
must know when a program runs, as early as it can:

- a start the bridge forwarded (STARTPROGRAM answered 0x00) is confirmed by
  GETCURRENTPROGRAMNAME every CONFIRM_S for up to CONFIRM_FOR_S (the brick starts
  a program a few ms later, or never: a start while another program runs or
  during the end-of-program display is lost);
- any reply that only a running program gives (MESSAGEREAD other than 0xEC,
  MESSAGEWRITE 0x00, a program name) says it runs; 0xEC, or a successful
  STOPPROGRAM, says it does not;
- a GETCURRENTPROGRAMNAME every PROGRAM_POLL_S finds programs started otherwise.

While one runs, each sweep reads boxes until they are empty (MESSAGEREAD remote 10+k ->
local k, remove: protocol/exchange.py ``read_boxes``, one telegram per turn of the link's
queue) and publishes each message in order (contract/mailbox.py). A sweep reads every box
that held a message in the last HOT_S and of the quiet ones COLD_PER_SWEEP in turn (each
at least every other sweep: 0.1 s at the default 20 sweeps a second). The firmware gives
no way to learn which boxes hold something but to read each, and a program mostly talks
through one or two: reading the silent ones each sweep cost most of the drain's telegrams
(a fifth of a USB link's time; on Bluetooth a sweep of ten took 0.66 s). What it risks:
a queue holds QUEUE_DEPTH messages (vocab.py), so a program that begins to post into a box
quiet for HOT_S (or since its start) faster than five per two sweeps (50 a second at 20
Hz) loses the oldest of them; into a box in use, as before, faster than five a sweep (100
a second).
``event/program_started`` and ``event/program_ended`` tell when; the end event says
what was drained and, as far as the bridge can know, what the brick may have destroyed:
the boxes whose last read still found a message (``unread``) and the longest time any
box went unread before the end (``unchecked_ms``): whatever the program posted in it
was lost. It also says how the program ended, as the firmware keeps it: Command.mod's
ProgStatus (``status``: PROG_OK, PROG_ERROR, PROG_ABORT; null if no longer there), read
with READ IO MAP right after the end (c_cmd.c keeps it until the UI's end-of-program
display is over, 0.75 s), and for a PROG_ERROR what the link knows beyond the protocol
(a simulated brick: ``error``, ``clump``, ``pc``).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from ..contract import mailbox
from ..link import LinkError
from ..protocol import NoActiveProgramError, NxtError, Status, decode_reply, encode_request
from ..protocol.codec import command
from ..protocol.exchange import read_boxes
from ..protocol.spec import DIRECT, NO_REPLY
from ..protocol.vocab import RESPONSE_BOXES
from .clock import now_ns
from .owner import POLL, USER, LinkOwner

log = logging.getLogger(__name__)
NO_PROGRAM = Status.NO_ACTIVE_PROGRAM
CONFIRM_S, CONFIRM_FOR_S = 0.02, 3.0
PROGRAM_POLL_S = 1.0
HOT_S = 10.0  # a box that held a message this recently is read every sweep
COLD_PER_SWEEP = 5  # quiet boxes read per sweep, in turn
PROGRAM_NAME = command("get_current_program_name")
NAME_TELEGRAM = encode_request("get_current_program_name")
# Command.mod's ProgStatus (c_cmd.iom IOMAPCMD; NXC's CommandOffsetProgStatus is 28)
READ_IO_MAP = command("read_io_map")
STATUS_TELEGRAM = encode_request("read_io_map", module_id=0x00010001, offset=28, bytes_to_read=1)
ENDED = {1: "PROG_OK", 3: "PROG_ERROR", 4: "PROG_ABORT"}  # PROGRAM_STATUS after an end
# opcodes whose replies say whether a program runs
START, STOP, WRITE, NAME, READ = (command(n).opcode for n in (
    "start_program", "stop_program", "message_write", "get_current_program_name",
    "message_read"))


class Drain:
    """One brick's program watch and mailbox drain. Replies arrive on the link thread,
    sweeps are started from the ticker: the state is behind a lock."""

    def __init__(self, session: zenoh.Session, brick: str, owner: LinkOwner,
                 event: Callable[[str, dict[str, Any]], None], sweeps: bool = True) -> None:
        self.session, self.brick, self.owner, self.event = session, brick, owner, event
        self.sweeps = sweeps  # False: watch the program, never read the boxes
        self.program: str | None = None  # what runs, as far as the bridge knows ("" unnamed)
        self._lock = threading.Lock()
        self._sweeping = self._polling = False
        self._confirm_until = 0.0
        self._stopped = False  # the bridge forwarded a successful STOPPROGRAM
        self._seq = [0] * 10  # messages published per response box, for gap checks
        self._pubs: dict[int, mailbox.Publisher] = {}  # made when a box first has a message
        self._heard = [0.0] * 10  # monotonic time each box last held a message
        self._turn = 0  # the next quiet box to read
        self._run: dict[str, Any] = {}  # this run's counts (made in _alive)

    # -- what the bridge tells it ----------------------------------------------------

    def observe(self, telegram: bytes, reply: bytes | None) -> None:
        """A command the bridge forwarded was answered (``reply`` None: sent as 0x80):
        learn from it. Never raises: it runs before the query is answered."""
        try:
            self._observe(telegram, reply)
        except Exception:
            log.exception("%s: program watch failed", self.brick)

    def _observe(self, telegram: bytes, reply: bytes | None) -> None:
        if len(telegram) < 2 or telegram[0] & ~NO_REPLY != DIRECT:
            return
        op = telegram[1]
        if reply is None or len(reply) < 3:
            if op == START and telegram[0] & NO_REPLY:  # a start without a reply: look
                self.confirm()
            return
        status = reply[2]
        if op == START and status == 0:
            self.confirm()
        elif op == STOP and status in (0, NO_PROGRAM):
            self._gone(stopped=status == 0)
        elif op in (WRITE, READ, NAME) and status == NO_PROGRAM:
            self._gone()
        elif (op == READ and status != NO_PROGRAM) or (op == WRITE and status == 0):
            self._alive(None)
        elif op == NAME and status == 0:
            self._alive(self._name(reply))

    def confirm(self) -> None:
        """A start went out: ask for the program's name until it answers (or give up)."""
        with self._lock:
            start = self._confirm_until < time.monotonic()  # no confirmation under way
            self._confirm_until = time.monotonic() + CONFIRM_FOR_S
        if start:
            self._ask_name()

    def link_up(self) -> None:
        self._ask_name()  # the program may have ended, or started, while the link was down

    # -- periodic jobs (the bridge's ticker) -------------------------------------------

    def poll(self) -> None:
        self._ask_name()

    def sweep(self) -> None:
        """One sweep of response boxes 10-19, unless one is still going."""
        with self._lock:
            if self.program is None or self._sweeping or not self.sweeps:
                return
            self._sweeping = True
            boxes = self._boxes(time.monotonic())
        sweep = read_boxes(self._publish, boxes, emptied=self._emptied)
        if not self.owner.run_exchange(POLL, sweep, self._swept, account="drain"):
            self._end_sweep()

    def _boxes(self, now: float) -> list[int]:
        """This sweep's boxes (under the lock): the hot ones and the next COLD_PER_SWEEP
        quiet ones in turn."""
        hot = {k for k in range(10) if now - self._heard[k] < HOT_S}
        cold = [k for k in (*range(self._turn, 10), *range(self._turn)) if k not in hot]
        take = cold[:COLD_PER_SWEEP]
        if take:
            self._turn = (take[-1] + 1) % 10
        return [RESPONSE_BOXES[k] for k in sorted(hot.union(take))]

    # -- program state -----------------------------------------------------------------

    def _alive(self, name: str | None) -> None:
        """A program runs (``name`` if the reply said it)."""
        started: dict[str, Any] | None = None
        ended: dict[str, Any] | None = None
        with self._lock:
            if name is not None:
                self._confirm_until = 0.0
            if self.program is not None and name in (None, self.program):
                return  # the one we know
            if self.program == "":  # the one we know, and now its name
                self.program = name
                started = {"program": name}
            else:
                if self.program is not None:  # another program runs now
                    ended = {**self._end_body(False), "status": None}
                self.program, self._stopped = name or "", False
                self._run = {"drained": [0] * 10, "unread": set(), "last_empty": [0.0] * 10}
                started = {"program": name} if name else None
        if ended is not None:
            self.event("program_ended", ended)
        if started is not None:
            self.event("program_started", started)
        if name is None:
            self._ask_name()  # the started event waits for the name
        self.sweep()  # drain at once: the first messages may already be waiting

    def _gone(self, stopped: bool = False) -> None:
        """No program runs (any more)."""
        with self._lock:
            self._stopped = self._stopped or stopped
            if self.program is None:
                return
            ended, self.program = self._end_body(self._stopped), None
        self._report_end(ended)

    def _report_end(self, ended: dict[str, Any]) -> None:
        """``event/program_ended`` with how the program ended: ProgStatus, read at once
        (USER priority: it is gone after the end display), and the link's details."""
        def done(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            status = None
            if error is None and reply is not None:  # else (or unanswered): not known
                with contextlib.suppress(NxtError, IndexError):
                    status = ENDED.get(decode_reply(READ_IO_MAP, reply)["data"][0])
            body = {**ended, "status": status}
            link = self.owner.link
            details = link.program_ending() if status == "PROG_ERROR" and link else None
            if details and details.get("program") == ended["program"]:
                body.update({k: details[k] for k in ("error", "clump", "pc") if k in details})
            self.event("program_ended", body)

        if not self.owner.submit(USER, STATUS_TELEGRAM, done):
            self.event("program_ended", {**ended, "status": None})

    def _end_body(self, stopped: bool) -> dict[str, Any]:
        run, now = self._run, time.monotonic()
        empty = [t for t in run.get("last_empty", []) if t]
        return {"program": self.program or None, "cause": "stopped" if stopped else "ended",
                "drained": {str(10 + k): n for k, n in enumerate(run.get("drained", [])) if n},
                "unread": sorted(10 + k for k in run.get("unread", ())),
                "unchecked_ms": round((now - min(empty)) * 1e3, 1) if len(empty) == 10
                else None}

    @staticmethod
    def _name(reply: bytes) -> str | None:
        try:
            return decode_reply(PROGRAM_NAME, reply)["file_name"]
        except NxtError:
            return None

    def _ask_name(self) -> None:
        with self._lock:
            if self._polling:
                return
            self._polling = True

        def done(reply: bytes | None, error: Exception | None, t0: int, t1: int) -> None:
            with self._lock:
                self._polling = False
                confirming = time.monotonic() < self._confirm_until
                if not confirming:
                    self._confirm_until = 0.0
            if error is None:
                self.observe(NAME_TELEGRAM, reply)
            with self._lock:
                again = time.monotonic() < self._confirm_until
            if again:
                self.owner.later(CONFIRM_S, self._ask_name)

        if not self.owner.submit(POLL, NAME_TELEGRAM, done, account="poll"):
            with self._lock:
                self._polling = False

    # -- the sweep ---------------------------------------------------------------------

    def _publish(self, box: int, message: bytes) -> None:
        k = box - RESPONSE_BOXES[0]
        with self._lock:
            self._seq[k] += 1
            seq = self._seq[k]
            self._heard[k] = time.monotonic()
            if self._run:
                self._run["drained"][k] += 1
                self._run["unread"].add(k)
        if k not in self._pubs:
            self._pubs[k] = mailbox.Publisher(self.session, self.brick, box)
        self._pubs[k].put(message, seq, now_ns())

    def _emptied(self, box: int) -> None:
        k = box - RESPONSE_BOXES[0]
        with self._lock:
            self._run["unread"].discard(k)
            self._run["last_empty"][k] = time.monotonic()

    def _swept(self, taken: int | None, error: Exception | None) -> None:
        self._end_sweep()
        if isinstance(error, NoActiveProgramError):
            self._gone()
        elif isinstance(error, NxtError) and not isinstance(error, LinkError):
            log.warning("%s: bad MESSAGEREAD reply: %s", self.brick, error)

    def _end_sweep(self) -> None:
        with self._lock:
            self._sweeping = False
