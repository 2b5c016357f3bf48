"""PettingZoo ParallelEnv over one world of `BatchedSim` (docs/contracts.md).

    env = parallel_env(scenario="complex", seed=0, n_usv=4)
    obs, infos = env.reset()
    obs, rewards, terminations, truncations, infos = env.step({a: 1 for a in env.agents})

An agent's observation is the dict of its sensor messages due this step, each as the binary
frame of `protocol.codec.encode` in a uint8 array (empty when not due or dropped); decode
with `protocol.codec.decode(bytes(arr))`. `state()` is the global state for a mixer. The
reward is shared; a missing action means hold.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from protocol.actions import N_ACTIONS
from protocol.codec import encode
from protocol.keys import SENSOR_STREAMS
from services.sim.config import make_config
from services.sim.core import BatchedSim

_EMPTY = np.zeros(0, dtype=np.uint8)


class USVFleetEnv(ParallelEnv):
    """The fleet as a PettingZoo parallel env: agents `usv_0` … `usv_{N-1}`."""

    metadata = {"name": "usv_fleet_v0", "render_modes": []}

    def __init__(self, scenario: str = "complex", seed: int = 0, sensors: bool = True, **overrides):
        self.cfg = make_config(scenario, **overrides)
        self.possible_agents = [f"usv_{i}" for i in range(self.cfg.n_usv)]
        self.agents: list[str] = []
        self._seed = int(seed)
        self._sensors = sensors
        self.sim: BatchedSim | None = None
        frame = spaces.Sequence(spaces.Box(0, 255, shape=(), dtype=np.uint8), stack=True)
        self._obs_space = spaces.Dict({s: frame for s in SENSOR_STREAMS})
        self._act_space = spaces.Discrete(N_ACTIONS)
        dim = BatchedSim(self.cfg, batch=1, seed=0, sensors=False).state_dim
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space  # one shared object: PettingZoo wants the same one on every call

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        if self.sim is None:
            self.sim = BatchedSim(self.cfg, batch=1, seed=self._seed if seed is None else seed, sensors=self._sensors)
        else:
            self.sim.reset(seed)
        self.agents = self.possible_agents[:]
        return self._observations(), {a: {} for a in self.agents}

    def step(self, actions: dict[str, int]):
        assert self.sim is not None, "call reset() before step()"
        a = np.zeros((1, self.cfg.n_usv), dtype=np.int64)
        for i, name in enumerate(self.possible_agents):
            if name in actions and name in self.agents:
                a[0, i] = int(actions[name])
        res = self.sim.step(a)
        done, trunc = bool(res.done_B[0]), bool(res.truncated_B[0])
        agents = self.agents
        obs = self._observations()
        rewards = {n: float(res.reward_B[0]) for n in agents}
        terms = {n: done for n in agents}
        truncs = {n: trunc for n in agents}
        info = {"coverage": float(res.coverage_B[0]), "collisions": int(res.collisions_B[0])}
        infos = {n: dict(info) for n in agents}
        if done or trunc:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        assert self.sim is not None, "call reset() before state()"
        return self.sim.global_state()[0]

    def episode_metrics(self) -> dict:
        assert self.sim is not None, "call reset() first"
        return self.sim.episode_metrics(0)

    def _observations(self) -> dict[str, dict[str, np.ndarray]]:
        out = {}
        for i, name in enumerate(self.possible_agents):
            if name not in self.agents:
                continue
            msgs = self.sim.sensor_messages(0, i)
            out[name] = {s: (_EMPTY if m is None else np.frombuffer(encode(m), dtype=np.uint8)) for s, m in msgs.items()}
        return out

    def close(self) -> None:
        self.sim = None


def parallel_env(scenario: str = "complex", seed: int = 0, **overrides) -> USVFleetEnv:
    """The fleet env; `overrides` are ScenarioConfig fields (plus `sensors=False` to skip rendering)."""
    sensors = overrides.pop("sensors", True)
    return USVFleetEnv(scenario=scenario, seed=seed, sensors=sensors, **overrides)
