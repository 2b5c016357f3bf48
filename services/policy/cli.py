"""`./fleet policy`: list and inspect policy bundles; live swap and rollback on a running fleet.

Swap and rollback talk to each vessel's policy process through its control queryable
(`Keys.policy_control(i)`); the process loads the bundle beside the running one and
switches between two decisions. The answer shows what is active and what acts next.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.transport import add_zenoh_arguments

    p.add_argument("--models", type=Path, default=None, help="bundle registry folder (default: the repository's models/)")
    sub = p.add_subparsers(dest="policy_cmd", metavar="ACTION", required=True)
    sub.add_parser("list", help="bundles in the registry")
    show = sub.add_parser("show", help="one bundle's header: config, feature spec, provenance, evaluation card")
    show.add_argument("ref", help="NAME@VERSION or NAME@latest")
    for name, help_text in (("swap", "switch running policy processes to another bundle"), ("rollback", "switch back to the previous bundle"), ("status", "what each policy process runs")):
        q = sub.add_parser(name, help=help_text)
        if name == "swap":
            q.add_argument("--to", required=True, help="NAME@VERSION (or baseline:NAME)")
        who = q.add_mutually_exclusive_group(required=True)
        who.add_argument("--usv", type=int, help="one vessel")
        who.add_argument("--all", action="store_true", help="every vessel 0..N-1 (with --n-usv)")
        q.add_argument("--n-usv", type=int, default=None, help="fleet size for --all")
        q.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for each vessel's answer")
        q.add_argument("--credentials", default=None, metavar="FILE",
                       help="operator user:password file (default: $FLEET_ZENOH_CREDENTIALS, else runs/<run>/secrets/operator.cred)")
        add_zenoh_arguments(q)


def run(args: argparse.Namespace) -> int:
    from services.policy.bundle import DEFAULT_ROOT, BundleError, Registry

    reg = Registry(args.models or DEFAULT_ROOT)
    try:
        if args.policy_cmd == "list":
            rows = reg.list()
            if not rows:
                print(f"no bundles in {reg.root}")
            for r in rows:
                card = ", ".join(f"{k}={v}" for k, v in sorted(r.get("eval_card", {}).items()) if not isinstance(v, dict | list))
                print(f"{r['name']}@{r['version']:<4} {r['variant']:<12} spec={r['feature_spec'] or '-':<18} {card}")
            return 0
        if args.policy_cmd == "show":
            from services.policy.bundle import read_header

            ref, path = reg.resolve(args.ref)
            print(json.dumps({"ref": ref, "file": str(path), **read_header(path)}, indent=2, sort_keys=True))
            return 0
    except BundleError as exc:
        print(f"fleet policy: {exc}", file=sys.stderr)
        return 2
    if args.all and not args.n_usv:
        print("fleet policy: --all needs --n-usv N", file=sys.stderr)
        return 2
    vessels = list(range(args.n_usv)) if args.all else [args.usv]
    req = {"op": args.policy_cmd} | ({"to": args.to} if args.policy_cmd == "swap" else {})
    import zenoh

    try:
        answers = control(args.router, args.run, vessels, req, args.timeout, credentials=args.credentials)
    except ValueError as exc:  # unreadable credentials
        print(f"fleet policy: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        print(f"fleet policy: cannot log in to {args.router} ({exc}); is the fleet up, and is --credentials its operator.cred?", file=sys.stderr)
        return 2
    failed = 0
    for usv in vessels:
        a = answers.get(usv)
        if a is None:
            print(f"usv {usv}: no answer (is policy {usv} running on run {args.run!r}?)")
            failed += 1
        elif not a.get("ok"):
            print(f"usv {usv}: REFUSED: {a.get('error')} (still running {a.get('active')})")
            failed += 1
        else:
            nxt = f" -> {a['next']} from the next decision" if "next" in a else ""
            print(f"usv {usv}: active {a['active']}{nxt}; counters {a.get('counters', {})}")
    return 1 if failed else 0


def control(router: str, run_name: str, vessels: list[int], req: dict, timeout_s: float, credentials: str | None = None) -> dict[int, dict]:
    """Send one control request to each vessel's policy process, logged in as the run's operator; {usv: JSON answer}."""
    from protocol.keys import Keys
    from services.transport import ZenohSettings, open_session, operator_credentials

    keys = Keys(run_name)
    out: dict[int, dict] = {}
    with open_session(ZenohSettings(connect=(router,), auth=operator_credentials(run_name, credentials))) as s:
        pending = {usv: s.get(keys.policy_control(usv), payload=json.dumps(req).encode(), timeout=timeout_s) for usv in vessels}
        for usv, replies in pending.items():
            for reply in replies:
                if reply.ok is not None:
                    out[usv] = json.loads(reply.ok.payload.to_bytes())
    return out
