"""`./fleet explain RECORDING.mcap --usv I --step K`: why one vessel chose what it chose, as pictures.

A fleet recording (`./fleet up --record`) holds every entity frame vessel I's policy heard
(`usv/I/entities`, from `perception-I`) and every action it sent (`usv/I/action`, from
`policy-I`: bundle, Q-values, flags, shield vetoes). This command re-runs the deployed decision
path — `decide.Decider` over the recorded bundle from the registry (TRG, Graph-Gated
Transformer, Q-head, safety shield) — on the vessel's recorded frames in the order it heard
them, checks that the recomputed action equals the recorded one, and renders each asked-for
decision (docs/explain.md):

    <out>/ep<E>-step<K>-map.png        entity tokens, TRG edges by type with TCPA/DCPA, Self's attention
    <out>/ep<E>-step<K>-attention.png  attention per layer and head, masked to the graph
    <out>/ep<E>-step<K>-q.png          Q-values, vetoed actions hatched, the chosen one marked; shield margins
    <out>/ep<E>-step<K>.json / .npz    the data behind the pictures
    <out>/explain.md                   the table printed at the end

Hidden state is rebuilt, not guessed: the Decider sees every earlier frame of the vessel (a
baseline's belief, the return-to-start fix), a new policy process (a new Zenoh id on the
action channel) starts a fresh Decider, a live swap stages the bundle the actions name, and the
shore's HOLD / RETURN mode is read from the recorded action's flags. Exit 0 when every rendered
decision matches its recording, 3 when one does not (or has no recorded action), 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

_ENTITIES = re.compile(r"^fleet/[^/]+/usv/(\d+)/entities$")
_ACTION = re.compile(r"^fleet/[^/]+/usv/(\d+)/action$")
_TRUTH = re.compile(r"^fleet/[^/]+/sim/truth$")
TOKEN_LETTER = {0: "S", 1: "T", 2: "O", 3: "H"}
"""Token labels by `TokenType`: Self, Teammate, surface Obstacle, submerged Hazard (+ token slot)."""
EDGE_STYLE = {"collision": ("#d62728", "-", 2.6), "proximity": ("#ff7f0e", "--", 1.6), "cooperative": ("#2ca02c", ":", 2.0)}
"""Colour, line style and width of each TRG edge type in the map panel."""


@dataclass(frozen=True)
class ExplainConfig:
    """How much `./fleet explain` renders and how."""

    max_decisions: int = 200
    """A range longer than this is refused: three PNGs per decision, about a second each to render."""
    dpi: int = 110
    """Resolution of the PNGs: a 4×4 grid of heat maps stays legible on a laptop screen."""
    annotate_max_tokens: int = 8
    """Heat-map cells carry their weight as text up to this many valid tokens (more would overlap)."""
    q_atol: float = 1e-5
    """Recomputed and recorded Q-values agree within this (eager PyTorch reproduces them bit for bit; ONNX Runtime within ~1e-6)."""


# ----------------------------------------------------------------------------- the recording


@dataclass
class Decision:
    """One entity frame of the vessel and the action its policy sent for it (None: not in the recording)."""

    episode: int
    frame: Any
    """`EntityFrame` as recorded."""
    action: Any | None
    """`Action` as recorded."""
    policy_zid: str = ""
    """Zenoh id of the policy process that sent `action` (a new id = a restarted process)."""


@dataclass
class VesselLog:
    """Everything the recording says about one vessel's decisions, in the order its policy heard the frames."""

    usv: int
    decisions: list[Decision]
    scenario: str | None
    """Scenario name the sim ran (its `Truth`), None when the recording has no truth from the sim."""
    n_usv: int | None
    """Fleet size (vessels in the sim's `Truth`)."""
    grid_shape: tuple[int, int] | None
    """(rows, cols) of the sim's coverage grid: the harbour's size in cells."""
    ignored: dict[str, int] = field(default_factory=dict)
    """Messages not used, by reason (foreign publisher, duplicate, undecodable)."""
    truncated: str | None = None
    """Why reading stopped early (a recorder killed before it closed the file), None when it read to the end."""


