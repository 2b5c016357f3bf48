"""`./fleet replay RECORDING.mcap`: play a `./fleet up --record` recording into the shore station's map and API.

No fleet and no Zenoh: the recorded vessel-side frames (every `usv/<i>/beacon` and `status`), sim
clock ticks, truth snapshots and fault events are fed, in the order the recorder heard them, to a
real `Station` behind the real map and API, at 1x / 10x sim time or as fast as possible, with pause
and seek (docs/replay.md, docs/architecture.md §7).

The recording holds what the vessels put on the air, not what reached the shore: the link
emulator runs inside the shore process. So `--link same` re-runs those frames through the
emulator with the live station's profile, seed and recorded link faults; the emulator is
deterministic (same seed + same frames = same deliveries), so the shore's picture comes out as
it was. `--link PROFILE` re-runs them over another link instead. A frame's on-air sim time rode
in a Zenoh attachment the recorder does not keep; it is rebuilt exactly from the vessel's last
recorded action (the decision that sent it): a status goes on air at the decision's stamp, a
beacon at the whole second its sequence number names, at most 3 s before it.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol.beacon import BEACON_BYTES, decode_beacon, fix_time_s
from protocol.codec import from_json
from protocol.errors import ProtocolError
from protocol.keys import Keys, parse_usv
from protocol.messages import Clock, Truth
from services.shore_station.link import FaultEvent, LinkParams
from services.shore_station.station import Station, StationConfig

log = logging.getLogger("shore.replay")

SPEEDS = {"1": 1.0, "10": 10.0, "max": math.inf}
"""Named replay speeds, sim seconds per wall second (a live `./fleet up` runs at 10: 5 steps of 2 s a second)."""
LINK_PROFILES: dict[str, LinkParams] = {
    "same": LinkParams(),
    "lossy": LinkParams(loss=0.2),
    "fading": LinkParams(ge_p_good_bad=0.1, ge_p_bad_good=0.2),
    "vhf": LinkParams(bandwidth_bps=1200.0, latency_s=0.5, jitter_s=0.1, loss=0.05),
    "satellite": LinkParams(bandwidth_bps=2400.0, latency_s=0.7, jitter_s=0.15, loss=0.02),
}
"""`--link` profiles. `same` is what `./fleet up` gives its shore (the `LinkParams` defaults) plus the recorded
link faults; `lossy`: 20 % random loss; `fading`: Gilbert-Elliott bursts (bad 1/3 of the time, mean burst 5
frames); `vhf`: 1.2 kbit/s marine VHF data; `satellite`: 2.4 kbit/s with 0.7 s latency."""
LINK_FAULT_KINDS = ("link_cut", "link_degrade")
"""Fault events of a recording that the shore's link emulator played (`protocol.faults`)."""
MAP_REFRESH_S = 0.5
"""Wall seconds between map redraws during a replay (the live map's 2 Hz)."""
MAX_CHUNK = 2000
"""Events fed per loop turn at `max` speed: the map and API stay responsive while it races."""


class RecordingError(ValueError):
    """The file is not a fleet recording the replay can play; the message says what is wrong."""


@dataclass(frozen=True)
class Event:
    """One recorded input of the shore: `kind` clock | truth | uplink | fault, at replay time `t_s`."""

    t_s: float
    kind: str
    payload: Any
    usv: int = -1
    stamp_s: float | None = None


@dataclass
class Recording:
    """What a replay needs from a recording, in the order the recorder heard it."""

    path: Path
    run: str
    events: list[Event]
    n_usv: int
    scenario: str | None
    dt_s: float
    grid_shape: tuple[int, int] | None
    steps: dict[tuple[int, int], float] = field(default_factory=dict)
    """(sim episode, step) -> replay time of its tick."""

    @property
    def end_s(self) -> float:
        return self.events[-1].t_s if self.events else 0.0


