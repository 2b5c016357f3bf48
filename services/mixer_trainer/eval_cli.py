"""`./fleet eval`: held-out greedy episodes of a policy bundle or a classical baseline; mean ± std table.

    ./fleet eval --bundle ggt-qmix-complex@1 --scenario complex --episodes 20 --seeds 1000-1019
    ./fleet eval --bundle baseline:boustrophedon --scenario complex --episodes 20 --seeds 1000-1019

Prints the table as Markdown and JSON (and writes both with --out). By default learned
policies act greedily (argmax Q, no safety shield, as in training) and baselines see the
same entity frames; `--deployed` runs either through the policy service's Decider
(failsafe + safety shield), i.e. as `./fleet up` acts.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from services.sim.config import add_scenario_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", required=True, help="NAME@VERSION in the registry, a bundle file, or baseline:NAME")
    add_scenario_arguments(p)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seeds", default="1000-1019", help="held-out seeds: a range 1000-1019 or a list 1,2,3 (training seeds differ)")
    p.add_argument("--registry", default="models", help="policy registry folder")
    p.add_argument("--encoders", default=None, help="encoder bundle file (default: the shipped one)")
    p.add_argument("--deployed", action="store_true", help="act through services.policy.decide.Decider (failsafe + safety shield)")
    p.add_argument("--perception", default="sensors", choices=("sensors", "truth", "error"),
                   help="entity frames from the real pipeline (sim sensors -> perception), from ground truth in the same layout (the bound perfect perception gives), or from the training fast lane's calibrated error model (its gap to the real pipeline)")  # fmt: skip
    p.add_argument("--anatomy", action="store_true", help="classify every collision event (services/mixer_trainer/anatomy.py): a table in the Markdown and JSON")
    p.add_argument("--out", default=None, help="write <out>.json and <out>.md")


def run(args: argparse.Namespace) -> int:
    import torch

    from services.mixer_trainer.evaluation import (
        METRICS,
        baseline_actions,
        deployed_actions,
        greedy_actions,
        markdown_table,
        parse_seeds,
        run_episodes,
    )
    from services.perception.pipeline import load_encoder_bundle
    from services.sim.config import make_config, parse_overrides
    from services.sim.metrics import summarise

    torch.set_num_threads(1)
    seeds = parse_seeds(args.seeds)
    if args.episodes > len(seeds):
        print(f"eval: --episodes {args.episodes} but only {len(seeds)} seeds in {args.seeds!r}; give more seeds", file=sys.stderr)
        return 2
    seeds = seeds[: args.episodes]
    cfg = make_config(args.scenario, **parse_overrides(args.overrides))
    # Perception runs as a deployed vessel's does (`fleet up --features auto`, the encoders on ONNX Runtime / NumPy):
    # it computes the Self-feature slices the policy reads, the state slice alone for a baseline or a state-only agent.
    encoders = load_encoder_bundle(args.encoders, runtime="onnx", modalities=("state",))
    reset = None
    if args.bundle.startswith("baseline:"):
        name = args.bundle
        if args.deployed:
            from services.policy.baselines import make_policy
            from services.policy.decide import BaselinePolicy

            planner = make_policy(name.removeprefix("baseline:"), cfg)
            act, reset_decider = deployed_actions(BaselinePolicy(name.removeprefix("baseline:"), planner), cfg)

            def reset() -> None:
                planner.reset()
                reset_decider()
        else:
            act, reset = baseline_actions(name.removeprefix("baseline:"), cfg)
    else:
        from services.policy.bundle import Registry

        bundle = Registry(args.registry).load(args.bundle, expect_feature_spec=encoders.spec.id, allow_files=True)  # the operator's own command line
        name = bundle.ref
        if tuple(bundle.agent.cfg.modalities) != encoders.modalities:
            encoders = load_encoder_bundle(args.encoders, runtime="onnx", modalities=bundle.agent.cfg.modalities)
        if args.deployed:
            from services.policy.decide import LearnedPolicy

            act, reset = deployed_actions(LearnedPolicy(bundle, cfg), cfg)
        else:
            act = greedy_actions(bundle.agent, cfg)
    t0 = time.perf_counter()

    def show(row: dict) -> None:
        print(f"eval: seed {row['seed']}: coverage {row['coverage_rate']:.3f}, collisions {row['collisions']}", file=sys.stderr)

    observer = None
    if args.anatomy:
        from services.mixer_trainer.anatomy import CollisionAnatomy

        observer = CollisionAnatomy()
    rows = run_episodes(act, cfg, seeds, encoders, on_episode=show, reset_hook=reset, perception=args.perception, observer=observer)
    summary = summarise(rows, METRICS)
    mode = "deployed (Decider: failsafe + shield)" if args.deployed else "greedy, no shield"
    if args.perception == "truth":
        mode += ", ground-truth entity frames"
    elif args.perception == "error":
        mode += ", fast-lane error-model entity frames"
    report = {"policy": name, "mode": mode, "perception": args.perception, "scenario": args.scenario, "overrides": args.overrides,
              "sensor_phases": "staggered" if cfg.stagger_sensors else "in phase", "feature_slices": list(encoders.modalities), "seeds": seeds, "summary": summary, "episodes": rows, "wall_s": round(time.perf_counter() - t0, 1)}
    md = markdown_table(f"{name} on {args.scenario}, {mode}", summary, len(rows))
    if observer is not None:
        from services.mixer_trainer.anatomy import markdown

        report["anatomy"] = observer.table(len(rows))
        md += "\n\n" + markdown(report["anatomy"])
    print(md)
    print(json.dumps({"policy": name, "mode": mode, "scenario": args.scenario, "summary": {k: {"mean": v["mean"], "std": v["std"]} for k, v in summary.items()}}, indent=2))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out + ".json").write_text(json.dumps(report, indent=2) + "\n")
        Path(args.out + ".md").write_text(md + "\n")
    return 0
