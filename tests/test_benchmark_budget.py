"""`benchmarks/budget.py`: paired differences from the best snapshot, the compute-optimal budget, and its refusals."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "budget.py"
SEEDS = tuple(range(1000, 1006))


def _write(folder: Path, name: str, coverage: list[float], collisions=None, seeds=SEEDS, mode="deployed (Decider: failsafe + shield)", overrides=()):
    collisions = collisions or [0] * len(coverage)
    eps = [{"seed": s, "coverage_rate": c, "collisions": k, "reached_90": float(c >= 0.9)} for s, c, k in zip(seeds, coverage, collisions)]
    ev = {"policy": "x@1", "mode": mode, "scenario": "complex", "overrides": list(overrides), "seeds": list(seeds), "episodes": eps}
    (folder / name).write_text(json.dumps(ev))


def _curve(path: Path) -> None:
    rows = ["env_step,wall_s,name,value", "12800,60,charts/demo_agreement,0.4", "25600,120,charts/demo_agreement,0.5",
            "38400,300,select/coverage,0.9", "38400,300,select/collisions,1", "72000,600,select/coverage,0.91", "72000,600,select/collisions,0"]  # fmt: skip
    path.write_text("\n".join(rows) + "\n")


def _run(tmp: Path, *extra: str) -> subprocess.CompletedProcess:
    runs = tmp / "runs"
    runs.mkdir(exist_ok=True)
    _curve(runs / "a.csv")
    cmd = [sys.executable, str(SCRIPT), "--evals", str(tmp / "evals"), "--runs", str(runs), "--curve", "72000=a.csv", "--out", str(tmp / "budget.json"), *extra]
    return subprocess.run(cmd, capture_output=True, text=True)


def test_the_fewest_steps_level_with_the_best_is_compute_optimal(tmp_path):
    ev = tmp_path / "evals"
    ev.mkdir()
    base = [0.90, 0.91, 0.89, 0.92, 0.90, 0.91]
    _write(ev, "b72000-at25600-deployed.json", [c - 0.05 for c in base])  # clearly behind
    _write(ev, "b72000-at51200-deployed.json", base)
    _write(ev, "b144000-at144000-deployed.json", [c + d for c, d in zip(base, (0.01, -0.01, 0.02, -0.02, 0.0, 0.01))])  # noise around it
    r = _run(tmp_path, "--figure", str(tmp_path / "fig.png"))
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "budget.json").read_text())
    assert res["compute_optimal_steps"] == 51200 and res["most_steps"] == 144000 and res["more_steps_pay"] is False
    level = {t["steps"]: t["level_with_best"] for t in res["snapshots"]}
    assert level == {25600: False, 51200: True, 144000: True}
    assert res["curves"]["72000"]["validation"][1] == {"env_steps": 72000, "wall_s": 600.0, "coverage": 0.91, "collisions": 0.0}
    assert res["compute_optimal_wall_s"] is None  # the 72 k curve has no selection at 51.2 k
    assert res["curves"]["72000"]["demo_agreement"][0]["mean"] == pytest.approx(0.4) and res["curves"]["72000"]["wall_s"] == 600
    assert (tmp_path / "fig.png").stat().st_size > 0 and "do not pay" in r.stdout


def test_more_steps_pay_when_the_longest_run_is_clearly_ahead(tmp_path):
    ev = tmp_path / "evals"
    ev.mkdir()
    base = [0.90, 0.91, 0.89, 0.92, 0.90, 0.91]
    _write(ev, "b72000-at51200-deployed.json", base)
    _write(ev, "b144000-at144000-deployed.json", [c + 0.03 + 0.002 * i for i, c in enumerate(base)])
    r = _run(tmp_path)
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "budget.json").read_text())
    assert res["compute_optimal_steps"] == 144000 and res["best_steps"] == 144000


@pytest.mark.parametrize("bad", ["seeds", "overrides", "mode", "name", "after_budget", "one"])
def test_unlike_or_misnamed_evaluations_are_refused(tmp_path, bad):
    ev = tmp_path / "evals"
    ev.mkdir()
    _write(ev, "b72000-at51200-deployed.json", [0.9] * 6)
    if bad == "seeds":
        _write(ev, "b144000-at144000-deployed.json", [0.9] * 6, seeds=tuple(range(2000, 2006)))
    elif bad == "overrides":
        _write(ev, "b144000-at144000-deployed.json", [0.9] * 6, overrides=["n_usv=6"])
    elif bad == "mode":
        _write(ev, "b144000-at144000-deployed.json", [0.9] * 6, mode="greedy")
    elif bad == "name":
        _write(ev, "L1-final.json", [0.9] * 6)
    elif bad == "after_budget":
        _write(ev, "b72000-at144000-deployed.json", [0.9] * 6)
    r = _run(tmp_path)
    assert r.returncode != 0 and "budget:" in r.stderr
    assert not (tmp_path / "budget.json").exists()
