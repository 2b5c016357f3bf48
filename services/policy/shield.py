"""The runtime safety shield: which motion primitives are safe for one vessel, and which it takes.

Pure (torch/numpy, no I/O). For every candidate action the vessel's own track is predicted
(it ramps from its current velocity to the action's, the hull cannot turn on the spot) and
compared with every tracked contact (constant velocity, radius inflated by the track's
uncertainty) and with the harbour's quays (the chart's walls). Three rules, in order:
1. in contact (surface distance under `contact_m`): leave along the outward normal — no
   sliding along an obstacle, which the sim counts as repeated contacts;
2. otherwise the best-scored action whose predicted margins clear `safety_distance_m` to
   every contact and `quay_clearance_m` to every quay;
3. when no action is safe, the one with the most slack (hold when nothing beats it), flagged
   so the vessel says so.
A contact, or a quay, only counts when the action would bring the vessel closer than it is
now, so an opening contact never blocks the escape. The decision is explained in
`ShieldDecision` (the vetoed actions and why) and so in `Action.flags` / `Action.vetoed`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields, replace

import numpy as np
import torch

from protocol.actions import ACTION_DIRS, HEADINGS_RAD, HOLD, N_ACTIONS
from protocol.messages import ActionFlag
from services.policy.trg import COL, ground_velocity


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
def action_velocities(speed_m_s: float) -> torch.Tensor:
    """(9, 2) commanded ground velocity per action: hold = 0, action k ≥ 1 heads (k-1)·45°."""
    v = np.zeros((N_ACTIONS, 2), np.float32)
    v[1:, 0], v[1:, 1] = np.cos(HEADINGS_RAD) * speed_m_s, np.sin(HEADINGS_RAD) * speed_m_s
    return torch.from_numpy(v)


def own_track(kin_BTK: torch.Tensor, cfg: ShieldConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(displacement (B, A, S, 2) of Self under each action, sample times (S,))."""
    v_a = action_velocities(cfg.cruise_speed_m_s)  # (A, 2)
    v0 = kin_BTK[:, 0, 2:4]  # (B, 2) own ground velocity
    t = torch.arange(1, int(round(cfg.horizon_s / cfg.sample_s)) + 1, dtype=torch.float32) * cfg.sample_s  # (S,)
    dv = v_a[None] - v0[:, None]  # (B, A, 2)
    ramp = (torch.linalg.vector_norm(dv, dim=-1) / cfg.max_accel_m_s2).clamp_min(1e-6)  # (B, A) seconds to reach v_a
    tt, rr = t.view(1, 1, -1), ramp.unsqueeze(-1)
    g = torch.where(tt <= rr, tt * tt / (2 * rr), tt - rr / 2)  # (B, A, S): ∫ ramp fraction
    return v0[:, None, None] * tt.unsqueeze(-1) + dv.unsqueeze(2) * g.unsqueeze(-1), t


def shield_margins(kin_BTK: torch.Tensor, valid_BT: torch.Tensor, cfg: ShieldConfig) -> np.ndarray:
    """(B, 9) worst predicted surface distance to any tracked contact under each action (+inf: no threat).

    Contacts keep their ground velocity and their radius grows with their track's uncertainty;
    distances are sampled every `sample_s` up to the horizon. A contact only counts when it
    would come closer than it is now, so an opening contact already inside the safety distance
    never blocks escape.
    """
    own, t = own_track(kin_BTK, cfg)
    pos = kin_BTK[:, 1:, 0:2]  # (B, K, 2)
    vel = ground_velocity(kin_BTK)[:, 1:]
    contact = pos[:, None, :, None] + vel[:, None, :, None] * t.view(1, 1, 1, -1, 1)  # (B, 1, K, S, 2)
    inflation = cfg.uncertainty_m * (1.0 - kin_BTK[:, 1:, COL["confidence"]].clamp(0.0, 1.0))
    radii = (kin_BTK[:, 1:, COL["radius"]] + inflation + kin_BTK[:, :1, COL["radius"]])[:, None, :]  # (B, 1, K)
    dist = torch.linalg.vector_norm(contact - own[:, :, None], dim=-1).amin(-1) - radii  # (B, A, K)
    now = torch.linalg.vector_norm(pos, dim=-1)[:, None] - radii  # (B, 1, K)
    threat = valid_BT[:, None, 1:] & (dist < now - 1e-3)
    return torch.where(threat, dist, torch.full_like(dist, math.inf)).amin(-1).numpy()


