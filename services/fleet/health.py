"""`python -m services.fleet.health SERVICE [USV]`: exit 0 when that process's liveliness token is up.

Used as the container health check: health comes from Zenoh liveliness, the same signal
the sim and the shore station use to notice a lost process. It logs in with the container's own
credentials (`FLEET_ZENOH_CREDENTIALS`), which may watch that process's own token (docs/security.md).
"""

from __future__ import annotations

import argparse

from protocol.keys import Keys
from services.transport import ZenohSettings, open_session


def alive(settings: ZenohSettings, key: str, timeout_s: float = 2.0) -> bool:
    with open_session(settings) as session:
        replies = session.liveliness().get(key, timeout=timeout_s)
        return any(r.ok is not None for r in replies)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.fleet.health", description=__doc__)
    p.add_argument("service")
    p.add_argument("usv", nargs="?", type=int, default=None)
    p.add_argument("--router", default="tcp/127.0.0.1:7447")
    p.add_argument("--run", default="default")
    p.add_argument("--timeout", type=float, default=2.0)
    args = p.parse_args(argv)
    key = Keys(args.run).alive(args.service, args.usv)
    ok = alive(ZenohSettings(connect=(args.router,)), key, args.timeout)
    print(f"{key}: {'alive' if ok else 'NOT alive'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
