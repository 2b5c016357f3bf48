"""`./fleet compose`: prove that `docker compose up` runs the fleet, on a real Docker engine, here.

On a fresh machine (as root) it first sets up what is missing, then checks function, not liveliness:

1. engine: `docker info` answers, else it installs `docker.io` and `docker-compose` (apt) and starts `dockerd`;
2. base image: `--base IMAGE`; else `python:3.11-slim` if present or pullable; else one made from Debian
   packages (`debootstrap` minbase with Python 3.11 and Open3D's libraries, then `docker import`);
3. build: the Dockerfile in a staged context that adds, in deploy/local/, the local wheels of pinned
   dependencies found on pip's `find-links` (the CPU torch) and pip's CA bundle;
4. up: a fresh project (`down -v` first: new credentials), every service of docker-compose.yml;
5. all live: until the shore API shows every vessel live, every container is healthy (each health check
   reads the service's heartbeat: frames, decisions, clock ticks, beacons heard) and the sim clock advances;
6. on time: per vessel, the share of the sim's ticks in the first `window_s` of ticking where the
   vessel's applied action was its policy's decision (not a kept or held one), from the recording;
7. stop / recover: stops one vessel's policy container, checks that the vessel holds (the sim applies
   hold, the shore sees the policy down), starts it again and times its recovery;
8. train: stops the sim (which closes its recording), runs the `train` profile's trainer on that
   recording for a few updates, and checks that the perception and policy health checks then fail;
9. down: `down -v` (containers, network, volumes). Images stay for the next run.

It watches from the host through the published loopback ports only: the shore API (with the token from
the secrets volume) and a Zenoh client logged in as the operator (credential from the same volume),
which may hear the clock and watch liveliness (docs/security.md). Figures go to
benchmarks/results/compose.json.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
import urllib.request
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

from services.fleet.compose import HEARTBEAT, IMAGE, PROJECT, SECRETS, render_compose

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "benchmarks" / "results" / "compose.json"
REGISTRY_BASE = "python:3.11-slim"
LOCAL_BASE = "usv-fleet-base:bookworm"
DEBIAN_SUITE = "bookworm"
"""Debian 12: its python3 is 3.11, the version the project pins."""
BASE_PACKAGES = ("python3", "python3-venv", "python3-pip", "ca-certificates", "libgl1", "libegl1", "libgomp1", "libusb-1.0-0")
"""What the local base holds: Python 3.11 with venv, the CA store, and the libraries Open3D loads at import."""
IMAGE_CONTEXT = ("Dockerfile", "pyproject.toml", "README.md", "protocol", "services", "models", "deploy")
"""What the Dockerfile copies (the same list as .dockerignore lets through)."""
PORTS = (7447, 8000, 8080)
"""Published on 127.0.0.1: the router, the shore API, the map."""


@dataclass(frozen=True)
class CheckConfig:
    """What `./fleet compose` runs and what it calls a pass."""

    n_usv: int = 8
    """Vessels: 8 is the committed docker-compose.yml (the complex scenario); another count renders a file."""
    window_s: float = 120.0
    """Wall seconds of ticking over which decisions on time are counted (the issue's 120 s of up)."""
    on_time_target: float = 0.95
    """Every vessel's share of ticks with its own policy's decision must reach this."""
    live_timeout_s: float = 900.0
    """Longest wait from `up` until every vessel is live and every container healthy (2 CPUs import torch 17 times)."""
    outage_s: float = 20.0
    """How long the stopped policy stays down: long enough for the shore to call the vessel stale."""
    recover_timeout_s: float = 90.0
    """Longest wait for the restarted policy to decide again and the shore to see the vessel live."""
    stop_usv: int = -1
    """Whose policy is stopped (-1 = the last vessel)."""
    train_steps: int = 40
    """Environment steps of the trainer run; from the 8th on (learning_starts=8), each is one update."""
    unhealthy_wait_s: float = 90.0
    """After the sim stops, how long to wait for perception and policy to turn unhealthy (3 failed checks 10 s apart)."""
    stats_period_s: float = 10.0
    """Seconds between `docker stats` samples (each one costs the engine CPU that the fleet's ticks need)."""


class CheckError(RuntimeError):
    """A step of the check could not be done; the message says what to do."""


def log(msg: str) -> None:
    print(f"[compose] {msg}", flush=True)


def sh(cmd: list[str], *, timeout: float | None = 600, check: bool = True, capture: bool = True, stdin=None, env=None) -> subprocess.CompletedProcess:
    """Run a command; a failure raises `CheckError` with the command and the tail of its output."""
    try:
        res = subprocess.run(cmd, capture_output=capture, text=True, timeout=timeout, stdin=stdin, env=env)
    except subprocess.TimeoutExpired as exc:
        raise CheckError(f"{' '.join(cmd)} took more than {timeout:.0f} s") from exc
    except FileNotFoundError as exc:
        raise CheckError(f"{cmd[0]} is not installed") from exc
    if check and res.returncode != 0:
        tail = ((res.stdout or "") + (res.stderr or ""))[-2000:]
        raise CheckError(f"{' '.join(cmd)} exited {res.returncode}:\n{tail}")
    return res


# ------------------------------------------------------------------ 1. engine
def engine_up() -> bool:
    return shutil.which("docker") is not None and sh(["docker", "info"], timeout=30, check=False).returncode == 0


def apt_install(packages: list[str]) -> None:
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        raise CheckError(f"missing {', '.join(packages)}: install them (e.g. sudo apt-get install {' '.join(packages)}) or run as root")
    log(f"installing {' '.join(packages)} (apt)")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    sh(["apt-get", "update", "-q"], timeout=600, env=env)
    sh(["apt-get", "install", "-y", "-q", *packages], timeout=1200, env=env)


def compose_command() -> list[str] | None:
    """`docker compose` (v2 plugin) if it exists, else `docker-compose` (v1)."""
    if shutil.which("docker") and sh(["docker", "compose", "version"], timeout=30, check=False).returncode == 0:
        return ["docker", "compose"]
    return ["docker-compose"] if shutil.which("docker-compose") else None


def ensure_engine(log_dir: Path) -> dict:
    """A reachable Docker engine and a compose command, installed and started if need be."""
    installed = False
    if not shutil.which("dockerd") and not engine_up():
        apt_install(["docker.io", "docker-compose"])
        installed = True
    if compose_command() is None:
        apt_install(["docker-compose"])
        installed = True
    started = False
    if not engine_up():
        if os.geteuid() != 0:
            raise CheckError("the Docker engine does not answer (`docker info`): start it (e.g. sudo systemctl start docker)")
        log(f"starting dockerd (log {log_dir / 'dockerd.log'})")
        subprocess.Popen(["dockerd"], stdout=open(log_dir / "dockerd.log", "ab"), stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + 90
        while not engine_up():
            if time.monotonic() > deadline:
                raise CheckError(f"dockerd did not come up in 90 s; see {log_dir / 'dockerd.log'}")
            time.sleep(1)
        started = True
    server = sh(["docker", "version", "--format", "{{.Server.Version}}"]).stdout.strip()
    compose = compose_command()
    version = sh([*compose, "version", "--short"], check=False).stdout.strip() or sh([*compose, "version"]).stdout.split("\n")[0]
    return {"docker": server, "compose": " ".join(compose) + " " + version, "installed": installed, "started_dockerd": started}


# ------------------------------------------------------------------ 2. base image
def image_exists(name: str) -> bool:
    return sh(["docker", "image", "inspect", name], check=False).returncode == 0


def debian_mirror() -> str:
    """The Debian mirror apt already uses (sources.list or deb822 .sources), so debootstrap needs nothing new."""
    texts = [p.read_text() for p in [Path("/etc/apt/sources.list"), *sorted(Path("/etc/apt/sources.list.d").glob("*"))]
             if p.is_file() and p.suffix in ("", ".list", ".sources")]  # fmt: skip
    for text in texts:
        for m in re.finditer(r"^URIs:\s*(\S+)(?:(?!^Types:).)*?^Suites:[^\n]*\bbookworm\b", text, re.M | re.S):
            if "security" not in m.group(1):
                return m.group(1)
        for m in re.finditer(r"^deb\s+(?:\[[^\]]*\]\s+)?(\S+)\s+bookworm\s", text, re.M):
            return m.group(1)
    return "http://deb.debian.org/debian"


def make_local_base(name: str = LOCAL_BASE) -> float:
    """A bookworm base image from Debian packages (no image registry needed); returns seconds taken."""
    if not shutil.which("debootstrap"):
        apt_install(["debootstrap"])
    if os.geteuid() != 0:
        raise CheckError("making a base image with debootstrap needs root")
    t0 = time.monotonic()
    mirror = debian_mirror()
    rootfs = Path(tempfile.mkdtemp(prefix="fleet-rootfs-", dir="/var/tmp"))
    try:
        log(f"making base image {name}: debootstrap {DEBIAN_SUITE} from {mirror}")
        sh(["debootstrap", "--variant=minbase", f"--include={','.join(BASE_PACKAGES)}", DEBIAN_SUITE, str(rootfs), mirror], timeout=1800)
        for junk in ("var/cache/apt/archives", "var/lib/apt/lists", "usr/share/doc", "usr/share/man", "usr/share/locale"):
            for p in (rootfs / junk).glob("*"):
                if p.is_file():
                    p.unlink()
                elif p.is_dir():
                    shutil.rmtree(p)
        tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
        sh(["docker", "import", "-c", 'CMD ["/bin/bash"]', "-", name], stdin=tar.stdout, timeout=600)
        tar.wait()
    finally:
        shutil.rmtree(rootfs, ignore_errors=True)
    return time.monotonic() - t0


def ensure_base(base: str | None) -> tuple[str, float]:
    """(image to build FROM, seconds spent making it)."""
    if base:
        if image_exists(base):
            return base, 0.0
        if base == LOCAL_BASE:
            return base, make_local_base(base)
        raise CheckError(f"base image {base} is not on this engine: pull or build it, or leave --base out")
    if image_exists(REGISTRY_BASE):
        return REGISTRY_BASE, 0.0
    if image_exists(LOCAL_BASE):
        return LOCAL_BASE, 0.0
    log(f"pulling {REGISTRY_BASE}")
    if sh(["docker", "pull", REGISTRY_BASE], timeout=300, check=False).returncode == 0:
        return REGISTRY_BASE, 0.0
    log(f"no image registry: {REGISTRY_BASE} cannot be pulled; making one from Debian packages")
    return LOCAL_BASE, make_local_base()


# ------------------------------------------------------------------ 3. build
def pip_settings() -> dict[str, list[str]]:
    """pip's `find-links` and `cert` settings on this machine (its config files and PIP_* variables)."""
    out: dict[str, list[str]] = defaultdict(list)
    res = sh([sys.executable, "-m", "pip", "config", "list"], check=False)
    for line in res.stdout.splitlines():
        key, _, value = line.partition("=")
        name = key.rsplit(".", 1)[-1]
        if name in ("find-links", "cert"):
            out[name] += value.strip().strip("'\"").split()
    for env, name in (("PIP_FIND_LINKS", "find-links"), ("PIP_CERT", "cert")):
        out[name] += os.environ.get(env, "").split()
    return {k: list(dict.fromkeys(v)) for k, v in out.items()}


def pinned_requirements() -> dict[str, str]:
    """name -> version of pyproject.toml's `name==version` dependencies (names normalised)."""
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    pins = {}
    for dep in deps:
        name, sep, version = dep.partition("==")
        if sep:
            pins[_norm(name)] = version.strip()
    return pins


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "_", name).lower()


def local_wheels(find_links: list[str], pins: dict[str, str]) -> list[Path]:
    """Wheels on pip's find-links folders that are exactly a pinned dependency (a local `+cpu` label allowed)."""
    found = []
    for folder in find_links:
        folder = folder.removeprefix("file://")
        if not Path(folder).is_dir():
            continue
        for whl in sorted(Path(folder).glob("*.whl")):
            name, version = whl.name.split("-")[:2]
            if pins.get(_norm(name)) == version.split("+")[0]:
                found.append(whl)
    return found


def _context_ignore(folder: str, names: list[str]) -> set[str]:
    """Byte-code, and a deploy/local/ staged by hand (this build stages its own)."""
    skip = {"__pycache__"} & set(names)
    if Path(folder).resolve() == (ROOT / "deploy").resolve() and "local" in names:
        skip.add("local")
    return skip


def build_image(base: str, work: Path) -> dict:
    """Build IMAGE from a staged copy of the context plus deploy/local/ (local wheels, pip's CA)."""
    ctx = work / "context"
    for item in IMAGE_CONTEXT:
        src = ROOT / item
        if src.is_dir():
            shutil.copytree(src, ctx / item, ignore=_context_ignore)
        else:
            ctx.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, ctx / item)
    local = ctx / "deploy" / "local"
    (local / "wheels").mkdir(parents=True)
    pip = pip_settings()
    wheels = local_wheels(pip.get("find-links", []), pinned_requirements())
    for whl in wheels:
        shutil.copy2(whl, local / "wheels" / whl.name)
    certs = [c for c in pip.get("cert", []) if Path(c).is_file()]
    if certs:
        shutil.copy2(certs[0], local / "ca.crt")
    args = ["--build-arg", f"BASE={base}"]
    if any(_norm(w.name.split("-")[0]) == "torch" for w in wheels):
        args += ["--build-arg", "PIP_EXTRA_INDEX_URL="]  # the CPU torch is staged: no need for its index
    log(f"building {IMAGE} FROM {base}; staged {len(wheels)} local wheel(s){' and pip CA bundle' if certs else ''}")
    t0 = time.monotonic()
    res = sh(["docker", "build", "-t", IMAGE, *args, str(ctx)], timeout=3600, check=False)
    (work / "build.log").write_text(res.stdout + res.stderr)
    if res.returncode != 0:
        raise CheckError(f"docker build failed; log {work / 'build.log'}:\n{(res.stdout + res.stderr)[-3000:]}")
    shutil.rmtree(ctx, ignore_errors=True)
    size = int(sh(["docker", "image", "inspect", "-f", "{{.Size}}", IMAGE]).stdout.strip())
    base_size = int(sh(["docker", "image", "inspect", "-f", "{{.Size}}", base]).stdout.strip())
    user = sh(["docker", "image", "inspect", "-f", "{{.Config.User}}", IMAGE]).stdout.strip()
    return {
        "base": base, "build_s": round(time.monotonic() - t0, 1), "image_size_mb": round(size / 1e6), "base_size_mb": round(base_size / 1e6),
        "user": user, "local_wheels": [w.name for w in wheels], "pip_ca_bundle": bool(certs),
    }


