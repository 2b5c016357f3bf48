"""`./fleet replay`: a recording played into the real shore station, map and API.

Fast tests build real MCAP files with the sim's own recorder (`McapRecorder`) from the vessels'
real onboard reporter, and feed a second, "live" station the same frames the way the Zenoh
service does (exact on-air stamps, its own polling rhythm), so the replay's per-step coverage can
be compared with what that station saw. The slow tests record a real `./fleet up`, capture its
shore's per-step coverage from the live API, replay the recording, compare step by step, and open
the replayed map in headless Chromium.
"""

from __future__ import annotations

import argparse
import json
import math
import threading
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path

import numpy as np
import pytest

from protocol.beacon import Mode
from protocol.codec import encode
from protocol.keys import Keys
from protocol.messages import Action, Clock, Truth
from services.policy.onboard import OnboardReporter
from services.shore_station.fake import entity_frame
from services.shore_station.link import LinkParams
from services.shore_station.replay import (
    RecordingError,
    ReplayPlayer,
    add_arguments,
    build,
    parse_link,
    parse_speed,
    read_recording,
    station_config,
)
from services.shore_station.station import Station
from services.sim.recording import McapRecorder
from tests.net import free_tcp_port

N_USV = 3
STEPS = 14
"""Steps per synthetic episode (stamps 0 .. 28 s): the last decision's beacons (27, 28 s) are more than the
station's `frame_ahead_s` (20 s) ahead of the next episode's clock, so they are refused there, as live."""
RUN = "rtest"
TOKEN = "replay-test-token"


def _truth(step: int, t: float) -> Truth:
    return Truth(step=step, stamp_s=t, scenario="simple", seed=0, usv=np.zeros((N_USV, 7), np.float32),
                 obstacles=np.zeros((0, 6), np.float32), coverage=np.zeros((40, 40), np.uint8),
                 collisions=np.zeros(N_USV, np.uint32), coverage_rate=0.0)  # fmt: skip


def record_synthetic(path: Path, live: Station | None = None, episodes: int = 2, poll_hz: float = 7.0) -> None:
    """A two-episode recording of `N_USV` vessels through the sim's recorder; `live` hears the same frames.

    Order as the recorder hears a lockstep fleet: tick k, then each vessel's action for k and the
    beacon/status frames of that decision; the last decision of an episode arrives after the next
    episode's first tick. `live` gets exact stamps (the Zenoh attachment) and polls its links at
    `poll_hz` of its own wall clock, which runs at 3x sim time: nothing like the replay's rhythm.
    """
    keys = Keys(RUN)
    rec = McapRecorder(path)
    wall = [0.0]

    def live_tick(until: float) -> None:
        while live is not None and wall[0] + 1 / poll_hz <= until:
            wall[0] += 1 / poll_hz
            live.tick(wall[0])

    pending: list[tuple[int, bytes, float]] = []
    t_rec = 0.0
    for ep in range(episodes):
        reps = [OnboardReporter(i) for i in range(N_USV)]
        for k in range(STEPS + 1):
            t = 2.0 * k
            clock = Clock(step=k, stamp_s=t, episode=ep, done=k == STEPS)
            rec.write_sample(keys.sim_clock(), encode(clock), t_rec, source="sim")
            rec.write_sample(keys.truth(), encode(_truth(k, t)), t_rec, source="sim")
            live_tick(wall[0] + 2.0 / 3)
            if live is not None:
                live.on_clock(clock, wall[0])
            for usv, frame, stamp in pending:  # the last episode's final decision, late
                rec.write_sample(keys.beacon(usv) if len(frame) == 10 else keys.status(usv), frame, t_rec)
                if live is not None:
                    live.on_uplink(usv, frame, stamp, wall[0])
            pending = []
            for i, rep in enumerate(reps):
                x, y = 20 + 1.7 * t + 9 * ep, 30 + 55 * i + 0.4 * t * (1 + i)
                rec.write_sample(keys.action(i), encode(Action(usv=i, seq=k, stamp_s=t, action=1, flags=0, latency_ms=1.0, q_values=np.zeros(9, np.float32),
                                                               bundle="test")), t_rec, source=f"policy-{i}")  # fmt: skip
                for o in rep.step(
                    entity_frame(i, t, x, y, vx=1.7, vy=0.4 * (1 + i)), mode=Mode.COVERAGE, coverage=None, bundle="test"
                ):
                    if k == STEPS and ep < episodes - 1:
                        pending.append((i, o.frame, o.stamp_s))
                        continue
                    rec.write_sample(keys.beacon(i) if o.kind == "beacon" else keys.status(i), o.frame, t_rec)
                    if live is not None:
                        live.on_uplink(i, o.frame, o.stamp_s, wall[0])
            t_rec += 2.0
    live_tick(wall[0] + 3.0)
    rec.close()


