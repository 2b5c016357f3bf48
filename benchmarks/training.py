"""Training throughput and time-to-coverage (issue 5): collection, learner, shard reading, a short run.

    .venv/bin/python benchmarks/training.py [--quick] [--wall-budget-s 600] [--encoders PATH]

Measured, each against a baseline from the same run:
1. collection agent-steps/s of the batched collector (sim + perception + GGT, ε-greedy)
   per scenario and number of worlds, against the bare simulator stepping random actions;
2. learner updates/s per agent variant (batch 32, 4 and 8 agents), against the mlp agent;
3. transitions/s read from the shards just written, against `protocol.codec.decode` of the
   same frames from memory (the reader's floor);
4. a simple-scenario GGT-QMIX run under a fixed wall budget: wall time at which the
   moving mean (5 episodes) of training-episode coverage first reaches 80 % and 90 %, or
   the best coverage reached within the budget; against the boustrophedon baseline's
   coverage on the same scenario;
5. the fast lane (`task.lane=fast`: sensors off, the perception-error model, GGT acting) in
   complex env-steps per CPU-second and per wall-second, against today's collector (complex,
   E = 4) in the same run, with where its CPU time goes (`--only-collection`: just this, ~2 min).
Prints a table and writes benchmarks/results/training.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol.codec import decode, encode  # noqa: E402
from protocol.messages import TransitionRecord  # noqa: E402
from services.mixer_trainer.collector import Collector  # noqa: E402
from services.mixer_trainer.config import AlgorithmConfig, TrainConfig  # noqa: E402
from services.mixer_trainer.learner import Learner  # noqa: E402
from services.mixer_trainer.replay import ReplayBuffer  # noqa: E402
from services.mixer_trainer.shards import read_shards  # noqa: E402
from services.mixer_trainer.transitions import ShardReport, TransitionShape  # noqa: E402
from services.policy.model import AgentConfig, build_agent  # noqa: E402
from services.sim.config import make_config  # noqa: E402
from services.sim.core import BatchedSim  # noqa: E402


def load_encoders(path: str | None):
    from services.perception.encoders import EncoderBundleError, load_encoder_bundle, random_bundle

    try:
        return load_encoder_bundle(path), "shipped"
    except EncoderBundleError:
        return random_bundle(0), "random (no shipped encoder bundle found; same architecture and cost)"


def bench_collection(scenario: str, n_envs: int, steps: int, encoders, agent_overrides: dict, shard_dir: Path) -> dict:
    cfg = make_config(scenario)
    col = Collector(cfg, n_envs, encoders, shard_dir=shard_dir, shard_records=10_000)
    agent = build_agent("ggt", AgentConfig(feature_dims=dict(col.feature_spec.dims), **agent_overrides)).eval()
    rng = np.random.default_rng(0)
    col.begin(0)
    col.step(agent, 1.0, rng)  # warm-up (lazy encoder runtime, allocations)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        col.step(agent, 0.5, rng)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    col.close()
    sim = BatchedSim(cfg, batch=n_envs, seed=0, sensors=False)
    t1 = time.perf_counter()
    for _ in range(steps):
        sim.step(rng.integers(0, 9, (n_envs, cfg.n_usv)))
    dt_sim = time.perf_counter() - t1
    agent_steps = steps * n_envs * cfg.n_usv
    return {
        "scenario": scenario,
        "n_envs": n_envs,
        "n_usv": cfg.n_usv,
        "agent_steps_per_s": agent_steps / dt,
        "env_steps_per_s": steps * n_envs / dt,
        "env_steps_per_cpu_s": steps * n_envs / cpu,
        "baseline_bare_sim_agent_steps_per_s": agent_steps / dt_sim,
    }


class _Timers:
    """CPU seconds spent inside a few named callables (wrapped in place), for the fast lane's profile."""

    def __init__(self) -> None:
        self.cpu: dict[str, float] = {}

    def wrap(self, obj, attr: str, name: str) -> None:
        fn = getattr(obj, attr)

        def timed(*a, **k):
            c = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                self.cpu[name] = self.cpu.get(name, 0.0) + time.process_time() - c

        setattr(obj, attr, timed)