# ------------------------------------------------------------------ 4.- the running fleet
@dataclass
class Compose:
    """`docker compose` (or `docker-compose`) on this project."""

    cmd: list[str]
    file: Path

    def __call__(self, *args: str, timeout: float = 600, check: bool = True, capture: bool = True) -> subprocess.CompletedProcess:
        return sh([*self.cmd, "-p", PROJECT, "-f", str(self.file), "--project-directory", str(ROOT), *args], timeout=timeout, check=check, capture=capture)

    def containers(self) -> dict[str, str]:
        """service -> container id, stopped ones included (from the engine's labels: no compose process per call)."""
        fmt = '{{.Label "com.docker.compose.service"}} {{.ID}}'
        out = sh(["docker", "ps", "-a", "--filter", f"label=com.docker.compose.project={PROJECT}", "--format", fmt], check=False).stdout
        return {svc: cid for svc, cid in (ln.split() for ln in out.splitlines() if len(ln.split()) == 2)}

    def health(self) -> dict[str, str]:
        """service -> health (`healthy`, `unhealthy`, `starting`), or the state of one without a health check."""
        ids = self.containers()
        if not ids:
            return {}
        fmt = '{{index .Config.Labels "com.docker.compose.service"}} {{if .State.Health}}{{.State.Health.Status}}{{else}}{{.State.Status}}{{end}}'
        out = sh(["docker", "inspect", "-f", fmt, *ids.values()], check=False).stdout
        return {svc: st for svc, st in (ln.split() for ln in out.splitlines() if len(ln.split()) == 2)}

    def read_secret(self, name: str) -> str:
        return self("exec", "-T", "router", "cat", f"{SECRETS}/{name}").stdout.strip()


