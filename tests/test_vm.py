"""The .rxe virtual machine (bridge/sim/vm), running NXC programs compiled by nbc.

Each program runs on a SimBrick with a ManualClock and is observed only from outside,
as a client of a real brick would: its messages by MESSAGEREAD, motors and sensors by
GETOUTPUTSTATE / GETINPUTVALUES, the screen through Display.mod's IO map. Expected
values come from the firmware source (research rxe.md §8, test plan T1-T10).
"""

from __future__ import annotations

from functools import cache
from typing import Any

import pytest

from nxtfleet.bridge.protocol import EmptyMailboxError, command, decode_reply, encode_request
from nxtfleet.bridge.sim import flash as fl
from nxtfleet.bridge.sim.brick import SimBrick
from nxtfleet.bridge.sim.clock import ManualClock
from nxtfleet.bridge.sim.system import DISPLAY_ID
from nxtfleet.bridge.sim.vm import BUDGET, Prog, RxeProgram, Status, nbc, parse

pytestmark = pytest.mark.skipif(nbc.find() is None, reason=nbc.MISSING)


@cache
def compiled(source: str, options: tuple[str, ...] = ()) -> bytes:
    return nbc.compile_nxc(source, options=options)


class Run:
    """An NXC program in a simulated brick's flash as prog.rxe, started by STARTPROGRAM,
    on a clock that moves only when told."""

    def __init__(self, source: str, *, budget: int = BUDGET, start: bool = True,
                 options: tuple[str, ...] = (), **brick: Any) -> None:
        self.data = compiled(source, options)
        self.clock = ManualClock()
        self.brick = SimBrick("VM", clock=self.clock, program_start_delay=0, budget=budget,
                              programs={"prog.rxe": self.data}, **brick)
        self.flash = self.brick.system.flash
        self.drained: dict[int, list[str]] = {box: [] for box in range(10, 20)}
        if start:
            self.call("start_program", file_name="prog.rxe")

    @property
    def program(self) -> RxeProgram | None:
        """The program the brick ran last (it stays for a look after its end)."""
        return self.brick.runner.last

    # -- time ---------------------------------------------------------------------

    def run(self, seconds: float, step: float = 0.001) -> None:
        """Let ``seconds`` pass in steps, the brick catching up after each; response boxes
        are drained after each step, as a host must (a program's end destroys its queues
        in the next tick)."""
        for _ in range(round(seconds / step)):
            self.clock.advance(step)
            self.brick.advance()
            self._drain()

    def _drain(self) -> None:
        if self.brick.runner.program is None:
            return
        for box in range(10, 20):
            if self.brick.mailboxes[box]:
                self.drained[box].extend(self._read(box))

    def run_until(self, done: Any, timeout: float = 5.0, step: float = 0.001) -> None:
        for _ in range(round(timeout / step)):
            if done():
                return
            self.run(step, step)
        raise AssertionError(f"not done after {timeout} s of simulated time")

    # -- a client's view ----------------------------------------------------------

    def call(self, name: str, **fields: Any) -> dict[str, Any]:
        reply = self.brick.handle(encode_request(name, reply=True, **fields))
        assert reply is not None
        return decode_reply(command(name), reply)

    def messages(self, box: int) -> list[str]:
        """Every message of response box ``box`` so far, oldest first: those drained while
        the program ran, then those still waiting (MESSAGEREAD)."""
        out, self.drained[box] = self.drained.get(box, []), []
        return out + (self._read(box) if self.brick.runner.program is not None else [])

    def _read(self, box: int) -> list[str]:
        out = []
        while True:
            try:
                reply = self.call("message_read", remote_inbox=box, local_inbox=0, remove=True)
            except EmptyMailboxError:
                return out
            out.append(reply["message"].decode("latin-1"))

    def send(self, inbox: int, text: str) -> None:
        self.call("message_write", inbox=inbox, message=text)

    def motor(self, port: int) -> dict[str, Any]:
        return self.call("get_output_state", port=port)

    def sensor(self, port: int) -> dict[str, Any]:
        return self.call("get_input_values", port=port)

    def screen(self) -> bytes:
        """Display.mod's Normal[8][100], read with READ IO MAP from offset 119 in 32-byte
        chunks as nxt-python's screenshot does."""
        return b"".join(self.call("read_io_map", module_id=DISPLAY_ID, offset=offset,
                                  bytes_to_read=min(32, 919 - offset))["data"]
                        for offset in range(119, 919, 32))

    def handles_open(self) -> list[int]:
        """The loader's handles in use (the program's own file while it runs)."""
        return [h for h, handle in enumerate(self.flash.handles) if handle.status != fl.FREE]

    @property
    def state(self) -> Prog:
        assert self.program is not None and self.program.vm is not None
        return self.program.vm.state


