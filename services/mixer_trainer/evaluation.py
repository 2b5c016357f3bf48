"""Held-out evaluation: greedy episodes of a policy (or a classical baseline) and a mean ± std table.

Each seed is one episode of one world (`BatchedSim(batch=1)` reset with that seed), run
through the same sim + perception code as training. A policy here is anything with
`actions(frames: list[EntityFrame]) -> (N,) actions` for the N vessels of the world.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from protocol.actions import NO_ACTION
from protocol.messages import EntityFrame
from services.policy.model import frames_to_batch
from services.sim.metrics import EPISODE_METRICS, MILESTONE_METRICS

METRICS = (*EPISODE_METRICS, *MILESTONE_METRICS, "return", "steps")
"""Columns of the evaluation table (docs/metrics.md defines the first five and the milestone ones)."""

ActFn = Callable[[list[EntityFrame]], np.ndarray]


class greedy_actions:  # noqa: N801 - an ActFn factory by use, a class for its per-episode state
    """argmax-Q actions of a learned agent (no exploration, no shield); it keeps each vessel's last action (the
    agent's `last` input, as `decide.Decider` does) and, for an agent with `AgentConfig.advice`, the advising planner
    (built for `scenario_cfg`, which such an agent needs); `reset` (called by `run_episodes` per episode) clears both."""

    def __init__(self, agent: torch.nn.Module, scenario_cfg=None) -> None:
        from services.policy.baselines import make_advisor

        self.agent = agent
        self.last: dict[int, int] = {}
        advice = getattr(agent.cfg, "advice", "")
        if advice and scenario_cfg is None:
            raise ValueError(f"this agent reads the {advice!r} planner's advice: give the scenario it plans on")
        self.advisor = make_advisor(advice, scenario_cfg) if advice else None

    def reset(self) -> None:
        self.last = {}
        if self.advisor is not None:
            self.advisor.reset()

    def __call__(self, frames: list[EntityFrame]) -> np.ndarray:
        last = np.array([self.last.get(int(f.usv), NO_ACTION) for f in frames], np.int64)
        advice = None if self.advisor is None else np.asarray(self.advisor.decide(list(frames)), np.int64)
        with torch.inference_mode():
            actions = self.agent(frames_to_batch(frames, last, advice)).argmax(-1).numpy()
        self.last.update({int(f.usv): int(a) for f, a in zip(frames, actions, strict=True)})
        return actions


def baseline_actions(name: str, scenario_cfg, seed: int = 0) -> tuple[ActFn, Callable[[], None]]:
    """(act, reset) of a classical baseline from `services.policy.baselines`, on entity frames."""
    from services.policy.baselines import make_policy

    planner = make_policy(name, scenario_cfg, batch=1, seed=seed)
    return (lambda frames: np.asarray(planner.decide(list(frames)), dtype=np.int64)), planner.reset


def deployed_actions(policy, scenario_cfg, **shield_changes) -> tuple[ActFn, Callable[[], None]]:
    """(act, reset) through `services.policy.decide.Decider`: failsafe and safety shield, as a deployed vessel acts.

    `policy` is a `LearnedPolicy` or `BaselinePolicy`; the shield is the scenario's (its speeds
    and harbour chart), as `python -m services.policy` builds it; reset gives a fresh Decider per episode.
    """
    from services.policy.decide import Decider, DeciderConfig
    from services.policy.shield import ShieldConfig

    cfg = DeciderConfig(shield=ShieldConfig.from_scenario(scenario_cfg, **shield_changes))
    holder = {"decider": Decider(policy, cfg)}

    def act(frames: list[EntityFrame]) -> np.ndarray:
        return np.array([a.action for a in holder["decider"].decide_batch(frames)], dtype=np.int64)

    def reset() -> None:
        holder["decider"] = Decider(policy, cfg)
        if getattr(policy, "advisor", None) is not None:  # the advising planner's belief starts each episode empty
            policy.advisor.reset()

    return act, reset


PERCEPTIONS: tuple[str, ...] = ("sensors", "truth", "error")
"""Where an evaluation's entity frames come from (`run_episodes`)."""


