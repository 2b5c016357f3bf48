"""`./fleet sim`: run episodes of the batched simulator under a classical planner.

It lives with the policies because it drives the sim with the planners of `baselines.py`
(the sim itself never imports a policy: docs/architecture.md §10).

    ./fleet sim --scenario complex --policy boustrophedon --episodes 5 [--seed S] [--set k=v ...] [--out DIR]

The episodes run side by side as the worlds of one `BatchedSim`. Prints a metrics table
(mean ± std over episodes), writes `metrics.json` and `episodes.png` (coverage and
trajectories) under the output folder.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

POLICY_NAMES = ("boustrophedon", "frontier", "random", "hold")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.sim.config import add_scenario_arguments

    add_scenario_arguments(p)
    p.add_argument("--policy", default="boustrophedon", choices=POLICY_NAMES, help="baseline that drives the vessels")
    p.add_argument("--episodes", type=int, default=5, help="episodes, run side by side as a batch")
    p.add_argument("--seed", type=int, default=0, help="seed of the batch (same seed, same episodes)")
    p.add_argument("--out", default="runs/sim", help="folder for metrics.json and episodes.png")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG")


def run_planner_episodes(scenario: str, policy: str, episodes: int, seed: int, overrides: dict, progress: bool = True) -> dict:
    """Run `episodes` worlds to the end under planner `policy`; returns per-episode metrics, trajectories and final truth."""
    from tqdm import tqdm

    from services.policy.baselines import make_policy
    from services.sim.config import make_config
    from services.sim.core import BatchedSim

    cfg = make_config(scenario, **overrides)
    needs_sensors = policy in ("boustrophedon", "frontier")
    sim = BatchedSim(cfg, batch=episodes, seed=seed, sensors=("nav", "radar", "sonar") if needs_sensors else False)
    pol = make_policy(policy, cfg, batch=episodes, seed=seed)
    track = [sim.w.pos_BN2.copy()]
    finished = np.full(episodes, -1)
    final: list[dict | None] = [None] * episodes
    t0 = time.perf_counter()
    with tqdm(total=cfg.episode_steps, desc=f"{scenario}/{policy}", unit="step", disable=not progress) as bar:
        for _ in range(cfg.episode_steps):
            res = sim.step(pol.act_sim(sim))
            track.append(sim.w.pos_BN2.copy())
            for b in np.flatnonzero((res.done_B | res.truncated_B) & (finished < 0)):
                finished[b] = sim.step_index
                final[b] = sim.episode_metrics(int(b))
            bar.update(1)
            bar.set_postfix(coverage=f"{res.coverage_B.mean():.2f}", refresh=False)
            if (finished >= 0).all():
                break
    wall = time.perf_counter() - t0
    per_episode = [final[b] or sim.episode_metrics(b) for b in range(episodes)]
    return {
        "cfg": cfg,
        "episodes": per_episode,
        "track": np.stack(track, axis=1),  # (B, T+1, N, 2)
        "truth": [sim.truth(b) for b in range(episodes)],
        "wall_s": wall,
        "steps": sim.step_index,
    }


def format_table(summary: dict[str, dict[str, float]], title: str) -> str:
    lines = [title, f"{'metric':<18}{'mean':>12}{'± std':>12}"]
    for k, v in summary.items():
        lines.append(f"{k:<18}{v['mean']:>12.3f}{v['std']:>12.3f}")
    return "\n".join(lines)


def plot_episodes(out: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    cfg = out["cfg"]
    n = len(out["truth"])
    cols = min(n, 5)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows), squeeze=False)
    for b, truth in enumerate(out["truth"]):
        ax = axes[b // cols][b % cols]
        ax.imshow(truth.coverage, origin="lower", extent=(0, cfg.map_w, 0, cfg.map_h), cmap="Blues", vmin=0, vmax=2)
        for x, y, r, _, _, sub in truth.obstacles:
            ax.add_patch(Circle((x, y), r, color="tab:purple" if sub else "tab:brown", alpha=0.8))
        tr = out["track"][b]
        for i in range(tr.shape[1]):
            ax.plot(tr[:, i, 0], tr[:, i, 1], lw=0.8)
            ax.plot(tr[0, i, 0], tr[0, i, 1], "k^", ms=3)
        m = out["episodes"][b]
        ax.set_title(f"ep {b}: cov {m['coverage_rate']:.2f}, col {m['collisions']}", fontsize=9)
        ax.set_xlim(0, cfg.map_w)
        ax.set_ylim(0, cfg.map_h)
        ax.set_aspect("equal")
    for k in range(n, rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from services.sim.config import parse_overrides
    from services.sim.metrics import EPISODE_METRICS, MILESTONE_METRICS, summarise

    try:
        overrides = parse_overrides(args.overrides)
    except ValueError as exc:
        print(f"fleet sim: {exc}")
        return 2
    if args.episodes < 1:
        print("fleet sim: --episodes must be >= 1")
        return 2
    out = run_planner_episodes(args.scenario, args.policy, args.episodes, args.seed, overrides)
    summary = summarise(out["episodes"], (*EPISODE_METRICS, *MILESTONE_METRICS))
    title = f"{args.scenario} / {args.policy}: {args.episodes} episodes, seed {args.seed}, {out['steps']} steps"
    print(format_table(summary, title))
    agent_steps = args.episodes * out["cfg"].n_usv * out["steps"]
    print(f"wall {out['wall_s']:.1f} s ({agent_steps / max(out['wall_s'], 1e-9):,.0f} agent-steps/s incl. policy)")
    folder = Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    stem = f"{args.scenario}-{args.policy}-s{args.seed}"
    record = {
        "scenario": args.scenario,
        "policy": args.policy,
        "seed": args.seed,
        "overrides": overrides,
        "steps": out["steps"],
        "summary": summary,
        "episodes": out["episodes"],
    }
    (folder / f"{stem}.json").write_text(json.dumps(record, indent=2))
    print(f"wrote {folder / f'{stem}.json'}")
    if not args.no_plot:
        plot_episodes(out, folder / f"{stem}.png", title)
        print(f"wrote {folder / f'{stem}.png'}")
    return 0
