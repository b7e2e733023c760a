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

The ACL (research/zenoh.md §3.3), default deny; a deny rule beats any allow. ``@cmd``
and ``@alive`` are verbatim chunks, so every subtree is named explicitly. A subject is
the username AND (with mTLS) the certificate's common name: a password alone, or a
certificate alone, gets nothing. The router checks a message's key expression against
the rules with "is included in" (a rule ``nxt/arm/**`` does not cover ``nxt/*/…``), and
(measured with Zenoh 1.10) it checks:

- a query on the query's key expression, a reply on the reply's: the sync fan-out
  ``nxt/*/@cmd/sync`` needs query egress on that key for every bridge, and each bridge
  may reply under its own brick only (not for another brick);
- a query it denies as no reply at all, at once, like a key nobody serves: ``Access``
  tells the two apart from these rules;
- a subscriber declaration sent to a publisher (egress): a bridge publishes only when the
  router has told it of a matching subscriber, so bridges get declare_subscriber egress
  on ``**`` (declarations only; the samples they may publish stay their own keys);
- tokens (and liveliness-get answers) as token declarations: a liveliness subscriber
  also needs liveliness_token egress on the keys it watches.

Each narrower rule below (the bridges' commander, fan-out and subscriber rules, the
users' receive and watch rules, the observers' receive rule) was removed once in a
scratch run, and something stopped working each time.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import secrets
import stat
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from nxtfleet.bridge import keys

from .config import FleetConfig, Security

ORCHESTRATOR = "orchestrator"
ROUTER = "router"
COMMANDER_ROOT = "nxtfleet/commander"  # <principal>/<name>-<hex>: each principal's own
FLEET_ROOT = "nxtfleet/fleet"  # nxtfleet up's token nxtfleet/fleet/<name>: the fleet is up
# what a bridge serves only on these keys, only with --allow-destructive; the ACL denies
# them to every principal but the users marked destructive
DESTRUCTIVE = ("delete_user_flash", "boot", "bluetooth_factory_reset")
INBOX_WRITES = ("message_write", "raw")  # the commands that put messages into an inbox
CA_DAYS = 3650
CERT_DAYS = 825
RENEW_DAYS = 30  # a certificate that expires sooner than this is issued afresh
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
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
BOTH = ("ingress", "egress")
WILDCARD_HOSTS = ("0.0.0.0", "[::]", "::")


def bridge_principal(brick: str) -> str:
    return f"bridge-{brick}"


def commander_key(principal: str | None, name: str) -> str:
    """A fresh commander token of ``principal`` (the orchestrator's when unsecured): under
    its own chunk, which no user name can reach and the ACL lets no one else declare."""
    return f"{COMMANDER_ROOT}/{principal or ORCHESTRATOR}/{name}-{secrets.token_hex(4)}"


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


def require_lab(fleet: FleetConfig, wanted: Iterable[str] | None = None,
                what: str = "nxtfleet up") -> None:
    """SystemExit telling the user to run ``nxtfleet lab init`` when the lab is not
    usable (see :func:`check_lab`)."""
    problems = check_lab(fleet, wanted)
    if problems:
        raise SystemExit(f"{what}: fleet {fleet.name!r} is secured (security:) but "
                         f"{'; '.join(problems)}. Run `nxtfleet lab init FLEET` first "
                         "(it keeps the CA, certificates and passwords a lab has).")
    loose = loose_secrets(lab_dir(fleet))
    if loose:
        shown = ", ".join(f"{p} ({stat.S_IMODE(p.stat().st_mode):04o})" for p in loose)
        raise SystemExit(f"{what}: lab files with private keys or passwords may be read by "
                         f"group or others: {shown}. Run `chmod 600 "
                         f"{' '.join(map(str, loose))}` (or `nxtfleet lab init FLEET`, which "
                         "restores the modes).")


# --- the ACL ------------------------------------------------------------------------------


def brick_keys(brick: str) -> list[str]:
    root = f"{keys.ROOT}/{brick}"
    return [f"{root}/**", f"{root}/@cmd/**", f"{root}/@alive/**"]


FLEET_KEYS = [f"{keys.ROOT}/**", f"{keys.ROOT}/*/@cmd/**", f"{keys.ROOT}/*/@alive/**",
              "nxtfleet/**"]
ROSTER_KEYS = [f"{keys.ROOT}/*/@alive/**", f"{FLEET_ROOT}/**"]  # tokens everyone may see


def _rule(rule_id: str, messages: Iterable[str], key_exprs: Iterable[str],
          flows: Iterable[str] = BOTH, permission: str = "allow") -> dict[str, object]:
    return {"id": rule_id, "permission": permission, "flows": list(flows),
            "messages": list(messages), "key_exprs": list(key_exprs)}


def may_write(fleet: FleetConfig, user: str, brick: str) -> bool:
    """May ``user`` write to ``brick``'s inboxes? Not when a message from there can reach,
    over relays (which run as the orchestrator), a brick the user does not command,
    unless each such relay names the user among its ``writers``."""
    bricks = set((fleet.security or Security()).users[user].bricks)
    seen, todo = {brick}, [brick]
    while todo:
        here = todo.pop()
        for relay in fleet.relays:
            if relay.from_brick != here:
                continue
            if relay.to_brick not in bricks and user not in relay.writers:
                return False
            if relay.to_brick not in seen:
                seen.add(relay.to_brick)
                todo.append(relay.to_brick)
    return True


def acl_rules(fleet: FleetConfig) -> dict[str, list[dict[str, object]]]:
    """{principal: [rules]} of the fleet: what each principal may do (everything else is
    denied; a deny rule beats any allow). Egress rules say what the router forwards to
    the principal. Liveliness tokens each principal may declare only in its own
    namespace, so no one can copy another's commander token."""
    security = fleet.security or Security()
    messages = [m for m in ALL_MESSAGES if m != "liveliness_token"]
    rules: dict[str, list[dict[str, object]]] = {ORCHESTRATOR: [
        _rule(ORCHESTRATOR, messages, FLEET_KEYS),
        _rule(f"{ORCHESTRATOR}-tokens", ("liveliness_token",), FLEET_KEYS, ("egress",)),
        _rule(f"{ORCHESTRATOR}-own-tokens", ("liveliness_token",),
              [f"{COMMANDER_ROOT}/{ORCHESTRATOR}/**", f"{FLEET_ROOT}/**"], ("ingress",))]}
    for brick in fleet.brick_names:
        p = bridge_principal(brick)
        rules[p] = [
            # its own keys: serve commands and info, reply, publish state, mailboxes,
            # events, declare its tokens, check for a duplicate bridge
            _rule(p, ALL_MESSAGES, brick_keys(brick)),
            # dead-man: watch (and ask for) the commanders' tokens, which reach it as
            # token declarations; it declares none there itself
            _rule(f"{p}-commanders", ("liveliness_query", "declare_liveliness_subscriber"),
                  [f"{COMMANDER_ROOT}/**"]),
            _rule(f"{p}-commander-tokens", ("liveliness_token",), [f"{COMMANDER_ROOT}/**"],
                  ("egress",)),
            # the orchestrator's synchronized start fans out as one query on
            # nxt/*/@cmd/sync; the replies are checked on their own keys, so a bridge
            # answers it for its own brick only (the first rule)
            _rule(f"{p}-fanout-query", ("query",), [keys.cmd("*", "sync")], ("egress",)),
            # a publisher sends only when it knows of a matching subscriber: the router
            # tells it of subscribers such as nxt/*/state/** (declarations, not data)
            _rule(f"{p}-subscribers", ("declare_subscriber",), ["**"], ("egress",)),
        ]
    for user, spec in security.users.items():
        if spec.observe:
            rules[user] = [
                _rule(user, ("declare_subscriber", "declare_liveliness_subscriber",
                             "liveliness_query"), FLEET_KEYS, ("ingress",)),
                _rule(f"{user}-receive", ("put", "delete"), FLEET_KEYS, ("egress",)),
                _rule(f"{user}-roster", ("liveliness_token",), ROSTER_KEYS, ("egress",)),
            ]
            continue
        own = [k for b in spec.bricks for k in brick_keys(b)]
        rules[user] = [
            _rule(user, ("query", "declare_subscriber", "liveliness_query",
                         "declare_liveliness_subscriber"), own),
            # what reaches the user from its bricks: replies, state, tokens
            _rule(f"{user}-receive", ("reply", "put", "delete", "liveliness_token"), own,
                  ("egress",)),
            # a Fleet watches nxt/*/@alive/* and a listener nxt/**: the declarations may
            # be wide, the samples and tokens the router forwards are the user's bricks'
            _rule(f"{user}-watch", ("declare_subscriber", "declare_liveliness_subscriber",
                                    "liveliness_query"),
                  [f"{keys.ROOT}/**", f"{keys.ROOT}/*/@alive/**"], ("ingress",)),
            # its own commander tokens (dead-man), under its own name only
            _rule(f"{user}-commander", ("liveliness_token",), [f"{COMMANDER_ROOT}/{user}/**"]),
        ]
        # a brick whose messages a relay carries on to bricks the user does not command
        guarded = [keys.cmd(b, c) for b in spec.bricks if not may_write(fleet, user, b)
                   for c in INBOX_WRITES]
        if guarded:
            rules[user].append(_rule(f"{user}-relayed", ("query",), guarded, ("ingress",),
                                     "deny"))
    for principal, own_rules in rules.items():  # observers query nothing at all
        user = security.users.get(principal)
        if user is None or not (user.destructive or user.observe):
            own_rules.append(_rule(f"{principal}-destructive", ("query",),
                                   [f"{keys.ROOT}/**/@cmd/{c}" for c in DESTRUCTIVE],
                                   ("ingress",), "deny"))
    return rules


