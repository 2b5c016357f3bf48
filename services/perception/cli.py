"""`./fleet perception pretrain|card|export-onnx`: pretrain the encoders; show a bundle's card; cache its vision net as ONNX."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from services.perception.config import DEFAULT_BUNDLE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="perception_cmd", metavar="SUBCOMMAND")
    p = sub.add_parser("pretrain", help="generate labelled sim frames, train the encoders, write an encoder bundle",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--minutes", type=float, default=8.0, help="wall-clock budget of the training loop")
    p.add_argument("--train-episodes", type=int, default=6, help="training episodes per scenario")
    p.add_argument("--steps", type=int, default=120, help="decision steps per episode")
    p.add_argument("--heldout-episodes", type=int, default=1, help="held-out episodes per scenario (seeds never trained on)")
    p.add_argument("--scenarios", default="simple,complex", help="comma-separated scenario names")
    p.add_argument("--width", type=int, default=32, help="ResNet-18 first-stage width (64 = classic)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=DEFAULT_BUNDLE, help="bundle path (.safetensors); card and plot go beside it")
    c = sub.add_parser("card", help="verify a bundle and print its feature spec and card")
    c.add_argument("--bundle", type=Path, default=DEFAULT_BUNDLE)
    e = sub.add_parser("export-onnx", help="export the bundle's vision net to ONNX beside it (what a vessel's perception runs; needs torch)")
    e.add_argument("--bundle", type=Path, default=DEFAULT_BUNDLE)


def run(args: argparse.Namespace) -> int:
    if args.perception_cmd == "pretrain":
        from services.perception.pretrain import PretrainConfig, pretrain

        cfg = PretrainConfig(
            minutes=args.minutes,
            train_episodes=args.train_episodes,
            steps_per_episode=args.steps,
            heldout_episodes=args.heldout_episodes,
            scenarios=tuple(s.strip() for s in args.scenarios.split(",") if s.strip()),
            seed=args.seed,
            threads=args.threads,
            resnet_width=args.width,
        )
        pretrain(cfg, args.out, args.out.with_name(args.out.stem + ".png"))
        from services.perception.encoders import load_encoder_bundle, write_vision_export

        print(f"vision export: {write_vision_export(load_encoder_bundle(args.out))}")
        return 0
    if args.perception_cmd == "card":
        from services.perception.encoders import EncoderBundleError, load_encoder_bundle

        try:
            b = load_encoder_bundle(args.bundle)
        except EncoderBundleError as exc:
            print(f"error: {exc}")
            return 2
        print(json.dumps({"feature_spec": b.spec.id, "dims": b.spec.dims, "card": b.card}, indent=2, sort_keys=True))
        return 0
    if args.perception_cmd == "export-onnx":
        from services.perception.encoders import EncoderBundleError, load_encoder_bundle, write_vision_export

        try:
            print(f"vision export: {write_vision_export(load_encoder_bundle(args.bundle))}")
        except EncoderBundleError as exc:
            print(f"error: {exc}")
            return 2
        return 0
    print("usage: ./fleet perception {pretrain,card,export-onnx} --help")
    return 2
