"""Does the recipe want more env steps? Held-out coverage of snapshots from runs of different budgets (issue 13).

    .venv/bin/python benchmarks/budget.py [--evals benchmarks/results/eval/budget] [--runs benchmarks/results/training_runs]
        [--curve NAME=CSV ...] [--figure docs/figures/budget-complex.png] [--out benchmarks/results/budget.json]

Reads one `./fleet eval --deployed --out` JSON per snapshot, named `bBUDGET-atSTEPS-deployed.json` (BUDGET: the run's
`--budget-steps`; STEPS: the env steps the snapshot had learned from; every file must hold the same held-out episode
seeds, scenario and overrides). Per snapshot: coverage and collisions over the episodes, and the paired difference
(same seeds) from the snapshot with the highest coverage, ± its standard error. The compute-optimal budget is the
fewest env steps whose snapshot is within two standard errors of the best on coverage; "more steps pay" when the
snapshot with the most steps is ahead of that one by more than two standard errors. The runs' training curves
(`--curve NAME=CSV`, the runs' `metrics.csv` copied into `benchmarks/results/training_runs/`) add the validation
coverage at each selection, the demonstrator agreement per 12,800 env steps and the run's wall time.
Writes benchmarks/results/budget.json and, with --figure, a plot.

The snapshots come from `./fleet train ... --budget-steps B` (docs/training.md, "How many env steps"): each run's
published best-validation snapshot (`NAME@1` in its registry) and its final network (`python -m
services.mixer_trainer.snapshots final RUN --registry R`), each evaluated with `./fleet eval --bundle NAME@1 --registry R
--deployed --anatomy --out O`. This script only aggregates them.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EVALS = ROOT / "benchmarks" / "results" / "eval" / "budget"
RUNS = ROOT / "benchmarks" / "results" / "training_runs"
OUT = ROOT / "benchmarks" / "results" / "budget.json"
NAME = re.compile(r"^b(?P<budget>\d+)-at(?P<steps>\d+)-deployed\.json$")
DEFAULT_CURVES = ("72000=s12-L1.csv", "144000=s14-B144.csv")
"""The seed-0 runs of recipe L1 at 72 k and 144 k env steps."""
SE_MULTIPLE = 2.0
"""A difference counts when it exceeds this many paired standard errors."""
WINDOW = 12_800
"""Demonstrator agreement is averaged over windows of this many env steps (the selection interval)."""


def load_evals(folder: Path) -> list[dict]:
    """[{budget, steps, eval}] sorted by steps; refuses files that do not share the held-out seeds, scenario, overrides."""
    rows, ref = [], None
    for p in sorted(Path(folder).glob("*.json")):
        m = NAME.match(p.name)
        if not m:
            raise SystemExit(f"budget: {p.name} is not named bBUDGET-atSTEPS-deployed.json")
        ev = json.loads(p.read_text())
        if not str(ev.get("mode", "")).startswith("deployed"):
            raise SystemExit(f"budget: {p.name} is a {ev.get('mode')!r} evaluation; the comparison is of deployed fleets")
        key = (tuple(ev["seeds"]), ev.get("scenario", "complex"), tuple(ev.get("overrides", [])))
        if ref is None:
            ref = key
        elif key != ref:
            raise SystemExit(f"budget: {p.name} differs from the others in held-out seeds, scenario or overrides ({key} vs {ref})")
        budget, steps = int(m["budget"]), int(m["steps"])
        if steps > budget:
            raise SystemExit(f"budget: {p.name} names a snapshot after its run's budget")
        rows.append({"budget": budget, "steps": steps, "eval": ev, "file": p.name})
    if len(rows) < 2:
        raise SystemExit(f"budget: need at least two snapshots in {folder}, found {len(rows)}")
    return sorted(rows, key=lambda r: (r["steps"], r["budget"]))


def per_episode(ev: dict, key: str) -> np.ndarray:
    return np.array([e[key] for e in sorted(ev["episodes"], key=lambda e: e["seed"])], dtype=float)


def paired(a: np.ndarray, b: np.ndarray) -> dict:
    """a − b over the same episodes: mean and standard error."""
    d = a - b
    return {"mean": float(d.mean()), "se": float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else float("nan")}


def read_curve(path: Path) -> dict:
    """Validation selections, demonstrator agreement per window, wall time of one run's metrics.csv."""
    sel: dict[int, dict] = {}
    agree: dict[int, list[float]] = {}
    wall = 0.0
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            step, name, value = int(r["env_step"]), r["name"], float(r["value"])
            wall = max(wall, float(r["wall_s"]))
            if name in ("select/coverage", "select/collisions"):
                sel.setdefault(step, {"wall_s": float(r["wall_s"])})[name.split("/")[1]] = value
            elif name == "charts/demo_agreement":
                agree.setdefault(step // WINDOW, []).append((step, value))
    return {
        "validation": [{"env_steps": s, **v} for s, v in sorted(sel.items())],
        "demo_agreement": [
            {"env_steps_from": k * WINDOW, "env_steps_to": (k + 1) * WINDOW, "mean": float(np.mean([a for _, a in v])), "at_env_steps": float(np.mean([t for t, _ in v]))}
            for k, v in sorted(agree.items())
        ],
        "wall_s": wall,
    }


def analyse(rows: list[dict]) -> dict:
    cov = {i: per_episode(r["eval"], "coverage_rate") for i, r in enumerate(rows)}
    col = {i: per_episode(r["eval"], "collisions") for i, r in enumerate(rows)}
    best = max(cov, key=lambda i: cov[i].mean())
    table = []
    for i, r in enumerate(rows):
        d = paired(cov[i], cov[best])
        table.append({
            "budget": r["budget"], "steps": r["steps"], "file": r["file"], "policy": r["eval"]["policy"],
            "coverage_mean": float(cov[i].mean()), "coverage_std": float(cov[i].std()), "collisions_mean": float(col[i].mean()),
            "reached_90": float(np.mean(per_episode(r["eval"], "reached_90"))),
            "coverage_vs_best": d, "collisions_vs_best": paired(col[i], col[best]),
            "level_with_best": bool(i == best or d["mean"] >= -SE_MULTIPLE * d["se"]),
        })  # fmt: skip
    optimal = min((t for t in table if t["level_with_best"]), key=lambda t: t["steps"])
    o = table.index(optimal)
    last = max(range(len(rows)), key=lambda i: rows[i]["steps"])
    gain = paired(cov[last], cov[o])
    more_pays = bool(last != o and gain["mean"] > SE_MULTIPLE * gain["se"])
    return {
        "snapshots": table, "best_steps": rows[best]["steps"], "compute_optimal_steps": optimal["steps"], "compute_optimal_budget": optimal["budget"],
        "most_steps": rows[last]["steps"], "most_vs_optimal_coverage": gain, "more_steps_pay": more_pays,
        "measured_to_multiple": rows[last]["steps"] / optimal["steps"],
    }  # fmt: skip


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ag) = plt.subplots(1, 2, figsize=(11, 4))
    for name, c in result["curves"].items():
        v = c["validation"]
        ax.plot([r["env_steps"] / 1e3 for r in v], [100 * r["coverage"] for r in v], "o-", alpha=0.6, label=f"validation, {int(name) // 1000} k run (2 episodes)")
        a = c["demo_agreement"]
        ag.plot([r["at_env_steps"] / 1e3 for r in a], [r["mean"] for r in a], "o-", label=f"{int(name) // 1000} k run (mean of each {WINDOW // 100 / 10:g} k window)")
    s = result["snapshots"]
    ax.errorbar([t["steps"] / 1e3 for t in s], [100 * t["coverage_mean"] for t in s], yerr=[100 * t["coverage_std"] / math.sqrt(len(result["held_out_seeds"])) for t in s],
                fmt="ks", capsize=3, label=f"held out, deployed ({len(result['held_out_seeds'])} episodes, ± se)")  # fmt: skip
    ax.axvline(result["compute_optimal_steps"] / 1e3, color="grey", ls=":", label="compute-optimal (measured)")
    ax.set_xlabel("env steps learned from (k)")
    ax.set_ylabel("coverage (%)")
    ax.set_title("Coverage against env steps, complex, GGT-QMIX, recipe L1, seed 0")
    ax.legend(fontsize=7)
    ag.set_xlabel("env steps (k)")
    ag.set_ylabel("greedy action = planner's label")
    ag.set_title("Demonstrator agreement during training")
    ag.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--evals", type=Path, default=EVALS)
    ap.add_argument("--runs", type=Path, default=RUNS)
    ap.add_argument("--curve", action="append", default=None, help="BUDGET=CSV (relative to --runs); default: the seed-0 L1 runs")
    ap.add_argument("--figure", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    rows = load_evals(args.evals)
    result = {"scenario": rows[0]["eval"].get("scenario", "complex"), "held_out_seeds": rows[0]["eval"]["seeds"], "se_multiple": SE_MULTIPLE, **analyse(rows)}
    curves = {}
    for spec in args.curve or DEFAULT_CURVES:
        budget, sep, name = spec.partition("=")
        if not sep or not budget.isdigit():
            raise SystemExit(f"budget: --curve wants BUDGET=CSV, got {spec!r}")
        p = args.runs / name
        if not p.exists():
            raise SystemExit(f"budget: no training curve {p}")
        curves[budget] = {"csv": name, **read_curve(p)}
    result["curves"] = curves
    at = [v["wall_s"] for v in curves.get(str(result["compute_optimal_budget"]), {}).get("validation", []) if v["env_steps"] == result["compute_optimal_steps"]]
    result["compute_optimal_wall_s"] = at[0] if at else None  # when that snapshot's run had made it (its validation there)
    print("| snapshot (run budget → env steps) | coverage | collisions | 90 % reached | coverage − best (paired ± se) | level with best |")
    print("|---|---|---|---|---|---|")
    for t in result["snapshots"]:
        d = t["coverage_vs_best"]
        print(f"| {t['budget'] // 1000} k → {t['steps'] / 1000:.1f} k | {t['coverage_mean']:.1%} ± {t['coverage_std']:.1%} | {t['collisions_mean']:.2f} | "
              f"{t['reached_90']:.0%} | {100 * d['mean']:+.1f} ± {100 * d['se']:.1f} | {'yes' if t['level_with_best'] else 'no'} |")  # fmt: skip
    for b, c in curves.items():
        print(f"{int(b) // 1000} k run: {c['wall_s'] / 60:.0f} min; validation " + ", ".join(f"{v['env_steps'] / 1e3:.1f} k {v['coverage']:.1%}" for v in c["validation"]))
    g = result["most_vs_optimal_coverage"]
    print(f"compute-optimal: {result['compute_optimal_steps']:,} env steps; the most measured ({result['most_steps']:,}, {result['measured_to_multiple']:.1f}×) "
          f"against it: {100 * g['mean']:+.1f} ± {100 * g['se']:.1f} points: more steps {'pay' if result['more_steps_pay'] else 'do not pay'}"
          + (f"; its run had made it after {result['compute_optimal_wall_s'] / 60:.0f} min" if result["compute_optimal_wall_s"] else ""))  # fmt: skip
    if args.figure:
        plot(result, args.figure)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