def parse_mem_mb(text: str) -> float:
    """'1.234GiB / 23.5GiB' -> 1263.6 (MiB-based units, as `docker stats` prints them)."""
    m = re.match(r"\s*([\d.]+)\s*([KMGT]?i?B)", text)
    if not m:
        return 0.0
    scale = {"B": 1 / 2**20, "KiB": 1 / 2**10, "kB": 1e3 / 2**20, "MiB": 1.0, "MB": 1e6 / 2**20, "GiB": 2**10, "GB": 1e9 / 2**20, "TiB": 2**20}
    return float(m.group(1)) * scale.get(m.group(2), 1.0)


@dataclass
class Watch:
    """What the host sees of the running fleet, gathered by background threads."""

    compose: Compose
    api: str
    token: str
    cfg: CheckConfig
    ticks: list[tuple[float, int, int]] = field(default_factory=list)
    """(host wall time, episode, step) of every sim clock tick heard."""
    alive_events: list[tuple[float, str, bool]] = field(default_factory=list)
    fleet: list[tuple[float, dict]] = field(default_factory=list)
    """(host wall time, the shore API's /fleet answer)."""
    mem_total_mb: float = 0.0
    mem_peak_mb: dict[str, float] = field(default_factory=dict)
    cpu_pct: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    """Per service, every `docker stats` CPU sample (% of one core)."""
    api_errors: int = 0

    def start(self, zenoh_settings) -> None:
        import zenoh

        from protocol import decode
        from protocol.keys import Keys
        from protocol.messages import Clock
        from services.transport import open_session

        self._stop = threading.Event()
        self._session = open_session(zenoh_settings)
        keys = Keys("default")

        def on_clock(sample) -> None:
            c = decode(sample.payload.to_bytes(), expect=Clock)
            self.ticks.append((time.time(), int(c.episode), int(c.step)))

        def on_alive(sample) -> None:
            self.alive_events.append((time.time(), str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        self._subs = [
            self._session.declare_subscriber(keys.sim_clock(), on_clock),
            self._session.liveliness().declare_subscriber(keys.alive_all(), on_alive, history=True),
        ]
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._poll_api, self._poll_stats)]
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=30)
        for s in self._subs:
            s.undeclare()
        self._session.close()

    def _poll_api(self) -> None:
        req = urllib.request.Request(f"{self.api}/fleet", headers={"Authorization": f"Bearer {self.token}"})
        while not self._stop.is_set():
            try:
                with urllib.request.urlopen(req, timeout=5) as r:
                    self.fleet.append((time.time(), json.loads(r.read())))
            except (OSError, ValueError):
                self.api_errors += 1
            self._stop.wait(1.0)

    def _poll_stats(self) -> None:
        while not self._stop.is_set():
            res = sh(["docker", "stats", "--no-stream", "--format", "{{.ID}} {{.CPUPerc}} {{.MemUsage}}"], check=False, timeout=60)
            names = {cid[:12]: svc for svc, cid in self.compose.containers().items()}
            total = 0.0
            for line in filter(str.strip, res.stdout.splitlines()):
                cid, _, rest = line.partition(" ")
                cpu, _, usage = rest.partition(" ")
                mb = parse_mem_mb(usage)
                total += mb
                svc = names.get(cid[:12], cid[:12])
                self.mem_peak_mb[svc] = max(self.mem_peak_mb.get(svc, 0.0), mb)
                self.cpu_pct[svc].append(float(cpu.rstrip("%") or 0.0))
            self.mem_total_mb = max(self.mem_total_mb, total)
            self._stop.wait(self.cfg.stats_period_s)

    def latest(self) -> dict | None:
        return self.fleet[-1][1] if self.fleet else None

    def clock_fresh(self, max_age_s: float = 3.0) -> bool:
        return bool(self.ticks) and time.time() - self.ticks[-1][0] < max_age_s