def read_vessel(path: str | Path, usv: int) -> VesselLog:
    """Vessel `usv`'s entity frames and actions from a fleet recording; raises ValueError when it has none.

    Only frames published by `perception-<usv>` and actions by `policy-<usv>` count (channel
    metadata `source`); episodes are told apart by the step counter starting again.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    from protocol import ProtocolError, from_json
    from protocol.messages import Action, EntityFrame, Truth
    from services.sim.recording import SIM_SOURCE, SOURCE_KEY, ZID_KEY

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"recording {path} does not exist; make one with ./fleet up --record FILE.mcap")
    channels: dict[int, Any] = {}
    frames: list[tuple[int, Any]] = []  # (episode, frame) in arrival order
    actions: dict[tuple[int, int], tuple[Any, str]] = {}
    last_seq = {"frame": -1, "action": -1}
    episode = {"frame": 0, "action": 0}
    seen: set[tuple[int, int]] = set()
    ignored: dict[str, int] = {}
    truth, truncated = None, None
    topics: set[str] = set()

    def skip(reason: str) -> None:
        ignored[reason] = ignored.get(reason, 0) + 1

    def next_episode(kind: str, seq: int) -> int:
        if seq < last_seq[kind]:
            episode[kind] += 1
        last_seq[kind] = seq
        return episode[kind]

    with path.open("rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec
                    continue
                if not isinstance(rec, Message) or (ch := channels.get(rec.channel_id)) is None or ch.message_encoding != "json":
                    continue
                topics.add(ch.topic)
                if truth is None and _TRUTH.match(ch.topic) and (ch.metadata or {}).get(SOURCE_KEY) == SIM_SOURCE:
                    try:
                        truth = from_json(Truth, json.loads(rec.data))
                    except (ProtocolError, ValueError, KeyError):
                        skip("undecodable sim truth")
                    continue
                m_ent, m_act = _ENTITIES.match(ch.topic), _ACTION.match(ch.topic)
                if not ((m_ent and int(m_ent.group(1)) == usv) or (m_act and int(m_act.group(1)) == usv)):
                    continue
                meta = ch.metadata or {}
                want = f"perception-{usv}" if m_ent else f"policy-{usv}"
                if meta.get(SOURCE_KEY) != want:
                    skip(f"published by {meta.get(SOURCE_KEY, 'an unnamed publisher')!r}, not {want!r}")
                    continue
                try:
                    msg = from_json(EntityFrame if m_ent else Action, json.loads(rec.data))
                except (ProtocolError, ValueError, KeyError) as exc:
                    skip(f"undecodable ({type(exc).__name__})")
                    continue
                if m_ent:
                    ep = next_episode("frame", int(msg.seq))
                    if (ep, int(msg.seq)) in seen:
                        skip("duplicate entity frame")
                        continue
                    seen.add((ep, int(msg.seq)))
                    frames.append((ep, msg))
                else:
                    ep = next_episode("action", int(msg.seq))
                    if (ep, int(msg.seq)) in actions:
                        skip("duplicate action")
                        continue
                    actions[(ep, int(msg.seq))] = (msg, str(meta.get(ZID_KEY, "")))
        except (McapError, EOFError, ValueError, OSError) as exc:
            truncated = f"{type(exc).__name__}: {exc}"
    if not frames:
        vessels = sorted({int(m.group(1)) for t in topics if (m := _ENTITIES.match(t))})
        raise ValueError(
            f"{path} holds no entity frames of usv {usv} from perception-{usv}"
            + (f"; vessels with frames: {vessels}" if vessels else "; is it a fleet recording (./fleet up --record)?")
            + (f" (reading stopped early: {truncated})" if truncated else "")
        )
    decisions = []
    for ep, fr in frames:
        act, zid = actions.get((ep, int(fr.seq)), (None, ""))
        decisions.append(Decision(ep, fr, act, zid))
    if truth is None:
        return VesselLog(usv, decisions, None, None, None, ignored, truncated)
    return VesselLog(usv, decisions, truth.scenario, len(truth.usv), tuple(truth.coverage.shape), ignored, truncated)


# ----------------------------------------------------------------------------- re-running the decision path


class _Capture:
    """Wraps a Decider's policy and keeps what it scored last: the ranking the shield saw (Q-values or planner scores)."""

    def __init__(self, policy) -> None:
        self.inner = policy
        self.name = policy.name
        self.feature_spec = policy.feature_spec
        self.feature_width = getattr(policy, "feature_width", None)
        self.scores: np.ndarray | None = None
        self.advisor = getattr(policy, "advisor", None)
        self.last: np.ndarray | None = None
        """The vessel's last applied action the Decider fed with the frame (an agent with `AgentConfig.last_action` reads it)."""
        self.advice: np.ndarray | None = None
        """The advising planner's action the Decider fed with the frame (`AgentConfig.advice`)."""

    def evaluate(self, frames, batch):
        self.last = None if "last" not in batch else np.asarray(batch["last"]).copy()
        self.advice = None if "advice" not in batch else np.asarray(batch["advice"]).copy()
        s, q = self.inner.evaluate(frames, batch)
        self.scores = np.asarray(s, np.float32)[0].copy()  # the Decider evaluates one frame at a time here
        return s, q


@dataclass
class Explanation:
    """One decision taken apart: what the vessel saw, the graph, the attention, the scores, the shield, the action."""

    decision: Decision
    recomputed: Any
    """The `Action` the Decider gives now."""
    policy_name: str
    variant: str
    """Agent variant (`ggt`, `transformer`, `mlp`, ...) or `baseline`."""
    scores: np.ndarray | None
    """(9,) what the shield ranked: Q-values or planner scores; None when the policy did not run."""
    score_kind: str
    """`q`, `planner`, `return` (steering home on a shore command) or `none` (failsafe / shore hold)."""
    edges: dict[str, np.ndarray]
    """(T, T) bool per edge type (`collision`, `proximity`, `cooperative`) and `adjacency` (their union + self-loops)."""
    trg_used: bool
    """Whether the policy's attention is gated by this graph (only `ggt` and its modality ablations)."""
    tcpa_TT: np.ndarray
    dcpa_TT: np.ndarray
    """Surface-to-surface distance of closest approach, metres (row i looks at column j)."""
    gap_TT: np.ndarray
    """Surface-to-surface distance now, metres."""
    attention_LHTT: np.ndarray | None
    """Attention weights per layer and head; None when the policy has no attention or did not run."""
    allowed_TT: np.ndarray | None
    """Pairs the agent's attention mask let through (0 in the additive mask)."""
    attention_note: str
    q_attention_diff: float | None
    """Max |Q| difference between the attention pass and the deployed forward pass."""
    contact_margin_A: np.ndarray
    quay_margin_A: np.ndarray
    shield_cfg: Any
    failsafe: str | None
    mismatches: list[str]

    @property
    def frame(self):
        return self.decision.frame

    @property
    def matched(self) -> bool:
        return not self.mismatches


def scenario_for(log: VesselLog, name: str | None, overrides: dict[str, str]):
    """The scenario the vessel ran in: `name` (default: the one the recording names, else complex) + `overrides`,
    with the recording's fleet size; ValueError when the recording's harbour is not that scenario's."""
    from dataclasses import replace

    from services.sim.config import SCENARIOS, make_config

    name = name or (log.scenario if log.scenario in SCENARIOS else "complex")
    cfg = make_config(name, **overrides)
    if log.n_usv is not None and "n_usv" not in overrides and cfg.n_usv != log.n_usv:
        cfg = replace(cfg, n_usv=log.n_usv)
    if log.grid_shape is not None and tuple(log.grid_shape) != tuple(cfg.grid_shape):
        rows, cols = log.grid_shape
        raise ValueError(
            f"the recording's harbour is {cols * cfg.cell_m:.0f} m × {rows * cfg.cell_m:.0f} m ({rows}×{cols} cells, scenario "
            f"{log.scenario!r}), scenario {name!r} here has {cfg.map_w:.0f} m × {cfg.map_h:.0f} m: pass the scenario the fleet ran "
            "(--scenario, --set map_w=... map_h=...)"
        )
    return cfg


