"""World physics: speed and turn limits, current drift, contacts, coverage swath, reward."""

from __future__ import annotations

import numpy as np

from services.sim.config import make_config
from services.sim.core import BatchedSim
from services.sim.world import CoverageStencil, current_at

EAST, NORTH, WEST, HOLD = 1, 3, 5, 0


def quiet(name: str = "simple", **kw) -> BatchedSim:
    """A sim with no obstacles, no current and one vessel unless told otherwise."""
    base = dict(n_obstacles=0, current_speed=0.0, vortex_speed=0.0, n_usv=1)
    base.update(kw)
    return BatchedSim(make_config(name, **base), batch=2, seed=0, sensors=False)


def test_speed_through_water_and_acceleration_are_bounded():
    sim = quiet(n_usv=3, current_speed=0.6)
    cfg = sim.cfg
    h = cfg.dt / cfg.substeps
    prev = sim.w.speed_BN.copy()
    for k in range(30):
        sim.step(np.full((2, 3), EAST if k < 15 else WEST))
        water = sim.w.vel_BN2 - current_at(cfg, sim.w, sim.w.pos_BN2)
        assert np.all(np.linalg.norm(water, axis=-1) <= cfg.max_speed + 1e-9)
        # one step holds `substeps` sub-steps, each changing speed by at most max_accel * h
        assert np.all(np.abs(sim.w.speed_BN - prev) <= cfg.max_accel * h * cfg.substeps + 1e-9)
        prev = sim.w.speed_BN.copy()


def test_cruise_reached_and_heading_turns_at_bounded_rate():
    sim = quiet()
    cfg = sim.cfg
    for _ in range(6):
        sim.step(np.full((2, 1), EAST))
    assert np.allclose(sim.w.speed_BN, cfg.cruise_speed, atol=0.05)
    assert np.allclose(sim.w.heading_BN, 0.0, atol=0.05)
    before = sim.w.heading_BN.copy()
    sim.step(np.full((2, 1), WEST))  # a reversal cannot happen in one step
    turned = np.abs((sim.w.heading_BN - before + np.pi) % (2 * np.pi) - np.pi)
    assert np.all(turned <= cfg.max_turn_rate * cfg.dt + 1e-9)
    assert np.all(turned > 0.5 * cfg.max_turn_rate * cfg.dt)


def test_hold_keeps_station_in_a_current_it_can_stem():
    sim = quiet(current_speed=0.5)
    start = sim.w.pos_BN2.copy()
    for _ in range(50):
        sim.step(np.zeros((2, 1), dtype=int))
    assert np.all(np.linalg.norm(sim.w.pos_BN2 - start, axis=-1) < 2.0)


def test_current_drifts_a_hull_that_cannot_stem_it():
    sim = quiet(current_speed=0.6, max_speed=0.2, cruise_speed=0.2)
    sim.w.pos_BN2[:] = [100.0, 100.0]
    sim.w.wp_BN2[:] = sim.w.pos_BN2
    start = sim.w.pos_BN2.copy()
    for _ in range(20):
        sim.step(np.zeros((2, 1), dtype=int))
    moved = (sim.w.pos_BN2 - start)[:, 0]  # (B, 2)
    drift = sim.w.drift_B2
    along = (moved * drift).sum(-1) / np.linalg.norm(drift, axis=-1)
    # it loses at least (0.6 - 0.2) m/s downstream for 40 s
    assert np.all(along > 0.9 * 0.4 * 40)


def test_vortex_current_is_within_scenario_band():
    cfg = make_config("complex")
    sim = BatchedSim(cfg, batch=4, seed=3, sensors=False)
    xs = np.linspace(0, cfg.map_w, 25)
    pts = np.stack(np.meshgrid(xs, xs), -1).reshape(1, -1, 2).repeat(4, axis=0)
    speed = np.linalg.norm(current_at(cfg, sim.w, pts), axis=-1)
    assert speed.min() >= 0.3 - 1e-9 and speed.max() <= 0.8 + 1e-9


