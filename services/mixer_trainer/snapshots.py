"""Bundles from a run besides the one `./fleet train` publishes: its final network, and pretraining alone at several lengths.

    python -m services.mixer_trainer.snapshots final RUN [--registry R]
        publish RUN's last network (its checkpoint's online agent): `./fleet train` with
        `experiment.select_every` publishes the best validation snapshot instead, and comparing
        the two is how a fall during online learning is told from noise.
    python -m services.mixer_trainer.snapshots pretrain RUN --shards N --updates 1500,5000,12000 --registry R --out O [--set AXIS.FIELD=VALUE]
        a fresh learner with RUN's config (plus --set) makes only pretraining updates on RUN's first
        N shards (its demonstration rounds) and publishes a bundle at each count: does more
        imitation make a better fleet? Evaluate each with `./fleet eval --registry R --deployed`.

    python -m services.mixer_trainer.snapshots promote REF --from R [--to models]
        publish the verified bundle REF of registry R (a run's) as the next version of its name in
        --to (default: the repository's models/), weights, feature spec and evaluation card as they
        are, the provenance saying where it came from, and its ONNX export cached beside it.

Each publishes `<bundle name>@<next version>` with the provenance saying what it is.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from services.mixer_trainer.config import TrainConfig
from services.mixer_trainer.trainer import CHECKPOINT, Trainer
from services.policy.bundle import BundleError, Registry


def bundle_name(cfg: TrainConfig) -> str:
    """The name `./fleet train` publishes under: the config's, else <agent>-<mixer>-<scenario>."""
    return cfg.experiment.bundle_name or f"{cfg.model.agent}-{cfg.algorithm.mixer}-{cfg.task.scenario}"


def publish_final(run: str | Path, registry: str | Path | None = None, encoders=None) -> str:
    """Publish the online agent of `run`'s checkpoint into `registry` (default: the run's own); returns name@version."""
    run = Path(run)
    path = run / CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: the run has no checkpoint to publish")
    state = torch.load(path, weights_only=False)
    cfg = TrainConfig.from_dict(state["config"])
    with tempfile.TemporaryDirectory() as tmp:  # the trainer writes its config where it runs: not into the run
        agent = copy.deepcopy(Trainer(cfg, Path(tmp), encoders=encoders).learner.agent)
    agent.load_state_dict(state["learner"]["agent"])
    provenance = {"final network of": str(run), "env_steps": state["env_steps"], "updates": state["learner"]["updates"], "config": cfg.to_dict()}
    return Registry(registry or cfg.experiment.registry).publish(agent.eval(), bundle_name(cfg), provenance=provenance)


def pretrain_scale(run: str | Path, n_shards: int, counts: list[int], registry: str | Path, out: str | Path,
                   overrides: list[str] = (), encoders=None, log=print) -> list[dict]:  # fmt: skip
    """Pretraining-only learners on `run`'s first `n_shards` shards; a bundle at each update count in `counts`.

    Returns one row per count: updates, the imitation agreement over the last 200 updates' demo rows, the bundle."""
    run, out = Path(run), Path(out)
    cfg = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
    cfg = cfg.with_overrides([f"experiment.registry={json.dumps(str(registry))}", f"experiment.out={json.dumps(str(out))}",
                              "experiment.select_every=0", "task.demo_steps=0", *overrides])  # fmt: skip
    shards = sorted((run / "shards").glob("shard-*.mcap"))[:n_shards]
    if len(shards) < n_shards:
        raise ValueError(f"{run / 'shards'} holds {len(shards)} shards, fewer than the {n_shards} asked for")
    out.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(cfg, out, encoders=encoders)
    report = trainer.preload(shards)
    demo_rows = int(trainer.replay.cols["demo"][: len(trainer.replay)].sum())
    if demo_rows == 0:
        raise ValueError(f"the first {n_shards} shards of {run} hold no demonstrations (bundle baseline:*)")
    log(f"pretrain: {report.records} transitions from {len(shards)} shards, {demo_rows} demonstration rows")
    rows, done = [], 0
    for count in sorted(counts):
        while done < count:
            trainer._update()
            done += 1
        agreement = float(np.nanmean(trainer.agreement[-200:]))
        agent = copy.deepcopy(trainer.learner.agent).eval()
        provenance = {"pretraining only": {"updates": done, "shards": [str(s) for s in shards], "demonstrator_agreement": agreement}, "config": cfg.to_dict()}
        ref = Registry(registry).publish(agent, bundle_name(cfg), provenance=provenance)
        rows.append({"updates": done, "agreement": agreement, "bundle": ref})
        log(f"pretrain: {done} updates, agreement {agreement:.3f} -> {ref}")
    return rows


def promote(ref: str, source: str | Path, target: str | Path | None = None) -> str:
    """Publish `source`'s bundle `ref` (verified against its manifest) into `target` (default models/); returns name@version."""
    src = Registry(source)
    bundle = src.load(ref)
    provenance = {**bundle.header["provenance"], "promoted from": f"{Path(source)} {bundle.ref}"}
    dst = Registry(target) if target is not None else Registry()
    out = dst.publish(bundle.agent, bundle.header["name"], feature_spec=bundle.feature_spec, provenance=provenance, eval_card=bundle.header["eval_card"])
    dst.onnx(out)  # what a vessel's policy process runs, cached now rather than at the fleet's first start
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.mixer_trainer.snapshots", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("final", help="publish a run's last network")
    f.add_argument("run", type=Path)
    f.add_argument("--registry", default=None, help="default: the run's own registry")
    q = sub.add_parser("pretrain", help="pretraining alone on a run's demonstration shards, a bundle per update count")
    q.add_argument("run", type=Path)
    q.add_argument("--shards", type=int, required=True, help="how many of the run's first shards (its demonstration rounds)")
    q.add_argument("--updates", required=True, help="comma-separated update counts, e.g. 1500,5000,12000")
    q.add_argument("--registry", required=True)
    q.add_argument("--out", required=True, help="folder for the learner's config")
    q.add_argument("--set", action="append", default=[], metavar="AXIS.FIELD=VALUE")
    m = sub.add_parser("promote", help="publish a run registry's bundle into models/ (or --to)")
    m.add_argument("ref", help="NAME@VERSION in --from")
    m.add_argument("--from", dest="source", type=Path, required=True, help="the registry holding it (a run's)")
    m.add_argument("--to", dest="target", type=Path, default=None, help="default: the repository's models/")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    try:
        if args.cmd == "final":
            print(publish_final(args.run, args.registry))
        elif args.cmd == "promote":
            print(promote(args.ref, args.source, args.target))
        else:
            pretrain_scale(args.run, args.shards, [int(x) for x in args.updates.split(",")], args.registry, args.out, args.set)
    except (FileNotFoundError, ValueError, BundleError) as exc:
        print(f"snapshots: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
