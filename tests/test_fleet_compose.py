"""Compose runs the fleet: health checks that mean function, the image settings, and (slow) the real thing.

The slow test runs `./fleet compose` on this machine's Docker engine: build, up, every vessel live, decisions
on time, a policy stopped and recovered, the trainer on the recording, down. It is skipped without an engine.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from services import transport
from services.fleet import health
from services.fleet.compose import HEARTBEAT, IMAGE, PROJECT, compose_options, render_compose
from services.fleet.compose_check import BASE_PACKAGES, IMAGE_CONTEXT, local_wheels, on_time_shares, parse_mem_mb
from services.fleet.topology import fleet_topology

ROOT = Path(__file__).resolve().parents[1]


def test_every_service_is_healthy_only_while_its_heartbeat_is_fresh():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    for spec in fleet_topology(compose_options()):
        svc = compose[spec.name]
        want = ["CMD", "python", "-m", "services.fleet.health", spec.kind, *([str(spec.usv)] if spec.usv is not None else [])]
        test = svc["healthcheck"]["test"]
        assert test[: len(want)] == want and "--max-age-s" in test and "--liveliness" not in test, spec.name
        assert test[test.index("--heartbeat") + 1] == HEARTBEAT
        assert svc["environment"][transport.ENV_HEARTBEAT] == HEARTBEAT
        assert svc["image"] == IMAGE and svc["init"] is True


def test_compose_file_is_one_that_compose_v1_accepts():
    compose = render_compose()
    assert "name" not in compose, "docker-compose 1.x rejects a top-level name; .env names the project"
    assert f"COMPOSE_PROJECT_NAME={PROJECT}" in (ROOT / ".env").read_text().splitlines()
    assert compose["services"]["init"]["build"] == {"context": "."}
    assert {svc["image"] for svc in compose["services"].values()} == {IMAGE}


def test_image_runs_as_a_non_root_user_from_a_base_you_can_swap():
    text = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^ARG BASE=python:3\.11-slim$", text, re.M)
    assert re.findall(r"^FROM \$\{BASE\}", text, re.M), "every stage builds FROM the BASE argument"
    user = re.findall(r"^USER (\S+)", text, re.M)
    assert user and user[-1].split(":")[0] not in ("0", "root")
    assert 'ENTRYPOINT ["/app/deploy/entrypoint.sh"]' in text
    packages = re.search(r'^ARG SYSTEM_PACKAGES="([^"]*)"', text, re.M).group(1).split()
    assert "libegl1" in packages and "libgomp1" in packages, "Open3D's import needs libEGL and libgomp"
    assert set(packages) <= set(BASE_PACKAGES), "the Debian-made base holds what the Dockerfile would apt-get"
    assert (ROOT / "deploy" / ".gitignore").read_text().split()[-1] == "local/", "staged wheels are never committed"
    let_through = [ln[1:].rstrip("/") for ln in (ROOT / ".dockerignore").read_text().splitlines() if ln.startswith("!")]
    assert sorted(let_through) == sorted(IMAGE_CONTEXT), "the normal build's context is the staged one"


def test_heartbeat_touches_the_named_file_at_most_once_a_second(tmp_path, monkeypatch):
    beat = tmp_path / "beat"
    monkeypatch.delenv(transport.ENV_HEARTBEAT, raising=False)
    transport.heartbeat()
    monkeypatch.setenv(transport.ENV_HEARTBEAT, str(beat))
    transport._last_beat.pop(str(beat), None)
    transport.heartbeat()
    assert beat.exists()
    os.utime(beat, (1.0, 1.0))
    transport.heartbeat()  # within the second: no file I/O
    assert beat.stat().st_mtime == 1.0


def test_health_check_fails_when_no_work_was_done_lately(tmp_path, capsys):
    beat = tmp_path / "beat"
    assert health.main(["policy", "3", "--heartbeat", str(beat)]) == 1
    assert "no heartbeat yet" in capsys.readouterr().out
    beat.touch()
    assert health.main(["policy", "3", "--heartbeat", str(beat), "--max-age-s", "10"]) == 0
    old = time.time() - 30
    os.utime(beat, (old, old))
    assert health.main(["policy", "3", "--heartbeat", str(beat), "--max-age-s", "10"]) == 1
    assert "STALLED" in capsys.readouterr().out


def test_only_wheels_of_pinned_versions_are_staged(tmp_path):
    for name in ("torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl", "torch-2.12.0-cp311-cp311-linux_x86_64.whl", "other-1.0-py3-none-any.whl"):
        (tmp_path / name).touch()
    got = local_wheels([f"file://{tmp_path}", "/nonexistent"], {"torch": "2.13.0", "other": "2.0"})
    assert [p.name for p in got] == ["torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl"]


def test_on_time_share_counts_only_the_policys_own_decisions_in_the_window():
    applied = [{"episode": 0, "step": k, "source": ["policy", "hold" if k >= 2 else "policy"]} for k in range(4)]
    walls = {(0, k): 100.0 + k for k in range(4)}
    shares, n = on_time_shares(applied, walls, 100.0, 103.0, 2)
    assert n == 3 and shares == [1.0, 2 / 3]
    assert parse_mem_mb("1.5GiB / 23GiB") == 1536.0 and parse_mem_mb("512MiB / 1GiB") == 512.0


def _engine() -> bool:
    return shutil.which("docker") is not None and subprocess.run(["docker", "info"], capture_output=True, timeout=30).returncode == 0


@pytest.mark.slow
@pytest.mark.timeout(5400)
@pytest.mark.skipif(not _engine(), reason="needs a reachable Docker engine (`docker info`); `./fleet compose` sets one up as root")
def test_compose_up_runs_the_whole_fleet(tmp_path):
    out = tmp_path / "compose.json"
    res = subprocess.run([sys.executable, "-m", "services.fleet", "compose", "--json", str(out), "--work", str(tmp_path)], cwd=ROOT, timeout=5400)
    r = json.loads(out.read_text())
    assert min(r["on_time"]["share_per_vessel"]) >= 0.95, r["on_time"]
    assert r["stop_test"]["held_ticks"] + r["stop_test"]["kept_ticks"] > 0 and r["stop_test"]["recovery_s_first_decision"] is not None
    assert r["trainer"]["updates"] > 0
    assert res.returncode == 0, r["failures"]
