"""The input module (c_input) and the low-speed I2C channels (c_lowspeed).

Each port has a type and a mode, data that stays invalid for a while after the
type changes (20 ms; 300 ms for sound types; 400 ms for colour types, which stay
invalid for as long as no colour sensor is attached), and a value from the scripted
environment:
the raw 10-bit A/D reading a test sets (or a function of time). The values are
computed as LEGO 1.29 ``c_input.c`` computes them, and kept: a port whose type
computes nothing (NO_SENSOR, LS, colour) reports what it last had. The
environment is sampled when it is set and when a value is read, so counters see
every change a test makes. LS ports run the firmware's state machine: LSWRITE
starts a transaction that is pending (0x20) for as long as the bits take on the
wire, then the received bytes go into a 16-byte ring that LSREAD drains.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from ..protocol.enums import MODEMASK, SensorMode, SensorType
from ..protocol.status import Status
from ..protocol.vocab import COLOR_TYPES, ULTRASONIC_DISTANCE

ADC_MAX = 1023  # c_input.h ACTUAL_AD_RES and SENSOR_RESOLUTION
TOUCH_PRESSED, TOUCH_RELEASED = 183, 1023
THRESHOLD_FALSE = ADC_MAX * 45 // 100  # c_input.h: above it a reading is false
THRESHOLD_TRUE = ADC_MAX * 55 // 100  # below it true (so every reading up to 460 is)
DEBOUNCE = 0.100  # s: c_input.h DEBOUNCERELOAD ticks after a counted edge
SLOPEMASK = 0x1F
LS_BUFFER = 16  # c_lowspeed.iom SIZE_OF_LSBUF
LS_TYPES = (SensorType.LOWSPEED, SensorType.LOWSPEED_9V)
SOUND_TYPES = (SensorType.SOUND_DB, SensorType.SOUND_DBA)
COLOUR_TYPES = COLOR_TYPES
INVALID_S = {**{t: 0.3 for t in SOUND_TYPES}, **{t: 0.4 for t in COLOUR_TYPES}}
INVALID_NORMAL_S = 0.020  # c_input.c INVALID_RELOAD_NORMAL ticks
LS_BYTE_TIME = 0.0005  # s per byte on the bit-banged bus (~43 us a bit, 9 bits + gaps)
LS_OVERHEAD = 0.001  # s: one scheduler tick to start and one to finish

# c_input.c cInputCalcFullScale per type: (zero offset, percent of full scale, inverted);
# the macros worked out with the firmware's integer arithmetic (VCC_SENSOR / AD_MAX = 4).
FULL_SCALE = {
    SensorType.REFLECTION: (476, 41, True),  # REFLECTIONSENSORMIN, ...PCTDYN
    SensorType.LIGHT_ACTIVE: (200, 68, True),  # NEWLIGHTSENSORMIN, ...PCTDYN
    SensorType.LIGHT_INACTIVE: (200, 68, True),
    SensorType.SOUND_DB: (162, 83, True),  # NEWSOUNDSENSORMIN, ...PCTDYN
    SensorType.SOUND_DBA: (162, 83, True),
}
# types whose values c_input computes from the A/D reading (cInputCalcSensorValues);
# TEMPERATURE's conversion table and CUSTOM's scaling (0 % full scale) are not modelled
COMPUTED = (SensorType.SWITCH, SensorType.TEMPERATURE, SensorType.ANGLE, SensorType.CUSTOM,
            *FULL_SCALE)

# Status bytes (protocol/status.py) the LS state machine answers with.
OK, PENDING, BUS_ERROR, OUT_OF_RANGE, NOT_READY, BAD_SIZE = (
    Status.SUCCESS, Status.PENDING_COMMUNICATION, Status.BUS_ERROR, Status.OUT_OF_RANGE,
    Status.CHANNEL_BUSY, Status.ILLEGAL_SIZE)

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
        return self.registers[ULTRASONIC_DISTANCE]

    @distance_cm.setter
    def distance_cm(self, cm: int) -> None:
        self.write(ULTRASONIC_DISTANCE, bytes([max(0, min(255, int(cm)))] + [255] * 7))


# c_input.c COLORSENSORBGMIN and COLORSENSORBGPCTDYN: the full-scale of a colour reading
# (the ARM's A/D, 3.3 V; not inverted), worked out in the firmware's integer arithmetic
COLOUR_ZERO = 214 // (3300 // ADC_MAX)  # 71
COLOUR_PCT = (ADC_MAX - COLOUR_ZERO) * 100 // ADC_MAX  # 93
RED, GREEN, BLUE, BLANK = range(4)  # c_input.iom: the order of a colour sensor's readings
LAMPS = {SensorType.COLORRED: RED, SensorType.COLORGREEN: GREEN, SensorType.COLORBLUE: BLUE,
         SensorType.COLORNONE: BLANK}
# A/D readings (red, green, blue lamp lit; none lit) off surfaces, for tests and the default
SURFACES = {"white": (620, 620, 620, 100), "black": (140, 140, 140, 90),
            "red": (600, 180, 160, 100), "green": (200, 520, 260, 100),
            "blue": (170, 250, 600, 100), "yellow": (640, 560, 200, 100)}


class ColourSensor:
    """The NXT 2.0 colour sensor: what it reads off the surface before it (A/D values with
    each lamp lit and with none, ``see``). Its factory calibration is modelled as unity: the
    firmware's 16.16 factors (c_input.c cInputCalibrateColor) all 1.0."""

    def __init__(self, surface: str = "white") -> None:
        self.ad = SURFACES[surface]

    def see(self, surface: str | tuple[int, int, int, int]) -> None:
        self.ad = SURFACES[surface] if isinstance(surface, str) else tuple(
            max(0, min(ADC_MAX, int(v))) for v in surface)

    def calibrated(self) -> tuple[int, int, int, int]:
        """c_input.c cInputCalibrateColor (unity factors): each colour above the ambient
        reading, the ambient one on the colour full scale."""
        blank = self.ad[BLANK]
        return (*(max(v - blank, 0) for v in self.ad[:BLANK]), _colour_scale(blank))


