"""The ``security`` section: TLS, the lab's directory and its users (for the ACL)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, ValidationInfo, field_validator, model_validator

from .errors import at
from .fields import Check, Names
from .models import Model, in_fleet_dir

USER = re.compile(r"^[A-Za-z0-9_-]+$")
# names of nxtfleet's own principals and lab files (and bridge-<anything>, and the fleet's
# name: refs.py); compared without case, as a case-insensitive file system would
RESERVED_USERS = ("orchestrator", "router", "ca")
RESERVED_TEXT = ("router, orchestrator, ca, bridge-<brick> and the fleet's name are "
                 "nxtfleet's own principals and lab files")


def reserved(user: str, fleet: str | None = None) -> bool:
    name = user.lower()
    return name in RESERVED_USERS or name.startswith("bridge-") or \
        (fleet is not None and name == fleet.lower())


def reserved_message(user: str) -> str:
    return f"user name {user!r} is reserved: {RESERVED_TEXT}; pick another"


def _check_user(value: str) -> str:
    if not USER.match(value):
        raise ValueError(f"{value!r} is not a user name: use letters, digits, '_' and '-' only")
    if reserved(value):
        raise ValueError(reserved_message(value))
    return value


User = Annotated[str, Check(_check_user, {"pattern": USER.pattern})]


class SecurityUser(Model):
    """A person: commands (and watches) some bricks, or only observes the whole fleet.
    ``destructive``: may send DELETE USER FLASH, BOOT and BLUETOOTH FACTORY RESET to its
    bricks (the bridge must also run with --allow-destructive)."""

    bricks: Names = Field(default_factory=list)
    observe: bool = False
    destructive: bool = False

    @model_validator(mode="after")
    def _one_role(self) -> SecurityUser:
        if self.bricks and self.observe:
            raise at("a user either commands bricks or observes, not both: drop bricks "
                     "or observe", "observe")
        if self.destructive and not self.bricks:
            raise at("destructive commands go to a user's own bricks: give it bricks",
                     "destructive")
        if not self.bricks and not self.observe:
            raise ValueError("a user needs bricks (e.g. {bricks: [arm]}) or observe: true")
        return self


class Security(Model):
    """TLS (mutual), user/password per principal and an ACL generated from the fleet;
    ``nxtfleet lab init`` writes the certificates and Zenoh config files into ``dir``."""

    dir: Annotated[Path, Field(validate_default=True)] = Path("lab")
    tls: bool = True
    mutual: bool = True
    users: dict[User, SecurityUser] = Field(
        default_factory=dict, json_schema_extra={"propertyNames": {"pattern": USER.pattern}})

    @field_validator("dir", mode="before")
    @classmethod
    def _dir(cls, value: Any, info: ValidationInfo) -> Any:
        """Relative to the fleet file (when loaded from one); need not exist yet."""
        path = in_fleet_dir(value, info, "directory")
        return path if (info.context or {}).get("base_dir") is None else path.absolute()

    @model_validator(mode="after")
    def _mutual_needs_tls(self) -> Security:
        if self.mutual and not self.tls and "mutual" in self.model_fields_set:
            raise at("mutual (client certificates) needs tls: true", "mutual")
        return self

    @property
    def mtls(self) -> bool:
        """Clients present certificates: TLS on and mutual."""
        return self.tls and self.mutual