def quay_margins(kin_BTK: torch.Tensor, own_xy_B2: np.ndarray, cfg: ShieldConfig) -> np.ndarray:
    """(B, 9) worst predicted hull-to-quay distance under each action (+inf: no quay known or none approached).

    The action is held for `quay_horizon_s` (one decision step); the distance at the end is
    what is left after braking at `max_accel_m_s2` from the speed towards each quay then.
    """
    B = kin_BTK.shape[0]
    if cfg.harbour_w_m <= 0 or cfg.harbour_h_m <= 0:
        return np.full((B, N_ACTIONS), np.inf)
    step = replace(cfg, horizon_s=max(cfg.quay_horizon_s, cfg.sample_s))
    own, t = own_track(kin_BTK, step)
    p = own.numpy().astype(np.float64) + own_xy_B2[:, None, None, :]  # (B, A, S, 2) predicted positions
    size = np.array([cfg.harbour_w_m, cfg.harbour_h_m])
    radius = kin_BTK[:, 0, COL["radius"]].numpy()[:, None, None]
    # velocity at the end of the step (the ramp towards the action's velocity), braking distance towards each quay
    v0 = kin_BTK[:, 0, 2:4].numpy().astype(np.float64)[:, None]  # (B, 1, 2)
    dv = action_velocities(cfg.cruise_speed_m_s).numpy()[None] - v0  # (B, A, 2)
    frac = np.clip(float(t[-1]) * cfg.max_accel_m_s2 / np.maximum(np.linalg.norm(dv, axis=-1, keepdims=True), 1e-6), 0.0, 1.0)
    v_end = v0 + dv * frac
    brake = np.maximum(np.concatenate([-v_end, v_end], axis=-1), 0.0) ** 2 / (2 * cfg.max_accel_m_s2)  # (B, A, 4): towards x=0, y=0, x=W, y=H
    end = p[:, :, -1]
    gaps = np.concatenate([end, size - end], axis=-1) - brake - radius[..., 0:1]  # (B, A, 4)
    wall = np.concatenate([np.minimum(p, size - p).min(-1) - radius, gaps.min(-1, keepdims=True)], axis=-1)  # (B, A, S+1)
    now = (np.minimum(own_xy_B2, size - own_xy_B2).min(-1) - kin_BTK[:, 0, COL["radius"]].numpy())[:, None]  # (B, 1)
    worst = wall.min(-1)
    return np.where(worst < now - 1e-3, worst, np.inf)


def shield_choose(scores_BA: np.ndarray, margins_BA: np.ndarray, cfg: ShieldConfig) -> tuple[np.ndarray, np.ndarray]:
    """(actions, vetoed) from contact margins alone: best-scored safe action; when none is safe, the widest margin."""
    d = shield_decide(scores_BA, margins_BA, np.full_like(margins_BA, np.inf), np.zeros_like(margins_BA, bool), np.zeros((len(scores_BA), 2)), cfg)
    return d.actions_B, (d.flags_B & ActionFlag.SHIELD_VETO) != 0


def in_contact(kin_BTK: torch.Tensor, valid_BT: torch.Tensor, cfg: ShieldConfig) -> tuple[np.ndarray, np.ndarray]:
    """(in contact (B,), outward normal (B, 2)): the sum of unit vectors away from every touching contact."""
    pos = kin_BTK[:, 1:, 0:2].numpy().astype(np.float64)
    gap = np.linalg.norm(pos, axis=-1) - kin_BTK[:, 1:, COL["radius"]].numpy() - kin_BTK[:, :1, COL["radius"]].numpy()
    touching = valid_BT[:, 1:].numpy() & (gap < cfg.contact_m)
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
    chosen = np.where(safe[rows, greedy], greedy, np.where(safe, scores_BA, -np.inf).argmax(-1))
    flags = np.zeros(B, np.int64)
    # Rule 3: nothing safe — the most slack; hold unless a move has strictly more.
    none_safe = ~safe.any(-1)
    if none_safe.any():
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
