"""The runtime safety shield: which motion primitives are safe for one vessel, and which it takes.

Pure NumPy, no I/O (a vessel's policy process runs it without torch; torch tensors are taken
as arrays). For every candidate action the vessel's own track is predicted (it ramps from its
current velocity to the action's, the hull cannot turn on the spot) and compared with every
tracked contact (constant velocity, radius inflated by the track's uncertainty) and with the
harbour's quays (the chart's walls). Three rules, in order:
1. in contact (surface distance under `contact_m`): leave along the outward normal — no
   sliding along an obstacle, which the sim counts as repeated contacts;
2. otherwise the best-scored action whose predicted margins clear `safety_distance_m` to
   every contact and `quay_clearance_m` to every quay, and that leads into no corner: after
   one step of it some follow-up action still keeps every contact and quay clear for
   `lookahead_s` (`plan_slack`; debris drifting onto a quay closes corners);
3. when no action is safe, the one whose best plan stays clear of touching longest, then the
   most slack (hold when nothing beats it), flagged so the vessel says so.
A contact, or a quay, only counts when the action would bring the vessel closer than it is
now, so an opening contact never blocks the escape. The decision is explained in
`ShieldDecision` (the vetoed actions and why) and so in `Action.flags` / `Action.vetoed`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields, replace

import numpy as np

from protocol.actions import ACTION_DIRS, HEADINGS_RAD, HOLD, N_ACTIONS
from protocol.messages import KINEMATICS_COLUMNS, ActionFlag

RADIUS, CONFIDENCE = KINEMATICS_COLUMNS.index("radius"), KINEMATICS_COLUMNS.index("confidence")


@dataclass(frozen=True)
class ShieldConfig:
    """Runtime assurance: predicted closest approach of every tracked contact and quay under each action."""

    enabled: bool = True
    """On when deployed; off is the ablation that shows what the shield changes (the failsafe stays on)."""
    safety_distance_m: float = 4.0
    """Predicted surface-to-surface CPA below this is unsafe: the sim's 1 m collision margin plus 3 m for noise and current."""
    horizon_s: float = 10.0
    """Look-ahead: five 2 s decision steps, time to turn away at cruise speed."""
    cruise_speed_m_s: float = 2.5
    """Speed of the heading primitives (the sim's cruise speed); hold is taken as zero ground speed."""
    max_accel_m_s2: float = 0.5
    """How fast the hull reaches the commanded velocity (the sim's max_accel): turning takes seconds."""
    sample_s: float = 0.5
    """Time step of the predicted tracks within the horizon."""
    harbour_w_m: float = 0.0
    """The chart: quays at x = 0 and x = harbour_w_m (0 = no quays known)."""
    harbour_h_m: float = 0.0
    """The chart: quays at y = 0 and y = harbour_h_m (0 = no quays known)."""
    quay_clearance_m: float = 3.0
    """Predicted hull-to-quay distance below this is unsafe: the GPS fix is a few metres off (complex σ 2.5 m)."""
    quay_horizon_s: float = 2.0
    """Quays do not move: an action is judged over one decision step, then the hull must still be able to stop clear."""
    uncertainty_m: float = 2.0
    """A contact's radius grows by this times (1 − track confidence): a coasting track has drifted from its echo."""
    contact_m: float = 1.0
    """Surface distance under which the vessel is in contact (the sim's collision margin): leave along the outward normal."""
    escape_cos: float = 0.5
    """An escape heading points within 60° of the outward normal."""
    escape_horizon_s: float = 2.0
    """An escape is judged against the quays over one decision step: it is taken again, or not, at the next."""
    step_s: float = 2.0
    """One decision step: an action is held this long, then the vessel decides again (the sim's dt)."""
    lookahead_s: float = 14.0
    """Two-step plans (0 = off): an action is also unsafe when, after one step of it, no action keeps every contact
    and quay clear for this long — the vessel never steers into a corner that closes (debris drifting onto a quay)."""

    def __post_init__(self) -> None:
        bad = [f.name for f in fields(self) if f.name != "enabled" and not (math.isfinite(getattr(self, f.name)) and getattr(self, f.name) >= 0)]
        if bad:
            raise ValueError(f"shield config: {', '.join(bad)} must be finite and >= 0")
        if self.sample_s <= 0 or self.horizon_s < self.sample_s or self.max_accel_m_s2 <= 0:
            raise ValueError(f"shield config: need sample_s > 0, horizon_s >= sample_s and max_accel_m_s2 > 0, got {self}")

    @staticmethod
    def from_scenario(scenario, **changes) -> ShieldConfig:
        """The shield of a vessel in `scenario` (a `services.sim.config.ScenarioConfig`): its speeds and its harbour chart."""
        base = ShieldConfig(
            cruise_speed_m_s=float(scenario.cruise_speed),
            max_accel_m_s2=float(scenario.max_accel),
            harbour_w_m=float(scenario.map_w),
            harbour_h_m=float(scenario.map_h),
        )
        return replace(base, **changes)


