"""``nxtfleet lab init``: certificates, passwords and Zenoh config files for a secured fleet.

From the fleet file's ``security:`` section this writes, into ``security.dir``:

- a development CA (``ca.pem``, ``ca.key``), a server certificate for the router
  (``router.pem``/``.key``; SAN localhost, 127.0.0.1 and the ``--host`` names) and a
  client certificate per principal (``keys/<principal>.pem``/``.key``, CN = the name):
  ``orchestrator``, ``bridge-<brick>`` for every brick, and every security user;
- ``users.txt``: ``user:password`` lines (random) for the router's usrpwd dictionary;
- ``router.json5`` (TLS listen, mTLS, usrpwd, an ACL with default deny generated from the
  fleet), ``bridge-<brick>.json5``, ``orchestrator.json5``, ``user-<name>.json5``.

Every path inside a config file is absolute, so a config works from any directory.
Running it again keeps the CA, the issued certificates and the passwords (new principals
get theirs); ``force`` makes everything afresh, which invalidates what was handed out.

The ACL is acl.py's; the certificates are certs.py's.
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from nxtfleet.bridge.tool import CommandError

from .acl import ORCHESTRATOR, access_control, bridge_principal
from .certs import cert_pem, issue, key_pem, load_pair, make_ca, still_good, write_file
from .config import FleetConfig, Security

ROUTER = "router"
LEASE_MS = 3000
# the router's bounds on what has not authenticated yet (Zenoh's defaults: 10 s, 100, 1000;
# with 100 pending, 100 idle sockets to a TCP router locked every user out for 10 s)
ACCEPT_TIMEOUT_MS = 3000  # a link's Zenoh handshake (usrpwd included) must finish in this
ACCEPT_PENDING = 1024  # links in that handshake at once
MAX_SESSIONS = 256  # authenticated sessions
# Zenoh 1.10 pauses its TLS accept loop 100 ms after every failed TLS handshake
# (eclipse-zenoh/zenoh#2685), a timed-out one included: 300 idle sockets cost 30 s of
# admissions once they time out. A long handshake timeout makes sockets that are only
# held cost nothing; a legitimate client's handshake takes milliseconds.
TLS_HANDSHAKE_MS = 60_000
WILDCARD_HOSTS = ("0.0.0.0", "[::]", "::")


def principals(fleet: FleetConfig) -> list[str]:
    """Every principal of a fleet: the orchestrator, one per bridge, the security users."""
    security = fleet.security or Security()
    return [ORCHESTRATOR, *(bridge_principal(b) for b in fleet.brick_names), *security.users]


def lab_dir(fleet: FleetConfig) -> Path:
    return (fleet.security or Security()).dir.absolute()


def config_name(principal: str) -> str:
    """The config file of a principal: router.json5, orchestrator.json5,
    bridge-<brick>.json5, user-<name>.json5."""
    if principal in (ROUTER, ORCHESTRATOR) or principal.startswith("bridge-"):
        return f"{principal}.json5"
    return f"user-{principal}.json5"


def config_for(fleet: FleetConfig, principal: str, out: Path | None = None) -> Path:
    """The Zenoh config file of ``principal`` (``router``, ``orchestrator``,
    ``bridge-<brick>`` or a security user) in the fleet's lab directory."""
    if principal != ROUTER and principal not in principals(fleet):
        raise KeyError(f"unknown principal {principal!r} (fleet {fleet.name!r} has "
                       f"{', '.join(principals(fleet))})")
    return (out or lab_dir(fleet)) / config_name(principal)


def secret_files(out: Path) -> list[Path]:
    """The lab files that hold a private key or a password (mode 0600)."""
    paths = [out / "ca.key", out / "router.key", out / "users.txt",
             *sorted((out / "keys").glob("*.key")),
             *sorted(p for p in out.glob("*.json5") if p.name != config_name(ROUTER))]
    return [p for p in paths if p.is_file()]


def loose_secrets(out: Path) -> list[Path]:
    """Secret files that the group or others may read or write."""
    return [p for p in secret_files(out) if p.stat().st_mode & 0o077]


def read_config(path: Path) -> dict[str, object]:
    """A config file this module wrote (JSON after ``//`` comment lines)."""
    text = "".join(line for line in path.read_text().splitlines(keepends=True)
                   if not line.lstrip().startswith("//"))
    return json.loads(text)