def results(source: str, boxes: range = range(10, 20), seconds: float = 0.2) -> dict[int, list]:
    """Run a program that reports by SendMessage and return each box's messages."""
    run = Run(source)
    run.run(seconds, step=0.01)
    assert run.program is not None and run.program.error is None, run.program.error
    return {box: run.messages(box) for box in boxes}


IDLE = "  while (true) Wait(1000);\n}\n"
SAY = "void say(byte box, string s) { SendMessage(box, s); }\n"  # SendMessage is a macro
# a subroutine that several tasks call must be safecall (nbc wraps it in a mutex)
SAFE_SAY = "safecall " + SAY


# -- arithmetic and comparisons (T1) ---------------------------------------------------

def test_integer_arithmetic_follows_the_firmware() -> None:
    got = results(SAY + """task main() {
  long a = -7, b = 2, z = 0;
  say(10, NumToStr(a / b)); say(10, NumToStr(a % b));
  say(10, NumToStr(a / z)); say(10, NumToStr(a % z));
  byte c = 200; c = c + 100; say(11, NumToStr(c));
  int i = 32767; i = i + 1; say(11, NumToStr(i));
  unsigned int u = 5; say(11, NumToStr(u > -1));
  unsigned long big = 4294967295; say(12, NumToStr(big));
  long m = -2147483647; m = m - 1; say(12, NumToStr(m)); m = m - 1;
  say(12, NumToStr(m));
""" + IDLE)
    # x/0 = 0 and x%0 = x (cCmdBinop); byte and int wrap; a mixed compare is unsigned
    assert got[10] == ["-3", "-1", "0", "-7"]
    assert got[11] == ["44", "-32768", "0"]
    assert got[12] == ["4294967295", "-2147483648", "2147483647"]


def test_floats_convert_and_print_as_the_firmware_does() -> None:
    got = results(SAY + """task main() {
  float f = -2.5; char c = f; say(10, NumToStr(c));
  float g = -1.0; unsigned int u = g; say(10, NumToStr(u));
  float h = 7.9; int t = h; say(10, NumToStr(t));
  float z = 0; float q = h / z; say(10, NumToStr(q));
  say(11, NumToStr(3.14159)); float k = 2.5; say(11, NumToStr(k));
  k = 3.0; say(11, NumToStr(k)); k = 1000000000000000.0; say(11, NumToStr(k));
  say(12, NumToStr(StrToNum("-12.5x"))); say(12, NumToStr(sqrt(16.0)));
  OnFwd(OUT_A, f);
""" + IDLE)
    # truncation through SLONG (research IMP), x/0 = 0; %.2f without trailing zeros, %.6g
    assert got[10] == ["-2", "65535", "7", "0"]
    assert got[11] == ["3.14", "2.5", "3", "1e+15"]
    assert got[12] == ["-12", "4"]


def test_setout_rounds_a_float_power() -> None:
    run = Run("task main() { float f = -2.5; OnFwd(OUT_A, f); " + IDLE)
    run.run(0.05)
    assert run.motor(0)["power"] == -3  # cCmdGetFloat rounds half away from zero


def test_arrays_grow_shrink_and_clip() -> None:
    got = results(SAY + """task main() {
  int a[]; ArrayInit(a, 7, 5); say(10, NumToStr(ArrayLen(a)));
  int b[]; int x = 9; ArrayBuild(b, a, x, a); say(10, NumToStr(ArrayLen(b)));
  say(10, NumToStr(b[5]));
  int c[]; ArraySubset(c, a, 3, 10); say(10, NumToStr(ArrayLen(c)));
  ArraySubset(c, a, 9, 2); say(10, NumToStr(ArrayLen(c)));
  a[7] = 1; say(11, NumToStr(ArrayLen(a)));
  a[2] = 42; say(11, NumToStr(a[2] + a[1]));
  int m[][]; ArrayInit(a, 3, 4); ArrayInit(m, a, 2); m[1][3] = 8; int r[]; r = m[1];
  say(11, NumToStr(ArrayLen(m) * 10 + ArrayLen(r))); say(11, NumToStr(m[1][3] + m[0][3]));
  int n[3] = {4, 5, 6}; say(12, NumToStr(n[0] + n[1] + n[2]));
""" + IDLE)
    # REPLACE past the end leaves the array as it is (c_cmd.c OP_REPLACE). NXC writes
    # m[1][3] by REPLACE of m with a changed row, which 1.29 applies element by element:
    # an int into an array element is cCmdSetError, a no-op, so m[1][3] stays 3.
    assert got[10] == ["5", "11", "9", "2", "0"]
    assert got[11] == ["5", "49", "24", "6"]
    assert got[12] == ["15"]


def test_structs_with_arrays() -> None:
    got = results(SAY + """struct pt { int x; string name; int v[]; };
task main() {
  pt p; p.x = 3; p.name = "ab"; ArrayInit(p.v, 1, 4);
  pt q[]; ArrayInit(q, p, 2); q[1].name = "xyz"; q[1].v[2] = 5;
  pt e = q[0], f = q[1]; say(10, e.name); say(10, f.name);
  say(10, NumToStr(f.v[2] + e.v[2] + f.x));
""" + IDLE)
    assert got[10] == ["ab", "xyz", "9"]


