"""The output module of the firmware (c_output / d_output), one 1 ms tick at a time.

Fields a client sets are kept as last commanded; the run state and the three
counters are live. Motion model: at a nominal battery a motor turns about
10 deg/s per unit of power; an unregulated motor slows with the battery, a
speed-regulated one does not. Limits accumulate (research/nxt.md §2.5): a
limited move targets the previous target plus its limit, and a RUNNING move
that reaches its limit goes IDLE and coasts past it while its drive decays by
one unit per millisecond. RAMPDOWN ends on the target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..protocol.enums import Mode, RegulationMode, RunState

TICK = 0.001  # s: the firmware's scheduler period
DEG_PER_POWER = 10.0  # deg/s per unit of power at the nominal battery
NOMINAL_MV = 9000
MIN_MOVEMENT_POWER = 10  # RAMPUP starts here
RESPONSE = 0.015  # s: time constant of a motor following its drive
DRAIN_MV_PER_POWER_S = 0.0025  # battery drain per unit of |drive| per second

IDLE = RunState.MOTOR_RUN_STATE_IDLE
RAMPUP = RunState.MOTOR_RUN_STATE_RAMPUP
RUNNING = RunState.MOTOR_RUN_STATE_RUNNING
RAMPDOWN = RunState.MOTOR_RUN_STATE_RAMPDOWN
SPEED = RegulationMode.REGULATION_MODE_MOTOR_SPEED
SYNC = RegulationMode.REGULATION_MODE_MOTOR_SYNC


@dataclass
class Motor:
    # last commanded (what GETOUTPUTSTATE reports)
    power: int = 0
    mode: int = 0
    regulation_mode: int = 0
    turn_ratio: int = 0
    tacho_limit: int = 0
    # live
    run_state: int = IDLE
    position: float = 0.0  # degrees since power-on
    drive: float = 0.0  # power the driver applies now (-100..100)
    speed: float = 0.0  # deg/s
    tacho_zero: float = 0.0
    block_zero: float = 0.0
    rotation_zero: float = 0.0
    target: int = 0  # absolute TachoCount the limit is aiming at
    limited: bool = False
    ramp_from: float = 0.0
    ramp_start: int = 0
    factor: float = 1.0  # sync share of the pair's speed

    @property
    def tacho_count(self) -> int:
        return _count(self.position - self.tacho_zero)

    @property
    def block_tacho_count(self) -> int:
        return _count(self.position - self.block_zero)

    @property
    def rotation_count(self) -> int:
        return _count(self.position - self.rotation_zero)

    @property
    def moving(self) -> bool:
        return self.run_state != IDLE or abs(self.speed) > 1e-6 or abs(self.drive) > 1e-6

    def state(self, port: int) -> dict[str, int]:
        return {"port": port, "power": self.power, "mode": self.mode,
                "regulation_mode": self.regulation_mode, "turn_ratio": self.turn_ratio,
                "run_state": self.run_state, "tacho_limit": self.tacho_limit,
                "tacho_count": self.tacho_count, "block_tacho_count": self.block_tacho_count,
                "rotation_count": self.rotation_count}


def _count(degrees: float) -> int:
    return math.floor(degrees + 0.5)


class Outputs:
    """Three motors, A B C, and the sync regulator that pairs two of them."""

    def __init__(self, battery_mv: float = NOMINAL_MV) -> None:
        self.motors = [Motor(), Motor(), Motor()]
        self.battery_mv = battery_mv

    # -- commands --------------------------------------------------------------

    def set_output_state(self, port: int, power: int, mode: int, regulation_mode: int,
                         turn_ratio: int, run_state: int, tacho_limit: int) -> None:
        m = self.motors[port]
        m.power, m.mode, m.regulation_mode = power, mode, regulation_mode
        m.turn_ratio, m.tacho_limit = turn_ratio, tacho_limit
        if not m.limited:
            m.target = m.tacho_count  # in run-forever mode the target tracks the count
        m.limited = tacho_limit != 0
        if m.limited:
            forward = power > 0 or (power == 0 and m.drive >= 0)
            m.target += tacho_limit if forward else -tacho_limit
        m.run_state = run_state
        m.ramp_from, m.ramp_start = m.drive, m.tacho_count

    def reset_motor_position(self, port: int, relative: bool) -> None:
        m = self.motors[port]
        # zero at the counted position, so the counters keep whole-count differences
        if relative:
            m.block_zero = m.tacho_zero + m.tacho_count
        else:
            m.rotation_zero = m.tacho_zero + m.tacho_count

    def reset_all(self) -> None:
        """Program start and end: every output coasts, every counter is zero."""
        for m in self.motors:
            m.power = m.mode = m.regulation_mode = m.turn_ratio = m.tacho_limit = 0
            m.run_state, m.limited, m.drive = IDLE, False, 0.0
            m.tacho_zero = m.block_zero = m.rotation_zero = m.position
            m.target = 0

    # -- time ------------------------------------------------------------------

    def busy(self) -> bool:
        return any(m.moving for m in self.motors)

    def tick(self) -> None:
        self._pair_sync()
        for m in self.motors:
            self._drive(m)
        self._sync_limits()
        for m in self.motors:
            self._move(m)

    def _pair_sync(self) -> None:
        for m in self.motors:
            m.factor = 1.0
        synced = [i for i, m in enumerate(self.motors) if _syncing(m)]
        if len(synced) < 2:
            return
        first, second = self.motors[synced[0]], self.motors[synced[1]]  # A+B wins over C
        turn = first.turn_ratio
        # Negative turn moves power to the first motor; |50| stops the other; |100| reverses it.
        if turn > 0:
            first.factor = 1 - turn / 50
        elif turn < 0:
            second.factor = 1 + turn / 50

    def _reached(self, m: Motor) -> bool:
        if not m.limited:
            return False
        count = m.tacho_count
        forward = m.power > 0 or (m.power == 0 and m.drive >= 0)
        return count >= m.target if forward else count <= m.target

    def _drive(self, m: Motor) -> None:
        on = m.mode & Mode.MOTORON
        if m.run_state == IDLE or not on:
            # coast: the driver's power decays by one unit per ms
            m.drive = math.copysign(max(0.0, abs(m.drive) - 1.0), m.drive)
            return
        if self._reached(m) and not _syncing(m):
            self._stop(m)
            return
        m.drive = self._ramp(m) * m.factor

    @staticmethod
    def _ramp(m: Motor) -> float:
        """The power RAMPUP / RAMPDOWN apply at this point of their limit."""
        if m.run_state not in (RAMPUP, RAMPDOWN) or not m.tacho_limit:
            return float(m.power)
        done = min(1.0, abs(m.tacho_count - m.ramp_start) / m.tacho_limit)
        sign = math.copysign(1.0, m.power or m.ramp_from or 1)
        if m.run_state == RAMPUP:
            start, end = MIN_MOVEMENT_POWER, abs(m.power)
        else:  # down to the commanded power, creeping on so that the target is reached
            start, end = abs(m.ramp_from), max(abs(m.power), 2.0)
        return sign * (start + (end - start) * done)

    @staticmethod
    def _stop(m: Motor) -> None:
        """The limit is reached: IDLE and regulation off, so the motor coasts on."""
        if m.run_state == RAMPDOWN:
            m.drive = m.speed = 0.0  # dOutputMotorReachedTachoLimit zeroes the speed
        m.run_state = IDLE

    def _sync_limits(self) -> None:
        pair = [m for m in self.motors if _syncing(m)]
        if len(pair) < 2:
            return
        first, second = pair[0], pair[1]
        if first.turn_ratio == 0:
            if self._reached(first) or self._reached(second):
                self._stop(first)
                self._stop(second)
            return
        lead, other = (first, second) if first.factor >= second.factor else (second, first)
        if self._reached(lead):
            self._stop(lead)
            self._stop(other)
            other.tacho_zero = other.position - lead.tacho_count  # copies TachoCount
            other.target = lead.target

    def _move(self, m: Motor) -> None:
        regulated = m.mode & Mode.REGULATED and m.regulation_mode in (SPEED, SYNC)
        volts = 1.0 if regulated else self.battery_mv / NOMINAL_MV
        on, stopped = m.mode & Mode.MOTORON, m.run_state == RUNNING and m.power == 0
        # HOLD (regulated) keeps the position; BRAKE shorts the motor (run/brake PWM); float
        # (neither) lets it run down by itself.
        hold = on and stopped and m.mode & (Mode.REGULATED | Mode.BRAKE)
        want = 0.0 if hold else m.drive * DEG_PER_POWER * volts
        m.speed += (want - m.speed) * (0.5 if hold else TICK / RESPONSE)
        if want == 0.0 and abs(m.speed) < 1.0:
            m.speed = 0.0
        m.position += m.speed * TICK
        self.battery_mv -= DRAIN_MV_PER_POWER_S * abs(m.drive) * TICK


def _syncing(m: Motor) -> bool:
    return (m.regulation_mode == SYNC and bool(m.mode & Mode.REGULATED)
            and bool(m.mode & Mode.MOTORON) and m.run_state != IDLE)
