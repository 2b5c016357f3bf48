"""The shore map in a real headless Chromium, driven over the Chrome DevTools protocol.

Shared by `tests/test_shore_map.py` (a three-vessel station), `tests/test_shore_map_live.py`
(a real `fleet up`) and `benchmarks/shore_map_figure.py` (the README's figure): screenshots at
a given window size, the page's text, and pixel counts of the map's layers.
"""

from __future__ import annotations

import base64
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from websockets.sync.client import connect

from protocol.messages import Truth
from services.shore_station.access import Gate
from services.shore_station.fake import fed_station
from services.shore_station.map import LAND_RGB, SURVEYED_RGB, UNSURVEYED_RGB, ShoreMap

HUES = {"live": (35, 85), "stale": (10, 32), "lost": (-8, 8)}
"""OpenCV hue bands (0-180) of the state colours as rendered (lit meshes and sRGB lines shift them)."""
MIN_STATE_PIXELS = 40
"""A vessel's hull, circle and trail cover a few hundred pixels; under 40 means it was not drawn."""
RENDER_TIMEOUT_S = 40.0
"""viser fades the scene in over ~15 s in SwiftShader on two shared cores; allow well over twice that."""
TOKEN = "test-map-token"
"""The token of the test stations (the live test reads the fleet's own)."""
LAYER_TOLERANCE = 12
"""Per-channel distance within which a pixel counts as a flat layer colour (the chart is unlit)."""


def chromium_path() -> str:
    """Path of Debian's Chromium; raises RuntimeError saying how to install it when it is missing."""
    path = shutil.which("chromium") or "/usr/bin/chromium"
    if not os.path.exists(path):
        raise RuntimeError(
            "headless Chromium not found (no `chromium` on PATH, no /usr/bin/chromium): "
            "install it with `apt-get install chromium` (`./fleet test` does this when run as root)"
        )
    return path


def station_with_states():
    """Three vessels after 60 s: 0 live, 1 stale (cut at 54 s), 2 lost (cut at 32 s); truth attached."""
    st, wall = fed_station(n_usv=3, t_end=60.0, cuts={1: 54.0, 2: 32.0})
    true_xy = [[130 + 3 * u, 58 + 80 * u] for u in range(3)]
    truth = Truth(step=30, stamp_s=60.0, scenario="test", seed=0,
                  usv=np.array([[x, y, 0, 1.5, 1.5, 0.3, 0] for x, y in true_xy], np.float32),
                  obstacles=np.array([[150, 150, 8, 0, 0, 0], [250, 40, 5, 0, 0, 1]], np.float32),
                  coverage=np.zeros((60, 60), np.uint8), collisions=np.zeros(3, np.uint32), coverage_rate=0.0)  # fmt: skip
    st.on_truth(truth, wall.t)
    return st, wall


def state_pixels(img_bgr: np.ndarray, state: str) -> int:
    """How many saturated pixels of `img_bgr` (H, W, 3) fall in the hue band of vessel state `state`."""
    hsv = cv2.cvtColor(img_bgr, cv2.COLOR_BGR2HSV).astype(int)
    lo, hi = HUES[state]
    hue = np.where(hsv[..., 0] > 170, hsv[..., 0] - 180, hsv[..., 0])
    return int(((hue >= lo) & (hue <= hi) & (hsv[..., 1] > 150) & (hsv[..., 2] > 80)).sum())


def layer_pixels(img_bgr: np.ndarray, rgb: tuple[int, int, int]) -> int:
    """Pixels of `img_bgr` within `LAYER_TOLERANCE` of the flat colour `rgb`."""
    target = np.array(rgb[::-1], int)
    return int((np.abs(img_bgr.astype(int) - target).max(axis=2) <= LAYER_TOLERANCE).sum())


