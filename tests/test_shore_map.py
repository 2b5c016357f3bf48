"""The viser map: scene contents without a browser, then a real headless Chromium that renders it offline."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.shore_station.map import ShoreMap
from tests.shore_map_browser import HUES, MIN_STATE_PIXELS, render_station_map, state_pixels, station_with_states


def test_map_scene_marks_live_stale_and_lost_vessels():
    st, wall = station_with_states()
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


@pytest.mark.browser
def test_headless_chromium_renders_the_map_offline_and_sees_the_vessels(tmp_path):
    shot = render_station_map()
    cv2.imwrite(str(tmp_path / "shore_map.png"), shot.image_bgr)
    assert shot.connected, "the page never opened viser's websocket"
    for state in HUES:
        assert state_pixels(shot.image_bgr, state) > MIN_STATE_PIXELS, f"no {state} vessel drawn in the screenshot"
    foreign = [u for u in shot.requested if not u.startswith(("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:"))]
    assert shot.requested and not foreign, f"the map fetched from outside the station: {foreign}"
