"""The VM's instruction set and I/O tables as data (LEGO firmware 1.29).

Opcodes are `c_cmd_bytecodes.h`'s; which instruction size reaches which opcode
is the dispatch of `cCmdInterpFromClump` (c_cmd.c): a long instruction goes by
its size to `cCmdInterpUnop1` (4 bytes), `cCmdInterpUnop2` (6), `cCmdInterpBinop`
(8) or `cCmdInterpOther` (10, 12, 14 or variable), and each knows only the
opcodes listed here for it; anything else is ERR_INSTR when it is executed.
"""

from __future__ import annotations

from enum import IntEnum


class Op(IntEnum):
    ADD = 0x00
    SUB = 0x01
    NEG = 0x02
    MUL = 0x03
    DIV = 0x04
    MOD = 0x05
    AND = 0x06
    OR = 0x07
    XOR = 0x08
    NOT = 0x09
    CMNT = 0x0A
    LSL = 0x0B
    LSR = 0x0C
    ASL = 0x0D
    ASR = 0x0E
    ROTL = 0x0F
    ROTR = 0x10
    CMP = 0x11
    TST = 0x12
    CMPSET = 0x13
    TSTSET = 0x14
    INDEX = 0x15
    REPLACE = 0x16
    ARRSIZE = 0x17
    ARRBUILD = 0x18
    ARRSUBSET = 0x19
    ARRINIT = 0x1A
    MOV = 0x1B
    SET = 0x1C
    FLATTEN = 0x1D
    UNFLATTEN = 0x1E
    NUMTOSTRING = 0x1F
    STRINGTONUM = 0x20
    STRCAT = 0x21
    STRSUBSET = 0x22
    STRTOBYTEARR = 0x23
    BYTEARRTOSTR = 0x24
    JMP = 0x25
    BRCMP = 0x26
    BRTST = 0x27
    SYSCALL = 0x28
    STOP = 0x29
    FINCLUMP = 0x2A
    FINCLUMPIMMED = 0x2B
    ACQUIRE = 0x2C
    RELEASE = 0x2D
    SUBCALL = 0x2E
    SUBRET = 0x2F
    SETIN = 0x30
    SETOUT = 0x31
    GETIN = 0x32
    GETOUT = 0x33
    WAIT = 0x34
    GETTICK = 0x35
    SQRT = 0x36
    ABS = 0x37


# The interpreter that handles each instruction size, and the opcodes it knows.
UNOP1, UNOP2, BINOP, OTHER = 4, 6, 8, 10
DISPATCH: dict[int, frozenset[Op]] = {
    UNOP1: frozenset({Op.JMP, Op.ACQUIRE, Op.RELEASE, Op.SUBRET, Op.FINCLUMPIMMED, Op.GETTICK,
                      Op.STOP}),
    UNOP2: frozenset({Op.NEG, Op.NOT, Op.TST, Op.SQRT, Op.ABS, Op.MOV, Op.SET, Op.BRTST,
                      Op.FINCLUMP, Op.SUBCALL, Op.ARRSIZE, Op.SYSCALL, Op.FLATTEN,
                      Op.NUMTOSTRING, Op.STRTOBYTEARR, Op.BYTEARRTOSTR, Op.WAIT}),
    # cCmdInterpBinop: every opcode up to XOR goes to the polymorphic binop (NEG included,
    # which cCmdBinop answers with 0); SETOUT here is a silent no-op of cCmdIOGetSet.
    BINOP: frozenset({Op.ADD, Op.SUB, Op.NEG, Op.MUL, Op.DIV, Op.MOD, Op.AND, Op.OR, Op.XOR,
                      Op.SETIN, Op.SETOUT, Op.GETIN, Op.GETOUT, Op.CMP, Op.BRCMP, Op.INDEX,
                      Op.ARRINIT}),
    OTHER: frozenset({Op.REPLACE, Op.ARRSUBSET, Op.STRSUBSET, Op.SETOUT, Op.ARRBUILD,
                      Op.STRCAT, Op.UNFLATTEN, Op.STRINGTONUM}),
}
VARIABLE_SIZE = 0xE  # size nibble: the size in bytes is the instruction's second word

# Short instructions (bit 11 set; bits 10-8 pick one, c_cmd_bytecodes.h ShortOpMap).
SHORT_OPS = (Op.MOV, Op.ACQUIRE, Op.RELEASE, Op.SUBCALL)

# Comparison codes of CMP, TST, BRCMP, BRTST (bits 10-8 of a long instruction).
LT, GT, LTEQ, GTEQ, EQ, NEQ = range(6)

