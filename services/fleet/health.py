"""`python -m services.fleet.health SERVICE [USV]`: exit 0 when that process is doing its job.

The container health check. Liveliness says a process is connected, not that it works (a
perception whose sensor streams never arrive keeps its token), so by default health is the
process's heartbeat: `services.transport.heartbeat()` touches `FLEET_HEARTBEAT_FILE` on each
unit of work, and the check fails when that file is older than `--max-age-s`:

| service | beats on |
|---|---|
| sim | every clock tick it publishes |
| perception-i | every entity frame it publishes |
| policy-i | every action it publishes |
| shore | every beacon or status it hears from a vessel |

`--liveliness` checks the process's Zenoh liveliness token instead, logged in with the
container's own credentials (`FLEET_ZENOH_CREDENTIALS`), which may watch it (docs/security.md).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass
from pathlib import Path

# The heartbeat path imports nothing else: 18 containers run this every 10 s, and `protocol` alone
# (numpy) would cost ~0.1 CPU s a check. The liveliness path imports what it needs.


@dataclass(frozen=True)
class HealthConfig:
    """How the compose health checks judge a container (services.fleet.compose renders them)."""

    max_age_s: float = 10.0
    """A heartbeat older than this is a process that stopped working: services beat at ~1 Hz at 5 steps/s."""
    interval_ms: int = 10_000
    """Between checks. Each is a `docker exec` of a Python start; 17 containers started together check together."""
    stagger_ms: int = 150
    """Service k checks every interval + k × this: checks of containers started together drift apart instead of
    landing as one burst (measured: a synchronised burst every 10 s cost 8 vessels ~5 % of their decisions)."""
    retries: int = 3
    """Consecutive failures before `unhealthy`: one slow tick under load is not a dead service."""
    start_period_s: int = 240
    """Failures in the first minutes do not count: 17 processes import torch/Open3D at once, and the sim's
    first tick waits up to 120 s for the whole fleet (`--fleet-wait-s`)."""


def heartbeat_age_s(path: str | Path, now: float | None = None) -> float | None:
    """Seconds since the heartbeat file was last touched; None when it was never written."""
    try:
        mtime = Path(path).stat().st_mtime
    except OSError:
        return None
    return (time.time() if now is None else now) - mtime


def alive(settings, key: str, timeout_s: float = 2.0) -> bool:
    """True when the liveliness token `key` answers (`settings`: a `services.transport.ZenohSettings`)."""
    from services.transport import open_session

    with open_session(settings) as session:
        replies = session.liveliness().get(key, timeout=timeout_s)
        return any(r.ok is not None for r in replies)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.fleet.health", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("service")
    p.add_argument("usv", nargs="?", type=int, default=None)
    p.add_argument("--max-age-s", type=float, default=HealthConfig.max_age_s, help="oldest heartbeat that still counts as working")
    p.add_argument("--heartbeat", default=None, help="heartbeat file (default: $FLEET_HEARTBEAT_FILE, services.transport.ENV_HEARTBEAT)")
    p.add_argument("--liveliness", action="store_true", help="check the Zenoh liveliness token instead of the heartbeat")
    p.add_argument("--router", default="tcp/127.0.0.1:7447")
    p.add_argument("--run", default="default")
    p.add_argument("--timeout", type=float, default=2.0)
    args = p.parse_args(argv)
    name = args.service if args.usv is None else f"{args.service}-{args.usv}"
    if args.liveliness:
        from protocol.keys import Keys
        from services.transport import ENV_PROCESS, ZenohSettings

        os.environ.pop(ENV_PROCESS, None)  # the container's process name would give this session the service's own Zenoh id
        key = Keys(args.run).alive(args.service, args.usv)
        ok = alive(ZenohSettings(connect=(args.router,)), key, args.timeout)
        print(f"{key}: {'alive' if ok else 'NOT alive'}")
        return 0 if ok else 1
    path = args.heartbeat
    if not path:
        from services.transport import ENV_HEARTBEAT

        path = os.environ.get(ENV_HEARTBEAT)
    if not path:
        p.error("no heartbeat file: pass --heartbeat (compose does) or set FLEET_HEARTBEAT_FILE, or use --liveliness")
    age = heartbeat_age_s(path)
    if age is None:
        print(f"{name}: no heartbeat yet ({path} missing): it has not done one unit of work")
        return 1
    ok = age <= args.max_age_s
    print(f"{name}: last unit of work {age:.1f} s ago ({'working' if ok else f'STALLED, more than {args.max_age_s:g} s'})")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
