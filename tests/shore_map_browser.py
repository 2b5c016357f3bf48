"""The shore map in a real headless Chromium: a three-vessel station, one screenshot, state colours.

Shared by `tests/test_shore_map.py` (which asserts on the screenshot) and
`benchmarks/shore_map_figure.py` (which writes the README's figure).
"""

from __future__ import annotations

import base64
import itertools
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from websockets.sync.client import connect

from protocol.messages import Truth
from services.shore_station.fake import fed_station
from services.shore_station.map import ShoreMap

HUES = {"live": (35, 85), "stale": (10, 32), "lost": (-8, 8)}
"""OpenCV hue bands (0-180) of the state colours as rendered (lit meshes and sRGB lines shift them)."""
MIN_STATE_PIXELS = 40
"""A vessel's hull, circle and trail cover a few hundred pixels; under 40 means it was not drawn."""
RENDER_TIMEOUT_S = 40.0
"""viser fades the scene in over ~15 s in SwiftShader on two shared cores; allow well over twice that."""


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


@dataclass
class MapShot:
    """What headless Chromium saw of the map."""

    image_bgr: np.ndarray
    """The last screenshot, (H, W, 3) uint8."""
    connected: bool
    """Whether the page opened viser's websocket."""
    requested: list[str]
    """Every URL the page asked for."""


_CDP_IDS = itertools.count(1)


def _cdp(ws, method: str, params: dict | None = None) -> tuple[dict, list[dict]]:
    """One Chrome DevTools call; returns its result and the events that came before it."""
    i = next(_CDP_IDS)
    ws.send(json.dumps({"id": i, "method": method, "params": params or {}}))
    events = []
    while True:
        msg = json.loads(ws.recv(timeout=30))
        if msg.get("id") == i:
            return msg.get("result", {}), events
        events.append(msg)


def _requests(events: list[dict]) -> list[str]:
    return [e["params"]["request"]["url"] for e in events if e.get("method") == "Network.requestWillBeSent"]


def screenshot_map(m: ShoreMap) -> MapShot:
    """Open `m` in a fresh headless Chromium; shoot until every state is drawn and two frames agree."""
    profile = tempfile.mkdtemp(prefix="shore-chromium-")
    proc = subprocess.Popen(
        [chromium_path(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--enable-unsafe-swiftshader", "--no-first-run", f"--user-data-dir={profile}", "--remote-debugging-port=0",
         "--window-size=1280,900", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        port_file = Path(profile) / "DevToolsActivePort"
        deadline = time.time() + 20
        while not (port_file.exists() and port_file.read_text().strip()) and time.time() < deadline:
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        pages = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5).read())
        page = next(p for p in pages if p["type"] == "page")
        with connect(page["webSocketDebuggerUrl"], max_size=2**26) as ws:
            _cdp(ws, "Network.enable")
            _, events = _cdp(ws, "Page.navigate", {"url": m.url})
            requested = _requests(events)
            deadline = time.time() + RENDER_TIMEOUT_S
            shot, prev, connected = None, None, False
            while time.time() < deadline:
                time.sleep(1.0)
                res, events = _cdp(ws, "Page.captureScreenshot", {"format": "png"})
                requested += _requests(events)
                shot = cv2.imdecode(np.frombuffer(base64.b64decode(res["data"]), np.uint8), cv2.IMREAD_COLOR)
                was_connected, connected = connected, bool(m.server.get_clients())
                drawn = all(state_pixels(shot, s) > MIN_STATE_PIXELS for s in HUES)
                if was_connected and connected and prev is not None and np.array_equal(prev, shot) and drawn:
                    break
                prev = shot
            _, events = _cdp(ws, "Runtime.evaluate", {"expression": "1"})
            requested += _requests(events)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        shutil.rmtree(profile, ignore_errors=True)
    return MapShot(image_bgr=shot, connected=connected, requested=requested)


def render_station_map() -> MapShot:
    """The map of `station_with_states()`, truth overlay on, as headless Chromium renders it."""
    st, wall = station_with_states()
    m = ShoreMap(st, port=0, wall=wall)
    try:
        m.update(force=True)
        m.truth_toggle.value = True
        m.update(force=True)
        return screenshot_map(m)
    finally:
        m.close()
