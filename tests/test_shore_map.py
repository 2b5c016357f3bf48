"""The viser map: scene contents without a browser, then a real headless Chromium that renders it offline."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from services.shore_station.access import Gate
from services.shore_station.map import AlarmBook, ShoreMap, coverage_image, vessel_table_html
from tests.e2e import wait_for
from tests.shore_map_browser import (
    HUES,
    MIN_STATE_PIXELS,
    TOKEN,
    Chromium,
    layers,
    render_station_map,
    shoot_when_drawn,
    state_pixels,
    station_with_states,
)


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
        for name in ("/usv/0/hull", "/usv/2/circle", "/usv/1/label", "/chart/sea", "/chart/quay/south", "/chart/grid",
                     "/chart/scale/0", "/truth/obstacles"):  # fmt: skip
            assert name in names
        assert "ggt-v1" in m.html_table.content and "STALE" in m.html_table.content
        assert not m.vessels[2]["disc"].visible  # a lost vessel's huge circle is an outline, not a fill
        kinds = [kind for _, _, kind, _ in m.alarms.entries]
        assert kinds == ["LOST"]  # STALE is on the map and in the row, not in the alarm list
    finally:
        m.close()


def test_sea_layer_is_deep_blue_where_unsurveyed_and_pale_where_covered():
    grid = np.zeros((3, 4), bool)
    grid[0, 1] = True  # row 0 is the south edge
    img = coverage_image(grid, cell_px=2)
    assert img.shape == (6, 8, 3)
    assert img[0, 2].tolist() != img[0, 0].tolist() and img[5, 7].tolist() == img[0, 0].tolist()


def test_alarm_list_is_newest_first_and_names_the_vessel():
    st, wall = station_with_states()
    book = AlarmBook()
    views = st.picture.vessels(st.now(wall.t))
    book.observe(60.0, views, [{"t_s": 61.0, "phase": "start", "kind": "link_cut", "usv": 0}])
    assert book.entries[0][2] == "FAULT" and book.entries[0][1] == 0
    assert {e[2] for e in book.entries} == {"FAULT", "LOST"}
    book.observe(62.0, views, [{"t_s": 61.0, "phase": "start", "kind": "link_cut", "usv": 0}])
    assert len(book.entries) == 2  # nothing new: no repeats


def test_vessel_rows_escape_what_a_vessel_reports():
    st, wall = station_with_states()
    views = st.picture.vessels(st.now(wall.t))
    html = vessel_table_html(views, {}, selected=1)
    assert html.count("<tr") == 1 + 2 * len(views) and "overflow-y:auto" in html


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
    shot = render_station_map((1280, 800))
    cv2.imwrite(str(tmp_path / "shore_map.png"), shot.image_bgr)
    assert shot.connected, "the page never opened viser's websocket"
    for state in HUES:
        assert state_pixels(shot.image_bgr, state) > MIN_STATE_PIXELS, f"no {state} vessel drawn in the screenshot"
    seen = layers(shot.image_bgr)
    assert seen["unsurveyed"] > 50_000 and seen["surveyed"] > 1_000 and seen["land"] > 10_000, seen
    assert "Software WebGL rendering detected" not in shot.text
    for u, state in enumerate(("LIVE", "STALE", "LOST")):
        assert f"{u}\t{state}" in shot.text, f"usv {u}'s row is not in the panel:\n{shot.text}"
    foreign = [u for u in shot.requested if not u.startswith(("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:"))]
    assert shot.requested and not foreign, f"the map fetched from outside the station: {foreign}"


@pytest.mark.browser
def test_clicking_a_hull_selects_that_vessel_and_hold_goes_to_it(tmp_path):
    st, wall = station_with_states()
    m = ShoreMap(st, port=0, wall=wall, gate=Gate(TOKEN))
    m.update(force=True)
    stop = threading.Event()

    def station_loop() -> None:  # the service loop's part: redraw when something changed
        while not stop.wait(0.1):
            m.update()

    loop = threading.Thread(target=station_loop, daemon=True)
    loop.start()
    try:
        with Chromium(1280, 800) as b:
            b.open(f"{m.url}/?token={TOKEN}")
            shot = shoot_when_drawn(b, timeout_s=40)
            cv2.imwrite(str(tmp_path / "before_click.png"), shot)
            hsv = cv2.cvtColor(shot, cv2.COLOR_BGR2HSV).astype(int)
            lo, hi = HUES["stale"]
            ys, xs = np.nonzero((hsv[..., 0] >= lo) & (hsv[..., 0] <= hi) & (hsv[..., 1] > 150) & (hsv[..., 2] > 80))
            assert len(xs) > MIN_STATE_PIXELS, "the stale vessel is not drawn"
            x, y = int(np.median(xs)), int(np.median(ys))  # inside usv 1's uncertainty disc
            for kind in ("mousePressed", "mouseReleased"):
                b.call("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, "button": "left", "clickCount": 1})
            assert wait_for(lambda: m.selected == 1, 15), f"a click at ({x}, {y}) did not select usv 1"
            assert wait_for(lambda: "usv 1 STALE · last fix" in b.text(), 15), b.text()
            b.eval("[...document.querySelectorAll('button')].find(e => e.innerText.trim() === 'Hold').click()")
            assert wait_for(lambda: any(c["usv"] == 1 and c["command"] == "hold" for c in st.commands), 15)
    finally:
        stop.set()
        loop.join(timeout=5)
        m.close()


def test_a_taken_map_port_is_an_error_not_a_silent_move():
    import socket

    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        st, wall = station_with_states()
        with pytest.raises(OSError, match=f"map port {port}"):
            ShoreMap(st, port=port, wall=wall)


def test_shield_vetoes_and_low_energy_are_listed_once_a_minute_not_every_status():
    from dataclasses import replace

    from protocol.beacon import Alarm

    st, wall = station_with_states()
    v0 = st.picture.vessels(st.now(wall.t))[0]
    book = AlarmBook(repeat_s=60.0)
    for k, t in enumerate(range(0, 100, 10)):  # a status every 10 s, 3 more vetoes each, low energy throughout
        alarms = Alarm.LOW_ENERGY | Alarm.SONAR_STALE if k % 2 else Alarm.LOW_ENERGY
        status = replace(v0.status, vetoes_total=3 * (k + 1), alarms=alarms, energy_frac=0.1)
        book.observe(float(t), [replace(v0, status=status)], [])
    kinds = [(t, kind) for t, _, kind, _ in book.entries]
    assert [t for t, kind in kinds if kind == "SHIELD_VETO"] == [60.0, 0.0]
    assert [t for t, kind in kinds if kind == "LOW_ENERGY"] == [0.0]  # still set: listed when it first appeared
    assert not any(kind == "SONAR_STALE" for _, kind in kinds)  # routine stream flags stay in the row
    assert book.entries[0][3].startswith("18 action(s)")  # the vetoes since the last line: 21 - 3
