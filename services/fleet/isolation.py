"""Prove "no inter-agent links" from the router's own tables (Zenoh admin space).

The router lists every subscriber and queryable with the Zenoh ids that declared them;
fleet processes carry ids that name them (`zenoh_session.process_zid`). A vessel process
may declare interest only in its own keys (and the sim clock).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import zenoh

from protocol.keys import Keys
from services.transport import parse_process_zid


@dataclass(frozen=True)
class Declaration:
    process: str  # e.g. policy-3, or the raw Zenoh id for a foreign session
    kind: str  # subscriber | queryable
    key_expr: str


def router_declarations(session: zenoh.Session, timeout_s: float = 2.0) -> list[Declaration]:
    """Every subscriber and queryable the routers know, with the process that declared it."""
    out: list[Declaration] = []
    for kind in ("subscriber", "queryable"):
        for reply in session.get(f"@/*/router/{kind}/**", timeout=timeout_s):
            if reply.ok is None:
                continue
            key = str(reply.ok.key_expr)
            key_expr = key.split(f"/router/{kind}/", 1)[1]
            try:
                holders = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                continue
            for zid in holders.get("clients", []) + holders.get("peers", []):
                out.append(Declaration(parse_process_zid(zid) or zid, kind, key_expr))
    return out


def allowed_for(run: str, usv: int) -> list[str]:
    k = Keys(run)
    return [f"{k.root}/sim/usv/{usv}/**", f"{k.usv_prefix(usv)}/**", k.shore_command(usv), k.sim_clock()]


def isolation_violations(decls: list[Declaration], run: str) -> list[str]:
    """Human-readable violations: a vessel process declaring interest outside its own keys."""
    bad: list[str] = []
    for d in decls:
        kind, _, usv = d.process.partition("-")
        if kind not in ("perception", "policy") or not usv.isdigit():
            continue
        allowed = [zenoh.KeyExpr(a) for a in allowed_for(run, int(usv))]
        ke = zenoh.KeyExpr(d.key_expr)
        if not any(a.includes(ke) for a in allowed):
            bad.append(f"{d.process} declared a {d.kind} on {d.key_expr}, outside its own keys")
    return bad
