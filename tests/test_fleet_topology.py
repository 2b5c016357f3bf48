"""The compose file and `fleet up` describe the same fleet, service for service."""

from __future__ import annotations

from pathlib import Path

import yaml

from services.fleet.compose import ROUTER, compose_options, render_compose
from services.fleet.topology import FleetOptions, fleet_topology

ROOT = Path(__file__).resolve().parents[1]


def test_committed_compose_file_is_the_rendered_one():
    committed = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert committed == render_compose(), "docker-compose.yml is stale: run python -m services.fleet.compose > docker-compose.yml"


def test_compose_services_match_fleet_up_topology():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    topo = fleet_topology(compose_options())
    expected = {s.name for s in topo} | {"router", "trainer"}
    assert set(compose) == expected
    for spec in topo:
        svc = compose[spec.name]
        assert svc["command"] == ["python", "-m", spec.module, *spec.args]
        assert svc["image"] == compose["router"]["image"], "one image for every service"
        assert "healthcheck" in svc and "services.fleet.health" in svc["healthcheck"]["test"]
        assert svc["restart"] == ("unless-stopped" if spec.restart else "no")
        assert ROUTER in svc["command"]


def test_fleet_up_runs_two_processes_per_vessel():
    for n in (1, 4, 8):
        topo = fleet_topology(FleetOptions(n_usv=n))
        kinds = [s.kind for s in topo]
        assert kinds.count("perception") == n and kinds.count("policy") == n
        assert kinds.count("sim") == 1 and kinds.count("shore") == 1
        assert {s.usv for s in topo if s.kind == "policy"} == set(range(n))


def test_compose_publishes_shore_ports_and_puts_trainer_under_a_profile():
    compose = render_compose()["services"]
    assert compose["shore"]["ports"] == ["8080:8080", "8000:8000"]
    assert compose["trainer"]["profiles"] == ["train"]


def test_vessel_routers_sit_between_the_main_router_and_each_vessel():
    from services.fleet.topology import vessel_router_endpoint

    opts = FleetOptions(n_usv=3, router="tcp/127.0.0.1:7447", vessel_routers=True)
    topo = {s.name: s for s in fleet_topology(opts)}
    for i in range(3):
        ep = vessel_router_endpoint(opts, i)
        assert ep == f"tcp/127.0.0.1:{7448 + i}"
        assert topo[f"router-{i}"].args == ("--listen", ep, "--connect", "tcp/127.0.0.1:7447")
        for kind in ("perception", "policy"):
            args = topo[f"{kind}-{i}"].args
            assert args[args.index("--router") + 1] == ep
    assert topo["sim"].args[topo["sim"].args.index("--router") + 1] == "tcp/127.0.0.1:7447"
