"""The training fast lane (`task.lane = "fast"`, docs/training.md "Fast lane"): no sensors, a calibrated error model.

`BatchedSim(sensors=False)` (E worlds) → `services.perception.error_model.ErrorPerception`
(entity frames for all E·N vessels in a few array operations, errors measured on the real
pipeline) → the agent → ε-greedy → `BatchedSim.step`. The transitions are the real lane's
(`transitions.step_columns`, the same shards), so replay, learner and shards do not change.

The Self feature: vision and sonar slices are zeros (nothing is rendered) and the state slice
is the frozen state encoder on the noisy nav estimate, so the frames carry the encoder
bundle's feature spec. The agent trained here must read the state slice only
(`AgentConfig.modalities = ("state",)`, which the trainer sets and checks): deployed, it gets
the real encoder features and ignores the same two slices it never saw.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from protocol.messages import TokenType
from services.mixer_trainer.collector import Collector
from services.mixer_trainer.learner import QFunction, agent_batch, trimmed_q
from services.mixer_trainer.transitions import first_last
from services.perception.error_model import ErrorModelConfig, ErrorPerception


class FastCollector(Collector):
    """E worlds without sensors, frames from the error model; the real `Collector`'s step, episodes and shards."""

    def __init__(
        self,
        scenario_cfg,
        n_envs: int,
        encoders,
        error_model: ErrorModelConfig,
        shard_dir=None,
        shard_records: int = 2_000,
        bundle_tag: str = "",
        trim_tokens: bool = False,
        crop_cells: int = 16,
    ) -> None:
        from services.sim.core import BatchedSim

        if encoders is None:
            raise ValueError("the fast lane needs the encoder bundle: its state encoder gives the Self feature's state slice")
        self.cfg = scenario_cfg
        self.n_envs, self.n_agents = n_envs, scenario_cfg.n_usv
        self.sim = BatchedSim(scenario_cfg, batch=n_envs, seed=0, sensors=False)
        self.perception = ErrorPerception(scenario_cfg, n_envs, error_model, encoders=encoders, seed=0, crop_cells=crop_cells)
        self.feature_spec = encoders.spec
        self.crop_cells = crop_cells
        self.lane = "fast"
        self.trim_tokens = trim_tokens
        """Cut padded tokens off the acting call (`trimmed_q`); only for the attention agents."""
        self.state_dim = int(self.sim.state_dim)
        self.shard_dir = Path(shard_dir) if shard_dir is not None else None
        self.shard_records = shard_records
        self.bundle_tag = bundle_tag
        self._writer = None
        self.shard_index = 0
        self.episode_id = 0
        self.obs: dict[str, np.ndarray] = {}
        self.last_EN = first_last(n_envs, self.n_agents)
        self.advisor = None
        self._frame: dict[str, np.ndarray] = {}
        self.shield = None
        self.expert = None
        """A demonstrator that labels every frame the agent acts in (`task.expert_labels`); None: no labels."""
        self.shield_vetoes = 0
        self.failsafe_holds = 0

    def _reset_perception(self, seed: int) -> None:
        self.perception.reset(seed)  # the round seed: a checkpoint at a round boundary stays exact

    def _observe(self) -> dict[str, np.ndarray]:
        f = self.perception.step(self.sim)
        self._frame = f
        return {
            "features": f["features"], "kinematics": f["kinematics"], "mask": f["mask"], "crop": f["crop"], "flags": f["flags"],
            "global": f["global"],
            "state": self.sim.global_state(), "last": self.last_EN, "advice": first_last(self.n_envs, self.n_agents) if self.advisor is None else self._advice(),
        }

    def _q_values(self, q_fn: QFunction, obs: dict[str, np.ndarray]) -> np.ndarray:
        if not self.trim_tokens:
            return super()._q_values(q_fn, obs)
        with torch.no_grad():
            return trimmed_q(q_fn, agent_batch(obs)).numpy()

    def _own_xy(self) -> np.ndarray:
        return self._frame["nav"].reshape(self.n_envs * self.n_agents, -1)[:, :2].astype(np.float64)

    def _failsafe(self) -> np.ndarray:
        from protocol.messages import StreamFlag
        from services.policy.decide import EXTEROCEPTION_MISSING

        flags = self._frame["flags"].reshape(-1).astype(np.int64)
        nav = self._frame["nav"].reshape(len(flags), -1)
        blind = (flags & int(EXTEROCEPTION_MISSING)) == int(EXTEROCEPTION_MISSING)
        return ((flags & int(StreamFlag.NAV_MISSING)) != 0) | blind | ~np.isfinite(nav).all(1)

    def demo_actions(self, demonstrator) -> np.ndarray:
        """The planner acts on the lane's frames (the sim renders no nav, radar or sonar for `act_sim`)."""
        f, A = self._frame, self.n_envs * self.n_agents
        kin = f["kinematics"].reshape(A, *f["kinematics"].shape[2:]).astype(np.float64)
        types = f["types"].reshape(A, -1)
        mask = f["mask"].reshape(A, -1) & (types != int(TokenType.SELF)) & (types != int(TokenType.PAD))
        nav = f["nav"].reshape(A, -1).astype(np.float64)
        return demonstrator.act(np.arange(A), nav, kin, mask).reshape(self.n_envs, self.n_agents)