class Access:
    """The lab's ACL (acl_rules) as one principal's router sees it: would this pass?"""

    def __init__(self, fleet: FleetConfig, principal: str) -> None:
        self.fleet, self.principal = fleet, principal
        self.rules = acl_rules(fleet).get(principal, [])

    def permits(self, message: str, key: str, flow: str = "ingress") -> bool:
        """As the router decides: denied if a deny rule's key includes ``key``, else
        allowed if an allow rule's does, else denied."""
        expr = zenoh.KeyExpr(key)
        matched = [r["permission"] for r in self.rules
                   if message in r["messages"] and flow in r["flows"]
                   and any(zenoh.KeyExpr(k).includes(expr) for k in r["key_exprs"])]
        return bool(matched) and "deny" not in matched

    def may_query(self, key: str) -> bool:
        return self.permits("query", key) and self.permits("reply", key, "egress")

    def denial(self, key: str) -> str | None:
        """Why a query on ``key`` is denied to this principal (None when it is not)."""
        if self.may_query(key):
            return None
        who, spec = self.principal, (self.fleet.security or Security()).users.get(self.principal)
        why = ""
        command = key.rsplit("/", 1)[-1] if "/@cmd/" in key else None
        brick = key.split("/")[1] if key.startswith(f"{keys.ROOT}/") else None
        if command in DESTRUCTIVE:
            why = (f"{command} is destructive: only a user marked destructive: true may send "
                   "it, to its own bricks")
        elif spec is None:  # the orchestrator or a bridge
            why = ""
        elif spec.observe:
            why = f"{who} only observes (security.users.{who}.observe)"
        elif brick == "*":
            why = "synchronized moves (nxt/*/@cmd/sync) are the orchestrator's"
        elif brick not in spec.bricks:
            why = f"{who} commands {', '.join(spec.bricks)} only (security.users.{who}.bricks)"
        elif command in INBOX_WRITES:
            why = (f"a relay carries {brick}'s messages to a brick {who} does not command; "
                   f"name {who} in that relay's writers to allow it")
        return f"denied by the lab's ACL: {who} may not query {key}" + (f": {why}" if why
                                                                         else "")