@dataclass(frozen=True)
class ShieldDecision:
    """What the shield did for B frames: the action, its flags, and the unsafe actions as bits."""

    actions_B: np.ndarray
    flags_B: np.ndarray
    """`ActionFlag` bits: SHIELD_VETO, SHIELD_QUAY, SHIELD_ESCAPE, SHIELD_NO_SAFE."""
    vetoed_B: np.ndarray
    """Bit k set: action k was unsafe (`Action.vetoed`)."""
    margin_B: np.ndarray
    """Predicted surface margin of the chosen action to the nearest contact or quay, metres (inf: nothing near)."""


@functools.lru_cache(maxsize=8)
def action_velocities(speed_m_s: float) -> np.ndarray:
    """(9, 2) commanded ground velocity per action: hold = 0, action k ≥ 1 heads (k-1)·45° (read-only, cached)."""
    v = np.zeros((N_ACTIONS, 2), np.float32)
    v[1:, 0], v[1:, 1] = np.cos(HEADINGS_RAD) * speed_m_s, np.sin(HEADINGS_RAD) * speed_m_s
    v.flags.writeable = False
    return v


def _kin(kin_BTK) -> np.ndarray:
    return np.asarray(kin_BTK, np.float32)


def own_track(kin_BTK: np.ndarray, cfg: ShieldConfig) -> tuple[np.ndarray, np.ndarray]:
    """(displacement (B, A, S, 2) of Self under each action, sample times (S,)), float32."""
    kin_BTK = _kin(kin_BTK)
    v_a = action_velocities(cfg.cruise_speed_m_s)  # (A, 2)
    v0 = kin_BTK[:, 0, 2:4]  # (B, 2) own ground velocity
    t = np.arange(1, int(round(cfg.horizon_s / cfg.sample_s)) + 1, dtype=np.float32) * np.float32(cfg.sample_s)  # (S,)
    dv = v_a[None] - v0[:, None]  # (B, A, 2)
    ramp = np.maximum(np.linalg.norm(dv, axis=-1) / np.float32(cfg.max_accel_m_s2), np.float32(1e-6))  # (B, A) seconds to reach v_a
    tt, rr = t.reshape(1, 1, -1), ramp[..., None]
    g = np.where(tt <= rr, tt * tt / (2 * rr), tt - rr / 2)  # (B, A, S): ∫ ramp fraction
    return v0[:, None, None] * tt[..., None] + dv[:, :, None] * g[..., None], t


