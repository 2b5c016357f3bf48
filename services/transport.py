"""The transport floor: how every process of the fleet reaches Zenoh.

One job: turn `ZenohSettings` into a Zenoh session (scouting off, explicit endpoints, a short
lease, the decision-loop QoS, per-process ids and credentials), plus the `--router/--run`
options every service command line shares. Every service's thin `service.py` and the
supervisor build on it; it imports nothing of the services (docs/architecture.md §10).
Scouting is off and endpoints are explicit (docs/architecture.md §9): a fleet never discovers
peers on its own. Every service connects as a client to the fleet router; the router listens.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from protocol.keys import SERVICES

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
ENV_PROCESS = "FLEET_PROCESS"
"""Set by the supervisor to the process name (`policy-3`); becomes a recognisable Zenoh id."""
ENV_CREDENTIALS = "FLEET_ZENOH_CREDENTIALS"
"""Path of a 0600 file holding this process's `user:password` (set by `fleet up` and compose; docs/security.md)."""
ENV_USER = "FLEET_ZENOH_USER"
ENV_PASSWORD = "FLEET_ZENOH_PASSWORD"
"""The older way (a password in the environment); `FLEET_ZENOH_CREDENTIALS` wins when both are set."""
RUNS_DIR = Path("runs")
"""`fleet up` keeps a run's logs and secrets under runs/<run>/ (relative to where it was started)."""
DECISION_QOS = {"priority": zenoh.Priority.INTERACTIVE_HIGH, "express": True, "congestion_control": zenoh.CongestionControl.BLOCK}
"""Publisher options of the decision loop (sensor streams, clock, entity frames, actions, shore
commands): a higher Zenoh priority than bulk data (truth, beacons, recordings), so a flood of
ordinary-priority traffic cannot queue a decision behind it; express = no batching delay; block =
never dropped on a full queue (these frames are small; losing one is a missed decision)."""
LEASE_MS = 1000
"""Transport lease: a lost process is noticed (liveliness token dropped) within ~1-2 s."""
ENV_HEARTBEAT = "FLEET_HEARTBEAT_FILE"
"""Path of a file a service touches on each unit of work (set by compose; the container health check reads its age)."""
HEARTBEAT_MIN_PERIOD_S = 1.0
"""At most one touch a second: health checks look at ages of ~10 s, and a decision loop should not do file I/O per step."""


CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}
"""How often a lost router is probed again (Zenoh's `connect/retry`): within half a second of its return."""


@dataclass(frozen=True)
class ZenohSettings:
    """How a process reaches the fleet's Zenoh network."""

    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    listen: tuple[str, ...] = ()
    mode: str = "client"
    lease_ms: int = LEASE_MS
    extra: dict = field(default_factory=dict)
    """Extra `config path -> JSON5 value` entries."""
    auth: tuple[str, str] | None = None
    """(user, password) to log in with; None = from the environment (`ENV_CREDENTIALS`), if set."""


def make_config(settings: ZenohSettings) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    conf.insert_json5("transport/link/tx/lease", str(settings.lease_ms))
    conf.insert_json5("transport/link/tx/keep_alive", "4")
    # Reconnect fast: Zenoh's default retry period grows 1 s -> 4 s, so a vessel whose router was down
    # 30 s stayed deaf up to 4 s (20 decision ticks) after it came back. Probing a loopback or LAN
    # router every 0.1-0.5 s costs nothing.
    conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    # No shared-memory transport: with it on (Zenoh's default) every process that publishes keeps a
    # 16 MB pool and maps its publishers' pools, ~35 MB of each vessel process's RSS for samples of a few
    # kB that cross loopback TCP as well (docs/architecture.md "Process footprint").
    conf.insert_json5("transport/shared_memory/enabled", "false")
    if settings.mode == "router":
        conf.insert_json5("adminspace", '{enabled: true, permissions: {read: true, write: false}}')
    process = os.environ.get(ENV_PROCESS)
    if process and settings.mode == "client":
        conf.insert_json5("id", json.dumps(process_zid(process)))
    auth = settings.auth or (env_credentials() if settings.mode == "client" else None)
    if auth:
        # Per-process credentials of the access-controlled router (services.fleet.acl builds the rule set).
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(auth[0]))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(auth[1]))
    for path, value in settings.extra.items():
        conf.insert_json5(path, value if isinstance(value, str) else json.dumps(value))
    return conf


def read_credentials(path: str | Path) -> tuple[str, str]:
    """(user, password) from a `user:password` file; a clear error if it is missing or malformed."""
    try:
        text = Path(path).read_text().strip()
    except OSError as exc:
        raise ValueError(f"cannot read Zenoh credentials {path}: {exc.strerror}") from exc
    user, sep, password = text.partition(":")
    if not sep or not user or not password or "\n" in text:
        raise ValueError(f"Zenoh credentials {path} must hold one line user:password")
    return user, password


