"""Sonar filter chain on constructed clouds: the obstacle survives, clutter and outliers do not."""

import numpy as np
import pytest

from services.perception.config import SonarConfig
from services.perception.sonar import (
    LAYER_DEEP,
    LAYER_SHALLOW,
    LAYER_UNKNOWN,
    arc_centre,
    body_to_world,
    dbscan_numpy,
    dbscan_open3d,
    fit_arc,
    fixed_count,
    process_sweep,
    world_to_body,
)

POSE = (100.0, 50.0, 0.7)


def arc_target(rng, centre_xy, r, n=96):
    """Echoes on the arc facing the sensor at the origin (like the sim's sonar)."""
    c = np.asarray(centre_xy, float)
    back = np.arctan2(-c[1], -c[0])
    vis = np.arccos(r / np.linalg.norm(c))
    phi = back + rng.uniform(-1, 1, n) * vis
    pts = np.stack([c[0] + r * np.cos(phi), c[1] + r * np.sin(phi), rng.uniform(-1.5, 0.5, n)], 1)
    return pts + rng.normal(0, 0.1, pts.shape)


def scene(rng):
    target = arc_target(rng, (25.0, 5.0), 4.0)
    fish = np.concatenate([np.stack([rng.normal(m, 2.5, 30), rng.normal(s, 2.5, 30), rng.uniform(-8, -2, 30)], 1) for m, s in ((40, -15), (15, 20), (50, 10))])
    outliers = rng.uniform([5, -40, -8], [60, 40, 0], (20, 3))
    return target, np.concatenate([target, fish, outliers]).astype(np.float32)


@pytest.mark.parametrize("backend", ["numpy", "open3d"])
def test_obstacle_survives_and_clutter_is_removed(backend):
    rng = np.random.default_rng(1)
    target, cloud = scene(rng)
    res = process_sweep(cloud, POSE, SonarConfig(backend=backend))
    assert len(res.clusters_world_K3) == 1
    truth = body_to_world(np.array([[25.0, 5.0, 0.0]]), *POSE)[0, :2]
    assert np.linalg.norm(res.clusters_world_K3[0, :2] - truth) < 1.0
    assert 3.0 < res.clusters_world_K3[0, 2] < 5.5
    assert res.n_after_dbscan <= len(target)
    assert res.cloud_body_N3.shape == (1024, 3)
    # The filtered cloud lies on the target only.
    assert np.linalg.norm(res.cloud_body_N3[:, :2] - [25.0, 5.0], axis=1).max() < 6.0


def test_without_dbscan_the_clutter_stays():
    rng = np.random.default_rng(1)
    _, cloud = scene(rng)
    res = process_sweep(cloud, POSE, SonarConfig(use_dbscan=False))
    assert len(res.clusters_world_K3) > 3


def test_sor_removes_isolated_outliers():
    rng = np.random.default_rng(2)
    target = arc_target(rng, (20.0, 0.0), 5.0)
    far = np.array([[55.0, 30.0, -3.0], [58.0, -35.0, -1.0]])
    res = process_sweep(np.concatenate([target, far]), POSE, SonarConfig(use_dbscan=False))
    assert res.n_after_sor == len(target)


def test_numpy_and_open3d_dbscan_agree():
    rng = np.random.default_rng(3)
    _, cloud = scene(rng)
    a = dbscan_numpy(cloud.astype(float), 1.5, 6)
    b = dbscan_open3d(cloud.astype(float), 1.5, 6)
    assert ((a < 0) == (b < 0)).all()
    assert len(set(a[a >= 0])) == len(set(b[b >= 0]))


def test_motion_compensation_round_trips():
    rng = np.random.default_rng(4)
    p = rng.normal(0, 10, (50, 3))
    back = world_to_body(body_to_world(p, *POSE), *POSE)
    assert np.allclose(back, p, atol=1e-4)


def test_fixed_count_is_deterministic_and_handles_small_and_empty_clouds():
    rng = np.random.default_rng(5)
    many = rng.normal(0, 1, (3000, 3))
    a, b = fixed_count(many, 1024), fixed_count(many[rng.permutation(3000)], 1024)
    assert a.shape == (1024, 3) and np.array_equal(a, b)
    few = rng.normal(0, 1, (10, 3))
    f = fixed_count(few, 1024)
    assert len(np.unique(f, axis=0)) == 10
    assert not fixed_count(np.zeros((0, 3)), 1024).any()


def test_nan_points_are_ignored():
    rng = np.random.default_rng(6)
    cloud = arc_target(rng, (20.0, 0.0), 5.0)
    cloud[:5] = np.nan
    res = process_sweep(cloud, POSE)
    assert res.n_raw == len(cloud) - 5 and len(res.clusters_world_K3) == 1


def clipped_arc(rng, centre_xy, r, keep_side: float, n=96, z=(-1.5, 0.5), noise=0.3):
    """Echoes on the sensor-facing arc, of which only one side survives (the fan's edge cuts it)."""
    pts = arc_target(rng, centre_xy, r, n)
    pts[:, 2] = rng.uniform(*z, n)
    c = np.asarray(centre_xy, float)
    across = (pts[:, :2] - c) @ np.array([-c[1], c[0]]) / np.linalg.norm(c)
    pts[:, :2] += rng.normal(0, noise, (n, 2))
    return pts[across * keep_side >= 0]


def test_arc_fit_recovers_centre_and_radius_of_a_half_seen_target():
    rng = np.random.default_rng(4)
    errs_fit, errs_alg = [], []
    for _ in range(20):
        pts = clipped_arc(rng, (30.0, 10.0), 6.0, keep_side=1.0)
        cx, cy, r = fit_arc(pts[:, :2], (0.0, 0.0))
        errs_fit.append((np.hypot(cx - 30.0, cy - 10.0), r - 6.0))
        ax, ay, ar = arc_centre(pts[:, :2], (0.0, 0.0))
        errs_alg.append((np.hypot(ax - 30.0, ay - 10.0), ar - 6.0))
    fit, alg = np.array(errs_fit), np.array(errs_alg)
    assert np.median(fit[:, 0]) < 0.6 and abs(fit[:, 1].mean()) < 0.5
    assert abs(fit[:, 1].mean()) < abs(alg[:, 1].mean())  # the algebraic fit shrinks a short arc


def test_depth_split_separates_debris_floating_over_a_hazard():
    rng = np.random.default_rng(5)
    debris = clipped_arc(rng, (25.0, 0.0), 4.0, keep_side=0.0, z=(-1.5, 0.5), noise=0.1)
    hazard = clipped_arc(rng, (27.0, 2.0), 5.0, keep_side=0.0, z=(-4.0, -1.6), noise=0.1)
    cloud = np.concatenate([debris, hazard]).astype(np.float32)
    res = process_sweep(cloud, (0.0, 0.0, 0.0), SonarConfig(backend="numpy"))
    assert sorted(res.cluster_layer_K.tolist()) == [LAYER_SHALLOW, LAYER_DEEP]
    deep = res.clusters_world_K3[res.cluster_layer_K == LAYER_DEEP][0]
    assert np.hypot(deep[0] - 27.0, deep[1] - 2.0) < 1.0 and abs(deep[2] - 5.0) < 1.0
    one = process_sweep(cloud, (0.0, 0.0, 0.0), SonarConfig(backend="numpy", use_depth_split=False))
    assert one.cluster_layer_K.tolist() == [LAYER_UNKNOWN]  # without it: one contact between the two
