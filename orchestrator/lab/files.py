"""A lab's files: where each one lives in the lab directory, and the Zenoh configs in them.

``router.json5`` (TLS listen, mTLS, usrpwd, the ACL, the router's bounds on what has not
authenticated yet) and one client config per principal. Every path inside a config is
absolute, so a config works from any directory.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from nxtfleet.bridge import zconf

from ..config import FleetConfig
from .acl import access_control
from .principal import Kind, Lab, Principal

LEASE_MS = zconf.LEASE_MS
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
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


@dataclass
class LabFiles:
    """The files of the lab in ``dir``, and what ``init_lab`` wrote, kept or restored."""

    dir: Path
    configs: dict[str, Path] = field(default_factory=dict)  # principal -> config (+ router)
    certs: dict[str, tuple[Path, Path]] = field(default_factory=dict)  # principal -> pem, key
    endpoints: list[str] = field(default_factory=list)  # what clients connect to
    written: list[Path] = field(default_factory=list)
    kept: list[Path] = field(default_factory=list)
    restored: list[Path] = field(default_factory=list)  # secrets that were not mode 0600

    @property
    def ca(self) -> Path:
        return self.dir / "ca.pem"

    @property
    def ca_key(self) -> Path:
        return self.dir / "ca.key"

    @property
    def router_cert(self) -> Path:
        return self.dir / "router.pem"

    @property
    def router_key(self) -> Path:
        return self.dir / "router.key"

    @property
    def users_file(self) -> Path:
        return self.dir / "users.txt"

    def cert_of(self, principal: Principal) -> tuple[Path, Path]:
        return self.dir / "keys" / f"{principal}.pem", self.dir / "keys" / f"{principal}.key"

    def config(self, principal: str | Principal) -> Path:
        return self.configs[str(principal)]


def config_for(fleet: FleetConfig | Lab, principal: str | Principal,
               out: Path | None = None) -> Path:
    """The Zenoh config file of ``principal`` (``router``, ``orchestrator``,
    ``bridge-<brick>`` or a security user) in the fleet's lab directory; KeyError for a
    principal the fleet does not have."""
    lab = fleet if isinstance(fleet, Lab) else Lab.of(fleet)
    return (out or lab.dir) / lab.principal(principal).config_name


def secret_files(out: Path) -> list[Path]:
    """The lab files that hold a private key or a password (mode 0600)."""
    router = Principal.router().config_name
    paths = [out / "ca.key", out / "router.key", out / "users.txt",
             *sorted((out / "keys").glob("*.key")),
             *sorted(p for p in out.glob("*.json5") if p.name != router)]
    return [p for p in paths if p.is_file()]


def loose_secrets(out: Path) -> list[Path]:
    """Secret files that the group or others may read or write."""
    return [p for p in secret_files(out) if p.stat().st_mode & 0o077]


def read_config(path: Path) -> dict[str, object]:
    """A config file this package wrote (JSON after ``//`` comment lines)."""
    text = "".join(line for line in path.read_text().splitlines(keepends=True)
                   if not line.lstrip().startswith("//"))
    return json.loads(text)


def json5(comment: str, data: dict[str, object]) -> bytes:
    return (f"// {comment}\n// written by `nxtfleet lab init`; run it again rather than "
            "editing this file\n" + json.dumps(data, indent=2) + "\n").encode()


def read_passwords(path: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            user, sep, password = line.partition(":")
            if sep and user and password and not user.startswith("#"):
                out[user] = password
    return out


# --- endpoints ------------------------------------------------------------------------------


def _tls_endpoint(endpoint: str, tls: bool) -> str:
    return "tls/" + endpoint[4:] if tls and endpoint.startswith("tcp/") else endpoint


def host_of(endpoint: str) -> str | None:
    proto, _, address = endpoint.partition("/")
    if proto not in ("tcp", "tls", "udp", "quic"):
        return None
    address = address.split("#")[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return host.strip("[]") or None


def listen_endpoints(lab: Lab) -> list[str]:
    return [_tls_endpoint(e, lab.security.tls) for e in lab.fleet.zenoh.listen]


def router_listen(lab: Lab, more: Iterable[str] = ()) -> list[str]:
    """The router's listen endpoints (and ``more``): TLS ones with TLS_HANDSHAKE_MS
    (endpoint config)."""
    option = f"tls_handshake_timeout_ms={TLS_HANDSHAKE_MS}"
    return [e + (";" if "#" in e else "#") + option if e.startswith("tls/") else e
            for e in [*listen_endpoints(lab), *more]]


def client_endpoints(lab: Lab, hosts: Iterable[str] = ()) -> list[str]:
    """The router's listen endpoints as clients dial them: a wildcard address becomes the
    first ``--host`` (else 127.0.0.1), and so does a loopback one when a ``--host`` is
    given (the router then listens there too: router_config)."""
    given = next(iter(hosts), None)
    first = given or "127.0.0.1"
    if ":" in first and not first.startswith("["):
        first = f"[{first}]"  # an IPv6 address in an endpoint
    out = []
    for e in listen_endpoints(lab):
        swap = WILDCARD_HOSTS + (LOOPBACK_HOSTS if given else ())
        if host_of(e) in swap:
            proto, _, address = e.partition("/")
            port = address.split("#")[0].rsplit(":", 1)[1]
            e = f"{proto}/{first}:{port}"
        out.append(e)
    return out


def dialed_only(lab: Lab, files: LabFiles) -> list[str]:
    """Where clients dial a loopback listen endpoint under another address (``--host``):
    the router listens there too."""
    return [d for e, d in zip(listen_endpoints(lab), files.endpoints, strict=False)
            if d != e and host_of(e) in LOOPBACK_HOSTS]


# --- the Zenoh configs ----------------------------------------------------------------------


def router_config(lab: Lab, files: LabFiles) -> dict[str, object]:
    security = lab.security
    listen = listen_endpoints(lab)
    connect = [_tls_endpoint(e, security.tls) for e in lab.fleet.zenoh.connect]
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
        "listen": {"endpoints": router_listen(lab, dialed_only(lab, files))},
        "scouting": {"multicast": {"enabled": False}},
        "adminspace": {"enabled": False},
        "transport": {
            "unicast": {"accept_timeout": ACCEPT_TIMEOUT_MS, "accept_pending": ACCEPT_PENDING,
                        "max_sessions": MAX_SESSIONS},
            "link": link,
            "shared_memory": {"enabled": False},
            "auth": {"usrpwd": {"dictionary_file": str(files.users_file)}},
        },
        "access_control": access_control(lab.fleet),
    }
    if connect:
        config["connect"] = {"endpoints": connect}
    return config


def client_config(lab: Lab, files: LabFiles, principal: Principal, password: str
                  ) -> dict[str, object]:
    link: dict[str, object] = {"tx": {"lease": LEASE_MS, "keep_alive": 4}}
    if lab.security.tls:
        tls: dict[str, object] = {"root_ca_certificate": str(files.ca)}
        if lab.security.mtls:
            pem, key = files.cert_of(principal)
            tls |= {"connect_certificate": str(pem), "connect_private_key": str(key),
                    "enable_mtls": True}  # the client needs it too (research §3.3)
        link["tls"] = tls
    connect: dict[str, object] = {"endpoints": files.endpoints}
    if principal.kind is Kind.BRIDGE:  # a bridge may start before the router: keep trying
        connect["timeout_ms"] = -1
    return {
        "mode": "client",
        "connect": connect,
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": link,
            "shared_memory": {"enabled": False},
            "auth": {"usrpwd": {"user": str(principal), "password": password}},
        },
    }
