"""`./fleet replay` measured, and the README's replay figure, from one real recording.

    .venv/bin/python benchmarks/replay_figure.py [--steps 40] [--out benchmarks/results/replay_map.png]

Records a real `./fleet up --scenario simple --episodes 2 --mode lockstep --set episode_steps=N
--record ...` (shore on, its `GET /coverage/steps` polled all along), then replays the recording:
`--link same` at `max` speed compared step by step with the live shore; `lossy` and `vhf` beside it;
how long a full play and a seek back to the last step take, against the live run's own wall time
(measured in the same run). Writes benchmarks/results/replay.json and a headless-Chromium
screenshot of the replayed map, paused at the final step of the second episode. Needs Debian's
Chromium (`apt-get install chromium`); refuses to write a figure without the sea or the coverage.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
import uuid
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.shore_station.replay import ReplayPlayer, ReplayStation, parse_link, read_recording, station_config  # noqa: E402
from services.shore_station.station import Station  # noqa: E402
from tests.shore_map_browser import Chromium, layers, shoot_when_drawn  # noqa: E402
from tests.test_shore_replay import compare_steps, record_with_live_steps  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
REPEATS = 5
"""Full plays timed at `max` speed (median reported)."""


def _player(rec, link: str, overrides: list[str]) -> ReplayPlayer:
    params, _ = parse_link(link)
    return ReplayPlayer(rec, Station(station_config(rec, None, overrides, params, 0)), speed=math.inf)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=40, help="episode_steps of the recorded run")
    p.add_argument("--out", type=Path, default=RESULTS / "replay_map.png")
    args = p.parse_args()
    overrides = [f"episode_steps={args.steps}"]
    tmp = Path(tempfile.mkdtemp(prefix="replay-bench-"))
    record = tmp / "run.mcap"
    t0 = time.monotonic()
    live, _fleet = record_with_live_steps(tmp, "brep" + uuid.uuid4().hex[:6], record, steps=args.steps, timeout_s=600)
    live_wall_s = time.monotonic() - t0
    rec = read_recording(record)

    plays = []
    for _ in range(REPEATS):
        pl = _player(rec, "same", overrides)
        t1 = time.perf_counter()
        pl.play_to_end()
        plays.append(time.perf_counter() - t1)
    same = pl.station.coverage_steps()
    n, bad = compare_steps(live, same)
    t1 = time.perf_counter()
    last = max(rec.steps)
    pl.seek(episode=0, step=0)
    pl.seek(episode=last[0], step=last[1])
    seek_s = time.perf_counter() - t1
    plays.sort()
    rows = {"same": same}
    for link in ("lossy", "vhf"):
        other = _player(rec, link, overrides)
        other.play_to_end()
        rows[link] = other.station.coverage_steps()
    final = {k: v[-1]["rate"] for k, v in rows.items()}
    out = {
        "recording": {"scenario": "simple", "episodes": 2, "episode_steps": args.steps, "n_usv": rec.n_usv,
                      "events": len(rec.events), "replay_s": rec.end_s},
        "same_link": {"steps_compared": n, "mismatches": bad, "exact": not bad},
        "final_step_coverage_rate": final,
        "timing_s": {"live_fleet_up_wall": round(live_wall_s, 1), "replay_max_play_median": round(plays[len(plays) // 2], 4),
                     "seek_back_then_forward": round(seek_s, 4)},
        "live_coverage_steps": live, "replay_same_coverage_steps": same,
    }  # fmt: skip
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "replay.json").write_text(json.dumps(out, indent=1))
    print(f"{'measure':44s} value")
    print(f"{'steps compared (live vs replay --link same)':44s} {n}  mismatches {len(bad)}")
    for k, v in final.items():
        print(f"{'final-step shore coverage, link ' + k:44s} {v:.1%}")
    print(f"{'live fleet up wall time (same run)':44s} {live_wall_s:.1f} s")
    print(f"{'replay --speed max, full play (median of 5)':44s} {plays[len(plays) // 2] * 1e3:.0f} ms")
    print(f"{'seek to step 0, then to the last step':44s} {seek_s * 1e3:.0f} ms")

    os.environ["FLEET_API_TOKEN"] = token = "replay-figure-" + uuid.uuid4().hex[:8]
    pl = _player(rec, "same", overrides)
    pl.seek(episode=last[0], step=last[1])
    pl.pause()
    with ReplayStation(pl, map_port=0, api_port=None) as rs, Chromium(1280, 800) as b:
        rs.map.update(pl.wall(), force=True)
        b.open(f"{rs.map.url}/?token={token}")
        shot = shoot_when_drawn(b, timeout_s=90)
        time.sleep(3.0)
        rs.map.update(pl.wall(), force=True)
        time.sleep(2.0)
        shot = b.screenshot()
    seen = layers(shot)
    if seen["unsurveyed"] + seen["surveyed"] < 0.15 * 1280 * 800 or seen["surveyed"] < 300:
        print(f"refusing to write {args.out}: the sea or the coverage is missing ({seen})", file=sys.stderr)
        return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), shot)
    print(f"wrote {args.out} and {RESULTS / 'replay.json'}")
    return 0 if not bad else 1


if __name__ == "__main__":
    raise SystemExit(main())
