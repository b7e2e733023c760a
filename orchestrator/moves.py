"""Synchronized moves across bricks: one deadline, acks checked, skew measured.

1. Every brick of the move must be alive (roster), or nothing is armed.
2. One ``@cmd/sync`` request fanned out to all bridges (``target=ALL``,
   ``consolidation=NONE``) arms each with its part for ``t_start = now + margin``.
   A missing or failed ack, or one from a session other than the brick's bridge,
   cancels the armed ones before anything moves.
3. Each bridge fires at ``t_start`` minus its link's one-way latency and
   publishes ``event/sync`` with its actual send time: the start skew is the
   spread of (send time + one-way latency) across bricks, and each brick's
   lateness is kept (``late_ms``). The move's ``lead_ms`` and ``max_late_ms`` go
   to the bridges with it (bridge/service/sync.py); a bridge that would send more
   than ``max_late_ms`` late sends nothing, and the move aborts naming it.
4. Completion barrier from motor state: every port idle (its tacho limit
   reached), then braked if the move says so; a timeout, a failed query or a
   brick that drops out aborts, and an abort brakes every motor of the move. A
   brick that does not answer is asked again in the background, for RESCUE_S at
   most (``Fleet.close`` waits for that; a later move on the brick too).
"""

from __future__ import annotations

import itertools
import json
import logging
import threading
import time
import uuid
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Protocol

import zenoh

from nxtfleet.bridge.contract import keys, payloads
from nxtfleet.bridge.contract.keys import MOVE_EVENTS
from nxtfleet.bridge.protocol import NxtError, RunState

from .config import Move, MoveTarget
from .remote import RemoteBrick, bridge_ids

log = logging.getLogger(__name__)
MARGIN_S = 0.25  # deadline = now + this: time for the fan-out and the bridges' lead
FAN_OUT_S = 0.1  # with a lead_ms: the deadline is at least this much beyond it
ARM_RETRIES = 2  # a deadline a bridge found past (a host too busy for the fan-out): nothing
# moved, so it is tried again this many times, each with twice the margin
MAX_CLOCK_SKEW_MS = 10.0  # a bridge whose clock is further off than this is refused
POLL_S = 0.05
POLL_TIMEOUT_S = 1.0  # a motor-state poll; no answer means the brick is gone: abort
RESCUE_S = 30.0  # an aborted move keeps braking bricks that do not answer this long
RESCUE_STEPS_S = (0.2, 0.5, 1.0, 2.0)  # between attempts (the last repeats); a brick's
# token coming back wakes the rescue at once


class FleetView(Protocol):
    """What a move needs of the fleet it runs on (``Fleet`` is one): the session, the
    commander token to name, the roster and its changes, and the bricks."""

    session: zenoh.Session
    commander: str
    losses: dict[str, int]  # brick -> tokens lost so far
    rescues: list[Any]  # the Rescue threads still braking a brick
    changed: threading.Condition  # notified when the roster changes

    def alive(self) -> set[str]: ...

    def __getitem__(self, name: str) -> RemoteBrick: ...


@dataclass
class MoveResult:
    bricks: list[str]
    ok: bool = False
    error: str | None = None
    skew_ms: float | None = None  # spread of estimated start instants across bricks
    late_ms: float | None = None  # worst (send time - planned fire time)
    latest: str | None = None  # the brick that sent latest (late_ms)
    retries: int = 0  # arms tried again after a bridge found the deadline past
    duration_s: float = 0.0  # from t_start to the last motor idle
    starts: dict[str, dict[str, Any]] = field(default_factory=dict)  # event/sync per brick
    tachos: dict[str, int] = field(default_factory=dict)  # "brick.port" -> degrees moved

    def summary(self) -> str:
        if not self.ok:
            return f"failed: {self.error}"
        return f"ok, motors done {self.duration_s:.2f} s after the start"

    def late(self) -> dict[str, float]:
        """Each brick's lateness in ms: its send time after its planned fire time."""
        return {b: e["late_ns"] / 1e6 for b, e in sorted(self.starts.items())
                if "late_ns" in e}


