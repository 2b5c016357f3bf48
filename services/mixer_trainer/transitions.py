"""The transition, defined once: its columns, the obs / next pairing, the demo rule, frames → record.

One transition has three forms (see docs/architecture.md):
- a `protocol.messages.TransitionRecord` (shards, live recordings): one world's step, fields
  `obs_<col>` / `next_<col>` per frame column (the global state: `state` / `next_state`);
- a step (collector → `replay.NStepAccumulator.push`): E worlds' 1-step columns, leading dim E;
- a replay row (`TransitionShape.columns`): an n-step transition, `discount` in place of done / truncated.

Every trainer module takes the column names, dtypes and the demo rule from here. This module
imports no other trainer module (and no torch), so each of them can import it cheaply.
`ShardReport` is here too: both readers of records (shards, live recordings) count into it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from protocol.actions import NO_ACTION
from protocol.messages import GLOBAL_CHANNELS, GLOBAL_SIZE, EntityFrame, TransitionRecord

log = logging.getLogger("services.mixer_trainer.shards")  # the record readers' warnings keep the logger they had

NEXT = "next_"
"""Prefix of a frame column on the next-frame side of a transition (`next_features`)."""
DEMO_BUNDLE_PREFIX = "baseline:"
"""A record whose policy tag starts with this was acted by a classical planner: a demonstration."""


@dataclass(frozen=True)
class FrameColumn:
    """One column of a frame (one side of a transition): where it comes from and how it is stored."""

    record: str
    """The `TransitionRecord` field on the obs side (`NEXT` + the column's name on the next side)."""
    dims: tuple[str, ...]
    """Shape per transition, as `TransitionShape` field names."""
    dtype: type
    """As collected and recorded."""
    replay_dtype: type | None
    """As the replay stores it; None: only the record keeps it (steps and the replay leave it out)."""
    entity_attr: str | None = None
    """The `EntityFrame` attribute a per-vessel column is stacked from; None: the collector gives it (the mixer's global
    state, each vessel's last applied action)."""


FRAME: dict[str, FrameColumn] = {
    "features": FrameColumn("obs_features", ("n_agents", "feature_dim"), np.float32, np.float32, "features"),
    "kinematics": FrameColumn("obs_kinematics", ("n_agents", "n_tokens", "n_kin"), np.float32, np.float32, "kinematics"),
    "mask": FrameColumn("obs_mask", ("n_agents", "n_tokens"), np.bool_, np.bool_, "mask"),
    # the replay's crop is f16: its values -1/0/1 are exact there, at half the bytes
    "crop": FrameColumn("obs_crop", ("n_agents", "crop_size", "crop_size"), np.float32, np.float16, "coverage_crop"),
    # the global view's shares are multiples of 1/k² (k ≤ 15 here): f16 holds them to 3 digits
    "global": FrameColumn("obs_global", ("n_agents", "global_channels", "global_size", "global_size"), np.float32, np.float16, "coverage_global"),
    "flags": FrameColumn("obs_flags", ("n_agents",), np.uint16, None, "flags"),
    "state": FrameColumn("state", ("state_dim",), np.float32, np.float32),
    # the action each vessel applied on the step before the frame (after the shield), NO_ACTION before its first
    "last": FrameColumn("obs_last", ("n_agents",), np.uint8, np.uint8),
    # the action a planner running beside the network took on the frame (`AgentConfig.advice`), NO_ACTION where none ran
    "advice": FrameColumn("obs_advice", ("n_agents",), np.uint8, np.uint8),
}
"""Every frame column, in record order."""
FRAME_COLUMNS: tuple[str, ...] = tuple(name for name, col in FRAME.items() if col.replay_dtype is not None)
"""Per side, the frame columns a step and the replay keep (all but `flags`)."""

STEP_COLUMNS: dict[str, type] = {
    "actions": np.uint8, "proposed": np.uint8, "expert": np.uint8, "reward": np.float32, "done": np.bool_, "truncated": np.bool_,
    "demo": np.bool_,
}
"""A step's columns beside its frame pair: (E, N) actions (taken), proposed (chosen before the shield) and expert (what
the demonstrator would have done in that frame, `NO_EXPERT` where it was not asked), (E,) the rest."""
NO_EXPERT = 255
"""`expert` where no demonstrator labelled the frame."""
REPLAY_COLUMNS: dict[str, tuple[tuple[str, ...], type]] = {
    "actions": (("n_agents",), np.uint8),
    "proposed": (("n_agents",), np.uint8),
    "expert": (("n_agents",), np.uint8),
    "reward": ((), np.float32),
    "discount": ((), np.float32),
    "demo": ((), np.bool_),
}
"""A replay row's columns beside its frame pair: shape (as `TransitionShape` fields) and dtype; `reward` is the n-step return, `discount` γ^k or 0."""
OPTIONAL_COLUMNS = {"demo": False}
"""Columns a step or a replay batch may leave out, and the value they then take (`proposed`: see `proposed_of`)."""


def proposed_of(cols: dict[str, np.ndarray]) -> np.ndarray:
    """The actions chosen before the shield; where a step, record or batch has none, the actions taken (nothing vetoed)."""
    return cols["proposed"] if "proposed" in cols else cols["actions"]


def expert_of(cols: dict[str, np.ndarray]) -> np.ndarray:
    """The demonstrator's labels; where a step, record or batch has none, `NO_EXPERT` everywhere."""
    return cols["expert"] if "expert" in cols else np.full(np.shape(cols["actions"]), NO_EXPERT, np.uint8)


def is_demo_bundle(bundle: str) -> bool:
    """A record acted by a classical planner (`baseline:NAME`, in training or a live recording) is a demonstration."""
    return bundle.startswith(DEMO_BUNDLE_PREFIX)


@dataclass(frozen=True)
class TransitionShape:
    """Sizes that fix the replay's column shapes."""

    n_agents: int
    feature_dim: int
    state_dim: int
    crop_size: int = 16
    n_tokens: int = 16
    n_kin: int = 7
    global_channels: int = GLOBAL_CHANNELS
    global_size: int = GLOBAL_SIZE

    def _shape(self, dims: tuple[str, ...]) -> tuple[int, ...]:
        return tuple(getattr(self, d) for d in dims)

    def columns(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """Every replay column: its shape per transition and dtype."""
        frame = {name: (self._shape(FRAME[name].dims), np.dtype(FRAME[name].replay_dtype)) for name in FRAME_COLUMNS}
        cols = dict(frame)
        cols.update({NEXT + k: v for k, v in frame.items()})
        cols.update({name: (self._shape(dims), np.dtype(dtype)) for name, (dims, dtype) in REPLAY_COLUMNS.items()})
        return cols

    @property
    def bytes_per_transition(self) -> int:
        """Stored bytes of one transition (sum-tree: 16 more)."""
        return sum(int(np.prod(s, dtype=np.int64)) * d.itemsize for s, d in self.columns().values())


# ---------------------------------------------------------------------- the obs / next pairing
def pair(obs: dict[str, np.ndarray], nxt: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A transition's frame columns from the obs frame's and the next frame's columns."""
    out = {name: obs[name] for name in FRAME_COLUMNS}
    out.update({NEXT + name: nxt[name] for name in FRAME_COLUMNS})
    return out


def next_side(cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The next frame's columns of a transition, under the obs side's names."""
    return {name: cols[NEXT + name] for name in FRAME_COLUMNS}


def frames_to_arrays(
    frames: list[EntityFrame], state_ES: np.ndarray, n_envs: int, n_agents: int, last_EN: np.ndarray | None = None,
    advice_EN: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """E·N entity frames (k = e·N + i), the worlds' (E, S) global state, (E, N) the actions the vessels applied on
    the step before (None: the episode's first frames, `NO_ACTION`) and (E, N) the advising planner's actions on
    the frames (None: no planner ran, `NO_ACTION`) as (E, N, ...) frame columns."""
    out = {}
    for name, col in FRAME.items():
        if col.entity_attr is not None:
            a = np.stack([getattr(f, col.entity_attr) for f in frames]).astype(col.dtype)
            out[name] = a.reshape(n_envs, n_agents, *a.shape[1:])
    out["state"] = state_ES
    out["last"] = first_last(n_envs, n_agents) if last_EN is None else np.asarray(last_EN).astype(FRAME["last"].dtype).reshape(n_envs, n_agents)
    out["advice"] = first_last(n_envs, n_agents) if advice_EN is None else np.asarray(advice_EN).astype(FRAME["advice"].dtype).reshape(n_envs, n_agents)
    return out


def first_last(n_envs: int, n_agents: int) -> np.ndarray:
    """(E, N) `NO_ACTION`: the `last` column of an episode's first frames (no vessel has applied an action yet), the
    `advice` column where no planner advises."""
    return np.full((n_envs, n_agents), NO_ACTION, FRAME["last"].dtype)


def step_columns(
    obs: dict[str, np.ndarray], nxt: dict[str, np.ndarray], actions_EN: np.ndarray, reward_E: np.ndarray,
    done_E: np.ndarray, truncated_E: np.ndarray, demo_E: np.ndarray, proposed_EN: np.ndarray | None = None,
    expert_EN: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """E worlds' 1-step transitions, the input of `NStepAccumulator.push`; `proposed_EN` None: nothing was vetoed;
    `expert_EN` None: no demonstrator labels."""
    step = pair(obs, nxt)
    proposed = actions_EN if proposed_EN is None else proposed_EN
    expert = np.full(np.shape(actions_EN), NO_EXPERT) if expert_EN is None else expert_EN
    given = {"actions": actions_EN, "proposed": proposed, "expert": expert, "reward": reward_E, "done": done_E, "truncated": truncated_E,
             "demo": demo_E}  # fmt: skip
    step.update({name: np.asarray(given[name]).astype(dtype) for name, dtype in STEP_COLUMNS.items()})
    return step


# ---------------------------------------------------------------------- records
def stacked_record(
    obs: dict[str, np.ndarray], nxt: dict[str, np.ndarray], e: int, *, episode: int, step: int, bundle: str,
    feature_spec: str, actions_N: np.ndarray, reward: float, done: bool, truncated: bool,
) -> TransitionRecord:
    """World e's transition from (E, N, ...) frame columns (`frames_to_arrays`)."""
    frames = {col.record: obs[name][e] for name, col in FRAME.items()}
    frames.update({NEXT + name: nxt[name][e] for name in FRAME})
    return TransitionRecord(
        episode=episode, step=step, bundle=bundle, feature_spec=feature_spec, reward=reward, done=done, truncated=truncated,
        actions=np.asarray(actions_N, STEP_COLUMNS["actions"]), **frames,
    )


def record_from_frames(
    frames: list[EntityFrame], next_frames: list[EntityFrame], state_S: np.ndarray, next_state_S: np.ndarray, actions_N: np.ndarray,
    reward: float, done: bool, truncated: bool, episode: int, step: int, bundle: str, last_N: np.ndarray | None = None,
    advice_N: np.ndarray | None = None, next_advice_N: np.ndarray | None = None,
) -> TransitionRecord:
    """A live recorder's transition (`./fleet up --record`): the N vessels' frames of one step and the next; `last_N`
    the actions applied on the step before (None: the episode's first step). The next frames' last actions are `actions_N`.
    `advice_N` / `next_advice_N`: an advising planner's actions on the two sides' frames (None: `NO_ACTION`)."""
    n, state_dtype = len(frames), FRAME["state"].dtype

    def row(a):
        return None if a is None else np.asarray(a)[None]

    obs = frames_to_arrays(frames, np.asarray(state_S, state_dtype)[None], 1, n, row(last_N), row(advice_N))
    nxt = frames_to_arrays(next_frames, np.asarray(next_state_S, state_dtype)[None], 1, n, np.asarray(actions_N)[None], row(next_advice_N))
    return stacked_record(
        obs, nxt, 0, episode=episode, step=step, bundle=bundle, feature_spec=frames[0].feature_spec, actions_N=actions_N,
        reward=reward, done=done, truncated=truncated,
    )


def record_to_step(rec: TransitionRecord) -> dict[str, np.ndarray]:
    """A record as a one-world step for `NStepAccumulator.push` (leading dim 1); `demo` from its policy tag."""
    obs = {name: np.asarray(getattr(rec, FRAME[name].record))[None] for name in FRAME_COLUMNS}
    nxt = {name: np.asarray(getattr(rec, NEXT + name))[None] for name in FRAME_COLUMNS}
    return step_columns(obs, nxt, rec.actions[None], np.array([rec.reward]), np.array([rec.done]), np.array([rec.truncated]),
                        np.array([is_demo_bundle(rec.bundle)]))


@dataclass
class ShardReport:
    """What reading one or more shards or live recordings kept and skipped (counts of records)."""

    records: int = 0
    corrupt: int = 0
    unknown_version: int = 0
    foreign: int = 0
    truncated_files: int = 0
    files: int = 0
    incomplete: int = 0
    """Live-recording steps without every vessel's entity frame (a blind vessel): not a transition."""
    foreign_source: int = 0
    """Live-recording messages refused for their publisher: not the service that owns the key, or not recorded."""
    _warned: set[str] = field(default_factory=set, repr=False)

    @property
    def skipped(self) -> int:
        return self.corrupt + self.unknown_version + self.foreign + self.incomplete + self.foreign_source

    def warn(self, kind: str, text: str) -> None:
        if kind not in self._warned:  # one warning per kind, the counts carry the rest
            self._warned.add(kind)
            log.warning(text)
