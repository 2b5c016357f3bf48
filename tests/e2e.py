"""Helpers for end-to-end tests: run `fleet up` as a real process tree and read what it recorded."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader

from services.transport import ZenohSettings, read_credentials
from tests.net import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class FleetRun:
    """A `fleet up` subprocess plus a poller that samples the shore API while it runs."""

    args: list[str]
    tmp: Path
    run: str
    api_port: int = field(default_factory=free_tcp_port)
    router_port: int = field(default_factory=free_tcp_port)
    samples: list[dict] = field(default_factory=list)
    output: str = ""
    code: int | None = None

    def start(self) -> None:
        cmd = [
            sys.executable, "-m", "services.fleet", "up", *self.args, "--run", self.run,
            "--router-port", str(self.router_port), "--api-port", str(self.api_port), "--map-port", "-1",
        ]
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        self._log = open(self.tmp / "fleet.log", "w+")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        self._stop = threading.Event()
        self._poller = threading.Thread(target=self._poll, daemon=True)
        self._poller.start()

    @property
    def secrets(self) -> Path:
        """Where this run's `fleet up` wrote its credentials and API token (docs/security.md)."""
        return ROOT / "runs" / self.run / "secrets"

    def login(self, identity: str = "operator", timeout_s: float = 60.0) -> ZenohSettings:
        """Settings to reach this run's router as `identity` (the operator by default), once `fleet up` wrote them."""
        path = self.secrets / f"{identity}.cred"
        if not wait_for(lambda: path.exists() and self._router_listens(), timeout_s):
            raise TimeoutError(f"fleet up wrote no {path} or its router does not listen (see {self.tmp / 'fleet.log'})")
        return ZenohSettings(connect=(f"tcp/127.0.0.1:{self.router_port}",), auth=read_credentials(path))

    def _router_listens(self) -> bool:
        with socket.socket() as s:
            return s.connect_ex(("127.0.0.1", self.router_port)) == 0

    def api_token(self) -> str:
        path = self.secrets / "api-token"
        return path.read_text().strip() if path.exists() else ""

    def _poll(self) -> None:
        while not self._stop.is_set():
            token = self.api_token()
            req = urllib.request.Request(f"http://127.0.0.1:{self.api_port}/fleet?token={token}", headers={"Authorization": f"Bearer {token}"})
            try:
                with urllib.request.urlopen(req, timeout=2) as r:
                    self.samples.append(json.loads(r.read()))
            except (OSError, ValueError):
                pass
            self._stop.wait(0.25)

    def wait(self, timeout_s: float) -> int:
        try:
            self.code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, 2)
            try:
                self.code = self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, 9)
                self.code = self.proc.wait()
        self._stop.set()
        self._poller.join(timeout=5)
        self._log.seek(0)
        self.output = self._log.read()
        self._log.close()
        return self.code

    def logs(self, name: str) -> str:
        p = ROOT / "runs" / self.run / "logs" / f"{name}.log"
        return p.read_text() if p.exists() else ""


def read_recording(path: Path) -> dict[str, list[tuple[float, dict]]]:
    """Topic -> [(log time s, JSON message)] of a fleet MCAP recording."""
    out: dict[str, list[tuple[float, dict]]] = defaultdict(list)
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding != "json":
                continue
            out[channel.topic].append((message.log_time / 1e9, json.loads(message.data)))
    return out


def wait_for(predicate, timeout_s: float, period_s: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return False
