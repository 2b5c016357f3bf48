"""Slow: a short real training run of the shipped recipe learns to cover better than random actions on held-out seeds.

(The same budget without demonstrations, `--recipe plain`, does not: 0.089 against random's
0.068 on these seeds, measured; see docs/training.md, recipe v1.)"""

from __future__ import annotations

import numpy as np
import pytest

from services.mixer_trainer.config import TrainConfig
from services.mixer_trainer.evaluation import baseline_actions, greedy_actions, run_episodes
from services.mixer_trainer.trainer import Trainer
from services.perception.encoders import random_bundle


@pytest.mark.slow
def test_short_qmix_run_beats_random_actions_on_held_out_seeds(tmp_path):
    enc = random_bundle(0)
    from services.mixer_trainer.config import RECIPES

    cfg = TrainConfig().with_overrides(
        RECIPES["dqfd"]
        + ['model.agent="mlp"', 'task.overrides={"episode_steps": 60}', "experiment.budget_steps=3600", "algorithm.learning_starts=500",
           "experiment.eval_episodes=0", "task.shards=false", "task.demo_steps=1200", "algorithm.pretrain_updates=300"]
    )
    trainer = Trainer(cfg, tmp_path, encoders=enc)
    trainer.train()
    seeds = [1000, 1001, 1002, 1003]
    learned = run_episodes(greedy_actions(trainer.learner.agent.eval()), trainer.scenario, seeds, enc)
    act, reset = baseline_actions("random", trainer.scenario)
    rand = run_episodes(act, trainer.scenario, seeds, enc, reset_hook=reset)
    cov_learned = np.mean([r["coverage_rate"] for r in learned])
    cov_random = np.mean([r["coverage_rate"] for r in rand])
    assert cov_learned > cov_random + 0.05, (cov_learned, cov_random)