def access_control(fleet: FleetConfig) -> dict[str, object]:
    security = fleet.security or Security()
    per = acl_rules(fleet)
    subjects = []
    for principal in per:
        subject: dict[str, object] = {"id": principal, "usernames": [principal]}
        if security.mtls:
            subject["cert_common_names"] = [principal]  # AND: password and certificate
        subjects.append(subject)
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [r for rules in per.values() for r in rules],
        "subjects": subjects,
        "policies": [{"id": p, "rules": [r["id"] for r in rules], "subjects": [p]}
                     for p, rules in per.items()],
    }


# --- certificates -------------------------------------------------------------------------


def _write(path: Path, data: bytes, private: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o600 if private else 0o644)
    os.replace(tmp, path)


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)


def _key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _name(common_name: str, fleet: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"nxtfleet {fleet}"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def make_ca(fleet_name: str, days: int = CA_DAYS):
    """(certificate, private key) of a fresh development CA."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    key = _key()
    name = _name(f"nxtfleet {fleet_name} development CA", fleet_name)
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                         crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .sign(key, hashes.SHA256()))
    return cert, key


def _san(hosts: Iterable[str]):
    from cryptography import x509

    names: list[x509.GeneralName] = []
    for host in dict.fromkeys(hosts):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host.strip("[]"))))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def issue(ca_cert, ca_key, common_name: str, fleet_name: str, server_hosts: Iterable[str] = (),
          days: int = CERT_DAYS):
    """(certificate, key) signed by the CA: a client certificate with CN ``common_name``,
    or a server one (serverAuth and clientAuth) when ``server_hosts`` are given."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = _key()
    now = _now()
    hosts = list(server_hosts)
    usage = [ExtendedKeyUsageOID.CLIENT_AUTH]
    if hosts:
        usage.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
    builder = (x509.CertificateBuilder().subject_name(_name(common_name, fleet_name))
               .issuer_name(ca_cert.subject).public_key(key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5))
               .not_valid_after(min(now + datetime.timedelta(days=days),
                                    ca_cert.not_valid_after_utc))
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False,
                                            crl_sign=False, content_commitment=False,
                                            key_encipherment=False, data_encipherment=False,
                                            key_agreement=True, encipher_only=False,
                                            decipher_only=False), critical=True)
               .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                   ca_key.public_key()), critical=False))
    if hosts:
        builder = builder.add_extension(_san(hosts), critical=False)
    return builder.sign(ca_key, hashes.SHA256()), key


