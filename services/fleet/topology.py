"""The fleet's process topology: one list that `fleet up` runs and the compose file mirrors.

A test renders `docker-compose.yml` and checks it service-for-service against
`fleet_topology(...)`, so the two deployments cannot drift apart. Across hosts (services/fleet/hosts.py)
each host's `fleet up` runs its own part of the same list: `FleetOptions.sim`, `.vessels`, `.shore`.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

from services.fleet.acl import host_identity, identity
from services.transport import RUNS_DIR

DEFAULT_BUNDLE = "ggt-qmix-complex@latest"


def default_bundle(scenario: str) -> str:
    """The trained GGT-QMIX bundle of the scenario (`ggt-qmix-complex@latest` for complex)."""
    return f"ggt-qmix-{scenario}@latest"


@dataclass(frozen=True)
class FleetOptions:
    """What `fleet up` was asked for; every field maps to a CLI option."""

    scenario: str = "complex"
    n_usv: int = 8
    run: str = "default"
    router: str = "tcp/127.0.0.1:7447"
    mode: str = "realtime"  # realtime (demo) or lockstep (tests, recording, evaluation)
    rate: float = 5.0  # decision steps per wall second in realtime mode (10x real time at 2 s steps)
    seed: int = 0
    episodes: int = 0  # 0 = run episodes until stopped
    bundle: str = DEFAULT_BUNDLE  # policy bundle, or baseline:<name>
    features: str = "auto"
    """The Self-feature slices the vessels' perception computes: auto (those the bundle reads), all, or a list."""
    record: str | None = None
    record_images: bool = True  # with record: the Foxglove camera images too (docs/recording.md)
    faults: str | None = None
    map_host: str = "127.0.0.1"
    map_port: int = 8080
    api_port: int = 8000
    overrides: tuple[str, ...] = ()
    shore: bool = True
    vessel_routers: bool = False
    """A Zenoh router in front of each vessel's processes, so a fault can cut sim <-> vessel for real."""
    secrets_dir: str | None = None
    """Where `fleet up` wrote this run's credentials and vessel-router configs (`router-<i>.json5`)."""
    sim: bool = True
    """The sim runs on this host (false on a host that joined another's fleet)."""
    vessels: tuple[int, ...] | None = None
    """The vessels whose processes run on this host; None = all of them."""
    host: str | None = None
    """On a host that joined another's fleet: its name in the host plan; its router `router-<host>` runs first."""
    python: str = field(default=sys.executable)

    def local_vessels(self) -> tuple[int, ...]:
        return tuple(range(self.n_usv)) if self.vessels is None else self.vessels


@dataclass(frozen=True)
class ProcessSpec:
    """One supervised process: a name (also the compose service name) and its command line."""

    name: str
    module: str
    args: tuple[str, ...]
    kind: str  # sim | perception | policy | shore | router
    usv: int | None = None
    restart: bool = True
    user: str | None = None
    """The Zenoh username, where it is not `identity(kind, usv)` (a host router: `host-<name>`)."""

    def argv(self, python: str) -> list[str]:
        return [python, "-m", self.module, *self.args]

    @property
    def identity(self) -> str:
        """The Zenoh username it logs in with (`policy3`, `router3`, `host-b`, `sim`, `shore`; docs/security.md)."""
        return self.user or identity(self.kind, self.usv)


def vessel_router_endpoint(opts: FleetOptions, usv: int) -> str:
    """Loopback endpoint of vessel `usv`'s own router: the main router's port + 1 + usv."""
    host, _, port = opts.router.rpartition(":")
    return f"{host}:{int(port) + 1 + usv}"


def host_router_spec(opts: FleetOptions) -> ProcessSpec:
    """A joining host's own router: loopback for its processes, logged in to the hub as `host-<name>`."""
    return ProcessSpec(
        f"router-{opts.host}", "services.fleet.router",
        ("--config", f"{opts.secrets_dir}/router.json5", "--denials", str(RUNS_DIR / opts.run / f"acl-denials-router-{opts.host}.json")),
        "router", user=host_identity(opts.host),
    )  # fmt: skip


