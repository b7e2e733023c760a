"""A simulated brick's flash on disk: ``nxtfleet sim --flash DIR`` keeps DIR/flash.json.

The image holds what survives a power cycle on a brick: the file table (newest
first, each file with its type, sizes, sectors and the bytes a reader sees) and
the brick's name (which a real brick keeps in its Bluetooth chip). It is
written whole and atomically after each change; an image that does not make a
consistent flash is refused with the reason, never overwritten.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

from . import flash as fl

log = logging.getLogger(__name__)

IMAGE = "flash.json"
IMAGE_FORMAT = "nxtfleet-flash/1"


def snapshot(flash: fl.Flash) -> list[dict[str, Any]]:
    """The file table as the flash holds it: uploads in progress are not in it."""
    return [{"name": f.name, "kind": f.kind, "file_size": f.file_size,
             "data_size": f.data_size, "header": f.header, "sectors": list(f.sectors),
             "data": f.content.hex()} for f in flash.table]


def restore(files: list[dict[str, Any]]) -> fl.Flash:
    """A flash after power-on holding these files; ValueError if no flash could hold them."""
    flash = fl.Flash()
    seen: set[int] = set()
    try:
        for item in files:
            data = bytes.fromhex(item["data"])
            f = fl.File(str(item["name"]), int(item["kind"]), int(item["file_size"]),
                        int(item["data_size"]), int(item["header"]),
                        [int(s) for s in item["sectors"]], bytearray(data))
            if (f.kind not in fl.KINDS.values() or not 0 <= f.data_size <= f.file_size
                    or len(data) != f.data_size or len(f.name.encode("latin-1")) > fl.NAME_MAX
                    or len(f.sectors) != fl.occupied_sectors(f.header, f.file_size)
                    or not all(0 <= s < fl.SECTORS and s not in seen for s in f.sectors)):
                raise ValueError(f"file {f.name!r} is inconsistent")
            seen.update(f.sectors)
            flash.table.append(f)
    except (KeyError, TypeError, ValueError, UnicodeEncodeError) as e:
        raise ValueError(f"not a flash image: {e}") from None
    if len(flash.table) > fl.MAX_FILES:
        raise ValueError(f"not a flash image: {len(flash.table)} files (at most {fl.MAX_FILES})")
    flash.boot()
    return flash


class FlashStoreError(Exception):
    """A --flash directory that cannot be used: one line saying why."""


class FlashStore:
    """A brick's flash and name in DIR/flash.json, written atomically after each change."""

    def __init__(self, directory: str | Path) -> None:
        self.dir = Path(directory)
        self.path = self.dir / IMAGE
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise FlashStoreError(f"{self.dir}: cannot create: {e.strerror}") from None
        if not os.access(self.dir, os.W_OK | os.X_OK):
            raise FlashStoreError(f"{self.dir}: not writable")
        self._warned = False

    def load(self) -> tuple[str, fl.Flash] | None:
        """(brick name, flash) kept here, or None for a new directory."""
        if not self.path.exists():
            return None
        try:
            image = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise FlashStoreError(f"{self.path}: not readable as a flash image: {e}") from None
        if not isinstance(image, dict) or image.get("format") != IMAGE_FORMAT:
            raise FlashStoreError(f"{self.path}: not a flash image (format {IMAGE_FORMAT})")
        name = image.get("brick_name")
        if not isinstance(name, str) or len(name.encode("latin-1", "replace")) > 15:
            raise FlashStoreError(f"{self.path}: brick_name must be at most 15 characters")
        try:
            return name, restore(image.get("files"))
        except ValueError as e:
            raise FlashStoreError(f"{self.path}: {e}") from None

    def save(self, brick_name: str, flash: fl.Flash) -> None:
        image = {"format": IMAGE_FORMAT, "brick_name": brick_name, "files": snapshot(flash)}
        tmp = self.path.with_name(f".{IMAGE}.{os.getpid()}.tmp")
        try:
            tmp.write_text(json.dumps(image, indent=1), encoding="utf-8")
            os.replace(tmp, self.path)
        except OSError as e:
            if not self._warned:  # keep simulating; the brick's memory is still right
                log.warning("cannot save the flash to %s: %s", self.path, e.strerror)
                self._warned = True
