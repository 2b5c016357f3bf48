"""Collision anatomy: contact events classified by what was hit, whether it was seen, and where."""

from __future__ import annotations

import dataclasses

import numpy as np

from protocol.actions import ACTION_NAMES, HOLD
from services.mixer_trainer.anatomy import CollisionAnatomy, markdown
from services.perception.truth_frames import TruthPerception
from services.sim.config import make_config
from services.sim.core import BatchedSim

EAST, WEST = ACTION_NAMES.index("E"), ACTION_NAMES.index("W")


def _sim(submerged: bool) -> BatchedSim:
    cfg = make_config("simple", n_usv=1, n_obstacles=1, current_speed=0.0, vortex_speed=0.0)
    sim = BatchedSim(cfg, batch=1, seed=0, sensors=False)
    w = sim.w
    w.pos_BN2[:] = [50.0, 100.0]
    w.wp_BN2[:] = w.pos_BN2
    w.obs_pos_BM2[:] = [70.0, 100.0]
    w.obs_r_BM[:] = 4.0
    w.obs_sub_BM[:] = submerged
    return sim


def _drive(sim, frames_of, anatomy, actions) -> None:
    anatomy.episode_start(7, sim)
    for a in actions:
        frames = frames_of(sim)
        anatomy.before_step(sim, frames)
        sim.step(np.array([[a]]))
        anatomy.after_step(sim)


def test_a_seen_surface_obstacle_hit_head_on_is_one_seen_surface_event():
    sim = _sim(submerged=False)
    truth = TruthPerception(sim.cfg)
    anatomy = CollisionAnatomy()
    _drive(sim, lambda s: truth.step_truth(s, 0), anatomy, [EAST] * 8)
    (ev,) = anatomy.events
    assert (ev.kind, ev.seed, ev.usv, ev.other, ev.seen_prev) == ("surface", 7, 0, 0, True)
    assert ev.seen_frames >= 2 and not ev.near_quay and not ev.repeat
    table = anatomy.table(episodes=1)
    assert table["per_episode"]["kind_surface"] == 1.0 and table["per_episode"]["never_seen"] == 0.0
    assert "| kind surface | 1.00 |" in markdown(table)


def test_an_unseen_submerged_hazard_and_a_second_touch_are_told_apart():
    sim = _sim(submerged=True)
    truth = TruthPerception(sim.cfg)

    def blind(s):  # frames with every token but Self masked out: perception saw nothing
        frames = truth.step_truth(s, 0)
        return [dataclasses.replace(f, mask=np.eye(1, len(f.mask), dtype=bool)[0]) for f in frames]

    anatomy = CollisionAnatomy()
    _drive(sim, blind, anatomy, [EAST] * 6 + [WEST] * 3 + [EAST] * 5)
    first, again = anatomy.events
    assert first.kind == "submerged" and not first.seen_prev and first.seen_frames == 0
    assert again.repeat and not first.repeat
    assert anatomy.table(1)["per_episode"]["submerged_never_seen"] == 2.0


def test_an_obstacle_drifting_into_a_holding_vessel_is_its_doing():
    sim = _sim(submerged=False)
    sim.w.obs_walk_BM2[:] = [-1.0, 0.0]  # coming west at 1 m/s
    sim.cfg = dataclasses.replace(sim.cfg, obstacle_drift_max=1.0, obstacle_walk_sigma=0.0)
    truth = TruthPerception(sim.cfg)
    anatomy = CollisionAnatomy()
    _drive(sim, lambda s: truth.step_truth(s, 0), anatomy, [HOLD] * 12)
    (ev,) = anatomy.events
    assert ev.obstacle_into_slow_vessel and ev.vessel_speed_m_s < 0.3


def test_the_anatomy_accounts_for_every_collision_the_sim_counts():
    cfg = make_config("complex", n_obstacles=80)
    sim = BatchedSim(cfg, batch=1, seed=4, sensors=False)
    truth, anatomy = TruthPerception(cfg), CollisionAnatomy()
    rng = np.random.default_rng(0)
    anatomy.episode_start(4, sim)
    counted = 0
    for _ in range(120):
        frames = truth.step_truth(sim, 0)
        anatomy.before_step(sim, frames)
        counted += int(sim.step(rng.integers(0, 9, size=(1, cfg.n_usv))).collisions_B[0])
        anatomy.after_step(sim)
    assert counted > 5  # random headings among 80 obstacles collide
    assert len(anatomy.events) == counted
