"""Tactical Relational Graph (docs/architecture.md §6): which entity tokens may attend to which, per step.

Pure, batched torch. Tokens are the 16 entity tokens of an entity frame (perception's
convention): token 0 is Self at the origin carrying its own ground velocity; the others
carry position and velocity relative to Self. `ground_velocity` undoes the latter, and
pairwise differences then hold for every pair of tokens. Edge types (each switchable): collision risk (closing contacts whose CPA falls
inside the safety distance within the horizon), proximity, cooperative intent (agents whose
velocities head towards the same unexplored region of the coverage belief). Self-loops on
every valid token; padded tokens have no edges at all. No learned weights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from protocol.coverage import CELL_M
from protocol.messages import KINEMATICS_COLUMNS, TokenType

COL = {name: i for i, name in enumerate(KINEMATICS_COLUMNS)}


@dataclass(frozen=True)
class TRGConfig:
    """Thresholds of the graph; distances are surface-to-surface (centre distance minus radii)."""

    collision_edges: bool = True
    """Collision-risk edges on/off (ablation)."""
    proximity_edges: bool = True
    """Proximity edges on/off (ablation)."""
    cooperative_edges: bool = True
    """Cooperative-intent edges on/off (ablation)."""
    horizon_s: float = 30.0
    """TCPA horizon: 15 decision steps of 2 s, enough to turn away at 3 m/s."""
    safety_distance_m: float = 10.0
    """DCPA below this (surface to surface) is a collision risk: about two hull lengths."""
    proximity_radius_m: float = 12.0
    """Tokens closer than this (surface to surface) always see each other."""
    min_rel_speed_m_s: float = 0.05
    """Below this relative speed the pair keeps its range: no CPA is defined (no risk edge)."""
    crop_cell_m: float = CELL_M
    """Cell size of `EntityFrame.coverage_crop` (docs/contracts.md)."""
    region_cells: int = 4
    """Cooperative intent reasons over regions of region_cells × region_cells crop cells (20 m)."""
    unexplored_fraction: float = 0.5
    """A region is unexplored when at least this share of its passable cells is uncovered."""
    intent_cone_deg: float = 30.0
    """An agent heads towards a region when the region centre lies within this half-angle of its velocity."""
    intent_reach_s: float = 20.0
    """... and within this many seconds of travel at its current speed (at least one region width)."""
    min_agent_speed_m_s: float = 0.3
    """Agents slower than this have no heading, hence no intent."""


@dataclass
class TRGEdges:
    """Boolean (B, T, T) edge sets; `adjacency` is their union plus self-loops on valid tokens."""

    collision: torch.Tensor
    proximity: torch.Tensor
    cooperative: torch.Tensor
    adjacency: torch.Tensor


def cpa(rel_pos: torch.Tensor, rel_vel: torch.Tensor, min_rel_speed: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Time and distance of closest approach of a contact at `rel_pos` moving at `rel_vel` (..., 2).

    Returns (tcpa_s, dcpa_m, closing): `closing` is False for contacts whose range is not
    decreasing (opening, or relative speed below `min_rel_speed`); for those tcpa is 0 and
    dcpa the current range, since the range never gets smaller from now on.
    """
    vv = (rel_vel * rel_vel).sum(-1)
    pv = (rel_pos * rel_vel).sum(-1)
    moving = vv > min_rel_speed * min_rel_speed
    t = torch.where(moving, -pv / vv.clamp_min(1e-12), torch.zeros_like(vv))
    closing = moving & (t > 0)
    t = torch.where(closing, t, torch.zeros_like(t))
    closest = rel_pos + rel_vel * t.unsqueeze(-1)
    return t, torch.linalg.vector_norm(closest, dim=-1), closing


def ground_velocity(kin_BTK: torch.Tensor) -> torch.Tensor:
    """(B, T, 2) ground velocity of every token: Self's own, others' relative velocity plus Self's."""
    vel = kin_BTK[..., 2:4]
    own = vel[:, :1]
    return torch.cat([own, vel[:, 1:] + own], dim=1)


def _pairwise(x_BT2: torch.Tensor) -> torch.Tensor:
    """x[b, j] - x[b, i] as (B, T, T, 2): row i looks at column j."""
    return x_BT2.unsqueeze(1) - x_BT2.unsqueeze(2)


def collision_risk(kin_BTK: torch.Tensor, valid_BT: torch.Tensor, cfg: TRGConfig) -> torch.Tensor:
    """(B, T, T) closing pairs with TCPA in (0, horizon] and surface DCPA below the safety distance."""
    pos, vel, rad = kin_BTK[..., 0:2], ground_velocity(kin_BTK), kin_BTK[..., COL["radius"]]
    tcpa, dcpa, closing = cpa(_pairwise(pos), _pairwise(vel), cfg.min_rel_speed_m_s)
    radii = rad.unsqueeze(1) + rad.unsqueeze(2)
    edge = closing & (tcpa <= cfg.horizon_s) & (dcpa - radii < cfg.safety_distance_m)
    return edge & _both_valid(valid_BT)


def proximity(kin_BTK: torch.Tensor, valid_BT: torch.Tensor, cfg: TRGConfig) -> torch.Tensor:
    """(B, T, T) pairs closer than the proximity radius, surface to surface."""
    pos, rad = kin_BTK[..., 0:2], kin_BTK[..., COL["radius"]]
    dist = torch.linalg.vector_norm(_pairwise(pos), dim=-1)
    edge = dist - (rad.unsqueeze(1) + rad.unsqueeze(2)) < cfg.proximity_radius_m
    return edge & _both_valid(valid_BT)


