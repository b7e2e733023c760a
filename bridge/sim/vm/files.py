"""A small in-memory loader for the VM's file syscalls, until the flash file system is wired.

It keeps data files the way the loader does for a program (d_loader.c, research
system-commands.md §3): OPEN WRITE reserves a size, WRITE never goes past it
(0x84), a data file is listed as soon as it is opened, names compare ignoring
case, 16 handles and 4 write buffers are shared. What it leaves out: flash
geometry (sectors, the free-flash formula), linear and system files, and the
leaked handles of the real loader's error paths.
"""

from __future__ import annotations

from dataclasses import dataclass

SUCCESS, NOMOREHANDLES, NOSPACE, NOMOREFILES = 0x0000, 0x8100, 0x8200, 0x8300
EOFEXSPECTED, ENDOFFILE, FILENOTFOUND, HANDLEALREADYCLOSED = 0x8400, 0x8500, 0x8700, 0x8800
FILEISBUSY, NOWRITEBUFFERS, APPENDNOTPOSSIBLE, FILEISFULL = 0x8B00, 0x8C00, 0x8D00, 0x8E00
FILEEXISTS, ILLEGALFILENAME, ILLEGALHANDLE = 0x8F00, 0x9200, 0x9300
HANDLES, WRITE_BUFFERS, MAX_FILES, NAME_LENGTH = 16, 4, 127, 19
USER_FLASH = 121_124  # FreeUserFlash of an empty brick (research system-commands.md §3)


@dataclass
class _File:
    name: str
    data: bytearray
    size: int  # FileSize: what OPEN WRITE reserved


@dataclass
class _Handle:
    file: _File
    mode: str  # 'r' or 'w'
    at: int = 0


class MemoryFiles:
    def __init__(self, files: dict[str, bytes] | None = None) -> None:
        self.files: dict[str, _File] = {}
        self.handles: dict[int, _Handle] = {}
        for filename, data in (files or {}).items():
            self.files[filename.lower()] = _File(filename, bytearray(data), len(data))

    def _handle(self) -> int | None:
        return next((h for h in range(HANDLES) if h not in self.handles), None)

    def _busy(self, f: _File) -> bool:
        return any(h.file is f for h in self.handles.values())

    def open_read(self, name: str) -> tuple[int, int]:
        f, h = self.files.get(name.lower()), self._handle()
        if h is None:
            return NOMOREHANDLES, 0
        if f is None or not f.data:
            return FILENOTFOUND | h, 0
        self.handles[h] = _Handle(f, "r")
        return h, len(f.data)

    def open_write(self, name: str, size: int) -> int:
        h = self._handle()
        if h is None:
            return NOMOREHANDLES
        if len(name) > NAME_LENGTH:
            return ILLEGALFILENAME | h
        if name.lower() in self.files:
            return FILEEXISTS | h
        if len(self.files) >= MAX_FILES:
            return NOMOREFILES | h
        if sum(x.mode == "w" for x in self.handles.values()) >= WRITE_BUFFERS:
            return NOWRITEBUFFERS | h
        if size > USER_FLASH - sum(f.size for f in self.files.values()):
            return NOSPACE | h
        f = self.files[name.lower()] = _File(name, bytearray(), size)
        self.handles[h] = _Handle(f, "w")
        return h

    def open_append(self, name: str) -> tuple[int, int]:
        f, h = self.files.get(name.lower()), self._handle()
        if h is None:
            return NOMOREHANDLES, 0
        if f is None:
            return FILENOTFOUND | h, 0
        if self._busy(f):
            return FILEISBUSY | h, 0
        if len(f.data) >= f.size:
            return FILEISFULL | h, 0
        self.handles[h] = _Handle(f, "w", len(f.data))
        return h, f.size - len(f.data)

    def read(self, handle: int, count: int) -> tuple[int, bytes]:
        h = self.handles.get(handle)
        if h is None or h.mode != "r":
            return ILLEGALHANDLE | (handle & 0xFF), b""
        data = bytes(h.file.data[h.at:h.at + count])
        h.at += len(data)
        return (ENDOFFILE if len(data) < count else SUCCESS) | handle, data

    def write(self, handle: int, data: bytes) -> tuple[int, int]:
        h = self.handles.get(handle)
        if h is None or h.mode != "w":
            return ILLEGALHANDLE | (handle & 0xFF), 0
        room = h.file.size - len(h.file.data)
        written = data[:room]
        h.file.data += written
        return (EOFEXSPECTED if len(written) < len(data) else SUCCESS) | handle, len(written)

    def close(self, handle: int) -> int:
        if handle >= HANDLES:
            return SUCCESS | handle
        if self.handles.pop(handle, None) is None:
            return HANDLEALREADYCLOSED | handle
        return SUCCESS | handle

    def crop(self, handle: int) -> int:
        h = self.handles.get(handle)
        if h is not None:
            h.file.size = len(h.file.data)
        return self.close(handle)

    def delete(self, name: str) -> int:
        f = self.files.get(name.lower())
        if f is None:
            return FILENOTFOUND
        if self._busy(f):
            return FILEISBUSY
        del self.files[name.lower()]
        return SUCCESS

    def rename(self, old: str, new: str) -> int:
        if new.lower() in self.files:
            return FILEEXISTS
        f = self.files.get(old.lower())
        if f is None:
            return FILENOTFOUND
        if self._busy(f):
            return FILEISBUSY
        del self.files[old.lower()]
        f.name = new
        self.files[new.lower()] = f
        return SUCCESS

    def find(self, pattern: str) -> list[str]:
        """Exact names, '*.*', 'NAME.*' and '*.EXT' (d_loader.c dLoaderInsertSearchStr, in
        its simplest forms); newest first, as the loader lists them."""
        p = pattern.lower()
        names = [f.name for f in reversed(self.files.values())]
        if "*.*" in p:
            return names
        if p.endswith(".*"):
            return [n for n in names if n.lower().startswith(p[:-1])]
        if p.startswith("*."):
            return [n for n in names if p[1:] in n.lower()]
        return [n for n in names if n.lower() == p]

    def contents(self, name: str) -> bytes | None:
        """A file's data (for tests and for the brick's upload/download path)."""
        f = self.files.get(name.lower())
        return None if f is None else bytes(f.data)