def commands_for(targets: list[MoveTarget], move: Move) -> list[dict[str, Any]]:
    """SETOUTPUTSTATE of each target port of one brick, in two rounds.

    First RUNNING without a limit, speed-regulated: the firmware then carries the
    tacho-limit target along with the count (d_output.c dOutputTachoLimitControl), so the
    move counts from where the motor is, not from an old target it overshot (not yet in
    sync mode: a synchronized partner without a limit would end the pair at once, its
    target being its count). Then the move: RUNNING with the limit (IDLE at the target,
    then braked or coasting), or for ``ramp`` RAMPDOWN to power 0 over the whole move (it
    stops dead on the target; RAMPDOWN from rest would be RUNNING at power 0 and never
    move: dOutputSetSpeed).
    """
    sync = move.sync and len(targets) == 2
    mode = ["MOTORON", "REGULATED"] + (["BRAKE"] if move.finish == "brake" else [])
    runs, moves = [], []
    for t in targets:
        power = t.power if t.degrees > 0 else -t.power
        base = {"command": "set_output_state", "port": t.port, "mode": mode, "turn_ratio": 0}
        runs.append({**base, "power": power, "regulation_mode": "MOTOR_SPEED",
                     "run_state": "RUNNING", "tacho_limit": 0})
        moves.append({**base, "power": 0 if move.finish == "ramp" else power,
                      "regulation_mode": "MOTOR_SYNC" if sync else "MOTOR_SPEED",
                      "run_state": "RAMPDOWN" if move.finish == "ramp" else "RUNNING",
                      "tacho_limit": abs(t.degrees)})
    return runs + moves


def run_move(fleet: FleetView, move: Move, margin: float = MARGIN_S) -> MoveResult:
    """Run one synchronized move; its outcome is also published on MOVE_EVENTS."""
    if move.lead_ms is not None:
        margin = max(margin, move.lead_ms / 1000 + FAN_OUT_S)
    result, move_id, t_start = _run_move(fleet, move, margin)
    body = {"id": move_id, "t_start_ns": t_start, "bricks": result.bricks, "ok": result.ok,
            "error": result.error, "skew_ms": result.skew_ms, "late_ms": result.late_ms,
            "latest": result.latest, "duration_s": result.duration_s,
            "targets": [str(t) for t in move.targets]}
    fleet.session.put(MOVE_EVENTS, json.dumps(body), encoding=zenoh.Encoding.APPLICATION_JSON)
    return result


def _run_move(fleet: FleetView, move: Move, margin: float) -> tuple[MoveResult, str, int]:
    by_brick: dict[str, list[MoveTarget]] = defaultdict(list)
    for t in move.targets:
        by_brick[t.brick].append(t)
    result = MoveResult(sorted(by_brick))
    move_id = f"move-{uuid.uuid4().hex[:8]}"
    t_start = time.time_ns() + int(margin * 1e9)
    missing = sorted(set(by_brick) - fleet.alive())
    losses = {b: fleet.losses.get(b, 0) for b in by_brick}  # tokens lost before the move
    if missing:
        result.error = f"not alive: {', '.join(missing)}; nothing moved"
        return result, move_id, t_start
    for rescue in list(fleet.rescues):  # an earlier abort still braking one of these bricks
        if rescue.bricks & set(by_brick):
            rescue.join()
    events = fleet.session.declare_subscriber(keys.event("*", "sync"),
                                              zenoh.handlers.FifoChannel(256))
    try:
        before = {f"{b}.{t.port}": fleet[b].get_output_state(port=t.port)["tacho_count"]
                  for b, ts in by_brick.items() for t in ts}
        bridges = bridge_ids(fleet.session, sorted(by_brick), POLL_TIMEOUT_S)
        parts = {b: commands_for(ts, move) for b, ts in by_brick.items()}
        while True:
            t_start = time.time_ns() + int(margin * 1e9)  # after the reads above
            error, passed = arm(fleet, move_id, t_start, parts, bridges, move)
            if not passed or result.retries == ARM_RETRIES:
                break
            result.retries += 1
            margin *= 2
            log.info("move %s: %s; again with %.2f s to the deadline", move_id, error, margin)
            move_id = f"move-{uuid.uuid4().hex[:8]}"
        if error:
            result.error = error
            return result, move_id, t_start
        error = collect_starts(events, move_id, set(by_brick), t_start, result)
        if error is None:
            error = barrier(fleet, by_brick, move, t_start, result, losses, before)
        if error is not None:
            result.error = error
            abort(fleet, by_brick)
            return result, move_id, t_start
        result.ok = True
        return result, move_id, t_start
    except NxtError as e:
        result.error = str(e)
        abort(fleet, by_brick)
        return result, move_id, t_start
    finally:
        events.undeclare()