def classify(red: int, green: int, blue: int, blank: int) -> int:
    """c_input.c cInputCalcSensorValues, COLORFULL: the colour number (COLORS) of calibrated
    readings, by the firmware's decision tree: the dominant channel first, then its
    darkness thresholds (with the ambient reading), then the mixes it tells apart."""
    black, white = 1, 6
    if red > blue and red > green:  # red dominant: black, yellow, red or white
        if red < 65 or (blank < 40 and red < 110):
            return black
        if blue + (blue >> 2) + (blue >> 3) < green and green << 1 > red:
            return 4  # yellow
        if (green << 1) - (green >> 2) < red:
            return 5  # red
        dark = blue < 70 or green < 70 or (blank < 140 and red < 140)
        return black if dark else white
    if green > blue:  # green dominant: black, yellow, green or white
        if green < 40 or (blank < 30 and green < 70):
            return black
        if blue << 1 < red:
            return 4
        if red + (red >> 2) < green or blue + (blue >> 2) < green:
            return 3  # green
        dark = red < 70 or blue < 70 or (blank < 140 and green < 140)
        return black if dark else white
    if blue < 48 or (blank < 25 and blue < 85):  # blue dominant: black, blue or white
        return black
    if ((red * 48 >> 5 < blue and green * 48 >> 5 < blue)
            or red * 58 >> 5 < blue or green * 58 >> 5 < blue):
        return 2  # blue
    if red < 60 or green < 60 or (blank < 110 and blue < 120):
        return black
    return 2 if red + (red >> 3) < blue or green + (green >> 3) < blue else white