def read_recording(path: str | Path) -> Recording:
    """The shore's inputs in a recording; RecordingError when it is not one (a cut file keeps what came before)."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such recording (make one with ./fleet up --record FILE.mcap)")
    channels: dict[int, Channel] = {}
    raw: list[tuple[str, str, bytes]] = []
    try:
        with path.open("rb") as f:
            try:
                for rec in StreamReader(f).records:
                    if isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Message) and (ch := channels.get(rec.channel_id)) is not None:
                        if _wanted(ch.topic):
                            raw.append((ch.topic, ch.message_encoding, bytes(rec.data)))
            except (McapError, EOFError, ValueError) as exc:
                if not raw:
                    raise RecordingError(f"{path} is not an MCAP recording ({exc})") from exc
                log.warning("replay: %s ends early (%s); playing what came before", path, exc)
    except OSError as exc:
        raise RecordingError(f"{path}: {exc}") from exc
    runs = {t.split("/")[1] for t, _, _ in raw if t.startswith("fleet/") and t.endswith("/sim/clock")}
    if len(runs) != 1:
        raise RecordingError(f"{path} has sim clock ticks of {len(runs)} runs ({sorted(runs)}), need exactly 1: "
                             "is it a ./fleet up --record recording?")  # fmt: skip
    return _events(path, runs.pop(), raw)


def _wanted(topic: str) -> bool:
    return topic.endswith(("/sim/clock", "/sim/truth", "/action", "/beacon", "/status", "/faults"))


def _events(path: Path, run: str, raw: list[tuple[str, str, bytes]]) -> Recording:
    k = Keys(run)
    clock_key, truth_key, faults_key = k.sim_clock(), k.truth(), k.fault_events()
    vessels = f"{k.root}/usv/"
    events: list[Event] = []
    decided_s: dict[int, float] = {}  # per vessel: stamp of its last recorded action, the decision its frames come from
    steps: dict[tuple[int, int], float] = {}
    usvs: set[int] = set()
    scenario, grid, dt_s = None, None, None
    offset_s, t_s, episode, last_stamp = 0.0, 0.0, None, 0.0
    for topic, encoding, data in raw:
        try:
            if topic == clock_key:
                clock = from_json(Clock, json.loads(data))
                if clock.step > 0 and dt_s is None:
                    dt_s = clock.stamp_s / clock.step
                if episode is not None and clock.episode != episode:
                    offset_s += last_stamp + (dt_s or 2.0)  # episodes end to end, one step apart
                episode, last_stamp = clock.episode, clock.stamp_s
                t_s = max(t_s, offset_s + clock.stamp_s)
                steps.setdefault((clock.episode, clock.step), t_s)
                events.append(Event(t_s, "clock", clock))
            elif topic == truth_key:
                truth = from_json(Truth, json.loads(data))
                scenario, grid = truth.scenario, tuple(truth.coverage.shape)
                events.append(Event(t_s, "truth", truth))
            elif topic == faults_key:
                fault = json.loads(data)
                if isinstance(fault, dict):
                    events.append(Event(t_s, "fault", fault))
            elif not topic.startswith(vessels):
                continue
            elif topic.endswith("/action"):
                usv = parse_usv(topic)
                decided_s[usv] = float(json.loads(data)["stamp_s"])
            elif encoding == "application/octet-stream" and topic.endswith(("/beacon", "/status")):
                usv = parse_usv(topic)
                usvs.add(usv)
                events.append(Event(t_s, "uplink", data, usv=usv, stamp_s=_on_air_s(data, decided_s.get(usv))))
        except (ProtocolError, ValueError, KeyError, TypeError) as exc:
            log.warning("replay: skipped a %s message of %s: %s", topic, path, exc)
    if not steps:
        raise RecordingError(f"{path} has no sim clock ticks on {clock_key}: nothing to replay")
    n_usv = max(usvs) + 1 if usvs else 0
    return Recording(path, run, events, n_usv, scenario, dt_s or 2.0, grid, steps)


def _on_air_s(frame: bytes, decided_s: float | None) -> float | None:
    """The sim time a vessel put `frame` on the air (what the live Zenoh attachment said), from its decision's stamp."""
    if decided_s is None:
        return None  # no decision heard: the station uses its own clock, as the live one does without an attachment
    if len(frame) == BEACON_BYTES:
        try:
            return fix_time_s(decode_beacon(frame).seq, decided_s)
        except ProtocolError:
            return decided_s
    return decided_s


# ----------------------------------------------------------------------------- link profiles


