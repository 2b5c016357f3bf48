"""The README's shore-map figure: the browser test's three-vessel station, rendered by headless Chromium.

    .venv/bin/python benchmarks/shore_map_figure.py [--out benchmarks/results/shore_map.png]

Live, stale and lost vessels with the truth overlay on, exactly as `tests/test_shore_map.py` sees
them. Needs Debian's Chromium (`apt-get install chromium`); refuses to write a figure in which
a vessel state is not drawn.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.shore_map_browser import HUES, MIN_STATE_PIXELS, render_station_map, state_pixels  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "shore_map.png", help="PNG to write")
    args = ap.parse_args()
    shot = render_station_map()
    missing = [s for s in HUES if state_pixels(shot.image_bgr, s) <= MIN_STATE_PIXELS]
    if not shot.connected or missing:
        sys.stderr.write(
            f"shore_map_figure: no figure written (websocket open: {shot.connected}, not drawn: {missing})\n"
        )
        return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), shot.image_bgr)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
