"""The VM's file syscalls on the brick's flash: ``device.Files`` over ``flash.Flash``.

A program's file calls are loader requests (c_loader.c ``cLoaderFileRq``) on the same
file system and the same 16 handles as the host's system commands (flash.py models
d_loader.c): a handle a program holds is busy for DELETE over USB, and a file it
writes is what READ returns. Each call answers the loader's 16-bit status word, the
error byte (protocol/status.py) in the high byte and the handle in the low byte.
"""

from __future__ import annotations

from ..flash import OK, Flash


def word(status: int, handle: int) -> int:
    """LOADER_STATUS: the error byte over the handle (c_loader.iom LOADER_ERR, LOADER_HANDLE)."""
    return (status << 8 | handle) & 0xFFFF


class FlashFiles:
    def __init__(self, flash: Flash | None = None) -> None:
        self.flash = flash if flash is not None else Flash()

    def open_read(self, name: str) -> tuple[int, int]:
        status, h, size = self.flash.open_read(name)
        return word(status, h), size

    def open_write(self, name: str, size: int) -> int:
        """cCmdWrapFileOpenWrite asks for OPENWRITEDATA: a program's files are data files."""
        status, h = self.flash.open_write(name, size, "data")
        return word(status, h)

    def open_append(self, name: str) -> tuple[int, int]:
        status, h, free = self.flash.open_append(name)
        return word(status, h), free

    def read(self, handle: int, count: int) -> tuple[int, bytes]:
        status, data = self.flash.read(handle, count)
        return word(status, handle), data

    def write(self, handle: int, data: bytes) -> tuple[int, int]:
        status, written = self.flash.write(handle, data)
        return word(status, handle), written

    def close(self, handle: int) -> int:
        return word(*self.flash.close(handle))

    def crop(self, handle: int) -> int:
        return word(*self.flash.crop(handle))

    def delete(self, name: str) -> int:
        return word(self.flash.delete(name), 0)

    def rename(self, old: str, new: str) -> int:
        return word(self.flash.rename(old, new), 0)

    def find(self, pattern: str) -> list[str]:
        """cCmdWrapListFiles: FINDFIRST, then CLOSE and FINDNEXT on the closed handle (the
        loader searches on with what it holds) until nothing more matches."""
        status, h, found = self.flash.find_first(pattern)
        names = []
        while status == OK and found is not None:
            names.append(found.name)
            self.flash.close(h)
            status, h, found = self.flash.find_next(h)
        return names

    def contents(self, name: str) -> bytes | None:
        """A file's data as a reader sees it (for tests)."""
        found = self.flash.get(name)
        return None if found is None else found.content
