"""A small process supervisor: start the topology, restart what crashes, stop all cleanly.

Like a systemd unit set in miniature: each child runs in its own process group with its
log in `<log_dir>/<name>.log` (rotated at `LOG_MAX_BYTES`, `LOG_BACKUPS` old files kept, so a
child flooding its output cannot fill the disk); a child that exits while the fleet is up is
restarted with exponential back-off (unless its spec says not to: the sim's exit ends the run).
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from services.fleet.topology import ProcessSpec

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child: get SIGTERM if the supervisor dies, so a killed `fleet up` leaves no orphans."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


def _child_setup(nice: int | None) -> Callable[[], None]:
    """The child's pre-exec: die with the parent, then take its scheduling priority (`nice`; None = the parent's)."""

    def setup() -> None:
        _die_with_parent()
        if nice is not None:
            try:
                os.setpriority(os.PRIO_PROCESS, 0, nice)
            except OSError:
                pass  # not permitted (no CAP_SYS_NICE): the child runs at the default; `Supervisor` says so

    return setup


RESTART_BACKOFF_S = (0.1, 0.5, 1.0, 2.0, 4.0, 8.0)
"""Delays before restart 1, 2, 3, ...; a child that stayed up for `HEALTHY_S` resets it."""
HEALTHY_S = 20.0
DEPENDENT_START_S = 0.5
"""A vessel's processes waiting out a back-off start this soon after their vessel router (re)starts."""
STOP_GRACE_S = 6.0
"""SIGTERM, then SIGKILL after this long: services close their Zenoh sessions in well under it."""
LOG_MAX_BYTES = 5_000_000
"""A child's log rolls over at this size: hours of ordinary output, seconds of a flood."""
LOG_BACKUPS = 3
"""Rolled-over logs kept per child (`<name>.log.1` is the newest)."""


class RotatingLog:
    """Append-only byte log that rolls over at `max_bytes` (`name.log` → `name.log.1` → ... → dropped)."""

    def __init__(self, path: Path, max_bytes: int = LOG_MAX_BYTES, backups: int = LOG_BACKUPS) -> None:
        self.path, self.max_bytes, self.backups = Path(path), int(max_bytes), int(backups)
        self._f = open(self.path, "ab", buffering=0)
        self._lock = threading.Lock()

    def write(self, data: bytes) -> None:
        with self._lock:
            if self._f.tell() + len(data) > self.max_bytes and self._f.tell() > 0:
                self._roll()
            self._f.write(data)

    def _roll(self) -> None:
        self._f.close()
        for k in range(self.backups - 1, 0, -1):
            older = self.path.with_name(f"{self.path.name}.{k}")
            if older.exists():
                older.replace(self.path.with_name(f"{self.path.name}.{k + 1}"))
        if self.backups > 0:
            self.path.replace(self.path.with_name(f"{self.path.name}.1"))
        else:
            self.path.unlink(missing_ok=True)
        self._f = open(self.path, "ab", buffering=0)

    def close(self) -> None:
        with self._lock:
            self._f.close()


def _pump(fd: int, log: RotatingLog) -> None:
    """Copy a child's output into its log until the child closes it (exits)."""
    try:
        while chunk := os.read(fd, 65536):
            log.write(chunk)
    finally:
        os.close(fd)
        log.close()


@dataclass
class Child:
    spec: ProcessSpec
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    restarts_in_row: int = 0
    suspended: bool = False
    next_start_at: float = 0.0
    exit_codes: list[int] = field(default_factory=list)