def layers(img_bgr: np.ndarray) -> dict[str, int]:
    """Pixel counts of the chart's layers: land, unsurveyed sea, surveyed sea."""
    return {"land": layer_pixels(img_bgr, LAND_RGB), "unsurveyed": layer_pixels(img_bgr, UNSURVEYED_RGB),
            "surveyed": layer_pixels(img_bgr, SURVEYED_RGB)}  # fmt: skip


_CDP_IDS = itertools.count(1)


@dataclass
class Chromium:
    """A headless Chromium at one window size; `with Chromium(1280, 800) as b: b.open(url)`."""

    width: int = 1280
    height: int = 900
    requested: list[str] = field(default_factory=list)

    def __enter__(self) -> Chromium:
        self._profile = tempfile.mkdtemp(prefix="shore-chromium-")
        self._proc = subprocess.Popen(
            [chromium_path(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--enable-unsafe-swiftshader", "--no-first-run", f"--user-data-dir={self._profile}",
             "--remote-debugging-port=0", f"--window-size={self.width},{self.height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            port_file = Path(self._profile) / "DevToolsActivePort"
            deadline = time.time() + 20
            while not (port_file.exists() and port_file.read_text().strip()) and time.time() < deadline:
                time.sleep(0.1)
            port = int(port_file.read_text().split()[0])
            pages = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5).read())
            page = next(p for p in pages if p["type"] == "page")
            self._ws = connect(page["webSocketDebuggerUrl"], max_size=2**26)
            self.call("Network.enable")
            # The window size includes browser chrome in headless mode too: pin the viewport itself.
            self.call("Emulation.setDeviceMetricsOverride",
                      {"width": self.width, "height": self.height, "deviceScaleFactor": 1, "mobile": False})  # fmt: skip
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        if getattr(self, "_ws", None) is not None:
            self._ws.close()
        self._proc.terminate()
        self._proc.wait(timeout=10)
        shutil.rmtree(self._profile, ignore_errors=True)

    def call(self, method: str, params: dict | None = None) -> dict:
        """One DevTools call; records the URLs the page requested meanwhile."""
        i = next(_CDP_IDS)
        self._ws.send(json.dumps({"id": i, "method": method, "params": params or {}}))
        while True:
            msg = json.loads(self._ws.recv(timeout=30))
            if msg.get("method") == "Network.requestWillBeSent":
                self.requested.append(msg["params"]["request"]["url"])
            if msg.get("id") == i:
                return msg.get("result", {})

    def open(self, url: str) -> None:
        self.call("Page.navigate", {"url": url})

    def screenshot(self) -> np.ndarray:
        res = self.call("Page.captureScreenshot", {"format": "png"})
        return cv2.imdecode(np.frombuffer(base64.b64decode(res["data"]), np.uint8), cv2.IMREAD_COLOR)

    def eval(self, expression: str):
        res = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True})
        return res.get("result", {}).get("value")

    def text(self) -> str:
        return self.eval("document.body ? document.body.innerText : ''") or ""


@dataclass
class MapShot:
    """What headless Chromium saw of the map."""

    image_bgr: np.ndarray
    """The last screenshot, (H, W, 3) uint8."""
    connected: bool
    """Whether the page opened viser's websocket."""
    requested: list[str]
    """Every URL the page asked for."""
    text: str = ""
    """The page's text (document.body.innerText) at the last screenshot."""


def screenshot_map(m: ShoreMap, token: str = TOKEN, size: tuple[int, int] = (1280, 900)) -> MapShot:
    """Open `m` (with its token) in a fresh headless Chromium; shoot until every state is drawn and two frames agree."""
    with Chromium(*size) as b:
        b.open(f"{m.url}/?token={token}")
        deadline = time.time() + RENDER_TIMEOUT_S
        shot, prev, connected = None, None, False
        while time.time() < deadline:
            time.sleep(1.0)
            shot = b.screenshot()
            was_connected, connected = connected, bool(m.server.get_clients())
            drawn = all(state_pixels(shot, s) > MIN_STATE_PIXELS for s in HUES)
            if was_connected and connected and prev is not None and np.array_equal(prev, shot) and drawn:
                break
            prev = shot
        text = b.text()
        return MapShot(image_bgr=shot, connected=connected, requested=list(b.requested), text=text)