def vessel_live(fleet: dict | None, usv: int) -> bool:
    """The shore sees vessel `usv` live, with its perception and policy processes up."""
    if fleet is None:
        return False
    v = next((v for v in fleet["vessels"] if v["usv"] == usv), None)
    procs = v["processes"] if v else {}
    return v is not None and v["state"] == "live" and all(procs.get(k, {}).get("up") for k in ("perception", "policy"))


def beacons_received(fleet: dict | None, usv: int) -> int:
    v = next((v for v in (fleet or {}).get("vessels", []) if v["usv"] == usv), None)
    return int(v["link"]["received"]) if v else 0


def wait_until(pred, timeout_s: float, what: str, period_s: float = 1.0) -> float:
    """Seconds until `pred()` held; `CheckError` naming `what` after `timeout_s`."""
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            raise CheckError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(period_s)
    return time.monotonic() - t0


def vessel_services(n_usv: int) -> list[str]:
    return [f"{kind}-{i}" for i in range(n_usv) for kind in ("perception", "policy")]


def read_applied(path: Path) -> list[dict]:
    """The sim's `sim/applied` records (one per tick: each vessel's action and its source) from a recording."""
    from mcap.reader import make_reader

    from services.sim.recording import APPLIED_TOPIC

    with open(path, "rb") as f:
        return [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=[APPLIED_TOPIC])]


