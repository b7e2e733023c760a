"""A lab's life: written by ``nxtfleet lab init``, checked before ``nxtfleet up`` uses it.

From the fleet file's ``security:`` section ``init_lab`` writes, into ``security.dir``:

- a development CA (``ca.pem``, ``ca.key``), a server certificate for the router
  (``router.pem``/``.key``; SAN localhost, 127.0.0.1 and the ``--host`` names) and a
  client certificate per principal (``keys/<principal>.pem``/``.key``, CN = the name):
  ``orchestrator``, ``bridge-<brick>`` for every brick, and every security user;
- ``users.txt``: ``user:password`` lines (random) for the router's usrpwd dictionary;
- ``router.json5`` and one client config per principal (files.py).

Running it again keeps the CA, the issued certificates and the passwords (new principals
get theirs); ``force`` makes everything afresh, which invalidates what was handed out.
"""

from __future__ import annotations

import os
import secrets
import stat
from collections.abc import Iterable
from pathlib import Path

from nxtfleet.tool import CommandError

from ..config import FleetConfig
from .acl import access_control
from .files import (
    WILDCARD_HOSTS,
    LabFiles,
    client_config,
    client_endpoints,
    config_for,
    host_of,
    json5,
    listen_endpoints,
    loose_secrets,
    read_config,
    read_passwords,
    router_config,
    router_listen,
)
from .pki import cert_pem, issue, key_pem, load_pair, make_ca, still_good, write_file
from .principal import Lab, Principal


class LabError(CommandError):
    """The lab's files cannot be used; the message says how to make them usable."""


def check_lab(fleet: FleetConfig, wanted: Iterable[str | Principal] | None = None
              ) -> list[str]:
    """What keeps the lab of ``fleet`` from working with this fleet file: missing files,
    principals it has no password for, listen endpoints or an ACL that changed (bricks or
    users added or removed since). Empty when fine."""
    lab = Lab.of(fleet)
    out = lab.dir
    wanted = [Principal.router(), *lab.principals] if wanted is None else \
        [lab.principal(w) for w in wanted]
    if not (out / "router.json5").is_file() and not (out / "users.txt").is_file():
        return [f"there is no lab in {out}"]
    problems = [f"no {path}" for path in (config_for(lab, w, out) for w in wanted)
                if not path.is_file()]
    if problems:
        return problems
    known = read_passwords(out / "users.txt")
    new = [str(p) for p in wanted if p != Principal.router() and str(p) not in known]
    if new:
        problems.append(f"no password for {', '.join(new)} (added to the fleet since)")
    if Principal.router() in wanted:
        router = config_for(lab, Principal.router(), out)
        try:
            written = read_config(router)
        except (ValueError, OSError) as e:
            return [*problems, f"cannot read {router}: {e}"]
        listen = written.get("listen", {})
        expected = router_listen(lab)  # then those a --host added (files.dialed_only)
        if isinstance(listen, dict) and (listen.get("endpoints") or [])[:len(expected)] \
                != expected:
            problems.append(f"router.json5 listens on {listen.get('endpoints')}, the fleet "
                            f"file on {listen_endpoints(lab)}")
        elif written.get("access_control") != access_control(fleet):
            problems.append("the ACL in router.json5 is not the one of the fleet file's bricks "
                            "and users (changed since)")
    return problems


def require_lab(fleet: FleetConfig, wanted: Iterable[str | Principal] | None = None) -> None:
    """LabError telling the user to run ``nxtfleet lab init`` when the lab is not usable
    (see :func:`check_lab`)."""
    problems = check_lab(fleet, wanted)
    if problems:
        raise LabError(f"fleet {fleet.name!r} is secured (security:) but "
                       f"{'; '.join(problems)}. Run `nxtfleet lab init FLEET` first "
                       "(it keeps the CA, certificates and passwords a lab has).")
    loose = loose_secrets(Lab.of(fleet).dir)
    if loose:
        shown = ", ".join(f"{p} ({stat.S_IMODE(p.stat().st_mode):04o})" for p in loose)
        raise LabError("lab files with private keys or passwords may be read by "
                       f"group or others: {shown}. Run `chmod 600 "
                       f"{' '.join(map(str, loose))}` (or `nxtfleet lab init FLEET`, which "
                       "restores the modes).")


def init_lab(fleet: FleetConfig, out: Path | None = None,
             hosts: dict[str, list[str]] | list[str] | None = None,
             force: bool = False) -> LabFiles:
    """Write (or bring up to date) the lab of ``fleet`` in ``out`` (default the fleet's
    ``security.dir``). ``hosts``: extra names/IPs the router is reached by, for its
    certificate (a list, or {anything: [names]} whose values are all used)."""
    lab = Lab.of(fleet)
    security = lab.security
    out = (out or lab.dir).absolute()
    extra = [h for hs in hosts.values() for h in hs] if isinstance(hosts, dict) else \
        list(hosts or [])
    server_hosts = ["localhost", "127.0.0.1", *extra,
                    *(h for h in map(host_of, listen_endpoints(lab))
                      if h and h not in WILDCARD_HOSTS)]
    files = LabFiles(dir=out, endpoints=client_endpoints(lab, extra))
    for d in (out, out / "keys"):  # private keys and passwords live here
        d.mkdir(parents=True, exist_ok=True)
        os.chmod(d, 0o700)

    def put(path: Path, data: bytes, private: bool = False) -> None:
        if path.is_file() and path.read_bytes() == data:
            files.kept.append(path)
            return
        write_file(path, data, private)
        files.written.append(path)

    pair = None if force else load_pair(files.ca, files.ca_key)
    if pair is None:
        ca_cert, ca_key = make_ca(fleet.name)
        put(files.ca_key, key_pem(ca_key), private=True)
        put(files.ca, cert_pem(ca_cert))
        force = True  # a new CA: everything it signs is new
    else:
        ca_cert, ca_key = pair
        files.kept += [files.ca, files.ca_key]

    def certificate(name: str, pem: Path, key_path: Path, server: list[str]) -> None:
        old = None if force else load_pair(pem, key_path)
        if old is not None and still_good(*old, ca_cert, name, server):
            files.kept += [pem, key_path]
            return
        cert, key = issue(ca_cert, ca_key, name, fleet.name, server)
        put(key_path, key_pem(key), private=True)
        put(pem, cert_pem(cert))

    everyone = lab.principals
    if security.tls:
        certificate(str(Principal.router()), files.router_cert, files.router_key,
                    server_hosts)
    for p in everyone:
        files.certs[str(p)] = files.cert_of(p)
        if security.mtls:
            certificate(str(p), *files.cert_of(p), [])

    old_passwords = {} if force else read_passwords(files.users_file)
    passwords = {str(p): old_passwords.get(str(p)) or secrets.token_urlsafe(18)
                 for p in everyone}
    put(files.users_file, "".join(f"{p}:{pw}\n" for p, pw in passwords.items()).encode(),
        private=True)

    router = Principal.router()
    path = files.configs[str(router)] = out / router.config_name
    put(path, json5(f"the Zenoh router of fleet {fleet.name!r}", router_config(lab, files)))
    for p in everyone:
        path = files.configs[str(p)] = out / p.config_name
        put(path, json5(f"principal {str(p)!r} of fleet {fleet.name!r} (holds its password)",
                        client_config(lab, files, p, passwords[str(p)])), private=True)
    for path in loose_secrets(out):  # kept files someone made readable
        os.chmod(path, 0o600)
        files.restored.append(path)
    return files
