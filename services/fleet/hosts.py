"""A fleet across hosts: the host plan, the join bundle each other host gets, and a lab of hosts on one machine.

The sim host names the other hosts and what they run; its router (the hub) listens on an address
they can reach; it writes one join bundle per host into runs/<run>/secrets/hosts/<name>/:

    sim host:   ./fleet up --listen tcp/10.0.0.1:7447 --remote-host b=vessels:4-7 --remote-host c=shore
    copy:       scp -rp runs/<run>/secrets/hosts/b  hostb:fleet-secrets      (0700 folder, 0600 files)
    host b:     ./fleet up --join tcp/10.0.0.1:7447 --secrets fleet-secrets

A joining host runs its own router (`router-<name>`, supervised, loopback only) in front of its
processes; that router logs in to the hub as `host-<name>` and is held there to its processes'
keys (`acl.carrier_grant`); its own ACL is built from the same rule set (`rule_set`, checked
against the hub's fingerprint). A bundle holds only that host's credentials, never the sim's or
the operator's (docs/architecture.md §12, "Across hosts"; docs/security.md).

`NamespaceLab` and `LabFleet` make such hosts on one machine (root only): a network namespace
per host with its own address, linked to this namespace by a veth pair, each inter-host link
through a delaying `relay.Relay`. The multi-host test and benchmark use them.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

from services.fleet.acl import (
    DICTIONARY,
    Grant,
    acl_rules,
    carrier_grant,
    carrier_router_config,
    grants,
    host_identity,
    identity,
    write_private,
)

HOSTS_DIR = "hosts"
"""Sub-folder of a run's secrets where the sim host writes one join bundle per other host."""
HOST_FILE = "host.json"
"""The bundle's plan (no secret in it): which host this is, what it runs, the fleet it joins."""
HOST_ROUTER_CONFIG = "router.json5"
"""Written by the joining host into its bundle folder at each start (names the hub's Zenoh id)."""
_NAME = re.compile(r"^[a-z][a-z0-9]{0,11}$")


@dataclass(frozen=True)
class RemoteHost:
    """Another host of the fleet: its name and what it runs (vessels' perception and policy, the shore)."""

    name: str
    vessels: tuple[int, ...] = ()
    shore: bool = False

    @property
    def user(self) -> str:
        """The Zenoh username its router logs in to the hub with."""
        return host_identity(self.name)

    def identities(self) -> tuple[str, ...]:
        """The processes it runs, as ACL identities."""
        out = tuple(identity(k, i) for i in self.vessels for k in ("perception", "policy"))
        return (*out, "shore") if self.shore else out

    def describe(self) -> str:
        parts = ([f"vessels {format_vessels(self.vessels)}"] if self.vessels else []) + (["shore"] if self.shore else [])
        return f"host {self.name} ({', '.join(parts)})"


def parse_vessels(spec: str, n_usv: int) -> tuple[int, ...]:
    """`2-3,6` -> (2, 3, 6); every index in [0, n_usv)."""
    out: list[int] = []
    for part in spec.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"vessels {spec!r} must be indices or ranges like 2-3,6")
        first, last = int(lo), int(hi) if sep else int(lo)
        if first > last or last >= n_usv:
            raise ValueError(f"vessels {spec!r}: {part} is not a range within 0-{n_usv - 1}")
        out += range(first, last + 1)
    if len(set(out)) != len(out):
        raise ValueError(f"vessels {spec!r} names a vessel twice")
    return tuple(sorted(out))


def format_vessels(vessels: tuple[int, ...]) -> str:
    """(2, 3, 6) -> `2-3,6`."""
    runs: list[list[int]] = []
    for v in sorted(vessels):
        if runs and v == runs[-1][-1] + 1:
            runs[-1].append(v)
        else:
            runs.append([v])
    return ",".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else f"{r[0]}" for r in runs)


def parse_remote_host(text: str, n_usv: int) -> RemoteHost:
    """`b=vessels:4-7`, `c=shore`, `d=shore+vessels:2` -> a `RemoteHost`."""
    name, sep, role = text.partition("=")
    if not sep or not _NAME.match(name):
        raise ValueError(f"--remote-host {text!r}: write NAME=ROLE, NAME lowercase letters and digits (up to 12), e.g. b=vessels:4-7")
    vessels: tuple[int, ...] = ()
    shore = False
    for part in role.split("+"):
        if part == "shore":
            shore = True
        elif part.startswith("vessels:"):
            vessels += parse_vessels(part.removeprefix("vessels:"), n_usv)
        else:
            raise ValueError(f"--remote-host {text!r}: role {part!r} must be shore or vessels:RANGE (joined with +)")
    return RemoteHost(name, tuple(sorted(vessels)), shore)


