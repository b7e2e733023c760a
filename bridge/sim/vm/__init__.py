"""A virtual machine for .rxe programs, as LEGO firmware 1.29 runs them (c_cmd.c).

``VM`` runs one program on a ``device.Brick``; ``simbrick.RxeProgram`` plugs it into
the simulated brick. Module map: ``rxe`` the file format, ``ops`` the instruction set
as data, ``memory`` the dataspace, ``interp`` decoding, ``poly`` polymorphic
arithmetic, ``vm`` scheduling, ``syscalls``, ``display``, ``iomap``, ``files``.
"""

from .device import Brick, Files
from .errors import Fault, RxeError, Status
from .files import FlashFiles
from .rxe import Image, parse
from .simbrick import RxeProgram, SimBrickIO
from .vm import BUDGET, VM, Prog, ProgramError

__all__ = ["BUDGET", "VM", "Brick", "Fault", "Files", "FlashFiles", "Image", "Prog",
           "ProgramError", "RxeError", "RxeProgram", "SimBrickIO", "Status", "parse"]
