"""``nxtfleet lab export USER DIR``: one person's lab files, ready to hand over.

DIR gets the CA certificate, the user's certificate and key (with mTLS), its Zenoh config
with those paths relative to the config (zconf reads them so, from any working directory)
and the fleet file with ``security.dir: .``, so that in DIR, wherever it is moved,
``NXTFLEET_PRINCIPAL=USER nxtfleet status`` connects as that user.
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml

from ..config import FleetConfig
from .files import config_for, json5, read_config
from .lifecycle import LabError
from .pki import write_file
from .principal import Lab, Principal


def export_user(fleet: FleetConfig, fleet_file: Path, user: str, out: Path) -> list[Path]:
    """Write ``user``'s files into ``out``; the paths written. LabError: no such user, or
    the lab has no files for it yet (run ``nxtfleet lab init``)."""
    lab = Lab.of(fleet)
    if user not in lab.security.users:
        users = ", ".join(lab.security.users) or "none"
        raise LabError(f"no user {user!r} in security.users of {fleet_file} (users: {users})")
    principal = Principal.user(user)
    source = config_for(fleet, principal)
    if not source.is_file():
        raise LabError(f"no {source}: run `nxtfleet lab init {fleet_file}` first")
    config = read_config(source)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)  # a password and a private key live here
    written: list[Path] = []
    tls = config.get("transport", {}).get("link", {}).get("tls")  # type: ignore[union-attr]
    if isinstance(tls, dict):
        for name, path in list(tls.items()):
            if not isinstance(path, str) or not path:
                continue
            # the CA beside the config, the user's certificate and key in keys/
            relative = Path(Path(path).name) if name == "root_ca_certificate" else Path(
                "keys", Path(path).name)
            write_file(out / relative, Path(path).read_bytes(), name.endswith("_key"))
            tls[name] = str(relative)
            written.append(out / relative)
    target = out / principal.config_name
    write_file(target, json5(f"principal {user!r} of fleet {fleet.name!r}, exported by "
                             "`nxtfleet lab export` (paths relative to this file)", config),
               private=True)
    data = yaml.safe_load(fleet_file.read_text())
    data["security"] = {**(data.get("security") or {}), "dir": "."}
    fleet_copy = out / "fleet.yaml"
    fleet_copy.write_text(f"# fleet {fleet.name!r} for {user}, exported by `nxtfleet lab "
                          f"export`: run nxtfleet here as NXTFLEET_PRINCIPAL={user}\n"
                          + yaml.safe_dump(data, sort_keys=False))
    return [*dict.fromkeys(written), target, fleet_copy]