def tick_walls(ticks: list[tuple[float, int, int]]) -> dict[tuple[int, int], float]:
    """(episode, step) -> host wall time its clock was heard (the tick's actions are applied right after)."""
    out: dict[tuple[int, int], float] = {}
    for wall, ep, step in ticks:
        out.setdefault((ep, step), wall)
    return out


def on_time_shares(applied: list[dict], walls: dict, t0: float, t1: float, n_usv: int) -> tuple[list[float], int]:
    """Per vessel, the share of ticks with host wall time in [t0, t1) whose applied action was its policy's."""
    rows = [a for a in applied if t0 <= walls.get((a["episode"], a["step"]), -1.0) < t1]
    if not rows:
        return [0.0] * n_usv, 0
    return [sum(r["source"][i] == "policy" for r in rows) / len(rows) for i in range(n_usv)], len(rows)


# ------------------------------------------------------------------ the check
def ports_free() -> list[int]:
    busy = []
    for port in PORTS:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                busy.append(port)
    return busy


def compose_file(cfg: CheckConfig, work: Path) -> Path:
    """The committed docker-compose.yml for 8 vessels; a rendered one for another fleet size."""
    if cfg.n_usv == 8:
        return ROOT / "docker-compose.yml"
    import yaml

    path = work / "docker-compose.yml"
    path.write_text(yaml.safe_dump(render_compose(cfg.n_usv), sort_keys=False, width=200))
    return path


def run_check(cfg: CheckConfig, base: str | None, work: Path, result: dict, keep: bool = False, skip_build: bool = False) -> None:
    """Steps 1-9, filling `result` with the figures as they come (a step that cannot be done raises `CheckError`)."""
    result |= {"machine": {"cpus": os.cpu_count(), "mem_gb": round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)},
               "config": asdict(cfg), "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}  # fmt: skip
    result["engine"] = ensure_engine(work)
    log(f"engine: Docker {result['engine']['docker']}, {result['engine']['compose']}")
    if skip_build and image_exists(IMAGE):
        result["image"] = {"base": "(not rebuilt)", "image_size_mb": round(int(sh(["docker", "image", "inspect", "-f", "{{.Size}}", IMAGE]).stdout) / 1e6)}
    else:
        base_image, base_s = ensure_base(base)
        result["image"] = build_image(base_image, work) | {"base_made_s": round(base_s, 1)}
    log(f"image {IMAGE}: {result['image']['image_size_mb']} MB")
    compose = Compose(compose_command() or [], compose_file(cfg, work))
    compose("down", "-v", "--remove-orphans", timeout=300, check=False)
    busy = ports_free()
    if busy:
        raise CheckError(f"127.0.0.1 port(s) {busy} are in use (a `./fleet up`?): stop it, compose publishes {list(PORTS)}")
    check = FleetCheck(cfg, compose, work, result)
    try:
        check.up()
        check.wait_all_live()
        check.stop_and_recover()
        check.train()
        check.figures()
    finally:
        if check.watch is not None:
            check.watch.stop()
        logs = compose("logs", "--no-color", "--timestamps", timeout=300, check=False)
        (work / "compose.log").write_text(logs.stdout + logs.stderr)
        if not keep:
            log("down -v")
            compose("down", "-v", "--remove-orphans", timeout=300, check=False)


