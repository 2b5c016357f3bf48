"""How well can an agent imitate the frontier planner from its own entity frames? (issue 5, recipe v2)

    .venv/bin/python benchmarks/imitation.py [--shards runs/v2/complex-ggt-qmix-s0/shards] [--updates 300]

Reads the demonstration records (bundle `baseline:*`) of a run's shards, splits them by
episode (every 4th episode held out), and trains fresh learners on the rest with the trainer's
own `Learner.update` (QMIX TD + the imitation term on every row, batch 32, PER), for each
imitation loss (`margin`: DQfD's large margin; `ce`: cross-entropy of softmax Q_i). It
reports the greedy action's agreement with the planner on the training rows and on the
held-out episodes. Baselines from the same data: always the most frequent action, and
"keep the previous action" (the planner's own persistence, an upper reference a memoryless
policy cannot see). Prints a table and writes benchmarks/results/imitation.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.mixer_trainer.config import AlgorithmConfig, ModelConfig  # noqa: E402
from services.mixer_trainer.learner import Learner, agent_batch  # noqa: E402
from services.mixer_trainer.replay import NStepAccumulator, ReplayBuffer  # noqa: E402
from services.mixer_trainer.shards import read_shards  # noqa: E402
from services.mixer_trainer.transitions import (  # noqa: E402
    ShardReport,
    TransitionShape,
    record_to_step,  # noqa: E402
)
from services.policy.model import AgentConfig  # noqa: E402


def demo_records(paths: list[str]) -> list:
    report = ShardReport()
    recs = [r for r in read_shards(paths, report) if r.bundle.startswith("baseline:")]
    if not recs:
        raise SystemExit(f"imitation: no demonstration records (bundle baseline:*) in {paths} ({report})")
    return recs


def replay_of(recs: list, shape: TransitionShape, alg: AlgorithmConfig) -> ReplayBuffer:
    buf = ReplayBuffer(shape, len(recs) + 8, alg.per_alpha, alg.per_eps)
    pending: dict[int, NStepAccumulator] = {}
    for rec in recs:
        acc = pending.setdefault(rec.episode, NStepAccumulator(1, alg.n_step, alg.gamma))
        buf.add(acc.push(record_to_step(rec)))
    return buf


@torch.no_grad()
def agreement(agent, recs: list) -> float:
    agent.eval()
    hits = total = 0
    for i in range(0, len(recs), 256):
        chunk = recs[i : i + 256]
        cols = {k: np.stack([getattr(r, f"obs_{k}") for r in chunk]) for k in ("features", "kinematics", "mask", "crop")}
        acts = np.stack([r.actions for r in chunk])
        q = agent(agent_batch(cols)).view(len(chunk), acts.shape[1], -1).argmax(-1).numpy()
        hits += int((q == acts).sum())
        total += acts.size
    agent.train()
    return hits / total


def persistence(recs: list) -> float:
    """Share of steps where a vessel repeats its previous action (same episode)."""
    by_ep: dict[int, list] = {}
    for r in recs:
        by_ep.setdefault(r.episode, []).append(r)
    same = total = 0
    for ep in by_ep.values():
        ep.sort(key=lambda r: r.step)
        a = np.stack([r.actions for r in ep])
        same += int((a[1:] == a[:-1]).sum())
        total += a[1:].size
    return same / max(1, total)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shards", action="append", default=None, help="shard files/folders with demonstrations")
    ap.add_argument("--updates", type=int, default=300)
    ap.add_argument("--agents", default="mlp", help="comma-separated agent variants")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    paths = args.shards or [str(ROOT / "runs/v2/complex-ggt-qmix-s0/shards")]
    recs = demo_records(paths)
    held = [r for r in recs if r.episode % 4 == 3]
    train = [r for r in recs if r.episode % 4 != 3]
    n, f = train[0].obs_features.shape
    shape = TransitionShape(n_agents=n, feature_dim=f, state_dim=len(train[0].state), crop_size=train[0].obs_crop.shape[-1])
    from services.perception.pipeline import load_encoder_bundle

    spec = load_encoder_bundle().spec
    if {r.feature_spec for r in recs} != {spec.id}:
        raise SystemExit(f"imitation: demonstrations of feature spec {sorted({r.feature_spec for r in recs})}, the shipped encoders are {spec.id}")
    dims = dict(spec.dims)
    acts = np.stack([r.actions for r in recs]).ravel()
    top = int(np.bincount(acts, minlength=9).argmax())
    results = {
        "shards": paths,
        "records": {"train": len(train), "held_out": len(held), "n_agents": n},
        "updates": args.updates,
        "baselines": {
            "most_frequent_action_held_out": float((np.stack([r.actions for r in held]) == top).mean()),
            "chance": 1 / 9,
            "planner_persistence": persistence(recs),
        },
        "runs": [],
    }
    for agent_name in args.agents.split(","):
        for loss in ("margin", "ce"):
            torch.manual_seed(args.seed)
            rng = np.random.default_rng(args.seed)
            alg = AlgorithmConfig(demo_loss=loss)
            buf = replay_of(train, shape, alg)
            overrides = ModelConfig().agent_overrides if agent_name != "mlp" else {}
            learner = Learner(alg, agent_name, AgentConfig(feature_dims=dims, crop_size=shape.crop_size, **overrides), n, shape.state_dim)
            t0 = time.perf_counter()
            for _ in range(args.updates):
                idx, cols, w = buf.sample(alg.batch_size, 0.4, rng)
                out = learner.update(cols, w)
                buf.update_priorities(idx, out["td_abs"])
            row = {
                "agent": agent_name, "loss": loss, "wall_s": time.perf_counter() - t0,
                "agreement_train": agreement(learner.agent, train), "agreement_held_out": agreement(learner.agent, held),
            }
            results["runs"].append(row)
            print(f"{agent_name:<12}{loss:<8} train {row['agreement_train']:.3f}  held-out {row['agreement_held_out']:.3f}  ({row['wall_s']:.0f} s)", flush=True)
    b = results["baselines"]
    print(f"\n{len(train)} train / {len(held)} held-out demo transitions, {args.updates} updates each")
    print(f"{'agent':<12}{'loss':<8}{'agree train':>13}{'agree held-out':>16}{'vs most-frequent':>18}")
    for r in results["runs"]:
        print(f"{r['agent']:<12}{r['loss']:<8}{r['agreement_train']:>13.3f}{r['agreement_held_out']:>16.3f}{r['agreement_held_out'] / b['most_frequent_action_held_out']:>17.2f}×")
    print(f"baselines: most frequent action {b['most_frequent_action_held_out']:.3f}, chance {b['chance']:.3f}, planner repeats its last action {b['planner_persistence']:.3f}")
    out = ROOT / "benchmarks" / "results" / "imitation.json"
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