def explain_vessel(log: VesselLog, wanted: Sequence[tuple[int, int]], scenario, models: Path | None = None) -> list[Explanation]:
    """Replay the vessel's frames through the deployed Decider up to the last wanted (episode, step); explain the wanted ones.

    Raises `BundleError` when a bundle the recording names cannot be loaded from the registry.
    """
    import torch

    from protocol.messages import ActionFlag, Command
    from services.policy.bundle import DEFAULT_ROOT, BundleError, Registry
    from services.policy.decide import BaselinePolicy, Decider, DeciderConfig, LearnedPolicy
    from services.policy.shield import ShieldConfig

    registry = Registry(models or DEFAULT_ROOT)
    cfg = DeciderConfig(shield=ShieldConfig.from_scenario(scenario))
    want = set(wanted)
    last = max((i for i, d in enumerate(log.decisions) if (d.episode, int(d.frame.seq)) in want), default=-1)
    loaded: dict[str, Any] = {}

    def policy_for(name: str):
        """As the policy process loads it: a planner starts afresh at every load, a learned bundle has no state to keep."""
        if name.startswith("baseline:"):
            from services.policy import baselines

            planner = name.removeprefix("baseline:")
            try:
                return BaselinePolicy(planner, baselines.make_policy(planner, scenario))
            except ValueError as exc:
                raise BundleError(f"the recording's policy {name!r}: {exc}") from exc
        if name not in loaded:
            try:
                loaded[name] = LearnedPolicy(registry.load(name), scenario)
            except BundleError as exc:
                raise BundleError(
                    f"the recording's vessel ran {name!r}, which cannot be loaded from {registry.root} ({exc}); "
                    "point --models at the registry the fleet used"
                ) from exc
        return loaded[name]

    first = next((d.action.bundle for d in log.decisions if d.action is not None), None)
    if first is None:
        raise ValueError(f"the recording has no action of usv {log.usv} from policy-{log.usv}: which bundle it ran is unknown")
    torch.set_num_threads(1)
    capture = _Capture(policy_for(first))
    decider = Decider(capture, cfg)
    zid = None
    out: list[Explanation] = []
    for d in log.decisions[: last + 1]:
        a = d.action
        if a is not None:
            if zid is not None and d.policy_zid and d.policy_zid != zid:  # the policy process restarted: its state is gone
                capture = _Capture(policy_for(a.bundle))
                decider = Decider(capture, cfg)
            zid = d.policy_zid or zid
            if a.bundle != decider.policy.name:
                decider.stage(_Capture(policy_for(a.bundle)))  # a live swap: the recorded bundle takes over here
            if a.flags & ActionFlag.HOLD_COMMANDED:
                decider.command(Command.HOLD, log.usv)
            elif a.flags & ActionFlag.RETURNING:
                decider.command(Command.RETURN_TO_START, log.usv)
            elif not a.flags & ActionFlag.FAILSAFE:
                decider.command(Command.RESUME, log.usv)
        active = decider.pending or decider.policy
        active.scores, active.last, active.advice = None, None, None
        recomputed = decider.decide(d.frame)
        if (d.episode, int(d.frame.seq)) in want:
            out.append(_explain_one(d, recomputed, decider.policy, cfg))
    return out


def _explain_one(d: Decision, recomputed, capture: _Capture, cfg) -> Explanation:
    import torch

    from protocol.actions import ACTION_NAMES
    from protocol.messages import ActionFlag
    from services.policy.decide import LearnedPolicy, failsafe_reason
    from services.policy.model import frames_to_batch
    from services.policy.shield import quay_margins, shield_margins
    from services.policy.trg import COL, TRGConfig, build_trg, cpa, ground_velocity

    frame, policy = d.frame, capture.inner
    batch = frames_to_batch([frame], capture.last, capture.advice)
    learned = isinstance(policy, LearnedPolicy)
    agent = policy.bundle.agent if learned else None
    variant = getattr(agent, "variant", "baseline")
    trg_cfg = agent.cfg.trg if agent is not None else TRGConfig()
    kin, valid = batch["kinematics"], batch["mask"]
    g = build_trg(kin, valid, batch.get("crop"), trg_cfg)
    edges = {k: getattr(g, k)[0].numpy() for k in ("collision", "proximity", "cooperative", "adjacency")}
    pos, vel, rad = kin[0, :, 0:2], ground_velocity(kin)[0], kin[0, :, COL["radius"]]
    rel_pos, rel_vel = pos[None] - pos[:, None], vel[None] - vel[:, None]  # (T, T, 2): row i looks at column j
    tcpa, dcpa, _ = cpa(rel_pos, rel_vel, trg_cfg.min_rel_speed_m_s)
    radii = (rad[None] + rad[:, None]).numpy()
    gap = torch.linalg.vector_norm(rel_pos, dim=-1).numpy() - radii

    fs = failsafe_reason(frame, policy.feature_spec, getattr(policy, "feature_width", None), policy.modalities)
    flags = int(recomputed.flags)
    if flags & ActionFlag.FAILSAFE or flags & ActionFlag.HOLD_COMMANDED:
        scores, kind = None, "none"
    elif flags & ActionFlag.RETURNING:
        scores, kind = None, "return"  # the Decider ranks headings by the bearing home; the policy did not run
    else:
        scores, kind = capture.scores, ("q" if learned else "planner")

    attention, allowed, note, qdiff = None, None, "", None
    if not learned:
        note = f"not applicable: {policy.name} is a classical planner (no attention); the graph is drawn for reference"
    elif not hasattr(agent, "forward_with_attention"):
        note = f"not applicable: variant {variant!r} has no attention"
    elif kind != "q":
        note = "not computed: the policy did not run for this frame (" + (fs or _flag_names(flags)) + ")"
    else:
        with torch.inference_mode():
            q_att, weights = agent.forward_with_attention(batch)
            allowed = torch.isfinite(agent.mask(batch))[0].numpy()
        attention = torch.stack(weights, 1)[0].numpy()  # (L, H, T, T)
        qdiff = float(np.abs(q_att[0].numpy() - np.asarray(recomputed.q_values)).max())
        note = "masked to the TRG" if agent.gated else "padding mask only (variant 'transformer': not gated by the TRG)"

    own_xy = np.asarray(frame.nav[:2], np.float64)[None]
    contact = shield_margins(kin, valid, cfg.shield)[0]
    quay = quay_margins(kin, own_xy, cfg.shield)[0] if np.isfinite(own_xy).all() else np.full(len(ACTION_NAMES), np.inf)
    return Explanation(
        decision=d, recomputed=recomputed, policy_name=policy.name, variant=variant, scores=scores, score_kind=kind,
        edges=edges, trg_used=bool(learned and getattr(agent, "gated", False)), tcpa_TT=tcpa.numpy(), dcpa_TT=dcpa.numpy() - radii,
        gap_TT=gap, attention_LHTT=attention, allowed_TT=allowed, attention_note=note, q_attention_diff=qdiff,
        contact_margin_A=contact, quay_margin_A=quay, shield_cfg=cfg.shield, failsafe=fs,
        mismatches=_compare(d.action, recomputed),
    )