@dataclass
class FleetCheck:
    """Steps 4-8 on a built image, in order; figures accumulate in `result`."""

    cfg: CheckConfig
    compose: Compose
    work: Path
    result: dict
    watch: Watch | None = None
    marks: dict[str, float] = field(default_factory=dict)
    """Host wall times of the check's events: up, first_tick, window_end, stop, start."""

    @property
    def stop_usv(self) -> int:
        return self.cfg.stop_usv if self.cfg.stop_usv >= 0 else self.cfg.n_usv - 1

    def up(self) -> None:
        """4. `up -d`, then log in from the host: the API token and the operator's credential from the secrets volume."""
        from services.transport import ZenohSettings, read_credentials

        compose, n = self.compose, self.cfg.n_usv
        log(f"up: {n} vessels, {2 * n + 4} services")
        self.marks["up"] = time.time()
        compose("up", "-d", "--no-build", timeout=900)
        self.result["up_command_s"] = round(time.time() - self.marks["up"], 1)
        wait_until(lambda: compose("exec", "-T", "router", "test", "-s", f"{SECRETS}/operator.cred", check=False).returncode == 0, 120, "init's credentials")
        cred = self.work / "operator.cred"
        cred.write_text(compose.read_secret("operator.cred"))
        cred.chmod(0o600)
        self.watch = Watch(compose, "http://127.0.0.1:8000", compose.read_secret("api-token"), self.cfg)
        self.watch.start(ZenohSettings(connect=("tcp/127.0.0.1:7447",), auth=read_credentials(cred)))

    def wait_all_live(self) -> None:
        """5. Every vessel live at the shore (its beacons flow), every container healthy, the clock ticking; then the window."""
        watch, n, r, t_up = self.watch, self.cfg.n_usv, self.result, self.marks["up"]
        wait_until(lambda: all(vessel_live(watch.latest(), i) for i in range(n)), self.cfg.live_timeout_s, "the shore to show every vessel live")
        r["time_to_all_live_s"] = round(time.time() - t_up, 1)
        want = ["sim", "shore", *vessel_services(n)]
        healthy = lambda: all(self.compose.health().get(s) == "healthy" for s in want) and watch.clock_fresh()  # noqa: E731
        wait_until(healthy, self.cfg.live_timeout_s, "every container healthy", period_s=2)
        r["time_to_all_healthy_s"] = round(time.time() - t_up, 1)
        self.marks["first_tick"] = first_tick = watch.ticks[0][0]
        r["time_to_first_tick_s"] = round(first_tick - t_up, 1)
        log(f"all live after {r['time_to_all_live_s']} s, all healthy after {r['time_to_all_healthy_s']} s (first tick at {r['time_to_first_tick_s']} s)")
        beacons_0 = [beacons_received(watch.latest(), i) for i in range(n)]
        remaining = first_tick + self.cfg.window_s - time.time()
        if remaining > 0:
            log(f"counting decisions for {remaining:.0f} s more (window {self.cfg.window_s:.0f} s from the first tick)")
            time.sleep(remaining)
        self.marks["window_end"] = time.time()
        r["beacons_received_since_all_live"] = [beacons_received(watch.latest(), i) - beacons_0[i] for i in range(n)]
        r["health_at_window_end"] = self.compose.health()

    def stop_and_recover(self) -> None:
        """7. Stop one vessel's policy: the sim must hold it, the shore must notice, and it must come back."""
        watch, usv, cfg = self.watch, self.stop_usv, self.cfg
        policy = f"policy-{usv}"
        log(f"stopping {policy} for {cfg.outage_s:.0f} s")
        self.marks["stop"] = time.time()
        self.compose("stop", policy, timeout=120)
        stopped = time.time()
        seen_down, states = False, set()
        while time.time() - stopped < cfg.outage_s:
            v = next((v for v in (watch.latest() or {}).get("vessels", []) if v["usv"] == usv), None)
            if v is not None:
                states.add(v["state"])
                seen_down |= not v["processes"].get("policy", {}).get("up", True)
            time.sleep(1)
        self.marks["start"] = t_start = time.time()
        received = beacons_received(watch.latest(), usv)
        self.compose("start", policy, timeout=120)
        # Live again on beacons heard since: the count moved (it restarts from 0 when a new episode resets the picture).
        back = lambda: vessel_live(watch.latest(), usv) and beacons_received(watch.latest(), usv) != received  # noqa: E731
        try:  # the shore not seeing it again is a finding, not a reason to skip the rest
            shore_s = wait_until(back, cfg.recover_timeout_s, f"the shore to see vessel {usv} live again")
        except CheckError:
            shore_s = None
        wait_until(lambda: self.compose.health().get(policy) == "healthy", cfg.recover_timeout_s, f"{policy} healthy again", period_s=2)
        self.result["stop_test"] = {
            "service": policy, "outage_s": round(t_start - self.marks["stop"], 1), "stop_command_s": round(stopped - self.marks["stop"], 1),
            "shore_saw_policy_down": seen_down, "shore_states_during_outage": sorted(states),
            "recovery_s_shore_live": round(shore_s, 1) if shore_s is not None else None, "recovery_s_healthy": round(time.time() - t_start, 1),
        }
        log(f"{policy}: shore saw it down: {seen_down}, states {sorted(states)}; live again at the shore after {shore_s} s")
        time.sleep(10)  # some ticks after recovery, to see the vessel deciding again

    def train(self) -> None:
        """8. Stop the sim (it closes its recording), train on the recording; without the sim, health must fail."""
        n = self.cfg.n_usv
        sim_stop = time.time()
        self.compose("stop", "sim", timeout=120)
        log("sim stopped; training on its recording")
        t0 = time.time()
        res = self.compose(
            "--profile", "train", "run", "--rm", "-T", "trainer",
            "python", "-m", "services.fleet", "train", "--scenario", "complex", "--agent", "ggt", "--mixer", "qmix",
            "--n-envs", "1", "--budget-steps", str(self.cfg.train_steps), "--shards", "/data/fleet.mcap", "--out", "/data/train-check",
            "--no-publish", "--no-tensorboard", "--quiet", "--eval-episodes", "0", "--fresh",
            "--set", "algorithm.learning_starts=8", "--set", "task.shards=false", *(("--set", f'task.overrides={{"n_usv": "{n}"}}') if n != 8 else ()),
            timeout=1800, check=False,
        )  # fmt: skip
        (self.work / "train.log").write_text(res.stdout + res.stderr)
        summary = _last_json(res.stdout) or {}
        pre = re.search(r"preloaded (\d+) transitions from (\d+) shard", res.stdout + res.stderr)
        self.result["trainer"] = {
            "exit": res.returncode, "wall_s": round(time.time() - t0, 1), "updates": summary.get("updates"),
            "env_steps": summary.get("env_steps"), "preloaded_transitions": int(pre.group(1)) if pre else None,
        }
        log(f"trainer: exit {res.returncode}, {summary.get('updates')} updates, preloaded {self.result['trainer']['preloaded_transitions']}")
        want_down = [*vessel_services(n), "shore"]
        left = sim_stop + self.cfg.unhealthy_wait_s - time.time()
        try:
            wait_until(lambda: all(self.compose.health().get(s) == "unhealthy" for s in want_down), max(left, 1.0), "health to fail without the sim", period_s=3)
        except CheckError:
            pass  # reported below: the verdict names what stayed healthy
        self.result["health_after_sim_stopped"] = {s: h for s, h in self.compose.health().items() if s in want_down}

    def figures(self) -> None:
        """6. Decisions on time and the stopped vessel's holds, from the recording (copied out of the stopped sim)."""
        n, usv, m, r = self.cfg.n_usv, self.stop_usv, self.marks, self.result
        rec = self.work / "fleet.mcap"
        sh(["docker", "cp", f"{self.compose.containers()['sim']}:/data/fleet.mcap", str(rec)])
        applied = read_applied(rec)
        walls = tick_walls(self.watch.ticks)
        shares, n_ticks = on_time_shares(applied, walls, m["first_tick"], m["first_tick"] + self.cfg.window_s, n)
        steady, n_steady = on_time_shares(applied, walls, m["first_tick"], m["stop"], n)
        wall = lambda a: walls.get((a["episode"], a["step"]), -1.0)  # noqa: E731
        outage = [a for a in applied if m["stop"] <= wall(a) < m["start"]]
        first_decision = min((wall(a) for a in applied if wall(a) >= m["start"] and a["source"][usv] == "policy"), default=None)
        others = [i for i in range(n) if i != usv]
        r["on_time"] = {
            "window_s": self.cfg.window_s, "ticks": n_ticks, "share_per_vessel": [round(s, 4) for s in shares],
            "min_share": round(min(shares), 4), "target": self.cfg.on_time_target, "pass": bool(n_ticks and min(shares) >= self.cfg.on_time_target),
            "until_stop_test": {"ticks": n_steady, "share_per_vessel": [round(s, 4) for s in steady]},
            "ticks_recorded": len(applied), "ticks_heard": len(walls),
        }
        r["stop_test"] |= {
            "ticks_during_outage": len(outage),
            "held_ticks": sum(a["source"][usv] == "hold" for a in outage),
            "kept_ticks": sum(a["source"][usv] == "kept" for a in outage),
            "others_on_time_during_outage": round(sum(a["source"][i] == "policy" for a in outage for i in others) / max(1, len(outage) * len(others)), 4),
            "recovery_s_first_decision": round(first_decision - m["start"], 1) if first_decision is not None else None,
        }
        timeline = [
            {"t_s": round(t - m["start"], 1), "state": v["state"], "age_s": v["age_s"], "link": v["link"], "processes": v["processes"]}
            for t, f in self.watch.fleet if t >= m["stop"] - 5 for v in f["vessels"] if v["usv"] == usv
        ]  # fmt: skip
        (self.work / "stopped_vessel_at_shore.json").write_text(json.dumps(timeline, indent=1))
        r["memory"] = {"peak_total_mb": round(self.watch.mem_total_mb), "peak_by_service_mb": {k: round(v) for k, v in sorted(self.watch.mem_peak_mb.items())}}
        r["cpu_mean_pct_by_service"] = {k: round(sum(v) / len(v), 1) for k, v in sorted(self.watch.cpu_pct.items()) if v}
        r["shore_api_errors"] = self.watch.api_errors


