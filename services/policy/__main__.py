"""`python -m services.policy --usv I --bundle NAME@VERSION`: one vessel's policy process."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from services.sim.config import add_scenario_arguments, scenario_from_args


def build_parser() -> argparse.ArgumentParser:
    from services.transport import add_zenoh_arguments

    p = argparse.ArgumentParser(prog="python -m services.policy", description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--usv", type=int, required=True, help="vessel index")
    p.add_argument("--bundle", required=True, help="policy bundle NAME@VERSION, NAME@latest, or baseline:NAME (a .safetensors path with --allow-bundle-files)")
    p.add_argument("--allow-bundle-files", action="store_true",
                   help="let --bundle and live swap requests name a bundle file; off: only registry bundles whose manifest SHA-256 matches")
    p.add_argument("--models", type=Path, default=None, help="bundle registry folder (default: the repository's models/)")
    p.add_argument("--feature-spec", default=None, help="feature-spec id this vessel's perception produces (default: the bundle's)")
    add_scenario_arguments(p, "scenario the baselines plan on (map, fleet size)")
    p.add_argument("--runtime", choices=("onnx", "torch"), default="onnx",
                   help="run learned bundles in ONNX Runtime (the export cached beside the bundle; no torch in the process) or eager PyTorch")  # fmt: skip
    p.add_argument("--no-shield", action="store_true", help="turn the runtime safety shield off (it is on by default)")
    p.add_argument("--no-beacons", action="store_true", help="do not publish beacon/status frames")
    add_zenoh_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from services.policy.bundle import DEFAULT_ROOT, BundleError
    from services.policy.decide import DeciderConfig
    from services.policy.service import PolicyService, PolicyServiceConfig
    from services.policy.shield import ShieldConfig
    from services.transport import client_settings

    try:
        scenario = scenario_from_args(args)
        shield = ShieldConfig.from_scenario(scenario, enabled=not args.no_shield)
        cfg = PolicyServiceConfig(
            usv=args.usv,
            bundle=args.bundle,
            run=args.run,
            models=args.models or DEFAULT_ROOT,
            feature_spec=args.feature_spec,
            scenario=scenario,
            decider=DeciderConfig(shield=shield),
            runtime=args.runtime,
            beacons=not args.no_beacons,
            allow_bundle_files=args.allow_bundle_files,
        )
        service = PolicyService(cfg, client_settings(args.router))
    except (BundleError, ValueError) as exc:
        print(f"policy {args.usv}: cannot start: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    service.start()
    try:
        while not stop.wait(0.5):
            pass
    finally:
        service.stop()
    logging.getLogger("policy").info("policy %d stopped: %s", args.usv, dict(service.counters))
    return 0


if __name__ == "__main__":
    sys.exit(main())
