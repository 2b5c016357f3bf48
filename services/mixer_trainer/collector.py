"""Batched ε-greedy collection with the services' own library code, in-process (DESIGN §3).

`BatchedSim` (E worlds) → sensor messages → `BatchedPerception` (frozen encoders, one call
for all E·N vessels) → entity frames → the policy agent (one call) → ε-greedy actions →
`BatchedSim.step`. Each step yields 1-step transitions of the worlds still in their episode,
written as `TransitionRecord` shards and handed to the learner's replay. Transitions store
the entity-frame features, so the learner never re-encodes.

Episodes run in lockstep: `begin(seed)` resets every world; a world that finishes early
waits (its steps are ignored) until all have finished. This keeps the collector's whole
state at an episode boundary a single seed, which is what makes checkpoints exact.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from protocol.messages import N_ACTIONS, EntityFrame, TransitionRecord
from services.mixer_trainer.shards import ShardWriter
from services.perception.pipeline import BatchedPerception
from services.policy.model import batch_from_arrays

QFunction = Callable[[dict[str, torch.Tensor]], torch.Tensor]
"""Agent input dict of M frames → Q-values (M, 9)."""


def frames_to_arrays(frames: list[EntityFrame], n_envs: int, n_agents: int) -> dict[str, np.ndarray]:
    """Stack E·N entity frames (k = e·N + i) into (E, N, ...) columns: features, kinematics, mask, crop, flags."""
    def stack(get):
        a = np.stack([get(f) for f in frames])
        return a.reshape(n_envs, n_agents, *a.shape[1:])

    return {
        "features": stack(lambda f: f.features).astype(np.float32),
        "kinematics": stack(lambda f: f.kinematics).astype(np.float32),
        "mask": stack(lambda f: f.mask).astype(bool),
        "crop": stack(lambda f: f.coverage_crop).astype(np.float32),
        "flags": stack(lambda f: np.uint16(f.flags)),
    }


def arrays_to_agent_batch(obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """(E, N, ...) frame columns → the agent's input dict over E·N frames."""
    e, n = obs["features"].shape[:2]
    return batch_from_arrays(
        obs["features"].reshape(e * n, -1),
        obs["kinematics"].reshape(e * n, *obs["kinematics"].shape[2:]),
        obs["mask"].reshape(e * n, -1),
        obs["crop"].reshape(e * n, *obs["crop"].shape[2:]),
    )