def _last_json(text: str) -> dict | None:
    start = text.rfind("\n{")
    start = start + 1 if start >= 0 else text.find("{")
    try:
        return json.loads(text[start:]) if start >= 0 else None
    except ValueError:
        return None


def verdict(result: dict) -> list[str]:
    """What failed, one line each (empty = the fleet works under compose)."""
    bad = []
    if not result.get("on_time", {}).get("pass"):
        bad.append(f"decisions on time: min share {result.get('on_time', {}).get('min_share')} < {result['config']['on_time_target']}")
    st = result.get("stop_test", {})
    if not (st.get("held_ticks") or st.get("kept_ticks")):
        bad.append("the stopped policy's vessel was never held by the sim")
    if not st.get("recovery_s_first_decision"):
        bad.append("the restarted policy never decided again")
    if st.get("recovery_s_shore_live") is None:
        bad.append(f"the shore did not see vessel {st.get('service')} live again within {result['config']['recover_timeout_s']:.0f} s")
    if not (result.get("trainer", {}).get("updates") or 0) > 0:
        bad.append("the trainer did no update")
    after = result.get("health_after_sim_stopped", {})
    if any(after.get(s) == "healthy" for s in vessel_services(result["config"]["n_usv"])):
        bad.append("some perception/policy containers stayed healthy with the sim stopped (health is not function)")
    return bad