def test_strings() -> None:
    got = results(SAY + """task main() {
  string a = "ab", b = "cd"; say(10, a + b); say(10, SubStr("hello", 1, 3));
  say(10, NumToStr(StrLen("hello"))); byte A = 65; say(10, Flatten(A));
  byte bytes[]; StrToByteArray("xyz", bytes); say(11, NumToStr(ArrayLen(bytes)));
  say(11, ByteArrayToStr(bytes)); say(11, NumToStr("ab" < "ac")); say(11, NumToStr("ab" < "abc"));
  say(11, NumToStr("ab" == "ab"));
  long v = 0x01020304; string f = Flatten(v); long w; int err = UnflattenVar(f, w);
  say(12, NumToStr(StrLen(f))); say(12, NumToStr(w)); say(12, NumToStr(err));
  byte small; err = UnflattenVar(f, small); say(12, NumToStr(err));
  say(13, SubStr("hello", 9, 2) + "|"); say(13, StrCat("a", "b", "c"));
  say(13, NumToStr(StrToNum(" 42"))); say(13, NumToStr(StrToNum("x 42")));
""" + IDLE)
    # NULs take part in comparisons; UNFLATTEN needs the exact size (err = 1 otherwise)
    assert got[10] == ["abcd", "ell", "5", "A\0\0\0"]  # NXC flattens through a dword
    assert got[11] == ["3", "xyz", "1", "1", "1"]
    assert got[12] == ["4", "16909060", "1", "0"]  # UnflattenVar: true if it fitted
    assert got[13] == ["|", "abc", "42", "0"]  # sscanf("%f") skips spaces, not letters


# -- tasks, mutexes, time (T5, T6) -----------------------------------------------------

def test_tasks_share_a_mutex() -> None:
    got = results(SAFE_SAY + """mutex m; long count = 0; long a = 0, b = 0;
task one() { for (int i = 0; i < 500; i++) { Acquire(m); long t = count; Yield(); count = t + 1;
  Release(m); a++; } }
task two() { for (int i = 0; i < 500; i++) { Acquire(m); long t = count; Yield(); count = t + 1;
  Release(m); b++; } }
task main() { start one; start two;
  while (a < 500 || b < 500) Wait(10);
  say(10, NumToStr(count));
""" + IDLE, seconds=3)
    # Yield inside the critical section would lose updates without the mutex
    assert got[10] == ["1000"]


def test_precedes_exitto_and_stop() -> None:
    run = Run(SAFE_SAY + """task c() {
  say(10, "c"); Wait(5); say(10, "stop"); Stop(true); say(10, "x"); }
task b() { say(10, "b"); ExitTo(c); }
task a() { say(10, "a"); }
task main() { Precedes(a, b); say(10, "main"); }
""")
    run.run(0.1)
    assert run.messages(10) == ["main", "a", "b", "c", "stop"]
    assert run.state == Prog.OK and run.program.error is None


def test_busy_tasks_take_turns_in_20_instruction_slices() -> None:
    run = Run(SAFE_SAY + """long x = 0, y = 0;
task tx() { while (true) x++; }
task ty() { while (true) y++; }
task main() { start tx; start ty; Wait(50); long a = x, b = y; say(10, NumToStr(a));
  say(10, NumToStr(b)); }
""")
    run.run(0.1)
    a, b = (int(v) for v in run.messages(10))
    assert a > 50 and b > 50  # both ran in every millisecond
    assert abs(a - b) / max(a, b) < 0.1  # in turns


def test_ticks_are_constant_within_a_slice_and_waits_are_exact() -> None:
    got = results(SAY + """task main() {
  unsigned long t0 = CurrentTick(), t1 = CurrentTick(); say(10, NumToStr(t1 - t0));
  say(10, NumToStr(t0 - FirstTick()));
  t0 = CurrentTick(); Wait(1); say(10, NumToStr(CurrentTick() - t0));
  t0 = CurrentTick(); Wait(100); say(10, NumToStr(CurrentTick() - t0));
""" + IDLE, seconds=0.5)
    # GETTICK reads the tick Cmd set at the slice's start; the first slice is the one
    # after activation (cCmdCtrl VM_IDLE)
    assert got[10] == ["0", "1", "1", "100"]


def test_a_sleeping_program_costs_nothing_while_it_sleeps() -> None:
    run = Run(SAY + """task main() { Wait(600000); say(10, "awake"); """ + IDLE, sleep_minutes=0)
    run.run(1.0, step=0.1)
    before = run.program.vm.executed
    run.run(590.0, step=10.0)
    assert run.program.vm.executed == before  # almost ten simulated minutes, no instruction
    run.run(10.0, step=1.0)
    assert run.messages(10) == ["awake"]


