"""A brick on a link, with every command of the table as a method.

>>> brick = Brick(open_link("sim:demo"))
>>> brick.get_battery_level()
{'voltage': 9000}
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from .link import Link, open_link
from .protocol import BY_NAME, command, decode_reply, encode_request, exchange, files
from .protocol.exchange import LS_POLL_S
from .protocol.vocab import RESPONSE_BOXES


class Brick:
    def __init__(self, link: Link | str) -> None:
        self.link = open_link(link) if isinstance(link, str) else link

    def call(self, name: str, *, reply: bool | None = None, timeout: float | None = None,
             **fields: Any) -> dict[str, Any]:
        """Run one command; its reply fields ({} for a no-reply telegram).

        Raises ValidationError before sending, StatusError for a brick error,
        LinkError when the link fails.
        """
        cmd = command(name)  # telegrams as large as this link carries (WRITE, READ)
        answer = self.link.transact(encode_request(name, reply=reply, link_type=self.link.type,
                                                   **fields), timeout)
        return {} if answer is None else decode_reply(cmd, answer)

    def ls_query(self, port: int | str, tx_data: bytes, rx_data_length: int,
                 timeout: float = 1.0, poll: float = LS_POLL_S) -> bytes:
        """One I2C transaction: LSWRITE, LSGETSTATUS until the bytes are there, LSREAD
        (protocol/exchange.py ``ls_query``; LinkTimeout after ``timeout`` s).

        Returns the last ``rx_data_length`` bytes read: unread bytes of earlier
        transactions pile up in the firmware's buffer ahead of them.
        """
        return self.link.run(exchange.ls_query(port, tx_data, rx_data_length, timeout, poll))

    def read_boxes(self, boxes: Iterable[int] = RESPONSE_BOXES) -> list[tuple[int, bytes]]:
        """Every message waiting in the response boxes (10-19), box by box and oldest first,
        taken out of them (MESSAGEREAD with remove; NoActiveProgramError when no program
        runs). The bridge drains a running program's boxes the same way."""
        messages: list[tuple[int, bytes]] = []
        self.link.run(exchange.read_boxes(lambda box, m: messages.append((box, m)), boxes))
        return messages

    # -- whole files (protocol/files.py) --------------------------------------------------

    def files(self, pattern: str = files.ALL) -> list[tuple[str, int]]:
        """[(name, size)] of the brick's files matching ``pattern``, newest first."""
        return self.link.run(files.list_files(pattern))

    def upload(self, source: str | Path | bytes, name: str | None = None,
               verify: str = "size", progress: files.Progress | None = None) -> dict[str, Any]:
        """Put a local file (or bytes, then ``name`` is needed) on the brick: skipped if it
        holds the same, else a different file of the name replaced; verified. UploadError
        says why not, with nothing of it left behind."""
        data, name = files.file_source(source, name)
        return self.link.run(files.upload(name, data, self.link.type, progress,
                                          verify=verify))

    def download(self, name: str) -> bytes:
        return self.link.run(files.download(name, self.link.type))

    def delete(self, file_name: str, stop: bool = False) -> bool:
        """Delete a file; False if there was none. ``stop``: stop a program running it."""
        return self.link.run(files.delete(file_name, stop))

    def __getattr__(self, name: str) -> Callable[..., dict[str, Any]]:
        if name in BY_NAME:
            return functools.partial(self.call, name)
        raise AttributeError(name)

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> Brick:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

