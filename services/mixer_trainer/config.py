"""Typed training configuration on four separate axes (algorithm, task, model, experiment).

Every run saves its `TrainConfig` as JSON (`config.json` in the run folder); `diff` lists
the fields two configs disagree on, one `axis.field: a -> b` line each.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class AlgorithmConfig:
    """Value-decomposition Q-learning (QMIX/VDN/IQL) with double-Q, n-step, PER, soft targets."""

    mixer: str = "qmix"
    """`qmix` (monotonic hypernetwork mixer), `vdn` (sum) or `iql` (no mixer)."""
    gamma: float = 0.99
    """Discount per decision step (2 s): a horizon of ~100 steps, a quarter of a complex episode."""
    n_step: int = 3
    """n-step returns: propagate the sparse coverage reward faster than 1-step TD."""
    lr: float = 5e-4
    """Adam learning rate (pymarl QMIX default)."""
    adam_eps: float = 1e-5
    """Adam epsilon; larger than torch's default to damp early steps with tiny second moments."""
    grad_clip_norm: float = 10.0
    """Global gradient-norm clip (pymarl default)."""
    huber_delta: float = 1.0
    """Huber loss threshold on the TD error."""
    tau: float = 0.01
    """Soft target update rate per learner update (target ← τ·online + (1-τ)·target)."""
    batch_size: int = 32
    """Transitions per update (each holds every agent's frame)."""
    buffer_capacity: int = 50_000
    """Replay capacity in transitions: at least a full recipe run, so nothing is evicted (complex: ~33 kB each, 1.6 GB)."""
    per_alpha: float = 0.6
    """Priority exponent α (Schaul et al.)."""
    per_beta_start: float = 0.4
    """Importance-weight exponent β at the start, annealed linearly to 1 over the run."""
    per_eps: float = 1e-3
    """Added to |δ| so no transition gets zero priority."""
    learning_starts: int = 1_000
    """Environment steps collected before the first update."""
    updates_per_collect: int = 1
    """Learner updates after each batched collection step (one step of every env)."""
    eps_start: float = 1.0
    """ε-greedy at the start."""
    eps_end: float = 0.05
    """ε-greedy after annealing."""
    exploration_fraction: float = 0.3
    """Share of the step budget over which ε anneals linearly (CleanRL's convention); short budgets need time to exploit."""
    mixing_embed_dim: int = 32
    """QMIX hidden width (pymarl default)."""
    hypernet_embed: int = 64
    """QMIX hypernetwork hidden width (pymarl default)."""
    demo_weight: float = 1.0
    """λ of the large-margin imitation loss on demonstration rows (DQfD, Hester et al. 2018); 0 turns it off."""
    demo_margin: float = 0.8
    """Margin l(a_E, a) for every action a ≠ the demonstrator's a_E (DQfD's 0.8)."""
    demo_loss: str = "margin"
    """Imitation term on demo rows: `margin` (DQfD large-margin) or `ce` (cross-entropy of softmax(Q_i / demo_temperature))."""
    demo_temperature: float = 1.0
    """Temperature of the `ce` term: Q_i / T are the logits (T in Q units)."""
    pretrain_updates: int = 0
    """Updates on the demonstrations alone (TD + margin) after the demo phase, before ε-greedy collection."""
    keep_demos: bool = True
    """Demonstrations stay in the replay for good (DQfD, Hester et al. 2018): the ring overwrites only later
    transitions. Without it a 50 000-slot replay had dropped the 25 600 demonstrations by 76 800 env steps, when the
    run's greedy validation had fallen from 84.6 % to 38.3 % coverage (session 7, runs/s7-ggt-global)."""
    expert_weight: float = 0.0
    """With `task.expert_labels`: λ of the imitation term (`demo_loss`, as on demo rows) on the agent's own rows towards the action the
    demonstrator would have taken in that frame (DAgger, Ross et al. 2011: the expert labels the states the learner
    visits, not only its own); 0 turns it off."""
    label_weight: float = 1.0
    """With `task.label_fleets`: λ of the imitation term (`demo_loss`) on a `label_batch` of frames from the label
    fleets, each towards the demonstrator's action; 0 turns it off."""
    label_batch: int = 128
    """Vessel frames from the label buffer per update (a replay batch of 32 complex transitions holds 256)."""
    label_capacity: int = 200_000
    """Vessel frames the label buffer holds (~3 kB each in RAM); the oldest are overwritten."""
    veto_weight: float = 1.0
    """With `task.shield`: λ of the veto term, mean over the agents whose chosen action the shield replaced of
    max(0, Q_i(o, a_chosen) − Q_i(o, a_taken) + veto_margin): the replay holds only actions the shield let
    through, so without it nothing ever lowers the Q-value of an unsafe action; 0 turns it off."""
    veto_margin: float = 0.8
    """How far below the action the shield took a vetoed action's Q-value must lie (as `demo_margin`)."""


