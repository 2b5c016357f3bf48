"""Tracker on constructed trajectories; own-ship filter; entity ordering, padding, mask; coverage crop."""

import numpy as np

from protocol.messages import N_TOKENS, TokenType
from services.perception.config import TrackerConfig
from services.perception.entities import CoverageBelief, build_entities
from services.perception.sonar import LAYER_DEEP, LAYER_SHALLOW
from services.perception.tracking import SOURCE_RADAR, SOURCE_SONAR, Contacts, CurrentEstimator, OwnShipFilter, Tracker


def radar(xy, size):
    xy = np.asarray(xy, float).reshape(-1, 2)
    return Contacts(xy, np.full(len(xy), size), SOURCE_RADAR, 1.0)


def test_constant_velocity_target_is_tracked_with_its_velocity():
    rng = np.random.default_rng(0)
    tr = Tracker(TrackerConfig())
    for k in range(15):
        t = 2.0 * k
        truth = np.array([10.0 + 0.4 * t, 5.0 - 0.3 * t])
        tr.predict(t)
        tr.associate(radar(truth + rng.normal(0, 0.5, 2), 4.0), np.array([False]))
        tr.end_step(np.ones(tr.n, bool))
    assert tr.n == 1 and tr.confirmed()[0]
    assert np.linalg.norm(tr.X_T4[0, :2] - truth) < 1.0
    assert np.linalg.norm(tr.X_T4[0, 2:] - [0.4, -0.3]) < 0.15
    assert tr.types()[0] == TokenType.OBSTACLE_SURFACE


def test_two_crossing_targets_keep_their_tracks():
    tr = Tracker()
    for k in range(12):
        t = 2.0 * k
        a, b = np.array([0.0 + 1.0 * t, 0.0]), np.array([24.0 - 1.0 * t, 8.0])
        tr.predict(t)
        tr.associate(radar([a, b], 4.0), np.array([False, False]))
        tr.end_step(np.ones(tr.n, bool))
    assert tr.n == 2
    vx = sorted(tr.X_T4[:, 2])
    assert abs(vx[0] + 1.0) < 0.2 and abs(vx[1] - 1.0) < 0.2


def test_a_single_ghost_never_confirms_and_is_dropped():
    tr = Tracker()
    tr.predict(0.0)
    tr.associate(Contacts(np.array([[30.0, 0.0]]), np.array([2.0]), SOURCE_SONAR, 1.5))
    tr.end_step(np.ones(1, bool))
    assert not tr.confirmed().any()
    for k in range(1, 6):
        tr.predict(2.0 * k)
        tr.end_step(np.ones(tr.n, bool))
    assert tr.n == 0


def test_sonar_only_target_is_submerged_and_radar_size_band_gives_teammates():
    tr = Tracker()
    for k in range(3):
        tr.predict(2.0 * k)
        tr.associate(Contacts(np.array([[40.0, 0.0]]), np.array([5.0]), SOURCE_SONAR, 1.5))
        tr.associate(radar([[0.0, 20.0]], 2.0), np.array([True]))
        tr.end_step(np.ones(tr.n, bool))
    types = dict(zip(tr.X_T4[:, 0].round().astype(int), tr.types()))
    assert types[40] == TokenType.OBSTACLE_SUBMERGED
    assert types[0] == TokenType.TEAMMATE


def test_radar_and_sonar_on_one_object_make_one_track():
    tr = Tracker()
    for k in range(3):
        tr.predict(2.0 * k)
        tr.associate(radar([[20.0, 0.0]], 5.0), np.array([False]))
        tr.associate(Contacts(np.array([[20.8, 0.4]]), np.array([5.0]), SOURCE_SONAR, 1.5))
        tr.end_step(np.ones(tr.n, bool))
    assert tr.n == 1 and tr.types()[0] == TokenType.OBSTACLE_SURFACE


def test_own_ship_filter_smooths_gps_noise():
    rng = np.random.default_rng(0)
    f = OwnShipFilter(gps_sigma_m=2.5, velocity_sigma=0.05)
    errs, raw = [], []
    for k in range(60):
        t = 2.0 * k
        truth = np.array([10.0 + 2.0 * t, 20.0])
        gps = truth + rng.normal(0, 2.5, 2)
        est = f.update(t, gps, np.array([2.0, 0.0]) + rng.normal(0, 0.05, 2), True)
        if k > 10:
            errs.append(np.linalg.norm(est - truth))
            raw.append(np.linalg.norm(gps - truth))
    assert np.sqrt(np.mean(np.square(errs))) < 0.5 * np.sqrt(np.mean(np.square(raw)))


