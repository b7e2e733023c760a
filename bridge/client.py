"""A brick on a link, with every command of the table as a method.

>>> brick = Brick(open_link("sim:demo"))
>>> brick.get_battery_level()
{'voltage': 9000}
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

from .link import Link, open_link
from .protocol import BY_NAME, command, decode_reply, encode_request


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