def test_budget_sets_the_speed_of_a_busy_loop() -> None:
    source = SAY + """task main() { long i; unsigned long t0 = CurrentTick();
  for (i = 0; i < 10000; i++) {} say(10, NumToStr(CurrentTick() - t0)); """ + IDLE
    times = []
    for budget in (60, 240):
        run = Run(source, budget=budget)
        run.run(3.0, step=0.1)
        times.append(int(run.messages(10)[0]))
    # twice the instructions per millisecond, half the time (within a tick or two per loop)
    assert times[0] == pytest.approx(4 * times[1], rel=0.05)


# -- mailboxes --------------------------------------------------------------------------

def test_mailboxes_both_ways() -> None:
    run = Run(SAY + """task main() { string s;
  while (true) { if (ReceiveMessage(3, true, s) == 0) say(13, "got " + s); Wait(2); } }
""")
    run.run(0.01)
    for text in ("one", "two", "three"):
        run.send(3, text)
        run.run(0.01)
    assert run.messages(13) == ["got one", "got two", "got three"]


def test_message_read_of_an_empty_box_and_a_full_queue() -> None:
    got = results(SAY + """task main() { string s = "x";
  char r = ReceiveMessage(4, true, s); say(10, NumToStr(r)); say(10, s + "|");
  for (int i = 0; i < 6; i++) say(5, NumToStr(i));
  for (int i = 0; i < 5; i++) { ReceiveMessage(5, true, s); say(11, s); }
  r = ReceiveMessage(5, true, s); say(12, NumToStr(r));
  r = SendMessage(20, "q"); say(12, NumToStr(r));
""" + IDLE)
    # empty: 64 and ""; a 5-deep queue drops its oldest; queue 20 is ERR_INVALID_QUEUE
    assert got[10] == ["64", "|"]
    assert got[11] == ["1", "2", "3", "4", "5"]
    assert got[12] == ["64", str(Status.ERR_INVALID_QUEUE)]


# -- the display (T7) -------------------------------------------------------------------

# Glyphs from the firmware's Font.txt (schodet/nxt-firmware AT91SAM7S256/Source), typed here
# so that the test does not read the VM's own copy.
GLYPH = {"A": bytes.fromhex("7e1111117e00"), "H": bytes.fromhex("7f0808087f00"),
         "\x7f": bytes.fromhex("1020403807 00".replace(" ", ""))}


