"""What a fleet's items say about each other: plain functions over a fleet file's data.

A relay, a step and a user name bricks; bricks, relays and users are named once; a relay's
writers are users who command its source brick; a user is not named like the fleet.
:func:`roster_of` reads the declared bricks (each validated alone, so one broken brick
does not hide the others' names and roles), :func:`references` lists the problems between
the items that validate on their own, at the paths where a user fixes them. The steps read
their bricks and roles from the same :class:`Roster` (steps.py).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from nxtfleet.bridge.contract.keys import BRICK_NAME
from nxtfleet.bridge.protocol.vocab import MOTOR_PORTS

from .errors import Problem, unknown_brick
from .models import BrickSpec, Relay, ZenohSettings
from .security import Security, reserved, reserved_message
from .source import MAX_BRICKS

M = TypeVar("M", bound=BaseModel)


@dataclass(frozen=True)
class Roster:
    """The bricks a step or relay may name. ``bricks``: each declared brick's spec, or None
    for one that did not validate (its name counts; its roles are not known). ``bricks``
    None: not known, in a fleet file whose bricks are unreadable (nothing is checked) or,
    with ``fleet`` false, without a fleet file (any brick; motors by port only)."""

    bricks: Mapping[str, BrickSpec | None] | None
    fleet: bool = True

    @classmethod
    def of(cls, bricks: Iterable[BrickSpec]) -> Roster:
        return cls({b.name: b for b in bricks})

    def unknown(self, name: str) -> str | None:
        """Why ``name`` is no brick of the fleet; None when it is (or cannot be told)."""
        if self.bricks is None or name in self.bricks:
            return None
        return unknown_brick(name, self.bricks)

    def motor_port(self, brick: str, motor: str) -> str | None:
        """The port of ``brick``'s ``motor`` (a port or a role); None when that cannot be
        told; ValueError saying what is wrong."""
        if self.bricks is not None:
            if brick not in self.bricks:
                raise ValueError(unknown_brick(brick, self.bricks))
            spec = self.bricks[brick]
            if spec is not None:
                try:
                    return spec.motor_port(motor)
                except KeyError as e:
                    raise ValueError(e.args[0]) from None
        if motor in MOTOR_PORTS:
            return motor
        if self.bricks is None and not self.fleet:
            raise ValueError(f"motor {motor!r}: a role needs the fleet file; use a port "
                             "A, B or C")
        return None


NO_FLEET = Roster(None, fleet=False)


def valid(model: type[M], value: Any, context: Any = None) -> M | None:
    """``value`` as a ``model``, or None when it does not validate (its own problems are
    the model's to report)."""
    try:
        return model.model_validate(value, context=context)
    except ValidationError:
        return None


def _name_of(brick: Any) -> Any:
    return brick.name if isinstance(brick, BrickSpec) else \
        brick.get("name") if isinstance(brick, dict) else None


def roster_of(bricks: Any, context: Any = None) -> Roster:
    """The bricks a fleet file's ``bricks`` list declares (the first of a name counts)."""
    if not isinstance(bricks, list) or not bricks or len(bricks) > MAX_BRICKS:
        return Roster(None)
    specs: dict[str, BrickSpec | None] = {}
    for brick in bricks:
        name = _name_of(brick)
        if isinstance(name, str) and name not in specs:
            specs[name] = valid(BrickSpec, brick, context)
    return Roster(specs)


def references(data: Mapping[Any, Any], roster: Roster, context: Any = None) -> list[Problem]:
    """The problems between the items of a fleet file's mapping ``data`` (its steps are
    steps.py's), for the items that validate on their own."""
    raw_relays = data.get("relays")
    relays = [(i, relay) for i, item in enumerate(raw_relays)
              if (relay := valid(Relay, item, context)) is not None] \
        if isinstance(raw_relays, list) else []
    declared = data.get("security") is not None
    security = valid(Security, data["security"], context) if declared else None
    return [*_duplicate_bricks(data.get("bricks")), *_relays(relays, roster),
            *_users(data, security, roster), *_zenoh_config(data, security, context),
            *_writers(relays, declared, security)]


def _duplicate_bricks(bricks: Any) -> list[Problem]:
    first: dict[str, int] = {}
    problems: list[Problem] = []
    for i, brick in enumerate(bricks if isinstance(bricks, list) else []):
        name = _name_of(brick)
        if not isinstance(name, str):
            continue
        if name in first:
            problems.append((("bricks", i, "name"), f"duplicate brick name {name!r} "
                                                    f"(bricks[{first[name]}] has it)"))
        else:
            first[name] = i
    return problems


def _relays(relays: list[tuple[int, Relay]], roster: Roster) -> list[Problem]:
    first: dict[tuple[str, int, str, int], int] = {}
    problems: list[Problem] = []
    for i, relay in relays:
        problems += [(("relays", i, end), problem)
                     for end, brick in (("from", relay.from_brick), ("to", relay.to_brick))
                     if (problem := roster.unknown(brick))]
        route = (relay.from_brick, relay.from_box, relay.to_brick, relay.to_box)
        if route in first:
            problems.append((("relays", i), f"duplicate relay {relay} (relays[{first[route]}] "
                                            "has it)"))
        else:
            first[route] = i
    return problems


def _user_names(security: Any) -> list[Any]:
    if isinstance(security, Security):
        return list(security.users)
    users = security.get("users") if isinstance(security, dict) else None
    return list(users) if isinstance(users, dict) else []


def _users(data: Mapping[Any, Any], security: Security | None,
           roster: Roster) -> list[Problem]:
    """Users named like the fleet (they would share its commander tokens); a user's bricks."""
    fleet = data.get("name")
    problems: list[Problem] = []
    if isinstance(fleet, str) and BRICK_NAME.match(fleet):
        problems += [(("security", "users", user), reserved_message(user))
                     for user in _user_names(data.get("security"))
                     if isinstance(user, str) and reserved(user, fleet) and not reserved(user)]
    if security is not None:
        problems += [(("security", "users", user, "bricks", i), problem)
                     for user, spec in security.users.items()
                     for i, brick in enumerate(spec.bricks)
                     if (problem := roster.unknown(brick))]
    return problems


def _zenoh_config(data: Mapping[Any, Any], security: Security | None,
                  context: Any) -> list[Problem]:
    zenoh = valid(ZenohSettings, data.get("zenoh") or {}, context)
    if security is None or zenoh is None or zenoh.config is None:
        return []
    return [(("security",), "security generates the Zenoh config files (nxtfleet lab init); "
                            "drop zenoh.config or the security section")]


def _writers(relays: list[tuple[int, Relay]], declared: bool,
             security: Security | None) -> list[Problem]:
    """A relay's writers, checked against the users (when the security section validates)."""
    if declared and security is None:
        return []
    return [(("relays", i, "writers", j), problem)
            for i, relay in relays for j, user in enumerate(relay.writers)
            if (problem := _writer_problem(user, relay, security))]


def _writer_problem(user: str, relay: Relay, security: Security | None) -> str | None:
    """Why ``user`` cannot be a writer of ``relay`` (None when it can)."""
    if security is None:
        return "writers are users of the lab's ACL: the fleet has no security section"
    if user not in security.users:
        known = ", ".join(security.users) or "none"
        return f"unknown user {user!r} (security.users: {known})"
    if relay.from_brick not in security.users[user].bricks:
        return (f"{user!r} does not command {relay.from_brick!r}, so it writes nothing "
                f"there (security.users.{user}.bricks)")
    return None