def _player(path: Path, link: str = "same", speed: float = math.inf) -> ReplayPlayer:
    rec = read_recording(path)
    params, _ = parse_link(link)
    return ReplayPlayer(rec, Station(station_config(rec, "simple", [], params, 0)), speed=speed)


def _cells(rows: list[dict]) -> dict[tuple[int, int], int]:
    return {(r["episode"], r["step"]): r["cells_covered"] for r in rows}


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> tuple[Path, dict[tuple[int, int], int]]:
    """A synthetic recording and the per-step coverage of the station that heard it live."""
    path = tmp_path_factory.mktemp("replay") / "rec.mcap"
    live = Station(station_config_for_live())
    record_synthetic(path, live)
    return path, _cells(live.coverage_steps())


def station_config_for_live():
    from protocol.clock import ClockRules
    from services.shore_station.picture import PictureConfig
    from services.shore_station.station import StationConfig
    from services.sim.config import make_config

    cfg = make_config("simple")
    return StationConfig(n_usv=N_USV, picture=PictureConfig(harbour_w_m=cfg.map_w, harbour_h_m=cfg.map_h),
                         clock=ClockRules(dt_s=cfg.dt, max_episode_steps=cfg.episode_steps))  # fmt: skip


# ----------------------------------------------------------------------------- fast


def test_same_link_replay_reproduces_live_per_step_coverage(synthetic):
    path, live = synthetic
    p = _player(path)
    p.play_to_end()
    replayed = _cells(p.station.coverage_steps())
    assert len(live) == 2 * (STEPS + 1) and live[(1, STEPS)] > 100, live
    assert replayed == live
    assert p.station.refused["frame_from_last_episode"] == 2 * N_USV, (
        "the last decision's frames must be refused as live"
    )


def test_stamps_are_rebuilt_from_the_sending_decision(synthetic):
    path, _ = synthetic
    rec = read_recording(path)
    beacons = [ev for ev in rec.events if ev.kind == "uplink" and len(ev.payload) == 10]
    stamps = [ev.stamp_s for ev in beacons if ev.usv == 0]
    # Episode 0: one beacon a whole second from 0 to 28 s; episode 1 again from 0.
    assert stamps == [float(s) for s in range(2 * STEPS + 1)] * 2
    assert rec.n_usv == N_USV and rec.scenario == "simple" and rec.grid_shape == (40, 40)


def test_seeking_back_rebuilds_the_same_picture(synthetic):
    path, live = synthetic
    p = _player(path)
    p.seek(episode=1, step=9)
    assert p.state()["episode"] == 1 and p.state()["step"] == 9
    p.seek(episode=0, step=5)
    assert _cells(p.station.coverage_steps()) == {k: v for k, v in live.items() if k[0] == 0 and k[1] <= 5}
    p.play_to_end()
    assert _cells(p.station.coverage_steps()) == live
    assert p.seeks == 2


