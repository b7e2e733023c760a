"""Run a choreography: synchronized moves, waits, tones, mailbox sends and waits.

Each step gives a ``StepResult`` (what, which bricks, start skew, duration,
result); the first failed step ends the run, and what remains is reported as
skipped. Mailbox messages are collected from the start of the run, so a
``wait_message`` sees a reply even when it arrived before the step began.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from nxtfleet.bridge.contract import mailbox
from nxtfleet.bridge.protocol import NxtError

from .config import Move, Send, Step, Tone, Wait, WaitMessage
from .fleet import Fleet


@dataclass
class StepResult:
    index: int
    step: str
    bricks: list[str]
    ok: bool
    detail: str
    duration_s: float = 0.0
    skew_ms: float | None = None


def describe(step: Step) -> tuple[str, list[str]]:
    if isinstance(step, Move):
        return ("move " + " ".join(str(t) for t in step.targets),
                sorted({t.brick for t in step.targets}))
    if isinstance(step, Wait):
        return f"wait {step.seconds:g} s", []
    if isinstance(step, Tone):
        return f"tone {step.frequency} Hz {step.duration} ms", [step.brick]
    if isinstance(step, Send):
        return f"send {step.message!r} to {step.brick}/{step.inbox}", [step.brick]
    assert isinstance(step, WaitMessage)
    what = f" {step.equals!r}" if step.equals is not None else ""
    return f"wait for{what} from {step.brick}/{step.box}", [step.brick]


class Mailboxes:
    """Every drained message of the fleet since the run began, for ``wait_message``."""

    def __init__(self, session: zenoh.Session) -> None:
        self.messages: list[tuple[str, int, bytes]] = []
        self._cursor: dict[tuple[str, int], int] = {}
        self._arrived = threading.Condition()
        self._sub = mailbox.subscriber(session, "*", "*", self._on_message)

    def _on_message(self, message: mailbox.Message) -> None:  # Zenoh callback: enqueue only
        with self._arrived:
            self.messages.append((message.brick, message.box, message.data))
            self._arrived.notify_all()

    def wait(self, brick: str, box: int, equals: str | None, timeout: float) -> bytes | None:
        """The next message from ``brick/box`` (equal to ``equals`` if given), or None."""
        deadline = time.monotonic() + timeout
        start = self._cursor.get((brick, box), 0)
        with self._arrived:
            while True:
                for i in range(start, len(self.messages)):
                    b, k, message = self.messages[i]
                    if (b, k) == (brick, box) and (equals is None or message
                                                   == equals.encode()):
                        self._cursor[(brick, box)] = i + 1
                        return message
                start = len(self.messages)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._arrived.wait(left)

    def close(self) -> None:
        self._sub.undeclare()


def run_step(fleet: Fleet, step: Step, mail: Mailboxes) -> tuple[bool, str, float | None]:
    if isinstance(step, Move):
        result = fleet.move(step)
        return result.ok, result.summary(), result.skew_ms
    if isinstance(step, Wait):
        time.sleep(step.seconds)
        return True, "ok", None
    if isinstance(step, Tone):
        fleet[step.brick].play_tone(frequency=step.frequency, duration=step.duration,
                                    reply=True)
        return True, "ok", None
    if isinstance(step, Send):
        fleet.send(step.brick, step.inbox, step.message)
        return True, "ok", None
    assert isinstance(step, WaitMessage)
    message = mail.wait(step.brick, step.box, step.equals, step.timeout)
    if message is None:
        return False, f"no message within {step.timeout:g} s", None
    text = mailbox.message_text(message)
    return True, f"got {text!r}" if text is not None else f"got {mailbox.shown(message)}", None


def run(fleet: Fleet, steps: list[Step],
        on_step: Callable[[StepResult], None] | None = None) -> list[StepResult]:
    mail = Mailboxes(fleet.session)
    results: list[StepResult] = []
    failed = False
    try:
        for i, step in enumerate(steps, 1):
            text, bricks = describe(step)
            if failed:
                results.append(StepResult(i, text, bricks, False, "skipped"))
                continue
            t0 = time.monotonic()
            try:
                ok, detail, skew = run_step(fleet, step, mail)
            except NxtError as e:
                ok, detail, skew = False, str(e), None
            results.append(StepResult(i, text, bricks, ok, detail, time.monotonic() - t0, skew))
            failed = not ok
            if on_step:
                on_step(results[-1])
    finally:
        mail.close()
    return results