def env_credentials() -> tuple[str, str] | None:
    """This process's credentials: the file named by `FLEET_ZENOH_CREDENTIALS`, else user/password variables."""
    path = os.environ.get(ENV_CREDENTIALS)
    if path:
        return read_credentials(path)
    user, password = os.environ.get(ENV_USER), os.environ.get(ENV_PASSWORD)
    return (user, password) if user and password else None


def run_secrets(run: str) -> Path:
    """Where `fleet up` writes a run's credentials and API token: runs/<run>/secrets/ (0700)."""
    return RUNS_DIR / run / "secrets"


def operator_credentials(run: str, path: str | Path | None = None) -> tuple[str, str] | None:
    """The operator login for talking to a running fleet: `path`, else `FLEET_ZENOH_CREDENTIALS`,
    else runs/<run>/secrets/operator.cred if `fleet up` wrote one; None = connect without (a bare router)."""
    if path:
        return read_credentials(path)
    if os.environ.get(ENV_CREDENTIALS):
        return env_credentials()
    own = run_secrets(run) / "operator.cred"
    return read_credentials(own) if own.exists() else None


_KINDS = (*SERVICES, "operator")
"""Process kinds a Zenoh id can name: the fleet's services and the operator (ACL identity)."""


def process_zid(name: str) -> str:
    """A Zenoh id that names its process: `f1` + kind digit + usv (4 hex) + 8 random hex.

    The router's admin space lists subscribers by Zenoh id; with these ids a test can tell
    which fleet process declared what (`parse_process_zid`).
    """
    kind, _, usv = name.partition("-")
    k = _KINDS.index(kind) if kind in _KINDS else 0xF
    return f"f1{k:x}{int(usv) if usv.isdigit() else 0xFFFF:04x}{os.urandom(4).hex()}"


def parse_process_zid(zid: str) -> str | None:
    """Inverse of `process_zid` (`None` for an id that is not one of ours)."""
    zid = str(zid)
    if len(zid) != 15 or not zid.startswith("f1"):
        return None
    k, usv = int(zid[2], 16), int(zid[3:7], 16)
    kind = _KINDS[k] if k < len(_KINDS) else "other"
    return kind if usv == 0xFFFF else f"{kind}-{usv}"


_last_beat: dict[str, float] = {}


def heartbeat() -> None:
    """One unit of work done (a frame, a decision, a tick, a beacon heard): touch `FLEET_HEARTBEAT_FILE`, if set."""
    path = os.environ.get(ENV_HEARTBEAT)
    if not path:
        return
    now = time.monotonic()
    if path in _last_beat and now - _last_beat[path] < HEARTBEAT_MIN_PERIOD_S:
        return
    _last_beat[path] = now
    try:
        Path(path).touch()
    except OSError:
        pass  # a health file that cannot be written must never stop the work; the check then reports it stale


SUPERVISED_OPEN_RETRY_S = 10.0
"""A supervised client (`FLEET_PROCESS` set by `fleet up` or compose) retries its first connection this long."""
OPEN_RETRY_PERIOD_S = 0.2


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a session; the caller must close it (use `with open_session(...) as s:`).

    A supervised vessel process retries for `SUPERVISED_OPEN_RETRY_S` instead of exiting at the
    first refusal: a process restarted after a SIGKILL is refused while the router still holds
    its old session (same process id, until the lease runs out), and its vessel's router may be
    restarting. Exiting would cost a supervisor back-off on top (the soak's long blind runs);
    retrying in the booted process connects within `OPEN_RETRY_PERIOD_S` of the router taking it.
    Anything else fails at once, as before.
    """
    conf = make_config(settings)
    deadline = time.monotonic() + (SUPERVISED_OPEN_RETRY_S if settings.mode == "client" and os.environ.get(ENV_PROCESS) else 0.0)
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(OPEN_RETRY_PERIOD_S)
            conf = make_config(settings)  # a config is consumed by open


def router_settings(endpoint: str = DEFAULT_ROUTER) -> ZenohSettings:
    return ZenohSettings(connect=(), listen=(endpoint,), mode="router")


def client_settings(endpoint: str = DEFAULT_ROUTER) -> ZenohSettings:
    return ZenohSettings(connect=(endpoint,), mode="client")


def add_zenoh_arguments(parser) -> None:
    """The `--router` option every service CLI shares."""
    parser.add_argument("--router", default=DEFAULT_ROUTER, help="Zenoh router endpoint to connect to")
    parser.add_argument("--run", default="default", help="run name: keys live under fleet/<run>/")