def _one_obstacle_ahead(sim: BatchedSim, dist: float) -> None:
    w = sim.w
    w.pos_BN2[:] = [50.0, 100.0]
    w.obs_pos_BM2[:] = [50.0 + dist, 100.0]
    w.obs_r_BM[:] = 4.0
    w.obs_vel_BM2[:] = 0.0


def test_lasting_contact_is_one_collision_and_a_new_approach_another():
    sim = quiet(n_obstacles=1)
    _one_obstacle_ahead(sim, 6.5)  # inside radii + margin (7 m), not touching the hull
    sim.w.wp_BN2[:] = sim.w.pos_BN2
    total = sum(sim.step(np.zeros((2, 1), dtype=int)).collisions_B for _ in range(5))
    assert np.all(total == 1)
    for _ in range(5):  # back off, clear of the contact distance
        total += sim.step(np.full((2, 1), WEST)).collisions_B
    assert np.all(total == 1)
    assert np.all(np.linalg.norm(sim.w.pos_BN2[:, 0] - sim.w.obs_pos_BM2[:, 0], axis=-1) > 7.0)
    for _ in range(8):  # and come back: a second event
        total += sim.step(np.full((2, 1), EAST)).collisions_B
    assert np.all(total == 2)
    assert np.all(sim.w.collisions_BN[:, 0] == 2)


def test_hull_never_passes_through_an_obstacle():
    sim = quiet(n_obstacles=1)
    _one_obstacle_ahead(sim, 12.0)
    for _ in range(6):
        sim.step(np.full((2, 1), EAST))
        gap = np.linalg.norm(sim.w.pos_BN2[:, 0] - sim.w.obs_pos_BM2[:, 0], axis=-1)
        assert np.all(gap >= 4.0 + sim.cfg.usv_radius - 1e-6)


def test_vessel_pair_contact_counts_once_for_the_pair():
    sim = quiet(n_usv=2)
    sim.w.pos_BN2[:, 0] = [100.0, 100.0]
    sim.w.pos_BN2[:, 1] = [103.0, 100.0]  # closer than 2 radii + margin = 5 m
    sim.w.wp_BN2[:] = sim.w.pos_BN2
    total = sum(sim.step(np.zeros((2, 2), dtype=int)).collisions_B for _ in range(5))
    assert np.all(total == 1)
    assert np.all(sim.w.collisions_BN == 1)  # once in each vessel's tally


def test_swath_covers_cells_within_radius_only():
    cfg = make_config("simple")
    st = CoverageStencil(cfg)
    cover = np.zeros((1, *cfg.grid_shape), dtype=bool)
    p = np.array([[[101.0, 52.0]]])
    st.mark(cover, p)
    rows, cols = np.nonzero(cover[0])
    d = np.hypot((cols + 0.5) * 5 - 101.0, (rows + 0.5) * 5 - 52.0)
    assert np.all(d <= 7.5)
    cy, cx = np.mgrid[0 : cfg.grid_shape[0], 0 : cfg.grid_shape[1]]
    want = np.hypot((cx + 0.5) * 5 - 101.0, (cy + 0.5) * 5 - 52.0) <= 7.5
    assert np.array_equal(cover[0], want)


def test_coverage_grows_along_a_straight_run_and_rewards_it():
    sim = quiet()
    sim.w.pos_BN2[:, 0, 0] = [100.0, 102.5]  # on a cell edge: a 2-cell band; on a centre: 3 cells
    cov0 = sim.coverage_rate().copy()
    rewards = []
    for _ in range(20):
        res = sim.step(np.full((2, 1), NORTH))
        rewards.append(res.reward_B)
    travelled = sim.w.pos_BN2[:, 0, 1] - sim.cfg.start_y
    gained = (res.coverage_B - cov0) * sim._n_passable
    assert np.allclose(gained, np.array([2, 3]) * travelled / 5, atol=4)
    assert np.all(np.array(rewards).sum(0) > 0)


