"""`python -m services.sim`: the sim as a Zenoh service (see services/sim/service.py for its keys).

    python -m services.sim --scenario complex --mode lockstep --router tcp/127.0.0.1:7447 \
        --run demo --episodes 1 --record runs/demo.mcap --set current_speed=0.8
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from services.sim.config import add_scenario_arguments, scenario_from_args
from services.transport import add_zenoh_arguments, client_settings


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.sim", description="maritime simulator as a Zenoh service")
    add_zenoh_arguments(p)
    add_scenario_arguments(p)
    p.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"))
    p.add_argument("--rate", type=float, default=5.0, help="realtime: decision steps per wall second")
    p.add_argument("--deadline-s", type=float, default=1.0, help="lockstep: wall seconds to wait for a tick's actions")
    p.add_argument("--fleet-wait-s", type=float, default=120.0, help="wait this long for every vessel's processes before the first tick (0 = start at once)")
    p.add_argument("--wait-for-lost", action="store_true",
                   help="lockstep: wait the deadline for a vessel whose policy is down too (faults play out in sim time)")
    p.add_argument("--wait-for-shore", action="store_true", help="the first tick also waits for the shore station (alive once its API listens)")
    p.add_argument("--episodes", type=int, default=1, help="episodes to run (0 = until stopped)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--record", default=None, metavar="FILE.mcap", help="record every channel to MCAP")
    p.add_argument("--record-no-images", action="store_true",
                   help="with --record: leave the Foxglove camera images out (a lighter recording; docs/recording.md)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from services.sim.recording import MAX_RAW_BYTES
    from services.sim.service import SimService, SimServiceConfig, metrics_summary

    try:
        scenario = scenario_from_args(args)
    except ValueError as exc:
        print(f"sim: {exc}", file=sys.stderr)
        return 2
    cfg = SimServiceConfig(
        run=args.run, mode=args.mode, rate=args.rate, deadline_s=args.deadline_s,
        episodes=args.episodes, seed=args.seed, record=args.record, record_images=not args.record_no_images,
        fleet_wait_s=args.fleet_wait_s, wait_for_lost=args.wait_for_lost, wait_for_shore=args.wait_for_shore,
    )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    service = SimService(scenario, cfg, client_settings(args.router))
    service.start()
    try:
        results = service.run(stop)
    finally:
        service.close()
    print(f"[sim] {len(results)} episode(s): {metrics_summary(results)}", flush=True)
    if args.record:
        print(f"[sim] recorded {service.recorder.count} messages to {args.record}", flush=True)
        if service.recorder.dropped:
            print(f"[sim] not recorded (undecodable, over {MAX_RAW_BYTES} B): {service.recorder.dropped}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