def parse_link(spec: str) -> tuple[LinkParams, bool]:
    """(`LinkParams`, same) of a `--link` value: `same`, a profile name, or `key=value,...` over the defaults."""
    if spec in LINK_PROFILES:
        return LINK_PROFILES[spec], spec == "same"
    changes: dict[str, Any] = {}
    for part in filter(None, spec.split(",")):
        name, sep, value = part.partition("=")
        if not sep:
            raise ValueError(
                f"--link {spec!r}: {part!r} is neither a profile ({', '.join(LINK_PROFILES)}) nor key=value"
            )
        name = name.strip()
        if name == "up":
            changes[name] = value.strip().lower() in ("1", "true", "yes")
            continue
        try:
            changes[name] = float(value)
        except ValueError as exc:
            raise ValueError(f"--link {spec!r}: {name}={value!r} is not a number") from exc
    if not changes:
        raise ValueError(f"--link {spec!r}: give a profile ({', '.join(LINK_PROFILES)}) or key=value,...")
    for name in ("overhead_bytes", "queue_bytes"):
        if name in changes:
            changes[name] = int(changes[name])
    return LinkParams().replace(**changes), False


def parse_speed(value: str | float) -> float:
    """Sim seconds per wall second from `1`, `10`, `max` or any positive number; ValueError otherwise."""
    if isinstance(value, str) and value in SPEEDS:
        return SPEEDS[value]
    try:
        speed = float(value)
    except (TypeError, ValueError):
        speed = math.nan
    if not (speed > 0 and (math.isfinite(speed) or speed == math.inf)):
        raise ValueError(f"speed {value!r} must be 1, 10, max or a positive number")
    return speed


def _speed_label(speed: float) -> str:
    return "max" if math.isinf(speed) else f"{speed:g}x"