def test_pause_stops_the_replay_clock_and_speed_paces_it(synthetic):
    path, _ = synthetic
    p = _player(path, speed=10.0)
    p.advance(real_s=100.0)
    p.advance(real_s=101.0)
    assert p.cursor_s == pytest.approx(10.0)
    p.pause()
    p.advance(real_s=105.0)
    assert p.cursor_s == pytest.approx(10.0) and p.state()["step"] == 5
    p.resume()
    p.advance(real_s=106.0)
    p.set_speed("1")
    p.advance(real_s=107.0)
    assert p.cursor_s == pytest.approx(11.0)
    p.set_speed("max")
    while not p.finished:
        p.advance()
    assert p.state()["finished"] and p.state()["speed"] == "max"


def test_a_worse_link_loses_what_the_same_link_delivered(synthetic):
    path, live = synthetic
    p = _player(path, link="lossy")
    p.play_to_end()
    lossy = p.station
    received = sum(lossy.picture.tracks[u].counters.received for u in range(N_USV))
    lost = sum(lossy.links.link(u).up.stats.lost_random for u in range(N_USV))
    assert lost > 0 and received < (2 * STEPS + 1) * N_USV
    assert _cells(lossy.coverage_steps())[(1, STEPS)] <= live[(1, STEPS)]
    p2 = _player(path, link="loss=1.0")
    p2.play_to_end()
    assert all(v == 0 for v in _cells(p2.station.coverage_steps()).values())


