"""The compose file and `fleet up` describe the same fleet, service for service, safe by default."""

from __future__ import annotations

import json
import re
from pathlib import Path

import yaml

from services.fleet.compose import ROUTER, SECRETS, compose_options, render_compose, router_deploy_config
from services.fleet.topology import FleetOptions, fleet_topology

ROOT = Path(__file__).resolve().parents[1]


def test_committed_compose_file_is_the_rendered_one():
    committed = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert committed == render_compose(), "docker-compose.yml is stale: run python -m services.fleet.compose > docker-compose.yml"


def test_compose_services_match_fleet_up_topology():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    topo = fleet_topology(compose_options())
    expected = {s.name for s in topo} | {"init", "router", "trainer"}
    assert set(compose) == expected
    for spec in topo:
        svc = compose[spec.name]
        assert svc["command"] == ["python", "-m", spec.module, *spec.args]
        assert svc["image"] == compose["router"]["image"], "one image for every service"
        assert "healthcheck" in svc and "services.fleet.health" in svc["healthcheck"]["test"]
        assert svc["restart"] == ("unless-stopped" if spec.restart else "no")
        assert ROUTER in svc["command"]
        assert svc["environment"]["FLEET_ZENOH_CREDENTIALS"] == f"{SECRETS}/{spec.identity}.cred", "each logs in as itself"
        assert svc["depends_on"]["init"] == {"condition": "service_completed_successfully"}


def test_fleet_up_runs_two_processes_per_vessel():
    for n in (1, 4, 8):
        topo = fleet_topology(FleetOptions(n_usv=n))
        kinds = [s.kind for s in topo]
        assert kinds.count("perception") == n and kinds.count("policy") == n
        assert kinds.count("sim") == 1 and kinds.count("shore") == 1
        assert {s.usv for s in topo if s.kind == "policy"} == set(range(n))


def test_compose_publishes_ports_on_loopback_unless_asked_and_puts_trainer_under_a_profile():
    compose = render_compose()["services"]
    assert compose["shore"]["ports"] == ["127.0.0.1:8080:8080", "127.0.0.1:8000:8000"]
    assert compose["router"]["ports"] == ["127.0.0.1:7447:7447"]
    assert render_compose(publish_host="0.0.0.0")["services"]["shore"]["ports"] == ["0.0.0.0:8080:8080", "0.0.0.0:8000:8000"]
    published = [p for svc in compose.values() for p in svc.get("ports", [])]
    assert published and all(p.startswith("127.0.0.1:") for p in published)
    assert compose["trainer"]["profiles"] == ["train"]


def test_compose_commits_no_secret_and_generates_them_at_first_start():
    text = (ROOT / "docker-compose.yml").read_text() + (ROOT / "deploy" / "zenoh-router-acl.json5").read_text()
    assert not (ROOT / "deploy" / "credentials.txt").exists()
    assert not re.search(r"(?i)password|FLEET_API_TOKEN:", text), "no password or token in the committed files"
    compose = render_compose()
    init = compose["services"]["init"]
    assert init["command"][:3] == ["python", "-m", "services.fleet.acl"] and "--out" in init["command"] and init["restart"] == "no"
    assert "fleet-secrets" in compose["volumes"]
    for name, svc in compose["services"].items():
        if name not in ("init", "trainer"):
            assert f"fleet-secrets:{SECRETS}:ro" in svc["volumes"], name
    assert compose["services"]["shore"]["environment"]["FLEET_API_TOKEN_FILE"] == f"{SECRETS}/api-token"


def test_committed_router_config_is_the_fleet_rule_set():
    committed = json.loads("\n".join(ln for ln in (ROOT / "deploy" / "zenoh-router-acl.json5").read_text().splitlines() if not ln.startswith("//")))
    assert committed == router_deploy_config(), "stale: python -m services.fleet.compose --router-config deploy/zenoh-router-acl.json5 > docker-compose.yml"
    acl = committed["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == {*(f"{k}{i}" for i in range(8) for k in ("perception", "policy")), "sim", "shore", "operator"}
    assert committed["transport"]["auth"]["usrpwd"] == {"dictionary_file": f"{SECRETS}/credentials.txt"}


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
