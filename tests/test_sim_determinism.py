"""Same seed, same episode: the batched core and the PettingZoo env."""

from __future__ import annotations

import numpy as np
from pettingzoo.test import parallel_api_test

from protocol.codec import encode
from services.sim.config import make_config
from services.sim.core import BatchedSim
from services.sim.env import parallel_env


def _rollout(seed: int, sensors=True, steps: int = 12):
    cfg = make_config("complex", n_usv=4, n_obstacles=20)
    sim = BatchedSim(cfg, batch=3, seed=seed, sensors=sensors)
    acts = np.random.default_rng(123).integers(0, 9, size=(steps, 3, 4))
    frames, rewards = [], []
    for a in acts:
        res = sim.step(a)
        rewards.append(res.reward_B)
        if sensors:
            frames += [encode(m) for b in range(3) for d in sim.sensor_messages_batch(b) for m in d.values() if m is not None]
    truth = [encode(sim.truth(b)) for b in range(3)]
    return truth, frames, np.array(rewards), sim


def test_same_seed_same_episode_bit_for_bit():
    t1, f1, r1, _ = _rollout(7)
    t2, f2, r2, _ = _rollout(7)
    assert t1 == t2 and f1 == f2 and np.array_equal(r1, r2)


def test_different_seed_different_episode():
    t1, _, _, _ = _rollout(7)
    t2, _, _, _ = _rollout(8)
    assert t1 != t2


def test_sensors_do_not_change_the_physics():
    t1, _, r1, _ = _rollout(3, sensors=True)
    t2, _, r2, _ = _rollout(3, sensors=False)
    assert t1 == t2 and np.array_equal(r1, r2)


def test_reset_with_seed_replays_the_episode():
    _, _, r1, sim = _rollout(5)
    sim.reset(5)
    acts = np.random.default_rng(123).integers(0, 9, size=(12, 3, 4))
    r2 = np.array([sim.step(a).reward_B for a in acts])
    assert np.array_equal(r1, r2)
    sim.reset()  # the next episode of the sequence differs
    assert not np.array_equal(sim.w.obs_pos_BM2, BatchedSim(sim.cfg, batch=3, seed=5).w.obs_pos_BM2)


def test_global_state_shape_and_range():
    sim = BatchedSim(make_config("complex"), batch=2, seed=0, sensors=False)
    s = sim.global_state()
    assert s.shape == (2, sim.state_dim) and s.dtype == np.float32
    assert np.all(np.abs(s) <= 1.5)


def test_parallel_env_passes_pettingzoo_api_test():
    env = parallel_env("complex", seed=0, episode_steps=25, n_usv=3, n_obstacles=10)
    parallel_api_test(env, num_cycles=40)
    assert env.state().shape == env.state_space.shape


def test_parallel_env_same_seed_identical_episode():
    def episode():
        env = parallel_env("simple", seed=11, episode_steps=15)
        obs, _ = env.reset()
        out = [obs["usv_0"]["camera"].tobytes(), obs["usv_3"]["nav"].tobytes()]
        rng = np.random.default_rng(0)
        while env.agents:
            obs, rew, term, trunc, _ = env.step({a: int(rng.integers(0, 9)) for a in env.agents})
            out += [obs["usv_1"]["radar"].tobytes(), str(rew["usv_0"]).encode(), env.state().tobytes()]
        return out

    assert episode() == episode()


def test_global_state_coverage_blocks_are_block_means():
    for g in (10, 7):  # divides the 60x60 grid, and does not
        sim = BatchedSim(make_config("complex", state_grid=g), batch=1, seed=0, sensors=False)
        sim.w.cover_BHW[:] = False
        sim.w.cover_BHW[0, :30, :] = True  # the southern half covered
        cov = sim.global_state()[0, 8 * 6 : 8 * 6 + g * g].reshape(g, g)
        assert np.isclose(cov.mean(), 0.5, atol=0.05) and cov[0].min() == 1.0 and cov[-1].max() == 0.0
