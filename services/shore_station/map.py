"""The operator's web map (viser): the harbour chart in local ENU, vessels as the shore sees them.

Drawn top-down, no tiles, everything unlit so it reads the same in software WebGL: land, the
sea shaded by the shore's coverage estimate (deep blue = still to survey, pale = surveyed),
the quays (the sim has no quay geometry, so the harbour's boundary walls are drawn as quays),
a 50 m grid with a scale bar, and each vessel as a hull triangle at its dead-reckoned position
with its beacon trail, a filled uncertainty disc and a label, coloured by state (green live,
orange STALE, red LOST). The ground-truth overlay (obstacles, true positions) is off by
default. The side panel (fixed, scrolls) has the fleet summary, a row per vessel (state, age,
link, bundle, alarms), the selected vessel's details and commands, and the alarm list, newest
first. Click a hull to select it. The page and its websocket need the station's token
(`access.Gate`, docs/architecture.md §7): viser's GUI callbacks run in this process, so the
page itself is what grants commands.
"""

from __future__ import annotations

import gc
import html
import math
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import viser
from websockets.asyncio.server import Server as WsServer
from websockets.datastructures import Headers
from websockets.http11 import Response

from protocol.beacon import Alarm
from services.shore_station.access import Gate, allowed_hosts, page_verdict
from services.shore_station.link import FaultEvent
from services.shore_station.picture import VesselView
from services.shore_station.station import Station

STATE_RGB = {
    "live": (30, 200, 90),
    "stale": (255, 150, 0),
    "lost": (230, 30, 30),
    "unknown": (150, 150, 150),
}
UNSURVEYED_RGB = (22, 58, 120)
"""Deep blue: water the shore has no beacon trail over yet, the part still to survey."""
SURVEYED_RGB = (150, 205, 230)
"""Pale blue: covered by some vessel's swath, as the shore estimates it from the beacons."""
LAND_RGB = (226, 221, 205)
QUAY_RGB = (95, 95, 100)
GRID_RGB = (120, 150, 190)
TRUTH_RGB = (255, 255, 255)
OBSTACLE_RGB = (255, 80, 200)
HIDE_SOFTWARE_GL_NOTICE = b"""<script>
/* viser warns about software WebGL in a notification over the map, and has no setting to turn it
   off; the shore map is drawn flat and unlit, so software rendering is fine. Close just that one. */
new MutationObserver(() => {
  for (const el of document.querySelectorAll(".mantine-Notification-root")) {
    if (el.textContent.includes("Software WebGL rendering detected")) {
      const close = el.querySelector("button");
      if (close) close.click(); else el.style.display = "none";
    }
  }
}).observe(document.documentElement, {childList: true, subtree: true});
</script>"""


COMMAND_BUTTONS = {"Hold": "hold", "Resume": "resume", "Return": "return"}
"""Button label -> `Station.command` name."""
REPLAY_BUTTONS = ("Pause", "Resume")
REPLAY_SPEEDS = {"1x": "1", "10x": "10", "max": "max"}
"""Speed menu label -> `ReplayPlayer.set_speed` value."""


def _speed_label(speed: float) -> str:
    return next((label for label, v in REPLAY_SPEEDS.items() if v == ("max" if math.isinf(speed) else f"{speed:g}")), "10x")


@dataclass(frozen=True)
class MapConfig:
    """Look and pace of the map."""

    update_hz: float = 2.0
    """Scene refresh rate: beacons come at 1 Hz, so 2 Hz shows each within half a second."""
    heatmap_hz: float = 2.0
    """Coverage image refresh (when it changed): a PNG of a few kB per refresh, so as often as the scene."""
    trail_points: int = 120
    """Trail length drawn per vessel (2 min at 1 Hz)."""
    grid_m: float = 50.0
    """Chart grid spacing and scale-bar length, metres."""
    alarms_kept: int = 50
    """Alarm list length (newest first)."""
    cell_px: int = 4
    """Screen-independent texels per coverage cell: cells stay crisp squares, not a blur."""


def _ring(n: int = 48) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n + 1)
    p = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    return np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)  # (n, 2, 3)


