"""`./fleet` — one CLI for the whole twin.

Each sub-command lives in the module that owns it and exposes two functions:
`add_arguments(parser)` and `run(args) -> int`. Modules import their heavy dependencies
(torch, open3d, viser) inside `run`, so `./fleet --help` answers at once.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help). Order is the order `--help` shows.
COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("services.fleet.up", "start the whole twin on this machine (router, sim, per-vessel processes, shore station)"),
    "compose": ("services.fleet.compose_check", "prove docker compose runs the fleet: set up Docker, build, up, check, train, down"),
    "test": ("services.fleet.testcmd", "run the test suite (default: everything not marked slow)"),
    "sim": ("services.policy.sim_cli", "run episodes of the batched simulator with a policy; print metrics, save plots"),
    "perception": ("services.perception.cli", "perception tools: pretrain the encoders, inspect frames"),
    "policy": ("services.policy.cli", "policy bundles: list, inspect, live swap and rollback on a running fleet"),
    "explain": ("services.policy.explain", "why a vessel chose what it chose: re-run a recorded decision, draw its graph, attention, Q-values and shield"),
    "train": ("services.mixer_trainer.cli", "train a policy with centralised QMIX/VDN/IQL"),
    "eval": ("services.mixer_trainer.eval_cli", "evaluate a policy bundle or a classical baseline on held-out episodes"),
    "shore": ("services.shore_station.cli", "run the shore station alone (map + API) against a running fleet"),
    "replay": ("services.shore_station.replay", "play a ./fleet up --record recording into the shore station's map and API (1x/10x/max, pause, seek; same or another link)"),
}

EPILOG = """\
first steps:
  ./fleet up                       start the twin; open the printed map URL
  ./fleet sim --scenario complex --policy boustrophedon --episodes 5
  ./fleet test                     run the test suite

every sub-command has its own --help, e.g. ./fleet sim --help
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fleet",
        description="USV Fleet Twin: a digital twin of a GGT-QMIX unmanned surface vehicle fleet over Zenoh.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if extra and not getattr(args._module, "ACCEPTS_EXTRA", False):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    args.extra = extra
    return int(args._module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
