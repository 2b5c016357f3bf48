"""`./fleet` answers a newcomer: help for every command, clear refusals before anything starts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _fleet(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.fleet", *args], cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_help_lists_every_command():
    r = _fleet("--help")
    assert r.returncode == 0
    for cmd in ("up", "test", "sim", "perception", "policy", "train", "eval", "shore"):
        assert f"    {cmd} " in r.stdout, cmd


def test_up_dry_run_prints_the_topology():
    r = _fleet("up", "--dry-run", "--scenario", "simple", "--bundle", "baseline:frontier")
    assert r.returncode == 0, r.stderr
    names = [p["name"] for p in json.loads(r.stdout)]
    assert names[0] == "sim" and names[-1] == "shore" and len(names) == 2 + 2 * 4


def test_up_refuses_an_unknown_bundle_before_starting_anything():
    r = _fleet("up", "--bundle", "nosuch@3")
    assert r.returncode == 2 and "cannot use bundle nosuch@3" in r.stderr


def test_up_refuses_an_unknown_feature_slice_by_name():
    r = _fleet("up", "--features", "state,radar", "--bundle", "baseline:frontier")
    assert r.returncode == 2 and "modalities ['state', 'radar']: choose from ['vision', 'sonar', 'state']" in r.stderr


def test_up_refuses_a_bad_fault_file(tmp_path):
    bad = tmp_path / "f.yaml"
    bad.write_text("faults: [{at_s: 1, kind: meteor}]")
    r = _fleet("up", "--faults", str(bad), "--bundle", "baseline:frontier")
    assert r.returncode == 2 and "unknown kind 'meteor'" in r.stderr
