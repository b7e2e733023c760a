"""A brick on a link, with every command of the table as a method.

>>> brick = Brick(open_link("sim:demo"))
>>> brick.get_battery_level()
{'voltage': 9000}
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any

from .link import Link, LinkTimeout, open_link
from .protocol import (
    BY_NAME,
    PendingCommunicationError,
    command,
    decode_reply,
    encode_request,
)


class Brick:
    def __init__(self, link: Link | str) -> None:
        self.link = open_link(link) if isinstance(link, str) else link

    def call(self, name: str, *, reply: bool | None = None, timeout: float | None = None,
             **fields: Any) -> dict[str, Any]:
        """Run one command; its reply fields ({} for a no-reply telegram).

        Raises ValidationError before sending, StatusError for a brick error,
        LinkError when the link fails.
        """
        cmd = command(name)
        answer = self.link.transact(encode_request(name, reply=reply, **fields), timeout)
        return {} if answer is None else decode_reply(cmd, answer)

    def ls_query(self, port: int | str, tx_data: bytes, rx_data_length: int,
                 timeout: float = 1.0, poll: float = 0.002) -> bytes:
        """One I2C transaction: LSWRITE, LSGETSTATUS until the bytes are there, LSREAD.

        Returns the last ``rx_data_length`` bytes read: unread bytes of earlier
        transactions pile up in the firmware's buffer ahead of them.
        """
        self.ls_write(port=port, tx_data=tx_data, rx_data_length=rx_data_length)
        deadline = time.monotonic() + timeout
        while True:
            try:
                if self.ls_get_status(port=port)["bytes_ready"] >= rx_data_length:
                    break
            except PendingCommunicationError:
                pass
            if time.monotonic() > deadline:
                raise LinkTimeout(f"{self.link.url}: I2C transaction on port {port} "
                                  f"not done within {timeout:g} s")
            time.sleep(poll)
        data = self.ls_read(port=port)["rx_data"]
        return data[-rx_data_length:] if rx_data_length else b""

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
