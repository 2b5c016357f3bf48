"""Real-time fleet under CPU load: does any vessel miss its decisions for an episode? (issue 14)

    .venv/bin/python benchmarks/realtime_load.py [--runs 20] [--episodes 2] [--burners 2]

Each run is a real `./fleet up --scenario simple --mode realtime --episodes N --no-shore --priority P`
(4 vessels, the shipped bundle) with `--burners` CPU-bound processes spinning beside it for
the whole run (one per core by default). Per run, episode and vessel, from the recording's
`sim/applied` records: the share of ticks whose action was that vessel's policy's own decision
on time (`source == "policy"`), against the same share of the load-free baseline run measured
first in the same invocation. Target: no (run, episode, vessel) with more than 5 % of its
decisions missed. Prints a table and writes benchmarks/results/realtime_load.json.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.e2e import read_recording  # noqa: E402
from tests.net import free_tcp_port  # noqa: E402

TARGET_MISSED = 0.05


def _burn(stop_at: float) -> None:
    x = 0
    while time.time() < stop_at:
        x = (x * 1103515245 + 12345) % 2**31


def one_run(run: str, out: Path, episodes: int, burners: int, timeout_s: float, priority: str = "auto") -> dict:
    rec = out / f"{run}.mcap"
    cmd = [
        sys.executable, "-m", "services.fleet", "up", "--run", run, "--scenario", "simple", "--mode", "realtime",
        "--episodes", str(episodes), "--no-shore", "--router-port", str(free_tcp_port()), "--map-port", "-1", "--api-port", "-1",
        "--record", str(rec), "--priority", priority,
    ]  # fmt: skip
    procs = [mp.Process(target=_burn, args=(time.time() + timeout_s,), daemon=True) for _ in range(burners)]
    for p in procs:
        p.start()
    t0 = time.monotonic()
    try:
        with open(out / f"{run}.log", "w") as log:
            rc = subprocess.run(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, timeout=timeout_s).returncode
    finally:
        for p in procs:
            p.terminate()
            p.join()
    wall = time.monotonic() - t0
    applied = [m for _, m in read_recording(rec).get("sim/applied", [])] if rec.exists() else []
    rows = []
    for ep in sorted({a["episode"] for a in applied}):
        src = np.array([a["source"] for a in applied if a["episode"] == ep])
        for i in range(src.shape[1] if src.size else 0):
            rows.append({"episode": int(ep), "usv": i, "ticks": int(len(src)), "missed": float((src[:, i] != "policy").mean())})
    raised = "real-time path at nice" in (out / f"{run}.log").read_text(errors="replace")
    return {"run": run, "exit_code": rc, "wall_s": round(wall, 1), "burners": burners, "episodes": rows, "load_1m": os.getloadavg()[0],
            "priority": priority, "priority_raised": raised}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--burners", type=int, default=os.cpu_count() or 2, help="CPU-bound processes beside each run")
    ap.add_argument("--timeout-s", type=float, default=600.0)
    ap.add_argument("--priority", default="auto", choices=("auto", "off"), help="fleet up --priority (auto: the real-time path at nice -10 when permitted)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "realtime_load.json"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="rt-load-") as tmp:
        out = Path(tmp)
        baseline = one_run("rtbase", out, args.episodes, 0, args.timeout_s, args.priority)
        runs = []
        for k in range(args.runs):
            r = one_run(f"rtload{k}", out, args.episodes, args.burners, args.timeout_s, args.priority)
            runs.append(r)
            worst = max((e["missed"] for e in r["episodes"]), default=float("nan"))
            print(f"run {k:2d}: exit {r['exit_code']}, {len(r['episodes'])} vessel-episodes, worst missed {worst:.1%}, load {r['load_1m']:.1f}, "
                  f"priority raised {r['priority_raised']}", flush=True)  # fmt: skip
    cells = [e for r in runs for e in r["episodes"]]
    worst = max((e["missed"] for e in cells), default=float("nan"))
    over = [dict(run=r["run"], **e) for r in runs for e in r["episodes"] if e["missed"] > TARGET_MISSED]
    expected = args.runs * args.episodes * 4
    result = {
        "runs": args.runs, "episodes_per_run": args.episodes, "burners": args.burners, "priority": args.priority,
        "priority_raised_all": all(r["priority_raised"] for r in runs),
        "load_1m_per_run": [round(r["load_1m"], 1) for r in runs],
        "baseline_worst_missed": max((e["missed"] for e in baseline["episodes"]), default=float("nan")),
        "vessel_episodes": len(cells), "vessel_episodes_expected": expected,
        "worst_missed": worst, "mean_missed": float(np.mean([e["missed"] for e in cells])) if cells else float("nan"),
        "over_target": over, "target_missed": TARGET_MISSED,
        "met": bool(cells) and len(cells) == expected and not over and all(r["exit_code"] == 0 for r in runs),
        "per_run": runs, "baseline": baseline,
    }  # fmt: skip
    print(f"\n{'':28}{'measured':>12}{'target':>10}")
    print(f"{'worst vessel-episode missed':28}{worst:>12.1%}{'≤ 5 %':>10}")
    print(f"{'mean missed':28}{result['mean_missed']:>12.2%}")
    print(f"{'baseline (no load), worst':28}{result['baseline_worst_missed']:>12.1%}")
    print(f"{'vessel-episodes':28}{len(cells):>12d}{expected:>10d}")
    print(f"priority {args.priority} (raised in every run: {result['priority_raised_all']}); 1-min load per run {result['load_1m_per_run']}")
    print(f"target {'met' if result['met'] else 'NOT met'}")
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
