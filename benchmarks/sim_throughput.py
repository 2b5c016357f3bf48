"""Agent-steps per second of the batched sim core on one thread (complex scenario).

    python benchmarks/sim_throughput.py [--quick]

For B = 1, 16, 64 worlds: with all sensors (step + every vessel's nav, camera, sonar and
radar messages built, as a consumer pays) and with sensors off. The baseline is B = 1 in the
same run: the speed-up column is what batching buys. Targets (issue 2): >= 5,000
agent-steps/s at B=64 with sensors, >= 100,000 with sensors off.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from services.sim.config import make_config  # noqa: E402
from services.sim.core import BatchedSim  # noqa: E402

TARGETS = {True: 5_000.0, False: 100_000.0}
RESULTS = Path(__file__).parent / "results" / "sim_throughput.json"


def measure(batch: int, sensors: bool, steps: int, repeats: int = 3) -> tuple[float, float]:
    """Best of `repeats` runs of `steps` steps: agent-steps per CPU second and per wall second.

    CPU time of this process is the headline: on a shared machine wall time also counts the
    time other processes hold the core.
    """
    cfg = make_config("complex")
    sim = BatchedSim(cfg, batch=batch, seed=0, sensors=sensors)
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 9, size=(steps, batch, cfg.n_usv))
    for a in actions[: max(2, steps // 10)]:  # warm up
        sim.step(a)
    best_cpu = best_wall = 0.0
    for _ in range(repeats):
        sim.reset()
        c0, t0 = time.process_time(), time.perf_counter()
        for a in actions:
            sim.step(a)
            if sensors:
                for b in range(batch):
                    sim.sensor_messages_batch(b)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        n = steps * batch * cfg.n_usv
        best_cpu, best_wall = max(best_cpu, n / cpu), max(best_wall, n / wall)
    return best_cpu, best_wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps (a smoke run, noisier)")
    args = ap.parse_args()
    steps = {1: 200, 16: 60, 64: 30} if not args.quick else {1: 30, 16: 10, 64: 6}
    rows = []
    for sensors in (True, False):
        base = None
        for batch in (1, 16, 64):
            rate, wall = measure(batch, sensors, steps[batch] * (1 if sensors else 4))
            base = base or rate
            rows.append({
                "batch": batch, "sensors": sensors, "agent_steps_per_cpu_s": rate, "agent_steps_per_wall_s": wall,
                "speedup_vs_b1": rate / base,
            })
    print(f"{'B':>4} {'sensors':>8} {'agent-steps/s':>14} {'(wall)':>10} {'vs B=1':>8} {'target':>10}")
    for r in rows:
        target = TARGETS[r["sensors"]] if r["batch"] == 64 else None
        mark = "" if target is None else (f"{target:>9,.0f}" + (" ok" if r["agent_steps_per_cpu_s"] >= target else " MISSED"))
        print(
            f"{r['batch']:>4} {'on' if r['sensors'] else 'off':>8} {r['agent_steps_per_cpu_s']:>14,.0f} "
            f"{r['agent_steps_per_wall_s']:>10,.0f} {r['speedup_vs_b1']:>7.1f}x {mark}"
        )
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (CPU-time figures are the headline)")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({
        "benchmark": "sim_throughput", "scenario": "complex", "threads": 1, "quick": args.quick,
        "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "load_average": os.getloadavg()[0],
        "rate_basis": "agent-steps per CPU second of this process (wall-clock figure alongside)",
        "baseline": "B=1 in the same run", "targets_at_b64": {"sensors_on": TARGETS[True], "sensors_off": TARGETS[False]},
        "rows": rows,
    }, indent=2))
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