def perception_modalities(opts: FleetOptions) -> tuple[str, ...]:
    """What each vessel's perception computes of the Self feature (`--modalities`): with `features="auto"` the
    slices the fleet's bundle reads (a baseline reads none: state, the cheapest); a bundle this host cannot
    read gets every slice (its policy process then says what is wrong with it). A swap to a bundle that reads
    more is refused by the policy process; `--features all` keeps every bundle swappable."""
    from services.perception.encoders import FEATURE_MODALITIES, check_modalities

    if opts.features == "all":
        return FEATURE_MODALITIES
    if opts.features != "auto":
        return check_modalities(m.strip() for m in opts.features.split(","))
    if opts.bundle.startswith("baseline:"):
        return ("state",)
    from services.policy.bundle import BundleError, Registry, read_header

    try:
        header = read_header(Registry().resolve(opts.bundle)[1])
        return check_modalities(header["config"].get("modalities", FEATURE_MODALITIES))
    except (BundleError, OSError, ValueError, KeyError, TypeError):
        return FEATURE_MODALITIES


def fleet_topology(opts: FleetOptions) -> list[ProcessSpec]:
    """Sim, then (router-i,) perception-i and policy-i for every vessel, then the shore station: those of them
    that run on this host (a joining host starts with its own router)."""
    common = ("--router", opts.router, "--run", opts.run)
    sets = tuple(a for kv in opts.overrides for a in ("--set", kv))
    sim_args = (
        *common, "--scenario", opts.scenario, "--mode", opts.mode, "--rate", str(opts.rate),
        "--seed", str(opts.seed), "--episodes", str(opts.episodes), *sets,
    )
    if opts.mode == "lockstep":
        sim_args += ("--wait-for-lost",)  # a dead vessel process costs wall time, never sim time
        if opts.shore:
            sim_args += ("--wait-for-shore",)  # the shore sees the first tick, and faults played early reach its API
    if opts.record:
        sim_args += ("--record", opts.record) + (() if opts.record_images else ("--record-no-images",))
    procs = [host_router_spec(opts)] if opts.host else []
    modalities = ("--modalities", ",".join(perception_modalities(opts)))
    if opts.sim:
        procs.append(ProcessSpec("sim", "services.sim", sim_args, "sim", restart=False))
    for i in opts.local_vessels():
        vessel = common
        if opts.vessel_routers:
            endpoint = vessel_router_endpoint(opts, i)
            access = ()
            if opts.secrets_dir:  # its ACL, and its refusals counted beside the main router's
                run_dir = opts.secrets_dir.rsplit("/", 1)[0]
                access = ("--config", f"{opts.secrets_dir}/router-{i}.json5", "--denials", f"{run_dir}/acl-denials-router-{i}.json")
            procs.append(ProcessSpec(
                f"router-{i}", "services.fleet.router", ("--listen", endpoint, "--connect", opts.router, *access), "router", usv=i,
            ))
            vessel = ("--router", endpoint, "--run", opts.run)
        procs.append(ProcessSpec(
            f"perception-{i}", "services.perception",
            (*vessel, "--usv", str(i), "--scenario", opts.scenario, *modalities, *sets), "perception", usv=i,
        ))
        procs.append(ProcessSpec(
            f"policy-{i}", "services.policy",
            (*vessel, "--usv", str(i), "--bundle", opts.bundle, "--scenario", opts.scenario, *sets), "policy", usv=i,
        ))
    if opts.shore:
        shore_args = (
            *common, "--n-usv", str(opts.n_usv), "--scenario", opts.scenario, *sets, "--seed", str(opts.seed),
            "--map-host", opts.map_host, "--map-port", str(opts.map_port),
            "--api-host", opts.map_host, "--api-port", str(opts.api_port),
        )
        procs.append(ProcessSpec("shore", "services.shore_station", shore_args, "shore"))
    return procs