def check_plan(hosts: tuple[RemoteHost, ...]) -> None:
    """Each host named once, each vessel and the shore on one host at most."""
    names = [h.name for h in hosts]
    if len(set(names)) != len(names):
        raise ValueError(f"--remote-host names a host twice: {names}")
    seen: dict[int, str] = {}
    for h in hosts:
        for v in h.vessels:
            if v in seen:
                raise ValueError(f"vessel {v} is given to host {seen[v]} and to host {h.name}")
            seen[v] = h.name
    if sum(h.shore for h in hosts) > 1:
        raise ValueError("the shore is given to more than one host")


def local_vessels(n_usv: int, hosts: tuple[RemoteHost, ...]) -> tuple[int, ...]:
    """The vessels the sim host runs itself: those given to no other host."""
    remote = {v for h in hosts for v in h.vessels}
    return tuple(i for i in range(n_usv) if i not in remote)


def rule_set(n_usv: int, run: str, record: bool, vessel_routers: bool, hosts: tuple[RemoteHost, ...]) -> dict[str, Grant]:
    """The fleet's one rule set (`acl.grants`) plus a grant for each other host's router (what its processes may)."""
    rules = grants(n_usv, run, record=record, vessel_routers=vessel_routers)
    return rules | {h.user: carrier_grant(rules, h.identities()) for h in hosts}


def acl_fingerprint(rules: dict[str, Grant]) -> str:
    """SHA-256 of the router ACL a rule set becomes: two hosts with the same one enforce the same rules."""
    return hashlib.sha256(json.dumps(acl_rules(rules), sort_keys=True).encode()).hexdigest()


def faults_off_host(faults: list, n_usv: int, hosts: tuple[RemoteHost, ...]) -> list[str]:
    """The faults of a fault file that the sim host cannot play, each with the reason.

    The fault player runs in the sim host's `fleet up`: it kills and holds down only its own
    processes and posts link faults only to a shore it runs. Sensor faults go to the sim: any vessel."""
    mine = set(local_vessels(n_usv, hosts))
    shore_here = not any(h.shore for h in hosts)
    out = []
    for f in faults:
        where = None
        if f.kind in ("kill", "restart") and f.process:
            kind, _, usv = f.process.partition("-")
            if usv.isdigit() and int(usv) not in mine:
                where = f"vessel {usv} runs on another host"
            elif kind == "shore" and not shore_here:
                where = "the shore runs on another host"
        elif f.kind == "vessel_cut" and f.usv not in mine:
            where = f"vessel {f.usv} runs on another host"
        elif f.kind in ("link_cut", "link_degrade") and not shore_here:
            where = "the shore (which plays link faults) runs on another host"
        if where:
            out.append(f"{f.describe()}: {where}; a fault file plays on the sim host only")
    return out


# ------------------------------------------------------------------ join bundles
@dataclass(frozen=True)
class JoinPlan:
    """What `host.json` in a join bundle says: this host's part, and enough of the fleet to rebuild its rule set."""

    host: str
    run: str
    n_usv: int
    vessels: tuple[int, ...]
    shore: bool
    scenario: str
    overrides: tuple[str, ...]
    seed: int
    bundle: str
    mode: str
    """The sim's clock mode (realtime or lockstep): the joining host takes the same process priorities."""
    record: bool
    vessel_routers: bool
    remote_hosts: tuple[RemoteHost, ...]
    hub_zid: str
    """The hub router's Zenoh id: this host's router lets its link upstream carry anything (the hub's ACL limits it)."""
    acl_sha256: str
    """`acl_fingerprint` of the hub's rule set; the joining host refuses to start with a different one."""

    @property
    def me(self) -> RemoteHost:
        return RemoteHost(self.host, self.vessels, self.shore)

    def rules(self) -> dict[str, Grant]:
        return rule_set(self.n_usv, self.run, self.record, self.vessel_routers, self.remote_hosts)