def _disc(n: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """A unit disc as a triangle fan: vertices (n+1, 3), faces (n, 3)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    v = np.concatenate([[[0, 0, 0]], np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)]).astype(np.float32)
    f = np.array([[0, 1 + k, 1 + (k + 1) % n] for k in range(n)], np.uint32)
    return v, f


def _colors(rgb: tuple[int, int, int], n: int) -> np.ndarray:
    return np.broadcast_to(np.array(rgb, np.uint8), (n, 2, 3)).copy()


def _yaw(heading: float) -> tuple[float, float, float, float]:
    return (math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2))


def _flat(rgb: tuple[int, int, int]) -> np.ndarray:
    return np.broadcast_to(np.array(rgb, np.uint8), (2, 2, 3)).copy()


def coverage_image(grid_RC: np.ndarray, cell_px: int) -> np.ndarray:
    """The sea layer (R*px, C*px, 3) uint8 from the shore's coverage grid (row 0 = south)."""
    img = np.where(grid_RC[..., None], np.array(SURVEYED_RGB, np.uint8), np.array(UNSURVEYED_RGB, np.uint8))
    return np.repeat(np.repeat(img, cell_px, axis=0), cell_px, axis=1)


LISTED_ALARMS = (Alarm.NAV_MISSING | Alarm.POSITION_CLAMPED | Alarm.LOW_ENERGY | Alarm.FEATURE_SPEC_MISMATCH
                 | Alarm.FAILSAFE)  # fmt: skip
"""Status alarms that go into the alarm list; the routine stream flags (sonar stale every other step) stay in the rows."""


class AlarmBook:
    """What an operator must notice, from successive fleet views: LOST, status alarms, shield vetoes, faults.

    The same kind on the same vessel is listed again only after `repeat_s` of sim time, so a
    vessel whose shield vetoes every few steps is one line a minute, not a flood."""

    def __init__(self, keep: int = 50, repeat_s: float = 60.0) -> None:
        self.entries: deque[tuple[float, int | None, str, str]] = deque(maxlen=keep)
        self.repeat_s = repeat_s
        self._state: dict[int, str] = {}
        self._alarms: dict[int, int] = {}
        self._vetoes: dict[int, int] = {}
        self._vetoes_listed: dict[int, int] = {}
        self._last: dict[tuple[int | None, str], float] = {}
        self._faults_seen = 0

    def observe(self, t: float, views: Iterable[VesselView], fault_events: list[dict]) -> None:
        for v in views:
            old = self._state.get(v.usv)
            # STALE is routine on a lossy link (it is on the map and in the row); LOST and the way back are listed.
            if v.state == "lost" and old != "lost":
                self._add(t, v.usv, "LOST", f"no beacon for {v.age_s:.0f} s")
            elif v.state == "live" and old == "lost":
                self._add(t, v.usv, "BACK", "beacons again after lost")
            self._state[v.usv] = v.state
            s = v.status
            if s is None:
                continue
            new_bits = int(s.alarms) & ~self._alarms.get(v.usv, 0) & LISTED_ALARMS
            for a in Alarm:
                if a.name and a & new_bits:
                    low = a is Alarm.LOW_ENERGY and s.energy_frac is not None
                    self._add(t, v.usv, a.name, f"energy {s.energy_frac:.0%}" if low else "in the last status", repeat=True)
            self._alarms[v.usv] = int(s.alarms)
            self._vetoes[v.usv] = max(self._vetoes.get(v.usv, 0), s.vetoes_total)
            n = self._vetoes[v.usv] - self._vetoes_listed.get(v.usv, 0)
            if n > 0 and self._add(t, v.usv, "SHIELD_VETO", f"{n} action(s) vetoed by the safety shield", repeat=True):
                self._vetoes_listed[v.usv] = self._vetoes[v.usv]
        for e in fault_events[self._faults_seen :]:
            who = e.get("process") or (f"usv {e['usv']}" if e.get("usv") is not None else "fleet")
            self._add(float(e.get("t_s", t)), e.get("usv"), "FAULT", f"{e.get('phase', '')} {e.get('kind', '')} {who}")
        self._faults_seen = len(fault_events)

    def _add(self, t: float, usv: int | None, kind: str, text: str, repeat: bool = False) -> bool:
        """List one entry (newest first); with `repeat`, not within `repeat_s` of the last of its kind. True if listed."""
        last = self._last.get((usv, kind))
        if repeat and last is not None and 0 <= t - last < self.repeat_s:
            return False
        self._last[(usv, kind)] = t
        self.entries.appendleft((t, usv, kind, text))
        return True


class ShoreMap:
    """A viser server drawing `station`'s picture; call `update(wall_s)` from the station loop."""

    def __init__(
        self,
        station: Station,
        host: str = "127.0.0.1",
        port: int = 8080,
        wall: Callable[[], float] = time.monotonic,
        config: MapConfig | None = None,
        gate: Gate | None = None,
        allow_hosts: Iterable[str] = (),
    ) -> None:
        self.station = station
        self.wall = wall
        self.config = config or MapConfig()
        self.host, self.port = host, port
        self.server = viser.ViserServer(host=host, port=port, label="USV fleet - shore station", verbose=False)
        if port and self.server.get_port() != port:
            # viser quietly takes the next free port; the operator would open whatever holds this one.
            got = self.server.get_port()
            self.server.stop()
            raise OSError(f"map port {port} on {host} is taken (viser would have moved to {got}); stop what holds it "
                          "or pass another --map-port")  # fmt: skip
        self.gate = None
        if gate is not None:
            self.gate = gate.for_hosts(allowed_hosts(host, allow_hosts))
            _guard(self.server, self.gate)
        self.shown_log: deque[tuple[int, float, float]] | None = None
        pc = station.config.picture
        self.w, self.h = pc.harbour_w_m, pc.harbour_h_m
        self.hull_m = max(self.w, self.h) / 30.0
        self.alarms = AlarmBook(self.config.alarms_kept)
        self.selected: int | None = 0 if station.n_usv else None
        self._last_scene = -math.inf
        self._last_heat = -math.inf
        self._heat_sum = -1
        self._episode = station.episode
        self._shown: dict[int, tuple] = {}
        self._fix_shown: dict[int, float | None] = {}
        self._replay = None
        self._build_scene()
        self._build_gui()

    @property
    def url(self) -> str:
        """The map's address, without the token (append `/?token=...` to open it)."""
        return f"http://{self.host}:{self.server.get_port()}"

    def close(self) -> None:
        self.server.stop()

    # ---------------------------------------------------------------- static scene
    def _build_scene(self) -> None:
        s = self.server.scene
        s.set_up_direction("+z")
        s.configure_environment_map(None)  # no HDRI: a flat chart needs no reflections, and software GL loads it slowly
        s.configure_default_lights(cast_shadow=False)  # shadows on a flat chart are only artefacts
        w, h, big = self.w, self.h, max(self.w, self.h)
        cam = self.server.initial_camera
        # Straight down, the harbour plus its quays and scale bar filling the height of the view.
        cy = h / 2 - 0.04 * big  # a little south of centre: the scale bar and grid labels sit below the south quay
        cam.position = (w / 2, cy - 1e-3 * h, 0.66 * big / math.tan(cam.fov / 2))
        cam.look_at = (w / 2, cy, 0.0)
        cam.up = (0.0, 1.0, 0.0)
        cam.near = 1.0  # metres: keeps the depth buffer fine enough to separate layers 0.5 m apart
        cam.far = 10 * big
        flat = {"cast_shadow": False, "receive_shadow": False}
        s.add_image("/chart/land", _flat(LAND_RGB), 4 * big, 4 * big, position=(w / 2, h / 2, -2.0), **flat)
        self.sea = s.add_image("/chart/sea", coverage_image(np.zeros((2, 2), bool), 1), w, h,
                               position=(w / 2, h / 2, -1.0), **flat)  # fmt: skip
        q = 0.025 * big  # quay width
        for name, (cx, cy, qw, qh) in {
            "south": (w / 2, -q / 2, w + 2 * q, q), "north": (w / 2, h + q / 2, w + 2 * q, q),
            "west": (-q / 2, h / 2, q, h), "east": (w + q / 2, h / 2, q, h),
        }.items():  # fmt: skip
            s.add_image(f"/chart/quay/{name}", _flat(QUAY_RGB), qw, qh, position=(cx, cy, 0.0), **flat)
        s.add_label("/chart/quay_label", "south quay (launch slots)", position=(0.55 * w, -3.2 * q, 3.0),
                    anchor="center-left")  # fmt: skip
        g = self.config.grid_m
        xs, ys = np.arange(g, w, g), np.arange(g, h, g)
        segs = [[[x, 0, -0.5], [x, h, -0.5]] for x in xs] + [[[0, y, -0.5], [w, y, -0.5]] for y in ys]
        if segs:
            s.add_line_segments("/chart/grid", np.array(segs, np.float32), colors=GRID_RGB, thickness=1.0,
                                thickness_units="screen")  # fmt: skip
        for x in xs:
            s.add_label(f"/chart/grid/x{x:.0f}", f"{x:.0f} m", position=(x, -1.6 * q, 3.0), anchor="top-center")
        for y in ys:
            s.add_label(f"/chart/grid/y{y:.0f}", f"{y:.0f} m", position=(-1.3 * q, y, 3.0), anchor="center-right")
        # Scale bar on the land below the south-west corner: alternating dark / light halves of one grid step.
        y0 = -3.2 * q
        for k, rgb in enumerate(((20, 20, 20), (250, 250, 250))):
            s.add_image(f"/chart/scale/{k}", _flat(rgb), g / 2, 0.35 * q, position=(g / 4 + k * g / 2, y0, 0.0), **flat)
        s.add_label("/chart/scale/label", f"0 — {g:.0f} m", position=(g + 0.5 * q, y0, 3.0), anchor="center-left")
        s.add_label("/chart/north", "N ↑   x east, y north, origin south-west", position=(w, h + 1.6 * q, 3.0),
                    anchor="bottom-right")  # fmt: skip
        self.truth_points = s.add_line_segments(
            "/truth/usv", np.zeros((1, 2, 3), np.float32), colors=TRUTH_RGB, thickness=1.5, thickness_units="screen",
            visible=False,
        )  # fmt: skip
        self.truth_obstacles = s.add_line_segments(
            "/truth/obstacles", np.zeros((1, 2, 3), np.float32), colors=OBSTACLE_RGB, thickness=1.5,
            thickness_units="screen", visible=False,
        )  # fmt: skip
        L = self.hull_m
        hull = np.array([[L, 0, 0], [-0.6 * L, 0.5 * L, 0], [-0.6 * L, -0.5 * L, 0]], np.float32)
        faces = np.array([[0, 1, 2]], np.uint32)
        disc_v, disc_f = _disc()
        self.vessels: dict[int, dict] = {}
        for u in range(self.station.n_usv):
            grey = STATE_RGB["unknown"]
            self.vessels[u] = {
                "disc": s.add_mesh_simple(f"/usv/{u}/disc", disc_v, disc_f, color=grey, opacity=0.22, side="double",
                                          visible=False, **flat),
                "trail": s.add_line_segments(f"/usv/{u}/trail", np.zeros((1, 2, 3), np.float32), colors=grey,
                                             thickness=2.0, thickness_units="screen", visible=False),
                "circle": s.add_line_segments(f"/usv/{u}/circle", _ring(), colors=grey, thickness=2.5,
                                              thickness_units="screen", visible=False),
                "hull": s.add_mesh_simple(f"/usv/{u}/hull", hull, faces, color=grey, side="double", visible=False,
                                          **flat),
                "label": s.add_label(f"/usv/{u}/label", f"usv {u}", visible=False, anchor="bottom-left"),
            }  # fmt: skip
            for part in ("hull", "disc"):
                self.vessels[u][part].on_click(lambda _e, u=u: self.select(u))

    def _build_gui(self) -> None:
        g = self.server.gui
        g.configure_theme(control_width="large", show_logo=False)
        g.main_panel.dock_right()  # its own column beside the map (a floating panel covers it at 1280x800)
        self.md_summary = g.add_markdown("**Shore station** — waiting for beacons")
        self.truth_toggle = g.add_checkbox("Ground truth", initial_value=False, hint="obstacles and true positions (sim only)")
        with g.add_folder("Vessels (click a hull to select)"):
            self.html_table = g.add_html("")
        with g.add_folder("Selected vessel and commands"):
            names = [f"usv {u}" for u in range(self.station.n_usv)] or ["none"]
            self.pick = g.add_dropdown("Vessel", names)
            self.pick.on_update(lambda _e: self._on_pick())
            self.md_detail = g.add_markdown("")
            self.commands = g.add_button_group("Command", tuple(COMMAND_BUTTONS))
            self.commands.on_click(lambda e: self._command(COMMAND_BUTTONS[e.target.value]))
            self.link_buttons = g.add_button_group("Link", ("Cut 30 s", "Restore"))
            self.link_buttons.on_click(lambda e: self._fault(cut_s=30.0) if e.target.value == "Cut 30 s" else
                                       self._fault(restore=True))  # fmt: skip
            self.md_cmd = g.add_markdown("")
        with g.add_folder("Alarms (newest first)"):
            self.html_alarms = g.add_html("")

    def add_replay_controls(self, player) -> None:
        """The `./fleet replay` panel, at the top: pause / resume, speed, seek to an episode's step.

        `player` is the replay's `services.shore_station.replay.ReplayPlayer` (pause, resume,
        set_speed, seek, describe); its calls run in viser's thread, the player locks itself."""
        g = self.server.gui
        self._replay = player
        with g.add_folder("Replay", order=-1.0):
            self.md_replay = g.add_markdown(player.describe())
            play = g.add_button_group("Play", REPLAY_BUTTONS)
            play.on_click(lambda e: player.pause() if e.target.value == "Pause" else player.resume())
            speed = g.add_dropdown("Speed", tuple(REPLAY_SPEEDS), initial_value=_speed_label(player.speed))
            speed.on_update(lambda _e: player.set_speed(REPLAY_SPEEDS[speed.value]))
            episode = g.add_number("Episode", 0, min=0, step=1)
            step = g.add_number("Step", 0, min=0, step=1)
            seek = g.add_button("Seek to episode / step")
            self.md_seek = g.add_markdown("")
            seek.on_click(lambda _e: self._seek(int(episode.value), int(step.value)))

    def _seek(self, episode: int, step: int) -> None:
        try:
            self._replay.seek(episode=episode, step=step)
            self.md_seek.content = f"at episode {episode} step {step}"
        except ValueError as exc:
            self.md_seek.content = html.escape(str(exc))
        self._last_scene = -math.inf

    def select(self, usv: int) -> None:
        """Make `usv` the vessel the command buttons act on (a click on its hull)."""
        if self.station.known(usv):
            self.selected = usv
            self.pick.value = f"usv {usv}"
            self._last_scene = -math.inf  # the loop thread redraws the panel on its next tick

    def _on_pick(self) -> None:
        v = str(self.pick.value)
        self.selected = int(v.split()[1]) if v.startswith("usv ") else None

    def _command(self, name: str) -> None:
        u = self.selected
        if u is None:
            return
        rec = self.station.command(u, name, self.wall())
        self.md_cmd.content = f"sent **{name}** to usv {u} (seq {rec['seq']}, t = {rec['sent_s']:.0f} s)"

    def _fault(self, cut_s: float | None = None, restore: bool = False) -> None:
        u = self.selected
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
            new_episode, self._episode = st.episode != self._episode, st.episode
            views = st.picture.vessels(t, with_trail=True)
            due = force or new_episode or wall_s - self._last_heat >= 1 / self.config.heatmap_hz
            grid = st.picture.grid.copy() if due else None
            cov = st.picture.coverage()
            truth = st.truth
            faults = list(st.fault_events)
            procs = {v.usv: st.processes_of(v.usv) for v in views}
        if new_episode:
            self.alarms.entries.appendleft((t, None, "EPISODE", f"episode {self._episode} began: the picture starts afresh"))
        self.alarms.observe(t, views, faults)
        with self.server.atomic():
            for v in views:
                if v.usv in self.vessels:
                    self._draw_vessel(v, wall_s)
            if grid is not None and int(grid.sum()) != self._heat_sum:
                self._last_heat = wall_s
                self._heat_sum = int(grid.sum())
                self.sea.image = coverage_image(grid, self.config.cell_px)  # image row 0 at -y: south stays south
            self._draw_truth(truth)
        self._draw_panel(t, views, cov, procs)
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
        h["hull"].position, h["hull"].wxyz, h["hull"].color = (v.x, v.y, 1.5), _yaw(v.heading or 0.0), rgb
        h["circle"].position, h["circle"].scale, h["circle"].colors = (v.x, v.y, 1.2), v.radius_m, _colors(rgb, 48)
        h["disc"].position, h["disc"].scale, h["disc"].color = (v.x, v.y, 0.5), v.radius_m, rgb
        h["label"].position, h["label"].text = (v.x + self.hull_m, v.y + self.hull_m, 3.0), text
        if v.trail_xy is not None and len(v.trail_xy) >= 2:
            xy = v.trail_xy[-self.config.trail_points :]
            p = np.concatenate([xy, np.full((len(xy), 1), 1.0, np.float32)], axis=1)
            h["trail"].points = np.stack([p[:-1], p[1:]], axis=1)
            h["trail"].colors = _colors(rgb, len(p) - 1)
            h["trail"].visible = True
        if first:
            for part in ("hull", "circle", "label"):
                h[part].visible = True
        # A lost vessel's circle grows past the harbour: outline only, so it never hides the coverage shading.
        h["disc"].visible = v.state != "lost"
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
            centre = np.concatenate([usv[:, :2], np.full((len(usv), 1), 2.0, np.float32)], axis=1)
            self.truth_points.points = (cross[None] + centre[:, None, None, :]).reshape(-1, 2, 3)
            self.truth_points.colors = _colors(TRUTH_RGB, 2 * len(usv))
        obs = np.asarray(truth.obstacles, np.float32)
        if len(obs):
            centre = np.concatenate([obs[:, :2], np.full((len(obs), 1), 2.0, np.float32)], axis=1)
            segs = _ring(24)[None] * obs[:, None, None, 2:3] + centre[:, None, None, :]
            self.truth_obstacles.points = segs.reshape(-1, 2, 3)
            self.truth_obstacles.colors = _colors(OBSTACLE_RGB, len(obs) * 24)

    def _draw_panel(self, t: float, views: list[VesselView], cov, procs: dict[int, dict]) -> None:
        counts = {s: sum(v.state == s for v in views) for s in STATE_RGB}
        truth = "" if cov.truth_rate is None else f"  \ntruth {cov.truth_rate:.1%} (shore error {cov.rate_error:+.1%}, IoU {cov.iou:.2f})"
        unknown = f" · unknown {counts['unknown']}" if counts["unknown"] else ""
        self.md_summary.content = (
            f"**t = {t:.0f} s** · live **{counts['live']}** · stale **{counts['stale']}** · lost **{counts['lost']}**"
            f"{unknown}  \ncoverage (shore) **{cov.rate:.1%}**{truth}"
        )
        self.html_table.content = vessel_table_html(views, procs, self.selected)
        sel = next((v for v in views if v.usv == self.selected), None)
        self.md_detail.content = "" if sel is None else vessel_detail_md(sel, procs.get(sel.usv, {}))
        self.html_alarms.content = alarms_html(list(self.alarms.entries))
        if self._replay is not None:
            self.md_replay.content = self._replay.describe()


# ---------------------------------------------------------------- panel text (pure)

_BOX = "max-height:{h};overflow-y:auto;font-size:12px;line-height:1.35"


def _badge(state: str) -> str:
    r, g, b = STATE_RGB[state]
    fg = "#000" if state in ("stale", "live") else "#fff"
    return f'<span style="background:rgb({r},{g},{b});color:{fg};padding:0 4px;border-radius:3px">{state.upper()}</span>'


def _status_alarms(v: VesselView) -> list[str]:
    s = v.status
    return [] if s is None else [a.name for a in Alarm if a.name and a in s.alarms]


def vessel_table_html(views: list[VesselView], procs: dict[int, dict], selected: int | None) -> str:
    """One row per vessel (state, age, link, bundle, alarms); scrolls inside the panel rather than clipping."""
    rows = []
    for v in views:
        c = v.counters
        age = "–" if v.age_s is None else f"{v.age_s:.0f} s"
        s = v.status
        bundle = html.escape(s.bundle) if s else "?"
        alarms = html.escape(", ".join(_status_alarms(v))) or "–"
        p = _procs(procs.get(v.usv, {}))
        mark = "font-weight:bold;background:rgba(30,120,220,0.12)" if v.usv == selected else ""
        rows.append(
            f'<tr style="{mark};border-top:1px solid #ddd"><td>{v.usv}</td><td>{_badge(v.state)}</td><td>{age}</td>'
            f"<td>{c.received} rx · {c.lost} lost · {v.rx_bps:.0f} bit/s</td></tr>"
            f'<tr style="{mark}"><td></td><td colspan="3" style="color:#444;overflow-wrap:anywhere">'
            f"{bundle} · {s.mode.name.lower() if s else '?'} · {p} · alarms: {alarms}</td></tr>"
        )
    head = '<tr style="text-align:left"><th>usv</th><th>state</th><th>age</th><th>link (uplink)</th></tr>'
    return (f'<div style="{_BOX.format(h="36vh")}"><table style="width:100%;border-collapse:collapse">'
            f"{head}{''.join(rows)}</table></div>")  # fmt: skip


def vessel_detail_md(v: VesselView, procs: dict) -> str:
    """The selected vessel, in a few lines of markdown."""
    if v.x is None:
        return f"**usv {v.usv}** — no beacon yet"
    s = v.status
    lines = [
        f"**usv {v.usv}** {v.state.upper()} · last fix {v.age_s:.0f} s ago at ({v.fix_x:.0f}, {v.fix_y:.0f}) m",
        f"estimate ({v.x:.0f}, {v.y:.0f}) m ± {v.radius_m:.0f} m · {v.sog or 0:.1f} m/s · flags {', '.join(v.flags) or '–'}",
    ]
    if s is not None:
        energy = "?" if s.energy_frac is None else f"{s.energy_frac:.0%}"
        lines.append(f"status {v.status_age_s:.0f} s old · {s.mode.name.lower()} · energy {energy} · "
                     f"vetoes {s.vetoes_recent}/{s.vetoes_total} · {_escape_md(s.bundle)}")  # fmt: skip
    lines.append(f"processes {_procs(procs)}")
    return "  \n".join(lines)


def _escape_md(text: str) -> str:
    return html.escape(text).replace("*", "\\*").replace("_", "\\_").replace("|", "\\|")


def alarms_html(entries: list[tuple[float, int | None, str, str]]) -> str:
    """The alarm list, newest first, in a scrolling box."""
    if not entries:
        return '<div style="font-size:12px;color:#666">no alarms</div>'
    colour = {"LOST": "rgb(230,30,30)", "FAULT": "#7a3fb0", "BACK": "rgb(20,140,60)", "EPISODE": "#555"}
    rows = [
        f'<div><span style="color:{colour.get(kind, "#b00")};font-weight:bold">{html.escape(kind)}</span> '
        f"t={t:.0f} s {'' if usv is None else f'usv {usv}'} — {html.escape(text)}</div>"
        for t, usv, kind, text in entries
    ]
    return f'<div style="{_BOX.format(h="20vh")}">{"".join(rows)}</div>'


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


# ---------------------------------------------------------------- the page's guard

_INDEX = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"


def _guard(server: viser.ViserServer, gate: Gate) -> None:
    """Make viser's HTTP and websocket handshakes pass `gate` first; fail closed if that cannot be done.

    viser has no connection hook that runs before its page and websocket are served, so this wraps
    the `process_request` of the websockets server that listens on viser's port (websockets reads it
    per connection). Tested in tests/test_shore_security.py, so a viser upgrade that moves it fails there.
    """
    port = server.get_port()
    found = [
        o for o in gc.get_objects()
        if isinstance(o, WsServer) and getattr(o, "server", None) is not None
        and any(sock.getsockname()[1] == port for sock in o.server.sockets)
    ]  # fmt: skip
    if len(found) != 1:
        server.stop()
        raise RuntimeError(f"cannot guard the map: found {len(found)} websocket servers on port {port}, need 1")
    ws = found[0]
    inner = ws.process_request
    cookie = f"fleet_shore_{port}"
    index = _INDEX.read_bytes().replace(b"</head>", HIDE_SOFTWARE_GL_NOTICE + b"</head>", 1)

    def guarded(connection, request):
        v = page_verdict(gate, request.path, request.headers, cookie)
        if v.redirect is not None:
            headers = Headers({"Location": v.redirect, "Content-Length": "0", "Cache-Control": "no-store",
                               "Set-Cookie": f"{cookie}={gate.token}; HttpOnly; SameSite=Strict; Path=/"})  # fmt: skip
            return Response(303, "See Other", headers, b"")
        if v.status:
            return connection.respond(v.status, v.message + "\n")
        if request.headers.get("Upgrade", "").lower() != "websocket" and request.path.split("?")[0] in ("/", "/index.html"):
            headers = Headers({"Content-Type": "text/html; charset=utf-8", "Content-Length": str(len(index)),
                               "Cache-Control": "no-store"})  # fmt: skip
            return Response(200, "OK", headers, index)
        return inner(connection, request) if inner is not None else None

    ws.process_request = guarded
