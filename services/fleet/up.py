"""`./fleet up`: the whole twin on this machine, supervised.

Writes fresh credentials for every process and an API token into runs/<run>/secrets/ (0700),
starts a Zenoh router in this process (loopback, usrpwd login, the fleet's ACL), then the sim,
a perception and a policy process per vessel, and the shore station (map + API), each logged in
as itself; restarts what crashes; Ctrl-C stops everything cleanly (docs/security.md).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import sys
import time
from dataclasses import replace
from pathlib import Path

from services.fleet.topology import FleetOptions, default_bundle, fleet_topology, vessel_router_endpoint
from services.sim.config import SCENARIOS, add_scenario_arguments, scenario_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_arguments(p)
    default_n = ", ".join(f"{name} {cfg.n_usv}" for name, cfg in sorted(SCENARIOS.items()))
    p.add_argument("--n-usv", type=int, default=None, help=f"vessels (default: the scenario's: {default_n})")
    p.add_argument("--bundle", default=None,
                   help="policy bundle NAME@VERSION for every vessel, or baseline:frontier (default: ggt-qmix-<scenario>@latest)")
    p.add_argument("--mode", default="realtime", choices=("realtime", "lockstep"), help="sim clock")
    p.add_argument("--rate", type=float, default=5.0, help="decision steps per wall second in realtime mode")
    p.add_argument("--episodes", type=int, default=0, help="episodes to run before stopping (0 = until Ctrl-C)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many wall seconds (0 = no limit)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--run", default="default", help="run name: keys live under fleet/<run>/, logs under runs/<run>/")
    p.add_argument("--router-port", type=int, default=7447, help="loopback port of the fleet's Zenoh router")
    p.add_argument("--host", default="127.0.0.1", help="address the map and API bind to")
    p.add_argument("--map-port", type=int, default=8080)
    p.add_argument("--api-port", type=int, default=8000)
    p.add_argument("--record", default=None, metavar="FILE.mcap", help="record every channel to an MCAP file")
    p.add_argument("--faults", default=None, metavar="FILE", help="fault scenario file (YAML) to play during the run")
    p.add_argument("--no-shore", action="store_true", help="do not start the shore station")
    p.add_argument("--vessel-routers", action="store_true", help="a Zenoh router per vessel (on by default when --faults cuts a vessel)")
    p.add_argument("--dry-run", action="store_true", help="print the topology as JSON and exit")


def options_from_args(args: argparse.Namespace) -> FleetOptions:
    n_usv = args.n_usv if args.n_usv is not None else scenario_from_args(args).n_usv
    overrides = list(args.overrides)
    if args.n_usv is not None:
        overrides.append(f"n_usv={n_usv}")
    record = str(Path(args.record).resolve()) if args.record else None
    faults = str(Path(args.faults).resolve()) if args.faults else None
    vessel_routers = bool(args.vessel_routers)
    if faults:
        from protocol.faults import load_faults

        vessel_routers |= any(f.kind == "vessel_cut" for f in load_faults(faults, n_usv))
    return FleetOptions(
        scenario=args.scenario, n_usv=n_usv, run=args.run, router=f"tcp/127.0.0.1:{args.router_port}",
        mode=args.mode, rate=args.rate, seed=args.seed, episodes=args.episodes, bundle=args.bundle or default_bundle(args.scenario),
        record=record, faults=faults, map_host=args.host, map_port=args.map_port, api_port=args.api_port,
        overrides=tuple(overrides), shore=not args.no_shore, vessel_routers=vessel_routers,
    )


FALLBACK_BUNDLE = "baseline:frontier"
ENV_API_TOKEN = "FLEET_API_TOKEN"
"""The shore station's API/map token, passed to the shore process only."""


def check_bundle(ref: str) -> str | None:
    """None if the policy processes can load `ref`, else why not (a clear message before 16 processes start)."""
    if ref.startswith("baseline:"):
        return None
    from services.policy.bundle import BundleError, Registry

    try:
        Registry().resolve(ref)
    except (BundleError, OSError, ValueError) as exc:
        return str(exc)
    return None