def test_bad_input_is_a_clear_error(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP recording"):
        read_recording(junk)
    with pytest.raises(RecordingError, match="no such recording"):
        read_recording(tmp_path / "missing.mcap")
    empty = tmp_path / "empty.mcap"
    McapRecorder(empty).close()
    with pytest.raises(RecordingError, match="sim clock ticks of 0 runs"):
        read_recording(empty)
    with pytest.raises(ValueError, match="neither a profile"):
        parse_link("terrible")
    with pytest.raises(ValueError, match="must be a probability"):
        parse_link("loss=2")
    with pytest.raises(ValueError, match="unknown link parameter"):
        parse_link("lag=3")
    with pytest.raises(ValueError, match="must be 1, 10, max"):
        parse_speed("fast")
    with pytest.raises(ValueError, match="must be 1, 10, max"):
        parse_speed("-1")
    assert parse_speed("max") == math.inf and parse_speed("2.5") == 2.5


def test_bad_seek_and_wrong_harbour_say_what_is_wrong(synthetic):
    path, _ = synthetic
    p = _player(path)
    with pytest.raises(ValueError, match="episode 0 has steps 0 .. 14"):
        p.seek(episode=0, step=99)
    with pytest.raises(ValueError, match="outside the recording"):
        p.seek(t_s=1e6)
    with pytest.raises(ValueError, match="not both"):
        p.seek(t_s=1.0, step=2)
    with pytest.raises(RecordingError, match="40x40 cells"):
        station_config(read_recording(path), "complex", [], LinkParams(), 0)


def _args(path: Path, *extra: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args([str(path), *extra])


def _http(url: str, body: dict | None = None, token: str | None = None) -> tuple[int, dict]:
    headers = {"Content-Type": "application/json"} | ({"Authorization": f"Bearer {token}"} if token else {})
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method="GET" if body is None else "POST", headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read() or b"{}")


def test_replay_api_controls_keep_the_live_token_rules(synthetic, monkeypatch):
    path, live = synthetic
    monkeypatch.setenv("FLEET_API_TOKEN", TOKEN)
    rs = build(_args(path, "--scenario", "simple", "--speed", "max", "--paused", "--map-port", "-1", "--api-port", "0"))
    stop = threading.Event()
    with rs:
        loop = threading.Thread(target=rs.run, args=(stop,), daemon=True)
        loop.start()
        try:
            api = rs.api_url
            assert api.startswith("http://127.0.0.1:")
            code, state = _http(f"{api}/replay")
            assert code == 200 and state["paused"] and state["step"] == 0
            assert _http(f"{api}/replay/resume", {})[0] == 401
            assert _http(f"{api}/replay/resume", {}, token="wrong")[0] == 403
            assert _http(f"{api}/replay/seek", {"episode": 0, "step": 99}, TOKEN)[0] == 422
            assert _http(f"{api}/replay/seek", {"t_s": "soon"}, TOKEN)[0] == 422
            assert _http(f"{api}/replay/speed", {"speed": -3}, TOKEN)[0] == 422
            code, state = _http(f"{api}/replay/resume", {}, TOKEN)
            assert code == 200 and not state["paused"]
            deadline = time.monotonic() + 20
            while not _http(f"{api}/replay")[1]["finished"] and time.monotonic() < deadline:
                time.sleep(0.05)
            rows = _http(f"{api}/coverage/steps")[1]["steps"]
            assert _cells(rows) == live
            assert _http(f"{api}/replay/pause", {}, TOKEN)[1]["paused"]
            code, state = _http(f"{api}/replay/seek", {"episode": 1, "step": 3}, TOKEN)
            assert code == 200 and (state["episode"], state["step"]) == (1, 3) and not state["finished"]
            assert _cells(_http(f"{api}/coverage/steps?episode=1")[1]["steps"]) == {
                (1, s): live[(1, s)] for s in range(4)
            }
            assert _http(f"{api}/health")[1]["refused"]["no_token"] == 1
        finally:
            stop.set()
            loop.join(timeout=10)


# ----------------------------------------------------------------------------- slow: a real fleet

E2E_STEPS = 15
"""Steps per episode of the recorded run: 2 x 16 lockstep steps take ~50 s of wall time here; a last
decision's beacons (29, 30 s) are refused in the next episode, as `STEPS` explains."""


def record_with_live_steps(
    tmp: Path, run: str, record: Path, steps: int = E2E_STEPS, timeout_s: float = 300.0
) -> tuple[list[dict], object]:
    """Record a real 2-episode `./fleet up --scenario simple --mode lockstep` with its shore on, polling
    the live shore's `GET /coverage/steps` all along; (the last answer's rows, the finished FleetRun)."""
    from tests.e2e import FleetRun

    fleet = FleetRun(["--scenario", "simple", "--episodes", "2", "--mode", "lockstep", "--set", f"episode_steps={steps}",
                      "--record", str(record)], tmp, run)  # fmt: skip
    last: list[list[dict]] = [[]]
    done = threading.Event()

    def poll() -> None:
        while not done.is_set():
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{fleet.api_port}/coverage/steps", timeout=2) as r:
                    last[0] = json.loads(r.read())["steps"]
            except (OSError, ValueError):
                pass
            done.wait(0.05)

    fleet.start()
    poller = threading.Thread(target=poll, daemon=True)
    poller.start()
    try:
        code = fleet.wait(timeout_s)
    finally:
        done.set()
        poller.join(timeout=5)
    if code != 0 or not record.exists():
        raise RuntimeError(f"fleet up exited {code}:\n{fleet.output[-3000:]}")
    return last[0], fleet


def compare_steps(live: list[dict], replayed: list[dict]) -> tuple[int, list[str]]:
    """(steps compared, mismatches): every step the live shore reported, against the replay's.

    The live run's very last step is the one exception: its final beacons can still be in the air
    when `fleet up` stops the shore, so there the replay may hold more, never less."""
    rep = _cells(replayed)
    lv = _cells(live)
    final = max(lv) if lv else None
    bad = [f"episode {k[0]} step {k[1]}: live {v}, replay {rep.get(k)}" for k, v in sorted(lv.items())
           if (rep.get(k) != v if k != final else (rep.get(k) or -1) < v)]  # fmt: skip
    return len(lv), bad


@pytest.fixture(scope="module")
def fleet_recording(tmp_path_factory) -> tuple[Path, list[dict]]:
    tmp = tmp_path_factory.mktemp("fleet_replay")
    record = tmp / "run.mcap"
    live, _fleet = record_with_live_steps(tmp, "trep" + uuid.uuid4().hex[:6], record)
    return record, live


def _replay_in_thread(args: argparse.Namespace):
    rs = build(args)
    stop = threading.Event()
    rs.__enter__()
    loop = threading.Thread(target=rs.run, args=(stop,), daemon=True)
    loop.start()
    return rs, stop, loop


@pytest.mark.slow
def test_replay_of_a_real_fleet_recording_reproduces_the_live_shore_step_by_step(fleet_recording, monkeypatch):
    record, live = fleet_recording
    monkeypatch.setenv("FLEET_API_TOKEN", TOKEN)
    rs, stop, loop = _replay_in_thread(_args(record, "--speed", "max", "--link", "same", "--set", f"episode_steps={E2E_STEPS}",
                                             "--map-port", "-1", "--api-port", "0"))  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while not _http(f"{rs.api_url}/replay")[1]["finished"] and time.monotonic() < deadline:
            time.sleep(0.1)
        replayed = _http(f"{rs.api_url}/coverage/steps")[1]["steps"]
    finally:
        stop.set()
        loop.join(timeout=10)
        rs.__exit__(None, None, None)
    n, bad = compare_steps(live, replayed)
    episodes = {r["episode"] for r in live}
    assert episodes == {0, 1}, f"the live shore did not report both episodes: {sorted(episodes)}"
    assert n >= 2 * (E2E_STEPS + 1) - 1, f"the live shore reported only {n} steps"
    assert max(r["cells_covered"] for r in live) > 50, "the live shore's picture never grew"
    assert not bad, "replay differs from the live shore:\n" + "\n".join(bad)


@pytest.mark.slow
@pytest.mark.browser
def test_replayed_map_shows_the_recording_in_a_real_browser(fleet_recording, monkeypatch, tmp_path):
    import cv2

    from tests.shore_map_browser import Chromium, chromium_path, layers, shoot_when_drawn

    chromium_path()
    record, _live = fleet_recording
    monkeypatch.setenv("FLEET_API_TOKEN", TOKEN)
    port = free_tcp_port()
    rs, stop, loop = _replay_in_thread(_args(record, "--speed", "10", "--set", f"episode_steps={E2E_STEPS}",
                                             "--map-port", str(port), "--api-port", "0"))  # fmt: skip
    try:
        with Chromium(1280, 800) as b:
            b.open(f"{rs.map.url}/?token={TOKEN}")
            shot = shoot_when_drawn(b, timeout_s=90)
            assert "Replay" in b.text(), b.text()
            # The map's own Pause button, clicked in the page, pauses the replay.
            b.eval("[...document.querySelectorAll('button')].find(e => e.textContent.trim() == 'Pause').click()")
            deadline = time.monotonic() + 15
            while not rs.player.paused and time.monotonic() < deadline:
                time.sleep(0.2)
            assert rs.player.paused, "the map's Pause button did not pause the replay"
            code, state = _http(f"{rs.api_url}/replay/seek", {"episode": 1, "step": 12}, TOKEN)
            assert code == 200
            want = _http(f"{rs.api_url}/fleet")[1]["coverage"]["rate"]
            deadline = time.monotonic() + 30
            while f"coverage (shore) {want:.1%}" not in b.text() and time.monotonic() < deadline:
                time.sleep(0.5)
            text = b.text()
            time.sleep(3.0)  # the canvas trails the panel by a moment
            paused_shot = b.screenshot()
    finally:
        stop.set()
        loop.join(timeout=10)
        rs.__exit__(None, None, None)
    cv2.imwrite(str(tmp_path / "replay_a.png"), shot)
    cv2.imwrite(str(tmp_path / "replay_b.png"), paused_shot)
    assert f"coverage (shore) {want:.1%}" in text, f"the panel does not show the replayed coverage {want:.1%}:\n{text}"
    assert "episode 1 step 12" in text and "paused" in text, text
    seen = layers(paused_shot)
    assert seen["unsurveyed"] + seen["surveyed"] > 0.15 * 1280 * 800, f"the sea is not drawn ({seen}); see {tmp_path}"
    assert seen["surveyed"] > 300, f"no replayed coverage shading ({seen}); see {tmp_path}"