def _speed_arg(value: str) -> float:
    try:
        return parse_speed(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


# ----------------------------------------------------------------------------- the player


class ReplayPlayer:
    """Feeds a `Recording` to a `Station` on a replay clock that can run, pause, change speed and seek.

    `wall()` is the station's wall clock (replay seconds, stopped while paused), so the API and the
    map read the station as a live one reads its own. Thread-safe: the loop, API and map threads share it.
    """

    def __init__(self, recording: Recording, station: Station, speed: float = 10.0, *, link_faults: bool = True,
                 paused: bool = False) -> None:  # fmt: skip
        self.recording = recording
        self.station = station
        self.speed = speed
        self.paused = paused
        self.link_faults = link_faults
        self.lock = threading.RLock()
        self.cursor_s = 0.0
        self.index = 0
        self.seeks = 0
        self._ticked_s = -math.inf
        self._real_s: float | None = None
        self.end_s = recording.end_s + recording.dt_s  # one step past the last event: its frames land

    def wall(self) -> float:
        return self.cursor_s

    @property
    def finished(self) -> bool:
        return self.index >= len(self.recording.events) and self.cursor_s >= self.end_s

    # ---------------------------------------------------------------- control
    def pause(self) -> dict:
        with self.lock:
            self.paused = True
            return self.state()

    def resume(self) -> dict:
        with self.lock:
            self.paused = False
            self._real_s = None
            return self.state()

    def set_speed(self, speed: str | float) -> dict:
        """`1`, `10`, `max` or sim seconds per wall second; ValueError otherwise."""
        value = parse_speed(speed)
        with self.lock:
            self.speed = value
            return self.state()

    def seek(self, t_s: float | None = None, episode: int | None = None, step: int | None = None) -> dict:
        """Go to replay time `t_s`, or to the tick of (`episode`, `step`); ValueError says what is out of range."""
        target = self._target(t_s, episode, step)
        with self.lock:
            if target < self.cursor_s:
                self.station.reset()
                self.index, self._ticked_s = 0, -math.inf
            self._feed_until(target)
            self.cursor_s = target
            self._real_s = None
            self.seeks += 1
            return self.state()

    def _target(self, t_s: float | None, episode: int | None, step: int | None) -> float:
        rec = self.recording
        if t_s is not None:
            if episode is not None or step is not None:
                raise ValueError("seek to t_s or to an episode and step, not both")
            if not (math.isfinite(t_s) and 0 <= t_s <= self.end_s):
                raise ValueError(f"t_s {t_s} is outside the recording (0 .. {self.end_s:g} s of replay time)")
            return float(t_s)
        if step is None:
            raise ValueError("seek needs t_s, or step (and episode, default the first)")
        if episode is None:
            episode = min(e for e, _ in rec.steps)
        if (episode, step) not in rec.steps:
            eps = sorted({e for e, _ in rec.steps})
            last = max((s for e, s in rec.steps if e == episode), default=None)
            where = (
                f"episode {episode} has steps 0 .. {last}" if last is not None else f"the recording has episodes {eps}"
            )
            raise ValueError(f"episode {episode} step {step} is not in this recording ({where})")
        return rec.steps[(episode, step)]

    # ---------------------------------------------------------------- play
    def advance(self, real_s: float | None = None) -> int:
        """Move the replay clock on by the wall time since the last call x speed; feed what is due. Events fed."""
        real_s = time.monotonic() if real_s is None else real_s
        with self.lock:
            last, self._real_s = self._real_s, real_s
            if self.paused or self.finished:
                return 0
            if math.isinf(self.speed):
                events = self.recording.events
                stop = min(self.index + MAX_CHUNK, len(events))
                target = events[stop - 1].t_s if stop > self.index and stop < len(events) else self.end_s
            else:
                target = min(
                    self.cursor_s + self.speed * max(0.0, real_s - (last if last is not None else real_s)), self.end_s
                )
            n = self._feed_until(target)
            self.cursor_s = max(self.cursor_s, target)
            return n

    def play_to_end(self) -> None:
        """Feed everything at once (as `max` speed does, without the loop)."""
        with self.lock:
            self._feed_until(self.end_s)
            self.cursor_s = self.end_s

    def _feed_until(self, target_s: float) -> int:
        events, st = self.recording.events, self.station
        n = 0
        while self.index < len(events) and events[self.index].t_s <= target_s:
            ev = events[self.index]
            if ev.t_s > self._ticked_s:  # as the live loop does between ticks: land what has arrived by now
                st.tick(ev.t_s)
                self._ticked_s = ev.t_s
            self._apply(ev)
            self.index += 1
            n += 1
        st.tick(target_s)
        self._ticked_s = max(self._ticked_s, target_s)
        return n

    def _apply(self, ev: Event) -> None:
        st = self.station
        if ev.kind == "clock":
            st.on_clock(ev.payload, ev.t_s)
        elif ev.kind == "truth":
            st.on_truth(ev.payload, ev.t_s)
        elif ev.kind == "uplink":
            st.on_uplink(ev.usv, ev.payload, ev.stamp_s, ev.t_s)
        elif ev.kind == "fault":
            st.on_fault_event(ev.payload)
            if self.link_faults:
                self._link_fault(ev.payload, ev.t_s)

    def _link_fault(self, fault: dict, wall_s: float) -> None:
        """A link fault the live fault player posted to the shore API: applied now, as it was then."""
        kind, phase, usv = fault.get("kind"), fault.get("phase"), fault.get("usv")
        if kind not in LINK_FAULT_KINDS or not isinstance(usv, int):
            return
        if kind == "link_cut" and phase == "start":
            ev = FaultEvent(at_s=0.0, usv=usv, cut_s=float(fault.get("duration_s") or 0.0))
        elif kind == "link_degrade" and phase == "start":
            ev = FaultEvent(at_s=0.0, usv=usv, set=dict(fault.get("link") or {}))
        elif kind == "link_degrade":
            ev = FaultEvent(at_s=0.0, usv=usv, restore=True)
        else:
            return
        try:
            self.station.fault(ev, wall_s)
        except (KeyError, ValueError) as exc:
            log.warning("replay: recorded link fault %s not applied: %s", fault, exc)

    # ---------------------------------------------------------------- view
    def state(self) -> dict:
        """Where the replay is: replay time, the sim episode and step last ticked, speed, paused, finished."""
        with self.lock:
            guard = self.station.guard
            return {
                "recording": str(self.recording.path), "t_s": self.cursor_s, "end_s": self.end_s,
                "episode": guard.episode, "step": guard.step, "speed": "max" if math.isinf(self.speed) else self.speed,
                "paused": self.paused, "finished": self.finished, "events_fed": self.index,
                "events": len(self.recording.events), "seeks": self.seeks,
            }  # fmt: skip

    def describe(self) -> str:
        """One markdown line for the map's replay panel."""
        s = self.state()
        speed = _speed_label(self.speed)
        where = "–" if s["episode"] is None else f"episode {s['episode']} step {s['step']}"
        mode = "finished" if s["finished"] else "paused" if s["paused"] else f"playing {speed}"
        return f"**Replay** {mode} · {where} · t = {s['t_s']:.0f} / {s['end_s']:.0f} s"


# ----------------------------------------------------------------------------- wiring


def station_config(
    rec: Recording, scenario: str | None, overrides: list[str], link: LinkParams, seed: int
) -> StationConfig:
    """The live station's settings for this recording: harbour and clock of its scenario, the given link and seed."""
    from protocol.clock import ClockRules
    from services.shore_station.picture import PictureConfig
    from services.sim.config import make_config, parse_overrides

    name = scenario or rec.scenario
    if name is None:
        raise RecordingError(f"{rec.path} has no truth snapshot naming its scenario: pass --scenario")
    cfg = make_config(name, **parse_overrides(overrides))
    picture = PictureConfig(
        harbour_w_m=cfg.map_w, harbour_h_m=cfg.map_h, cell_m=cfg.cell_m, swath_radius_m=cfg.swath_radius
    )
    shape = (max(1, round(cfg.map_h / cfg.cell_m)), max(1, round(cfg.map_w / cfg.cell_m)))
    if rec.grid_shape is not None and rec.grid_shape != shape:
        raise RecordingError(f"{rec.path}: its coverage grid is {rec.grid_shape[0]}x{rec.grid_shape[1]} cells, scenario "
                             f"{name!r} with {overrides or 'no --set'} gives {shape[0]}x{shape[1]}: pass the --set "
                             "options the run was started with")  # fmt: skip
    n_usv = max(rec.n_usv, cfg.n_usv)
    return StationConfig(n_usv=n_usv, seed=seed, link=link, picture=picture,
                         clock=ClockRules(dt_s=cfg.dt, max_episode_steps=cfg.episode_steps))  # fmt: skip


class ReplayStation:
    """The real station, map and API over a `ReplayPlayer`: `with ReplayStation(...) as rs: rs.run(stop)`."""

    def __init__(self, player: ReplayPlayer, *, map_host: str = "127.0.0.1", map_port: int | None = 8080,
                 api_host: str = "127.0.0.1", api_port: int | None = 8000, token: str | None = None,
                 allow_hosts: tuple[str, ...] = ()) -> None:  # fmt: skip
        from services.shore_station.access import Gate, is_loopback, resolve_token

        self.player = player
        self.station = player.station
        self.map_host, self.map_port, self.api_host, self.api_port = map_host, map_port, api_host, api_port
        self.allow_hosts = allow_hosts
        self.token, self.token_generated = (token, False) if token else resolve_token()
        self.gate = Gate(self.token, open_reads=is_loopback(api_host))
        self.map = None
        self.api_server = None
        self.api_url: str | None = None
        self._last_map = -math.inf

    def __enter__(self) -> ReplayStation:
        try:
            if self.map_port is not None:
                from services.shore_station.map import ShoreMap

                self.map = ShoreMap(self.station, self.map_host, self.map_port, wall=self.player.wall, gate=self.gate,
                                    allow_hosts=self.allow_hosts)  # fmt: skip
                self.map.add_replay_controls(self.player)
            if self.api_port is not None:
                self._start_api()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        if self.api_server is not None:
            self.api_server.should_exit = True
            self._api_thread.join(timeout=5)
            self.api_server = None
        if self.map is not None:
            self.map.close()
            self.map = None

    def _start_api(self) -> None:
        from services.shore_station.access import allowed_hosts
        from services.shore_station.api import create_app, serve_in_thread

        gate = self.gate.for_hosts(allowed_hosts(self.api_host, self.allow_hosts))
        app = create_app(self.station, gate=gate, wall=self.player.wall, map_url=self.map.url if self.map else None,
                         replay=self.player)  # fmt: skip
        self.api_server, self._api_thread, self.api_url = serve_in_thread(app, self.api_host, self.api_port)

    def step(self) -> int:
        """Feed what is due, and redraw the map at most every `MAP_REFRESH_S` of wall time. Events fed."""
        n = self.player.advance()
        real = time.monotonic()
        if self.map is not None and real - self._last_map >= MAP_REFRESH_S:
            self._last_map = real
            self.map.update(self.player.wall(), force=True)
        return n

    def run(self, stop: threading.Event, exit_at_end: bool = False, period_s: float = 0.02) -> None:
        while not stop.is_set():
            self.step()
            if exit_at_end and self.player.finished:
                if self.map is not None:
                    self.map.update(self.player.wall(), force=True)
                return
            if not (math.isinf(self.player.speed) and not self.player.paused and not self.player.finished):
                stop.wait(period_s)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.sim.config import SCENARIOS

    p.add_argument("recording", type=Path, metavar="RECORDING.mcap", help="a recording made by ./fleet up --record")
    p.add_argument("--speed", type=_speed_arg, default="10", metavar="1|10|max",
                   help="sim seconds per wall second (10 = the pace of a live ./fleet up); max = as fast as possible")  # fmt: skip
    p.add_argument("--link", default="same", metavar="same|PROFILE|K=V,...",
                   help=f"same: the link the live shore had (seed, defaults, recorded link faults); a profile "
                        f"({', '.join(n for n in LINK_PROFILES if n != 'same')}) or link parameters such as "
                        "loss=0.3,latency_s=1 to see what the shore would have seen over another link")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="the link emulators' seed: the --seed the run was started with")
    p.add_argument(
        "--scenario",
        default=None,
        choices=sorted(SCENARIOS),
        help="the run's scenario; unset: the one its truth snapshots name",
    )
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V",
                   help="a scenario override the run was started with, e.g. episode_steps=40")  # fmt: skip
    p.add_argument(
        "--paused", action="store_true", help="start paused at the first tick (resume from the map or the API)"
    )
    p.add_argument(
        "--exit-at-end",
        action="store_true",
        help="stop when the recording has played, instead of serving the final picture until Ctrl-C",
    )
    p.add_argument("--steps-out", type=Path, default=None, metavar="FILE.json",
                   help="write the shore's per-step coverage estimate (GET /coverage/steps) here when the replay stops")  # fmt: skip
    p.add_argument("--map-host", default="127.0.0.1", help="address the viser map binds (0.0.0.0 to share it)")
    p.add_argument("--map-port", type=int, default=8080, help="map port (0 = any free port; -1 = no map)")
    p.add_argument("--api-host", default="127.0.0.1", help="address the API binds")
    p.add_argument("--api-port", type=int, default=8000, help="API port (0 = any free port; -1 = no API)")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="a Host name the map and API answer to besides loopback and the bound address; repeatable")  # fmt: skip


