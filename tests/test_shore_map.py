"""The viser map: scene contents without a browser, then a real headless Chromium that renders it offline."""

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
from pathlib import Path

import cv2
import numpy as np
import pytest

from protocol.messages import Truth
from services.shore_station.fake import fed_station
from services.shore_station.map import ShoreMap

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"


def _station_with_states():
    """Three vessels after 60 s: 0 live, 1 stale (cut at 54 s), 2 lost (cut at 32 s); truth attached."""
    st, wall = fed_station(n_usv=3, t_end=60.0, cuts={1: 54.0, 2: 32.0})
    true_xy = [[130 + 3 * u, 58 + 80 * u] for u in range(3)]
    truth = Truth(step=30, stamp_s=60.0, scenario="test", seed=0,
                  usv=np.array([[x, y, 0, 1.5, 1.5, 0.3, 0] for x, y in true_xy], np.float32),
                  obstacles=np.array([[150, 150, 8, 0, 0, 0], [250, 40, 5, 0, 0, 1]], np.float32),
                  coverage=np.zeros((60, 60), np.uint8), collisions=np.zeros(3, np.uint32), coverage_rate=0.0)  # fmt: skip
    st.on_truth(truth, wall.t)
    return st, wall


def test_map_scene_marks_live_stale_and_lost_vessels():
    st, wall = _station_with_states()
    states = [v.state for v in st.picture.vessels(st.now(wall.t))]
    assert states == ["live", "stale", "lost"]
    m = ShoreMap(st, port=0, wall=wall)
    try:
        assert m.update(force=True)
        labels = [m.vessels[u]["label"].text for u in range(3)]
        assert labels[0] == "usv 0" and "STALE" in labels[1] and "LOST" in labels[2]
        assert tuple(m.vessels[1]["hull"].color) == (255, 150, 0)
        radii = [float(np.atleast_1d(m.vessels[u]["circle"].scale)[0]) for u in range(3)]
        assert radii[2] > radii[0] + 20  # lost: wide uncertainty
        names = _scene_node_names(m.server)
        for name in ("/usv/0/hull", "/usv/2/circle", "/usv/1/label", "/coverage", "/harbour/bounds", "/truth/obstacles"):
            assert name in names
        assert "ggt-v1" in m.md_table.content and "stale" in m.md_table.content
    finally:
        m.close()


def _scene_node_names(server) -> set[str]:
    """Node names in viser's scene serializer output (zstd of [u64 len | msgpack | buffers])."""
    import msgspec
    import zstandard

    blob = server.get_scene_serializer().serialize()
    inner = zstandard.ZstdDecompressor().decompress(blob[8:], max_output_size=int.from_bytes(blob[:8], "little"))
    n = int.from_bytes(inner[:8], "little")
    doc = msgspec.msgpack.decode(inner[8 : 8 + n])
    return {m.get("name") for _, m in doc["messages"] if isinstance(m, dict) and m.get("name")}


_CDP_IDS = itertools.count(1)


def _cdp(ws, method, params=None):
    """One Chrome DevTools call; returns its result and the events that came before it."""
    i = next(_CDP_IDS)
    ws.send(json.dumps({"id": i, "method": method, "params": params or {}}))
    events = []
    while True:
        msg = json.loads(ws.recv(timeout=30))
        if msg.get("id") == i:
            return msg.get("result", {}), events
        events.append(msg)


HUES = {"live": (35, 85), "stale": (10, 32), "lost": (-8, 8)}
"""OpenCV hue bands (0-180) of the state colours as rendered (lit meshes and sRGB lines shift them)."""


def _state_pixels(img_bgr: np.ndarray, state: str) -> int:
    hsv = cv2.cvtColor(img_bgr, cv2.COLOR_BGR2HSV).astype(int)
    lo, hi = HUES[state]
    hue = np.where(hsv[..., 0] > 170, hsv[..., 0] - 180, hsv[..., 0])
    return int(((hue >= lo) & (hue <= hi) & (hsv[..., 1] > 150) & (hsv[..., 2] > 80)).sum())


@pytest.mark.browser
@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="needs Chromium (apt-get install chromium)")
def test_headless_chromium_renders_the_map_offline_and_sees_the_vessels(tmp_path):
    from websockets.sync.client import connect

    st, wall = _station_with_states()
    m = ShoreMap(st, port=0, wall=wall)
    m.update(force=True)
    m.truth_toggle.value = True
    m.update(force=True)
    profile = tempfile.mkdtemp(prefix="shore-chromium-")
    proc = subprocess.Popen(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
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
            requested = [e["params"]["request"]["url"] for e in events if e.get("method") == "Network.requestWillBeSent"]
            deadline = time.time() + 40
            shot, prev, connected = None, None, None
            while time.time() < deadline:
                time.sleep(1.0)
                res, ev = _cdp(ws, "Page.captureScreenshot", {"format": "png"})
                requested += [e["params"]["request"]["url"] for e in ev if e.get("method") == "Network.requestWillBeSent"]
                shot = cv2.imdecode(np.frombuffer(base64.b64decode(res["data"]), np.uint8), cv2.IMREAD_COLOR)
                if not m.server.get_clients():
                    connected = None
                elif connected is None:
                    connected = time.time()
                elif prev is not None and np.array_equal(prev, shot) and all(_state_pixels(shot, s) > 40 for s in HUES):
                    break  # viser fades the scene in (~15 s in SwiftShader): wait until two frames agree
                prev = shot
            _, ev = _cdp(ws, "Runtime.evaluate", {"expression": "1"})
            requested += [e["params"]["request"]["url"] for e in ev if e.get("method") == "Network.requestWillBeSent"]
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        m.close()
        shutil.rmtree(profile, ignore_errors=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(RESULTS / "shore_map.png"), shot)
    cv2.imwrite(str(tmp_path / "shore_map.png"), shot)
    assert connected is not None, "the page never opened viser's websocket"
    for state in HUES:
        assert _state_pixels(shot, state) > 40, f"no {state} vessel drawn in the screenshot"
    foreign = [u for u in requested if not u.startswith(("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:"))]
    assert requested and not foreign, f"the map fetched from outside the station: {foreign}"
