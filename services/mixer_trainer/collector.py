"""Batched ε-greedy collection with the services' own library code, in-process (docs/architecture.md §3).

`BatchedSim` (E worlds) → sensor messages → `BatchedPerception` (frozen encoders, one call
for all E·N vessels) → entity frames → the policy agent (one call) → ε-greedy actions →
`BatchedSim.step`. Each step yields 1-step transitions of the worlds still in their episode,
written as `TransitionRecord` shards and handed to the learner's replay. Transitions store
the entity-frame features, so the learner never re-encodes.

This is the real lane (`task.lane="real"`); `fast_collector.FastCollector` (`task.lane="fast"`)
keeps this step and these shards and swaps the sensors and perception for an error model.

Episodes run in lockstep: `begin(seed)` resets every world; a world that finishes early
waits (its steps are ignored) until all have finished. This keeps the collector's whole
state at an episode boundary a single seed, which is what makes checkpoints exact.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from protocol.actions import N_ACTIONS
from services.mixer_trainer.learner import QFunction, agent_batch
from services.mixer_trainer.shards import ShardWriter
from services.mixer_trainer.transitions import (
    FRAME,
    first_last,
    frames_to_arrays,
    is_demo_bundle,
    stacked_record,
    step_columns,
)
from services.perception.pipeline import BatchedPerception


def epsilon_greedy(q_MA: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
    """Greedy actions, each replaced by a uniform one with probability ε (draws in a fixed order)."""
    greedy = q_MA.argmax(-1)
    explore = rng.random(len(greedy)) < epsilon
    random = rng.integers(0, N_ACTIONS, len(greedy))
    return np.where(explore, random, greedy)


@dataclass
class StepOut:
    """One collection step: 1-step transitions of every world (`transitions.step_columns`; use `live_E`), finished episodes."""

    transitions: dict[str, np.ndarray]
    live_E: np.ndarray
    finished: list[dict] = field(default_factory=list)
    all_done: bool = False


class Collector:
    """E worlds of one scenario with perception, stepped by a Q-function under ε-greedy."""

    def __init__(
        self,
        scenario_cfg,
        n_envs: int,
        encoders,
        perception_settings=None,
        shard_dir: str | Path | None = None,
        shard_records: int = 2_000,
        bundle_tag: str = "",
    ) -> None:
        from services.sim.core import BatchedSim

        self.cfg = scenario_cfg
        self.n_envs, self.n_agents = n_envs, scenario_cfg.n_usv
        self.sim = BatchedSim(scenario_cfg, batch=n_envs, seed=0, sensors=True)
        self.perception = BatchedPerception(self.n_agents, n_envs, scenario_cfg, encoders, perception_settings)
        self.feature_spec = self.perception.feature_spec
        self.crop_cells = self.perception.pipes[0].settings.crop_cells
        self.lane = "real"
        self.state_dim = int(self.sim.state_dim)
        self.shard_dir = Path(shard_dir) if shard_dir is not None else None
        self.shard_records = shard_records
        self.bundle_tag = bundle_tag
        self._writer: ShardWriter | None = None
        self.shard_index = 0
        """Index of the next shard file this collector opens (`shard_path`); a checkpoint saves it, resume restores it."""
        self.episode_id = 0
        """Id of the next episode to begin; a checkpoint saves it, resume restores it."""
        self.obs: dict[str, np.ndarray] = {}
        self.last_EN = first_last(n_envs, self.n_agents)
        """(E, N) the actions the vessels applied on the last step (`NO_ACTION` at an episode's start): the frames' `last`."""
        self.advisor = None
        """A classical planner whose action on every frame the agent reads (`AgentConfig.advice`, the `advice` column); None: none."""
        self.frames: list = []
        self.shield = None
        self.expert = None
        """A demonstrator that labels every frame the agent acts in (`task.expert_labels`); None: no labels."""
        """`ShieldConfig` when collected actions pass the runtime shield (`task.shield`); None: as the agent chose."""
        self.shield_vetoes = 0
        """Collected actions the shield changed."""
        self.failsafe_holds = 0
        """Collected actions that were failsafe holds (with `shield`: nav missing, blind, non-finite input)."""

    # ------------------------------------------------------------------ episodes
    def begin(self, seed: int) -> None:
        """New episode in every world (seeded), fresh perception, first frames."""
        self.sim.reset(seed=seed)
        self._reset_perception(seed)
        self.live_E = np.ones(self.n_envs, dtype=bool)
        self.returns_E = np.zeros(self.n_envs)
        self.last_EN = first_last(self.n_envs, self.n_agents)
        if self.advisor is not None:
            self.advisor.reset()
        self.obs = self._observe()
        self.episode_ids = self.episode_id + np.arange(self.n_envs)
        self.episode_id += self.n_envs

    def _reset_perception(self, seed: int) -> None:
        self.perception.reset()

    def _observe(self) -> dict[str, np.ndarray]:
        msgs = [m for b in range(self.n_envs) for m in self.sim.sensor_messages_batch(b)]
        # The E·N entity frames of this step (world-major), as the agent stores them and the demonstrator reads them.
        self.frames = self.perception.step(float(self.sim.time_s), msgs)
        return frames_to_arrays(self.frames, self.sim.global_state(), self.n_envs, self.n_agents, self.last_EN, self._advice())

    def _expert_labels(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(E, N) the demonstrator's labels of the frames; where the advisor is the same planner, its advice on them
        (the same planner on the same frames decides the same: `tests/test_action_inputs.py`), not a second run of it."""
        if self.advisor is not None and self.advisor.name == self.expert.name:
            return np.asarray(obs["advice"], np.int64)
        return self.demo_actions(self.expert)

    def _advice(self) -> np.ndarray | None:
        """(E, N) the advising planner's actions on this step's frames (`AgentConfig.advice`), once per frame so its state
        follows the episode as a deployed vessel's does; None without one."""
        return None if self.advisor is None else self.demo_actions(self.advisor).astype(FRAME["advice"].dtype)

    def step(self, q_fn: QFunction, epsilon: float, rng: np.random.Generator, actions_EN: np.ndarray | None = None) -> StepOut:
        """Act in every world, step, observe; transitions of the worlds that were live.

        `actions_EN` (E, N), when given, is what a demonstrator chose: `q_fn` and ε are not used."""
        obs = self.obs
        q, expert_EN = None, None
        if actions_EN is None:
            q = self._q_values(q_fn, obs)
            actions_EN = epsilon_greedy(q, epsilon, rng).reshape(self.n_envs, self.n_agents)
            if self.expert is not None:  # what the demonstrator would do in the frames the agent acts in (DAgger)
                expert_EN = self._expert_labels(obs)
        proposed_EN = actions_EN
        if self.shield is not None:
            actions_EN = self.shielded(actions_EN, q)
        res = self.sim.step(actions_EN.astype(np.int64))
        self.last_EN = np.asarray(actions_EN).astype(FRAME["last"].dtype)  # the next frames' previous action: what was applied
        nxt = self._observe()
        live = self.live_E.copy()
        demo_E = np.full(self.n_envs, is_demo_bundle(self.bundle_tag))
        tr = step_columns(obs, nxt, actions_EN, res.reward_B, res.done_B, res.truncated_B, demo_E, proposed_EN, expert_EN)
        self.returns_E += np.where(live, res.reward_B, 0.0)
        if self.shard_dir is not None:
            self._write_shards(obs, nxt, tr, live)
        finished = []
        for e in np.flatnonzero(live & (res.done_B | res.truncated_B)):
            m = self.sim.episode_metrics(int(e))
            finished.append({"episode": int(self.episode_ids[e]), "return": float(self.returns_E[e]), **m})
        self.live_E = live & ~(res.done_B | res.truncated_B)
        self.obs = nxt
        return StepOut(tr, live, finished, all_done=not self.live_E.any())

    def _q_values(self, q_fn: QFunction, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Q (E·N, 9) of every vessel's frame."""
        with torch.no_grad():
            return q_fn(agent_batch(obs)).numpy()

    def shielded(self, actions_EN: np.ndarray, q_AA: np.ndarray | None) -> np.ndarray:
        """(E, N) the actions a deployed vessel's shield lets through: the chosen one when safe, else the best-ranked safe one.

        Ranked as deployed: an agent's actions by its Q-values (the chosen one first, so an ε action is judged as
        chosen), a demonstrator's by closeness to its heading (`decide.baseline_scores`).
        """
        from services.policy.decide import baseline_scores
        from services.policy.shield import shield_batch

        chosen = actions_EN.reshape(-1).astype(np.int64)
        rows = np.arange(len(chosen))
        if q_AA is None:
            scores = baseline_scores(chosen)
        else:
            scores = np.asarray(q_AA, np.float32).copy()
            scores[rows, chosen] = scores.max(axis=1) + 1.0
        kin = self.obs["kinematics"].reshape(len(chosen), *self.obs["kinematics"].shape[2:])
        mask = self.obs["mask"].reshape(len(chosen), -1)
        hold = self._failsafe()  # as deployed: a vessel that cannot see or place itself holds, unshielded
        out = np.zeros_like(chosen)
        steer = np.flatnonzero(~hold)
        if steer.size:
            out[steer] = shield_batch(scores[steer], kin[steer], mask[steer], self._own_xy()[steer], self.shield).actions_B
        self.shield_vetoes += int((out[steer] != chosen[steer]).sum())
        self.failsafe_holds += int(hold.sum())
        return out.reshape(actions_EN.shape)

    def _failsafe(self) -> np.ndarray:
        """(E·N,) the frames a deployed vessel's Decider would answer with a failsafe hold (`decide.failsafe_reason`)."""
        from services.policy.decide import failsafe_reason

        return np.array([failsafe_reason(f, None, None) is not None for f in self.frames], bool)

    def _own_xy(self) -> np.ndarray:
        """(E·N, 2) each vessel's own position estimate (frame nav), for the shield's quays."""
        return np.array([f.nav[:2] for f in self.frames], np.float64)

    def demo_actions(self, demonstrator) -> np.ndarray:
        """(E, N) actions of a classical planner (`services.policy.baselines`) on the entity frames the agent stores:
        what the vessel's perception made of its sensors, as a deployed planner sees them (not the sim's own view)."""
        slots = np.arange(self.n_envs * self.n_agents)
        return np.asarray(demonstrator.decide(self.frames, slots=slots), dtype=np.int64).reshape(self.n_envs, self.n_agents)

    # ------------------------------------------------------------------ shards
    def _write_shards(self, obs, nxt, tr, live) -> None:
        for e in np.flatnonzero(live):
            if self._writer is None or self._writer.count >= self.shard_records:
                self.close()
                self._writer = ShardWriter(
                    self.shard_path(self.shard_index),
                    metadata={"scenario": self.cfg.name, "n_usv": str(self.n_agents), "feature_spec": self.feature_spec.id, "lane": self.lane},
                )
                self.shard_index += 1
            self._writer.write(
                stacked_record(
                    obs, nxt, int(e), episode=int(self.episode_ids[e]), step=int(self.sim.step_index - 1), bundle=self.bundle_tag,
                    feature_spec=self.feature_spec.id, actions_N=tr["actions"][e], reward=float(tr["reward"][e]),
                    done=bool(tr["done"][e]), truncated=bool(tr["truncated"][e]),
                )
            )

    def shard_path(self, index: int) -> Path:
        """The file of this run's shard number `index`."""
        return self.shard_dir / f"shard-{index:05d}.mcap"

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