def render_station_map(size: tuple[int, int] = (1280, 900)) -> MapShot:
    """The map of `station_with_states()`, truth overlay on, as headless Chromium renders it."""
    st, wall = station_with_states()
    m = ShoreMap(st, port=0, wall=wall, gate=Gate(TOKEN))
    try:
        m.update(force=True)
        m.truth_toggle.value = True
        m.update(force=True)
        return screenshot_map(m, TOKEN, size)
    finally:
        m.close()


ROOT = Path(__file__).resolve().parents[1]


@dataclass
class LiveFleet:
    """A real `fleet up` with its map on a free port; `with LiveFleet(["--scenario", "simple"]) as f: f.map_url`."""

    args: list[str]
    run: str
    log_path: Path
    map_port: int = 0
    api_port: int = 0
    router_port: int = 0

    def __enter__(self) -> LiveFleet:
        from tests.net import free_tcp_port

        self.map_port, self.api_port, self.router_port = free_tcp_port(), free_tcp_port(), free_tcp_port()
        cmd = [sys.executable, "-m", "services.fleet", "up", *self.args, "--run", self.run,
               "--router-port", str(self.router_port), "--api-port", str(self.api_port), "--map-port", str(self.map_port)]  # fmt: skip
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        env.pop("FLEET_API_TOKEN", None)  # the fleet makes its own; this test must find it as an operator would
        self._log = open(self.log_path, "w+")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._log.close()

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text()

    def token(self) -> str | None:
        """The map token as an operator finds it: the run's secrets folder, else the URL `fleet up` or the shore printed."""
        path = ROOT / "runs" / self.run / "secrets" / "api-token"
        if path.exists() and path.read_text().strip():
            return path.read_text().strip()
        shore_log = ROOT / "runs" / self.run / "logs" / "shore.log"
        for text in (self.output(), shore_log.read_text() if shore_log.exists() else ""):
            found = re.findall(r"\?token=([A-Za-z0-9_\-]+)", text)
            if found:
                return found[-1]
        return None

    def fleet(self) -> dict | None:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{self.api_port}/fleet", timeout=2) as r:
                return json.loads(r.read())
        except (OSError, ValueError):
            return None

    def episode(self) -> int | None:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{self.api_port}/health", timeout=2) as r:
                return json.loads(r.read())["episode"]
        except (OSError, ValueError, KeyError):
            return None

    def wait_live(self, n_live: int, timeout_s: float) -> dict:
        """Wait until `n_live` vessels are live in the shore's picture; raises with the fleet's output if not."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"fleet up exited with {self.proc.returncode}:\n{self.output()[-3000:]}")
            if "shore: exited" in self.output():
                shore_log = ROOT / "runs" / self.run / "logs" / "shore.log"
                raise RuntimeError(f"the shore station crashed:\n{shore_log.read_text()[-3000:] if shore_log.exists() else ''}")
            f = self.fleet()
            if f and f["counts"]["live"] >= n_live and f["coverage"]["rate"] > 0:
                return f
            time.sleep(0.5)
        raise TimeoutError(f"{n_live} vessels never live within {timeout_s} s; last /fleet {self.fleet()}\n{self.output()[-3000:]}")

    @property
    def map_url(self) -> str:
        return f"http://127.0.0.1:{self.map_port}/?token={self.token()}"


def shoot_when_drawn(b: Chromium, timeout_s: float = RENDER_TIMEOUT_S, min_sea: int = 50_000) -> np.ndarray:
    """Screenshots until the sea layer is drawn and the panel shows vessel rows; the last one."""
    deadline = time.time() + timeout_s
    shot = None
    while time.time() < deadline:
        time.sleep(1.0)
        shot = b.screenshot()
        seen = layers(shot)
        if seen["unsurveyed"] + seen["surveyed"] > min_sea and "LIVE" in b.text():
            return shot
    return shot