def unexplored_regions(crop_BCC: torch.Tensor, cfg: TRGConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Region centres relative to Self (R, 2) metres and which are unexplored (B, R).

    Crop convention (docs/contracts.md): row = north index, col = east index, Self in cell
    (C//2, C//2); 0 = uncovered, 1 = covered, -1 = outside / impassable.
    """
    b, c, _ = crop_BCC.shape
    k = cfg.region_cells
    if c % k:
        raise ValueError(f"coverage crop of {c}×{c} cells does not split into regions of {k} cells")
    n = c // k
    blocks = crop_BCC.reshape(b, n, k, n, k)
    uncovered = (blocks == 0).sum(dim=(2, 4)).float()
    passable = (blocks >= 0).sum(dim=(2, 4)).float()
    unexplored = (uncovered > 0) & (uncovered >= cfg.unexplored_fraction * passable)
    # centre of region (i, j) in cell units from Self's cell centre
    idx = torch.arange(n, dtype=crop_BCC.dtype, device=crop_BCC.device) * k + (k - 1) / 2 - c // 2
    ry, rx = torch.meshgrid(idx, idx, indexing="ij")
    centres = torch.stack([rx.reshape(-1), ry.reshape(-1)], -1) * cfg.crop_cell_m
    return centres, unexplored.reshape(b, n * n)


def cooperative_intent(kin_BTK: torch.Tensor, valid_BT: torch.Tensor, crop_BCC: torch.Tensor, cfg: TRGConfig) -> torch.Tensor:
    """(B, T, T) pairs of distinct agents (Self, teammates) heading towards a shared unexplored region."""
    centres_R2, unexplored_BR = unexplored_regions(crop_BCC, cfg)
    types = kin_BTK[..., COL["type"]].round().long()
    agent = valid_BT & ((types == TokenType.SELF) | (types == TokenType.TEAMMATE))
    pos = kin_BTK[..., 0:2]
    vel = ground_velocity(kin_BTK)
    speed = torch.linalg.vector_norm(vel, dim=-1)
    to_region = centres_R2.view(1, 1, -1, 2) - pos.unsqueeze(2)  # (B, T, R, 2)
    dist = torch.linalg.vector_norm(to_region, dim=-1)
    cos = (to_region * vel.unsqueeze(2)).sum(-1) / (dist * speed.unsqueeze(2)).clamp_min(1e-9)
    reach = torch.clamp(speed * cfg.intent_reach_s, min=cfg.region_cells * cfg.crop_cell_m).unsqueeze(2)
    heads = (cos >= math.cos(math.radians(cfg.intent_cone_deg))) & (dist <= reach)
    heads = heads & unexplored_BR.unsqueeze(1) & (agent & (speed >= cfg.min_agent_speed_m_s)).unsqueeze(2)
    shared = torch.einsum("bir,bjr->bij", heads.float(), heads.float()) > 0
    return shared & ~_eye(shared.shape[-1], shared.device)


def build_trg(
    kin_BTK: torch.Tensor,
    valid_BT: torch.Tensor,
    crop_BCC: torch.Tensor | None = None,
    cfg: TRGConfig = TRGConfig(),
) -> TRGEdges:
    """The graph of one batch of entity frames (no intent edges without a coverage crop)."""
    valid = valid_BT.bool()
    b, t = valid.shape
    none = torch.zeros(b, t, t, dtype=torch.bool, device=valid.device)
    col = collision_risk(kin_BTK, valid, cfg) if cfg.collision_edges else none
    prox = proximity(kin_BTK, valid, cfg) if cfg.proximity_edges else none
    if cfg.cooperative_edges and crop_BCC is not None:
        coop = cooperative_intent(kin_BTK, valid, crop_BCC, cfg)
    else:
        coop = none
    eye = _eye(t, valid.device) & valid.unsqueeze(-1)
    return TRGEdges(collision=col, proximity=prox, cooperative=coop, adjacency=col | prox | coop | eye)


def attention_mask(adjacency_BTT: torch.Tensor, valid_BT: torch.Tensor) -> torch.Tensor:
    """Additive float mask (B, T, T): 0 on edges, -inf elsewhere; padded rows keep a self-loop.

    A padded row attending only to itself never reaches the Q-head (which reads Self) but
    keeps softmax free of all -inf rows, which would turn into NaN.
    """
    t = adjacency_BTT.shape[-1]
    eye = _eye(t, adjacency_BTT.device)
    allowed = adjacency_BTT | (eye & ~valid_BT.bool().unsqueeze(-1))
    mask = torch.zeros(allowed.shape, dtype=torch.float32, device=allowed.device)
    return mask.masked_fill(~allowed, float("-inf"))


def padding_adjacency(valid_BT: torch.Tensor) -> torch.Tensor:
    """Every valid token sees every valid token ("Standard TransQMIX": padding mask only)."""
    v = valid_BT.bool()
    return v.unsqueeze(1) & v.unsqueeze(2)


def _eye(t: int, device: torch.device) -> torch.Tensor:
    # built as float, then compared: ONNX Runtime has no boolean EyeLike kernel
    return torch.eye(t, device=device) > 0


def _both_valid(valid_BT: torch.Tensor) -> torch.Tensor:
    return valid_BT.unsqueeze(1) & valid_BT.unsqueeze(2)
