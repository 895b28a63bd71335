"""The access-control table: what a session may do on the follower's router, by certificate role.

This is the one place the table lives; `docs/protocol.md` ("Security") shows it and a test keeps
the two equal. The follower's router enforces it (zenoh `access_control`, matched on the common
name of the client's certificate); other sessions do not, so every session connects through the
follower's router. Default deny: a message no rule allows is dropped by the router.

Everyone with a certificate may read: subscribe to any key under `<prefix>/<robot>/`, query the
keys that answer queries, and watch liveliness tokens. Writing is per role: publishing a key,
declaring a liveliness token, serving a queryable (and sending its replies), and, for the leader,
asking the follower to bind it. The router forwards to a client (egress) whatever that client
may read.
"""

from __future__ import annotations

from dataclasses import dataclass

from ar_puppeteer.wire.keys import Keys


@dataclass(frozen=True)
class Grant:
    """Keys (relative to `<prefix>/<robot>/`, zenoh key expressions) a role may write."""

    put: tuple[str, ...] = ()       # publish samples
    tokens: tuple[str, ...] = ()    # declare liveliness tokens
    serve: tuple[str, ...] = ()     # declare queryables and send their replies
    ask: tuple[str, ...] = ()       # query, beyond what everyone may query


QUERYABLE = ("follower/status", "recorder/status", "scene/description", "camera/*/info")
"""Keys anyone with a certificate may query (the status queryables and descriptions others serve)."""

GRANTS: dict[str, Grant] = {
    "follower": Grant(put=("state", "follower/status", "follower/target", "scene/poses",
                           "scene/contacts", "scene/description"),
                      tokens=("alive/follower",),
                      serve=("follower/status", "follower/bind", "follower/recover",
                             "follower/reset_scene", "scene/description")),
    "leader": Grant(put=("command", "leader/status", "leader/input", "recorder/control"),
                    tokens=("alive/leader/*",), ask=("follower/bind", "follower/recover",
                                                         "follower/reset_scene")),
    "recorder": Grant(put=("recorder/status",), serve=("recorder/status",)),
    "camera": Grant(put=("camera/*/image",), serve=("camera/*/info",)),
    "viewer": Grant(),
}
"""Who may write what. The follower's process publishes its smoothed target (`follower/target`)
and a simulated scene (`scene/poses`, `scene/contacts`, `scene/description`); camera images and their info come
from a camera process holding the `camera` role (a camera PC then holds no certificate that could
publish `state`). Asking the follower to bind, to recover a real arm's fault or to re-place a simulated scene's
objects acts on what the operator works with: leaders only. No other role declares liveliness tokens."""

OPERATOR_SITE = ("leader", "recorder", "camera", "viewer")
"""Roles whose sessions may sit behind a relay (the operator site's router, docs/remote.md)."""


def _union(roles) -> Grant:
    def merged(attr: str) -> tuple[str, ...]:
        out: list[str] = []
        for role in roles:
            out += [k for k in getattr(GRANTS[role], attr) if k not in out]
        return tuple(out)
    return Grant(*(merged(a) for a in ("put", "tokens", "serve", "ask")))


GRANTS["relay"] = _union(OPERATOR_SITE)
"""The relay carries the operator site's sessions over one link, so the robot site's router sees
one certificate (CN `relay`) for all of them and grants it what any of them may write; the relay
itself enforces this same table per session (every router of ours is configured with it), so a
viewer behind the relay still cannot command. Never the follower's writes: `state` and its
tokens can only come from the robot site."""

ROBOT_SITE = ("follower", "camera", "recorder")
"""Roles whose sessions may sit behind the follower's router at the robot site. The relay sees
them all arrive over its one link to that router, which presents the follower's certificate, so
in the relay's table the `follower` row is widened to what any of them may write (a camera on the
robot, a recorder on the robot PC). The robot site's router still checks each of them by its
own certificate."""

PROTOCOLS = ("tls", "quic")
"""Links whose certificate names the role (mutual TLS over TCP or over QUIC)."""

_READ = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
_EGRESS = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
           "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")


def access_control(keys: Keys | tuple[Keys, ...], relay: bool = False) -> dict:
    """The zenoh `access_control` section enforcing GRANTS under `keys.root` (each robot's
    root when given several: one router carrying many robots). `relay`: the table of the
    operator site's router, whose `follower` row covers the whole robot site (ROBOT_SITE)."""
    roots = [k.root for k in ((keys,) if isinstance(keys, Keys) else keys)]
    grants = dict(GRANTS)
    if relay:
        grants["follower"] = _union(ROBOT_SITE)

    def under(rel) -> list[str]:
        return [f"{root}/{k}" for root in roots for k in rel]

    rules = [
        {"id": "read", "permission": "allow", "flows": ["ingress"], "messages": list(_READ),
         "key_exprs": under(("**",))},
        {"id": "query", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": under(QUERYABLE)},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": list(_EGRESS),
         "key_exprs": under(("**",))},
    ]
    subjects, policies = [], []
    for role, grant in grants.items():
        ids = ["read", "query", "deliver"]
        for what, messages, rel in (("put", ["put"], grant.put),
                                    ("tokens", ["liveliness_token"], grant.tokens),
                                    ("serve", ["declare_queryable", "reply"], grant.serve),
                                    ("ask", ["query"], grant.ask)):
            if rel:
                rules.append({"id": f"{role}-{what}", "permission": "allow", "flows": ["ingress"],
                              "messages": messages, "key_exprs": under(rel)})
                ids.append(f"{role}-{what}")
        subjects.append({"id": role, "cert_common_names": [role], "link_protocols": list(PROTOCOLS)})
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def table_markdown() -> str:
    """GRANTS as the markdown table in docs/protocol.md (tests compare the two)."""
    rows = ["| role (certificate CN) | may publish | may declare tokens | may serve (queryable) | may also query |",
            "|---|---|---|---|---|"]
    for role, g in GRANTS.items():
        cells = [", ".join(f"`{k}`" for k in keys) or "-" for keys in (g.put, g.tokens, g.serve, g.ask)]
        rows.append(f"| `{role}` | " + " | ".join(cells) + " |")
    return "\n".join(rows)