def _load_pair(cert_path: Path, key_path: Path):
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    if not (cert_path.is_file() and key_path.is_file()):
        return None
    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except ValueError:
        return None
    return cert, key


def _still_good(cert, key, ca_cert, common_name: str, hosts: Iterable[str] = ()) -> bool:
    """Issued by this CA to this name, for this key, not expiring soon, covering ``hosts``."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.x509.oid import NameOID

    try:
        cert.verify_directly_issued_by(ca_cert)
    except (InvalidSignature, ValueError, TypeError):
        return False
    cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not cn or cn[0].value != common_name:
        return False
    if cert.public_key().public_numbers() != key.public_key().public_numbers():
        return False
    if cert.not_valid_after_utc - _now() < datetime.timedelta(days=RENEW_DAYS):
        return False
    wanted = list(hosts)
    if wanted:
        try:
            san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        except x509.ExtensionNotFound:
            return False
        if set(_san(wanted)) - set(san):
            return False
    return True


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
        _write(path, data, private)
        files.written.append(path)

    pair = None if force else _load_pair(files.ca, files.ca_key)
    if pair is None:
        ca_cert, ca_key = make_ca(fleet.name)
        put(files.ca_key, _key_pem(ca_key), private=True)
        put(files.ca, _cert_pem(ca_cert))
        force = True  # a new CA: everything it signs is new
    else:
        ca_cert, ca_key = pair
        files.kept += [files.ca, files.ca_key]

    def certificate(name: str, pem: Path, key_path: Path, server: list[str]) -> None:
        old = None if force else _load_pair(pem, key_path)
        if old is not None and _still_good(*old, ca_cert, name, server):
            files.kept += [pem, key_path]
            return
        cert, key = issue(ca_cert, ca_key, name, fleet.name, server)
        put(key_path, _key_pem(key), private=True)
        put(pem, _cert_pem(cert))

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


# --- CLI ----------------------------------------------------------------------------------


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("lab", help="a secured lab: certificates, passwords, Zenoh configs",
                       description="Files for the fleet file's security: section.")
    lab_sub = p.add_subparsers(dest="lab_command", metavar="COMMAND", required=True)
    i = lab_sub.add_parser(
        "init", help="write a development CA, certificates, passwords and Zenoh configs",
        description="Write into the fleet's security.dir (default lab/ next to the fleet "
                    "file) a development CA, a router certificate, a client certificate and "
                    "a password per principal (orchestrator, bridge-<brick>, each user), "
                    "router.json5 with the ACL, and one client config per principal. "
                    "Running it again keeps the CA, certificates and passwords.")
    i.add_argument("fleet", nargs="?", type=Path, default=Path("fleet.yaml"),
                   help="fleet file (default ./fleet.yaml)")
    i.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="directory to write (default the fleet's security.dir)")
    i.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                   help="a name or address the router is reached by from other hosts "
                        "(its certificate's SAN; the first one is what clients dial when "
                        "zenoh.listen is 0.0.0.0). Repeatable")
    i.add_argument("--force", action="store_true",
                   help="a new CA, certificates and passwords (invalidates the old ones)")
    i.set_defaults(func=_init_command)


def _init_command(args: argparse.Namespace) -> int:
    from . import ui
    from .up import load

    fleet = load(args.fleet)
    files = init_lab(fleet, args.out, args.host, args.force)
    kept = set(files.kept)
    rows = []

    def row(what: str, path: Path) -> None:
        state = "kept" if path in kept else "written" if path in files.written else "-"
        rows.append((what, str(path.relative_to(files.dir)), state))

    row("development CA", files.ca)
    row("CA private key", files.ca_key)
    if (fleet.security or Security()).tls:
        row("router certificate", files.router_cert)
    row("passwords (user:password)", files.users_file)
    for principal, path in files.configs.items():
        row(f"config of {principal}", path)
    if (fleet.security or Security()).mtls:
        for principal, (pem, _) in files.certs.items():
            row(f"certificate of {principal}", pem)
    ui.table(f"lab of fleet {fleet.name} in {files.dir}", ["file", "path", ""], rows)
    if files.restored:
        ui.say("restored mode 0600 on "
               f"{', '.join(str(p.relative_to(files.dir)) for p in files.restored)} "
               "(group or others could read them)")
    ui.say(f"passwords are in {files.users_file} and in each client config (mode 0600); "
           f"clients connect to {', '.join(files.endpoints)}")
    if fleet.security is None:
        ui.say(f"note: {args.fleet} has no security: section; add `security: {{}}` so "
               "`nxtfleet up` uses this lab")
    return 0