@dataclass
class TaskConfig:
    """Which scenario, how it is collected."""

    scenario: str = "simple"
    """Scenario name for `services.sim.config.make_config`."""
    overrides: dict[str, str] = field(default_factory=dict)
    """`field=value` overrides of the scenario (typed by `parse_overrides`)."""
    n_envs: int = 4
    """Worlds stepped together by the batched collector; more amortises torch calls, fewer keeps the step budget fresh."""
    shards: bool = True
    """Write the collected transitions as MCAP shards under the run folder."""
    shard_records: int = 2_000
    """Transitions per shard file before rotating to the next."""
    demo_policy: str = ""
    """Baseline (`services.policy.baselines`, e.g. `frontier`) that acts for the first `demo_steps`; empty: no demos."""
    demo_steps: int = 0
    """Environment steps the demonstrator collects first (whole rounds), flagged `demo` in the replay; part of the budget."""
    lane: str = "real"
    """`real`: rendered sensors + the real perception pipeline; `fast`: no sensors, the calibrated perception-error model
    (~50x the env steps per CPU-second; the agent then reads only the state slice of the Self feature, docs/training.md)."""
    error_model: str = ""
    """Fast lane: the error model's JSON; empty means models/perception_error/<scenario>.json (made by its `calibrate`)."""
    expert_labels: bool = False
    """The demonstrator (`demo_policy`) also labels every frame the agent acts in after the demonstrations: the replay's
    `expert` column, for `algorithm.expert_weight`."""
    label_fleets: list[int] = field(default_factory=list)
    """Fleet sizes (e.g. `[4, 6]`) the agent also acts in, beside the scenario's own, in `label_envs` worlds each, stepped
    with every collection step: the demonstrator acts there during the demonstrations and labels the agent's frames
    after (DAgger over fleet sizes; the frames go to a `replay.LabelBuffer` for `algorithm.label_weight`, not the
    replay, whose rows have one fleet size). Needs `demo_policy`; their steps are not part of the budget."""
    label_envs: int = 8
    """Worlds per label fleet."""
    shield: bool = False
    """Every collected action (the agent's, ε's and the demonstrator's) passes the runtime safety shield, as a deployed
    vessel's does (`services.policy.shield.shield_batch`); the replay stores the action the vessel took."""


@dataclass
class ModelConfig:
    """The agent network."""

    agent: str = "ggt"
    """Agent variant for `services.policy.model.build_agent`."""
    agent_overrides: dict[str, Any] = field(default_factory=lambda: {"d_model": 64, "ff_dim": 128, "q_hidden": 64})
    """Fields of `AgentConfig` to change; feature dims come from perception. Default: the paper's 4 layers × 4
    heads at half width (d_model 64), ~2× the updates/s of d_model 128 on this CPU (docs/training.md)."""