# nbc -EF emits 0x60-0x8F for the enhanced firmware (names checked by compiling with -EF).
ENHANCED = {0x66: "sign", 0x67: "stopthread", 0x68: "start", 0x69: "priority", 0x6A: "fmtnum",
            0x6B: "arrop", 0x6C: "acos", 0x6D: "asin", 0x6E: "atan", 0x6F: "ceil", 0x70: "exp",
            0x71: "floor", 0x72: "tan", 0x73: "tanh", 0x74: "cos", 0x75: "cosh", 0x76: "log",
            0x77: "log10", 0x78: "sin", 0x79: "sinh", 0x7A: "trunc", 0x7B: "frac", 0x7C: "atan2",
            0x7D: "pow", 0x7E: "muldiv", 0x7F: "acosd", 0x80: "asind", 0x81: "atand",
            0x82: "tand", 0x83: "tanhd", 0x84: "cosd", 0x85: "coshd", 0x86: "sind",
            0x87: "sinhd", 0x88: "atan2d", 0x89: "addrof"}


def describe(opcode: int) -> str:
    """The opcode's name for error messages, saying why the standard firmware refuses it."""
    if opcode in Op._value2member_map_:
        return Op(opcode).name
    if opcode in ENHANCED or 0x60 <= opcode <= 0x8F:
        name = ENHANCED.get(opcode, "?")
        return (f"enhanced-firmware opcode 0x{opcode:02X} ({name}): the standard 1.28/1.29 "
                "firmware does not have it (compile without nbc -EF)")
    return f"unknown opcode 0x{opcode:02X}"


# Syscall IDs (c_cmd.c SysCallFuncs; 48 entries, SYSCALL_COUNT).
SYSCALLS = (
    "FileOpenRead", "FileOpenWrite", "FileOpenAppend", "FileRead", "FileWrite", "FileClose",
    "FileResolveHandle", "FileRename", "FileDelete", "SoundPlayFile", "SoundPlayTone",
    "SoundGetState", "SoundSetState", "DrawText", "DrawPoint", "DrawLine", "DrawCircle",
    "DrawRect", "DrawPicture", "SetScreenMode", "ReadButton", "CommLSWrite", "CommLSRead",
    "CommLSCheckStatus", "RandomNumber", "GetStartTick", "MessageWrite", "MessageRead",
    "CommBTCheckStatus", "CommBTWrite", "CommBTRead", "KeepAlive", "IOMapRead", "IOMapWrite",
    "ColorSensorRead", "CommBTOnOff", "CommBTConnection", "CommHSWrite", "CommHSRead",
    "CommHSCheckStatus", "ReadSemData", "WriteSemData", "ComputeCalibValue",
    "UpdateCalibCacheInfo", "DatalogWrite", "DatalogGetTimes", "SetSleepTimeout", "ListFiles",
)
MAX_CALL_ARGS = 16


# Type codes of the dataspace (c_cmd.h) and their sizes in bytes (TC_Size_Table).
class TC(IntEnum):
    VOID = 0
    UBYTE = 1
    SBYTE = 2
    UWORD = 3
    SWORD = 4
    ULONG = 5
    SLONG = 6
    ARRAY = 7
    CLUSTER = 8
    MUTEX = 9
    FLOAT = 10


SIZES = (0, 1, 1, 2, 2, 4, 4, 2, 0, 4, 4)
LAST_INT = TC.SLONG

# GETIN/SETIN fields of one input port (c_cmd.c IO_TYPES_IN; index = port * 6 + field).
IN_TYPE, IN_MODE, IN_ADRAW, IN_NORMRAW, IN_SCALED, IN_INVALID = range(6)
INPUT_FIELDS = (TC.UBYTE, TC.UBYTE, TC.UWORD, TC.UWORD, TC.SWORD, TC.UBYTE)

# GETOUT/SETOUT fields of one output port (c_cmd.c IO_TYPES_OUT; index = port * 15 + field).
(OUT_FLAGS, OUT_MODE, OUT_SPEED, OUT_ACTUAL_SPEED, OUT_TACHO_COUNT, OUT_TACHO_LIMIT,
 OUT_RUN_STATE, OUT_TURN_RATIO, OUT_REG_MODE, OUT_OVERLOAD, OUT_P, OUT_I, OUT_D,
 OUT_BLOCK_TACHO_COUNT, OUT_ROTATION_COUNT) = range(15)
OUTPUT_FIELDS = (TC.UBYTE, TC.UBYTE, TC.SBYTE, TC.SBYTE, TC.SLONG, TC.ULONG, TC.UBYTE,
                 TC.SBYTE, TC.UBYTE, TC.UBYTE, TC.UBYTE, TC.UBYTE, TC.UBYTE, TC.SLONG,
                 TC.SLONG)
NO_OF_INPUTS, NO_OF_OUTPUTS = 4, 3