def summary_lines(r: dict) -> list[str]:
    ot, st, tr, img = r.get("on_time", {}), r.get("stop_test", {}), r.get("trainer", {}), r.get("image", {})
    shares = " ".join(f"{s:.1%}" for s in ot.get("share_per_vessel", []))
    return [
        f"engine          Docker {r['engine']['docker']}, {r['engine']['compose']}",
        f"image           {img.get('image_size_mb')} MB (FROM {img.get('base')}, build {img.get('build_s', '-')} s, user {img.get('user', '?')})",
        f"all live        {r.get('time_to_all_live_s')} s after up (all healthy {r.get('time_to_all_healthy_s')} s, first tick {r.get('time_to_first_tick_s')} s)",
        f"on time         {shares}  over {ot.get('ticks')} ticks ({ot.get('window_s')} s); min {ot.get('min_share')} (target {ot.get('target')})",
        f"beacons         {r.get('beacons_received_since_all_live')} received by the shore from all-live to the window's end",
        f"stop {st.get('service')}  held {st.get('held_ticks')} + kept {st.get('kept_ticks')} of {st.get('ticks_during_outage')} ticks; "
        f"shore saw it down: {st.get('shore_saw_policy_down')}; recovered in {st.get('recovery_s_first_decision')} s (first decision), "
        f"{st.get('recovery_s_shore_live')} s (shore live), {st.get('recovery_s_healthy')} s (healthy)",
        f"memory          peak {r.get('memory', {}).get('peak_total_mb')} MB (docker stats, all containers)",
        f"trainer         {tr.get('updates')} updates on {tr.get('preloaded_transitions')} recorded transitions in {tr.get('wall_s')} s",
        f"health w/o sim  {sorted(s for s, h in r.get('health_after_sim_stopped', {}).items() if h == 'unhealthy')} unhealthy",
    ]


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = CheckConfig()
    p.add_argument("--n-usv", type=int, default=d.n_usv, help="vessels (8 = the committed docker-compose.yml)")
    p.add_argument("--base", default=None, help=f"base image to build FROM (default {REGISTRY_BASE}, or {LOCAL_BASE} made here without a registry)")
    p.add_argument("--window-s", type=float, default=d.window_s, help="seconds of ticking over which decisions on time are counted")
    p.add_argument("--outage-s", type=float, default=d.outage_s, help="how long the stopped policy stays down")
    p.add_argument("--train-steps", type=int, default=d.train_steps, help="trainer steps (one update each)")
    p.add_argument("--skip-build", action="store_true", help="reuse the built image if there is one")
    p.add_argument("--keep", action="store_true", help="leave the fleet up at the end (default: down -v)")
    p.add_argument("--json", default=str(RESULTS), help="where to write the figures")
    p.add_argument("--work", default=None, help="folder for logs, the copied recording and the build context (default: a temp folder)")


def run(args: argparse.Namespace) -> int:
    cfg = CheckConfig(n_usv=args.n_usv, window_s=args.window_s, outage_s=args.outage_s, train_steps=args.train_steps)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="fleet-compose-"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    result: dict = {}
    try:
        run_check(cfg, args.base, work, result, keep=args.keep, skip_build=args.skip_build)
        failed = verdict(result)
    except CheckError as exc:
        print(f"fleet compose: {exc}\n(logs in {work})", file=sys.stderr)
        failed = [str(exc).split("\n", 1)[0]]
    result |= {"wall_s": round(time.monotonic() - t0, 1), "heartbeat_file": HEARTBEAT, "pass": not failed, "failures": failed}
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    if "on_time" in result:
        for line in summary_lines(result):
            print(line)
    print(("PASS" if not failed else "FAIL: " + "; ".join(failed)) + f"  ({out}, logs in {work})")
    return 0 if not failed else 1
