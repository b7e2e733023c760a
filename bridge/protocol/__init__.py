"""The NXT direct-command protocol, from LEGO's spec, as one table (``spec.py``).

>>> encode_request("play_tone", frequency=440, duration=200)
b'\\x80\\x03\\xb8\\x01\\xc8\\x00'
"""

from .codec import (
    build_request,
    coerce_fields,
    command,
    decode_reply,
    decode_request,
    destructive,
    encode_reply,
    encode_request,
    lookup_opcode,
    request_length,
    wants_reply,
)
from .enums import Mode, RegulationMode, RunState, SensorMode, SensorType
from .framing import Deframer, frame
from .spec import (
    BY_NAME,
    COMMANDS,
    DESTRUCTIVE,
    DESTRUCTIVE_BY_NAME,
    DIRECT_COMMANDS,
    MAX_MESSAGE,
    MAX_TELEGRAM,
    Command,
    Destructive,
)
from .status import (
    STATUS,
    EmptyMailboxError,
    NoActiveProgramError,
    NxtError,
    PendingCommunicationError,
    ProtocolError,
    Refused,
    StatusError,
    ValidationError,
    describe,
)

__all__ = [
    "BY_NAME",
    "COMMANDS",
    "DESTRUCTIVE",
    "DESTRUCTIVE_BY_NAME",
    "DIRECT_COMMANDS",
    "MAX_MESSAGE",
    "MAX_TELEGRAM",
    "STATUS",
    "Command",
    "Deframer",
    "Destructive",
    "EmptyMailboxError",
    "Mode",
    "NoActiveProgramError",
    "NxtError",
    "PendingCommunicationError",
    "ProtocolError",
    "Refused",
    "RegulationMode",
    "RunState",
    "SensorMode",
    "SensorType",
    "StatusError",
    "ValidationError",
    "build_request",
    "coerce_fields",
    "command",
    "decode_reply",
    "decode_request",
    "describe",
    "destructive",
    "encode_reply",
    "encode_request",
    "frame",
    "lookup_opcode",
    "request_length",
    "wants_reply",
]