def epsilon_greedy(q_MA: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
    """Greedy actions, each replaced by a uniform one with probability ε (draws in a fixed order)."""
    greedy = q_MA.argmax(-1)
    explore = rng.random(len(greedy)) < epsilon
    random = rng.integers(0, N_ACTIONS, len(greedy))
    return np.where(explore, random, greedy)


@dataclass
class StepOut:
    """One collection step: 1-step transitions of every world (use `live_E`), finished episodes."""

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
        self.state_dim = int(self.sim.state_dim)
        self.shard_dir = Path(shard_dir) if shard_dir is not None else None
        self.shard_records = shard_records
        self.bundle_tag = bundle_tag
        self._writer: ShardWriter | None = None
        self._shard_index = 0
        self.episode_id = 0
        self.obs: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ episodes
    def begin(self, seed: int) -> None:
        """New episode in every world (seeded), fresh perception, first frames."""
        self.sim.reset(seed=seed)
        self.perception.reset()
        self.live_E = np.ones(self.n_envs, dtype=bool)
        self.returns_E = np.zeros(self.n_envs)
        self.obs = self._observe()
        self.episode_ids = self.episode_id + np.arange(self.n_envs)
        self.episode_id += self.n_envs

    def _observe(self) -> dict[str, np.ndarray]:
        msgs = [m for b in range(self.n_envs) for m in self.sim.sensor_messages_batch(b)]
        frames = self.perception.step(float(self.sim.time_s), msgs)
        obs = frames_to_arrays(frames, self.n_envs, self.n_agents)
        obs["state"] = self.sim.global_state()
        return obs

    def step(self, q_fn: QFunction, epsilon: float, rng: np.random.Generator, actions_EN: np.ndarray | None = None) -> StepOut:
        """Act in every world, step, observe; transitions of the worlds that were live.

        `actions_EN` (E, N), when given, is what a demonstrator chose: `q_fn` and ε are not used."""
        obs = self.obs
        if actions_EN is None:
            with torch.no_grad():
                q = q_fn(arrays_to_agent_batch(obs)).numpy()
            actions_EN = epsilon_greedy(q, epsilon, rng).reshape(self.n_envs, self.n_agents)
        res = self.sim.step(actions_EN.astype(np.int64))
        nxt = self._observe()
        live = self.live_E.copy()
        tr = {k: obs[k] for k in ("features", "kinematics", "mask", "crop", "state")}
        tr.update({f"next_{k}": nxt[k] for k in ("features", "kinematics", "mask", "crop", "state")})
        tr["actions"] = actions_EN.astype(np.uint8)
        tr["reward"] = res.reward_B.astype(np.float32)
        tr["done"] = res.done_B.astype(bool)
        tr["truncated"] = res.truncated_B.astype(bool)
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

    # ------------------------------------------------------------------ shards
    def _write_shards(self, obs, nxt, tr, live) -> None:
        for e in np.flatnonzero(live):
            if self._writer is None or self._writer.count >= self.shard_records:
                self.close()
                self._writer = ShardWriter(
                    self.shard_dir / f"shard-{self._shard_index:05d}.mcap",
                    metadata={"scenario": self.cfg.name, "n_usv": str(self.n_agents), "feature_spec": self.feature_spec.id},
                )
                self._shard_index += 1
            self._writer.write(
                stacked_record(
                    obs, nxt, int(e), episode=int(self.episode_ids[e]), step=int(self.sim.step_index - 1), bundle=self.bundle_tag,
                    feature_spec=self.feature_spec.id, actions_N=tr["actions"][e], reward=float(tr["reward"][e]),
                    done=bool(tr["done"][e]), truncated=bool(tr["truncated"][e]),
                )
            )

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def stacked_record(
    obs: dict[str, np.ndarray], nxt: dict[str, np.ndarray], e: int, *, episode: int, step: int, bundle: str,
    feature_spec: str, actions_N: np.ndarray, reward: float, done: bool, truncated: bool,
) -> TransitionRecord:
    """World e's transition from (E, N, ...) frame columns (`frames_to_arrays` + `state`)."""
    return TransitionRecord(
        episode=episode, step=step, bundle=bundle, feature_spec=feature_spec, reward=reward, done=done, truncated=truncated,
        actions=np.asarray(actions_N, np.uint8),
        obs_features=obs["features"][e], obs_kinematics=obs["kinematics"][e], obs_mask=obs["mask"][e],
        obs_flags=obs["flags"][e], obs_crop=obs["crop"][e], state=obs["state"][e],
        next_features=nxt["features"][e], next_kinematics=nxt["kinematics"][e], next_mask=nxt["mask"][e],
        next_flags=nxt["flags"][e], next_crop=nxt["crop"][e], next_state=nxt["state"][e],
    )


def record_from_frames(
    frames: list[EntityFrame], next_frames: list[EntityFrame], state_S: np.ndarray, next_state_S: np.ndarray, actions_N: np.ndarray,
    reward: float, done: bool, truncated: bool, episode: int, step: int, bundle: str,
) -> TransitionRecord:
    """A live recorder's transition (`./fleet up --record`): the N vessels' frames of one step and the next."""
    n = len(frames)
    obs, nxt = frames_to_arrays(frames, 1, n), frames_to_arrays(next_frames, 1, n)
    obs["state"], nxt["state"] = np.asarray(state_S, np.float32)[None], np.asarray(next_state_S, np.float32)[None]
    return stacked_record(
        obs, nxt, 0, episode=episode, step=step, bundle=bundle, feature_spec=frames[0].feature_spec, actions_N=actions_N,
        reward=reward, done=done, truncated=truncated,
    )


def is_demo_bundle(bundle: str) -> bool:
    """A record acted by a classical planner (`baseline:NAME`, in training or a live recording) is a demonstration."""
    return bundle.startswith("baseline:")


def record_to_step(rec: TransitionRecord) -> dict[str, np.ndarray]:
    """A shard record as a one-env step for `NStepAccumulator.push` (leading dim 1)."""
    out = {
        "features": rec.obs_features,
        "kinematics": rec.obs_kinematics,
        "mask": rec.obs_mask,
        "crop": rec.obs_crop,
        "state": rec.state,
        "next_features": rec.next_features,
        "next_kinematics": rec.next_kinematics,
        "next_mask": rec.next_mask,
        "next_crop": rec.next_crop,
        "next_state": rec.next_state,
        "actions": rec.actions,
        "reward": np.float32(rec.reward),
        "done": np.bool_(rec.done),
        "truncated": np.bool_(rec.truncated),
        "demo": np.bool_(is_demo_bundle(rec.bundle)),
    }
    return {k: np.asarray(v)[None] for k, v in out.items()}