def arm(fleet: FleetView, move_id: str, t_start: int, parts: dict[str, list[dict[str, Any]]],
        bridges: dict[str, str | None], move: Move | None = None) -> tuple[str | None, bool]:
    """Fan the sync out: None when every brick acked its part, else why (all cancelled),
    and whether only because the deadline had passed when a bridge got it. An ack counts
    only from ``bridges[brick]``, the session that answers the brick's ``info``
    (remote.bridge_ids): another session's ack for it fails the move."""
    body = payloads.sync_request(t_start, move_id, fleet.commander, parts,
                                 move.lead_ms if move else None,
                                 move.max_late_ms if move else None)
    acks: dict[str, dict[str, Any]] = {}
    errors: dict[str, str] = {}
    passed = 0  # refusals for a deadline already past
    forged: set[str] = set()  # bricks another session answered for
    sent = time.time_ns()
    for reply in fleet.session.get(keys.cmd("*", "sync"), payload=json.dumps(body),
                                   target=zenoh.QueryTarget.ALL,
                                   consolidation=zenoh.ConsolidationMode.NONE,
                                   timeout=max(1.0, (t_start - time.time_ns()) / 1e9)):
        if reply.ok is None:
            text = reply.err.payload.to_bytes()
            try:
                refusal = json.loads(text or b"{}")
            except ValueError:  # not a bridge's: Zenoh's own (a timeout)
                refusal = {"message": text.decode(errors="replace")}
            errors[str(len(errors))] = refusal.get("message", "error")
            passed += refusal.get("error") == "deadline_passed"
            continue
        brick = _brick(reply.ok.key_expr)
        replier = str(reply.replier_id.zid) if reply.replier_id is not None else None
        if brick in parts and replier != bridges.get(brick):
            forged.add(brick)
            errors[f"forged {brick}"] = (
                f"an ack for {brick} came from session {replier}, not from its bridge ("
                + (f"{bridges[brick]}, which answers nxt/{brick}/info)" if bridges.get(brick)
                   else f"nothing answered nxt/{brick}/info)"))
            continue
        acks[brick] = {**json.loads(reply.ok.payload.to_bytes()), "received_ns": time.time_ns()}
    missing = [b for b in parts if acks.get(b, {}).get("armed") != len(parts[b])] or \
        sorted(forged)
    skewed = {b: off for b in parts if b in acks
              and abs(off := clock_offset_ms(acks[b], sent)) > MAX_CLOCK_SKEW_MS}
    if skewed:
        errors["clock"] = "; ".join(
            f"{b}'s clock is {abs(off):.1f} ms {'ahead of' if off > 0 else 'behind'} this "
            f"host's (at most {MAX_CLOCK_SKEW_MS:g} ms allowed: synchronize the clocks, "
            "e.g. with chrony)" for b, off in sorted(skewed.items()))
        missing = missing or sorted(skewed)
    if not missing and not errors:
        return None, False
    fleet.session.get(keys.cmd("*", "sync"), payload=json.dumps(payloads.sync_cancel(move_id)),
                      target=zenoh.QueryTarget.ALL, timeout=2.0)
    why = "; ".join(errors.values()) or "no ack"
    return (f"not armed on {', '.join(missing) or 'some bridge'} ({why}); nothing moved",
            0 < passed == len(errors))


def _brick(key: object) -> str:
    """The brick whose key a reply or an event came on (the bridges publish only those)."""
    parsed = keys.parse(key)
    return parsed.brick if parsed is not None else str(key)


def clock_offset_ms(ack: dict[str, Any], sent_ns: int) -> float:
    """How far a bridge's clock is from ours, beyond what the query's round trip explains."""
    if "now_ns" not in ack:
        return 0.0
    midpoint = (sent_ns + ack["received_ns"]) / 2
    offset = ack["now_ns"] - midpoint
    slack = (ack["received_ns"] - sent_ns) / 2  # the ack was made somewhere in the round trip
    return 0.0 if abs(offset) <= slack else (offset - slack * (1 if offset > 0 else -1)) / 1e6


def collect_starts(events: zenoh.Subscriber, move_id: str, bricks: set[str], t_start: int,
                   result: MoveResult) -> str | None:
    deadline = time.monotonic() + (t_start - time.time_ns()) / 1e9 + 3.0
    while set(result.starts) < bricks:
        sample = events.try_recv()
        if sample is None:
            if time.monotonic() > deadline:
                return f"no start report from {', '.join(sorted(bricks - set(result.starts)))}"
            time.sleep(0.002)
            continue
        body = json.loads(sample.payload.to_bytes())
        if body.get("id") == move_id:
            result.starts[_brick(sample.key_expr)] = body
    failed = {b: e for b, e in result.starts.items() if e.get("result") != "sent"}
    if failed:
        return "; ".join(f"{b}: {e.get('error')}" for b, e in sorted(failed.items()))
    arrivals = [e["t_sent_ns"] + e["latency_ns"] for e in result.starts.values()]
    result.skew_ms = (max(arrivals) - min(arrivals)) / 1e6
    late = result.late()
    result.latest = max(late, key=late.__getitem__)
    result.late_ms = late[result.latest]
    return None


