"""Who is who in a secured lab: principals, and a fleet's security settings resolved once.

A principal is what the router knows a session by: its username and, with mTLS, its
certificate's common name. Its kind says what it may do and which files it has; its
name is never parsed to find that out.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from ..config import FleetConfig, Security

ROUTER = "router"
ORCHESTRATOR = "orchestrator"


class Kind(StrEnum):
    ROUTER = "router"
    ORCHESTRATOR = "orchestrator"
    BRIDGE = "bridge"  # one per brick
    USER = "user"  # security.users


@dataclass(frozen=True)
class Principal:
    kind: Kind
    name: str = ""  # a bridge's brick, a user's name

    @classmethod
    def router(cls) -> Principal:
        return cls(Kind.ROUTER)

    @classmethod
    def orchestrator(cls) -> Principal:
        return cls(Kind.ORCHESTRATOR)

    @classmethod
    def bridge(cls, brick: str) -> Principal:
        return cls(Kind.BRIDGE, brick)

    @classmethod
    def user(cls, name: str) -> Principal:
        return cls(Kind.USER, name)

    def __str__(self) -> str:
        """The username (and certificate CN): router, orchestrator, bridge-<brick>, <user>."""
        if self.kind is Kind.BRIDGE:
            return f"bridge-{self.name}"
        return self.name if self.kind is Kind.USER else self.kind.value

    @property
    def config_name(self) -> str:
        """Its Zenoh config file: router.json5, orchestrator.json5, bridge-<brick>.json5,
        user-<name>.json5 (a user's name cannot be taken for another kind's file)."""
        return f"user-{self.name}.json5" if self.kind is Kind.USER else f"{self}.json5"


@dataclass(frozen=True)
class Lab:
    """A fleet as its lab sees it: the security settings (the defaults when the fleet file
    has no ``security:``, as ``nxtfleet lab init`` writes them then) and its principals."""

    fleet: FleetConfig
    security: Security

    @classmethod
    def of(cls, fleet: FleetConfig) -> Lab:
        return cls(fleet, fleet.security or Security())

    @property
    def dir(self) -> Path:
        return self.security.dir.absolute()

    @property
    def principals(self) -> list[Principal]:
        """The orchestrator, one bridge per brick, the security users (not the router)."""
        return [Principal.orchestrator(), *map(Principal.bridge, self.fleet.brick_names),
                *map(Principal.user, self.security.users)]

    def principal(self, who: str | Principal) -> Principal:
        """The principal called ``who`` (the router included); KeyError if none is."""
        if isinstance(who, Principal):
            return who
        for p in [Principal.router(), *self.principals]:
            if str(p) == who:
                return p
        raise KeyError(f"unknown principal {who!r} (fleet {self.fleet.name!r} has "
                       f"{', '.join(map(str, self.principals))})")
