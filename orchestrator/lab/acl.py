"""The lab's ACL, generated from the fleet file: who may do what on which keys.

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

import secrets
from collections.abc import Iterable

import zenoh

from nxtfleet.bridge.contract import keys
from nxtfleet.bridge.protocol import COMMANDS

from ..config import FleetConfig, Security
from .principal import ORCHESTRATOR, Lab, Principal

COMMANDER_ROOT = keys.COMMANDER_ROOT  # <principal>/<name>-<hex>: each principal's own
FLEET_ROOT = keys.FLEET_ROOT  # nxtfleet up's token nxtfleet/fleet/<name>: the fleet is up
# what a bridge serves only on these keys, only with --allow-destructive; the ACL denies
# them to every principal but the users marked destructive
DESTRUCTIVE = tuple(c.name for c in COMMANDS if c.destructive)  # the protocol table flags them
INBOX_WRITES = ("message_write", "raw")  # the commands that put messages into an inbox
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
BOTH = ("ingress", "egress")


def commander_key(principal: str | None, name: str) -> str:
    """A fresh commander token of ``principal`` (the orchestrator's when unsecured): under
    its own chunk, which no user name can reach and the ACL lets no one else declare."""
    return keys.commander(principal or ORCHESTRATOR, f"{name}-{secrets.token_hex(4)}")


def brick_keys(brick: str) -> list[str]:
    root = f"{keys.ROOT}/{brick}"
    return [f"{root}/**", f"{root}/@cmd/**", f"{root}/@alive/**"]


FLEET_KEYS = [f"{keys.ROOT}/**", f"{keys.ROOT}/*/@cmd/**", f"{keys.ROOT}/*/@alive/**",
              f"{keys.FLEET}/**"]
ROSTER_KEYS = [f"{keys.ROOT}/*/@alive/**", f"{FLEET_ROOT}/**"]  # tokens everyone may see


def _rule(rule_id: str, messages: Iterable[str], key_exprs: Iterable[str],
          flows: Iterable[str] = BOTH, permission: str = "allow") -> dict[str, object]:
    return {"id": rule_id, "permission": permission, "flows": list(flows),
            "messages": list(messages), "key_exprs": list(key_exprs)}


def may_write(fleet: FleetConfig, security: Security, user: str, brick: str) -> bool:
    """May ``user`` write to ``brick``'s inboxes? Not when a message from there can reach,
    over relays (which run as the orchestrator), a brick the user does not command,
    unless each such relay names the user among its ``writers``."""
    bricks = set(security.users[user].bricks)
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
    security = Lab.of(fleet).security
    messages = [m for m in ALL_MESSAGES if m != "liveliness_token"]
    rules: dict[str, list[dict[str, object]]] = {ORCHESTRATOR: [
        _rule(ORCHESTRATOR, messages, FLEET_KEYS),
        _rule(f"{ORCHESTRATOR}-tokens", ("liveliness_token",), FLEET_KEYS, ("egress",)),
        _rule(f"{ORCHESTRATOR}-own-tokens", ("liveliness_token",),
              [f"{COMMANDER_ROOT}/{ORCHESTRATOR}/**", f"{FLEET_ROOT}/**"], ("ingress",))]}
    for brick in fleet.brick_names:
        p = str(Principal.bridge(brick))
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
        guarded = [keys.cmd(b, c) for b in spec.bricks if not may_write(fleet, security, user, b)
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
        self.principal, self.security = principal, Lab.of(fleet).security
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

    def receive_denial(self, key: str) -> str | None:
        """Why samples on ``key`` never reach this principal (a subscriber is not refused:
        the router forwards it nothing), or None."""
        if self.permits("put", key, "egress"):
            return None
        who, spec = self.principal, self.security.users.get(self.principal)
        why = (f": {who} commands {', '.join(spec.bricks)} only (security.users.{who}.bricks)"
               if spec is not None and not spec.observe else "")
        return f"denied by the lab's ACL: {who} receives nothing on {key}{why}"

    def denial(self, key: str) -> str | None:
        """Why a query on ``key`` is denied to this principal (None when it is not)."""
        if self.may_query(key):
            return None
        who, spec = self.principal, self.security.users.get(self.principal)
        why = ""
        parsed = keys.parse(key)
        command = parsed.name if parsed is not None and parsed.kind == "cmd" else None
        brick = parsed.brick if parsed is not None else None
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
    security = Lab.of(fleet).security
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