def _compare(recorded, recomputed, atol: float = ExplainConfig.q_atol) -> list[str]:
    """What differs between the recorded and the recomputed Action (empty: they match)."""
    from protocol.actions import ACTION_NAMES

    if recorded is None:
        return ["no recorded action for this frame (the policy's reply is not in the recording): nothing to check against"]
    out = []
    if recorded.bundle != recomputed.bundle:
        out.append(f"bundle: recorded {recorded.bundle}, recomputed with {recomputed.bundle}")
    if recorded.action != recomputed.action:
        out.append(f"action: recorded {recorded.action} ({ACTION_NAMES[recorded.action]}), recomputed {recomputed.action} ({ACTION_NAMES[recomputed.action]})")
    if recorded.flags != recomputed.flags:
        out.append(f"flags: recorded {_flag_names(recorded.flags)}, recomputed {_flag_names(recomputed.flags)}")
    if recorded.vetoed != recomputed.vetoed:
        out.append(f"vetoed: recorded {_action_set(recorded.vetoed)}, recomputed {_action_set(recomputed.vetoed)}")
    rq, cq = np.asarray(recorded.q_values), np.asarray(recomputed.q_values)
    if rq.shape != cq.shape or (rq.size and not np.allclose(rq, cq, atol=atol, rtol=0)):
        diff = float(np.abs(rq - cq).max()) if rq.shape == cq.shape else float("nan")
        out.append(f"Q-values differ (max |diff| {diff:.3g}; shapes {rq.shape} / {cq.shape})")
    return out


def _flag_names(flags: int) -> str:
    from protocol.messages import ActionFlag

    names = [f.name for f in ActionFlag if flags & f]
    return "|".join(names) if names else "none"


def _action_set(bits: int) -> str:
    from protocol.actions import ACTION_NAMES

    names = [n for k, n in enumerate(ACTION_NAMES) if bits >> k & 1]
    return "{" + ", ".join(names) + "}"


# ----------------------------------------------------------------------------- the data behind the pictures


def token_labels(frame) -> list[str]:
    """`S0`, `T1`, `O4`, `H7`: type letter + token slot (`TOKEN_LETTER`)."""
    return [f"{TOKEN_LETTER.get(int(t), '?')}{k}" for k, t in enumerate(np.asarray(frame.types))]


