"""Prioritized replay: proportional sampling (statistical), importance weights, n-step targets, storage."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from services.mixer_trainer.replay import NStepAccumulator, ReplayBuffer, SumTree
from services.mixer_trainer.transitions import FRAME_COLUMNS, TransitionShape

SHAPE = TransitionShape(n_agents=2, feature_dim=3, state_dim=4, crop_size=2)


def fake_batch(m: int, start: int = 0) -> dict[str, np.ndarray]:
    out = {}
    for name, (s, dtype) in SHAPE.columns().items():
        out[name] = np.zeros((m, *s), dtype=dtype)
    out["reward"] = np.arange(start, start + m, dtype=np.float32)  # the reward names the transition
    return out


def test_sum_tree_totals_and_find_match_a_cumsum():
    rng = np.random.default_rng(0)
    tree = SumTree(37)
    values = rng.random(37)
    tree.update(np.arange(37), values)
    assert tree.total == pytest.approx(values.sum())
    mass = rng.random(1000) * values.sum()
    assert np.array_equal(tree.find(mass), np.searchsorted(np.cumsum(values), mass, side="right"))


def test_sampling_is_proportional_to_priority():
    rng = np.random.default_rng(1)
    buf = ReplayBuffer(SHAPE, capacity=8, alpha=1.0, eps=0.0)
    buf.add(fake_batch(8))
    prio = np.array([1, 2, 3, 4, 5, 6, 7, 12], dtype=np.float64)
    buf.update_priorities(np.arange(8), prio)
    counts = np.zeros(8)
    for _ in range(400):
        idx, _, _ = buf.sample(50, beta=0.4, rng=rng)
        counts += np.bincount(idx, minlength=8)
    expected = prio / prio.sum() * counts.sum()
    assert stats.chisquare(counts, expected).pvalue > 1e-3
    uniform = np.full(8, counts.sum() / 8)
    assert stats.chisquare(counts, uniform).pvalue < 1e-6  # and it is clearly not uniform


def test_importance_weights_follow_n_p_to_minus_beta_normalised():
    rng = np.random.default_rng(2)
    buf = ReplayBuffer(SHAPE, capacity=4, alpha=1.0, eps=0.0)
    buf.add(fake_batch(4))
    prio = np.array([1.0, 2.0, 4.0, 8.0])
    buf.update_priorities(np.arange(4), prio)
    idx, cols, w = buf.sample(64, beta=0.5, rng=rng)
    raw = (4 * prio[idx] / prio.sum()) ** -0.5
    np.testing.assert_allclose(w, raw / raw.max(), rtol=1e-6)
    assert np.array_equal(cols["reward"], idx.astype(np.float32))  # columns come from the sampled slots
    assert w[idx == 0].min() == pytest.approx(1.0)  # the rarest transition gets the largest weight


def test_new_transitions_get_the_max_priority_and_the_ring_wraps():
    buf = ReplayBuffer(SHAPE, capacity=5, alpha=1.0, eps=0.0)
    buf.add(fake_batch(3))
    buf.update_priorities(np.array([0]), np.array([9.0]))
    slots = buf.add(fake_batch(4, start=3))
    assert slots.tolist() == [3, 4, 0, 1] and len(buf) == 5
    assert np.allclose(buf.tree.get(slots), 9.0)
    assert buf.cols["reward"].tolist() == [5, 6, 2, 3, 4]


def test_replay_over_the_ram_budget_goes_to_memmap(tmp_path):
    with pytest.raises(ValueError, match="RAM budget"):
        ReplayBuffer(SHAPE, capacity=100, ram_budget_bytes=1000)
    buf = ReplayBuffer(SHAPE, capacity=100, ram_budget_bytes=1000, disk_dir=tmp_path)
    assert buf.on_disk and isinstance(buf.cols["features"], np.memmap)
    buf.add(fake_batch(10))
    _, cols, _ = buf.sample(4, 0.4, np.random.default_rng(0))
    assert cols["reward"].shape == (4,)
    assert (tmp_path / "features.npy").exists()


def test_bytes_per_transition_counts_every_column():
    shape = TransitionShape(n_agents=8, feature_dim=288, state_dim=100)
    per_frame = 8 * (288 * 4 + 16 * 7 * 4 + 16 + 16 * 16 * 2 + 3 * 24 * 24 * 2 + 1 + 1) + 100 * 4  # ... crop f16, global view (3 channels) f16, last action, advice
    assert shape.bytes_per_transition == 2 * per_frame + 8 + 8 + 8 + 4 + 4 + 1  # actions, proposed, expert, reward, discount, demo


def episode_steps(rewards, done_at=None, truncated_at=None):
    """1-step transitions of one env; frame t is marked by features == t."""
    out = []
    for t, r in enumerate(rewards):
        step = {k: np.zeros((1, *s), dtype=d) for k, (s, d) in SHAPE.columns().items() if not k.startswith("next_") and k in FRAME_COLUMNS}
        step.update({f"next_{k}": v.copy() for k, v in step.items()})
        step["features"][:] = t
        step["next_features"][:] = t + 1
        step["actions"] = np.full((1, 2), t, np.uint8)
        step["reward"] = np.array([r], np.float32)
        step["done"] = np.array([t == done_at])
        step["truncated"] = np.array([t == truncated_at])
        out.append(step)
    return out


def test_n_step_returns_on_a_constructed_episode():
    gamma = 0.5
    acc = NStepAccumulator(n_envs=1, n_step=3, gamma=gamma)
    rewards = [1.0, 2.0, 4.0, 8.0, 16.0]
    got = [acc.push(s) for s in episode_steps(rewards, done_at=4)]
    assert [len(g.get("reward", [])) for g in got] == [0, 0, 1, 1, 3]
    tr = {k: np.concatenate([g[k] for g in got if g]) for k in got[-1]}
    # start t: R = r_t + γ r_{t+1} + γ² r_{t+2}; bootstrap frame t+3 with γ³, or terminal (0)
    np.testing.assert_allclose(tr["reward"], [1 + 1 + 1, 2 + 2 + 2, 4 + 4 + 4, 8 + 8, 16])
    np.testing.assert_allclose(tr["discount"], [0.125, 0.125, 0.0, 0.0, 0.0])
    assert tr["features"][:, 0, 0].tolist() == [0, 1, 2, 3, 4]
    assert tr["next_features"][:, 0, 0].tolist() == [3, 4, 5, 5, 5]
    assert tr["actions"][:, 0].tolist() == [0, 1, 2, 3, 4]
    assert tr["proposed"].tolist() == tr["actions"].tolist()  # steps without the column: nothing vetoed


def test_the_action_chosen_before_the_shield_rides_with_the_first_step():
    acc = NStepAccumulator(n_envs=1, n_step=2, gamma=0.5)
    steps = episode_steps([1.0, 1.0, 1.0], done_at=2)
    for t, s in enumerate(steps):
        s["proposed"] = np.full((1, 2), 7 if t == 1 else t, np.uint8)  # step 1's choice was vetoed (7 → 1)
    got = [acc.push(s) for s in steps]
    tr = {k: np.concatenate([g[k] for g in got if g]) for k in got[-1]}
    assert tr["actions"][:, 0].tolist() == [0, 1, 2] and tr["proposed"][:, 0].tolist() == [0, 7, 2]
    replay = ReplayBuffer(SHAPE, capacity=8)
    without = {k: v for k, v in tr.items() if k != "proposed"}
    slots = replay.add(without)
    np.testing.assert_array_equal(replay.cols["proposed"][slots], tr["actions"])  # a batch without it: nothing vetoed


def test_the_demonstrators_label_rides_with_the_first_step_and_defaults_to_none(tmp_path):
    from services.mixer_trainer.transitions import NO_EXPERT

    acc = NStepAccumulator(n_envs=1, n_step=2, gamma=0.5)
    steps = episode_steps([1.0, 1.0, 1.0], done_at=2)
    for t, s in enumerate(steps):
        s["expert"] = np.full((1, 2), 3 + t, np.uint8)
    got = [acc.push(s) for s in steps]
    tr = {k: np.concatenate([g[k] for g in got if g]) for k in got[-1]}
    assert tr["expert"][:, 0].tolist() == [3, 4, 5]
    replay = ReplayBuffer(SHAPE, capacity=8)
    slots = replay.add({k: v for k, v in tr.items() if k != "expert"})
    assert (replay.cols["expert"][slots] == NO_EXPERT).all()  # a batch without labels: nobody labelled it
    replay.save_columns(tmp_path / "cols.npz")
    with np.load(tmp_path / "cols.npz") as z:  # a snapshot from before the column still loads
        np.savez(tmp_path / "old.npz", **{k: z[k] for k in z.files if k != "expert"})
    again = ReplayBuffer(SHAPE, capacity=8)
    again.load_state_dict(replay.state_dict())
    again.load_columns(tmp_path / "old.npz")
    assert (again.cols["expert"][: again.count] == NO_EXPERT).all()


def test_truncated_episode_bootstraps_from_its_last_frame():
    acc = NStepAccumulator(n_envs=1, n_step=3, gamma=0.5)
    got = [acc.push(s) for s in episode_steps([1.0, 1.0], truncated_at=1)]
    tr = got[-1]
    np.testing.assert_allclose(tr["reward"], [1.5, 1.0])
    np.testing.assert_allclose(tr["discount"], [0.25, 0.5])
    assert tr["next_features"][:, 0, 0].tolist() == [2, 2]
    assert acc.pending == [[]]


def test_kept_slots_are_never_overwritten_and_survive_a_checkpoint():
    buf = ReplayBuffer(SHAPE, capacity=6)
    step = {k: np.zeros((1, *s), dtype=d) for k, (s, d) in SHAPE.columns().items()}

    def rows(first: int, m: int) -> dict:
        out = {k: np.repeat(v, m, axis=0) for k, v in step.items()}
        out["reward"] = np.arange(first, first + m, dtype=np.float32)
        return out

    buf.add(rows(0, 2))  # the demonstrations
    assert buf.keep() == 2
    for first in (10, 13, 16):  # 9 more through a 4-slot ring
        buf.add(rows(first, 3))
    assert sorted(buf.cols["reward"][:2].tolist()) == [0.0, 1.0]
    assert sorted(buf.cols["reward"][2:].tolist()) == [15.0, 16.0, 17.0, 18.0]
    again = ReplayBuffer(SHAPE, capacity=6)
    again.load_state_dict(buf.state_dict())
    assert again.kept == 2 and again.cursor == buf.cursor
    with pytest.raises(ValueError, match="do not fit"):
        buf.add(rows(0, 5))
