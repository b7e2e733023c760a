"""GETIN, SETIN, GETOUT and SETOUT fields: the firmware's IO-map field tables.

c_cmd.c resolves an IO argument as a 16-bit word (`cCmdResolveIODataArg`):
bits 13-9 the module (0 input, 1 output), bits 8-0 the field index, port * 6 +
field for inputs and port * 15 + field for outputs. A field outside the tables
reads 0 and ignores writes (the firmware would read past its pointer table).
Values are truncated to the field's type (IO_TYPES_IN / IO_TYPES_OUT).
"""

from __future__ import annotations

from .device import Brick
from .ops import INPUT_FIELDS, OUTPUT_FIELDS, TC

INPUT, OUTPUT = 0, 1
BITS = {TC.UBYTE: 8, TC.SBYTE: 8, TC.UWORD: 16, TC.SWORD: 16, TC.ULONG: 32, TC.SLONG: 32}
SIGNED = (TC.SBYTE, TC.SWORD, TC.SLONG)


def normal(tc: int, value: int) -> int:
    """``value`` as a field of type ``tc`` holds it (truncated, sign-extended)."""
    bits = BITS[tc]
    value &= (1 << bits) - 1
    if tc in SIGNED and value >> (bits - 1):
        value -= 1 << bits
    return value


def resolve(word: int) -> tuple[int, int, int] | None:
    """(module, port, field) of an IO argument word, or None outside the tables."""
    word &= 0xFFFF
    module, index = (word & 0x3FFF) >> 9, word & 0x1FF
    if module == INPUT and index < len(INPUT_FIELDS) * 4:
        return INPUT, index // len(INPUT_FIELDS), index % len(INPUT_FIELDS)
    if module == OUTPUT and index < len(OUTPUT_FIELDS) * 3:
        return OUTPUT, index // len(OUTPUT_FIELDS), index % len(OUTPUT_FIELDS)
    return None


class IO:
    def __init__(self, brick: Brick) -> None:
        self.brick = brick

    def get(self, word: int) -> int:
        where = resolve(word)
        if where is None:
            return 0
        module, port, field = where
        if module == INPUT:
            return normal(INPUT_FIELDS[field], self.brick.input(port, field))
        return normal(OUTPUT_FIELDS[field], self.brick.output(port, field))

    def set(self, word: int, value: int) -> None:
        where = resolve(word)
        if where is None:
            return
        module, port, field = where
        if module == INPUT:
            self.brick.set_input(port, field, normal(INPUT_FIELDS[field], value))
        else:
            self.set_output(port, field, value)

    def set_output(self, port: int, field: int, value: int) -> None:
        self.brick.set_output(port, field, normal(OUTPUT_FIELDS[field], value))


def getout_word(port: int, field: int) -> int:
    """`cCmdIOGetSet` OP_GETOUT: (UWORD)(0x200 | (field + port * 15))."""
    return (0x200 | ((field + port * len(OUTPUT_FIELDS)) & 0xFFFFFFFF)) & 0xFFFF


def getin_word(port: int, field: int) -> int:
    """OP_GETIN / OP_SETIN: (UWORD)(field + port * 6)."""
    return (field + port * len(INPUT_FIELDS)) & 0xFFFF