def barrier(fleet: FleetView, by_brick: dict[str, list[MoveTarget]], move: Move, t_start: int,
            result: MoveResult, losses: dict[str, int], before: dict[str, int]) -> str | None:
    """Wait until every port is idle having turned the move's way (a limit counts from the
    previous target, so less than its degrees is normal); brake each as it arrives."""
    degrees = {(b, t.port): t.degrees for b, ts in by_brick.items() for t in ts}
    pending = set(degrees)
    deadline = time.monotonic() + move.timeout
    while pending:
        for brick, port in sorted(pending):
            # a brick that dropped out, even if it is back already (a fast restart), may
            # have lost the move: its idle motor would look like a finished one
            if brick not in fleet.alive() or fleet.losses.get(brick, 0) != losses[brick]:
                return f"{brick} dropped out of the fleet during the move"
            state = fleet[brick].get_output_state(port=port, timeout=POLL_TIMEOUT_S)
            if state["run_state"] == RunState.MOTOR_RUN_STATE_IDLE:
                want = degrees[(brick, port)]
                moved = state["tacho_count"] - before[f"{brick}.{port}"]
                if moved * (1 if want > 0 else -1) <= 0:  # limits accumulate: any progress
                    # counts; none (or a reset counter) means a restarted brick lost the move
                    return (f"{brick}.{port} stopped after {moved}° of {want}° "
                            "(the brick lost the move)")
                result.tachos[f"{brick}.{port}"] = moved  # when it went idle
                pending.discard((brick, port))
                if move.finish == "brake":
                    fleet[brick].motor(port).stop(brake=True)
        if pending and time.monotonic() > deadline:
            return (f"timeout after {move.timeout:g} s: still moving: "
                    f"{', '.join(f'{b}.{p}' for b, p in sorted(pending))}")
        time.sleep(POLL_S if pending else 0)
    result.duration_s = (time.time_ns() - t_start) / 1e9
    return None


def abort(fleet: FleetView, by_brick: dict[str, list[MoveTarget]]) -> None:
    """Brake every motor of the move; those of bricks that do not answer are braked by a
    Rescue in the background as soon as their bricks do (for RESCUE_S at most)."""
    left = {(b, t.port) for b, ts in by_brick.items() for t in ts if not brake(fleet, b, t.port)}
    if left:
        log.warning("move aborted: cannot brake %s yet; trying again for up to %g s",
                    ", ".join(f"{b}.{p}" for b, p in sorted(left)), RESCUE_S)
        rescue = Rescue(fleet, left)
        fleet.rescues.append(rescue)
        rescue.start()


def brake(fleet: FleetView, brick: str, port: str) -> bool:
    """One brake of ``brick.port`` (a poll's timeout); False if the bridge did not take it."""
    remote = fleet[brick]
    remote.timeout = POLL_TIMEOUT_S
    try:
        remote.motor(port).stop(brake=True)
    except NxtError as e:
        log.info("abort: cannot brake %s.%s yet: %s", brick, port, e)
        return False
    return True


class Rescue(threading.Thread):
    """Brakes the motors an abort could not reach, until each brick answers or RESCUE_S."""

    def __init__(self, fleet: FleetView, ports: set[tuple[str, str]]) -> None:
        super().__init__(name="move-rescue", daemon=True)
        self.fleet, self.ports = fleet, ports
        self.bricks = {b for b, _ in ports}

    def run(self) -> None:
        deadline = time.monotonic() + RESCUE_S
        try:
            for step in itertools.chain(RESCUE_STEPS_S, itertools.repeat(RESCUE_STEPS_S[-1])):
                with self.fleet.changed:  # a roster change (a brick back) ends the wait
                    self.fleet.changed.wait(max(0.0, min(step, deadline - time.monotonic())))
                self.ports = {(b, p) for b, p in self.ports if not brake(self.fleet, b, p)}
                if not self.ports:
                    log.warning("aborted move: every motor braked")
                    return
                if time.monotonic() >= deadline:
                    log.error("aborted move: gave up braking %s after %g s", ", ".join(
                        f"{b}.{p}" for b, p in sorted(self.ports)), RESCUE_S)
                    return
        except zenoh.ZError:  # the session closed under it (Ctrl-C while waiting)
            return
        finally:
            with self.fleet.changed:
                if self in self.fleet.rescues:
                    self.fleet.rescues.remove(self)