def run(args: argparse.Namespace) -> int:
    try:
        opts = replace(options_from_args(args), python=sys.executable)
    except ValueError as exc:  # a bad --set override or fault file (FaultFileError)
        print(f"fleet up: {exc}", file=sys.stderr)
        return 2
    problem = check_bundle(opts.bundle)
    if problem and args.bundle is None:
        print(f"[fleet] the default policy bundle is not available ({problem}); running {FALLBACK_BUNDLE} instead", flush=True)
        opts = replace(opts, bundle=FALLBACK_BUNDLE)
    elif problem:
        print(f"fleet up: cannot use bundle {opts.bundle}: {problem}\n(see ./fleet policy list)", file=sys.stderr)
        return 2
    from services.transport import run_secrets

    opts = replace(opts, secrets_dir=str(run_secrets(opts.run).resolve()))
    specs = fleet_topology(opts)
    if args.dry_run:
        print(json.dumps([{"name": s.name, "argv": s.argv("python")} for s in specs], indent=2))
        return 0

    import zenoh

    from protocol.faults import load_faults
    from protocol.keys import Keys
    from services.fleet.acl import (
        OPERATOR,
        grants,
        read_api_token,
        router_config,
        users,
        vessel_router_config,
        write_credentials,
        write_private,
    )
    from services.fleet.fault_player import FaultPlayer
    from services.fleet.router import AclLog, ZenohLogCapture
    from services.fleet.supervisor import Supervisor
    from services.transport import (
        ENV_CREDENTIALS,
        ENV_PASSWORD,
        ENV_USER,
        RUNS_DIR,
        ZenohSettings,
        open_session,
    )

    run_dir = RUNS_DIR / opts.run
    log_dir = run_dir / "logs"
    secrets_dir = run_secrets(opts.run).resolve()
    creds = write_credentials(secrets_dir, users(opts.n_usv, opts.vessel_routers))  # new ones every start
    token = read_api_token(secrets_dir)
    rules = grants(opts.n_usv, opts.run, record=bool(opts.record), vessel_routers=opts.vessel_routers)
    dictionary = str(secrets_dir / "credentials.txt")
    # vessel routers know the main router by this id (no leading 0: Zenoh refuses that)
    conf = router_config(rules, opts.router, dictionary) | {"id": "f" + secrets.token_hex(16)[1:]}
    for spec in specs:
        if spec.kind == "router":
            vconf = vessel_router_config(rules, spec.usv, vessel_router_endpoint(opts, spec.usv), opts.router, conf["id"], dictionary)
            write_private(secrets_dir / f"router-{spec.usv}.json5", json.dumps(vconf))
    denials = (run_dir / "acl-denials.json").resolve()
    capture = ZenohLogCapture(AclLog(denials))
    capture.start()
    try:
        router = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    except zenoh.ZError as exc:
        capture.stop()
        print(f"fleet up: cannot start the router on {opts.router}: {exc}", file=sys.stderr)
        return 2
    base_env = {k: v for k, v in os.environ.items() if k not in (ENV_CREDENTIALS, ENV_USER, ENV_PASSWORD, ENV_API_TOKEN)}

    def child_env(spec) -> dict[str, str]:
        env = {ENV_CREDENTIALS: str(secrets_dir / f"{spec.identity}.cred")}
        return env | ({ENV_API_TOKEN: token} if spec.kind == "shore" else {})

    sup = Supervisor(specs, python=opts.python, log_dir=log_dir, env=base_env, child_env=child_env)

    def on_signal(signum, _frame):
        print(f"\n[fleet] {signal.Signals(signum).name}: stopping everything ...", flush=True)
        sup.stopping.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(f"[fleet] router {opts.router} (login + ACL, {len(creds)} identities); {len(specs)} processes; logs in {log_dir}/", flush=True)
    print(f"[fleet] credentials in {secrets_dir}/; refusals counted in {denials}", flush=True)
    sup.start_all()
    operator = ZenohSettings(connect=(opts.router,), auth=(OPERATOR, creds[OPERATOR]))
    control = open_session(operator) if opts.faults else None
    player = None
    if opts.faults:
        shore_api = f"http://{opts.map_host}:{opts.api_port}" if opts.shore else None
        player = FaultPlayer(load_faults(opts.faults, opts.n_usv), control, Keys(opts.run), sup, shore_api, api_token=token)
        player.start()
        print(f"[fleet] playing fault scenario {opts.faults}", flush=True)
    if opts.shore:
        print(f"[fleet] map: http://{opts.map_host}:{opts.map_port}/?token={token}", flush=True)
        print(f"[fleet] API: http://{opts.map_host}:{opts.api_port}/docs   (send the token: "
              f"-H \"Authorization: Bearer $(cat {secrets_dir / 'api-token'})\")", flush=True)
    t0 = time.monotonic()
    try:
        why = sup.run_until(lambda: bool(args.duration) and time.monotonic() - t0 > args.duration)
    finally:
        try:
            if player is not None:
                player.stop()
        finally:
            sup.stop_all()  # whatever else failed, never leave children behind
            if control is not None:
                control.close()
            router.close()
            capture.stop()
    refused = capture.log.snapshot()
    print(f"[fleet] the router refused {refused['refused_total']} messages and {refused['login_failures_total']} logins ({denials})", flush=True)
    summary = sup.summary()
    restarts = {k: v["restarts"] for k, v in summary.items() if v["restarts"]}
    print(f"[fleet] stopped ({why}); restarts: {restarts or 'none'}", flush=True)
    sim_codes = summary["sim"]["exit_codes"]
    return 0 if not sim_codes or sim_codes[-1] in (0, -signal.SIGTERM) else 1