def write_bundles(secrets_dir: Path, creds: dict[str, str], api_token: str, plan: JoinPlan) -> list[Path]:
    """One folder per other host under `secrets_dir/hosts/` (0700): its processes' credentials, its router's
    login, a dictionary of only its own identities, the API token if it runs the shore, and `host.json` (last)."""
    out = []
    root = secrets_dir / HOSTS_DIR
    root.mkdir(mode=0o700, exist_ok=True)
    os.chmod(root, 0o700)
    for h in plan.remote_hosts:
        d = root / h.name
        d.mkdir(mode=0o700, exist_ok=True)
        os.chmod(d, 0o700)
        mine = h.identities()
        write_private(d / DICTIONARY, "".join(f"{u}:{creds[u]}\n" for u in mine))
        for u in (*mine, h.user):
            write_private(d / f"{u}.cred", f"{u}:{creds[u]}\n")
        if h.shore:
            write_private(d / "api-token", api_token + "\n")
        body = asdict(plan) | {"host": h.name, "vessels": list(h.vessels), "shore": h.shore}
        write_private(d / (HOST_FILE + ".tmp"), json.dumps(body, indent=1) + "\n")
        os.replace(d / (HOST_FILE + ".tmp"), d / HOST_FILE)  # a host copying the folder early sees no half plan
        out.append(d)
    return out


def read_bundle(secrets: Path) -> JoinPlan:
    """The plan of a join bundle folder, with a clear error for each way it can be unusable."""
    path = Path(secrets) / HOST_FILE
    if not path.is_file():
        raise ValueError(f"{secrets} is not a join bundle (no {HOST_FILE}); copy runs/<run>/secrets/{HOSTS_DIR}/<name>/ from the sim host")
    try:
        raw = json.loads(path.read_text())
        raw["remote_hosts"] = tuple(RemoteHost(h["name"], tuple(h["vessels"]), bool(h["shore"])) for h in raw["remote_hosts"])
        raw["vessels"], raw["overrides"] = tuple(raw["vessels"]), tuple(raw["overrides"])
        plan = JoinPlan(**raw)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not a valid join plan ({exc}); copy a fresh bundle from the sim host") from exc
    missing = [u for u in (*plan.me.identities(), plan.me.user) if not (Path(secrets) / f"{u}.cred").is_file()]
    if missing or not (Path(secrets) / DICTIONARY).is_file():
        raise ValueError(f"join bundle {secrets} lacks {', '.join(f'{u}.cred' for u in missing) or DICTIONARY}; copy the whole folder")
    if plan.shore and not (Path(secrets) / "api-token").is_file():
        raise ValueError(f"join bundle {secrets} runs the shore but lacks api-token; copy the whole folder")
    return plan


def join_router_config(plan: JoinPlan, secrets: Path, listen: str, upstream: str) -> dict:
    """This host's router: its processes log in under their own rules, its link to the hub carries the rest."""
    rules = plan.rules()
    if acl_fingerprint(rules) != plan.acl_sha256:
        raise ValueError("this host builds a different ACL from the sim host's (another version of services/fleet/acl.py?); run the same code on every host")
    return carrier_router_config(rules, plan.me.identities(), listen, upstream, plan.hub_zid, str(Path(secrets).resolve() / DICTIONARY))


# ------------------------------------------------------------------ a lab of hosts on this machine
ROOT = Path(__file__).resolve().parents[2]


def lab_unavailable() -> str | None:
    """Why `NamespaceLab` cannot run here (not root, no `ip netns`), or None."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "the ip tool (iproute2) is not installed"
    probe = f"fleetprobe{uuid.uuid4().hex[:6]}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str, ns: str | None = None) -> None:
    cmd = ["ip", *(["-n", ns] if ns else []), *args]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise OSError(f"{' '.join(cmd)}: {r.stderr.strip()}")


class NamespaceLab:
    """Hosts on one machine: each a network namespace with loopback and one address, linked to this
    namespace by a veth pair (host k: 10.S.k.2, this side 10.S.k.1). Hosts reach each other only
    through something listening here (a `Relay`), as if across a network. `close` removes every
    namespace and veth and kills what still runs inside them, also after a failed start."""

    def __init__(self, names: tuple[str, ...], tag: str | None = None) -> None:
        self.names = tuple(names)
        self.tag = tag or uuid.uuid4().hex[:6]
        self.subnet = self._free_subnet()
        self.created: list[str] = []

    def _free_subnet(self) -> int:
        routes = subprocess.run(["ip", "-4", "route"], capture_output=True, text=True).stdout
        for s in range(int(self.tag, 16) % 50 + 200, 256):
            if f"10.{s}." not in routes:
                return s
        raise OSError("no free 10.S.0.0/16 subnet for the lab's links")

    def ns(self, name: str) -> str:
        return f"fleet-{self.tag}-{name}"

    def address(self, name: str) -> str:
        """The host's own address (inside its namespace)."""
        return f"10.{self.subnet}.{self.names.index(name) + 1}.2"

    def gateway(self, name: str) -> str:
        """This namespace's address on the host's link (where a relay listens for that host)."""
        return f"10.{self.subnet}.{self.names.index(name) + 1}.1"

    def argv(self, name: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns(name), *argv]

    def __enter__(self) -> NamespaceLab:
        try:
            for k, name in enumerate(self.names, start=1):
                ns, outer, inner = self.ns(name), f"vf{self.tag}{k}", f"vh{self.tag}{k}"
                _ip("netns", "add", ns)
                self.created.append(ns)
                _ip("link", "add", outer, "type", "veth", "peer", "name", inner)
                _ip("link", "set", inner, "netns", ns)
                _ip("addr", "add", f"{self.gateway(name)}/24", "dev", outer)
                _ip("link", "set", outer, "up")
                _ip("addr", "add", f"{self.address(name)}/24", "dev", inner, ns=ns)
                _ip("link", "set", inner, "up", ns=ns)
                _ip("link", "set", "lo", "up", ns=ns)
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for ns in self.created:
            pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
            for pid in pids:  # only processes started inside the lab's own namespaces
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)  # removes its veth end, and so the pair
        for k in range(1, len(self.names) + 1):
            subprocess.run(["ip", "link", "del", f"vf{self.tag}{k}"], capture_output=True)  # if the namespace never got it
        self.created = []


