"""The operator's map against a LIVE fleet: a real `fleet up --scenario simple --mode lockstep`,
its map opened with the fleet's token in headless Chromium at 1280x800 and 1920x1080.

From pixels: the sea and the coverage shading are drawn, and the surveyed area grows between two
screenshots 12 s apart in one episode. From the page's text (DevTools `document.body.innerText`): every vessel's row
is there with its state, and viser's software-WebGL notice is gone. Fails loudly without Chromium.
"""

from __future__ import annotations

import re
import time
import uuid

import cv2
import pytest

from tests.shore_map_browser import Chromium, LiveFleet, chromium_path, layers, shoot_when_drawn

N_USV = 4
"""The simple scenario's fleet."""


ONE_EPISODE = ["--set", "episode_steps=100000", "--set", "done_coverage=2", "--set", "energy_capacity=1e9"]
"""Lockstep runs a 300-step episode in ~25 s of wall time here, and two software-rendered screenshots
take longer than that: one long episode (no truncation, no early end, no flat batteries) keeps both
shots in it."""
GAP_S = 12.0
"""Wall time between the two shots: far more than the canvas lags behind the panel (a few seconds)."""


def _coverage(text: str) -> float:
    """The panel's `coverage (shore) N %` as a fraction, or -1."""
    found = re.search(r"coverage \(shore\) ([\d.]+)%", text)
    return float(found.group(1)) / 100 if found else -1.0


@pytest.mark.slow
@pytest.mark.browser
def test_live_fleet_map_shows_sea_growing_coverage_and_every_vessel_row(tmp_path):
    chromium_path()  # raises with how to install it
    run = "tmap" + uuid.uuid4().hex[:6]
    args = ["--scenario", "simple", "--mode", "lockstep", "--duration", "300", *ONE_EPISODE]
    with LiveFleet(args, run, tmp_path / "fleet.log") as fleet:
        fleet.wait_live(N_USV, timeout_s=150)
        assert fleet.token(), f"no map token found for run {run}:\n{fleet.output()[-2000:]}"
        sizes = ((1280, 800), (1920, 1080))
        with Chromium(*sizes[0]) as small, Chromium(*sizes[1]) as large:
            browsers = (small, large)
            for b in browsers:
                b.open(fleet.map_url)
            for b in browsers:
                shoot_when_drawn(b, timeout_s=90)
            episode = fleet.episode()
            first = [(b.screenshot(), _coverage(b.text())) for b in browsers]
            time.sleep(GAP_S)
            second = [(b.screenshot(), _coverage(b.text())) for b in browsers]
            texts = [b.text() for b in browsers]
            requested = [u for b in browsers for u in b.requested]
        assert fleet.episode() == episode, "an episode ended between the shots (ONE_EPISODE did not hold)"
    for (width, height), (a, cov_a), (b, cov_b), text in zip(sizes, first, second, texts, strict=True):
        cv2.imwrite(str(tmp_path / f"live_{width}_a.png"), a)
        cv2.imwrite(str(tmp_path / f"live_{width}_b.png"), b)
        before, after = layers(a), layers(b)
        sea = before["unsurveyed"] + before["surveyed"]
        assert sea > 0.15 * width * height, f"{width}x{height}: the sea is not drawn ({before}); see {tmp_path}"
        assert before["surveyed"] > 500, f"{width}x{height}: no coverage shading ({before}); see {tmp_path}"
        assert cov_b > cov_a, f"the shore's coverage did not grow ({cov_a:.1%} -> {cov_b:.1%})"
        assert after["surveyed"] > before["surveyed"], (
            f"{width}x{height}: the shading did not grow while the panel went {cov_a:.1%} -> {cov_b:.1%}: "
            f"{before} -> {after}; see {tmp_path}"
        )
        for u in range(N_USV):
            assert any(f"{u}\t{s}" in text for s in ("LIVE", "STALE", "LOST")), f"usv {u}'s row missing:\n{text}"
        assert "Software WebGL rendering detected" not in text
    foreign = [u for u in requested if not u.startswith(("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:"))]
    assert not foreign, f"the map fetched from outside the station: {foreign}"
