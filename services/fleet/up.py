"""`./fleet up`: the whole twin on this machine, supervised.

Writes fresh credentials for every process and an API token into runs/<run>/secrets/ (0700),
starts a Zenoh router in this process (loopback, usrpwd login, the fleet's ACL), then the sim,
a perception and a policy process per vessel, and the shore station (map + API), each logged in
as itself; restarts what crashes; Ctrl-C stops everything cleanly (docs/security.md).

Across hosts (services/fleet/hosts.py): the sim host names the others with `--remote-host NAME=ROLE`
and listens for their routers with `--listen`; it writes one join bundle per host under
runs/<run>/secrets/hosts/; each other host runs `fleet up --join ENDPOINT --secrets BUNDLE`.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import sys
import time
from dataclasses import replace
from pathlib import Path

from protocol.faults import load_faults
from services.fleet.hosts import (
    HOSTS_DIR,
    JoinPlan,
    RemoteHost,
    acl_fingerprint,
    check_plan,
    faults_off_host,
    local_vessels,
    parse_remote_host,
    rule_set,
    write_bundles,
)
from services.fleet.topology import (
    FleetOptions,
    default_bundle,
    fleet_topology,
    perception_modalities,
    vessel_router_endpoint,
)
from services.sim.config import SCENARIOS, add_scenario_arguments, scenario_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_arguments(p)
    default_n = ", ".join(f"{name} {cfg.n_usv}" for name, cfg in sorted(SCENARIOS.items()))
    p.add_argument("--n-usv", type=int, default=None, help=f"vessels (default: the scenario's: {default_n})")
    p.add_argument(
        "--bundle",
        default=None,
        help="policy bundle NAME@VERSION for every vessel, or baseline:frontier (default: ggt-qmix-<scenario>@latest)",
    )
    p.add_argument(
        "--features",
        default="auto",
        help="Self-feature slices each vessel's perception computes: auto (those the bundle reads: ggt-qmix-complex@3 reads "
        "state only, so no vision or PointNet runs), all (any bundle can be swapped in), or a list such as state,sonar",
    )
    p.add_argument("--mode", default="realtime", choices=("realtime", "lockstep"), help="sim clock")
    p.add_argument("--rate", type=float, default=5.0, help="decision steps per wall second in realtime mode")
    p.add_argument("--episodes", type=int, default=0, help="episodes to run before stopping (0 = until Ctrl-C)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many wall seconds (0 = no limit)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--run", default=None, help="run name: keys live under fleet/<run>/, logs under runs/<run>/ (default: default)")
    p.add_argument("--router-port", type=int, default=7447, help="loopback port of the fleet's Zenoh router")
    p.add_argument("--host", default="127.0.0.1", help="address the map and API bind to")
    p.add_argument("--map-port", type=int, default=8080)
    p.add_argument("--api-port", type=int, default=8000)
    p.add_argument("--record", default=None, metavar="FILE.mcap", help="record every channel to an MCAP file")
    p.add_argument("--record-no-images", action="store_true",
                   help="with --record: leave the Foxglove camera images out (a lighter recording; docs/recording.md)")
    p.add_argument("--faults", default=None, metavar="FILE", help="fault scenario file (YAML) to play during the run")
    p.add_argument("--no-shore", action="store_true", help="do not start the shore station")
    p.add_argument(
        "--vessel-routers",
        action="store_true",
        help="a Zenoh router per vessel (on by default when --faults cuts a vessel)",
    )
    p.add_argument(
        "--priority",
        default="auto",
        choices=("auto", "off"),
        help="realtime mode: run the router, sim and vessel processes at a raised priority (nice -10) when permitted "
        "(root/CAP_SYS_NICE), so other load on the host cannot make a vessel miss its decisions; off = default",
    )
    hosts = p.add_argument_group("across hosts (docs/architecture.md §12, Across hosts)")
    hosts.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                       help="another endpoint the fleet's router listens on, for other hosts' routers, e.g. tcp/10.0.0.1:7447")  # fmt: skip
    hosts.add_argument("--remote-host", action="append", default=[], metavar="NAME=ROLE",
                       help="another host and what it runs: vessels:RANGE, shore, or both joined by + (b=vessels:4-7, c=shore); "
                            "this host runs the sim and the rest, and writes the host's join bundle to "
                            "runs/<run>/secrets/hosts/NAME/")  # fmt: skip
    hosts.add_argument("--join", default=None, metavar="ENDPOINT",
                       help="join the fleet whose router listens there (the sim host's --listen, or a link to it); needs --secrets")  # fmt: skip
    hosts.add_argument("--secrets", default=None, metavar="DIR",
                       help="with --join: this host's join bundle, copied from the sim host's runs/<run>/secrets/hosts/NAME/")  # fmt: skip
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
        vessel_routers |= any(f.kind == "vessel_cut" for f in load_faults(faults, n_usv))
    remote = remote_hosts(args, n_usv)
    return FleetOptions(
        scenario=args.scenario,
        n_usv=n_usv,
        run=args.run or "default",
        router=f"tcp/127.0.0.1:{args.router_port}",
        mode=args.mode,
        rate=args.rate,
        seed=args.seed,
        episodes=args.episodes,
        bundle=args.bundle or default_bundle(args.scenario),
        features=args.features,
        record=record,
        record_images=not args.record_no_images,
        faults=faults,
        map_host=args.host,
        map_port=args.map_port,
        api_port=args.api_port,
        overrides=tuple(overrides),
        shore=not args.no_shore and not any(h.shore for h in remote),
        vessel_routers=vessel_routers,
        vessels=local_vessels(n_usv, remote) if remote else None,
    )


def remote_hosts(args: argparse.Namespace, n_usv: int) -> tuple[RemoteHost, ...]:
    """The other hosts of `--remote-host` (a ValueError names a bad one)."""
    hosts = tuple(parse_remote_host(h, n_usv) for h in args.remote_host)
    check_plan(hosts)
    if hosts and not args.listen:
        raise ValueError("--remote-host needs --listen ENDPOINT: an address of this host the other hosts' routers can reach")
    return hosts


FALLBACK_BUNDLE = "baseline:frontier"
REALTIME_NICE = -10
"""Nice of the real-time path (router, sim, perception, policy) under `--priority auto`: CFS gives it ~9x the CPU
share of a default-priority process when both are runnable, so a CPU-bound neighbour cannot starve a decision."""
OPERATOR_NICE = 0
"""The shore station (the operator's view) stays at the default priority: it must not take decision time."""
ENV_API_TOKEN = "FLEET_API_TOKEN"
"""The shore station's API/map token, passed to the shore process only."""


def supervise(specs, python: str, log_dir: Path, env: dict, child_env, nice: dict[str, int] | None):
    """The supervisor of this host's processes, with Ctrl-C / SIGTERM stopping them all."""
    from services.fleet.supervisor import Supervisor

    sup = Supervisor(specs, python=python, log_dir=log_dir, env=env, child_env=child_env, nice=nice)

    def on_signal(signum, _frame):
        print(f"\n[fleet] {signal.Signals(signum).name}: stopping everything ...", flush=True)
        sup.stopping.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return sup


def realtime_priority(mode: str, priority: str) -> dict[str, int] | None:
    """Raise this process (it hosts the fleet's router; children inherit) to `REALTIME_NICE` for a realtime run.

    Returns the per-kind nice for the supervisor (the shore back at `OPERATOR_NICE`), or None when the
    run keeps default priorities (lockstep, `--priority off`, or not permitted: said once)."""
    if mode != "realtime" or priority == "off":
        return None
    try:
        os.setpriority(os.PRIO_PROCESS, 0, REALTIME_NICE)
    except OSError:
        print("[fleet] --priority auto: not permitted to raise priority (needs root or CAP_SYS_NICE); running at default "
              "priority, so CPU-bound load beside the fleet can make vessels miss decisions", flush=True)  # fmt: skip
        return None
    print(
        f"[fleet] real-time path at nice {REALTIME_NICE} (router, sim, perception, policy); shore at nice {OPERATOR_NICE}",
        flush=True,
    )
    return {"shore": OPERATOR_NICE}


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
    if args.join or args.secrets:
        return run_joined(args)
    try:
        opts = replace(options_from_args(args), python=sys.executable)
        perception_modalities(opts)  # a bad --features list is refused here, by name
        remote = remote_hosts(args, opts.n_usv)
        off_host = faults_off_host(load_faults(opts.faults, opts.n_usv), opts.n_usv, remote) if opts.faults and remote else []
    except ValueError as exc:  # a bad --set override, --features list, fault file (FaultFileError) or --remote-host
        print(f"fleet up: {exc}", file=sys.stderr)
        return 2
    if off_host:
        print("fleet up: the fault file names what this host does not run:\n  " + "\n  ".join(off_host), file=sys.stderr)
        return 2
    problem = check_bundle(opts.bundle)
    if problem and args.bundle is None:
        print(
            f"[fleet] the default policy bundle is not available ({problem}); running {FALLBACK_BUNDLE} instead",
            flush=True,
        )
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

    from protocol.keys import Keys
    from services.fleet.acl import (
        OPERATOR,
        read_api_token,
        router_config,
        users,
        vessel_router_config,
        write_credentials,
        write_private,
    )
    from services.fleet.fault_player import FaultPlayer
    from services.fleet.router import AclLog, ZenohLogCapture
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
    creds = write_credentials(secrets_dir, users(opts.n_usv, opts.vessel_routers) + [h.user for h in remote])  # new ones every start
    token = read_api_token(secrets_dir)
    rules = rule_set(opts.n_usv, opts.run, bool(opts.record), opts.vessel_routers, remote)
    dictionary = str(secrets_dir / "credentials.txt")
    # vessel routers know the main router by this id (no leading 0: Zenoh refuses that)
    conf = router_config(rules, opts.router, dictionary) | {"id": "f" + secrets.token_hex(16)[1:]}
    conf["listen"]["endpoints"] += [e for e in args.listen if e != opts.router]  # where other hosts' routers join
    if remote:
        shutil.rmtree(secrets_dir / HOSTS_DIR, ignore_errors=True)  # last start's bundles hold stale passwords
        plan = JoinPlan(
            host="", run=opts.run, n_usv=opts.n_usv, vessels=(), shore=False, scenario=opts.scenario, overrides=opts.overrides,
            seed=opts.seed, bundle=opts.bundle, mode=opts.mode, record=bool(opts.record), vessel_routers=opts.vessel_routers,
            remote_hosts=remote, hub_zid=conf["id"], acl_sha256=acl_fingerprint(rules),
        )  # fmt: skip
    nice = realtime_priority(opts.mode, getattr(args, "priority", "off"))
    for spec in specs:
        if spec.kind == "router":
            vconf = vessel_router_config(
                rules, spec.usv, vessel_router_endpoint(opts, spec.usv), opts.router, conf["id"], dictionary
            )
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
    base_env = {
        k: v for k, v in os.environ.items() if k not in (ENV_CREDENTIALS, ENV_USER, ENV_PASSWORD, ENV_API_TOKEN)
    }

    def child_env(spec) -> dict[str, str]:
        env = {ENV_CREDENTIALS: str(secrets_dir / f"{spec.identity}.cred")}
        return env | ({ENV_API_TOKEN: token} if spec.kind == "shore" else {})

    sup = supervise(specs, opts.python, log_dir, base_env, child_env, nice)
    print(
        f"[fleet] router {opts.router} (login + ACL, {len(creds)} identities); {len(specs)} processes; logs in {log_dir}/",
        flush=True,
    )
    print(f"[fleet] credentials in {secrets_dir}/; refusals counted in {denials}", flush=True)
    if remote:
        for h, folder in zip(remote, write_bundles(secrets_dir, creds, token, plan)):
            print(f"[fleet] {h.describe()}: copy {folder}/ there, then ./fleet up --join "
                  f"{' or '.join(conf['listen']['endpoints'][1:])} --secrets <the copy>", flush=True)  # fmt: skip
    sup.start_all()
    operator = ZenohSettings(connect=(opts.router,), auth=(OPERATOR, creds[OPERATOR]))
    control = open_session(operator) if opts.faults else None
    player = None
    if opts.faults:
        shore_api = f"http://{opts.map_host}:{opts.api_port}" if opts.shore else None
        player = FaultPlayer(
            load_faults(opts.faults, opts.n_usv), control, Keys(opts.run), sup, shore_api, api_token=token
        )
        player.start()
        print(f"[fleet] playing fault scenario {opts.faults}", flush=True)
    if opts.shore:
        print(f"[fleet] map: http://{opts.map_host}:{opts.map_port}/?token={token}", flush=True)
        print(
            f"[fleet] API: http://{opts.map_host}:{opts.api_port}/docs   (send the token: "
            f'-H "Authorization: Bearer $(cat {secrets_dir / "api-token"})")',
            flush=True,
        )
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
    print(
        f"[fleet] the router refused {refused['refused_total']} messages and {refused['login_failures_total']} logins ({denials})",
        flush=True,
    )
    summary = sup.summary()
    restarts = {k: v["restarts"] for k, v in summary.items() if v["restarts"]}
    print(f"[fleet] stopped ({why}); restarts: {restarts or 'none'}", flush=True)
    sim_codes = summary["sim"]["exit_codes"]
    return 0 if not sim_codes or sim_codes[-1] in (0, -signal.SIGTERM) else 1


def run_joined(args: argparse.Namespace) -> int:
    """`fleet up --join ENDPOINT --secrets DIR`: this host's part of a fleet whose sim runs on another host.

    Its own router (loopback, the fleet's ACL for its processes) logs in to the sim host's router
    as `host-<name>`; the vessels, the shore and every setting come from the join bundle. Runs
    until Ctrl-C or `--duration`; the supervisor restarts what crashes, its router included."""
    from services.fleet.acl import write_private
    from services.fleet.hosts import HOST_ROUTER_CONFIG, format_vessels, join_router_config, read_bundle
    from services.transport import ENV_CREDENTIALS, ENV_PASSWORD, ENV_USER, RUNS_DIR

    if not (args.join and args.secrets):
        print("fleet up: --join ENDPOINT and --secrets DIR go together (the sim host's router, and this host's join bundle)", file=sys.stderr)
        return 2
    given = {"--remote-host": args.remote_host, "--listen": args.listen, "--n-usv": args.n_usv is not None, "--bundle": args.bundle,
             "--record": args.record, "--faults": args.faults, "--vessel-routers": args.vessel_routers}  # fmt: skip
    if any(given.values()):
        print(f"fleet up: with --join, {', '.join(k for k, v in given.items() if v)} come from the sim host (its plan is in "
              "the join bundle); leave them out", file=sys.stderr)  # fmt: skip
        return 2
    secrets_dir = Path(args.secrets).resolve()
    try:
        plan = read_bundle(secrets_dir)
        if args.run and args.run != plan.run:
            raise ValueError(f"--run {args.run}: this join bundle is for run {plan.run!r}")
        opts = FleetOptions(
            scenario=plan.scenario, n_usv=plan.n_usv, run=plan.run, router=f"tcp/127.0.0.1:{args.router_port}", mode=plan.mode,
            seed=plan.seed, bundle=plan.bundle, map_host=args.host, map_port=args.map_port, api_port=args.api_port,
            overrides=plan.overrides, shore=plan.shore, sim=False, vessels=plan.vessels, host=plan.host,
            secrets_dir=str(secrets_dir), python=sys.executable,
        )  # fmt: skip
        conf = join_router_config(plan, secrets_dir, opts.router, args.join)
    except ValueError as exc:
        print(f"fleet up: {exc}", file=sys.stderr)
        return 2
    problem = check_bundle(opts.bundle) if plan.vessels else None
    if problem:
        print(f"fleet up: the sim host runs bundle {opts.bundle}, which this host cannot load: {problem}", file=sys.stderr)
        return 2
    specs = fleet_topology(opts)
    if args.dry_run:
        print(json.dumps([{"name": s.name, "argv": s.argv("python")} for s in specs], indent=2))
        return 0
    try:
        write_private(secrets_dir / HOST_ROUTER_CONFIG, json.dumps(conf))
    except OSError as exc:
        print(f"fleet up: cannot write this host's router config into {secrets_dir} ({exc.strerror}); the bundle folder must be writable", file=sys.stderr)
        return 2
    token = (secrets_dir / "api-token").read_text().strip() if plan.shore else ""
    base_env = {k: v for k, v in os.environ.items() if k not in (ENV_CREDENTIALS, ENV_USER, ENV_PASSWORD, ENV_API_TOKEN)}

    def child_env(spec) -> dict[str, str]:
        env = {ENV_CREDENTIALS: str(secrets_dir / f"{spec.identity}.cred")}
        return env | ({ENV_API_TOKEN: token} if spec.kind == "shore" else {})

    nice = realtime_priority(opts.mode, getattr(args, "priority", "off"))
    log_dir = RUNS_DIR / opts.run / "logs"
    sup = supervise(specs, opts.python, log_dir, base_env, child_env, nice)
    parts = ([f"vessels {format_vessels(plan.vessels)}"] if plan.vessels else []) + (["shore"] if plan.shore else [])
    print(f"[fleet] host {plan.host} joins run {plan.run} at {args.join} as {plan.me.user}: {', '.join(parts)}; "
          f"{len(specs)} processes (its router first); logs in {log_dir}/", flush=True)  # fmt: skip
    if plan.shore:
        print(f"[fleet] map: http://{opts.map_host}:{opts.map_port}/?token={token}", flush=True)
        print(f"[fleet] API: http://{opts.map_host}:{opts.api_port}/docs", flush=True)
    sup.start_all()
    t0 = time.monotonic()
    try:
        why = sup.run_until(lambda: bool(args.duration) and time.monotonic() - t0 > args.duration)
    finally:
        sup.stop_all()
    restarts = {k: v["restarts"] for k, v in sup.summary().items() if v["restarts"]}
    print(f"[fleet] host {plan.host} stopped ({why}); restarts: {restarts or 'none'}", flush=True)
    return 0
