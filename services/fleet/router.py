"""`python -m services.fleet.router`: the fleet's Zenoh router as its own process.

`fleet up` runs the router inside the supervisor; containers (and fault tests that need
to stop a router) run this module instead. `--config` takes a Zenoh JSON5 config file,
e.g. the access-control one under deploy/.
"""

from __future__ import annotations

import argparse
import signal
import threading

import zenoh

from services.transport import make_config, router_settings


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.fleet.router", description=__doc__)
    p.add_argument("--listen", default="tcp/127.0.0.1:7447", help="endpoint to listen on")
    p.add_argument("--connect", action="append", default=[], help="another router to connect to (repeatable)")
    p.add_argument("--config", default=None, help="Zenoh JSON5 config file (listen/connect flags override it)")
    args = p.parse_args(argv)
    if args.config:
        conf = zenoh.Config.from_file(args.config)
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", f'["{args.listen}"]')
        if args.connect:
            conf.insert_json5("connect/endpoints", str(list(args.connect)).replace("'", '"'))
    else:
        s = router_settings(args.listen)
        conf = make_config(type(s)(connect=tuple(args.connect), listen=s.listen, mode="router"))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(conf):
        print(f"router listening on {args.listen}", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
