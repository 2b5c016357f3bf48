"""The five metrics of docs/metrics.md on constructed cases."""

from __future__ import annotations

import numpy as np

from services.sim.config import make_config
from services.sim.core import BatchedSim
from services.sim.metrics import cpa_distance, efficient_coverage, path_efficiency, proactive_avoidance
from services.sim.world import CoverageStencil

CFG = make_config("simple", n_obstacles=0, n_usv=2)


def test_cpa_distance_of_head_on_and_parallel_tracks():
    p = np.array([[20.0, 3.0], [10.0, 0.0]])
    v = np.array([[-2.0, 0.0], [0.0, 1.0]])
    d = cpa_distance(p, v, horizon_s=30.0)
    assert np.allclose(d, [3.0, 10.0])
    assert np.isclose(cpa_distance(p[:1], v[:1], horizon_s=2.0)[0], np.hypot(16.0, 3.0))  # not reached in 2 s


def test_turning_away_from_a_head_on_teammate_is_proactive_avoidance():
    p0 = np.array([[[0.0, 0.0], [20.0, 0.0]]])
    v0 = np.array([[[2.0, 0.0], [-2.0, 0.0]]])
    # vessel 0 turns north, vessel 1 keeps going
    p1 = np.array([[[2.0, 3.0], [16.0, 0.0]]])
    v1 = np.array([[[0.0, 2.5], [-2.0, 0.0]]])
    coop = proactive_avoidance(CFG, p0, v0, p1, v1)
    assert coop[0, 0] and not coop[0, 1]


def test_no_conflict_means_no_avoidance_credit():
    p0 = np.array([[[0.0, 0.0], [0.0, 50.0]]])
    v0 = np.array([[[2.0, 0.0], [2.0, 0.0]]])
    coop = proactive_avoidance(CFG, p0, v0, p0 + v0 * 2, v0)
    assert not coop.any()


def test_fresh_cells_nearer_to_self_are_efficient_coverage():
    st = CoverageStencil(CFG)
    H, W = CFG.grid_shape
    before = np.zeros((1, H, W), dtype=bool)
    passable = np.ones((1, H, W), dtype=bool)
    p1 = np.array([[[50.0, 50.0], [150.0, 150.0]]])
    assert efficient_coverage(CFG, st, p1, before, passable).all()
    before[:] = True  # everything visited before: nothing efficient
    assert not efficient_coverage(CFG, st, p1, before, passable).any()
    # two vessels on top of each other: ties are nobody's
    before[:] = False
    same = np.array([[[50.0, 50.0], [50.0, 50.0]]])
    assert not efficient_coverage(CFG, st, same, before, passable).any()


def test_path_efficiency_of_a_perfect_lane():
    # 100 m of lane through cell centres covers 3 x 20 cells = 1500 m^2 = 100 m * 15 m
    assert np.isclose(path_efficiency(CFG, np.array(60.0), np.array(100.0)), 1.0)
    assert path_efficiency(CFG, np.array(0.0), np.array(0.0)) == 0.0


def test_episode_metrics_of_a_holding_fleet():
    sim = BatchedSim(make_config("simple", n_obstacles=0), batch=1, seed=0, sensors=False)
    for _ in range(10):
        sim.step(np.zeros((1, 4), dtype=int))
    m = sim.episode_metrics(0)
    assert m["collisions"] == 0 and m["synergy"] == 0.0 and m["energy"] == 0.0 and m["path_efficiency"] == 0.0
    assert 0 < m["coverage_rate"] < 0.05  # only the launch footprint


def test_energy_is_sum_of_squared_speed_per_vessel_step():
    sim = BatchedSim(make_config("simple", n_obstacles=0, n_usv=1), batch=1, seed=0, sensors=False)
    for _ in range(10):  # reach cruise first
        sim.step(np.full((1, 1), 3))
    e0 = sim.episode_metrics(0)["energy"]
    for _ in range(5):
        sim.step(np.full((1, 1), 3))
    assert np.isclose(sim.episode_metrics(0)["energy"] - e0, 5 * sim.cfg.cruise_speed**2, rtol=1e-3)


def test_running_fleet_scores_synergy_and_efficiency_between_zero_and_one():
    sim = BatchedSim(make_config("simple", n_obstacles=0), batch=1, seed=0, sensors=False)
    for _ in range(30):
        sim.step(np.array([[3, 3, 3, 3]]))
    m = sim.episode_metrics(0)
    assert 0.5 < m["synergy"] <= 1.0  # four parallel lanes into fresh water
    assert 0.3 < m["path_efficiency"] <= 1.2


def test_milestone_metrics_are_taken_when_coverage_first_reaches_90_percent():
    from services.policy.baselines import make_policy

    cfg = make_config("simple", n_obstacles=0, map_w=100.0, map_h=100.0, done_coverage=1.0)
    sim = BatchedSim(cfg, batch=1, seed=0, sensors=("nav", "radar", "sonar"))
    planner = make_policy("frontier", cfg)
    first = None
    for _ in range(200):
        res = sim.step(planner.act_sim(sim))
        if first is None and res.coverage_B[0] >= 0.9:
            first = sim.step_index
            at = sim.episode_metrics(0)
    assert first is not None, "the frontier planner should cover 90 % of a 100 m empty harbour in 200 steps"
    m = sim.episode_metrics(0)
    assert m["reached_90"] == 1.0 and m["time_to_90_s"] == first * cfg.dt
    assert m["synergy_to_90"] == at["synergy"] and m["path_efficiency_to_90"] == at["path_efficiency"]  # frozen then
    assert m["path_efficiency"] < m["path_efficiency_to_90"]  # sweeping covered water after it only lengthens the path
    holding = BatchedSim(cfg, batch=1, seed=0, sensors=False)
    holding.step(np.zeros((1, cfg.n_usv), dtype=int))
    assert holding.episode_metrics(0)["reached_90"] == 0.0 and "time_to_90_s" not in holding.episode_metrics(0)
