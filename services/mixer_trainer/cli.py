"""`./fleet train`: train a policy with centralised QMIX / VDN / IQL, publish it as a policy bundle.

    ./fleet train --scenario simple --agent ggt --mixer qmix --seed 0 [--budget-steps N] [--out runs/...]

Writes into the run folder: config.json, metrics.csv + tb/ (TensorBoard), shards/ (MCAP),
checkpoint.pt (resumable: run the same command again), learning_curve.png, eval.json, and
publishes `<name>@<next version>` into the registry (models/ by default) with its
evaluation card. Any config field: `--set algorithm.lr=0.001 --set model.agent_overrides='{"n_layers": 2}'`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from services.sim.config import add_scenario_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_arguments(p, default="simple", overrides=False)
    p.add_argument("--agent", default="ggt", help="agent variant (services.policy.model.VARIANTS)")
    p.add_argument("--mixer", default="qmix", choices=("qmix", "vdn", "iql"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget-steps", type=int, default=None, help="environment steps to collect (default: the config's)")
    p.add_argument("--n-envs", type=int, default=None, help="worlds collected in lockstep")
    p.add_argument("--out", default=None, help="run folder (default runs/<scenario>-<agent>-<mixer>-s<seed>)")
    p.add_argument("--config", default=None, help="a config.json to start from (flags and --set apply on top)")
    p.add_argument("--recipe", default="plain", help="named override set applied before --set: plain, dqfd (the shipped one; see config.RECIPES)")
    p.add_argument("--set", action="append", default=[], metavar="AXIS.FIELD=VALUE", help="override any config field")
    p.add_argument("--name", default=None, help="bundle name (default <agent>-<mixer>-<scenario>)")
    p.add_argument("--registry", default=None, help="policy registry folder (default models/)")
    p.add_argument("--encoders", default=None, help="encoder bundle file (default: the shipped one)")
    p.add_argument("--eval-episodes", type=int, default=None, help="held-out greedy episodes for the evaluation card")
    p.add_argument("--no-publish", action="store_true", help="do not publish a bundle at the end")
    p.add_argument("--no-tensorboard", action="store_true")
    p.add_argument("--shards", action="append", default=[], metavar="PATH", help="preload the replay from these shards (files or folders, e.g. a live --record run)")
    p.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint in --out (start over)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def build_config(args: argparse.Namespace):
    from services.mixer_trainer.config import RECIPES, TrainConfig

    if args.recipe not in RECIPES:
        raise SystemExit(f"train: unknown --recipe {args.recipe!r}; known: {', '.join(sorted(RECIPES))}")
    cfg = TrainConfig.load(args.config) if args.config else TrainConfig()
    pairs = [f"task.scenario={json.dumps(args.scenario)}", f"model.agent={json.dumps(args.agent)}", f"algorithm.mixer={json.dumps(args.mixer)}", f"experiment.seed={args.seed}"]
    if args.budget_steps is not None:
        pairs.append(f"experiment.budget_steps={args.budget_steps}")
    if args.n_envs is not None:
        pairs.append(f"task.n_envs={args.n_envs}")
    if args.eval_episodes is not None:
        pairs.append(f"experiment.eval_episodes={args.eval_episodes}")
    if args.name:
        pairs.append(f"experiment.bundle_name={json.dumps(args.name)}")
    if args.registry:
        pairs.append(f"experiment.registry={json.dumps(args.registry)}")
    cfg = cfg.with_overrides(RECIPES[args.recipe] + pairs + list(args.set))
    ex = cfg.experiment
    if not ex.out:
        cfg = cfg.with_overrides([f"experiment.out={json.dumps(args.out or f'runs/{cfg.task.scenario}-{cfg.model.agent}-{cfg.algorithm.mixer}-s{ex.seed}')}"])
    if not cfg.experiment.bundle_name:
        cfg = cfg.with_overrides([f"experiment.bundle_name={json.dumps(f'{cfg.model.agent}-{cfg.algorithm.mixer}-{cfg.task.scenario}')}"])
    return cfg


def run(args: argparse.Namespace) -> int:
    import shutil

    from tqdm import tqdm

    from services.mixer_trainer.plots import learning_curve
    from services.mixer_trainer.trainer import RunLogger, Trainer, save_json

    cfg = build_config(args)
    out = Path(cfg.experiment.out)
    if args.fresh and out.exists():
        shutil.rmtree(out)
    if (out / "bundle.json").exists():
        print(f"train: {out} is finished and published ({(out / 'bundle.json').read_text().strip()}); --fresh starts over", file=sys.stderr)
        return 0
    encoders = None
    if args.encoders:
        from services.perception.pipeline import load_encoder_bundle

        encoders = load_encoder_bundle(args.encoders)
    trainer = Trainer(cfg, out, encoders=encoders)
    if args.shards:
        rep = trainer.preload(args.shards)
        print(f"train: preloaded {rep.records} transitions from {rep.files} shard(s), skipped {rep.skipped}", file=sys.stderr)
    resumed = trainer.resume()
    logger = RunLogger(out, tensorboard=not args.no_tensorboard, keep_until_step=trainer.env_steps if resumed else None, wall_offset_s=trainer.wall_s)
    trainer.logger = logger
    print(
        f"train: {cfg.model.agent}+{cfg.algorithm.mixer} on {cfg.task.scenario}, seed {cfg.experiment.seed}, "
        f"{cfg.experiment.budget_steps} env steps, {cfg.task.n_envs} envs -> {out}" + (f" (resumed at {trainer.env_steps})" if resumed else ""),
        file=sys.stderr,
    )
    bar = tqdm(total=cfg.experiment.budget_steps, initial=trainer.env_steps, unit="step", disable=args.quiet, dynamic_ncols=True)
    try:
        trainer.train(progress=bar)
    finally:
        bar.close()
        logger.close()
    learning_curve(
        out / "metrics.csv", out / "learning_curve.png", title=f"{cfg.model.agent}-{cfg.algorithm.mixer} on {cfg.task.scenario} (seed {cfg.experiment.seed})",
        demo_steps=cfg.task.demo_steps if cfg.task.demo_policy else 0,
    )
    card = evaluation_card(trainer)
    save_json(out / "eval.json", card)
    if not args.no_publish:
        from services.policy.bundle import Registry

        ref = Registry(cfg.experiment.registry).publish(
            trainer.published_agent(), cfg.experiment.bundle_name, provenance=trainer.summary(), eval_card=card
        )
        save_json(out / "bundle.json", {"bundle": ref, "registry": cfg.experiment.registry})
        print(f"train: published {ref} in {cfg.experiment.registry}", file=sys.stderr)
    print(json.dumps({"out": str(out), "env_steps": trainer.env_steps, "updates": trainer.learner.updates, "eval": card["summary"]}, indent=2))
    return 0


def evaluation_card(trainer) -> dict:
    """Greedy held-out episodes of the trained agent, as stored in the bundle."""
    from services.mixer_trainer.evaluation import METRICS, greedy_actions, run_episodes
    from services.sim.metrics import summarise

    ex = trainer.cfg.experiment
    seeds = list(range(ex.eval_seed, ex.eval_seed + ex.eval_episodes))
    agent = trainer.published_agent().eval()  # the card describes what is published
    t0 = time.perf_counter()
    rows = run_episodes(greedy_actions(agent, trainer.scenario), trainer.scenario, seeds, trainer.collector.perception.encoders) if seeds else []
    return {
        "scenario": trainer.cfg.task.scenario,
        "seeds": seeds,
        "policy": "greedy (argmax Q), no shield",
        "summary": summarise(rows, METRICS),
        "episodes": rows,
        "eval_wall_s": round(time.perf_counter() - t0, 1),
        "train_env_steps": trainer.env_steps,
        # with `experiment.select_every` the published network is the best validation snapshot, not the last one
        "snapshot": trainer.best_snapshot["row"] if trainer.best_snapshot is not None else None,
    }
