"""The output module of the firmware (c_output / d_output), one 1 ms tick at a time.

Fields a client sets are kept as last commanded (the IO map); the run state and
the three counters are live. Each motor keeps the driver's two speeds:
``set_speed`` (MotorSetSpeed, where a ramp is going) and ``drive``
(MotorTargetSpeed, what the driver applies now). Motion model: at a nominal
battery a motor turns about 10 deg/s per unit of drive; an unregulated motor
slows with the battery, a speed-regulated one does not. Sources are LEGO 1.29
``c_output.c`` and ``d_output.c`` (functions named beside each rule); see also
research/nxt.md §2.5 and docs/fidelity.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..protocol.enums import Mode, RegulationMode, RunState

TICK = 0.001  # s: the firmware's scheduler period
DEG_PER_POWER = 10.0  # deg/s per unit of power at the nominal battery
NOMINAL_MV = 9000
MIN_MOVEMENT_POWER = 10  # d_output.h: a ramp never runs slower than this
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
    set_speed: float = 0.0  # MotorSetSpeed: the power a ramp goes to
    drive: float = 0.0  # MotorTargetSpeed: the power the driver applies now (-100..100)
    position: float = 0.0  # degrees since power-on
    speed: float = 0.0  # deg/s
    tacho_zero: float = 0.0
    block_zero: float = 0.0
    rotation_zero: float = 0.0
    target: int = 0  # MotorTachoCountToRun: the TachoCount a limit aims at
    limited: bool = False  # not MotorRunForever
    ramp_from: float = 0.0  # drive when the ramp began
    ramp_start: int = 0  # TachoCount when the ramp began
    factor: float = 1.0  # sync share of the pair's speed
    driver_turn: int = 0  # TurnParameter as dOutputSetSpeed last took it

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
        return self.run_state != IDLE or any(abs(v) > 1e-6 for v in (
            self.speed, self.drive, self.set_speed))

    def state(self, port: int) -> dict[str, int]:
        return {"port": port, "power": self.power, "mode": self.mode,
                "regulation_mode": self.regulation_mode, "turn_ratio": self.turn_ratio,
                "run_state": self.run_state, "tacho_limit": self.tacho_limit,
                "tacho_count": self.tacho_count, "block_tacho_count": self.block_tacho_count,
                "rotation_count": self.rotation_count}


def _count(degrees: float) -> int:
    return math.floor(degrees + 0.5)


def _toward_zero(value: float) -> float:
    """One step of dOutputMotorIdleControl: a speed decays by one unit per tick."""
    return math.copysign(max(0.0, abs(value) - 1.0), value)


class Outputs:
    """Three motors, A B C, and the sync regulator that pairs two of them."""

    def __init__(self, battery_mv: float = NOMINAL_MV) -> None:
        self.motors = [Motor(), Motor(), Motor()]
        self.battery_mv = battery_mv

    # -- commands --------------------------------------------------------------

    def set_output_state(self, port: int, power: int, mode: int, regulation_mode: int,
                         turn_ratio: int, run_state: int, tacho_limit: int) -> None:
        """SETOUTPUTSTATE as c_output.c cOutputCtrl applies it in the same tick: speed
        (only with MOTORON), then the tacho limit, then the mode (no MOTORON: IDLE); then
        the driver's run-state logic, so the next telegram sees its outcome (a limit-0 ramp
        already IDLE, an unlimited RUNNING motor's target already at its count)."""
        m = self.motors[port]
        m.power, m.mode, m.regulation_mode = power, mode, regulation_mode
        m.turn_ratio, m.tacho_limit = turn_ratio, tacho_limit
        on = bool(mode & Mode.MOTORON)
        if on:  # cOutputCtrl UPDATE_SPEED: dOutputSetSpeed only with MOTORON
            self._set_speed(m, run_state, power, turn_ratio)
        self._set_limit(m, tacho_limit)
        if not on:  # cOutputCtrl UPDATE_MODE without MOTORON: dOutputSetSpeed(IDLE, 0, 0)
            m.run_state = IDLE
        self._control()  # cOutputCtrl then runs dOutputCtrl in this same tick

    @staticmethod
    def _set_speed(m: Motor, state: int, speed: int, turn: int = 0) -> None:
        """d_output.c dOutputSetSpeed: a new run state and speed for the driver (nothing
        changes when speed, run state and turn are what the driver has, unless IDLE)."""
        if (m.set_speed, m.run_state, m.driver_turn) == (speed, state, turn) and state != IDLE:
            return
        m.driver_turn = turn
        if state == RAMPUP:
            # from a standstill, or towards a higher power: ramp from the present drive
            # (dOutputRampUpFunction starts at MIN_MOVEMENT_POWER only from 0); at or
            # above the power already: RUNNING at once, speeds unchanged
            if m.set_speed == 0 or (m.set_speed < speed if speed > 0 else m.set_speed > speed):
                m.set_speed, m.ramp_from, m.ramp_start = speed, m.drive, m.tacho_count
            else:
                state = RUNNING
        elif state == RUNNING:
            m.set_speed = m.drive = speed  # power 0 is HOLD for a tick, then RUNNING
        elif state == RAMPDOWN:
            # down to a power at or above the present one: RUNNING, speeds unchanged (from a
            # standstill that is RUNNING at power 0: the motor does not move)
            if (m.set_speed <= speed) if m.drive >= 0 else (m.set_speed >= speed):
                state = RUNNING
            else:
                m.set_speed, m.ramp_from, m.ramp_start = speed, m.drive, m.tacho_count
        m.run_state = state  # IDLE, or any other value as sent (the driver ignores it)

    @staticmethod
    def _set_limit(m: Motor, limit: int) -> None:
        """d_output.c dOutputSetTachoLimit: 0 runs forever; otherwise the target moves on
        from the previous target, in the direction of MotorSetSpeed (MotorTargetSpeed when
        the set speed is 0; negative when both are 0)."""
        m.limited = limit != 0
        if m.limited:
            forward = m.set_speed > 0 if m.set_speed else m.drive > 0
            m.target += limit if forward else -limit

    def reset_motor_position(self, port: int, relative: bool) -> None:
        m = self.motors[port]
        # zero at the counted position, so the counters keep whole-count differences
        if relative:
            m.block_zero = m.tacho_zero + m.tacho_count
        else:
            m.rotation_zero = m.tacho_zero + m.tacho_count

    def reset_all(self) -> None:
        """c_cmd.c cCmdResetDevices (program start and end): every field 0 with the
        reset-count flags, so counters and targets are 0, and the motors go IDLE and
        coast down from their speed (no MOTORON)."""
        for m in self.motors:
            m.power = m.mode = m.regulation_mode = m.turn_ratio = m.tacho_limit = 0
            m.run_state, m.limited, m.target = IDLE, False, 0
            m.tacho_zero = m.block_zero = m.rotation_zero = m.position

    # -- time ------------------------------------------------------------------

    def busy(self) -> bool:
        return any(m.moving for m in self.motors)

    def tick(self) -> None:
        """d_output.c dOutputCtrl: each motor's run state does its part, then it moves."""
        self._control()
        for m in self.motors:
            if m.run_state == IDLE:  # dOutputMotorIdleControl: coast, speeds decay
                m.drive, m.set_speed = _toward_zero(m.drive), _toward_zero(m.set_speed)
            self._move(m)

    def _control(self) -> None:
        """The run-state part of dOutputCtrl (ramps, limits, the sync pair)."""
        self._pair_sync()
        for m in self.motors:
            if m.run_state == RAMPUP:
                self._ramp_up(m)
            if m.run_state == RAMPDOWN:
                self._ramp_down(m)
            if m.run_state == RUNNING:
                self._limit_control(m)
        self._sync_limits()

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

    @staticmethod
    def _past(m: Motor, forward: bool) -> bool:
        return m.tacho_count >= m.target if forward else m.tacho_count <= m.target

    @staticmethod
    def _ramp(m: Motor, end: float) -> float:
        """The drive at this point of a ramp: linear in position from ``ramp_from`` at the
        start to ``end`` at the target (dOutputRampUp/DownFunction step it by one unit every
        (target - start) / (steps) counts)."""
        span = m.target - m.ramp_start
        done = 1.0 if span == 0 else min(1.0, max(0.0, (m.tacho_count - m.ramp_start) / span))
        return m.ramp_from + (end - m.ramp_from) * done

    def _ramp_up(self, m: Motor) -> None:
        """d_output.c dOutputRampUpFunction. The target is compared even without a limit
        (it is then stale), so a limit-0 ramp at or past it ends at once; at the end the
        drive is the set speed and the motor goes IDLE, coasting down from there."""
        forward = m.set_speed > 0
        start = m.ramp_from or math.copysign(MIN_MOVEMENT_POWER, m.set_speed or 1)
        if m.ramp_from == 0:
            m.ramp_from = start
        m.drive = self._ramp(m, m.set_speed)
        if self._past(m, forward):
            m.drive, m.run_state = m.set_speed, IDLE

    def _ramp_down(self, m: Motor) -> None:
        """d_output.c dOutputRampDownFunction: down to the set speed (to
        MIN_MOVEMENT_POWER when that is 0) at the target, never below MIN_MOVEMENT_POWER;
        at the target (stale without a limit) dOutputMotorReachedTachoLimit."""
        sign = 1.0 if m.drive > 0 else -1.0
        floor = max(abs(m.set_speed), MIN_MOVEMENT_POWER)
        m.drive = sign * max(abs(self._ramp(m, sign * floor)), MIN_MOVEMENT_POWER)
        if self._past(m, sign > 0):
            pair = self._pair_of(m)
            for motor in pair:
                self._reached(motor, synced=len(pair) > 1)

    @staticmethod
    def _reached(m: Motor, synced: bool = False) -> None:
        """d_output.c dOutputMotorReachedTachoLimit: IDLE; stopped dead when the set speed
        is 0, or always for a synchronized pair."""
        if synced or m.set_speed == 0:
            m.set_speed = m.drive = m.speed = 0.0
        m.run_state = IDLE

    def _pair_of(self, m: Motor) -> list[Motor]:
        """The motor and its sync partner (A+B before A+C before B+C), or the motor alone."""
        pair = [x for x in self.motors if _syncing(x)]
        return pair[:2] if m in pair[:2] and len(pair) > 1 else [m]

    def _limit_control(self, m: Motor) -> None:
        """d_output.c dOutputTachoLimitControl: a limited RUNNING motor goes IDLE at its
        target (regulation off, so it coasts past it); an unlimited one carries the target
        along with the count while it has a drive: the only time the target is re-based.
        A synchronized pair is checked together in _sync_limits; a motor in sync mode
        without a partner is not checked at all (dOutputSyncTachoLimitControl finds no
        pair and does nothing)."""
        if not m.limited:
            if m.drive != 0:
                m.target = m.tacho_count
        elif (not _syncing(m) and m.set_speed  # a sync motor without a partner: no check
              and self._past(m, m.set_speed > 0)):
            m.run_state = IDLE

    def _sync_limits(self) -> None:
        """d_output.c dOutputSyncTachoLimitControl for a limited pair RUNNING in sync: turn 0
        stops both when either reaches its target; otherwise the motor that turns less is
        tested and its count and target are copied to the other."""
        pair = [m for m in self.motors if _syncing(m)][:2]
        if len(pair) < 2 or not pair[0].limited or pair[0].run_state != RUNNING:
            return
        first, second = pair
        if first.turn_ratio == 0:
            if first.set_speed and any(self._past(m, first.set_speed > 0) for m in pair):
                first.run_state = second.run_state = IDLE
            return
        lead, other = (first, second) if first.factor >= second.factor else (second, first)
        if self._past(lead, lead.set_speed > 0):
            lead.run_state = other.run_state = IDLE
            other.tacho_zero = other.position - lead.tacho_count  # copies TachoCount
            other.target = lead.target

    def _move(self, m: Motor) -> None:
        regulated = m.mode & Mode.REGULATED and m.regulation_mode in (SPEED, SYNC)
        volts = 1.0 if regulated else self.battery_mv / NOMINAL_MV
        # HOLD (regulated) keeps the position; BRAKE shorts the motor (run/brake PWM); float
        # (neither) lets it run down by itself. In IDLE the driver coasts whatever the mode.
        stopped = m.run_state == RUNNING and m.drive == 0
        hold = stopped and m.mode & Mode.MOTORON and m.mode & (Mode.REGULATED | Mode.BRAKE)
        want = 0.0 if hold else m.drive * m.factor * DEG_PER_POWER * volts
        m.speed += (want - m.speed) * (0.5 if hold else TICK / RESPONSE)
        if want == 0.0 and abs(m.speed) < 1.0:
            m.speed = 0.0
        m.position += m.speed * TICK
        self.battery_mv -= DRAIN_MV_PER_POWER_S * abs(m.drive * m.factor) * TICK


def _syncing(m: Motor) -> bool:
    return (m.regulation_mode == SYNC and bool(m.mode & Mode.REGULATED)
            and bool(m.mode & Mode.MOTORON) and m.run_state != IDLE)
