"""`benchmarks/agents.py`: seed means and stds, the "beats by more than the seed std" verdict, and its refusals."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "agents.py"


def _write(folder: Path, name: str, coverage: list[float], collisions: list[int], seeds=(1000, 1001, 1002), mode="deployed (Decider: failsafe + shield)",
           overrides=()):  # fmt: skip
    eps = [{"seed": s, "coverage_rate": c, "collisions": k, "reached_90": c >= 0.9} for s, c, k in zip(seeds, coverage, collisions)]
    ev = {"policy": "x@1", "mode": mode, "scenario": "complex", "overrides": list(overrides), "seeds": list(seeds), "episodes": eps}
    (folder / name).write_text(json.dumps(ev))


def _run(folder: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "--evals", str(folder), "--out", str(out)], capture_output=True, text=True)


def test_seed_means_stds_and_verdicts(tmp_path):
    ev = tmp_path / "evals"
    ev.mkdir()
    ggt = {0: ([0.92, 0.90, 0.91], [0, 1, 0]), 1: ([0.93, 0.91, 0.92], [0, 0, 1]), 2: ([0.90, 0.92, 0.91], [1, 0, 0])}
    mlp = {0: ([0.85, 0.86, 0.87], [2, 1, 2]), 1: ([0.88, 0.86, 0.87], [1, 2, 2]), 2: ([0.84, 0.85, 0.86], [3, 1, 1])}
    tf = {0: ([0.92, 0.91, 0.90], [0, 1, 1]), 1: ([0.90, 0.89, 0.91], [1, 0, 1])}
    for agent, runs in (("ggt", ggt), ("mlp", mlp), ("transformer", tf)):
        for seed, (cov, col) in runs.items():
            _write(ev, f"{agent}-s{seed}-deployed.json", cov, col)
    r = _run(ev, tmp_path / "agents.json")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "agents.json").read_text())
    means = [np.mean(ggt[s][0]) for s in range(3)]
    g = res["agents"]["ggt"]["coverage_rate"]
    assert g["seed_mean"] == pytest.approx(np.mean(means)) and g["seed_std"] == pytest.approx(np.std(means, ddof=1))
    assert res["agents"]["ggt"]["collisions"]["episodes"] == 9
    assert res["versus"]["mlp"]["beats"] is True  # +5 points and −1.3 collisions, both far beyond the seed std
    assert res["versus"]["transformer"]["enough_seeds"] is False and res["versus"]["transformer"]["beats"] is False
    assert "needs 3 seeds" in r.stdout and "ggt − mlp" in r.stdout


def test_inside_the_noise_is_no_win(tmp_path):
    ev = tmp_path / "evals"
    ev.mkdir()
    for seed, shift in enumerate((0.0, 0.04, -0.04)):  # a seed std of 4 points; the other agent 1 point behind
        _write(ev, f"ggt-s{seed}-deployed.json", [0.90 + shift] * 3, [0, 0, 0])
        _write(ev, f"transformer-s{seed}-deployed.json", [0.89 + shift] * 3, [1, 1, 1])
    r = _run(ev, tmp_path / "agents.json")
    assert r.returncode == 0, r.stderr
    v = json.loads((tmp_path / "agents.json").read_text())["versus"]["transformer"]
    assert v["enough_seeds"] and not v["coverage_rate"]["ahead_by_more_than_std"] and v["collisions"]["ahead_by_more_than_std"]
    assert v["beats"] is False


@pytest.mark.parametrize("bad", ["seeds", "overrides", "mode", "name"])
def test_unlike_evaluations_are_refused(tmp_path, bad):
    ev = tmp_path / "evals"
    ev.mkdir()
    _write(ev, "ggt-s0-deployed.json", [0.9] * 3, [0] * 3)
    if bad == "seeds":
        _write(ev, "mlp-s0-deployed.json", [0.9] * 3, [0] * 3, seeds=(2000, 2001, 2002))
    elif bad == "overrides":
        _write(ev, "mlp-s0-deployed.json", [0.9] * 3, [0] * 3, overrides=("n_usv=6",))
    elif bad == "mode":
        _write(ev, "mlp-s0-deployed.json", [0.9] * 3, [0] * 3, mode="greedy")
    else:
        _write(ev, "mlp-seed0.json", [0.9] * 3, [0] * 3)
    r = _run(ev, tmp_path / "agents.json")
    assert r.returncode != 0 and not (tmp_path / "agents.json").exists()
    assert {"seeds": "other held-out seeds", "overrides": "overrides than the first", "mode": "not a deployed", "name": "expected a name"}[bad] in r.stderr