@dataclass
class LabFleet:
    """`fleet up` on each lab host: the sim host `hub` (sim and the vessels given to no one else), and each
    host of `remote` (name -> role, as `--remote-host`) joining it through its own delaying relay."""

    lab: NamespaceLab
    run: str
    fleet_args: list[str]
    remote: dict[str, str]
    delay_ms: float
    work: Path
    hub: str = "a"
    router_port: int = 7447
    api_port: int = 8000
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    relays: dict = field(default_factory=dict)

    @property
    def hub_endpoint(self) -> str:
        return f"tcp/{self.lab.address(self.hub)}:{self.router_port}"

    @property
    def shore_host(self) -> str:
        return next((h for h, role in self.remote.items() if "shore" in role), self.hub)

    def bundle(self, host: str) -> Path:
        """The copy of `host`'s join bundle this lab handed it (what a person would scp)."""
        return self.work / f"secrets-{host}"

    def hub_secrets(self) -> Path:
        return ROOT / "runs" / self.run / "secrets"

    def start(self, bundle_timeout_s: float = 120.0) -> None:
        from services.fleet.relay import Relay

        argv = [
            sys.executable, "-m", "services.fleet", "up", *self.fleet_args, "--run", self.run,
            "--router-port", str(self.router_port), "--listen", self.hub_endpoint,
            "--host", self.lab.address(self.hub), "--api-port", str(self.api_port), "--map-port", "-1",
            *(a for h, role in self.remote.items() for a in ("--remote-host", f"{h}={role}")),
        ]
        self._spawn(self.hub, argv)
        for h in self.remote:
            plan = self.hub_secrets() / HOSTS_DIR / h / HOST_FILE
            deadline = time.monotonic() + bundle_timeout_s
            while not plan.exists():
                if self.procs[self.hub].poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"the sim host wrote no join bundle for {h} (see {self.log(self.hub)})")
                time.sleep(0.2)
            shutil.rmtree(self.bundle(h), ignore_errors=True)
            shutil.copytree(plan.parent, self.bundle(h))  # keeps 0700 / 0600
            relay = Relay(f"{self.lab.gateway(h)}:0", f"{self.lab.address(self.hub)}:{self.router_port}", self.delay_ms).start()
            self.relays[h] = relay
            self._spawn(h, [
                sys.executable, "-m", "services.fleet", "up", "--join", relay.endpoint, "--secrets", str(self.bundle(h)),
                "--router-port", str(self.router_port), "--host", self.lab.address(h),
                "--api-port", str(self.api_port), "--map-port", "-1",
            ])  # fmt: skip

    def log(self, host: str) -> Path:
        return self.work / f"fleet-{host}.log"

    def _spawn(self, host: str, argv: list[str]) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        with open(self.log(host), "w") as log:
            self.procs[host] = subprocess.Popen(
                self.lab.argv(host, argv), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
            )

    def wait_hub(self, timeout_s: float) -> int | None:
        """The sim host's exit code once its run ends (None if it is still running after `timeout_s`)."""
        try:
            return self.procs[self.hub].wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self) -> dict[str, int]:
        """Ctrl-C every host's `fleet up` (joining hosts first), SIGKILL what does not stop; close the relays."""
        codes: dict[str, int] = {}
        order = [h for h in self.procs if h != self.hub] + [self.hub]
        for h in order:
            p = self.procs[h]
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        for h in order:
            p = self.procs[h]
            try:
                codes[h] = p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                codes[h] = p.wait()
        for r in self.relays.values():
            r.close()
        return codes