def shield_margins(kin_BTK: np.ndarray, valid_BT: np.ndarray, cfg: ShieldConfig) -> np.ndarray:
    """(B, 9) worst predicted surface distance to any tracked contact under each action (+inf: no threat).

    Contacts keep their ground velocity and their radius grows with their track's uncertainty;
    distances are sampled every `sample_s` up to the horizon. A contact only counts when it
    would come closer than it is now, so an opening contact already inside the safety distance
    never blocks escape.
    """
    kin_BTK = _kin(kin_BTK)
    own, t = own_track(kin_BTK, cfg)
    pos = kin_BTK[:, 1:, 0:2]  # (B, K, 2)
    vel = kin_BTK[:, 1:, 2:4] + kin_BTK[:, :1, 2:4]  # ground velocity: contacts carry theirs relative to Self
    contact = pos[:, None, :, None] + vel[:, None, :, None] * t.reshape(1, 1, 1, -1, 1)  # (B, 1, K, S, 2)
    inflation = np.float32(cfg.uncertainty_m) * (1.0 - np.clip(kin_BTK[:, 1:, CONFIDENCE], 0.0, 1.0))
    radii = (kin_BTK[:, 1:, RADIUS] + inflation + kin_BTK[:, :1, RADIUS])[:, None, :]  # (B, 1, K)
    dist = np.linalg.norm(contact - own[:, :, None], axis=-1).min(-1) - radii  # (B, A, K)
    now = np.linalg.norm(pos, axis=-1)[:, None] - radii  # (B, 1, K)
    threat = np.asarray(valid_BT, bool)[:, None, 1:] & (dist < now - np.float32(1e-3))
    return np.where(threat, dist, np.float32(math.inf)).min(-1)


def quay_margins(kin_BTK: np.ndarray, own_xy_B2: np.ndarray, cfg: ShieldConfig) -> np.ndarray:
    """(B, 9) worst predicted hull-to-quay distance under each action (+inf: no quay known or none approached).

    The action is held for `quay_horizon_s` (one decision step); the distance at the end is
    what is left after braking at `max_accel_m_s2` from the speed towards each quay then.
    """
    kin_BTK = _kin(kin_BTK)
    B = kin_BTK.shape[0]
    if cfg.harbour_w_m <= 0 or cfg.harbour_h_m <= 0:
        return np.full((B, N_ACTIONS), np.inf)
    step = replace(cfg, horizon_s=max(cfg.quay_horizon_s, cfg.sample_s))
    own, t = own_track(kin_BTK, step)
    p = own.astype(np.float64) + own_xy_B2[:, None, None, :]  # (B, A, S, 2) predicted positions
    size = np.array([cfg.harbour_w_m, cfg.harbour_h_m])
    radius = kin_BTK[:, 0, RADIUS][:, None, None]
    # velocity at the end of the step (the ramp towards the action's velocity), braking distance towards each quay
    v0 = kin_BTK[:, 0, 2:4].astype(np.float64)[:, None]  # (B, 1, 2)
    dv = action_velocities(cfg.cruise_speed_m_s)[None] - v0  # (B, A, 2)
    frac = np.clip(float(t[-1]) * cfg.max_accel_m_s2 / np.maximum(np.linalg.norm(dv, axis=-1, keepdims=True), 1e-6), 0.0, 1.0)
    v_end = v0 + dv * frac
    brake = np.maximum(np.concatenate([-v_end, v_end], axis=-1), 0.0) ** 2 / (2 * cfg.max_accel_m_s2)  # (B, A, 4): towards x=0, y=0, x=W, y=H
    end = p[:, :, -1]
    gaps = np.concatenate([end, size - end], axis=-1) - brake - radius[..., 0:1]  # (B, A, 4)
    wall = np.concatenate([np.minimum(p, size - p).min(-1) - radius, gaps.min(-1, keepdims=True)], axis=-1)  # (B, A, S+1)
    now = (np.minimum(own_xy_B2, size - own_xy_B2).min(-1) - kin_BTK[:, 0, RADIUS])[:, None]  # (B, 1)
    worst = wall.min(-1)
    return np.where(worst < now - 1e-3, worst, np.inf)


def _norm2(x: np.ndarray) -> np.ndarray:
    """Length of (..., 2) vectors: `np.linalg.norm(x, axis=-1)` bit for bit (its sum of two squares), without a reduction
    over an axis of two, which NumPy runs slowly."""
    return np.sqrt(x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1])


