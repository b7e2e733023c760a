"""The input module (c_input) and the low-speed I2C channels (c_lowspeed).

Each port has a type and a mode, data that stays invalid for a while after the
type changes (20 ms; 300 ms for sound, 400 ms for colour types), and a value
from the scripted environment: the raw 10-bit A/D reading a test sets (or a
function of time). LS ports run the firmware's state machine: LSWRITE starts a
transaction that is pending (0x20) for as long as the bits take on the wire,
then the received bytes pile up in a 16-byte buffer that LSREAD drains.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from ..protocol.enums import MODEMASK, SensorMode, SensorType

ADC_MAX = 1023
TOUCH_PRESSED, TOUCH_RELEASED = 183, 1023
THRESHOLD_FALSE = ADC_MAX * 45 // 100  # c_input.h: above it a reading is false, else true
LS_BUFFER = 16
LS_TYPES = (SensorType.LOWSPEED, SensorType.LOWSPEED_9V)
SOUND_TYPES = (SensorType.SOUND_DB, SensorType.SOUND_DBA)
COLOUR_TYPES = tuple(range(SensorType.COLORFULL, SensorType.COLORNONE + 1))
LS_BYTE_TIME = 0.0005  # s per byte on the bit-banged bus (~43 us a bit, 9 bits + gaps)
LS_OVERHEAD = 0.001  # s: one scheduler tick to start and one to finish

# Status bytes (protocol/status.py) the LS state machine answers with.
OK, PENDING, BUS_ERROR, OUT_OF_RANGE, NOT_READY, BAD_SIZE = 0x00, 0x20, 0xDD, 0xC0, 0xE0, 0xED

Raw = int | Callable[[float], int]


class I2CDevice:
    """A device on an LS bus: registers read and written with auto-increment."""

    address = 0x02
    needs_9v = True

    def __init__(self) -> None:
        self.registers = bytearray(256)

    def write(self, register: int, data: bytes) -> None:
        for i, b in enumerate(data):
            self.registers[(register + i) & 0xFF] = b

    def read(self, register: int, count: int) -> bytes:
        return bytes(self.registers[(register + i) & 0xFF] for i in range(count))


class Ultrasonic(I2CDevice):
    """The LEGO ultrasonic sensor: ("LEGO", "Sonar"), distance in cm at 0x42."""

    # Identity strings by the address a host reads them from. The sensor answers each with
    # its own NUL-padded string: as registers, 0x10 "Sonar" (8 bytes) and 0x14 overlap.
    INFO = {0x00: b"V1.0", 0x08: b"LEGO", 0x10: b"Sonar", 0x14: b"10E-2m"}

    def __init__(self, distance_cm: int = 255) -> None:
        super().__init__()
        self.write(0x41, b"\x02")  # continuous measurement
        self.distance_cm = distance_cm

    def read(self, register: int, count: int) -> bytes:
        if register in self.INFO:
            return self.INFO[register].ljust(count, b"\0")[:count]
        return super().read(register, count)

    @property
    def distance_cm(self) -> int:
        return self.registers[0x42]

    @distance_cm.setter
    def distance_cm(self, cm: int) -> None:
        self.write(0x42, bytes([max(0, min(255, int(cm)))] + [255] * 7))


@dataclass
class InputPort:
    sensor_type: int = SensorType.NO_SENSOR
    sensor_mode: int = SensorMode.RAWMODE
    invalid_until: float = 0.0
    raw: Raw = ADC_MAX
    transitions: int = 0
    pressed: bool = False
    # LS channel
    device: I2CDevice | None = None
    ls_state: str = "idle"  # idle | busy | error
    ls_done_at: float = 0.0
    ls_job: tuple[bytes, int] = (b"", 0)
    ls_buffer: bytearray = field(default_factory=bytearray)


class Inputs:
    def __init__(self) -> None:
        self.ports = [InputPort() for _ in range(4)]

    # -- the environment a test scripts ---------------------------------------

    def set_raw(self, port: int, raw: Raw, now: float = 0.0) -> None:
        self.ports[port].raw = raw
        self._sample(self.ports[port], now)

    def set_touch(self, port: int, pressed: bool, now: float = 0.0) -> None:
        self.set_raw(port, TOUCH_PRESSED if pressed else TOUCH_RELEASED, now)

    def set_light(self, port: int, percent: float, now: float = 0.0) -> None:
        # the raw reading whose PCTFULLSCALE value is ``percent`` (rounded down, as scaled)
        self.set_raw(port, ADC_MAX - math.ceil(ADC_MAX * percent / 100), now)

    def attach(self, port: int, device: I2CDevice | None) -> None:
        self.ports[port].device = device

    # -- commands --------------------------------------------------------------

    def set_input_mode(self, port: int, sensor_type: int, sensor_mode: int, now: float) -> None:
        p = self.ports[port]
        if sensor_type != p.sensor_type:
            delay = 0.3 if sensor_type in SOUND_TYPES else 0.4 if sensor_type in COLOUR_TYPES \
                else 0.02
            p.ls_state, p.ls_buffer = "idle", bytearray()
        else:
            delay = 0.001  # a mode-only change is invalid for one tick
        p.sensor_type, p.sensor_mode = sensor_type, sensor_mode
        p.invalid_until = now + delay
        p.transitions = 0

    def reset_input_scaled_value(self, port: int) -> None:
        p = self.ports[port]
        p.transitions = 0  # the counter modes' SensorValue

    def values(self, port: int, now: float) -> dict[str, int]:
        p = self.ports[port]
        raw = self._sample(p, now)
        normalized = 0 if p.sensor_type in LS_TYPES else raw
        scaled = self._scale(p, normalized)
        return {"port": port, "valid": int(now >= p.invalid_until), "calibrated": 0,
                "sensor_type": p.sensor_type, "sensor_mode": p.sensor_mode,
                "raw_value": raw if p.sensor_type not in LS_TYPES else 0,
                "normalized_value": normalized, "scaled_value": scaled,
                "calibrated_value": normalized}

    def reset_all(self, now: float = 0.0) -> None:
        """Program start and end: every input back to NO_SENSOR/RAW, LS buffers cleared.

        The data is invalid until c_input has run again: 20 ms after a type change,
        one tick otherwise (c_input.c clears InvalidData by itself).
        """
        for port, p in enumerate(self.ports):
            self.set_input_mode(port, SensorType.NO_SENSOR, SensorMode.RAWMODE, now)
            p.ls_state, p.ls_buffer = "idle", bytearray()

    # -- scaling (c_input.c cInputCalcSensorValue, simplified) -----------------

    @staticmethod
    def _raw(p: InputPort, now: float) -> int:
        raw = p.raw(now) if callable(p.raw) else p.raw
        return max(0, min(ADC_MAX, int(raw)))

    def _sample(self, p: InputPort, now: float) -> int:
        """Read the port: track boolean state, count transitions; the raw value."""
        raw = self._raw(p, now)
        # cInputCalcSensorValue (slope 0): false above THRESHOLD_FALSE, else below
        # THRESHOLD_TRUE (55 %) true, which every reading not above 45 % is.
        pressed = raw <= THRESHOLD_FALSE
        if pressed != p.pressed:
            p.transitions += 1
        p.pressed = pressed
        return raw

    @staticmethod
    def _scale(p: InputPort, normalized: int) -> int:
        mode = p.sensor_mode & MODEMASK
        if mode == SensorMode.BOOLEANMODE:
            return int(p.pressed)
        if mode == SensorMode.TRANSITIONCNTMODE:
            return p.transitions
        if mode == SensorMode.PERIODCOUNTERMODE:
            return p.transitions // 2
        if mode == SensorMode.PCTFULLSCALEMODE:
            return (ADC_MAX - normalized) * 100 // ADC_MAX
        if mode == SensorMode.CELSIUSMODE:  # tenths of a degree
            return (normalized - 200) * 10 // 27
        if mode == SensorMode.FAHRENHEITMODE:
            return (normalized - 200) * 10 // 27 * 9 // 5 + 320
        if mode == SensorMode.ANGLESTEPSMODE:
            return p.transitions
        return normalized

    # -- low speed -------------------------------------------------------------

    def _ls_ready(self, p: InputPort, now: float) -> bool:
        return p.sensor_type in LS_TYPES and now >= p.invalid_until

    def ls_write(self, port: int, tx_data: bytes, rx_data_length: int, now: float) -> int:
        p = self.ports[port]
        if len(tx_data) > LS_BUFFER or rx_data_length > LS_BUFFER:
            return BAD_SIZE
        if not self._ls_ready(p, now) or p.ls_state == "busy":
            return NOT_READY
        p.ls_state, p.ls_job = "busy", (bytes(tx_data), rx_data_length)
        p.ls_done_at = now + LS_OVERHEAD + LS_BYTE_TIME * (len(tx_data) + rx_data_length)
        return OK

    def ls_status(self, port: int, now: float) -> int:
        p = self.ports[port]
        if not self._ls_ready(p, now):
            return NOT_READY
        return {"idle": OK, "busy": PENDING, "error": BUS_ERROR}[p.ls_state]

    def ls_read(self, port: int, now: float) -> tuple[int, bytes]:
        status = self.ls_status(port, now)
        p = self.ports[port]
        if status != OK:
            return status, b""
        data, p.ls_buffer = bytes(p.ls_buffer), bytearray()
        return OK, data

    def tick(self, now: float) -> None:
        for p in self.ports:
            if p.ls_state == "busy" and now >= p.ls_done_at:
                self._transfer(p)

    @staticmethod
    def _transfer(p: InputPort) -> None:
        tx, rx_count = p.ls_job
        device = p.device
        if (not tx or device is None or tx[0] != device.address
                or (device.needs_9v and p.sensor_type != SensorType.LOWSPEED_9V)):
            p.ls_state = "error"  # no acknowledge after the retries: bus error
            return
        register = tx[1] if len(tx) > 1 else 0
        if len(tx) > 2:
            device.write(register, tx[2:])
        if rx_count:
            p.ls_buffer += device.read(register, rx_count)
            del p.ls_buffer[:-LS_BUFFER]  # a 16-byte ring: the oldest bytes go
        p.ls_state = "idle"

    def ls_busy(self) -> bool:
        return any(p.ls_state == "busy" for p in self.ports)
