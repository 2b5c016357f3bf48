"""Render `docker-compose.yml` from the same topology `fleet up` runs, safe by default.

`python -m services.fleet.compose --router-config deploy/zenoh-router-acl.json5 > docker-compose.yml`
regenerates both committed files;
a test checks the two are identical and match `fleet_topology` service for service.
Published ports bind to 127.0.0.1 (`--publish-host` to change); no secret is committed: a
one-shot `init` service writes random credentials and the API token into the `fleet-secrets`
volume at first start, and every service reads its own file from there (docs/security.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import yaml

from services.fleet.acl import API_TOKEN, DICTIONARY, grants, router_config
from services.fleet.health import HealthConfig
from services.fleet.topology import FleetOptions, ProcessSpec, fleet_topology
from services.sim.config import add_scenario_arguments
from services.transport import ENV_HEARTBEAT, ENV_PROCESS

IMAGE = "usv-fleet-twin:latest"
PROJECT = "usv-fleet-twin"
"""Compose project name (volumes are `usv-fleet-twin_fleet-secrets`, ...): `.env` sets it, as Compose v1 has no `name:` key."""
HEARTBEAT = "/tmp/fleet-heartbeat"
"""Each service container's heartbeat file (`services.transport.heartbeat`; the health check reads its age)."""
ROUTER = "tcp/router:7447"
SECRETS = "/run/fleet-secrets"
"""Where the `fleet-secrets` volume is mounted: the router's dictionary, `<identity>.cred` each, the API token."""
ROUTER_CONFIG = "deploy/zenoh-router-acl.json5"
PUBLISH_HOST = "127.0.0.1"
"""Host address the published ports bind to: this machine only, unless you ask for more."""


def compose_options(n_usv: int = 8, scenario: str = "complex") -> FleetOptions:
    return FleetOptions(
        scenario=scenario, n_usv=n_usv, router=ROUTER, map_host="0.0.0.0",
        record="/data/fleet.mcap", overrides=() if n_usv == 8 else (f"n_usv={n_usv}",),
    )


HEALTH = HealthConfig()


def _healthcheck(spec: ProcessSpec, k: int, cfg: HealthConfig = HEALTH) -> dict:
    """Healthy while the process does its job (its heartbeat is fresh), not merely while it is connected; `k` staggers it."""
    test = ["CMD", "python", "-m", "services.fleet.health", spec.kind]
    if spec.usv is not None:
        test.append(str(spec.usv))
    test += ["--heartbeat", HEARTBEAT, "--max-age-s", f"{cfg.max_age_s:g}"]
    interval = f"{cfg.interval_ms + k * cfg.stagger_ms}ms"
    return {"test": test, "interval": interval, "timeout": "5s", "retries": cfg.retries, "start_period": f"{cfg.start_period_s}s"}


def router_deploy_config(n_usv: int = 8, scenario: str = "complex") -> dict:
    """deploy/zenoh-router-acl.json5: the same rule set as `fleet up` (run `default`, the sim records)."""
    opts = compose_options(n_usv, scenario)
    return router_config(grants(n_usv, opts.run, record=bool(opts.record)), "tcp/0.0.0.0:7447", f"{SECRETS}/{DICTIONARY}")


def render_compose(n_usv: int = 8, scenario: str = "complex", publish_host: str = PUBLISH_HOST) -> dict:
    opts = compose_options(n_usv, scenario)
    secrets = f"fleet-secrets:{SECRETS}:ro"

    def ready() -> dict:  # a fresh dict each time: shared ones become YAML anchors
        return {"init": {"condition": "service_completed_successfully"}}

    services: dict[str, dict] = {
        "init": {
            "image": IMAGE,
            "build": {"context": "."},
            "command": ["python", "-m", "services.fleet.acl", "--n-usv", str(n_usv), "--out", SECRETS],
            "volumes": [f"fleet-secrets:{SECRETS}"],
            "restart": "no",
            "init": True,
        },
        "router": {
            "image": IMAGE,
            "command": ["python", "-m", "services.fleet.router", "--config", f"/app/{ROUTER_CONFIG}", "--denials", "/data/acl-denials.json"],
            "ports": [f"{publish_host}:7447:7447"],
            "volumes": [secrets, "fleet-data:/data"],
            "depends_on": ready(),
            "restart": "unless-stopped",
            "init": True,
        },
    }
    for k, spec in enumerate(fleet_topology(opts)):
        svc: dict = {
            "image": IMAGE,
            "command": ["python", "-m", spec.module, *spec.args],
            "depends_on": {"router": {"condition": "service_started"}, **ready()},
            "restart": "unless-stopped" if spec.restart else "no",
            "init": True,  # tini as PID 1: signals reach Python, exited health-check processes are reaped
            "healthcheck": _healthcheck(spec, k),
            "environment": {
                "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", "FLEET_ZENOH_CREDENTIALS": f"{SECRETS}/{spec.identity}.cred",
                ENV_HEARTBEAT: HEARTBEAT,
                ENV_PROCESS: spec.name,  # a Zenoh id naming the process: the trainer checks who published a recorded frame
            },
            "volumes": [secrets],
        }
        if spec.kind == "sim":
            svc["volumes"].append("fleet-data:/data")
        if spec.kind == "shore":
            svc["environment"]["FLEET_API_TOKEN_FILE"] = f"{SECRETS}/{API_TOKEN}"  # deploy/entrypoint.sh exports FLEET_API_TOKEN
            svc["ports"] = [f"{publish_host}:{opts.map_port}:{opts.map_port}", f"{publish_host}:{opts.api_port}:{opts.api_port}"]
        services[spec.name] = svc
    services["trainer"] = {  # reads shards from the volume; it never joins the Zenoh network
        "image": IMAGE,
        "profiles": ["train"],
        "command": [
            "python", "-m", "services.fleet", "train", "--scenario", scenario, "--agent", "ggt", "--mixer", "qmix",
            "--shards", "/data/fleet.mcap", "--out", "/data/train",
        ],
        "volumes": ["fleet-data:/data", "./models:/app/models"],
        "init": True,
    }
    return {"services": services, "volumes": {"fleet-data": {}, "fleet-secrets": {}}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.fleet.compose", description=__doc__)
    p.add_argument("--n-usv", type=int, default=8)
    p.add_argument("--publish-host", default=PUBLISH_HOST, help="host address for the published ports (0.0.0.0 = every interface)")
    p.add_argument("--router-config", default=None, metavar="FILE", help=f"also write the router's ACL config here (the committed one is {ROUTER_CONFIG})")
    add_scenario_arguments(p, overrides=False)
    args = p.parse_args(argv)
    if args.router_config:
        header = "// Generated by `python -m services.fleet.compose --router-config`; do not edit by hand (docs/security.md).\n"
        Path(args.router_config).write_text(header + json.dumps(router_deploy_config(args.n_usv, args.scenario), indent=2) + "\n")
    sys.stdout.write("# Generated by `python -m services.fleet.compose`; do not edit by hand.\n")
    sys.stdout.write(yaml.safe_dump(render_compose(args.n_usv, args.scenario, args.publish_host), sort_keys=False, width=200))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