def bench_fast_collection(scenario: str, n_envs: int, steps: int, encoders, agent_overrides: dict, error_model, shard_dir: Path | None) -> dict:
    """The fast lane (`task.lane=fast`): BatchedSim(sensors=False) + the error model + GGT acting (state slice, trimmed tokens)."""
    from services.mixer_trainer.fast_collector import FastCollector

    cfg = make_config(scenario)
    col = FastCollector(cfg, n_envs, encoders, error_model, shard_dir=shard_dir, shard_records=10_000, trim_tokens=True)
    agent = build_agent("ggt", AgentConfig(feature_dims=dict(col.feature_spec.dims), **{**agent_overrides, "modalities": ("state",)})).eval()
    rng = np.random.default_rng(0)
    col.begin(0)
    for _ in range(2):
        col.step(agent, 1.0, rng)  # warm-up
    timers = _Timers()
    timers.wrap(col.perception, "step", "error model (frames + state encoder)")
    timers.wrap(col, "_q_values", "agent (GGT, trimmed tokens)")
    timers.wrap(col.sim, "step", "sim step")
    timers.wrap(col.sim, "global_state", "global state")
    timers.wrap(col, "_write_shards", "shards (encode + write)")
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        out = col.step(agent, 0.5, rng)
        if out.all_done:
            col.begin(1)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    col.close()
    profile = {k: round(v / cpu, 3) for k, v in sorted(timers.cpu.items(), key=lambda kv: -kv[1])}
    profile["rest (step columns, ε-greedy, episode bookkeeping)"] = round(1 - sum(profile.values()), 3)
    return {
        "scenario": scenario, "n_envs": n_envs, "n_usv": cfg.n_usv, "lane": "fast", "shards": shard_dir is not None,
        "env_steps_per_cpu_s": steps * n_envs / cpu, "env_steps_per_s": steps * n_envs / dt,
        "agent_steps_per_s": steps * n_envs * cfg.n_usv / dt, "cpu_share": profile,
    }


def bench_lanes(encoders, agent_overrides: dict, real_steps: int, fast_steps: int, tmp: Path) -> dict:
    """Today's collector (complex, E = 4, sensors + perception) and the fast lane, measured in the same run."""
    from services.perception.error_model import load_error_model

    model = load_error_model("complex")
    load = os.getloadavg()
    real = bench_collection("complex", 4, real_steps, encoders, agent_overrides, tmp / "shards-real")
    fast = [bench_fast_collection("complex", e, fast_steps, encoders, agent_overrides, model, None) for e in (16, 64)]
    fast.append(bench_fast_collection("complex", 64, fast_steps, encoders, agent_overrides, model, tmp / "shards-fast"))
    best = max(f["env_steps_per_cpu_s"] for f in fast)
    return {
        "baseline_real_lane": real, "fast_lane": fast, "speedup_cpu": best / real["env_steps_per_cpu_s"],
        "load_average_1_5_15": [round(x, 2) for x in (*load, *os.getloadavg())],
        "error_model": model.source.get("calibrated_utc", "?"),
    }


def bench_learner(agent: str, n_agents: int, updates: int, agent_overrides: dict, feature_dims: dict, state_dim: int) -> dict:
    shape = TransitionShape(n_agents=n_agents, feature_dim=sum(feature_dims.values()), state_dim=state_dim)
    buf = ReplayBuffer(shape, 512)
    rng = np.random.default_rng(0)
    batch = {}
    for name, (s, dtype) in shape.columns().items():
        batch[name] = rng.random((512, *s)) > 0.3 if dtype == np.bool_ else rng.normal(size=(512, *s)).astype(dtype)
    for k in ("kinematics", "next_kinematics"):
        batch[k][..., 5] = rng.integers(0, 4, batch[k].shape[:-1])
    batch["actions"] = rng.integers(0, 9, (512, n_agents)).astype(np.uint8)
    batch["discount"][:] = 0.97
    buf.add(batch)
    alg = AlgorithmConfig()
    learner = Learner(alg, agent, AgentConfig(feature_dims=feature_dims, **(agent_overrides if agent != "mlp" else {})), n_agents, state_dim)
    idx, cols, w = buf.sample(alg.batch_size, 0.4, rng)
    learner.update(cols, w)
    t0 = time.perf_counter()
    for _ in range(updates):
        idx, cols, w = buf.sample(alg.batch_size, 0.4, rng)
        out = learner.update(cols, w)
        buf.update_priorities(idx, out["td_abs"])
    dt = time.perf_counter() - t0
    return {"agent": agent, "n_agents": n_agents, "batch_size": alg.batch_size, "updates_per_s": updates / dt, "params": sum(p.numel() for p in learner.agent.parameters())}