def to_record(e: Explanation, recording: Path) -> dict:
    """The JSON written next to the pictures (inf and NaN as null)."""
    from protocol.actions import ACTION_NAMES

    f, rec, a = e.frame, e.recomputed, e.decision.action
    labels = token_labels(f)
    valid = np.flatnonzero(np.asarray(f.mask))
    kin = np.asarray(f.kinematics, np.float64)
    own_v = kin[0, 2:4]
    tokens = [
        {
            "token": int(k), "label": labels[k], "type": int(f.types[k]), "x_m": kin[k, 0], "y_m": kin[k, 1],
            "ground_vx_m_s": kin[k, 2] + (own_v[0] if k else 0.0), "ground_vy_m_s": kin[k, 3] + (own_v[1] if k else 0.0),
            "radius_m": kin[k, 4], "confidence": kin[k, 6], "range_m": math.hypot(kin[k, 0], kin[k, 1]),
        }
        for k in valid
    ]
    edges = []
    for i in valid:
        for j in valid:
            if j <= i:
                continue
            types = [t for t in ("collision", "proximity", "cooperative") if e.edges[t][i, j]]
            if types:
                edges.append({
                    "i": int(i), "j": int(j), "labels": [labels[i], labels[j]], "types": types,
                    "tcpa_s": e.tcpa_TT[i, j], "dcpa_m": e.dcpa_TT[i, j], "gap_m": e.gap_TT[i, j],
                })  # fmt: skip
    self_att = None
    if e.attention_LHTT is not None:
        self_att = {labels[k]: float(e.attention_LHTT[-1, :, 0, k].mean()) for k in valid}
    return _finite({
        "recording": str(recording), "usv": int(f.usv), "episode": e.decision.episode, "step": int(f.seq), "stamp_s": float(f.stamp_s),
        "bundle": e.policy_name, "variant": e.variant, "feature_spec": f.feature_spec, "frame_flags": int(f.flags),
        "tokens": tokens, "edges": edges, "trg_gates_attention": e.trg_used,
        "attention": {
            "applicable": e.attention_LHTT is not None, "note": e.attention_note,
            "layers": None if e.attention_LHTT is None else int(e.attention_LHTT.shape[0]),
            "heads": None if e.attention_LHTT is None else int(e.attention_LHTT.shape[1]),
            "self_last_layer_mean_of_heads": self_att, "q_diff_vs_deployed": e.q_attention_diff,
        },
        "score_kind": e.score_kind, "scores": None if e.scores is None else [float(x) for x in e.scores],
        "q_values": [float(x) for x in np.asarray(rec.q_values)],
        "greedy": None if e.scores is None else ACTION_NAMES[int(np.argmax(e.scores))],
        "shield": {
            "vetoed": [ACTION_NAMES[k] for k in range(len(ACTION_NAMES)) if rec.vetoed >> k & 1],
            "contact_margin_m": [float(x) for x in e.contact_margin_A], "quay_margin_m": [float(x) for x in e.quay_margin_A],
            "safety_distance_m": e.shield_cfg.safety_distance_m, "quay_clearance_m": e.shield_cfg.quay_clearance_m,
        },
        "flags": _flag_names(rec.flags), "failsafe": e.failsafe,
        "chosen": {"recomputed": ACTION_NAMES[rec.action], "recorded": None if a is None else ACTION_NAMES[a.action]},
        "match": e.matched, "mismatches": e.mismatches,
    })


def _finite(x):
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def save_arrays(e: Explanation, path: Path) -> None:
    """The arrays behind the pictures: attention (L, H, T, T), the mask it used, each edge set, TCPA/DCPA, scores."""
    T = len(e.frame.mask)
    arrays = {
        "valid_T": np.asarray(e.frame.mask, bool),
        "attention_LHTT": e.attention_LHTT if e.attention_LHTT is not None else np.zeros((0, 0, T, T), np.float32),
        "allowed_TT": e.allowed_TT if e.allowed_TT is not None else np.zeros((T, T), bool),
        "tcpa_s_TT": e.tcpa_TT, "dcpa_m_TT": e.dcpa_TT, "gap_m_TT": e.gap_TT,
        "scores_A": e.scores if e.scores is not None else np.zeros(0, np.float32),
        "q_values_A": np.asarray(e.recomputed.q_values, np.float32),
        "contact_margin_m_A": e.contact_margin_A, "quay_margin_m_A": e.quay_margin_A,
        **{f"{k}_TT": v for k, v in e.edges.items()},
    }
    np.savez_compressed(path, **arrays)


# ----------------------------------------------------------------------------- pictures


def render(e: Explanation, stem: Path, cfg: ExplainConfig = ExplainConfig()) -> list[Path]:
    """The three PNGs of one decision (`<stem>-map.png`, `-attention.png`, `-q.png`)."""
    paths = [stem.with_name(stem.name + s) for s in ("-map.png", "-attention.png", "-q.png")]
    for draw, p in zip((_draw_map, _draw_attention, _draw_q), paths):
        fig = draw(e, cfg)
        fig.savefig(p, dpi=cfg.dpi)
    return paths


def _title(e: Explanation) -> str:
    from protocol.actions import ACTION_NAMES

    f, rec = e.frame, e.recomputed
    check = "matches the recording" if e.matched else "MISMATCH with the recording"
    return f"usv {f.usv} · episode {e.decision.episode} · step {f.seq} (t = {f.stamp_s:.0f} s) · {e.policy_name} · chose {ACTION_NAMES[rec.action]} · {check}"


