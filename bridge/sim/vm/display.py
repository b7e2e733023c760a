"""The LCD as the Display module keeps it, and the VM's drawing (c_cmd_drawing.inc).

``Screen.normal`` is Display.mod's ``Normal[8][100]`` (c_display.iom), the 800
bytes a READ IO MAP of Display.mod returns from offset 119: byte [row][x] holds
pixel column x of screen rows 8*row .. 8*row+7, bit 0 on top. Programs draw with
the origin at the bottom left (screen row = 63 - y). Drawing only sets pixels;
the first drawing call of a run clears the screen (`cCmdClearScreenIfNeeded`),
and so does any call whose options have bit 0 or 1 set.
"""

from __future__ import annotations

from .font import FIRST, GLYPHS, WIDTH

DISPLAY_WIDTH, DISPLAY_HEIGHT = 100, 64
TEXTLINES = DISPLAY_HEIGHT // 8
NORMAL_OFFSET = 119  # Display.mod IO map: Normal[8][100] starts here (c_display.iom)
NORMAL_SIZE = DISPLAY_WIDTH * TEXTLINES
CLEAR_MODES = 0x03  # DRAW_OPT_CLEAR_WHOLE_SCREEN | DRAW_OPT_CLEAR_EXCEPT_STATUS_SCREEN


class Screen:
    def __init__(self, normal: bytearray | memoryview | None = None) -> None:
        if normal is not None and len(normal) != NORMAL_SIZE:
            raise ValueError(f"the display buffer is {NORMAL_SIZE} bytes, not {len(normal)}")
        self.normal = normal if normal is not None else bytearray(NORMAL_SIZE)
        self.dirty = False  # VarsCmd.DirtyDisplay: the program took the screen over

    def clear_if_needed(self, options: int) -> None:
        """`cCmdClearScreenIfNeeded`."""
        if not self.dirty:
            self.dirty, options = True, 1
        if options & CLEAR_MODES:
            self.normal[:] = bytes(NORMAL_SIZE)

    def restore(self) -> None:
        """`cCmdRestoreDefaultScreen`: the program ended or asked for the UI screen back."""
        if self.dirty:
            self.dirty = False
            self.normal[:] = bytes(NORMAL_SIZE)

    def pixel(self, x: int, y: int) -> None:
        """`cCmdSetPixel` via `cDisplaySetPixel`: both coordinates cast to u8, then clipped."""
        x, row = x & 0xFF, (DISPLAY_HEIGHT - 1 - y) & 0xFF
        if x < DISPLAY_WIDTH and row < DISPLAY_HEIGHT:
            self.normal[(row >> 3) * DISPLAY_WIDTH + x] |= 1 << (row & 7)

    def text(self, x: int, y: int, text: bytes) -> None:
        """`cCmdDrawString`: whole 8-pixel bands; a glyph is drawn only if its right edge
        stays left of column 100; characters without a glyph take no room but count."""
        x, y = x & 0xFF, y & 0xFF  # cCmdWrapDrawText passes (UBYTE) X and Y
        line = (((DISPLAY_HEIGHT - 1 - y) & 0xFFFFFFFF) & 0xF8) // 8
        if line >= TEXTLINES:
            return
        at = line * DISPLAY_WIDTH + x
        for ch in text:
            if ch == 0:
                break
            x += WIDTH
            if x >= DISPLAY_WIDTH:
                break
            item = ch - FIRST
            if 0 <= item < len(GLYPHS) // WIDTH:
                self.normal[at:at + WIDTH] = GLYPHS[item * WIDTH:(item + 1) * WIDTH]
                at += WIDTH

    def line(self, x1: int, y1: int, x2: int, y2: int) -> None:
        """`cCmdDrawLine`: Bresenham, both ends included."""
        dx, dy = x2 - x1, y2 - y1
        ax, ay = abs(dx) << 1, abs(dy) << 1
        sx, sy = (-1 if dx < 0 else 1), (-1 if dy < 0 else 1)
        x, y = x1, y1
        if ax > ay:
            d = ay - (ax >> 1)
            while True:
                self.pixel(x, y)
                if x == x2:
                    return
                if d >= 0:
                    y += sy
                    d -= ax
                x += sx
                d += ay
        d = ax - (ay >> 1)
        while True:
            self.pixel(x, y)
            if y == y2:
                return
            if d >= 0:
                x += sx
                d -= ay
            y += sy
            d += ax

    def rect(self, left: int, bottom: int, width: int, height: int) -> None:
        """`cCmdDrawRect`: the outline from (left, bottom) to (left + width, bottom + height)."""
        right, top = left + width, bottom + height
        self.line(left, top, right, top)
        self.line(right, top, right, bottom)
        self.line(right, bottom, left, bottom)
        self.line(left, bottom, left, top)

    def circle(self, cx: int, cy: int, radius: int) -> None:
        """`cCmdWrapDrawCircle`: the firmware's midpoint walk, four quadrants at a time."""
        x, y, dp = 0, radius, 2 * (1 - radius)
        while y >= 0:
            for px, py in ((x, y), (-x, -y), (x, -y), (-x, y)):
                self.pixel(px + cx, py + cy)
            if dp < 0:
                if 2 * dp + 2 * y - 1 > 0:
                    x, y = x + 1, y - 1
                    dp += 2 * x - 2 * y + 2
                else:
                    x += 1
                    dp += 2 * x + 1
            elif dp > 0:
                if 2 * dp - 2 * x - 1 > 0:
                    y -= 1
                    dp += 1 - 2 * y
                else:
                    x, y = x + 1, y - 1
                    dp += 2 * x - 2 * y + 2
            else:
                x, y = x + 1, y - 1
                dp += 2 * x - 2 * y + 2

    def rows(self) -> list[str]:
        """The screen as 64 strings of '#' and '.', top row first (for tests and logs)."""
        return ["".join("#" if self.normal[(r >> 3) * DISPLAY_WIDTH + x] >> (r & 7) & 1
                        else "." for x in range(DISPLAY_WIDTH)) for r in range(DISPLAY_HEIGHT)]
