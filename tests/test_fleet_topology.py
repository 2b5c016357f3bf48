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
