"""Learner speed (issue 13): today's learner and this tree's, side by side in one invocation.

    .venv/bin/python benchmarks/learner_speed.py [--updates 30] [--reps 3] [--agents ggt] [--loop] [--today REV] [--quick]

1. The learner alone: `Learner.update` on replay samples (sample, update, new priorities) at batch 32,
   GGT at the recipe's width, on realistic complex frames (one round of the fast lane with the frontier
   planner acting, n-step 3). Today's learner is the code at git HEAD (`--today REV`: another revision),
   extracted with `git archive HEAD services protocol` into a temporary folder and run in a subprocess with
   PYTHONPATH there; this tree's runs the same way from the repository. Runs alternate old/new
   `--reps` times; the table shows medians: updates per wall-second, CPU-seconds per update, speed-up.
   The first update's TD loss of both is printed as a check that they learn the same thing.
2. `--loop`: the whole fast-lane training loop (complex, GGT acting, `task.lane=fast`, shards off): env
   steps and learner updates per wall-second of `Trainer.train` in steady state (the second half of
   the steps after learning starts; the whole call is recorded too), for today's trainer, this tree's
   in one process, and this tree's with `experiment.learner_process` (the learner on the second core),
   with what a 2-hour run gives at those rates. `--only-loop` keeps the learner figures of the JSON.
Writes benchmarks/results/learner_speed.json. The machine's 2 cores are shared with other engineers:
the load average is recorded beside every figure, and only figures from the same run are compared.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "learner_speed.json"
ENCODERS = ROOT / "models" / "encoders" / "encoders.safetensors"
ERROR_MODEL = ROOT / "models" / "perception_error" / "complex.json"


# ---------------------------------------------------------------------- children (run under either code tree)
def _check_tree(root: str) -> None:
    import services

    got = Path(services.__file__).resolve().parents[1]
    if got != Path(root).resolve():
        raise SystemExit(f"child imported services from {got}, expected {root}; run it with PYTHONPATH={root}")


def child_learner(args: dict) -> dict:
    """Time `updates` learner updates on the frames in `args['data']`; CPU and wall."""
    import torch

    from services.mixer_trainer.config import AlgorithmConfig, ModelConfig
    from services.mixer_trainer.learner import Learner
    from services.mixer_trainer.replay import ReplayBuffer
    from services.mixer_trainer.transitions import TransitionShape
    from services.policy.model import AgentConfig

    torch.set_num_threads(args["threads"])
    with np.load(args["data"]) as z:
        data = {k: z[k] for k in z.files}
    n, s, f = data["actions"].shape[1], data["state"].shape[1], data["features"].shape[-1]
    buf = ReplayBuffer(TransitionShape(n_agents=n, feature_dim=f, state_dim=s), len(data["reward"]))
    buf.add(data)
    alg = AlgorithmConfig(batch_size=args["batch_size"])
    overrides = ModelConfig().agent_overrides if args["agent"] != "mlp" else {}
    torch.manual_seed(0)
    learner = Learner(alg, args["agent"], AgentConfig(feature_dims=args["feature_dims"], **overrides), n, s)
    rng = np.random.default_rng(0)

    def one() -> float:
        idx, cols, w = buf.sample(alg.batch_size, 0.4, rng)
        out = learner.update(cols, w)
        buf.update_priorities(idx, out["td_abs"])
        return out["td_loss"]

    first_loss = one()
    for _ in range(2):
        one()
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(args["updates"]):
        one()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return {"updates_per_s": args["updates"] / wall, "cpu_s_per_update": cpu / args["updates"], "first_td_loss": first_loss}


def child_loop(args: dict) -> dict:
    """One fast-lane `Trainer.train` of `args['overrides']`; env steps and updates per wall-second."""
    from services.mixer_trainer.config import TrainConfig
    from services.mixer_trainer.trainer import Trainer
    from services.perception.encoders import load_encoder_bundle

    cfg = TrainConfig().with_overrides(args["overrides"])
    trainer = Trainer(cfg, Path(args["out"]), encoders=load_encoder_bundle(ENCODERS))
    marks: list[tuple[float, int, int]] = []

    class Marks:
        """`train`'s progress hook: (time, env steps, updates learned) after every collection step."""

        def update(self, n: int) -> None:
            marks.append((time.perf_counter(), trainer.env_steps + n, len(trainer.history)))

        def set_postfix(self, **_) -> None:
            pass

    wall, cpu = time.perf_counter(), time.process_time()
    trainer.train(progress=Marks())
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    # steady state: the second half of the steps after learning starts (no process start, no warm-up)
    learning = [m for m in marks if m[2] > 0]
    a, b = learning[len(learning) // 2], learning[-1]
    return {
        "env_steps": trainer.env_steps, "updates": trainer.learner.updates, "wall_s": wall, "main_process_cpu_s": cpu,
        "whole_env_steps_per_s": trainer.env_steps / wall, "whole_updates_per_s": trainer.learner.updates / wall,
        "env_steps_per_s": (b[1] - a[1]) / (b[0] - a[0]), "updates_per_s": (b[2] - a[2]) / (b[0] - a[0]), "steady_window_s": b[0] - a[0],
        "td_loss_last50": float(np.mean(trainer.history[-50:])) if trainer.history else None,
    }


# ---------------------------------------------------------------------- the parent
def run_child(root: Path, kind: str, args: dict, timeout_s: float = 1800) -> dict:
    env = {**os.environ, "PYTHONPATH": str(root)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", kind, json.dumps({**args, "root": str(root)})]
    res = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=timeout_s)
    if res.returncode != 0:
        raise RuntimeError(f"{kind} child under {root} failed ({res.returncode}):\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def extract_today(tmp: Path, rev: str) -> tuple[Path, str]:
    """`git archive REV services protocol` (and REV's perception-error models: the loop's fast lane reads the
    error model in the format of its own code) into tmp/today; (folder, short commit)."""
    old = tmp / "today"
    old.mkdir()
    paths = ["services", "protocol"]
    listed = subprocess.run(["git", "-C", str(ROOT), "ls-tree", "-d", "--name-only", rev, "models/perception_error"], capture_output=True, text=True)
    if listed.stdout.strip():
        paths.append("models/perception_error")
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, *paths], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(old)], input=archive.stdout, check=True)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", rev], capture_output=True, text=True, check=True).stdout.strip()
    return old, commit