class Supervisor:
    """Run a list of process specs; `run_until(stop_condition)` blocks while supervising."""

    def __init__(
        self,
        specs: list[ProcessSpec],
        python: str,
        log_dir: Path,
        env: dict[str, str] | None = None,
        on_event: Callable[[str], None] = print,
        child_env: Callable[[ProcessSpec], dict[str, str]] | None = None,
        nice: dict[str, int] | None = None,
    ) -> None:
        self.children = {s.name: Child(s) for s in specs}
        self.python = python
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ if env is None else env)
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        self.env.setdefault("OMP_NUM_THREADS", "1")
        self.env.setdefault("OPENBLAS_NUM_THREADS", "1")
        self.env.setdefault("MALLOC_ARENA_MAX", "2")  # glibc's per-thread arenas cost a vessel process ~20 MB of RSS for nothing
        self.on_event = on_event
        self.child_env = child_env
        """Extra variables per child (its own credentials file: each process gets only its own)."""
        self.nice = dict(nice or {})
        """Scheduling priority per process kind (`ProcessSpec.kind` -> nice); a kind not named keeps the supervisor's."""
        self.stopping = threading.Event()
        self.events: list[tuple[float, str, str]] = []
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle
    def start_all(self) -> None:
        for child in self.children.values():
            self._start(child)

    def _start(self, child: Child) -> None:
        log = RotatingLog(self.log_dir / f"{child.spec.name}.log")
        log.write(f"\n=== start {time.strftime('%H:%M:%S')} (restart {child.restarts}) ===\n".encode())
        env = dict(self.env, FLEET_PROCESS=child.spec.name, **(self.child_env(child.spec) if self.child_env else {}))
        read_fd, write_fd = os.pipe()
        try:
            child.proc = subprocess.Popen(
                child.spec.argv(self.python),
                stdout=write_fd,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,
                preexec_fn=_child_setup(self.nice.get(child.spec.kind)),
            )
        except BaseException:
            os.close(read_fd)
            log.close()
            raise
        finally:
            os.close(write_fd)
        threading.Thread(target=_pump, args=(read_fd, log), name=f"log-{child.spec.name}", daemon=True).start()
        child.started_at = time.monotonic()
        self._event(child.spec.name, f"started pid {child.proc.pid}")
        if child.spec.kind == "router":
            self._wake_dependents(child.spec.name, child.spec.usv, child.started_at)

    def _wake_dependents(self, router: str, usv: int | None, now: float) -> None:
        """A router is back: the processes behind it (its vessel's; all of them for a host router, `usv` None)
        that failed while it was down restart now, back-off reset.

        Without this a process killed during a router outage fails every retry (nothing to
        connect to), climbs the back-off ladder to 8 s, and stays down that long after the
        router returns (the soak's longest blind runs)."""
        for other in self.children.values():
            behind = usv is None or other.spec.usv == usv
            if other.proc is None and behind and other.spec.kind != "router" and not other.suspended:
                if other.next_start_at > now + DEPENDENT_START_S:
                    other.next_start_at = now + DEPENDENT_START_S
                    self._event(
                        other.spec.name,
                        f"{router} is back: restarting in {DEPENDENT_START_S:.1f} s, back-off reset",
                    )
                other.restarts_in_row = 0

    def _event(self, name: str, what: str) -> None:
        with self._lock:
            self.events.append((time.time(), name, what))
        self.on_event(f"[fleet] {name}: {what}")

    def poll(self) -> str | None:
        """One supervision pass; returns the name of a non-restartable child that exited."""
        now = time.monotonic()
        ended = None
        for child in self.children.values():
            if child.proc is None:
                if not self.stopping.is_set() and not child.suspended and now >= child.next_start_at:
                    self._start(child)
                continue
            code = child.proc.poll()
            if code is None:
                continue
            child.exit_codes.append(code)
            child.proc = None
            if not child.spec.restart:
                self._event(child.spec.name, f"exited with code {code}")
                ended = child.spec.name
                continue
            if self.stopping.is_set() or child.suspended:
                continue
            if now - child.started_at > HEALTHY_S:
                child.restarts_in_row = 0
            delay = RESTART_BACKOFF_S[min(child.restarts_in_row, len(RESTART_BACKOFF_S) - 1)]
            child.restarts_in_row += 1
            child.restarts += 1
            child.next_start_at = now + delay
            self._event(
                child.spec.name, f"exited with code {code}; restarting in {delay:.1f} s (restart #{child.restarts})"
            )
        return ended

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Fault injection: kill one child (the supervisor restarts it)."""
        child = self.children[name]
        if child.proc is not None:
            self._event(name, f"fault injection: signal {sig}")
            os.killpg(child.proc.pid, sig)

    def suspend(self, name: str) -> None:
        """Fault injection: kill one child and keep it down until `resume`."""
        child = self.children[name]
        child.suspended = True
        if child.proc is not None:
            self._event(name, "fault injection: stopped (held down)")
            os.killpg(child.proc.pid, signal.SIGKILL)

    def resume(self, name: str) -> None:
        child = self.children[name]
        child.suspended = False
        child.next_start_at = 0.0
        self._event(name, "fault cleared: starting again")

    def run_until(self, should_stop: Callable[[], bool], period_s: float = 0.2) -> str:
        """Supervise until `should_stop()`, a stop request, or a non-restartable child ends."""
        while not self.stopping.is_set():
            ended = self.poll()
            if ended is not None:
                return f"{ended} exited"
            if should_stop():
                return "stop condition"
            time.sleep(period_s)
        return "stop requested"

    def stop_all(self) -> None:
        self.stopping.set()
        live = [c for c in self.children.values() if c.proc is not None and c.proc.poll() is None]
        for c in live:
            try:
                os.killpg(c.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + STOP_GRACE_S
        for c in live:
            try:
                c.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._event(c.spec.name, "did not stop on SIGTERM; killing")
                try:
                    os.killpg(c.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                c.proc.wait(timeout=5)
        for c in self.children.values():
            if c.proc is not None:
                c.exit_codes.append(c.proc.returncode)
                c.proc = None

    def summary(self) -> dict[str, dict]:
        return {
            name: {
                "restarts": c.restarts,
                "exit_codes": c.exit_codes,
                "running": c.proc is not None and c.proc.poll() is None,
            }
            for name, c in self.children.items()
        }
