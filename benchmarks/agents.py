"""The agents compared, trained with one recipe: mean ± std over training seeds, from held-out evaluations.

    .venv/bin/python benchmarks/agents.py [--evals benchmarks/results/eval/agents] [--reference ggt] [--out FILE]

Reads one `./fleet eval --deployed --out` JSON per agent and training seed, named `AGENT-sSEED-deployed.json`
(AGENT: `ggt`, `transformer`, `mlp`; every file must hold the same held-out episode seeds, scenario and overrides), and
prints, per agent: coverage and collisions as the mean over training seeds ± the std between the seeds' means
(ddof 1), and the mean ± std over every episode of every seed. Then, for the reference agent against each other
one: the difference of the seed means, the larger of the two seed-to-seed stds, and whether the reference is
ahead by more than that std on coverage (higher) and collisions (lower), which is the issue's test of "beats".
With fewer than 3 seeds for either agent the verdict says so instead. Writes benchmarks/results/agents.json.

The evaluations themselves come from `./fleet eval --bundle NAME@1 --registry R --deployed --anatomy --out O`
on each run's published snapshot (docs/training.md, "Agents compared"); this script only aggregates them.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EVALS = ROOT / "benchmarks" / "results" / "eval" / "agents"
OUT = ROOT / "benchmarks" / "results" / "agents.json"
NAME = re.compile(r"^(?P<agent>[a-z_]+)-s(?P<seed>\d+)-deployed\.json$")
MIN_SEEDS = 3
"""The issue asks for three training seeds per agent before a difference counts."""


def load_evals(folder: Path) -> dict[str, dict[int, dict]]:
    """{agent: {training seed: eval JSON}}; refuses files that do not share the held-out seeds and scenario."""
    out: dict[str, dict[int, dict]] = {}
    ref_seeds, ref_scenario, ref_overrides = None, None, []
    for p in sorted(Path(folder).glob("*.json")):
        m = NAME.match(p.name)
        if m is None:
            raise SystemExit(f"{p}: expected a name AGENT-sSEED-deployed.json")
        ev = json.loads(p.read_text())
        if not str(ev.get("mode", "")).startswith("deployed"):
            raise SystemExit(f"{p}: not a deployed evaluation (mode {ev.get('mode')!r})")
        if ref_seeds is None:
            ref_seeds, ref_scenario, ref_overrides = ev["seeds"], ev.get("scenario"), ev.get("overrides", [])
        elif ev["seeds"] != ref_seeds or ev.get("scenario") != ref_scenario or ev.get("overrides", []) != ref_overrides:
            raise SystemExit(f"{p}: other held-out seeds, scenario or overrides than the first file; compare like with like")
        out.setdefault(m["agent"], {})[int(m["seed"])] = ev
    if not out:
        raise SystemExit(f"no AGENT-sSEED-deployed.json under {folder}")
    return out


def _episodes(ev: dict, key: str) -> np.ndarray:
    return np.array([e[key] for e in ev["episodes"]], dtype=float)


def summarise(runs: dict[int, dict]) -> dict:
    """One agent: per-seed means, their mean and std (ddof 1; 0 with one seed), and the pooled episodes' mean ± std."""
    row: dict = {"seeds": sorted(runs), "per_seed": {}}
    for key in ("coverage_rate", "collisions"):
        means = np.array([_episodes(runs[s], key).mean() for s in sorted(runs)])
        pooled = np.concatenate([_episodes(runs[s], key) for s in sorted(runs)])
        row[key] = {
            "seed_mean": float(means.mean()), "seed_std": float(means.std(ddof=1)) if len(means) > 1 else 0.0,
            "episode_mean": float(pooled.mean()), "episode_std": float(pooled.std()), "episodes": int(len(pooled)),
        }
        for s, m in zip(sorted(runs), means):
            row["per_seed"].setdefault(str(s), {})[key] = float(m)
    reached = [e.get("reached_90") for s in sorted(runs) for e in runs[s]["episodes"] if "reached_90" in e]
    if reached:
        row["reached_90_share"] = float(np.mean(reached))
    return row


def verdict(ref: dict, other: dict) -> dict:
    """The reference agent against another: ahead by more than the larger seed-to-seed std, on both metrics?"""
    out: dict = {}
    for key, sign in (("coverage_rate", 1.0), ("collisions", -1.0)):
        diff = ref[key]["seed_mean"] - other[key]["seed_mean"]
        spread = max(ref[key]["seed_std"], other[key]["seed_std"])
        out[key] = {"difference": diff, "larger_seed_std": spread, "ahead_by_more_than_std": bool(sign * diff > spread)}
    enough = min(len(ref["seeds"]), len(other["seeds"])) >= MIN_SEEDS
    out["enough_seeds"] = enough
    out["beats"] = bool(enough and out["coverage_rate"]["ahead_by_more_than_std"] and out["collisions"]["ahead_by_more_than_std"])
    return out


def table(rows: dict[str, dict], verdicts: dict[str, dict], reference: str) -> str:
    lines = [f"{'agent':<12}{'seeds':<10}{'coverage, seeds':>22}{'collisions, seeds':>20}{'coverage, episodes':>22}{'collisions, episodes':>22}"]
    for agent, r in rows.items():
        c, k = r["coverage_rate"], r["collisions"]
        lines.append(f"{agent:<12}{','.join(map(str, r['seeds'])):<10}{c['seed_mean']:>14.1%} ± {c['seed_std']:>5.1%}"
                     f"{k['seed_mean']:>13.2f} ± {k['seed_std']:>4.2f}{c['episode_mean']:>14.1%} ± {c['episode_std']:>5.1%}"
                     f"{k['episode_mean']:>14.2f} ± {k['episode_std']:>4.2f}")  # fmt: skip
    for other, v in verdicts.items():
        c, k = v["coverage_rate"], v["collisions"]
        word = "beats" if v["beats"] else ("does not beat" if v["enough_seeds"] else f"needs {MIN_SEEDS} seeds each to judge")
        lines.append(f"{reference} − {other}: coverage {100 * c['difference']:+.1f} points (larger seed std {100 * c['larger_seed_std']:.1f}), "
                     f"collisions {k['difference']:+.2f} (larger seed std {k['larger_seed_std']:.2f}): {word}")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--evals", type=Path, default=EVALS)
    ap.add_argument("--reference", default="ggt")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    runs = load_evals(args.evals)
    if args.reference not in runs:
        ap.error(f"no evaluations of {args.reference!r} under {args.evals} (have {sorted(runs)})")
    rows = {a: summarise(runs[a]) for a in sorted(runs, key=lambda a: (a != args.reference, a))}
    verdicts = {a: verdict(rows[args.reference], rows[a]) for a in rows if a != args.reference}
    first = next(iter(next(iter(runs.values())).values()))
    result = {
        "scenario": first.get("scenario"), "overrides": first.get("overrides", []), "held_out_seeds": first["seeds"], "mode": first.get("mode"),
        "reference": args.reference,
        "min_seeds": MIN_SEEDS, "agents": rows, "versus": verdicts,
        "files": sorted(str(p.resolve().relative_to(ROOT)) if p.resolve().is_relative_to(ROOT) else str(p) for p in Path(args.evals).glob("*.json")),
    }
    print(table(rows, verdicts, args.reference))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
