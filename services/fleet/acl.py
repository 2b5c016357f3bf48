"""Access control of the fleet's Zenoh router: one rule set for `fleet up` and compose (docs/security.md).

Every process logs in under its own identity (`perception<i>`, `policy<i>`, `sim`, `shore`,
`operator`, `router<i>` for a vessel router) and may touch only its own keys (`grants`). The
grants become a Zenoh 1.x ACL (`acl_rules`): default deny, and for each thing an identity may
do, the ingress *and* egress messages that make it work. Zenoh checks a rule by inclusion (the
rule's key expression must include the message's), and a declared publisher sends nothing
until the router has told it about a matching subscriber (an egress `declare_subscriber`),
so a publisher is also granted the declarations of the subscribers that legitimately hear it.

    python -m services.fleet.acl --n-usv 8 --out DIR   # random credentials and an API token, once (compose's init)

`fleet up` builds its router config here for each run; compose's (deploy/zenoh-router-acl.json5)
is written by `python -m services.fleet.compose --router-config ...` from the same rule set.
"""

from __future__ import annotations

import argparse
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

import zenoh

from protocol.keys import SENSOR_STREAMS, Keys

OPERATOR = "operator"
"""`fleet up` itself (fault player), `./fleet policy swap`, health checks and tests talking to a running fleet."""
SINGLETONS = ("sim", "shore", OPERATOR)
DICTIONARY = "credentials.txt"
"""The router's user:password dictionary; `<user>.cred` beside it holds one identity's line."""
API_TOKEN = "api-token"
"""The shore station's HTTP API/map token, beside the credentials."""
ADMIN_SPACE = "@/**"
ACL_MESSAGES = (
    "put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
)


@dataclass(frozen=True)
class Grant:
    """What one identity may do: key expressions it may put on, subscribe to, query, serve
    (declare a queryable on), hold a liveliness token on, and watch (liveliness subscribe/get)."""

    put: tuple[str, ...] = ()
    sub: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    token: tuple[str, ...] = ()
    watch: tuple[str, ...] = ()

    def __or__(self, other: Grant) -> Grant:
        return Grant(*(tuple(dict.fromkeys(getattr(self, f) + getattr(other, f))) for f in OPS))


OPS = ("put", "sub", "query", "serve", "token", "watch")


def identity(kind: str, usv: int | None = None) -> str:
    """The Zenoh username of a process: `perception3`, `policy3`, `router3`, `sim`, `shore`, `operator`."""
    return kind if usv is None else f"{kind}{usv}"


def users(n_usv: int, vessel_routers: bool = False) -> list[str]:
    kinds = ("perception", "policy", "router") if vessel_routers else ("perception", "policy")
    return [identity(k, i) for i in range(n_usv) for k in kinds] + list(SINGLETONS)


def grants(n_usv: int, run: str = "default", record: bool = False, vessel_routers: bool = False) -> dict[str, Grant]:
    """The rule set of one fleet (docs/security.md has it as a table)."""
    k = Keys(run)
    out: dict[str, Grant] = {}
    for i in range(n_usv):
        out[identity("perception", i)] = Grant(
            sub=(k.sensors_of(i), k.sim_clock()), put=(k.entities(i),),
            token=(k.alive("perception", i),), watch=(k.alive("perception", i),),
        )
        out[identity("policy", i)] = Grant(
            sub=(k.entities(i), k.shore_command(i), k.sim_clock()), put=(k.action(i), k.beacon(i), k.status(i)),
            serve=(k.policy_control(i),), token=(k.alive("policy", i),), watch=(k.alive("policy", i),),
        )
        if vessel_routers:  # a vessel router carries both of its vessel's processes to the main router
            out[identity("router", i)] = out[identity("perception", i)] | out[identity("policy", i)]
    sensors = tuple(f"{k.root}/sim/usv/*/{s}" for s in SENSOR_STREAMS)
    out["sim"] = Grant(
        put=(*sensors, k.sim_clock(), k.truth()),
        sub=(f"{k.root}/**",) if record else (k.all_actions(), k.sim_control()),  # the recorder hears every key
        serve=(k.sim_control(),), token=(k.alive("sim"),), watch=(k.alive_all(),),
    )
    out["shore"] = Grant(
        put=(f"{k.root}/shore/cmd/*",),
        sub=(k.all_beacons(), k.all_status(), k.sim_clock(), k.truth(), k.fault_events()),
        token=(k.alive("shore"),), watch=(k.alive_all(),),
    )
    out[OPERATOR] = Grant(
        put=(k.sim_control(), k.fault_events()), sub=(k.sim_clock(),),
        query=(f"{k.root}/usv/*/policy/control", k.sim_control(), ADMIN_SPACE), watch=(k.alive_all(),),
    )
    return out


