"""The operator's web map (viser): the harbour in local ENU, vessels as the shore sees them.

Drawn top-down, no tiles: harbour bounds, each vessel as a hull triangle at its dead-reckoned
position and heading with its beacon trail and uncertainty circle, coloured and labelled by
state (live / STALE / LOST), the shore's coverage heat map, and an optional ground-truth
overlay (obstacles, true positions). The side panel shows link health and the bundle per
vessel and sends hold / resume / return through the downlink. viser serves its prebuilt
client from the package, so the map works offline.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import viser

from services.shore_station.link import FaultEvent
from services.shore_station.picture import VesselView
from services.shore_station.station import Station

STATE_RGB = {
    "live": (30, 200, 90),
    "stale": (255, 150, 0),
    "lost": (230, 30, 30),
    "unknown": (150, 150, 150),
}
SEA_RGB = (40, 95, 170)
COVERED_RGBA = (70, 150, 230, 110)
TRUTH_RGB = (255, 255, 255)
OBSTACLE_RGB = (255, 80, 200)


@dataclass(frozen=True)
class MapConfig:
    """Look and pace of the map."""

    update_hz: float = 2.0
    """Scene refresh rate: beacons come at 1 Hz, so 2 Hz shows each within half a second."""
    heatmap_hz: float = 0.5
    """Coverage image refresh: a PNG per refresh, the heaviest message the map sends."""
    trail_points: int = 120
    """Trail length drawn per vessel (2 min at 1 Hz)."""


def _ring(n: int = 48) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n + 1)
    p = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    return np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)  # (n, 2, 3)


def _colors(rgb: tuple[int, int, int], n: int) -> np.ndarray:
    return np.broadcast_to(np.array(rgb, np.uint8), (n, 2, 3)).copy()


def _yaw(heading: float) -> tuple[float, float, float, float]:
    return (math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2))


class ShoreMap:
    """A viser server drawing `station`'s picture; call `update(wall_s)` from the station loop."""

    def __init__(
        self,
        station: Station,
        host: str = "127.0.0.1",
        port: int = 8080,
        wall: Callable[[], float] = time.monotonic,
        config: MapConfig | None = None,
    ) -> None:
        self.station = station
        self.wall = wall
        self.config = config or MapConfig()
        self.host, self.port = host, port
        self.server = viser.ViserServer(host=host, port=port, label="USV fleet - shore station", verbose=False)
        self.shown_log: deque[tuple[int, float, float]] | None = None
        pc = station.config.picture
        self.w, self.h = pc.harbour_w_m, pc.harbour_h_m
        self.hull_m = max(self.w, self.h) / 40.0
        self._last_scene = -math.inf
        self._last_heat = -math.inf
        self._heat_sum = -1
        self._shown: dict[int, tuple] = {}
        self._fix_shown: dict[int, float | None] = {}
        self._build_scene()
        self._build_gui()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.server.get_port()}"

    def close(self) -> None:
        self.server.stop()

    # ---------------------------------------------------------------- static scene
    def _build_scene(self) -> None:
        s = self.server.scene
        s.set_up_direction("+z")
        self.server.gui.configure_theme(control_width="large")
        s.configure_environment_map(None)  # no HDRI: a flat map needs no reflections, and software GL loads it slowly
        s.configure_default_lights(cast_shadow=False)  # shadows on a flat chart are only artefacts
        w, h = self.w, self.h
        cam = self.server.initial_camera
        cam.position = (w / 2, h / 2 - 0.01 * h, 1.05 * max(w, h))
        cam.look_at = (w / 2, h / 2, 0.0)
        cam.up = (0.0, 1.0, 0.0)
        cam.far = 10 * max(w, h)
        s.add_box("/harbour/sea", dimensions=(w, h, 0.2), position=(w / 2, h / 2, -0.2), color=SEA_RGB)
        corners = np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], np.float32)
        edges = np.stack([corners, np.roll(corners, -1, axis=0)], axis=1)
        s.add_line_segments("/harbour/bounds", edges, colors=(255, 255, 255), thickness=2.0, thickness_units="screen")
        s.add_label("/harbour/origin", f"(0, 0)  {w:.0f} m x {h:.0f} m, x east, y north", position=(0, -0.03 * h, 0.5))
        self.heat = s.add_image("/coverage", np.zeros((2, 2, 4), np.uint8), w, h, position=(w / 2, h / 2, 0.05))
        self.truth_points = s.add_line_segments(
            "/truth/usv", np.zeros((1, 2, 3), np.float32), colors=TRUTH_RGB, thickness=1.5, thickness_units="screen",
            visible=False,
        )  # fmt: skip
        self.truth_obstacles = s.add_line_segments(
            "/truth/obstacles", np.zeros((1, 2, 3), np.float32), colors=OBSTACLE_RGB, thickness=1.5,
            thickness_units="screen", visible=False,
        )  # fmt: skip
        L = self.hull_m
        hull = np.array([[L, 0, 0.3], [-0.6 * L, 0.5 * L, 0.3], [-0.6 * L, -0.5 * L, 0.3]], np.float32)
        faces = np.array([[0, 1, 2]], np.uint32)
        self.vessels: dict[int, dict] = {}
        for u in range(self.station.n_usv):
            self.vessels[u] = {
                "hull": s.add_mesh_simple(f"/usv/{u}/hull", hull, faces, color=STATE_RGB["unknown"], side="double",
                                          visible=False, cast_shadow=False, receive_shadow=False),
                "circle": s.add_line_segments(f"/usv/{u}/circle", _ring(), colors=STATE_RGB["unknown"], thickness=2.5,
                                              thickness_units="screen", visible=False),
                "trail": s.add_line_segments(f"/usv/{u}/trail", np.zeros((1, 2, 3), np.float32),
                                             colors=STATE_RGB["unknown"], thickness=2.0, thickness_units="screen",
                                             visible=False),
                "label": s.add_label(f"/usv/{u}/label", f"usv {u}", visible=False, anchor="bottom-left"),
            }  # fmt: skip

    def _build_gui(self) -> None:
        g = self.server.gui
        self.md_summary = g.add_markdown("**Shore station** — waiting for beacons")
        self.truth_toggle = g.add_checkbox("Ground-truth overlay", initial_value=False, hint="obstacles and true positions")
        with g.add_folder("Command a vessel"):
            self.pick = g.add_dropdown("Vessel", [f"usv {u}" for u in range(self.station.n_usv)] or ["none"])
            for label, name in (("Hold", "hold"), ("Resume", "resume"), ("Return to start", "return")):
                g.add_button(label).on_click(lambda _e, n=name: self._command(n))
            g.add_button("Cut link 30 s").on_click(lambda _e: self._fault(cut_s=30.0))
            g.add_button("Restore link").on_click(lambda _e: self._fault(restore=True))
            self.md_cmd = g.add_markdown("")
        with g.add_folder("Link health and bundle"):
            self.md_table = g.add_markdown("")

    def _picked(self) -> int | None:
        v = str(self.pick.value)
        return int(v.split()[1]) if v.startswith("usv ") else None

    def _command(self, name: str) -> None:
        u = self._picked()
        if u is None:
            return
        rec = self.station.command(u, name, self.wall())
        self.md_cmd.content = f"sent **{name}** to usv {u} (seq {rec['seq']}, t = {rec['sent_s']:.0f} s)"

    def _fault(self, cut_s: float | None = None, restore: bool = False) -> None:
        u = self._picked()
        if u is None:
            return
        self.station.fault(FaultEvent(at_s=0.0, usv=u, cut_s=cut_s, restore=restore), self.wall())
        self.md_cmd.content = f"usv {u}: link {'restored' if restore else f'cut for {cut_s:.0f} s'}"

    # ---------------------------------------------------------------- refresh
    def update(self, wall_s: float | None = None, force: bool = False) -> bool:
        """Redraw what changed, at most `update_hz`; True when the scene was refreshed."""
        wall_s = self.wall() if wall_s is None else wall_s
        if not force and wall_s - self._last_scene < 1.0 / self.config.update_hz:
            return False
        self._last_scene = wall_s
        st = self.station
        with st.lock:
            t = st.clock.now(wall_s)
            views = st.picture.vessels(t, with_trail=True)
            grid = st.picture.grid.copy() if force or wall_s - self._last_heat >= 1 / self.config.heatmap_hz else None
            cov = st.picture.coverage()
            truth = st.truth
        with self.server.atomic():
            for v in views:
                if v.usv in self.vessels:
                    self._draw_vessel(v, wall_s)
            if grid is not None and int(grid.sum()) != self._heat_sum:
                self._last_heat = wall_s
                self._heat_sum = int(grid.sum())
                img = np.zeros((*grid.shape, 4), np.uint8)
                img[grid] = COVERED_RGBA
                self.heat.image = img  # viser puts image row 0 at -y: grid row 0 (south) stays south
            self._draw_truth(truth)
        self._draw_panel(t, views, cov)
        return True

    def _draw_vessel(self, v: VesselView, wall_s: float) -> None:
        h = self.vessels[v.usv]
        if v.x is None:
            return
        rgb = STATE_RGB[v.state]
        text = f"usv {v.usv}" if v.state == "live" else f"usv {v.usv} {v.state.upper()} {v.age_s:.0f} s"
        key = (round(v.x, 1), round(v.y, 1), round(v.heading or 0.0, 2), round(v.radius_m, 1), v.state, text, v.fix_s)
        if self._shown.get(v.usv) == key:
            return
        first = v.usv not in self._shown
        self._shown[v.usv] = key
        pos = (v.x, v.y, 0.0)
        h["hull"].position, h["hull"].wxyz, h["hull"].color = pos, _yaw(v.heading or 0.0), rgb
        h["circle"].position, h["circle"].scale, h["circle"].colors = pos, v.radius_m, _colors(rgb, 48)
        h["label"].position, h["label"].text = (v.x + self.hull_m, v.y + self.hull_m, 1.0), text
        if v.trail_xy is not None and len(v.trail_xy) >= 2:
            xy = v.trail_xy[-self.config.trail_points :]
            p = np.concatenate([xy, np.full((len(xy), 1), 0.2, np.float32)], axis=1)
            h["trail"].points = np.stack([p[:-1], p[1:]], axis=1)
            h["trail"].colors = _colors(rgb, len(p) - 1)
            h["trail"].visible = True
        if first:
            for part in ("hull", "circle", "label"):
                h[part].visible = True
        if self.shown_log is not None and self._fix_shown.get(v.usv) != v.fix_s:
            self.shown_log.append((v.usv, v.fix_s, wall_s))
        self._fix_shown[v.usv] = v.fix_s

    def _draw_truth(self, truth) -> None:
        on = bool(self.truth_toggle.value) and truth is not None
        self.truth_points.visible = on
        self.truth_obstacles.visible = on
        if not on:
            return
        usv = np.asarray(truth.usv, np.float32)
        if len(usv):  # a small white cross at each true position
            d = 0.6 * self.hull_m
            cross = np.array([[[-d, -d, 0], [d, d, 0]], [[-d, d, 0], [d, -d, 0]]], np.float32)
            centre = np.concatenate([usv[:, :2], np.full((len(usv), 1), 0.6, np.float32)], axis=1)
            self.truth_points.points = (cross[None] + centre[:, None, None, :]).reshape(-1, 2, 3)
            self.truth_points.colors = _colors(TRUTH_RGB, 2 * len(usv))
        obs = np.asarray(truth.obstacles, np.float32)
        if len(obs):
            centre = np.concatenate([obs[:, :2], np.full((len(obs), 1), 0.4, np.float32)], axis=1)
            segs = _ring(24)[None] * obs[:, None, None, 2:3] + centre[:, None, None, :]
            self.truth_obstacles.points = segs.reshape(-1, 2, 3)
            self.truth_obstacles.colors = _colors(OBSTACLE_RGB, len(obs) * 24)

    def _draw_panel(self, t: float, views: list[VesselView], cov) -> None:
        counts = {s: sum(v.state == s for v in views) for s in STATE_RGB}
        truth = "" if cov.truth_rate is None else f" · truth {cov.truth_rate:.1%} (error {cov.rate_error:+.1%}, IoU {cov.iou:.2f})"
        self.md_summary.content = (
            f"**t = {t:.0f} s** · live {counts['live']} · stale {counts['stale']} · lost {counts['lost']}"
            f" · unknown {counts['unknown']}  \ncoverage (shore) {cov.rate:.1%}{truth}"
        )
        rows = ["| usv | state | age s | rx | lost | dup | bad | bit/s | bundle | mode | procs |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for v in views:
            c = v.counters
            age = "-" if v.age_s is None else f"{v.age_s:.0f}"
            s = v.status
            rows.append(
                f"| {v.usv} | {v.state} | {age} | {c.received} | {c.lost} | {c.duplicates} | {c.corrupt} | "
                f"{v.rx_bps:.0f}/{v.cap_bps:.0f} | {s.bundle if s else '?'} | {s.mode.name.lower() if s else '?'} | "
                f"{_procs(self.station.processes_of(v.usv))} |"
            )
        events = list(self.station.fault_events)[-4:]
        if events:
            rows.append("")
            rows.append("**faults**: " + "; ".join(f"t={e.get('t_s', 0):.0f} s {e.get('phase', '')} {e.get('kind', '')} "
                                                   f"{e.get('process') or ('usv ' + str(e.get('usv')))}" for e in events))  # fmt: skip
        self.md_table.content = "\n".join(rows)


def _procs(procs: dict[str, dict]) -> str:
    """`P✓ Q✗2`: perception / policy up or down, with restart counts (twin infrastructure view)."""
    out = []
    for name, short in (("perception", "P"), ("policy", "Q")):
        rec = procs.get(name)
        if rec is None:
            out.append(f"{short}?")
            continue
        out.append(f"{short}{'✓' if rec['up'] else '✗'}{rec['restarts'] or ''}")
    return " ".join(out)