def build(args: argparse.Namespace) -> ReplayStation:
    """The replay station for parsed arguments; SystemExit with one clear line when something is wrong."""
    from services.shore_station.access import Gate, resolve_token

    try:
        Gate(resolve_token()[0])  # a malformed FLEET_API_TOKEN is a clear error before anything starts
        link, same = parse_link(args.link)
        rec = read_recording(args.recording)
        config = station_config(rec, args.scenario, args.overrides, link, args.seed)
    except (RecordingError, ValueError, OSError) as exc:
        raise SystemExit(f"replay: {exc}") from exc
    player = ReplayPlayer(rec, Station(config), speed=args.speed, link_faults=True, paused=args.paused)
    if args.paused:
        player.seek(t_s=0.0)
    log.info("replay: %s, run %r, link %s", rec.path, rec.run, "same" if same else args.link)
    return ReplayStation(player, map_host=args.map_host, map_port=None if args.map_port < 0 else args.map_port,
                         api_host=args.api_host, api_port=None if args.api_port < 0 else args.api_port,
                         allow_hosts=tuple(args.allow_host))  # fmt: skip


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING, format="replay: %(levelname)s %(name)s: %(message)s")
    rs = build(args)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rec = rs.player.recording
    try:
        with rs:
            tail = f"/?token={rs.token}" if rs.token_generated else "/?token=$FLEET_API_TOKEN"
            print(f"replay: {rec.path} (run {rec.run!r}, {rec.n_usv} vessels, {len(rec.steps)} steps, "
                  f"{rs.player.end_s:.0f} s of replay time), link {args.link}, speed {_speed_label(args.speed)}", flush=True)  # fmt: skip
            print(f"replay: map  {rs.map.url + tail if rs.map else '(off)'}", flush=True)
            print(f"replay: API  {rs.api_url or '(off)'}  (OpenAPI at {rs.api_url}/docs; GET /replay; POST /replay/pause, "
                  "/replay/resume, /replay/seek, /replay/speed with 'Authorization: Bearer <token>')", flush=True)  # fmt: skip
            rs.run(stop, exit_at_end=args.exit_at_end)
    except OSError as exc:  # a taken port
        raise SystemExit(f"replay: {exc}") from exc
    finally:
        if args.steps_out is not None:
            args.steps_out.parent.mkdir(parents=True, exist_ok=True)
            args.steps_out.write_text(json.dumps({"recording": str(rec.path), "link": args.link,
                                                  "steps": rs.station.coverage_steps()}, indent=1))  # fmt: skip
    print(f"replay: stopped at {rs.player.describe().replace('**', '')}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="fleet replay", description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