def test_static_obstacle_cells_are_impassable_in_simple():
    sim = BatchedSim(make_config("simple"), batch=2, seed=1, sensors=False)
    w = sim.w
    H, W = sim.cfg.grid_shape
    assert not w.passable_BHW.all()
    r, c = np.nonzero(~w.passable_BHW[0])
    centre = np.stack([(c + 0.5) * 5, (r + 0.5) * 5], -1)
    d = np.linalg.norm(centre[:, None] - w.obs_pos_BM2[0][None], axis=-1) - w.obs_r_BM[0][None]
    assert np.all(d.min(axis=1) < 0)


def _drifting(**kw) -> BatchedSim:
    """One vessel parked in a corner, obstacles in a uniform current and nothing else."""
    base = dict(n_usv=1, n_obstacles=40, current_speed=0.5, vortex_speed=0.0, obstacle_drift_max=0.0)
    base.update(kw)
    return BatchedSim(make_config("complex", **base), batch=2, seed=3, sensors=False)


def test_floating_debris_drifts_with_the_current_and_moored_hazards_stay_put():
    sim = _drifting(submerged_fraction=0.5)
    w = sim.w
    sub = w.obs_sub_BM.copy()
    start = w.obs_pos_BM2.copy()
    inside = (start > w.obs_r_BM[..., None] + 20) & (start < sim.cfg.map_w - w.obs_r_BM[..., None] - 20)
    sim.step(np.zeros((2, 1), dtype=int))  # one 2 s step: 1 m of drift, no wrap for obstacles 20 m inside
    moved = w.obs_pos_BM2 - start
    drift = w.drift_B2[:, None, :] * sim.cfg.dt
    keep = inside.all(-1)
    assert np.allclose(moved[~sub & keep], np.broadcast_to(drift, moved.shape)[~sub & keep])
    assert np.all(moved[sub] == 0.0)
    assert np.allclose(w.obs_vel_BM2[~sub], np.broadcast_to(w.drift_B2[:, None, :], w.obs_vel_BM2.shape)[~sub])


def test_debris_that_leaves_downstream_reenters_upstream_and_the_density_holds():
    sim = _drifting(current_speed=0.8, submerged_fraction=0.0)
    cfg, w = sim.cfg, sim.w
    counts = []
    for _ in range(cfg.episode_steps):
        sim.step(np.zeros((2, 1), dtype=int))
        p, r = w.obs_pos_BM2, w.obs_r_BM[..., None]
        assert np.all(p >= -r - 1e-9) and np.all(p < np.array([cfg.map_w, cfg.map_h]) + r + 1e-9)
        counts.append(((p > 0) & (p < [cfg.map_w, cfg.map_h])).all(-1).sum(axis=1))
    assert cfg.episode_steps * cfg.dt * 0.8 > 2 * cfg.map_w  # every obstacle crossed the harbour at least once
    # only those straddling an edge (centre within r of it, ~5 % of the time per axis) are out of the water
    assert np.mean(counts) >= 0.85 * cfg.n_obstacles and np.min(counts) >= 0.6 * cfg.n_obstacles


def test_slow_submerged_hazards_creep_within_their_cap_and_stay_in_the_harbour():
    sim = _drifting(submerged_fraction=1.0, submerged_motion="slow", submerged_drift_max=0.05, current_speed=0.8)
    cfg, w = sim.cfg, sim.w
    for _ in range(100):
        sim.step(np.zeros((2, 1), dtype=int))
        assert np.all(np.linalg.norm(w.obs_vel_BM2, axis=-1) <= 0.05 + 1e-9)  # the current does not carry them
        r = w.obs_r_BM[..., None]
        assert np.all(w.obs_pos_BM2 >= r - 1e-9) and np.all(w.obs_pos_BM2 <= np.array([cfg.map_w, cfg.map_h]) - r + 1e-9)


def test_cells_under_moored_hazards_are_not_water_but_under_debris_they_are():
    sim = _drifting(submerged_fraction=0.5, n_usv=1)
    w = sim.w
    assert not w.passable_BHW.all()  # moored hazards block cells for good
    moored_only = _drifting(submerged_fraction=0.0)
    assert moored_only.w.passable_BHW.all()  # drifting debris blocks no cell for good


def test_an_unknown_submerged_motion_is_refused():
    import pytest

    with pytest.raises(ValueError, match="submerged_motion"):
        make_config("complex", submerged_motion="teleport")