def allowed(rules: dict[str, Grant], who: str, op: str, key: str) -> bool:
    """The model: may `who` do `op` (one of `OPS`) on the concrete key `key`?"""
    g = rules.get(who)
    return g is not None and any(zenoh.KeyExpr(r).includes(zenoh.KeyExpr(key)) for r in getattr(g, op))


def _meeting(mine: tuple[str, ...], theirs: list[str]) -> list[str]:
    """My keys, plus the other identities' keys that intersect them (whose declarations I must be told)."""
    out = list(mine)
    for t in theirs:
        if t not in out and any(zenoh.KeyExpr(t).intersects(zenoh.KeyExpr(m)) for m in mine):
            out.append(t)
    return out


def _messages(who: str, rules: dict[str, Grant]) -> dict[tuple[str, str], list[str]]:
    """(flow, ACL message) -> key expressions, for one identity."""
    g = rules[who]
    others = [o for o in rules.values() if o is not rules[who]]
    subs = [s for o in others for s in o.sub] + list(g.sub)
    serves = [s for o in others for s in o.serve] + list(g.serve)
    m: dict[tuple[str, str], list[str]] = {}

    def add(flow: str, message: str, keys) -> None:
        if keys:
            m.setdefault((flow, message), [])
            m[(flow, message)] += [x for x in keys if x not in m[(flow, message)]]

    add("ingress", "put", g.put)
    add("egress", "declare_subscriber", _meeting(g.put, subs) if g.put else ())  # or its publishers send nothing
    add("ingress", "declare_subscriber", g.sub)
    add("egress", "put", g.sub)
    add("ingress", "query", g.query)
    add("egress", "declare_queryable", _meeting(g.query, serves) if g.query else ())
    add("egress", "reply", g.query)
    add("ingress", "declare_queryable", g.serve)
    add("egress", "query", g.serve)
    add("ingress", "reply", g.serve)
    add("ingress", "liveliness_token", g.token)
    add("ingress", "declare_liveliness_subscriber", g.watch)
    add("ingress", "liveliness_query", g.watch)
    add("egress", "liveliness_token", g.watch)
    add("egress", "reply", g.watch)
    return m


def acl_rules(rules: dict[str, Grant], only: tuple[str, ...] | None = None) -> dict:
    """The router's `access_control` section for a rule set: default deny, one subject and policy per
    identity (of `only`, if given; the declarations they must be told of still come from every identity)."""
    out_rules, subjects, policies = [], [], []
    for who in only or rules:
        ids = []
        for (flow, message), keys in _messages(who, rules).items():
            rid = f"{who}-{flow}-{message}"
            out_rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": [message], "key_exprs": keys})
            ids.append(rid)
        subjects.append({"id": who, "usernames": [who]})
        policies.append({"id": who, "rules": ids, "subjects": [who]})
    return {"enabled": True, "default_permission": "deny", "rules": out_rules, "subjects": subjects, "policies": policies}