def _colour_scale(ad: int) -> int:
    """c_input.c cInputCalcFullScale with the colour sensor's zero and range."""
    return min(max(ad - COLOUR_ZERO, 0) * 100 // COLOUR_PCT, ADC_MAX)


@dataclass
class InputPort:
    sensor_type: int = SensorType.NO_SENSOR
    sensor_mode: int = SensorMode.RAWMODE
    invalid_until: float = 0.0  # the end of a type change's InvalidTimer
    raw: Raw = ADC_MAX  # the environment: what the A/D converter reads
    # the IO map's values (c_input.iom), kept between computations
    ad_raw: int = 0
    sensor_raw: int = 0  # "normalized"
    sensor_value: int = 0  # "scaled"
    boolean: bool = False
    debounce_until: float = 0.0
    edges: int = 0
    colour: ColourSensor | None = None  # plugged in (a colour type needs one to be valid)
    # LS channel
    device: I2CDevice | None = None
    ls_state: str = "idle"  # idle | busy | error
    ls_done_at: float = 0.0
    ls_job: tuple[bytes, int] = (b"", 0)
    ring: bytearray = field(default_factory=lambda: bytearray(LS_BUFFER))
    ring_in: int = 0
    ring_out: int = 0

    def valid(self, now: float) -> bool:
        """c_input.c: a colour type without a sensor stays SENSOROFF, its InvalidTimer
        reloaded every tick; with one, valid once the timer of the type change ran out."""
        if self.sensor_type in COLOUR_TYPES and self.colour is None:
            return False
        return now >= self.invalid_until

    @property
    def bytes_ready(self) -> int:
        """c_cmd.c cCmdLSCalcBytesReady: InPtr - OutPtr around the ring, so 16 unread
        bytes count as 0 (LEGO 1.29)."""
        return (self.ring_in - self.ring_out) % LS_BUFFER

    def take(self, count: int) -> bytes:
        """The next ``count`` received bytes, out of the ring."""
        data = bytes(self.ring[(self.ring_out + i) % LS_BUFFER] for i in range(count))
        self.ring_out = (self.ring_out + count) % LS_BUFFER
        return data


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
        """The raw reading whose light-sensor percentage (PCTFULLSCALE) is ``percent``."""
        target = max(0, min(100, int(percent)))
        raw = next(r for r in range(ADC_MAX + 1)
                   if _percent(_normalize(SensorType.LIGHT_ACTIVE, r)) <= target)
        self.set_raw(port, raw, now)

    def attach(self, port: int, device: I2CDevice | None) -> None:
        self.ports[port].device = device

    def plug_colour(self, port: int, sensor: ColourSensor | None) -> None:
        self.ports[port].colour = sensor

    # -- commands --------------------------------------------------------------

    def set_input_mode(self, port: int, sensor_type: int, sensor_mode: int, now: float) -> None:
        """SETINPUTMODE sets InvalidData; c_input.c cInputCtrl runs in the same tick. A type
        change starts a new wait (20 ms, sound 300 ms; colour: until a colour sensor
        answers) and clears the edge counters; the same type clears InvalidData at once
        unless a wait is running, which it does not cut short. SensorValue and the LS
        buffers are never reset here."""
        p = self.ports[port]
        if sensor_type != p.sensor_type:
            p.invalid_until = now + INVALID_S.get(sensor_type, INVALID_NORMAL_S)
            p.debounce_until, p.edges = 0.0, 0  # cInputCtrl: clear the type's variables
            if p.ls_state == "busy" and sensor_type not in LS_TYPES:
                p.ls_state = "error"  # c_lowspeed.c cLowSpeedCtrl: channel not ready
        p.sensor_type, p.sensor_mode = sensor_type, sensor_mode

    def reset_input_scaled_value(self, port: int) -> None:
        self.ports[port].sensor_value = 0  # c_cmd.c RC_RESET_IN_VAL: SensorValue only

    def values(self, port: int, now: float) -> dict[str, int]:
        p = self.ports[port]
        self._sample(p, now)
        return {"port": port, "valid": int(p.valid(now)), "calibrated": 0,
                "sensor_type": p.sensor_type, "sensor_mode": p.sensor_mode,
                "raw_value": p.ad_raw, "normalized_value": p.sensor_raw,
                "scaled_value": p.sensor_value, "calibrated_value": p.sensor_raw}

    def reset_all(self, now: float = 0.0) -> None:
        """c_cmd.c cCmdResetDevices (program start and end): NO_SENSOR/RAW, values 0,
        InvalidData set (c_input then applies the type-change rule), and each LS channel's
        buffers emptied with a running transaction abandoned."""
        for port, p in enumerate(self.ports):
            self.set_input_mode(port, SensorType.NO_SENSOR, SensorMode.RAWMODE, now)
            p.ad_raw = p.sensor_raw = p.sensor_value = 0
            p.ring_in = p.ring_out = 0
            p.ls_state = "idle"

    # -- c_input.c cInputCalcSensorValues / cInputCalcSensorValue -------------

    @staticmethod
    def _raw(p: InputPort, now: float) -> int:
        raw = p.raw(now) if callable(p.raw) else p.raw
        return max(0, min(ADC_MAX, int(raw)))

    def _sample(self, p: InputPort, now: float) -> None:
        """One computation of the port's values, as c_input does every tick while the
        data is valid and the type computes anything."""
        if not p.valid(now):
            return
        if p.sensor_type in COLOUR_TYPES:
            self._sample_colour(p, now)
            return
        if p.sensor_type not in COMPUTED:
            return
        p.ad_raw = self._raw(p, now)
        new = _normalize(p.sensor_type, p.ad_raw)
        present = _boolean(new, p.sensor_raw, p.sensor_mode & SLOPEMASK, p.boolean)
        p.sensor_raw = new
        mode = p.sensor_mode & MODEMASK
        counting = mode in (SensorMode.TRANSITIONCNTMODE, SensorMode.PERIODCOUNTERMODE)
        if counting and now >= p.debounce_until and present != p.boolean:
            p.debounce_until = now + DEBOUNCE  # edges within it are not counted
            if mode == SensorMode.TRANSITIONCNTMODE:
                p.sensor_value += 1
            else:  # a period: two edges, ending released
                p.edges += 1
                if p.edges > 1 and not present:
                    p.edges, p.sensor_value = 0, p.sensor_value + 1
        elif not counting and mode != SensorMode.ANGLESTEPSMODE:  # RCX rotation: not modelled
            p.sensor_value = _scale(mode, new, present)
        p.boolean = present

    def _sample_colour(self, p: InputPort, now: float) -> None:
        """c_input.c cInputCalcSensorValues for the colour types: COLORFULL puts the colour
        seen in SensorValue (ADRaw and SensorRaw of the port are left alone; the per-colour
        values live in the Colors IO map); a lamp type reads the A/D with that lamp lit (or
        none) into ADRaw, scales it (cInputCalcFullScale, colour range) and computes
        SensorValue in the port's mode (cInputCalcSensorValue)."""
        assert p.colour is not None
        if p.sensor_type == SensorType.COLORFULL:
            p.sensor_value = classify(*p.colour.calibrated())
            return
        p.ad_raw = p.colour.ad[LAMPS[SensorType(p.sensor_type)]]
        new = _colour_scale(p.ad_raw)
        present = _boolean(new, p.sensor_raw, p.sensor_mode & SLOPEMASK, p.boolean)
        p.sensor_raw, p.boolean = new, present
        mode = p.sensor_mode & MODEMASK
        if mode not in (SensorMode.TRANSITIONCNTMODE, SensorMode.PERIODCOUNTERMODE,
                        SensorMode.ANGLESTEPSMODE):  # a lamp's counting modes: not modelled
            p.sensor_value = _scale(mode, new, present)

    # -- low speed (c_cmd.c cCmdLS*, c_lowspeed.c) ---------------------------------

    def _ls_ready(self, p: InputPort, now: float) -> bool:
        return p.sensor_type in LS_TYPES and p.valid(now)

    def ls_write(self, port: int, tx_data: bytes, rx_data_length: int, now: float) -> int:
        """c_cmd.c cCmdLSWrite: accepted if (LS, valid and IDLE) or in ERROR: the missing
        parentheses accept any port in ERROR, whatever its type."""
        p = self.ports[port]
        if len(tx_data) > LS_BUFFER or rx_data_length > LS_BUFFER:
            return BAD_SIZE
        if not ((self._ls_ready(p, now) and p.ls_state == "idle") or p.ls_state == "error"):
            return NOT_READY
        p.ls_state, p.ls_job = "busy", (bytes(tx_data), rx_data_length)
        p.ls_done_at = now + LS_OVERHEAD + LS_BYTE_TIME * (len(tx_data) + rx_data_length)
        if p.sensor_type not in LS_TYPES:
            p.ls_state = "error"  # cLowSpeedCtrl LOWSPEED_INIT, later in the same tick
        return OK

    def ls_status(self, port: int, now: float) -> int:
        """c_cmd.c cCmdLSCheckStatus."""
        p = self.ports[port]
        if not self._ls_ready(p, now):
            return NOT_READY
        return {"idle": OK, "busy": PENDING, "error": BUS_ERROR}[p.ls_state]

    def ls_read(self, port: int, now: float) -> tuple[int, bytes, int]:
        """RC_LS_READ: (status, data, count). The count is reported whatever the status;
        the bytes are read (and the status becomes 0) unless the status is an error."""
        status, p = self.ls_status(port, now), self.ports[port]
        count = p.bytes_ready
        if status >= 0x80 or count == 0:
            return status, b"", count
        return OK, p.take(count), count

    def tick(self, now: float) -> None:
        for p in self.ports:
            if p.ls_state == "busy" and now >= p.ls_done_at:
                self._transfer(p)

    @staticmethod
    def _transfer(p: InputPort) -> None:
        tx, rx_count = p.ls_job
        device = p.device
        if (p.sensor_type not in LS_TYPES or not tx or device is None
                or tx[0] != device.address
                or (device.needs_9v and p.sensor_type != SensorType.LOWSPEED_9V)):
            p.ls_state = "error"  # no acknowledge after the retries: bus error
            return
        register = tx[1] if len(tx) > 1 else 0
        if len(tx) > 2:
            device.write(register, tx[2:])
        for b in device.read(register, rx_count) if rx_count else b"":
            p.ring[p.ring_in] = b  # c_lowspeed.c: appended around the ring, never refused
            p.ring_in = (p.ring_in + 1) % LS_BUFFER
        p.ls_state = "idle"

    def ls_busy(self) -> bool:
        return any(p.ls_state == "busy" for p in self.ports)


def _normalize(sensor_type: int, raw: int) -> int:
    """c_input.c cInputCalcFullScale for the types that have one; the raw value else."""
    if sensor_type not in FULL_SCALE:
        return raw
    zero, pct, inverted = FULL_SCALE[sensor_type]
    value = min(max(raw - zero, 0) * 100 // pct, ADC_MAX)
    return ADC_MAX - value if inverted else value


def _boolean(new: int, old: int, slope: int, previous: bool) -> bool:
    """c_input.c cInputCalcSensorValue: absolute thresholds with slope 0, else a change of
    more than ``slope`` counts; where neither decides, the firmware reads an uninitialized
    variable (unknown): the previous value is kept."""
    if slope == 0:
        return False if new > THRESHOLD_FALSE else True if new < THRESHOLD_TRUE else previous
    if new > ADC_MAX - slope:
        return False
    if new < slope:
        return True
    delta = old - new
    return False if -delta > slope else True if delta > slope else previous


def _percent(normalized: int) -> int:
    return normalized * 100 // ADC_MAX


def _scale(mode: int, normalized: int, present: bool) -> int:
    """SensorValue in the modes that compute it afresh (c_input.c cInputCalcSensorValue)."""
    if mode == SensorMode.BOOLEANMODE:
        return int(present)
    if mode == SensorMode.PCTFULLSCALEMODE:
        return _percent(normalized)
    celsius = normalized * 900 // ADC_MAX - 200  # tenths of a degree
    if mode == SensorMode.CELSIUSMODE:
        return celsius
    if mode == SensorMode.FAHRENHEITMODE:
        # (180 * (ULONG)value) / 100 + 320 in 32 bits, stored in a signed 16-bit word
        value = ((180 * (celsius & 0xFFFFFFFF)) & 0xFFFFFFFF) // 100 + 320
        return (value & 0xFFFF) - (0x10000 if value & 0x8000 else 0)
    return normalized  # RAWMODE
