"""`python -m services.perception --usv I`: one vessel's perception process (see service.py)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from services.sim.config import add_scenario_arguments, scenario_from_args, sensor_phase


def build_parser() -> argparse.ArgumentParser:
    from services.transport import add_zenoh_arguments

    p = argparse.ArgumentParser(prog="python -m services.perception", description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--usv", type=int, required=True, help="vessel index")
    add_scenario_arguments(p, "scenario: map size and sensor specification")
    p.add_argument("--encoders", type=Path, default=None, help="encoder bundle (default: the shipped models/encoders/encoders.safetensors)")
    p.add_argument("--encoder-runtime", choices=("numpy", "onnx"), default="onnx",
                   help="onnx: the vision net on ONNX Runtime, its graph optimised for this CPU once (services/perception/vision_cache.py): "
                        "4x less vision CPU than numpy for ~20 MB more RSS; numpy: no ONNX Runtime in the process")  # fmt: skip
    p.add_argument("--modalities", default="vision,sonar,state",
                   help="the Self-feature slices to compute (comma-separated; the others are zeros and the frame's feature spec says so): "
                        "`fleet up` passes those its bundle reads")  # fmt: skip
    p.add_argument("--grace-ms", type=float, default=50.0, help="wait for a step's remaining samples after its first one")
    add_zenoh_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from services.perception.encoders import EncoderBundleError, load_encoder_bundle
    from services.perception.pipeline import PerceptionPipeline
    from services.perception.service import PerceptionService, PerceptionServiceConfig
    from services.transport import client_settings

    try:
        scenario = scenario_from_args(args)
        modalities = [m.strip() for m in args.modalities.split(",") if m.strip()]
        pipe = PerceptionPipeline(args.usv, scenario.n_usv, scenario, load_encoder_bundle(args.encoders, runtime=args.encoder_runtime, modalities=modalities))
    except (EncoderBundleError, ValueError) as exc:
        print(f"perception {args.usv}: cannot start: {exc}", file=sys.stderr)
        return 2
    cfg = PerceptionServiceConfig(
        usv=args.usv, run=args.run, grace_s=args.grace_ms / 1e3, sonar_period=scenario.sonar_period,
        sonar_phase=sensor_phase(scenario, "sonar", args.usv), episode_steps=scenario.episode_steps
    )
    service = PerceptionService(cfg, pipe, client_settings(args.router))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    service.start()
    try:
        while not stop.wait(0.5):
            pass
    finally:
        service.stop()
    logging.getLogger("perception").info("perception %d stopped: %s", args.usv, dict(service.counters))
    return 0


if __name__ == "__main__":
    sys.exit(main())