def router_config(
    rules: dict[str, Grant], listen: str, dictionary_file: str, connect: tuple[str, ...] = (),
    login: tuple[str, str] | None = None, only: tuple[str, ...] | None = None,
) -> dict:
    """A complete Zenoh router config: loopback/explicit endpoints, usrpwd auth, the ACL.

    `login` is this router's own user and password when it connects to another router (a vessel router)."""
    usrpwd: dict = {"dictionary_file": dictionary_file}
    if login:
        usrpwd |= {"user": login[0], "password": login[1]}
    return {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": [listen]},
        "connect": {"endpoints": list(connect)},
        "adminspace": {"enabled": True, "permissions": {"read": True, "write": False}},
        "transport": {"auth": {"usrpwd": usrpwd}},
        "access_control": acl_rules(rules, only),
    }


def vessel_router_config(rules: dict[str, Grant], usv: int, listen: str, upstream: str, upstream_zid: str, dictionary_file: str) -> dict:
    """A vessel router's config: its vessel's two processes log in here under their own rules; the
    link to the main router (known by its Zenoh id) may carry anything, since the main router's own
    ACL already limits this router (as `router<i>`) to its vessel's keys."""
    mine = (identity("perception", usv), identity("policy", usv))
    return carrier_router_config(rules, mine, listen, upstream, upstream_zid, dictionary_file)


def host_identity(name: str) -> str:
    """The Zenoh username of another host's router joining the fleet (`host-b`; docs/security.md)."""
    return f"host-{name}"


def carrier_grant(rules: dict[str, Grant], carried: tuple[str, ...]) -> Grant:
    """What a router that carries these identities' processes to the main router may do: what they may, together."""
    out = Grant()
    for who in carried:
        out |= rules[who]
    return out


def carrier_router_config(
    rules: dict[str, Grant], carried: tuple[str, ...], listen: str, upstream: str, upstream_zid: str, dictionary_file: str,
) -> dict:
    """The config of a router in front of some of the fleet's processes (a vessel router, another host's
    router): they log in here under their own rules; the link upstream (known by its Zenoh id) may carry
    anything, since the upstream router's own ACL holds this router to `carrier_grant(rules, carried)`."""
    conf = router_config(rules, listen, dictionary_file, connect=(upstream,), only=carried)
    acl = conf["access_control"]
    acl["rules"].append({"id": "upstream", "permission": "allow", "flows": ["ingress", "egress"], "messages": list(ACL_MESSAGES), "key_exprs": ["**"]})
    acl["subjects"].append({"id": "upstream", "zids": [upstream_zid]})
    acl["policies"].append({"id": "upstream", "rules": ["upstream"], "subjects": ["upstream"]})
    return conf


# ------------------------------------------------------------------ credentials
def write_private(path: Path, text: str) -> None:
    """Write a secret readable by its owner only (0600), never briefly world-readable."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)


def write_credentials(out: Path, names: list[str]) -> dict[str, str]:
    """Fresh random passwords and an API token in `out` (0700): the dictionary, `<user>.cred` each, `api-token`."""
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    creds = {u: secrets.token_urlsafe(24) for u in names}
    write_private(out / DICTIONARY, "".join(f"{u}:{p}\n" for u, p in creds.items()))
    for u, p in creds.items():
        write_private(out / f"{u}.cred", f"{u}:{p}\n")
    write_private(out / API_TOKEN, secrets.token_urlsafe(24) + "\n")
    return creds


def read_api_token(out: Path) -> str:
    return (out / API_TOKEN).read_text().strip()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.fleet.acl", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n-usv", type=int, default=8)
    p.add_argument("--out", required=True, help="folder for the credentials (created 0700)")
    args = p.parse_args(argv)
    out = Path(args.out)
    if (out / DICTIONARY).exists():
        print(f"credentials exist in {out}; delete them to rotate (docs/security.md)")
        return 0
    write_credentials(out, users(args.n_usv))
    print(f"wrote credentials for {args.n_usv} vessels and an API token to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