def _draw_map(e: Explanation, cfg: ExplainConfig):
    from matplotlib.colors import ListedColormap
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    from protocol.actions import ACTION_DIRS, ACTION_NAMES
    from protocol.coverage import CELL_M
    from protocol.messages import ENTITY_RANGE_M

    f = e.frame
    kin = np.asarray(f.kinematics, np.float64)
    valid = np.flatnonzero(np.asarray(f.mask))
    labels = token_labels(f)
    gv = kin[:, 2:4].copy()
    gv[1:] += kin[0, 2:4]
    crop = np.asarray(f.coverage_crop, np.float64)
    fig = Figure(figsize=(15, 7.4), layout="constrained")
    axes = fig.subplots(1, 2)
    colours = {0: "#1f77b4", 1: "#17becf", 2: "#8c564b", 3: "#9467bd"}
    for ax in axes:
        if crop.size:
            c, cell = crop.shape[0], CELL_M
            lo, hi = (-(c // 2) - 0.5) * cell, (c - c // 2 - 0.5) * cell
            img = np.where(crop < 0, 0, np.where(crop > 0, 2, 1))
            ax.imshow(img, origin="lower", extent=(lo, hi, lo, hi), cmap=ListedColormap(["#bdbdbd", "#ffffff", "#d9f0d3"]), vmin=0, vmax=2, zorder=0)
        ax.add_patch(Circle((0, 0), ENTITY_RANGE_M, fill=False, ls=":", color="0.5", zorder=1))
        for k in valid:
            t = int(f.types[k])
            ax.add_patch(Circle(kin[k, :2], max(kin[k, 4], 0.8), color=colours.get(t, "k"), alpha=0.55 if t == 3 else 0.85,
                                ls="--" if t == 3 else "-", zorder=4))  # fmt: skip
            ax.annotate(labels[k], kin[k, :2], xytext=(5, 5), textcoords="offset points", fontsize=9, weight="bold", zorder=6)
            if np.hypot(*gv[k]) > 0.05:
                ax.arrow(kin[k, 0], kin[k, 1], 3 * gv[k, 0], 3 * gv[k, 1], width=0.25, color=colours.get(t, "k"), zorder=5, length_includes_head=True)
        chosen = int(e.recomputed.action)
        if chosen:
            ax.arrow(0, 0, 10 * ACTION_DIRS[chosen, 0], 10 * ACTION_DIRS[chosen, 1], width=0.6, color="k", zorder=7, length_includes_head=True)
        ax.set_xlim(-42.5, 42.5)
        ax.set_ylim(-42.5, 42.5)
        ax.set_aspect("equal")
        ax.set_xlabel("east of Self, m")
        ax.set_ylabel("north of Self, m")
    ax = axes[0]
    handles = []
    for kind, (colour, ls, lw) in EDGE_STYLE.items():
        m = e.edges[kind]
        shift = {"collision": 0.0, "proximity": 0.7, "cooperative": -0.7}[kind]
        for i in valid:
            for j in valid:
                if j <= i or not m[i, j]:
                    continue
                p, q = kin[i, :2], kin[j, :2]
                n = np.array([-(q - p)[1], (q - p)[0]]) / max(np.hypot(*(q - p)), 1e-6) * shift
                ax.plot([p[0] + n[0], q[0] + n[0]], [p[1] + n[1], q[1] + n[1]], color=colour, ls=ls, lw=lw, zorder=3)
                if kind == "collision":
                    mid = (p + q) / 2 + n
                    ax.annotate(f"TCPA {e.tcpa_TT[i, j]:.0f} s\nDCPA {e.dcpa_TT[i, j]:+.1f} m", mid, fontsize=7, color=colour, zorder=8,
                                bbox={"boxstyle": "round,pad=0.15", "fc": "white", "alpha": 0.8, "lw": 0})  # fmt: skip
        count = _edge_count(m, valid)
        handles.append(Line2D([], [], color=colour, ls=ls, lw=lw, label=f"{kind} ({count})" + (", DCPA surface to surface" if kind == "collision" else "")))
    handles.append(Line2D([], [], color="k", lw=3, label=f"chosen: {ACTION_NAMES[int(e.recomputed.action)]}"))
    ax.legend(handles=handles, loc="lower left", fontsize=8, framealpha=0.9)
    used = "gates this policy's attention" if e.trg_used else "not used by this policy: drawn for reference"
    ax.set_title(f"Tactical Relational Graph ({used})", fontsize=10)
    ax = axes[1]
    if e.attention_LHTT is not None:
        w = e.attention_LHTT[-1, :, 0].mean(0)  # Self's row, last layer, mean over heads
        for k in valid:
            if k == 0 or w[k] <= 0:
                continue
            ax.annotate("", kin[k, :2], (0, 0), zorder=3,
                        arrowprops={"arrowstyle": "-|>", "color": "#d62728", "lw": 0.5 + 12 * w[k], "alpha": 0.8})  # fmt: skip
            ax.annotate(f"{w[k]:.2f}", (kin[k, :2] * 0.55), fontsize=8, color="#d62728", zorder=8)
        ax.set_title(f"Self's attention, last layer, mean of {e.attention_LHTT.shape[1]} heads (self-loop {w[0]:.2f})", fontsize=10)
    else:
        ax.set_title("attention " + e.attention_note, fontsize=10, wrap=True)
    fig.suptitle(_title(e), fontsize=11)
    return fig


def _draw_attention(e: Explanation, cfg: ExplainConfig):
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    fig_note = _title(e)
    if e.attention_LHTT is None:
        fig = Figure(figsize=(8, 2.2), layout="constrained")
        ax = fig.subplots()
        ax.axis("off")
        ax.text(0.5, 0.5, "attention " + e.attention_note, ha="center", va="center", fontsize=11, wrap=True)
        fig.suptitle(fig_note, fontsize=9)
        return fig
    valid = np.flatnonzero(np.asarray(e.frame.mask))
    labels = [token_labels(e.frame)[k] for k in valid]
    L, H = e.attention_LHTT.shape[:2]
    n = len(valid)
    side = max(2.4, 0.32 * n + 1.0)
    fig = Figure(figsize=(side * H + 1.2, side * L + 0.8), layout="constrained")
    axes = np.atleast_2d(fig.subplots(L, H, squeeze=False))
    cmap = colormaps["viridis"].with_extremes(bad="#e0e0e0")
    allowed = e.allowed_TT[np.ix_(valid, valid)]
    im = None
    for li in range(L):
        for h in range(H):
            ax = axes[li, h]
            w = e.attention_LHTT[li, h][np.ix_(valid, valid)]
            shown = np.where(allowed, w, np.nan)
            im = ax.imshow(shown, cmap=cmap, vmin=0.0, vmax=1.0)
            ax.set_xticks(range(n), labels, fontsize=7, rotation=90)
            ax.set_yticks(range(n), labels, fontsize=7)
            if n <= cfg.annotate_max_tokens:
                for r in range(n):
                    for c in range(n):
                        if allowed[r, c]:
                            ax.text(c, r, f"{w[r, c]:.2f}", ha="center", va="center", fontsize=6, color="w" if w[r, c] < 0.6 else "k")
            ax.set_title(f"layer {li + 1} · head {h + 1}", fontsize=8)
    fig.colorbar(im, ax=axes, shrink=0.6, label="attention weight (row attends to column; grey: masked, weight 0)")
    fig.suptitle(f"{fig_note}\nattention {e.attention_note}", fontsize=9)
    return fig


def _draw_q(e: Explanation, cfg: ExplainConfig):
    from matplotlib.figure import Figure

    from protocol.actions import ACTION_NAMES

    rec = e.recomputed
    A = len(ACTION_NAMES)
    x = np.arange(A)
    fig = Figure(figsize=(11, 6.6), layout="constrained")
    ax, ax2 = fig.subplots(2, 1, height_ratios=(3, 2), sharex=True)
    vetoed = np.array([bool(rec.vetoed >> k & 1) for k in range(A)])
    chosen = int(rec.action)
    recorded = e.decision.action
    if e.scores is not None:
        s = np.asarray(e.scores, np.float64)
        greedy = int(np.argmax(s))
        bars = ax.bar(x, s, color=["#f4cccc" if v else "#9ecae1" for v in vetoed], edgecolor=["#c00000" if v else "#3182bd" for v in vetoed])
        for k, b in enumerate(bars):
            if vetoed[k]:
                b.set_hatch("///")
            if k == chosen:
                b.set_edgecolor("k")
                b.set_linewidth(3)
        top = s.max() + 0.08 * (np.ptp(s) + 1e-6)
        ax.annotate("chosen", (chosen, s[chosen]), xytext=(chosen, top), ha="center", fontsize=9, weight="bold",
                    arrowprops={"arrowstyle": "->"})  # fmt: skip
        if greedy != chosen:
            ax.annotate("greedy (vetoed)", (greedy, s[greedy]), xytext=(greedy, top), ha="center", fontsize=9, color="#c00000",
                        arrowprops={"arrowstyle": "->", "color": "#c00000"})  # fmt: skip
        ax.set_ylim(min(s.min(), 0) - 0.1 * (np.ptp(s) + 1e-6), top + 0.2 * (np.ptp(s) + 1e-6))
        ylabel = {"q": "Q-value", "planner": "planner score (not a Q-value)"}[e.score_kind]
        ax.set_ylabel(ylabel)
    else:
        why = "returning to start on a shore command: headings ranked by the bearing home" if e.score_kind == "return" else (
            f"nothing was scored: {e.failsafe or _flag_names(rec.flags)} (the vessel holds)")
        ax.text(0.5, 0.5, why, ha="center", va="center", transform=ax.transAxes)
    rec_txt = "no recorded action" if recorded is None else f"recorded {ACTION_NAMES[recorded.action]}"
    ax.set_title(f"chose {ACTION_NAMES[chosen]} ({rec_txt}); flags {_flag_names(rec.flags)}; hatched: vetoed by the shield", fontsize=10)
    cap = 3 * max(e.shield_cfg.safety_distance_m, e.shield_cfg.quay_clearance_m)
    for off, m, lim, lab, col in ((-0.2, e.contact_margin_A, e.shield_cfg.safety_distance_m, "contact", "#6a51a3"),
                                  (0.2, e.quay_margin_A, e.shield_cfg.quay_clearance_m, "quay", "#637939")):  # fmt: skip
        m = np.asarray(m, np.float64)
        shown = np.where(np.isfinite(m), np.minimum(m, cap), cap)
        ax2.bar(x + off, shown, width=0.38, color=col, alpha=0.75, label=f"{lab} margin (clear beyond {cap:.0f} m)")
        ax2.hlines(lim, x.min() - 0.5, x.max() + 0.5, colors=col, linestyles="--", lw=1)
    ax2.set_ylabel("predicted margin, m")
    ax2.legend(fontsize=8, ncols=2, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    ax2.set_xticks(x, ACTION_NAMES)
    fig.suptitle(_title(e), fontsize=10)
    return fig


# ----------------------------------------------------------------------------- table


def summary_rows(explanations: Sequence[Explanation]) -> list[dict]:
    from protocol.actions import ACTION_NAMES

    rows = []
    for e in explanations:
        f, rec, a = e.frame, e.recomputed, e.decision.action
        valid = np.asarray(f.mask)
        counts = "/".join(str(_edge_count(e.edges[k], valid)) for k in ("collision", "proximity", "cooperative"))
        focus = "n/a"
        if e.attention_LHTT is not None:
            w = e.attention_LHTT[-1, :, 0].mean(0)
            w[~valid] = -1
            order = [k for k in np.argsort(-w) if k != 0][:2]
            focus = ", ".join(f"{token_labels(f)[k]} {w[k]:.2f}" for k in order if w[k] > 0) or "self only"
        rows.append({
            "ep": e.decision.episode, "step": int(f.seq), "bundle": e.policy_name,
            "tokens": int(valid.sum()), "edges r/p/i": counts,
            "greedy": "-" if e.scores is None else ACTION_NAMES[int(np.argmax(e.scores))],
            "vetoed": _action_set(rec.vetoed), "chosen": ACTION_NAMES[rec.action],
            "recorded": "-" if a is None else ACTION_NAMES[a.action], "match": "yes" if e.matched else "NO",
            "flags": _flag_names(rec.flags), "Self attends to": focus,
        })  # fmt: skip
    return rows


def _edge_count(edges_TT: np.ndarray, valid_T: np.ndarray) -> int:
    """Edges between distinct valid tokens (each pair once; proximity holds on the diagonal too)."""
    m = edges_TT & ~np.eye(len(edges_TT), dtype=bool)
    return int(m[np.ix_(valid_T, valid_T)].sum() // 2)


def markdown_table(rows: list[dict]) -> str:
    if not rows:
        return ""
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def text_table(rows: list[dict]) -> str:
    keys = list(rows[0])
    width = {k: max(len(k), *(len(str(r[k])) for r in rows)) for k in keys}
    lines = ["  ".join(k.ljust(width[k]) for k in keys)]
    lines += ["  ".join(str(r[k]).ljust(width[k]) for k in keys) for r in rows]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command line


def parse_steps(step: int | None, steps: str | None) -> tuple[int, int]:
    """(first, last) decision step, inclusive, from `--step K` or `--steps K1-K2`; ValueError on anything else."""
    if step is not None:
        if step < 0:
            raise ValueError(f"--step {step}: a step is a decision index >= 0")
        return step, step
    m = re.fullmatch(r"\s*(\d+)\s*-\s*(\d+)\s*", steps or "")
    if m is None:
        raise ValueError(f"--steps {steps!r}: write a range of decision steps as K1-K2, e.g. --steps 10-20")
    lo, hi = int(m.group(1)), int(m.group(2))
    if hi < lo:
        raise ValueError(f"--steps {steps}: the range ends before it starts")
    return lo, hi


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.sim.config import add_scenario_arguments

    p.add_argument("recording", type=Path, help="fleet recording (./fleet up --record FILE.mcap)")
    p.add_argument("--usv", type=int, required=True, help="vessel index")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--step", type=int, default=None, help="decision step within the episode")
    which.add_argument("--steps", default=None, metavar="K1-K2", help="a range of decision steps, inclusive")
    p.add_argument("--episode", type=int, default=0, help="episode of the recording (0 = the first one recorded)")
    p.add_argument("--out", type=Path, default=None, help="folder for the PNGs, JSON/NPZ and explain.md (default: runs/explain/<recording>-usv<I>)")
    p.add_argument("--models", type=Path, default=None, help="bundle registry the fleet ran from (default: the repository's models/)")
    add_scenario_arguments(p, "scenario the fleet ran (its speeds and harbour are the shield's; default: the one the recording names)", default=None)


def run(args: argparse.Namespace, cfg: ExplainConfig = ExplainConfig()) -> int:
    from services.policy.bundle import BundleError
    from services.sim.config import parse_overrides

    try:
        lo, hi = parse_steps(args.step, args.steps)
        if hi - lo + 1 > cfg.max_decisions:
            raise ValueError(f"--steps {lo}-{hi} asks for {hi - lo + 1} decisions; explain at most {cfg.max_decisions} at a time")
        log = read_vessel(args.recording, args.usv)
        scenario = scenario_for(log, args.scenario, parse_overrides(args.overrides))
        episodes = sorted({d.episode for d in log.decisions})
        if args.episode not in episodes:
            raise ValueError(f"{args.recording} has episodes {episodes} of usv {args.usv}, not {args.episode}")
        have = sorted(int(d.frame.seq) for d in log.decisions if d.episode == args.episode)
        wanted = [(args.episode, k) for k in range(lo, hi + 1) if k in set(have)]
        if not wanted:
            raise ValueError(f"usv {args.usv} has no entity frame for steps {lo}-{hi} of episode {args.episode}; recorded steps: {have[0]}-{have[-1]}")
        explanations = explain_vessel(log, wanted, scenario, args.models)
    except (ValueError, BundleError) as exc:
        print(f"explain: {exc}", file=sys.stderr)
        return 2
    missing = sorted(set(range(lo, hi + 1)) - set(have))
    if missing:
        print(f"explain: usv {args.usv} has no entity frame for step(s) {_ranges(missing)} of episode {args.episode}: skipped", file=sys.stderr)
    for reason, n in sorted(log.ignored.items()):
        print(f"explain: ignored {n} message(s) on usv {args.usv}'s keys: {reason}", file=sys.stderr)
    if log.truncated:
        print(f"explain: the recording ends early ({log.truncated}); used what came before", file=sys.stderr)
    out = args.out or Path("runs") / "explain" / f"{args.recording.stem}-usv{args.usv}"
    out.mkdir(parents=True, exist_ok=True)
    sections = []
    for e in explanations:
        stem = out / f"ep{e.decision.episode}-step{int(e.frame.seq):03d}"
        pngs = render(e, stem, cfg)
        record = to_record(e, args.recording)
        (stem.with_suffix(".json")).write_text(json.dumps(record, indent=1, allow_nan=False) + "\n")
        save_arrays(e, stem.with_suffix(".npz"))
        sections.append(_markdown_section(e, record, pngs))
        for m in e.mismatches:
            print(f"explain: MISMATCH usv {args.usv} episode {e.decision.episode} step {e.frame.seq}: {m}", file=sys.stderr)
    rows = summary_rows(explanations)
    print(text_table(rows))
    bad = sum(not e.matched for e in explanations)
    verdict = (
        f"all {len(explanations)} recomputed decision(s) match the recording"
        if not bad
        else f"{bad} of {len(explanations)} decision(s) do NOT match the recording (wrong bundle or registry, missing frames, or another scenario): see the MISMATCH lines"
    )
    print(f"{verdict}; pictures and data in {out}/")
    head = f"# explain: usv {args.usv}, episode {args.episode}, steps {lo}-{hi} of `{args.recording}`\n\n{verdict}.\n\n"
    (out / "explain.md").write_text(head + markdown_table(rows) + "\n\n" + "\n\n".join(sections) + "\n")
    return 0 if not bad else 3


def _markdown_section(e: Explanation, record: dict, pngs: list[Path]) -> str:
    lines = [f"## step {record['step']} (t = {record['stamp_s']:.0f} s): chose {record['chosen']['recomputed']}", ""]
    lines += [" ".join(f"![{p.stem}]({p.name})" for p in pngs), ""]
    lines.append(f"Attention: {e.attention_note}.")
    if record["edges"]:
        lines += ["", "| edge | types | TCPA s | DCPA m | gap m |", "|---|---|---|---|---|"]
        for ed in record["edges"]:
            lines.append(f"| {ed['labels'][0]}–{ed['labels'][1]} | {', '.join(ed['types'])} | {_num(ed['tcpa_s'])} | {_num(ed['dcpa_m'])} | {_num(ed['gap_m'])} |")
    for m in e.mismatches:
        lines += ["", f"**MISMATCH**: {m}"]
    return "\n".join(lines)


def _num(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def _ranges(ks: list[int]) -> str:
    out, start = [], ks[0]
    for a, b in zip(ks, ks[1:] + [None]):
        if b != a + 1:
            out.append(str(start) if start == a else f"{start}-{a}")
            start = b
    return ", ".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.policy.explain", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
