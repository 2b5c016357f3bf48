"""Hazard map of moored submerged hazards: remembered beyond the fan, forgotten when missed in
view, floating or ghostly; bad input ignored and counted; the pipeline reports remembered hazards."""

import numpy as np
import pytest

from services.perception.config import HazardMapConfig, PerceptionConfig
from services.perception.encoders import EncoderConfig, random_bundle
from services.perception.evaluate import DetectionScore, score_frame
from services.perception.hazard_map import HazardMap
from services.perception.pipeline import PerceptionPipeline
from services.policy.baselines import make_policy
from services.sim.config import make_config
from services.sim.core import BatchedSim

FOV, RANGE = np.deg2rad(130.0), 60.0
HAZARD = np.array([100.0, 140.0])


def sight(m: HazardMap, t: float, own_xy, heading: float, xy=None, radius=5.0, std=1.5):
    """One ping from own_xy: the hazard's sighting(s) `xy` (None = the sonar saw nothing)."""
    xy = np.zeros((0, 2)) if xy is None else np.asarray(xy, float).reshape(-1, 2)
    m.update(t, xy, np.full(len(xy), radius), np.full(len(xy), std), np.asarray(own_xy, float), heading, 0.7, FOV, RANGE)


def pass_by(m: HazardMap, rng, pings: int = 6) -> float:
    """The vessel heads north past the hazard 15 m to its west, seeing it on every ping while ahead."""
    t = 0.0
    for k in range(pings):
        own = np.array([85.0, 90.0 + 8.0 * k])
        rel = HAZARD - own
        ahead = abs(np.arctan2(rel[0], rel[1])) < FOV / 2 - 0.2  # bearing from north
        sight(m, t, own, np.pi / 2, HAZARD + rng.normal(0, 0.3, 2) if ahead else None)
        t += 4.0
    return t


def test_moored_hazard_is_remembered_behind_the_vessel():
    rng = np.random.default_rng(0)
    m = HazardMap()
    t = pass_by(m, rng, pings=6)
    # Now 20 m past it, heading on north: it lies behind, outside the fan.
    for k in range(4):
        sight(m, t + 4.0 * k, np.array([85.0, 160.0 + 4.0 * k]), np.pi / 2)
    assert m.confirmed().sum() == 1
    assert np.linalg.norm(m.xy_E2[m.confirmed()][0] - HAZARD) < 0.6
    assert abs(m.radius_E[0] - 5.0) < 1e-9 and m.forgotten["missed"] == 0


def test_hazard_the_sonar_should_see_but_does_not_is_forgotten():
    rng = np.random.default_rng(1)
    m = HazardMap()
    t = pass_by(m, rng, pings=4)
    assert m.confirmed().sum() == 1
    for k in range(HazardMapConfig().max_misses):  # straight at it, 30 m off, nothing echoes
        sight(m, t + 4.0 * k, HAZARD - [0.0, 30.0], np.pi / 2)
    assert m.n == 0 and m.forgotten["missed"] == 1


def test_sightings_that_drift_with_the_current_are_dropped_as_floating():
    m = HazardMap()
    for k in range(6):
        t = 4.0 * k
        sight(m, t, np.array([85.0, 90.0]), np.pi / 2, HAZARD + np.array([0.6, 0.0]) * t)
    assert m.n == 0 and m.forgotten["floating"] >= 1


def test_a_ghost_seen_once_expires_and_is_never_reported():
    m = HazardMap()
    sight(m, 0.0, np.array([85.0, 90.0]), np.pi / 2, [[150.0, 140.0]])
    assert not m.confirmed().any()
    for k in range(1, 5):  # out of view (the vessel turned west), never seen again
        sight(m, 4.0 * k, np.array([85.0, 90.0]), np.pi)
    assert m.n == 0 and m.forgotten["ghost"] == 1


def test_two_sightings_of_one_hazard_in_one_ping_end_as_one_entry():
    rng = np.random.default_rng(2)
    m = HazardMap()
    for k in range(4):
        own = np.array([100.0, 90.0 + 4.0 * k])
        split = HAZARD + np.array([[-2.0, 0.0], [2.0, 0.0]]) + rng.normal(0, 0.2, (2, 2))  # one arc broken in two
        sight(m, 4.0 * k, own, np.pi / 2, split)
    assert m.n == 1 and m.forgotten["merged"] >= 1


def test_nan_sightings_are_ignored_counted_and_never_poison_an_entry():
    rng = np.random.default_rng(3)
    m = HazardMap()
    pass_by(m, rng, pings=4)
    before = m.xy_E2.copy()
    bad = np.array([[np.nan, 140.0], [100.0, np.inf], HAZARD])
    m.update(16.0, bad, np.array([5.0, 5.0, np.nan]), np.full(3, 1.5), np.array([85.0, 110.0]), np.pi / 2, 0.7, FOV, RANGE)
    assert m.rejected_nonfinite == 3
    m.update(20.0, HAZARD[None], np.array([5.0]), np.array([1.5]), np.array([np.nan, 110.0]), np.pi / 2, 0.7, FOV, RANGE)
    assert m.rejected_nonfinite == 4  # a pose with NaN: the sighting cannot be placed
    assert np.isfinite(m.xy_E2).all() and np.isfinite(m.var_E).all() and np.isfinite(m.radius_E).all()
    assert np.allclose(m.xy_E2, before, atol=1e-9)
    with pytest.raises(ValueError, match="2 cluster positions but 1 radii"):
        m.update(24.0, np.zeros((2, 2)), np.ones(1), np.ones(1), np.zeros(2), 0.0, 0.7, FOV, RANGE)


SMALL = EncoderConfig(resnet_width=8, vision_dim=16, sonar_dim=8, state_dim=8, pointnet_widths=(16, 32), state_hidden=16)


def submerged_detection(use_hazard_map: bool) -> tuple[float, int, int]:
    """(submerged recall, submerged truth count, hits on submerged hazards outside the sonar fan)."""
    cfg = make_config("complex", n_usv=4, n_obstacles=40, submerged_fraction=0.5)
    enc = random_bundle(0, SMALL)
    settings = PerceptionConfig.from_scenario(cfg, PerceptionConfig(use_hazard_map=use_hazard_map))
    sim = BatchedSim(cfg, batch=1, seed=7)
    driver = make_policy("boustrophedon", cfg)
    pipes = [PerceptionPipeline(i, cfg.n_usv, cfg, enc, settings) for i in range(cfg.n_usv)]
    total, outside = DetectionScore(), 0
    for k in range(50):
        truth = sim.truth(0)
        msgs = sim.sensor_messages_batch(0)
        for i, p in enumerate(pipes):
            f = p.step(sim.time_s, msgs[i])
            if k < 3:
                continue
            s = score_frame(f, truth)
            total.add(s)
            me = truth.usv[i]
            for j, _ in s.matched:
                rel = truth.obstacles[j, :2] - me[:2]
                bearing = np.angle(np.exp(1j * (np.arctan2(rel[1], rel[0]) - me[2])))
                outside += bool(truth.obstacles[j, 5] > 0.5 and abs(bearing) > cfg.sonar_fov / 2)
        sim.step(driver.act_sim(sim))
    s = total.summary()
    return s["submerged"]["recall"], s["submerged"]["n_truth"], outside


def test_the_pipeline_reports_remembered_hazards_in_the_complex_harbour():
    with_map, n, outside_with = submerged_detection(True)
    without, _, outside_without = submerged_detection(False)
    assert n > 60
    assert with_map > without + 0.03 and with_map > 0.85
    assert outside_with > outside_without  # hazards beside and behind the vessel, out of the fan