def make_frames(path: Path, n_envs: int, steps: int) -> dict:
    """One fast-lane round of the complex harbour with the frontier planner acting, as n-step replay rows."""
    sys.path.insert(0, str(ROOT))
    import torch

    from services.mixer_trainer.fast_collector import FastCollector
    from services.mixer_trainer.replay import NStepAccumulator
    from services.perception.encoders import load_encoder_bundle
    from services.perception.error_model import load_error_model
    from services.policy.baselines import make_policy
    from services.sim.config import make_config

    torch.set_num_threads(1)
    cfg = make_config("complex", episode_steps=steps)
    encoders = load_encoder_bundle(ENCODERS)
    col = FastCollector(cfg, n_envs, encoders, load_error_model("complex", ERROR_MODEL))
    demo = make_policy("frontier", cfg, batch=n_envs, seed=0)
    acc = NStepAccumulator(n_envs, 3, 0.99)
    rows, rng = [], np.random.default_rng(0)
    col.begin(12345)
    demo.reset()
    while True:
        out = col.step(None, 0.0, rng, actions_EN=col.demo_actions(demo))
        r = acc.push(out.transitions, out.live_E)
        if r:
            rows.append(r)
        if out.all_done:
            break
    data = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    np.savez(path, **data)
    mask = data["mask"].reshape(-1, data["mask"].shape[-1])
    last = (mask * np.arange(1, mask.shape[1] + 1)).max(1)
    return {
        "transitions": int(len(data["reward"])), "feature_dims": dict(encoders.spec.dims),
        "valid_tokens_mean": float(mask.sum(1).mean()), "last_valid_token_p50_p90_max": [float(np.percentile(last, 50)), float(np.percentile(last, 90)), float(last.max())],
    }


def loadavg() -> float:
    return round(os.getloadavg()[0], 2)


def bench_learner(old: Path, data: Path, frames: dict, agents: list[str], updates: int, reps: int, threads: int) -> list[dict]:
    rows = []
    for agent in agents:
        runs: dict[str, list[dict]] = {"today": [], "new": []}
        for rep in range(reps):
            order = [("today", old), ("new", ROOT)] if rep % 2 == 0 else [("new", ROOT), ("today", old)]
            for name, root in order:
                la = loadavg()
                r = run_child(root, "learner", {"data": str(data), "agent": agent, "updates": updates, "threads": threads, "batch_size": 32, "feature_dims": frames["feature_dims"]})
                runs[name].append({**r, "loadavg_1min": la})
                print(f"  {agent:12s} {name:6s} rep {rep}: {r['updates_per_s']:6.2f} updates/s, {r['cpu_s_per_update'] * 1e3:6.1f} ms CPU/update (load {la})", flush=True)
        med = {k: {m: float(np.median([r[m] for r in v])) for m in ("updates_per_s", "cpu_s_per_update")} for k, v in runs.items()}
        rows.append({
            "agent": agent, "batch_size": 32, "threads": threads, "updates_per_rep": updates, "runs": runs, "median": med,
            "speedup_wall": med["new"]["updates_per_s"] / med["today"]["updates_per_s"],
            "speedup_cpu": med["today"]["cpu_s_per_update"] / med["new"]["cpu_s_per_update"],
            "first_td_loss": {k: v[0]["first_td_loss"] for k, v in runs.items()},
        })
    return rows