def bench_shards(shard_dir: Path) -> dict:
    report = ShardReport()
    t0 = time.perf_counter()
    recs = list(read_shards([shard_dir], report))
    dt = time.perf_counter() - t0
    frames = [encode(r) for r in recs]
    t1 = time.perf_counter()
    for f in frames:
        decode(f, TransitionRecord)
    dt_dec = time.perf_counter() - t1
    size = sum(p.stat().st_size for p in shard_dir.rglob("*.mcap"))
    return {
        "records": len(recs),
        "transitions_per_s": len(recs) / dt,
        "baseline_decode_only_per_s": len(recs) / dt_dec,
        "mb_per_s": size / dt / 1e6,
        "bytes_per_record_on_disk": size / max(1, len(recs)),
    }


def bench_time_to_coverage(wall_budget_s: float, encoders, recipe: list[str], out_dir: Path) -> dict:
    from services.mixer_trainer.evaluation import baseline_actions, run_episodes
    from services.mixer_trainer.trainer import Trainer

    cfg = TrainConfig().with_overrides(recipe + ['task.scenario="simple"', "experiment.budget_steps=60000", "experiment.eval_episodes=0", "task.shards=false", "experiment.checkpoint_every=100000000"])
    trainer = Trainer(cfg, out_dir, encoders=encoders)
    t0 = time.perf_counter()
    trainer.train(stop_when=lambda: time.perf_counter() - t0 >= wall_budget_s)
    curve = [(ep["wall_s"], ep["env_steps"], ep["coverage_rate"]) for ep in trainer.episodes if not ep.get("demo")]  # the planner's episodes do not count
    reached: dict[str, float | None] = {"0.8": None, "0.9": None}
    for k in reached:
        for i in range(4, len(curve)):
            if np.mean([c[2] for c in curve[i - 4 : i + 1]]) >= float(k):
                reached[k] = curve[i][0]
                break
    cov = np.array([c[2] for c in curve])
    sim_cfg = make_config("simple")
    act, reset = baseline_actions("boustrophedon", sim_cfg)
    base = run_episodes(act, sim_cfg, [0, 1], encoders, reset_hook=reset)
    return {
        "wall_budget_s": wall_budget_s,
        "env_steps": trainer.env_steps,
        "updates": trainer.learner.updates,
        "episodes": len(curve),
        "wall_s_to_80pct": reached["0.8"],
        "wall_s_to_90pct": reached["0.9"],
        "best_mean5_coverage": float(max(np.convolve(cov, np.ones(5) / 5, "valid"), default=float(cov.mean()) if len(cov) else 0.0)),
        "last_mean5_coverage": float(cov[-5:].mean()) if len(cov) else 0.0,
        "baseline_boustrophedon_coverage": float(np.mean([r["coverage_rate"] for r in base])),
        "curve": curve,
    }


def time_to_coverage_from_run(run_dir: Path) -> dict:
    """The same 80 % / 90 % wall times, read from a finished run's metrics.csv (wall_s column).

    Episodes of a demonstration phase (the planner acted: env steps ≤ task.demo_steps) do not count;
    the wall time still includes the demo phase and pretraining."""
    cfg = json.loads((run_dir / "config.json").read_text())
    demo_steps = cfg["task"].get("demo_steps", 0) if cfg["task"].get("demo_policy") else 0
    rows = []
    with open(run_dir / "metrics.csv") as f:
        next(f)
        for line in f:
            step, wall, name, value = line.rstrip("\n").split(",")
            if name == "charts/coverage" and int(step) > demo_steps:
                rows.append((float(wall), int(step), float(value)))
    cov = np.array([r[2] for r in rows])
    out = {
        "run": str(run_dir), "scenario": cfg["task"]["scenario"], "agent": cfg["model"]["agent"], "episodes": len(rows),
        "demo_steps": demo_steps, "wall_s_to_80pct": None, "wall_s_to_90pct": None,
    }
    for k, key in ((0.8, "wall_s_to_80pct"), (0.9, "wall_s_to_90pct")):
        for i in range(4, len(cov)):
            if cov[i - 4 : i + 1].mean() >= k:
                out[key], out[key.replace("wall_s", "env_steps")] = rows[i][0], rows[i][1]
                break
    out["best_mean5_coverage"] = float(np.convolve(cov, np.ones(5) / 5, "valid").max()) if len(cov) >= 5 else None
    return out


