"""`./fleet shore` and `python -m services.shore_station`: the station alone against a running fleet.

The map and every POST need the operator token: `FLEET_API_TOKEN`, or (unset) a random one
printed in the map URL at start (docs/architecture.md §7).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.sim.config import SCENARIOS
    from services.transport import add_zenoh_arguments

    add_zenoh_arguments(p)
    p.add_argument("--n-usv", type=int, default=4, help="vessels in the fleet (beacon v1 carries up to 128)")
    p.add_argument("--scenario", default=None, choices=sorted(SCENARIOS), help="take the harbour size from this sim scenario (simple, complex)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V", help="scenario override (as the sim was started with), e.g. episode_steps=40")
    p.add_argument("--harbour", type=float, nargs=2, default=(300.0, 300.0), metavar=("W", "H"),
                   help="harbour size in metres (local ENU) when no --scenario is given")  # fmt: skip
    p.add_argument("--map-host", default="127.0.0.1", help="address the viser map binds (0.0.0.0 to share it)")
    p.add_argument("--map-port", type=int, default=8080, help="map port (0 = any free port; -1 = no map)")
    p.add_argument("--api-host", default="127.0.0.1", help="address the API binds")
    p.add_argument("--api-port", type=int, default=8000, help="API port (0 = any free port; -1 = no API)")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="a Host name the map and API answer to besides loopback and the bound address "
                        "(e.g. this machine's name when sharing with --map-host 0.0.0.0); repeatable")  # fmt: skip
    p.add_argument("--faults", type=Path, default=None, help="fault scenario file, the same format as ./fleet up --faults (protocol/faults.py); its link faults are played")
    p.add_argument("--seed", type=int, default=0, help="seed of the link emulators")
    p.add_argument("--bandwidth-bps", type=float, default=5000.0, help="per-vessel link cap, bit/s")
    p.add_argument("--latency-s", type=float, default=0.15, help="one-way link latency, sim seconds")
    p.add_argument("--loss", type=float, default=0.0, help="independent frame loss probability")


def run(args: argparse.Namespace) -> int:
    from protocol.clock import ClockRules
    from protocol.faults import FaultFileError, load_faults
    from services.shore_station.access import Gate, resolve_token
    from services.shore_station.link import LinkParams, link_events
    from services.shore_station.picture import PictureConfig
    from services.shore_station.service import ServiceOptions, serve
    from services.shore_station.station import StationConfig
    from services.transport import client_settings

    if not 1 <= args.n_usv <= 128:
        raise SystemExit(f"--n-usv {args.n_usv}: the beacon v1 layout carries vessels 0..127")
    w, h = args.harbour
    picture = PictureConfig(harbour_w_m=w, harbour_h_m=h)
    clock = ClockRules()
    if args.scenario:
        from services.sim.config import make_config, parse_overrides

        try:
            cfg = make_config(args.scenario, **parse_overrides(args.overrides))
        except ValueError as exc:
            raise SystemExit(f"shore: {exc}") from exc
        picture = PictureConfig(harbour_w_m=cfg.map_w, harbour_h_m=cfg.map_h, cell_m=cfg.cell_m,
                                swath_radius_m=cfg.swath_radius)  # fmt: skip
        clock = ClockRules(dt_s=cfg.dt, max_episode_steps=cfg.episode_steps)
    try:
        Gate(resolve_token()[0])  # a malformed FLEET_API_TOKEN is a clear error before anything starts
        link = LinkParams(bandwidth_bps=args.bandwidth_bps, latency_s=args.latency_s, loss=args.loss).validate()
        faults = tuple(link_events(load_faults(args.faults, args.n_usv))) if args.faults else ()
    except (FaultFileError, ValueError, OSError) as exc:
        raise SystemExit(f"shore: {exc}") from exc
    opts = ServiceOptions(
        zenoh=client_settings(args.router),
        run=args.run,
        station=StationConfig(n_usv=args.n_usv, seed=args.seed, link=link, picture=picture, clock=clock),
        faults=faults,
        map_host=args.map_host,
        map_port=None if args.map_port < 0 else args.map_port,
        api_host=args.api_host,
        api_port=None if args.api_port < 0 else args.api_port,
        allow_hosts=tuple(args.allow_host),
    )
    try:
        return serve(opts)
    except OSError as exc:  # a taken port: one line in the log, not a traceback per restart
        raise SystemExit(f"shore: {exc}") from exc


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.shore_station", description=__doc__,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    add_arguments(p)
    return run(p.parse_args(argv))