def bench_loop(old: Path, tmp: Path, quick: bool) -> dict:
    n_envs, episode_steps, upc = (16, 60, 2) if quick else (32, 150, 2)
    base = [
        'task.scenario="complex"', 'task.lane="fast"', f"task.n_envs={n_envs}", "task.shards=false",
        f'task.overrides={{"episode_steps": {episode_steps}}}', f"experiment.budget_steps={n_envs * episode_steps}",
        "experiment.eval_episodes=0", "experiment.checkpoint_every=100000000", f"algorithm.updates_per_collect={upc}",
        f"algorithm.learning_starts={n_envs * 20}", 'model.agent="ggt"',
    ]
    variants = [("today, one process", old, base), ("new, one process", ROOT, base), ("new, learner process", ROOT, [*base, "experiment.learner_process=true"])]
    out = {"n_envs": n_envs, "episode_steps": episode_steps, "updates_per_collect": upc, "overrides": base, "runs": {}}
    for name, root, overrides in variants:
        model = root / "models" / "perception_error" / "complex.json"
        overrides = [f'task.error_model="{model if model.exists() else ERROR_MODEL}"', *overrides]
        la = loadavg()
        r = run_child(root, "loop", {"overrides": overrides, "out": str(tmp / name.replace(" ", "_").replace(",", ""))})
        r["loadavg_1min"] = la
        r["two_hour_env_steps"] = int(r["env_steps_per_s"] * 7200)
        r["two_hour_updates"] = int(r["updates_per_s"] * 7200)
        out["runs"][name] = r
        print(f"  {name:22s}: steady {r['env_steps_per_s']:7.1f} env-steps/s, {r['updates_per_s']:5.2f} updates/s; whole call "
              f"{r['whole_env_steps_per_s']:.1f} / {r['whole_updates_per_s']:.2f} over {r['wall_s']:.0f} s (load {la})", flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--updates", type=int, default=30, help="timed updates per child run")
    ap.add_argument("--reps", type=int, default=3, help="old/new alternations per agent")
    ap.add_argument("--agents", default="ggt", help="comma-separated agent variants")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads of each child")
    ap.add_argument("--loop", action="store_true", help="also the whole fast-lane training loop (a few minutes)")
    ap.add_argument("--only-loop", action="store_true", help="only the loop; keep the learner figures already in the JSON")
    ap.add_argument("--quick", action="store_true", help="few updates, short loop (smoke)")
    ap.add_argument("--today", default="HEAD", help="git revision of today's code (once this learner is committed: the commit before it)")
    ap.add_argument("--child", nargs=2, metavar=("KIND", "JSON"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        kind, payload = args.child[0], json.loads(args.child[1])
        _check_tree(payload["root"])
        print(json.dumps(child_learner(payload) if kind == "learner" else child_loop(payload)))
        return 0
    updates, reps = (5, 1) if args.quick else (args.updates, args.reps)
    results = json.loads(OUT.read_text()) if OUT.exists() else {}
    with tempfile.TemporaryDirectory(prefix="learner_speed_") as t:
        tmp = Path(t)
        old, commit = extract_today(tmp, args.today)
        print(f"today's learner: git {args.today} = {commit}, extracted to {old}; this tree: {ROOT}")
        frames = make_frames(tmp / "frames.npz", n_envs=4 if args.quick else 8, steps=100 if args.quick else 400)
        print(f"frames: {frames['transitions']} complex transitions, {frames['valid_tokens_mean']:.2f} valid tokens of 16 per frame on average")
        results.update({
            "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
            "today": f"git {args.today} = {commit}", "frames": frames, "measured_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        })
        if not args.only_loop:
            results["learner"] = bench_learner(old, tmp / "frames.npz", frames, args.agents.split(","), updates, reps, args.threads)
        if args.loop or args.only_loop:
            results["loop"] = bench_loop(old, tmp, args.quick)
    print(f"\n{'learner (batch 32)':<20}{'version':>8}{'updates/s (wall)':>18}{'CPU-s/update':>14}{'speed-up wall':>15}{'speed-up CPU':>14}")
    for r in results["learner"]:
        for k in ("today", "new"):
            m = r["median"][k]
            su = (f"{r['speedup_wall']:>14.2f}x{r['speedup_cpu']:>13.2f}x") if k == "new" else f"{'1.00x':>15}{'1.00x':>14}"
            print(f"{r['agent']:<20}{k:>8}{m['updates_per_s']:>18.2f}{m['cpu_s_per_update']:>14.3f}{su}")
        print(f"{'':<20}first update's TD loss: today {r['first_td_loss']['today']:.6f}, new {r['first_td_loss']['new']:.6f}")
    if "loop" in results:
        print(f"\n{'fast-lane loop (complex)':<26}{'env-steps/s':>12}{'updates/s':>11}{'2 h: env steps':>16}{'2 h: updates':>14}")
        for name, r in results["loop"]["runs"].items():
            print(f"{name:<26}{r['env_steps_per_s']:>12.1f}{r['updates_per_s']:>11.2f}{r['two_hour_env_steps']:>16,}{r['two_hour_updates']:>14,}")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nwrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