def _pixel(buf: bytearray, x: int, y: int) -> None:
    row = 63 - y  # programs count y from the bottom; bit 0 of a byte is the top row
    buf[(row // 8) * 100 + x] |= 1 << (row % 8)


def _text(buf: bytearray, band: int, x: int, text: str) -> None:
    for i, ch in enumerate(text):
        buf[band * 100 + x + 6 * i:band * 100 + x + 6 * i + 6] = GLYPH[ch]


def test_display_text_and_shapes_byte_exact() -> None:
    run = Run("""task main() { Wait(10);
  TextOut(0, LCD_LINE1, "AH"); TextOut(12, 60, "A"); TextOut(6, 7, "H");
  TextOut(95, LCD_LINE3, "A"); TextOut(0, LCD_LINE4, "AAAAAAAAAAAAAAAAA");
  string s = "ab"; s[0] = 127; s[1] = 1; TextOut(0, LCD_LINE5, s + "A");
  PointOut(256, 0); LineOut(20, 20, 24, 22); CircleOut(50, 30, 1); RectOut(60, 10, 5, 3);
""" + IDLE)
    run.run(0.005)
    run.call("write_io_map", module_id=DISPLAY_ID, offset=119, data=b"\xff" * 54)  # a UI image
    run.run(0.05)
    want = bytearray(800)
    _text(want, 0, 0, "AHA")  # y = 60 snaps to the top text line
    _text(want, 7, 6, "H")  # y = 7 is the bottom line; x = 95 does not fit a glyph
    _text(want, 3, 0, "A" * 16)  # 16 characters fit a line
    _text(want, 4, 0, "\x7fA")  # 0x01 has no glyph and takes no room
    for x, y in [(0, 0),  # x = 256 wraps to 0 (cCmdSetPixel casts to u8)
                 (20, 20), (21, 21), (22, 21), (23, 22), (24, 22),  # Bresenham, ends included
                 (50, 31), (50, 29), (51, 30), (49, 30),  # the firmware's circle walk, r = 1
                 *[(x, y) for x in range(60, 66) for y in (10, 13)],
                 *[(x, y) for x in (60, 65) for y in range(10, 14)]]:
        _pixel(want, x, y)
    assert run.screen() == bytes(want)  # the first drawing call cleared the UI image


def test_clear_screen_and_the_end_of_a_program() -> None:
    run = Run("""task main() { TextOut(0, LCD_LINE2, "H"); Wait(10); ClearScreen(); Wait(10);
  TextOut(0, LCD_LINE2, "A"); Wait(10); }
""")
    run.run(0.005)
    assert run.screen()[100:106] == GLYPH["H"]
    run.run(0.01)
    assert run.screen() == bytes(800)
    run.run(0.01)
    assert run.screen()[100:106] == GLYPH["A"]
    run.run(0.02)
    assert run.state == Prog.OK
    assert run.screen() == bytes(800)  # cCmdRestoreDefaultScreen gives the screen back


# -- motors and sensors (T8) --------------------------------------------------------------

RUNNING, IDLE_STATE = 0x20, 0x00


def test_a_timed_run() -> None:
    run = Run(SAY + """task main() { OnFwd(OUT_A, 50); Wait(1000); Off(OUT_A);
  say(10, NumToStr(MotorTachoCount(OUT_A))); """ + IDLE)
    run.run(0.5)
    a = run.motor(0)
    assert (a["power"], a["run_state"], a["mode"] & 0x01) == (50, RUNNING, 0x01)
    run.run(0.6)
    a = run.motor(0)
    assert a["power"] == 0 and a["mode"] & 0x02  # Off brakes
    # about 10 deg/s per unit of power for a second (the model's motor), read by the program
    tacho = int(run.messages(10)[0])
    assert 440 <= tacho <= 510
    # NXC's Off resets TachoCount and BlockTachoCount (flags 0x3F); RotationCount stays
    assert abs(a["tacho_count"]) <= 10 and abs(a["rotation_count"] - tacho) <= 10


def test_rotate_motor_ends_near_its_target() -> None:
    run = Run(SAY + """task main() { RotateMotor(OUT_B, 75, 360); say(10, "done");
  say(10, NumToStr(MotorTachoCount(OUT_B))); """ + IDLE)
    run.run_until(lambda: run.drained[10])
    run.run(0.05)
    b = run.motor(1)
    assert run.messages(10)[0] == "done"
    assert abs(b["tacho_count"] - 360) <= 25 and b["run_state"] == IDLE_STATE
    assert run.motor(0)["tacho_count"] == run.motor(2)["tacho_count"] == 0


def test_ports_as_arrays_and_ports_out_of_range() -> None:
    run = Run("""task main() { byte p = 3; OnFwd(p, 50); OnFwd(OUT_AC, 30); """ + IDLE)
    run.run(0.3)
    assert [run.motor(p)["power"] for p in range(3)] == [30, 0, 30]
    assert run.motor(1)["tacho_count"] == 0 and run.motor(0)["tacho_count"] > 50


def test_touch_sensor_without_a_hang() -> None:
    run = Run(SAY + """task main() { SetSensorTouch(IN_1); int last = -1;
  while (true) { int v = Sensor(IN_1); if (v != last) { say(10, NumToStr(v)); last = v; }
  Wait(5); } }
""")
    run.run(0.1)  # SetSensorTouch busy-waits on InvalidData: the Input module clears it
    assert run.messages(10) == ["0"]
    s = run.sensor(0)
    assert (s["sensor_type"], s["sensor_mode"], s["valid"]) == (0x01, 0x20, 1)  # SWITCH, BOOL
    run.brick.inputs.set_touch(0, True, run.clock.now())
    run.run(0.02)
    run.brick.inputs.set_touch(0, False, run.clock.now())
    run.run(0.02)
    assert run.messages(10) == ["1", "0"]


def test_light_sensor_reads_percent() -> None:
    run = Run(SAY + """task main() { SetSensorLight(IN_2); Wait(50);
  say(10, NumToStr(Sensor(IN_2))); """ + IDLE)
    run.brick.inputs.set_light(1, 40)
    run.run(0.1)
    assert run.messages(10) == ["40"]
    assert run.sensor(1)["sensor_type"] == 0x05  # LIGHT_ACTIVE


def test_ultrasonic_over_i2c() -> None:
    run = Run(SAY + """task main() { SetSensorLowspeed(IN_4);
  while (true) { say(10, NumToStr(SensorUS(IN_4))); Wait(100); } }
""")
    run.brick.ultrasonic.distance_cm = 37
    run.run(0.15, step=0.001)
    run.brick.ultrasonic.distance_cm = 120
    run.run(0.1, step=0.001)
    assert run.messages(10) == ["37", "120"]
    assert run.sensor(3)["sensor_type"] == 0x0B  # LOWSPEED_9V


# -- files, sound, keep-alive, IO maps ---------------------------------------------------

def test_files_write_read_and_status_codes() -> None:
    run = Run(SAY + """task main() { byte h, h2; unsigned int r, size, n;
  r = OpenFileRead("none.txt", size, h); say(10, NumToStr(r));
  r = CreateFile("log.txt", 100, h); say(10, NumToStr(r));
  r = WriteString(h, "hello", n); say(10, NumToStr(n));
  long v = 1234567; r = Write(h, v);
  r = CreateFile("log.txt", 10, h2); say(10, NumToStr(r));
  CloseFile(h);
  r = OpenFileRead("log.txt", size, h); say(11, NumToStr(size));
  byte buf[]; unsigned int len = 5; ReadBytes(h, len, buf); say(11, ByteArrayToStr(buf));
  long w; Read(h, w); say(11, NumToStr(w)); r = Read(h, w); say(11, NumToStr(r));
  bool writing; r = ResolveHandle("log.txt", h2, writing); say(12, NumToStr(r == 0 && h2 == h));
  CloseFile(h); r = ResolveHandle("log.txt", h2, writing); say(12, NumToStr(r));
  r = RenameFile("log.txt", "data.txt"); say(12, NumToStr(r));
  r = OpenFileRead("log.txt", size, h); say(12, NumToStr(r));
  r = CreateFile("gone.txt", 10, h); CloseFile(h); r = DeleteFile("gone.txt");
  say(13, NumToStr(r)); r = DeleteFile("gone.txt"); say(13, NumToStr(r));
""" + IDLE)
    run.run(0.1, step=0.01)
    assert run.program.error is None
    # loader status words: 0x8700 file not found, 0x8F00 exists, 0x8500 end of file,
    # 0x8800 handle already closed (c_cmd.c cCmdWrapFile…, research system-commands.md §6)
    assert run.messages(10) == [str(0x8700), "0", "5", str(0x8F00)]
    assert run.messages(11) == ["9", "hello", "1234567", str(0x8500)]
    assert run.messages(12) == ["1", str(0x8800), "0", str(0x8700)]
    assert run.messages(13) == ["0", str(0x8700)]
    data = run.flash.get("data.txt")  # the brick's flash: a data file of 100 bytes
    assert data.is_data and data.file_size == 100
    assert data.content == b"hello" + (1234567).to_bytes(4, "little")
    # what the program wrote, read by a host over USB (OPEN READ, READ)
    opened = run.call("open_read", file_name="data.txt")
    assert opened["file_size"] == 9
    assert run.call("read", handle=opened["handle"], bytes_to_read=9)["data"] == data.content


def test_a_program_ending_closes_its_files() -> None:
    run = Run("""task main() { byte h; unsigned int n; CreateFile("open.txt", 50, h);
  WriteString(h, "abc", n); }
""")
    run.run(0.05)
    assert run.state == Prog.OK
    assert run.handles_open() == []  # its data file and its own .rxe
    found = run.flash.get("open.txt")  # CROPDATAFILE at the end: its size is what it wrote
    assert (found.content, found.file_size) == (b"abc", 3)


def test_sound_keep_alive_and_io_map_read() -> None:
    run = Run(SAY + """task main() { PlayTone(440, 200); PlayFile("! Click.rso");
  KeepAliveType ka; SysKeepAlive(ka); say(10, NumToStr(ka.Result));
  TextOut(0, LCD_LINE1, "A");
  IOMapReadType io; io.ModuleName = "Display.mod"; io.Offset = 119; io.Count = 6;
  SysIOMapRead(io); say(10, NumToStr(io.Result)); say(10, NumToStr(ArrayLen(io.Buffer)));
  say(10, NumToStr(io.Buffer[1]));
  io.Count = 65; SysIOMapRead(io); say(11, NumToStr(io.Result));
  io.ModuleName = "Nothing.mod"; io.Count = 1; SysIOMapRead(io); say(11, NumToStr(io.Result));
""" + IDLE)
    run.run(0.05)
    assert list(run.brick.tones) == [(440, 200)]
    assert list(run.brick.sound_files) == ["! Click.rso"]
    # KeepAlive gives the sleep timeout in ms; IOMapRead reads what the program drew
    assert run.messages(10) == ["600000", "0", "6", str(GLYPH["A"][1])]
    # more than 64 bytes: ERR_INVALID_SIZE; an unknown module: the loader's 0x90 as a char
    assert run.messages(11) == [str(Status.ERR_INVALID_SIZE), str(0x90 - 0x100)]


# -- programs that fail -------------------------------------------------------------------

def test_an_index_past_the_end_ends_the_program_and_the_brick_keeps_working() -> None:
    run = Run(SAY + """task main() { int a[3]; say(10, "before"); int i = 5; int x = a[i];
  say(10, "after"); }
""")
    run.run(0.05)
    error = run.program.error
    assert run.state == Prog.ERROR and error is not None
    assert error.status == Status.ERR_ARG and error.clump == 0
    vm = run.program.vm
    assert vm.image.code[error.pc] & 0xFF == 0x15  # the program counter is at the INDEX
    assert vm.start_pc[error.clump] <= error.pc <= vm.end_pc[error.clump]
    assert "index 5" in error.message
    assert run.messages(10) == ["before"]
    assert run.call("get_battery_level")["voltage"] > 0  # the brick still answers
    run.run(1.0)  # the end-of-program display passes (a start meanwhile is lost)
    run.call("start_program", file_name="prog.rxe")  # and runs the next program
    run.run(0.05)
    assert run.state == Prog.ERROR and run.messages(10) == ["before"]


def test_division_by_zero_does_not_end_a_program() -> None:
    got = results(SAY + """task main() { int z = 0; float f = 0;
  say(10, NumToStr(7 / z)); say(10, NumToStr(7 % z)); say(10, NumToStr(1.5 / f));
""" + IDLE)
    assert got[10] == ["0", "7", "0"]


def test_an_enhanced_firmware_opcode_is_refused() -> None:
    run = Run(SAY + """task main() { say(10, "before"); float f = 0.5; f = sin(f);
  say(10, "after"); }
""", options=("-EF",))
    run.run(0.05)
    error = run.program.error
    assert run.state == Prog.ERROR and error.status == Status.ERR_INSTR
    assert "enhanced-firmware opcode" in error.message and "-EF" in error.message
    assert run.messages(10) == ["before"]


def test_a_syscall_the_simulator_lacks_ends_the_program_clearly() -> None:
    run = Run("""task main() { DatalogWriteType d; d.Message = "x"; SysDatalogWrite(d); }""")
    run.run(0.05)
    assert run.state == Prog.ERROR
    assert "DatalogWrite" in run.program.error.message
    assert "not simulated" in run.program.error.message


@pytest.mark.parametrize("damage", [
    lambda d: d[:20],  # cut inside the header
    lambda d: b"MindstormsNXT\0\x00\x03" + d[16:],  # a file format older than 1.04
    lambda d: d[:-2],  # the code space is one word short
    lambda d: d[:34] + b"\0\0" + d[36:],  # no clumps
    lambda d: b"Not a program!!!" + d[16:],
])
def test_a_damaged_file_is_refused_at_activation(damage: Any) -> None:
    data = damage(bytearray(compiled("task main() { Wait(10); }")))
    program = RxeProgram(bytes(data))
    program.start(SimBrick("VM", clock=ManualClock()))
    assert program.vm is None and program.load_error is not None
    assert program.load_error.status in (Status.ERR_FILE, Status.ERR_VER)


def test_garbled_code_never_breaks_the_simulator() -> None:
    """Random words in the code space: each program runs, fails or ends, and the VM never
    raises (the firmware would do undefined things; the simulator must stay up)."""
    import random
    rng = random.Random(15)
    base = compiled(SAY + """task main() { int a[4]; string s = "x"; long i;
  for (i = 0; i < 50; i++) { a[i % 4] = i; s = s + NumToStr(a[1]); say(10, s); }
  TextOut(0, 0, s); OnFwd(OUT_A, 10); """ + IDLE)
    image = parse(base)
    code_at = len(base) - 2 * len(image.code)
    states = set()
    for _ in range(60):
        data = bytearray(base)
        for _ in range(rng.randint(1, 6)):
            word = rng.randrange(len(image.code))
            data[code_at + 2 * word:code_at + 2 * word + 2] = rng.randbytes(2)
        brick = SimBrick("VM", clock=ManualClock(), program_start_delay=0,
                         programs={"g.rxe": bytes(data)})
        brick.handle(encode_request("start_program", reply=False, file_name="g.rxe"))
        for _ in range(40):
            brick.clock.advance(0.002)
            brick.advance()
        vm = brick.runner.last.vm
        states.add(vm.state)
        if vm.state == Prog.ERROR:
            assert vm.error is not None and vm.error.message
        assert brick.handle(encode_request("get_battery_level")) is not None
    assert Prog.ERROR in states


# -- memory -------------------------------------------------------------------------------

def test_growing_strings_compact_the_pool_and_keep_their_contents() -> None:
    got = results(SAY + """task main() { string s = "", t = ""; int n[]; ArrayInit(n, 5, 100);
  for (int i = 0; i < 600; i++) { s = s + "ab"; if (i % 7 == 0) t = s + "!"; }
  say(10, NumToStr(StrLen(s))); say(10, SubStr(s, 1000, 4)); say(10, NumToStr(StrLen(t)));
  say(10, SubStr(t, StrLen(t) - 2, 2)); say(10, NumToStr(n[99]));
""" + IDLE, seconds=3)
    # 600 appends leave far more than the 32 KB pool in garbage: cCmdDSCompact reclaims it
    assert got[10] == ["1200", "abab", str(2 * 596 + 1), "b!", "5"]


def test_an_array_too_big_for_the_pool_is_err_mem() -> None:
    run = Run("task main() { long a[]; ArrayInit(a, 1, 9000); Wait(1000); }")
    run.run(0.05)
    assert run.state == Prog.ERROR and run.program.error.status == Status.ERR_MEM


def test_an_aborted_program_closes_its_files_and_resets_the_motors() -> None:
    run = Run("""task main() { byte h; unsigned int n; CreateFile("run.log", 50, h);
  WriteString(h, "go", n); OnFwd(OUT_B, 40); """ + IDLE)
    run.run(0.2)
    assert run.motor(1)["power"] == 40 and len(run.handles_open()) == 2  # run.log, prog.rxe
    assert run.brick.handle(encode_request("delete", file_name="prog.rxe"))[2] == 0x8B  # busy
    run.call("stop_program")
    assert run.program.state == Prog.ABORT
    assert run.brick.runner.ending.status == Prog.ABORT
    assert run.flash.get("run.log").content == b"go"
    run.run(0.05)
    assert run.handles_open() == []
    m = run.motor(1)
    assert (m["power"], m["mode"], m["run_state"]) == (0, 0, 0)  # cCmdResetDevices at once


def test_buttons() -> None:
    run = Run(SAY + """task main() { Wait(20); say(10, NumToStr(ButtonPressed(BTNCENTER, false)));
  say(10, NumToStr(ButtonPressed(BTNLEFT, false))); """ + IDLE)
    run.run(0.005)
    run.program.io.pressed[3] = True  # enter (the orange button) held down
    run.run(0.05)
    assert run.messages(10) == ["1", "0"]


def test_an_array_of_a_hundred_strings_grows_the_dope_vector_array() -> None:
    got = results(SAY + """task main() { string names[]; ArrayInit(names, "abc", 100);
  string last = names[99]; say(10, NumToStr(ArrayLen(names))); say(10, last);
  ArrayInit(names, "z", 3); say(10, NumToStr(ArrayLen(names))); last = names[2]; say(10, last);
""" + IDLE)
    assert got[10] == ["100", "abc", "3", "z"]


# -- the program on the brick: how it ended, the sleep timer, the IO maps -----------------

def test_an_abort_is_recorded_with_the_error_clump_and_program_counter(caplog) -> None:
    run = Run("""task main() { int a[2]; int i = 7; int x = a[i]; NumOut(0, 0, x); }""")
    with caplog.at_level("WARNING", logger="nxtfleet.bridge.sim.runner"):
        run.run(0.05)
    error, ending = run.program.error, run.brick.runner.ending
    assert error is not None and error.status == Status.ERR_ARG
    assert (ending.program, ending.status, ending.clump, ending.pc) == (
        "prog.rxe", Prog.ERROR, error.clump, error.pc)
    assert ending.to_json() == {"program": "prog.rxe", "status": "PROG_ERROR",
                                "error": str(error), "clump": error.clump, "pc": error.pc}
    assert f"(clump {error.clump}, pc {error.pc})" in caplog.text and "PROG_ERROR" in caplog.text
    status = run.call("read_io_map", module_id=0x00010001, offset=28, bytes_to_read=1)
    assert status["data"] == bytes([Prog.ERROR])  # Command.mod ProgStatus, for any host


def test_keep_alive_resets_the_brick_sleep_timer() -> None:
    """cCmdWrapKeepAlive raises UI_RESET_SLEEP_TIMER; a running program alone does not
    keep the brick awake (c_ui.c cUiCtrl counts SleepTimeout minutes)."""
    kept = Run("""task main() { KeepAliveType ka;
  while (true) { Wait(30000); SysKeepAlive(ka); } }""", sleep_minutes=1)
    idle = Run("task main() { " + IDLE, sleep_minutes=1)
    for run in (kept, idle):
        run.run(150.0, step=1.0)
    assert kept.brick.awake and kept.call("get_battery_level")["voltage"] > 0
    assert not idle.brick.awake
    assert idle.brick.handle(encode_request("get_battery_level")) is None  # switched off


def test_io_map_read_finds_modules_through_the_one_module_search() -> None:
    """cCmdWrapIOMapRead: FINDFIRSTMODULE, IOMAPREAD, CLOSEMODHANDLE. The program reads
    its own ProgStatus and FileName; while a host holds the module search the read gets
    NOMOREHANDLES, and its CLOSEMODHANDLE ends the host's search (c_loader.c)."""
    run = Run(SAY + """task main() { IOMapReadType io; io.ModuleName = "Command.mod";
  io.Offset = 28; io.Count = 1; SysIOMapRead(io); say(10, NumToStr(io.Buffer[0]));
  io.Offset = 32; io.Count = 8; SysIOMapRead(io); say(10, ByteArrayToStr(io.Buffer));
  io.ModuleName = "Disp*"; io.Offset = 119; io.Count = 1; Wait(50); SysIOMapRead(io);
  say(11, NumToStr(io.Result)); """ + IDLE)
    run.run(0.02)
    assert run.messages(10) == [str(Prog.RUNNING), "prog.rxe"]
    found = run.call("find_first_module", module_name="*.mod")
    assert found["module_name"] == "Comm.mod"  # the host's search is open
    run.run(0.05)
    assert run.messages(11) == [str(0x81 - 0x100)]  # NOMOREHANDLES, as the char it is
    again = run.call("find_first_module", module_name="Output.mod")  # the slot is free
    assert again["module_name"] == "Output.mod"