class ErrorFrames:
    """The fast lane's frames for one world (`error_model.ErrorPerception`), behind `TruthPerception`'s seam."""

    def __init__(self, scenario_cfg, encoders) -> None:
        from services.perception.error_model import ErrorPerception, load_error_model

        name = getattr(scenario_cfg, "name", "complex")
        self.model = ErrorPerception(scenario_cfg, 1, load_error_model(name), encoders=encoders, seed=0)

    def reset(self, seed: int) -> None:
        self.model.reset(seed)

    def step_truth(self, sim, b: int = 0) -> list:
        cols = self.model.step(sim)
        return self.model.frames(cols, b, float(sim.time_s))


def run_episodes(
    act: ActFn,
    scenario_cfg,
    seeds: Sequence[int],
    encoders,
    perception_settings=None,
    on_episode: Callable[[dict], None] | None = None,
    reset_hook: Callable[[], None] | None = None,
    perception: str = "sensors",
    observer=None,
) -> list[dict]:
    """One greedy episode per seed; returns the per-episode metrics (with `seed` and `return`).

    `perception="sensors"` is the real pipeline (sim sensors → perception); `"truth"` builds the
    same entity frames from ground truth (`services.perception.truth_frames`), the bound that
    perfect perception would give; `"error"` builds them as the training fast lane does
    (`services.perception.error_model`, the scenario's calibrated model, seeded per episode; the
    Self feature's vision and sonar slices are zeros there), so a policy's score there beside its
    score through the real pipeline measures the lane's gap. `observer` (e.g.
    `anatomy.CollisionAnatomy`) sees every step.
    """
    from services.perception.pipeline import BatchedPerception
    from services.perception.truth_frames import TruthPerception
    from services.sim.core import BatchedSim

    if perception not in PERCEPTIONS:
        raise ValueError(f"perception must be one of {PERCEPTIONS}, got {perception!r}")
    truth = perception == "truth"
    sim = BatchedSim(scenario_cfg, batch=1, seed=int(seeds[0]) if len(seeds) else 0, sensors=perception == "sensors")
    if truth:
        frames_of = TruthPerception(scenario_cfg, feature_width=encoders.spec.total if encoders is not None else 0)
    elif perception == "error":
        frames_of = ErrorFrames(scenario_cfg, encoders)
    else:
        frames_of = BatchedPerception(sim.n_usv, 1, scenario_cfg, encoders, perception_settings)
    rows = []
    for seed in seeds:
        sim.reset(seed=int(seed))
        frames_of.reset(int(seed)) if perception == "error" else frames_of.reset()
        if reset_hook is not None:
            reset_hook()
        if hasattr(act, "reset"):  # an actor with per-episode state (`greedy_actions`)
            act.reset()
        if observer is not None:
            observer.episode_start(int(seed), sim)
        ret = 0.0
        while True:
            if perception == "sensors":
                frames = frames_of.step(float(sim.time_s), sim.sensor_messages_batch(0))
            else:
                frames = frames_of.step_truth(sim, 0)
            actions = np.asarray(act(frames), dtype=np.int64).reshape(1, sim.n_usv)
            if observer is not None:
                observer.before_step(sim, frames)
            res = sim.step(actions)
            if observer is not None:
                observer.after_step(sim)
            ret += float(res.reward_B[0])
            if res.done_B[0] or res.truncated_B[0]:
                break
        row = {"seed": int(seed), "return": ret, **sim.episode_metrics(0)}
        rows.append(row)
        if on_episode is not None:
            on_episode(row)
    return rows


def markdown_table(name: str, summary: dict[str, dict[str, float]], n_episodes: int) -> str:
    """One Markdown row per metric, `mean ± std`."""
    lines = [f"| {name} ({n_episodes} episodes) | mean ± std |", "|---|---|"]
    for m, s in summary.items():
        scale, unit = (100.0, " %") if m in ("coverage_rate", "reached_90") else (1.0, "")
        k = s.get("n", n_episodes)
        over = f" (the {k} episode{'s' if k != 1 else ''} that reached 90 %)" if k < n_episodes else ""
        lines.append(f"| {m} | {s['mean'] * scale:.3g} ± {s['std'] * scale:.2g}{unit}{over} |")
    return "\n".join(lines)


def parse_seeds(text: str) -> list[int]:
    """`1000-1019` or `1,2,5` or `7` → list of seeds."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            if int(b) < int(a):
                raise ValueError(f"seed range {part!r} runs backwards")
            seeds.extend(range(int(a), int(b) + 1))
        elif part:
            seeds.append(int(part))
    if not seeds:
        raise ValueError(f"no seeds in {text!r}; write e.g. 1000-1019")
    return seeds
