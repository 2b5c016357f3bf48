"""Sensors: shapes, frames, rates, timestamps, dropouts and the scenario degradations."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.codec import decode, encode
from protocol.messages import Camera, Nav, Radar, Sonar
from services.sim.config import make_config
from services.sim.core import BatchedSim

CLEAN_CAMERA = dict(camera_noise=0.0, camera_glare=0.0, camera_turbidity=0.0, camera_tearing_prob=0.0)


def lone(**kw) -> BatchedSim:
    """One vessel at (100, 100) heading east, one obstacle 20 m dead ahead."""
    base = dict(n_usv=1, n_obstacles=1, current_speed=0.0, vortex_speed=0.0, radar_miss_prob=0.0)
    base.update(kw)
    sim = BatchedSim(make_config("simple", **base), batch=1, seed=0)
    w = sim.w
    w.pos_BN2[:] = [100.0, 100.0]
    w.wp_BN2[:] = w.pos_BN2
    w.heading_BN[:] = 0.0
    w.obs_pos_BM2[:] = [120.0, 100.0]
    w.obs_r_BM[:] = 4.0
    w.obs_vel_BM2[:] = 0.0
    sim._render()
    return sim


def test_messages_have_protocol_shapes_and_round_trip():
    sim = BatchedSim(make_config("complex"), batch=2, seed=0)
    sim.step(np.ones((2, 8), dtype=int))
    sim.step(np.ones((2, 8), dtype=int))  # step 2: sonar due
    for b in range(2):
        for i, msgs in enumerate(sim.sensor_messages_batch(b)):
            for name, cls in (("nav", Nav), ("camera", Camera), ("sonar", Sonar), ("radar", Radar)):
                m = msgs[name]
                if m is None:
                    continue
                assert isinstance(m, cls) and m.usv == i
                assert decode(encode(m), expect=cls) == m
            if msgs["camera"] is not None:
                assert msgs["camera"].image.shape == (64, 64, 3) and msgs["camera"].image.dtype == np.uint8
            if msgs["sonar"] is not None:
                pts = msgs["sonar"].points
                assert pts.ndim == 2 and pts.shape[1] == 3
                rng = np.hypot(pts[:, 0], pts[:, 1])
                assert np.all(rng <= 60.0 + 1e-4) and np.all(np.abs(np.arctan2(pts[:, 1], pts[:, 0])) <= np.radians(65) + 1e-4)
            if msgs["radar"] is not None:
                c = msgs["radar"].contacts
                assert np.all(c[:, 0] <= 30.0 + 2.0) and np.all(np.abs(c[:, 1]) <= np.pi)


def test_sonar_every_second_step_others_every_step():
    sim = BatchedSim(make_config("simple"), batch=1, seed=0)
    due = []
    for _ in range(6):
        m = sim.sensor_messages(0, 0)
        due.append(tuple(m[s] is not None for s in ("nav", "camera", "sonar", "radar")))
        sim.step(np.zeros((1, 4), dtype=int))
    assert due == [(True, True, True, True), (True, True, False, True)] * 3


@pytest.mark.parametrize("stagger", [True, False])
def test_sonar_phases_are_staggered_across_the_fleet(stagger):
    cfg = make_config("complex", n_usv=5, sonar_dropout=0.0, stagger_sensors=stagger)
    sim = BatchedSim(cfg, batch=2, seed=3)
    pinged, seqs = [], []
    for _ in range(4):
        pinged.append([sim.sensor_messages(b, i)["sonar"] is not None for b in range(2) for i in range(5)])
        seqs.append([m["sonar"].seq for m in sim.sensor_messages_batch(1) if m["sonar"] is not None])
        sim.step(np.zeros((2, 5), dtype=int))
    even = [i % 2 == 0 for i in range(5)] * 2
    if stagger:  # half the fleet pings on even steps, the other half on odd ones; each vessel's seq counts its own pings
        assert pinged == [even, [not e for e in even]] * 2
        assert seqs == [[0, 0, 0], [0, 0], [1, 1, 1], [1, 1]]
    else:
        assert pinged == [[True] * 10, [False] * 10] * 2
        assert seqs == [[0] * 5, [], [1] * 5, []]


def test_vessel_view_keeps_each_vessels_last_sonar_contacts_between_its_pings():
    # Two vessels 40 m apart face each other (each in the other's sonar fan, out of radar range): vessel 0 pings
    # on even steps, vessel 1 on odd ones, and neither loses its contact on the other's steps.
    cfg = make_config("simple", n_usv=2, n_obstacles=0, current_speed=0.0, vortex_speed=0.0, radar_range=1.0)
    sim = BatchedSim(cfg, batch=1, seed=0)
    w = sim.w
    w.pos_BN2[0] = [[100.0, 100.0], [100.0, 140.0]]
    w.wp_BN2[:] = w.pos_BN2
    w.heading_BN[0] = [np.pi / 2, -np.pi / 2]
    sim._render()
    held = []
    for _ in range(4):
        held.append(sim.vessel_view()[2].any(1).tolist())
        sim.step(np.zeros((1, 2), dtype=int))
    assert held == [[True, False]] + [[True, True]] * 3


def test_stamps_are_jittered_and_seq_counts_samples():
    sim = BatchedSim(make_config("simple"), batch=1, seed=0)
    stamps, seqs = [], []
    for _ in range(20):
        sim.step(np.zeros((1, 4), dtype=int))
        msgs = sim.sensor_messages_batch(0)
        stamps += [m["nav"].stamp_s - sim.time_s for m in msgs] + [m["camera"].stamp_s - sim.time_s for m in msgs]
        seqs.append(msgs[0]["nav"].seq)
    stamps = np.array(stamps)
    assert 0.03 < stamps.std() < 0.3 and np.abs(stamps).max() < 0.5  # inside the ±25 % sync window
    assert len(set(np.round(stamps, 6))) > 100  # every stream its own stamp
    assert seqs == list(range(1, 21))


def test_dropouts_are_configurable():
    sim = BatchedSim(make_config("simple", camera_dropout=1.0, sonar_dropout=0.5), batch=4, seed=0)
    n_sonar = 0
    for _ in range(10):
        sim.step(np.zeros((4, 4), dtype=int))
        for b in range(4):
            for m in sim.sensor_messages_batch(b):
                assert m["camera"] is None and m["nav"] is not None
                n_sonar += m["sonar"] is not None
    assert 20 < n_sonar < 60  # 5 pings x 16 vessels, half lost


def test_sensors_off_renders_nothing():
    sim = BatchedSim(make_config("simple"), batch=1, seed=0, sensors=False)
    sim.step(np.zeros((1, 4), dtype=int))
    assert all(v is None for v in sim.sensor_messages(0, 0).values())


def test_surface_obstacle_seen_by_radar_camera_and_sonar():
    sim = lone(**CLEAN_CAMERA)
    m = sim.sensor_messages(0, 0)
    c = m["radar"].contacts
    assert len(c) == 1 and abs(c[0, 0] - 20.0) < 2.0 and abs(c[0, 1]) < 0.1 and c[0, 2] == 4.0
    pts = m["sonar"].points
    assert len(pts) > 50 and np.all(pts[:, 0] > 14) and np.all(pts[:, 0] < 22)
    img = m["camera"].image.astype(int)
    sim.w.obs_pos_BM2[:] = [100.0, 190.0]  # move it out of view
    sim._render()
    empty = sim.sensor_messages(0, 0)["camera"].image.astype(int)
    diff = np.abs(img - empty).sum(axis=(0, 2))
    assert diff[28:36].min() > 0 and diff[:20].max() == 0  # drawn in the centre columns only


def test_submerged_obstacle_only_on_sonar():
    sim = lone(**CLEAN_CAMERA)
    sim.w.obs_sub_BM[:] = True
    sim._render()
    m = sim.sensor_messages(0, 0)
    assert len(m["radar"].contacts) == 0
    pts = m["sonar"].points
    assert len(pts) > 50 and np.all(pts[:, 2] < -1.4)
    img = m["camera"].image
    sim.w.obs_pos_BM2[:] = [100.0, 190.0]
    sim._render()
    assert np.array_equal(img, sim.sensor_messages(0, 0)["camera"].image)


def test_sonar_misses_ghosts_and_clutter():
    miss = lone(sonar_miss_prob=1.0)
    assert len(miss.sensor_messages(0, 0)["sonar"].points) == 0
    ghost = lone(sonar_ghost_prob=1.0)
    nav, kin, mask = ghost.vessel_view()
    assert mask.sum() == 1 + 2  # radar contact + sonar echo + its ghost
    fish = lone(n_obstacles=0, sonar_clutter_clusters=3, sonar_clutter_points=30)
    n = len(fish.sensor_messages(0, 0)["sonar"].points)
    assert 0 < n <= 90


def test_complex_camera_is_degraded():
    clean = BatchedSim(make_config("complex", **CLEAN_CAMERA), batch=1, seed=5)
    dirty = BatchedSim(make_config("complex"), batch=1, seed=5)
    a = np.stack([clean.sensor_messages(0, i)["camera"].image for i in range(8)]).astype(float)
    b = np.stack([m["camera"].image for m in dirty.sensor_messages_batch(0) if m["camera"] is not None]).astype(float)
    # turbidity flattens contrast; noise adds pixel-to-pixel variation along rows
    assert b.std(axis=(1, 2)).mean() < a.std(axis=(1, 2)).mean()
    assert np.abs(np.diff(b, axis=2)).mean() > 2 * np.abs(np.diff(a, axis=2)).mean()


@pytest.mark.parametrize(("scenario", "sigma"), [("simple", 1.0), ("complex", 2.5)])
def test_gps_noise_matches_scenario(scenario, sigma):
    sim = BatchedSim(make_config(scenario, multipath_radius_min=0.0), batch=8, seed=0, sensors=("nav",))
    errs = []
    for _ in range(10):
        sim.step(np.zeros((8, sim.n_usv), dtype=int))
        nav = sim._samples["nav"]["data"]
        errs.append(nav[..., 0:2] - sim.w.pos_BN2)
    assert abs(np.std(errs) - sigma) < 0.15 * sigma


def test_multipath_outages_near_large_obstacles():
    sim = lone(multipath_radius_min=6.0, multipath_prob=1.0, gps_sigma=2.5)
    assert sim.sensor_messages(0, 0)["nav"].gps_valid  # a 4 m obstacle causes none
    sim.w.obs_r_BM[:] = 7.0
    sim._render()
    assert not sim.sensor_messages(0, 0)["nav"].gps_valid


def test_vessel_view_with_slower_nav_keeps_the_last_fix():
    sim = BatchedSim(make_config("simple", nav_period=2), batch=1, seed=0, sensors=("nav", "radar"))
    sim.step(np.zeros((1, 4), dtype=int))
    assert sim.sensor_messages(0, 0)["nav"] is None and sim.sensor_messages(0, 0)["radar"] is not None
    nav, kin, mask = sim.vessel_view()
    assert nav.shape == (4, 7) and np.all(np.isfinite(nav))