@dataclass
class ExperimentConfig:
    """Seed, budget, outputs."""

    seed: int = 0
    """Seeds torch, numpy and the simulator, once, up front."""
    budget_steps: int = 30_000
    """Environment steps (decision steps of one world) to collect in total."""
    out: str = ""
    """Run folder; empty means runs/<scenario>-<agent>-<mixer>-s<seed>."""
    bundle_name: str = ""
    """Name to publish the bundle under; empty means <agent>-<mixer>-<scenario>."""
    registry: str = "models"
    """Policy registry folder the bundle is published into."""
    checkpoint_every: int = 5_000
    """Environment steps between resumable checkpoints."""
    log_every: int = 200
    """Environment steps between CSV/TensorBoard rows of the training losses."""
    eval_episodes: int = 5
    """Greedy episodes on held-out seeds at the end, for the bundle's evaluation card."""
    eval_seed: int = 1_000
    """First held-out seed for the evaluation card (training seeds are below it)."""
    torch_threads: int = 1
    """torch intra-op threads per process; the machine's 2 cores are shared (2 threads made a learner update 10x slower under load)."""
    learner_process: bool = False
    """Run the learner in its own process (Ape-X): collection and updates overlap on two cores; not bit-reproducible."""
    weights_every: int = 20
    """Learner-process updates between the agent weights it ships to the acting copy (~2 s of learning)."""
    select_every: int = 0
    """Environment steps between greedy validation evaluations of the learning agent; the best snapshot (and the final
    network, evaluated too) is what gets published. 0: off, the last network is published."""
    select_episodes: int = 3
    """Greedy episodes per validation evaluation, through the real pipeline (sim sensors -> perception)."""
    select_seed: int = 900
    """First validation seed: below the held-out 1000..., apart from the training rounds' seeds (>= 2**20)."""
    select_collision_cost: float = 0.01
    """A snapshot's score is mean coverage minus this per mean collision (0.01: a collision costs one point)."""


RECIPES: dict[str, list[str]] = {
    "plain": [],
    "dqfd": [
        "task.demo_policy=frontier",
        "task.demo_steps=4800",
        "algorithm.pretrain_updates=1500",
        'algorithm.demo_loss="ce"',
        "algorithm.eps_start=0.1",
        "algorithm.eps_end=0.02",
    ],
}
"""Named override sets (`./fleet train --recipe NAME`). `dqfd`, the shipped @2 recipe: the frontier planner
acts for the first 4 800 env steps (3 rounds of 4 complex worlds), 1 500 updates on those demonstrations alone,
then ε-greedy from 0.1 to 0.02 with the imitation term (cross-entropy: it imitates faster than DQfD's margin
here, docs/training.md) kept on the demo rows."""


@dataclass
class TrainConfig:
    """The whole run: the four axes."""

    algorithm: AlgorithmConfig = field(default_factory=AlgorithmConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        axes = {f.name: f.type for f in dataclasses.fields(cls)}
        kinds = {"algorithm": AlgorithmConfig, "task": TaskConfig, "model": ModelConfig, "experiment": ExperimentConfig}
        unknown = set(d) - set(axes)
        if unknown:
            raise ValueError(f"train config has unknown axes {sorted(unknown)}; known: {sorted(axes)}")
        parts = {}
        for axis, kind in kinds.items():
            sub = d.get(axis, {})
            known = {f.name for f in dataclasses.fields(kind)}
            bad = set(sub) - known
            if bad:
                raise ValueError(f"train config {axis} has unknown fields {sorted(bad)}; known: {sorted(known)}")
            parts[axis] = kind(**sub)
        return cls(**parts)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))

    def diff(self, other: TrainConfig) -> list[str]:
        """`axis.field: mine -> theirs` for every field that differs."""
        a, b = self.to_dict(), other.to_dict()
        return [
            f"{axis}.{name}: {a[axis][name]!r} -> {b[axis][name]!r}"
            for axis in a
            for name in a[axis]
            if a[axis][name] != b[axis][name]
        ]

    def with_overrides(self, pairs: list[str]) -> TrainConfig:
        """A copy with `axis.field=value` pairs applied (value parsed as JSON, else kept as text)."""
        d = self.to_dict()
        for pair in pairs:
            key, sep, raw = pair.partition("=")
            axis, _, name = key.partition(".")
            if not sep or axis not in d or name not in d[axis]:
                raise ValueError(f"override {pair!r} must be axis.field=value with a known field, e.g. algorithm.lr=0.001")
            try:
                d[axis][name] = json.loads(raw)
            except json.JSONDecodeError:
                d[axis][name] = raw
        return TrainConfig.from_dict(d)