def check_lab(fleet: FleetConfig, wanted: Iterable[str] | None = None) -> list[str]:
    """What keeps the lab of ``fleet`` from working with this fleet file: missing files,
    principals it has no password for, listen endpoints or an ACL that changed (bricks or
    users added or removed since). Empty when fine."""
    out = lab_dir(fleet)
    wanted = [ROUTER, *principals(fleet)] if wanted is None else list(wanted)
    if not (out / "router.json5").is_file() and not (out / "users.txt").is_file():
        return [f"there is no lab in {out}"]
    problems = [f"no {path}" for path in (config_for(fleet, w, out) for w in wanted)
                if not path.is_file()]
    if problems:
        return problems
    known = read_passwords(out / "users.txt")
    new = [p for p in wanted if p != ROUTER and p not in known]
    if new:
        problems.append(f"no password for {', '.join(new)} (added to the fleet since)")
    if ROUTER in wanted:
        try:
            listen = read_config(config_for(fleet, ROUTER, out)).get("listen", {})
        except (ValueError, OSError) as e:
            return [*problems, f"cannot read {config_for(fleet, ROUTER, out)}: {e}"]
        if isinstance(listen, dict) and listen.get("endpoints") != router_listen(fleet):
            problems.append(f"router.json5 listens on {listen.get('endpoints')}, the fleet "
                            f"file on {listen_endpoints(fleet)}")
        elif read_config(config_for(fleet, ROUTER, out)).get("access_control") != \
                access_control(fleet):
            problems.append("the ACL in router.json5 is not the one of the fleet file's bricks "
                            "and users (changed since)")
    return problems


class LabError(CommandError):
    """The lab's files cannot be used; the message says how to make them usable."""


def require_lab(fleet: FleetConfig, wanted: Iterable[str] | None = None) -> None:
    """LabError telling the user to run ``nxtfleet lab init`` when the lab is not usable
    (see :func:`check_lab`)."""
    problems = check_lab(fleet, wanted)
    if problems:
        raise LabError(f"fleet {fleet.name!r} is secured (security:) but "
                         f"{'; '.join(problems)}. Run `nxtfleet lab init FLEET` first "
                         "(it keeps the CA, certificates and passwords a lab has).")
    loose = loose_secrets(lab_dir(fleet))
    if loose:
        shown = ", ".join(f"{p} ({stat.S_IMODE(p.stat().st_mode):04o})" for p in loose)
        raise LabError("lab files with private keys or passwords may be read by "
                         f"group or others: {shown}. Run `chmod 600 "
                         f"{' '.join(map(str, loose))}` (or `nxtfleet lab init FLEET`, which "
                         "restores the modes).")


# --- the lab ------------------------------------------------------------------------------


@dataclass
class LabFiles:
    """What ``init_lab`` wrote (or kept) in ``dir``."""

    dir: Path
    ca: Path
    ca_key: Path
    router_cert: Path
    router_key: Path
    users_file: Path
    configs: dict[str, Path] = field(default_factory=dict)  # principal -> config (+ router)
    certs: dict[str, tuple[Path, Path]] = field(default_factory=dict)  # principal -> pem, key
    endpoints: list[str] = field(default_factory=list)  # what clients connect to
    written: list[Path] = field(default_factory=list)
    kept: list[Path] = field(default_factory=list)
    restored: list[Path] = field(default_factory=list)  # secrets that were not mode 0600

    def config(self, principal: str) -> Path:
        return self.configs[principal]


def _tls_endpoint(endpoint: str, tls: bool) -> str:
    return "tls/" + endpoint[4:] if tls and endpoint.startswith("tcp/") else endpoint