def test_entities_are_ordered_padded_and_masked():
    rel = np.array([[25.0, 0.0], [5.0, 0.0], [0.0, 10.0], [40.0, 0.0], [3.0, 3.0]] + [[float(i), 20.0] for i in range(12)])
    types = np.array([TokenType.OBSTACLE_SURFACE, TokenType.OBSTACLE_SUBMERGED, TokenType.TEAMMATE, TokenType.OBSTACLE_SURFACE, TokenType.TEAMMATE] + [TokenType.OBSTACLE_SURFACE] * 12, np.uint8)
    n = len(rel)
    kin, mask, tok = build_entities(rel, np.zeros((n, 2)), np.full(n, 3.0), types, np.ones(n), np.array([1.0, 2.0]), 2.0)
    assert kin.shape == (N_TOKENS, 7) and mask.shape == (N_TOKENS,)
    assert tok[0] == TokenType.SELF and tuple(kin[0, :4]) == (0.0, 0.0, 1.0, 2.0)
    assert list(tok[1:3]) == [TokenType.TEAMMATE, TokenType.TEAMMATE]
    assert np.linalg.norm(kin[1, :2]) <= np.linalg.norm(kin[2, :2])
    d = np.linalg.norm(kin[3:, :2], axis=1)
    assert np.all(np.diff(d[mask[3:]]) >= 0)
    assert mask.sum() == 1 + 2 + 10  # 40 m contact is out of range, only 10 obstacles kept
    assert (kin[mask, 5] == tok[mask]).all()
    few = build_entities(rel[:1], np.zeros((1, 2)), np.ones(1), types[:1], np.ones(1), np.zeros(2), 2.0)
    assert few[1].sum() == 2 and (few[2][2:] == TokenType.PAD).all() and not few[0][2:].any()


def test_coverage_crop_is_north_up_with_self_in_the_centre_and_minus_one_outside():
    cov = CoverageBelief(map_w=100.0, map_h=100.0, cell_m=5.0, swath_m=7.5, crop=16)
    cov.mark(np.array([[52.5, 52.5]]))
    crop = cov.crop_at(52.5, 52.5)
    assert crop[8, 8] == 1.0 and crop[8, 9] == 1.0 and crop[0, 0] == 0.0
    cov.mark(np.array([[52.5, 67.5]]))  # 15 m north: 3 rows up in grid index
    crop = cov.crop_at(52.5, 52.5)
    assert crop[11, 8] == 1.0
    edge = cov.crop_at(2.0, 2.0)
    assert (edge[:8] == -1).all() and (edge[:, :8] == -1).all() and (edge[8:, 8:] >= 0).all()


def test_current_is_estimated_from_nav_once_headings_differ():
    rng = np.random.default_rng(2)
    est, current = CurrentEstimator(), np.array([0.4, -0.3])
    for k in range(12):  # a lane north, then one east: the crab across each heading gives one component
        heading = np.pi / 2 if k < 6 else 0.0
        v_ground = 2.5 * np.array([np.cos(heading), np.sin(heading)]) + current + rng.normal(0, 0.05, 2)
        est.update(heading + rng.normal(0, 0.02), v_ground)
        if k == 4:
            assert not est.valid and not est.current_xy.any()  # one heading only: not yet
    assert est.valid and np.linalg.norm(est.current_xy - current) < 0.08
    est.update(float("nan"), np.array([1.0, 0.0]))  # a bad fix changes nothing
    assert np.isfinite(est.current_xy).all()


def test_deep_and_shallow_echoes_on_one_spot_keep_two_tracks():
    tr = Tracker()
    for k in range(4):
        tr.predict(2.0 * k)
        tr.associate(radar([[20.0, 0.0]], 4.0), np.array([False]))  # debris floating over...
        tr.associate(Contacts(np.array([[20.5, 1.0], [20.0, 0.2]]), np.array([5.0, 4.0]), SOURCE_SONAR, 1.0, np.array([LAYER_DEEP, LAYER_SHALLOW], np.int8)))  # ...a hazard
        tr.end_step(np.ones(tr.n, bool))
    assert tr.n == 2
    assert sorted(tr.types().tolist()) == [TokenType.OBSTACLE_SURFACE, TokenType.OBSTACLE_SUBMERGED]


def test_a_floating_object_track_starts_at_the_current_and_a_deep_one_at_rest():
    tr = Tracker()
    tr.current_xy = np.array([0.5, 0.2])
    tr.predict(0.0)
    tr.associate(Contacts(np.array([[40.0, 0.0], [0.0, 40.0]]), np.array([4.0, 5.0]), SOURCE_SONAR, 1.5, np.array([LAYER_SHALLOW, LAYER_DEEP], np.int8)))
    assert np.allclose(tr.X_T4[0, 2:], [0.5, 0.2]) and np.allclose(tr.X_T4[1, 2:], 0.0)
    assert tr.P_T44[1, 2, 2] < tr.P_T44[0, 2, 2]  # moored: surer of zero than debris of the current