def plan_slack(
    kin_BTK: np.ndarray, valid_BT: np.ndarray, own_xy_B2: np.ndarray, cfg: ShieldConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(slack (B, 9), time to first contact (B, 9)) of each first action under its best follow-up.

    A plan is action a for `step_s`, then action b until `lookahead_s` (the hull ramps between
    velocities at `max_accel_m_s2`). Its slack is the worst of (surface distance to a contact −
    `safety_distance_m`) and (hull-to-quay distance − `quay_clearance_m`) along the way, a
    contact or quay counting only when the plan brings the vessel closer than it is now;
    contacts keep their ground velocity, radii inflated by track uncertainty. An action's slack
    is that of its best follow-up; its time to first contact is how long its best plan stays
    clear of actually touching (surface distance ≥ 0), for the no-safe-action fallback.
    """
    kin = np.asarray(kin_BTK, np.float64)
    valid = np.asarray(valid_BT, bool)
    B, A = kin.shape[0], N_ACTIONS
    dt = cfg.sample_s
    n1 = max(1, int(round(cfg.step_s / dt)))
    S = max(n1 + 1, int(round(cfg.lookahead_s / dt)))
    t = np.arange(1, S + 1) * dt  # (S,)
    va = action_velocities(cfg.cruise_speed_m_s).astype(np.float64)  # (A, 2)
    v0 = kin[:, 0, 2:4]  # (B, 2)

    def ramp(v_from, v_to, tt):
        """Displacement and velocity after tt seconds of ramping v_from → v_to at max_accel: (..., S, 2)."""
        dv = v_to - v_from
        r = np.maximum(np.linalg.norm(dv, axis=-1, keepdims=True) / cfg.max_accel_m_s2, 1e-6)[
            ..., None, :
        ]  # (..., 1, 1)
        tt = tt[:, None]
        g = np.where(tt <= r, tt * tt / (2 * r), tt - r / 2)
        frac = np.minimum(tt / r, 1.0)
        return v_from[..., None, :] * tt + dv[..., None, :] * g, v_from[..., None, :] + dv[..., None, :] * frac

    # first step under a: (B, A, n1, 2)
    d1, vel1 = ramp(v0[:, None, :], va[None], t[:n1])
    p1, u1 = d1[:, :, -1], vel1[:, :, -1]  # (B, A, 2) state after one step
    # follow-up b from there: (B, A, A, S - n1, 2)
    d2, _ = ramp(u1[:, :, None, :], va[None, None], t[n1:] - t[n1 - 1])
    own = np.concatenate(
        [np.broadcast_to(d1[:, :, None], (B, A, A, n1, 2)), p1[:, :, None, None] + d2], axis=3
    )  # (B, A, A, S, 2)
    # contacts (only token slots some frame uses: most of the 15 are padding)
    used = 1 + np.flatnonzero(valid[:, 1:].any(0))
    kin, valid = np.concatenate([kin[:, :1], kin[:, used]], axis=1), np.concatenate([valid[:, :1], valid[:, used]], axis=1)
    pos, rel_v = kin[:, 1:, 0:2], kin[:, 1:, 2:4]
    vel = rel_v + v0[:, None]
    conf = np.clip(kin[:, 1:, CONFIDENCE], 0.0, 1.0)
    radii = kin[:, 1:, RADIUS] + cfg.uncertainty_m * (1.0 - conf) + kin[:, :1, RADIUS]  # (B, K)
    now = np.linalg.norm(pos, axis=-1) - radii  # (B, K)
    # Only the P valid (frame, contact) pairs: a frame holds ~2 contacts of the slots some frame of the batch uses.
    pb, pk = np.nonzero(valid[:, 1:])
    c = pos[pb, pk][:, None] + vel[pb, pk][:, None] * t[None, :, None]  # (P, S, 2)
    gap = _norm2(own[pb] - c[:, None, None]) - radii[pb, pk][:, None, None, None]  # (P, A, A, S)
    worst = gap.min(-1)  # (P, A, A)
    threat = worst < now[pb, pk][:, None, None] - 1e-3
    contact_slack = np.full((B, A, A), np.inf)
    np.minimum.at(contact_slack, pb, np.where(threat, worst - cfg.safety_distance_m, np.inf))  # (B, A, A)
    touch = threat[..., None] & (gap < 0.0)
    first = np.full((B, A, A), S)  # samples until first touch
    np.minimum.at(first, pb, np.where(touch.any(-1), touch.argmax(-1), S))
    # quays
    if cfg.harbour_w_m > 0 and cfg.harbour_h_m > 0:
        size = np.array([cfg.harbour_w_m, cfg.harbour_h_m])
        r0 = kin[:, 0, RADIUS][:, None, None, None]
        absp = own + own_xy_B2[:, None, None, None, :]
        near = np.minimum(absp, size - absp)
        wall = np.minimum(near[..., 0], near[..., 1]) - r0  # (B, A, A, S)
        q_now = (np.minimum(own_xy_B2, size - own_xy_B2).min(-1) - kin[:, 0, RADIUS])[:, None, None]
        q_worst = wall.min(-1)
        quay_slack = np.where(q_worst < q_now - 1e-3, q_worst - cfg.quay_clearance_m, np.inf)
        hit = (wall < 0.0) & (q_worst < q_now - 1e-3)[..., None]
        first = np.minimum(first, np.where(hit.any(-1), hit.argmax(-1), S))
    else:
        quay_slack = np.full_like(contact_slack, np.inf)
    plan = np.minimum(contact_slack, quay_slack)  # (B, A, A)
    return plan.max(-1), first.max(-1) * dt


def shield_choose(scores_BA: np.ndarray, margins_BA: np.ndarray, cfg: ShieldConfig) -> tuple[np.ndarray, np.ndarray]:
    """(actions, vetoed) from contact margins alone: best-scored safe action; when none is safe, the widest margin."""
    d = shield_decide(scores_BA, margins_BA, np.full_like(margins_BA, np.inf), np.zeros_like(margins_BA, bool), np.zeros((len(scores_BA), 2)), cfg)
    return d.actions_B, (d.flags_B & ActionFlag.SHIELD_VETO) != 0


def in_contact(kin_BTK: np.ndarray, valid_BT: np.ndarray, cfg: ShieldConfig) -> tuple[np.ndarray, np.ndarray]:
    """(in contact (B,), outward normal (B, 2)): the sum of unit vectors away from every touching contact."""
    kin_BTK = _kin(kin_BTK)
    pos = kin_BTK[:, 1:, 0:2].astype(np.float64)
    gap = np.linalg.norm(pos, axis=-1) - kin_BTK[:, 1:, RADIUS] - kin_BTK[:, :1, RADIUS]
    touching = np.asarray(valid_BT, bool)[:, 1:] & (gap < cfg.contact_m)
    away = -pos / np.maximum(np.linalg.norm(pos, axis=-1, keepdims=True), 1e-6)
    normal = (away * touching[..., None]).sum(1)
    return touching.any(1) & (np.linalg.norm(normal, axis=-1) > 1e-6), normal


def shield_decide(
    scores_BA: np.ndarray,
    margins_BA: np.ndarray,
    quay_BA: np.ndarray,
    contact_B: np.ndarray,
    normal_B2: np.ndarray,
    cfg: ShieldConfig,
    escape_quay_BA: np.ndarray | None = None,
    plan_BA: tuple[np.ndarray, np.ndarray] | None = None,
) -> ShieldDecision:
    """The shield's three rules (module docstring) over B frames.

    `quay_BA` are quay margins over the horizon; `escape_quay_BA` over `escape_horizon_s` (an
    escape must not touch a quay within the step; default: no quays).
    """
    B = len(scores_BA)
    rows = np.arange(B)
    greedy = scores_BA.argmax(-1) if B else np.zeros(0, np.int64)
    quay_ok = quay_BA >= cfg.quay_clearance_m
    safe = (margins_BA >= cfg.safety_distance_m) & quay_ok
    slack = np.minimum(margins_BA - cfg.safety_distance_m, quay_BA - cfg.quay_clearance_m)
    if plan_BA is not None:  # and no corner that closes: after one step of it, some action keeps clear
        plan_slack_BA, ttc = plan_BA
        safe &= plan_slack_BA >= 0.0
        slack = np.minimum(slack, plan_slack_BA)
    chosen = np.where(safe[rows, greedy], greedy, np.where(safe, scores_BA, -np.inf).argmax(-1))
    flags = np.zeros(B, np.int64)
    # Rule 3: nothing safe — the plan that stays clear of touching longest, then the most slack; hold unless a move has strictly more.
    none_safe = ~safe.any(-1)
    if none_safe.any():
        if plan_BA is not None:
            slack = np.where(ttc >= ttc.max(-1, keepdims=True) - 1e-9, slack, -np.inf)
        best = np.where(slack[rows, HOLD] >= slack.max(-1), HOLD, slack.argmax(-1))
        chosen = np.where(none_safe, best, chosen)
        flags[none_safe] |= ActionFlag.SHIELD_NO_SAFE
    # Rule 1: in contact — the escape heading nearest the outward normal, among those clear of the quays.
    if contact_B.any():
        n = normal_B2 / np.maximum(np.linalg.norm(normal_B2, axis=-1, keepdims=True), 1e-9)
        cos = n @ ACTION_DIRS.T  # (B, 9); hold scores 0
        clear = np.full_like(margins_BA, True, bool) if escape_quay_BA is None else escape_quay_BA >= cfg.contact_m
        ok = clear & (cos >= cfg.escape_cos)
        rank = np.where(ok, np.minimum(margins_BA, 1e3) + 100.0 * cos, -np.inf)
        escape = rank.argmax(-1)
        use = contact_B & ok.any(-1)
        chosen = np.where(use, escape, chosen)
        flags[use] |= ActionFlag.SHIELD_ESCAPE
        flags[use] &= ~int(ActionFlag.SHIELD_NO_SAFE)
    changed = chosen != greedy
    flags[changed] |= ActionFlag.SHIELD_VETO
    flags[changed & ~quay_ok[rows, greedy] & (margins_BA[rows, greedy] >= cfg.safety_distance_m)] |= ActionFlag.SHIELD_QUAY
    vetoed = (~safe).astype(np.int64) @ (1 << np.arange(N_ACTIONS, dtype=np.int64))
    margin = np.minimum(margins_BA[rows, chosen], quay_BA[rows, chosen]) if B else np.zeros(0)
    return ShieldDecision(actions_B=chosen.astype(np.int64), flags_B=flags, vetoed_B=vetoed, margin_B=margin)


def shield_batch(scores_BA: np.ndarray, kin_BTK: np.ndarray, valid_BT: np.ndarray, own_xy_B2: np.ndarray, cfg: ShieldConfig) -> ShieldDecision:
    """The shield's decision for B frames from their arrays: what a deployed vessel's Decider runs, and what the
    training collectors run with `task.shield` (one definition: margins, quays, contact escape, two-step plans)."""
    contact, normal = in_contact(kin_BTK, valid_BT, cfg)
    quay = quay_margins(kin_BTK, own_xy_B2, cfg)
    escape_quay = quay_margins(kin_BTK, own_xy_B2, replace(cfg, horizon_s=cfg.escape_horizon_s)) if contact.any() else None
    plan = plan_slack(kin_BTK, valid_BT, own_xy_B2, cfg) if cfg.lookahead_s > 0 else None
    return shield_decide(scores_BA, shield_margins(kin_BTK, valid_BT, cfg), quay, contact, normal, cfg, escape_quay, plan)