def _host_of(endpoint: str) -> str | None:
    proto, _, address = endpoint.partition("/")
    if proto not in ("tcp", "tls", "udp", "quic"):
        return None
    address = address.split("#")[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return host.strip("[]") or None


def listen_endpoints(fleet: FleetConfig) -> list[str]:
    tls = (fleet.security or Security()).tls
    return [_tls_endpoint(e, tls) for e in fleet.zenoh.listen]


def router_listen(fleet: FleetConfig) -> list[str]:
    """The router's listen endpoints: TLS ones with TLS_HANDSHAKE_MS (endpoint config)."""
    option = f"tls_handshake_timeout_ms={TLS_HANDSHAKE_MS}"
    return [e + (";" if "#" in e else "#") + option if e.startswith("tls/") else e
            for e in listen_endpoints(fleet)]


def client_endpoints(fleet: FleetConfig, hosts: Iterable[str] = ()) -> list[str]:
    """The router's listen endpoints as clients dial them: a wildcard address becomes the
    first ``--host`` (else 127.0.0.1)."""
    first = next(iter(hosts), None) or "127.0.0.1"
    if ":" in first and not first.startswith("["):
        first = f"[{first}]"  # an IPv6 address in an endpoint
    out = []
    for e in listen_endpoints(fleet):
        for wildcard in ("0.0.0.0", "[::]"):
            e = e.replace(f"/{wildcard}:", f"/{first}:")
        out.append(e)
    return out


def _json5(comment: str, data: dict[str, object]) -> bytes:
    return (f"// {comment}\n// written by `nxtfleet lab init`; run it again rather than "
            "editing this file\n" + json.dumps(data, indent=2) + "\n").encode()


def router_config(fleet: FleetConfig, files: LabFiles) -> dict[str, object]:
    security = fleet.security or Security()
    listen = listen_endpoints(fleet)
    connect = [_tls_endpoint(e, security.tls) for e in fleet.zenoh.connect]
    link: dict[str, object] = {"tx": {"lease": LEASE_MS, "keep_alive": 4}}
    if security.tls:
        tls: dict[str, object] = {
            "listen_certificate": str(files.router_cert),
            "listen_private_key": str(files.router_key),
            "root_ca_certificate": str(files.ca),
            "enable_mtls": security.mtls,
        }
        if security.mtls and connect:  # to another router: present the router certificate
            tls |= {"connect_certificate": str(files.router_cert),
                    "connect_private_key": str(files.router_key)}
        link["tls"] = tls
        link["protocols"] = sorted({e.partition("/")[0] for e in [*listen, *connect]})
    config: dict[str, object] = {
        "mode": "router",
        "listen": {"endpoints": router_listen(fleet)},
        "scouting": {"multicast": {"enabled": False}},
        "adminspace": {"enabled": False},
        "transport": {
            "unicast": {"accept_timeout": ACCEPT_TIMEOUT_MS, "accept_pending": ACCEPT_PENDING,
                        "max_sessions": MAX_SESSIONS},
            "link": link,
            "shared_memory": {"enabled": False},
            "auth": {"usrpwd": {"dictionary_file": str(files.users_file)}},
        },
        "access_control": access_control(fleet),
    }
    if connect:
        config["connect"] = {"endpoints": connect}
    return config


def client_config(fleet: FleetConfig, files: LabFiles, principal: str, password: str,
                  wait: bool) -> dict[str, object]:
    security = fleet.security or Security()
    link: dict[str, object] = {"tx": {"lease": LEASE_MS, "keep_alive": 4}}
    if security.tls:
        tls: dict[str, object] = {"root_ca_certificate": str(files.ca)}
        if security.mtls:
            pem, key = files.certs[principal]
            tls |= {"connect_certificate": str(pem), "connect_private_key": str(key),
                    "enable_mtls": True}  # the client needs it too (research §3.3)
        link["tls"] = tls
    connect: dict[str, object] = {"endpoints": files.endpoints}
    if wait:  # a bridge may start before the router: keep trying
        connect["timeout_ms"] = -1
    return {
        "mode": "client",
        "connect": connect,
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": link,
            "shared_memory": {"enabled": False},
            "auth": {"usrpwd": {"user": principal, "password": password}},
        },
    }


def read_passwords(path: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            user, sep, password = line.partition(":")
            if sep and user and password and not user.startswith("#"):
                out[user] = password
    return out


def init_lab(fleet: FleetConfig, out: Path | None = None,
             hosts: dict[str, list[str]] | list[str] | None = None,
             force: bool = False) -> LabFiles:
    """Write (or bring up to date) the lab of ``fleet`` in ``out`` (default the fleet's
    ``security.dir``). ``hosts``: extra names/IPs the router is reached by, for its
    certificate (a list, or {anything: [names]} whose values are all used)."""
    security = fleet.security or Security()
    out = (out or lab_dir(fleet)).absolute()
    extra = [h for hs in hosts.values() for h in hs] if isinstance(hosts, dict) else \
        list(hosts or [])
    server_hosts = ["localhost", "127.0.0.1", *extra,
                    *(h for h in map(_host_of, listen_endpoints(fleet))
                      if h and h not in WILDCARD_HOSTS)]
    files = LabFiles(dir=out, ca=out / "ca.pem", ca_key=out / "ca.key",
                     router_cert=out / "router.pem", router_key=out / "router.key",
                     users_file=out / "users.txt", endpoints=client_endpoints(fleet, extra))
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

    everyone = principals(fleet)
    if security.tls:
        certificate(ROUTER, files.router_cert, files.router_key, server_hosts)
    for p in everyone:
        files.certs[p] = (out / "keys" / f"{p}.pem", out / "keys" / f"{p}.key")
        if security.mtls:
            certificate(p, *files.certs[p], [])

    old_passwords = {} if force else read_passwords(files.users_file)
    passwords = {p: old_passwords.get(p) or secrets.token_urlsafe(18) for p in everyone}
    put(files.users_file, "".join(f"{p}:{pw}\n" for p, pw in passwords.items()).encode(),
        private=True)

    files.configs[ROUTER] = out / config_name(ROUTER)
    put(files.configs[ROUTER], _json5(f"the Zenoh router of fleet {fleet.name!r}",
                                      router_config(fleet, files)))
    for p in everyone:
        path = files.configs[p] = out / config_name(p)
        put(path, _json5(f"principal {p!r} of fleet {fleet.name!r} (holds its password)",
                         client_config(fleet, files, p, passwords[p],
                                       wait=p.startswith("bridge-"))), private=True)
    for path in loose_secrets(out):  # kept files someone made readable
        os.chmod(path, 0o600)
        files.restored.append(path)
    return files
