"""The README's shore-map figures, rendered by headless Chromium.

    .venv/bin/python benchmarks/shore_map_figure.py [--out benchmarks/results/shore_map.png]
    .venv/bin/python benchmarks/shore_map_figure.py --live [--out benchmarks/results/shore_map_live.png]

Default: the browser test's three-vessel station (live, stale and lost vessels, truth overlay
on), exactly as `tests/test_shore_map.py` sees it. `--live`: a real `./fleet up --scenario
complex` (eight vessels, real time), shot at 1600x1000 once the shore's coverage passes
`--min-coverage`, truth overlay off, as an operator sees it, after two faults sent through the
API with the fleet's token: the last vessel's uplink cut (LOST), the middle one's 90 % lossy (STALE). Needs Debian's Chromium
(`apt-get install chromium`); refuses to write a figure in which a layer or a vessel is missing.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import urllib.request
import uuid
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.shore_map_browser import (  # noqa: E402
    HUES,
    MIN_STATE_PIXELS,
    Chromium,
    LiveFleet,
    layers,
    render_station_map,
    shoot_when_drawn,
    state_pixels,
)

RESULTS = ROOT / "benchmarks" / "results"


def fake(out: Path) -> int:
    shot = render_station_map()
    missing = [s for s in HUES if state_pixels(shot.image_bgr, s) <= MIN_STATE_PIXELS]
    if not shot.connected or missing:
        sys.stderr.write(f"shore_map_figure: no figure written (websocket open: {shot.connected}, not drawn: {missing})\n")
        return 1
    cv2.imwrite(str(out), shot.image_bgr)
    print(f"wrote {out}")
    return 0


def live(out: Path, size: tuple[int, int], min_coverage: float, scenario: str, log: Path) -> int:
    run = "fig" + uuid.uuid4().hex[:6]
    with LiveFleet(["--scenario", scenario, "--duration", "600"], run, log) as fleet:
        f = fleet.wait_live(1, timeout_s=240)
        n_usv = f["n_usv"]
        deadline = time.monotonic() + 300
        while (f := fleet.fleet()) is None or f["coverage"]["rate"] < min_coverage or f["counts"]["live"] < n_usv:
            if time.monotonic() > deadline:
                sys.stderr.write(f"shore_map_figure: coverage never reached {min_coverage:.0%} with all live: {f and f['counts']}\n")
                return 1
            time.sleep(1.0)
        with Chromium(*size) as b:
            b.open(fleet.map_url)
            shoot_when_drawn(b, timeout_s=90)
            # An operator's faults through the API, with the token: one vessel's uplink cut (it goes LOST),
            # another's made 90 % lossy (it flickers STALE).
            token = fleet.token()
            post(fleet.api_port, token, f"/link/{n_usv - 1}/faults", {"cut_s": 3000, "direction": "up"})
            post(fleet.api_port, token, f"/link/{n_usv // 2}/faults", {"set": {"loss": 0.9}, "direction": "up"})
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                time.sleep(0.5)
                f = fleet.fleet()
                if f and f["counts"]["lost"] >= 1 and f["counts"]["stale"] >= 1:
                    break
            time.sleep(1.0)
            shot, text = b.screenshot(), b.text()
    seen = layers(shot)
    rows = [u for u in range(n_usv) if not any(f"{u}\t{s}" in text for s in ("LIVE", "STALE", "LOST"))]
    if seen["unsurveyed"] < 20_000 or seen["surveyed"] < 20_000 or rows:
        sys.stderr.write(f"shore_map_figure: no figure written (layers {seen}, vessel rows missing {rows})\n")
        return 1
    cv2.imwrite(str(out), shot)
    print(f"wrote {out} (coverage {f['coverage']['rate']:.1%}, t = {f['t_s']:.0f} s, layers {seen})")
    return 0


def post(api_port: int, token: str, path: str, body: dict) -> None:
    req = urllib.request.Request(f"http://127.0.0.1:{api_port}{path}", data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json", "Authorization": f"Bearer {token}"})  # fmt: skip
    with urllib.request.urlopen(req, timeout=5) as r:
        r.read()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--live", action="store_true", help="shoot a real ./fleet up instead of the three-vessel test station")
    ap.add_argument("--out", type=Path, default=None, help="PNG to write (default: benchmarks/results/shore_map[_live].png)")
    ap.add_argument("--scenario", default="complex", help="--live: the fleet's scenario")
    ap.add_argument("--size", type=int, nargs=2, default=(1600, 1000), metavar=("W", "H"), help="--live: window size")
    ap.add_argument("--min-coverage", type=float, default=0.35, help="--live: shoot once the shore's coverage passes this")
    args = ap.parse_args()
    out = args.out or RESULTS / ("shore_map_live.png" if args.live else "shore_map.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.live:
        return live(out, tuple(args.size), args.min_coverage, args.scenario, Path("/tmp") / f"shore_map_figure-{uuid.uuid4().hex[:6]}.log")
    return fake(out)


if __name__ == "__main__":
    sys.exit(main())