def print_lanes(lanes: dict) -> None:
    r = lanes["baseline_real_lane"]
    print(f"\n{'collection, complex, GGT acting':<40}{'env-steps/CPU-s':>16}{'env-steps/s':>13}")
    print(f"{'real lane (today), E=' + str(r['n_envs']):<40}{r['env_steps_per_cpu_s']:>16.1f}{r['env_steps_per_s']:>13.1f}")
    for f in lanes["fast_lane"]:
        name = f"fast lane, E={f['n_envs']}" + (", shards" if f["shards"] else "")
        print(f"{name:<40}{f['env_steps_per_cpu_s']:>16.1f}{f['env_steps_per_s']:>13.1f}")
    print(f"speed-up (CPU time): {lanes['speedup_cpu']:.0f}x; load average {lanes['load_average_1_5_15']}")
    print("fast lane CPU share (E=64, no shards): " + ", ".join(f"{k} {v:.0%}" for k, v in lanes["fast_lane"][1]["cpu_share"].items()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="few steps per measurement (smoke)")
    ap.add_argument("--wall-budget-s", type=float, default=600.0, help="wall budget of the simple-scenario training run (0 = skip)")
    ap.add_argument("--encoders", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--from-run", default=None, help="also read time-to-coverage from a finished run folder (e.g. runs/simple-ggt-qmix-s0)")
    ap.add_argument("--recipe", default="dqfd", help="recipe of the simple-scenario time-to-coverage run (services.mixer_trainer.config.RECIPES)")
    ap.add_argument("--only-time-to-coverage", action="store_true", help="run only the time-to-coverage measurement; keep the rest of training.json")
    ap.add_argument("--only-from-run", action="store_true", help="with --from-run: measure nothing else, update that entry of training.json")
    ap.add_argument("--only-collection", action="store_true", help="only today's collector against the fast lane (complex, GGT acting; ~2 min); keep the rest of training.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = ROOT / "benchmarks" / "results" / "training.json"
    if args.only_from_run:
        if not args.from_run:
            ap.error("--only-from-run needs --from-run RUN")
        results = json.loads(out.read_text()) if out.exists() else {}
        entries = [e for e in results.get("time_to_coverage_runs", []) if e["run"] != args.from_run]
        r = time_to_coverage_from_run(Path(args.from_run))
        results["time_to_coverage_runs"] = entries + [r]
        print(f"from {r['run']}: {r['episodes']} learned-policy episodes (after {r['demo_steps']} demo steps); "
              f"80 %: {r['wall_s_to_80pct']} s, 90 %: {r['wall_s_to_90pct']} s (None = not reached); best 5-episode mean {r['best_mean5_coverage']}")
        out.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {out}")
        return 0
    from services.mixer_trainer.config import RECIPES, ModelConfig

    recipe_overrides = ModelConfig().agent_overrides
    encoders, enc_note = load_encoders(args.encoders)
    # simple: 4 worlds × 300 steps a round; the demo phase is 2 rounds and 500 pretraining updates, so it fits the wall budget
    ttc_recipe = RECIPES[args.recipe] + (["task.demo_steps=2400", "algorithm.pretrain_updates=500"] if args.recipe == "dqfd" else [])
    if args.only_collection:
        results = json.loads(out.read_text()) if out.exists() else {}
        tmp = Path(tempfile.mkdtemp(prefix="bench-training-"))
        results["lanes"] = lanes = bench_lanes(encoders, recipe_overrides, 3 if args.quick else 8, 10 if args.quick else 40, tmp)
        shutil.rmtree(tmp, ignore_errors=True)
        print_lanes(lanes)
        out.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {out}")
        return 0
    if args.only_time_to_coverage:
        results = json.loads(out.read_text()) if out.exists() else {}
        tmp = Path(tempfile.mkdtemp(prefix="bench-training-"))
        results["time_to_coverage_simple"] = t = bench_time_to_coverage(args.wall_budget_s, encoders, ttc_recipe, tmp / "run")
        t["recipe"] = args.recipe
        t["overrides"] = ttc_recipe
        shutil.rmtree(tmp, ignore_errors=True)
        print(
            f"simple GGT-QMIX ({args.recipe}), {t['wall_budget_s']:.0f} s wall: {t['env_steps']} env steps, {t['updates']} updates, "
            f"{t['episodes']} learned-policy episodes; 80 %: {t['wall_s_to_80pct']}, 90 %: {t['wall_s_to_90pct']} (s; None = not reached); "
            f"best 5-episode mean {t['best_mean5_coverage']:.3f}; boustrophedon baseline {t['baseline_boustrophedon_coverage']:.3f}"
        )
        out.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {out}")
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="bench-training-"))
    steps = 3 if args.quick else 15
    results: dict = {"machine": {"cpus": os.cpu_count(), "torch_threads": args.threads, "python": platform.python_version()}, "encoders": enc_note}
    results["collection"] = [
        bench_collection(s, e, steps, encoders, recipe_overrides, tmp / f"shards-{s}-{e}")
        for s, e in (("simple", 4), ("complex", 1), ("complex", 2), ("complex", 4))
    ]
    results["shards"] = bench_shards(tmp)
    results["lanes"] = bench_lanes(encoders, recipe_overrides, steps, 10 if args.quick else 40, tmp / "lanes")
    feature_dims = dict(encoders.spec.dims)
    n_up = 3 if args.quick else 10
    state_dims = {n: BatchedSim(make_config(s), 1, 0, False).state_dim for s, n in (("simple", 4), ("complex", 8))}
    results["learner"] = [
        bench_learner(a, n, n_up, recipe_overrides, feature_dims, state_dims[n]) for a in ("mlp", "ggt", "transformer") for n in (4, 8)
    ]
    if args.wall_budget_s > 0:
        results["time_to_coverage_simple"] = bench_time_to_coverage(args.wall_budget_s, encoders, ttc_recipe, tmp / "run")
    if args.from_run:
        results["time_to_coverage_from_run"] = time_to_coverage_from_run(Path(args.from_run))
    shutil.rmtree(tmp, ignore_errors=True)

    print(f"\nencoders: {enc_note}")
    print(f"{'collection':<22}{'agent-steps/s':>15}{'env-steps/s':>13}{'bare sim (baseline)':>22}")
    for r in results["collection"]:
        print(f"{r['scenario'] + ' E=' + str(r['n_envs']):<22}{r['agent_steps_per_s']:>15.1f}{r['env_steps_per_s']:>13.2f}{r['baseline_bare_sim_agent_steps_per_s']:>22.0f}")
    print(f"\n{'learner (batch 32)':<22}{'N':>4}{'updates/s':>12}{'params':>10}")
    for r in results["learner"]:
        print(f"{r['agent']:<22}{r['n_agents']:>4}{r['updates_per_s']:>12.2f}{r['params']:>10}")
    print_lanes(results["lanes"])
    s = results["shards"]
    print(f"\nshards: {s['transitions_per_s']:.0f} transitions/s read ({s['mb_per_s']:.1f} MB/s, {s['bytes_per_record_on_disk']:.0f} B/record); decode-only baseline {s['baseline_decode_only_per_s']:.0f}/s")
    if "time_to_coverage_simple" in results:
        t = results["time_to_coverage_simple"]
        print(
            f"\nsimple GGT-QMIX, {t['wall_budget_s']:.0f} s wall: {t['env_steps']} env steps, {t['updates']} updates, {t['episodes']} episodes; "
            f"80 %: {t['wall_s_to_80pct']}, 90 %: {t['wall_s_to_90pct']} (s; None = not reached); best 5-episode mean coverage "
            f"{t['best_mean5_coverage']:.3f}; boustrophedon baseline {t['baseline_boustrophedon_coverage']:.3f}"
        )
    if "time_to_coverage_from_run" in results:
        r = results["time_to_coverage_from_run"]
        print(f"\nfrom {r['run']}: {r['episodes']} episodes; 80 %: {r['wall_s_to_80pct']} s, 90 %: {r['wall_s_to_90pct']} s (None = not reached); best 5-episode mean {r['best_mean5_coverage']}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
