"""World state and physics of B independent harbours, advanced together with NumPy.

Shapes: B worlds, N vessels, M obstacles, H×W coverage cells. No Python loop over vessels
or obstacles: every update is an array operation over (B, N, ...) or (B, M, ...).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from protocol.actions import ACTION_DIRS, HOLD
from services.sim.config import ScenarioConfig


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angle wrapped to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def start_slots(cfg: ScenarioConfig) -> np.ndarray:
    """(N, 2) launch slots along the south quay, centred, `start_spacing` apart."""
    i = np.arange(cfg.n_usv, dtype=np.float64)
    x = cfg.map_w / 2 + (i - (cfg.n_usv - 1) / 2) * cfg.start_spacing
    x = np.clip(x, cfg.usv_radius + 1, cfg.map_w - cfg.usv_radius - 1)
    return np.stack([x, np.full_like(x, cfg.start_y)], axis=1)


@dataclass
class World:
    """Mutable state of B worlds (all arrays float64 unless noted)."""

    pos_BN2: np.ndarray
    heading_BN: np.ndarray
    speed_BN: np.ndarray  # speed through water
    vel_BN2: np.ndarray  # velocity over ground (water velocity + current)
    wp_BN2: np.ndarray  # waypoint of the current action
    action_BN: np.ndarray  # int
    energy_used_BN: np.ndarray  # sum |v_water|^2 dt
    path_len_BN: np.ndarray  # distance over ground
    obs_pos_BM2: np.ndarray
    obs_vel_BM2: np.ndarray  # velocity over ground (own walk + current for floating obstacles)
    obs_walk_BM2: np.ndarray  # own random-walk velocity through the water
    obs_r_BM: np.ndarray
    obs_sub_BM: np.ndarray  # bool: submerged
    drift_B2: np.ndarray  # uniform current
    vortex_c_B2: np.ndarray
    vortex_sign_B: np.ndarray
    cover_BHW: np.ndarray  # bool
    passable_BHW: np.ndarray  # bool
    contact_obs_BNM: np.ndarray  # bool, in contact now
    contact_usv_BNN: np.ndarray  # bool, in contact now (symmetric)
    collisions_BN: np.ndarray  # int, cumulative contact events per vessel
    start_BN2: np.ndarray

    def worlds(self, lo: int, hi: int) -> World:
        """A view of worlds lo..hi-1 (arrays shared, not copied)."""
        return World(**{f.name: getattr(self, f.name)[lo:hi] for f in fields(self)})


def new_world(cfg: ScenarioConfig, batch: int, rng: np.random.Generator) -> World:
    """Sample B fresh worlds: obstacles clear of the launch slots, current field, empty coverage."""
    B, N, M = batch, cfg.n_usv, cfg.n_obstacles
    start = np.broadcast_to(start_slots(cfg), (B, N, 2)).copy()
    r = rng.uniform(cfg.obstacle_radius_min, cfg.obstacle_radius_max, size=(B, M))
    # Oversample candidate centres and keep the first M that clear the launch area.
    K = max(4 * M, 16)
    lo = cfg.obstacle_radius_max + 2.0
    cand = np.stack(
        [rng.uniform(lo, cfg.map_w - lo, size=(B, K)), rng.uniform(lo, cfg.map_h - lo, size=(B, K))], axis=-1
    )
    d = np.linalg.norm(cand[:, :, None, :] - start[:, None, :, :], axis=-1).min(axis=2)  # (B, K)
    ok = d > cfg.start_clearance + cfg.obstacle_radius_max
    order = np.argsort(~ok, axis=1, kind="stable")[:, :M]  # valid ones first
    obs_pos = np.take_along_axis(cand, order[..., None], axis=1)
    sub = rng.random((B, M)) < cfg.submerged_fraction
    ang = rng.uniform(-np.pi, np.pi, size=(B, M))
    spd = rng.uniform(0.0, 1.0, size=(B, M)) * _walk_cap(cfg, sub)
    obs_walk = np.stack([np.cos(ang), np.sin(ang)], axis=-1) * spd[..., None]

    da = rng.uniform(-np.pi, np.pi, size=B)
    drift = np.stack([np.cos(da), np.sin(da)], axis=-1) * cfg.current_speed
    vortex_c = np.stack([rng.uniform(0.25, 0.75, B) * cfg.map_w, rng.uniform(0.35, 0.75, B) * cfg.map_h], axis=-1)
    vortex_sign = np.where(rng.random(B) < 0.5, -1.0, 1.0)

    H, W = cfg.grid_shape
    fixed = ~_moves(cfg, sub)  # (B, M): obstacles that never move block the cells under them for good
    if not fixed.any():
        passable = np.ones((B, H, W), dtype=bool)
    else:
        cy = (np.arange(H) + 0.5) * cfg.cell_m
        cx = (np.arange(W) + 0.5) * cfg.cell_m
        centres = np.stack(np.meshgrid(cx, cy), axis=-1).reshape(-1, 2)  # (H*W, 2) x, y
        inside = np.linalg.norm(centres[None, :, None, :] - obs_pos[:, None, :, :], axis=-1) < r[:, None, :]
        passable = (~(inside & fixed[:, None, :]).any(axis=2)).reshape(B, H, W)  # a cell under a fixed obstacle is not water

    heading = np.full((B, N), np.pi / 2)
    return World(
        pos_BN2=start.copy(),
        heading_BN=heading,
        speed_BN=np.zeros((B, N)),
        vel_BN2=np.zeros((B, N, 2)),
        wp_BN2=start.copy(),
        action_BN=np.zeros((B, N), dtype=np.int64),
        energy_used_BN=np.zeros((B, N)),
        path_len_BN=np.zeros((B, N)),
        obs_pos_BM2=obs_pos,
        obs_vel_BM2=obs_walk.copy(),
        obs_walk_BM2=obs_walk,
        obs_r_BM=r,
        obs_sub_BM=sub,
        drift_B2=drift,
        vortex_c_B2=vortex_c,
        vortex_sign_B=vortex_sign,
        cover_BHW=np.zeros((B, H, W), dtype=bool),
        passable_BHW=passable,
        contact_obs_BNM=np.zeros((B, N, M), dtype=bool),
        contact_usv_BNN=np.zeros((B, N, N), dtype=bool),
        collisions_BN=np.zeros((B, N), dtype=np.int64),
        start_BN2=start,
    )


def current_at(cfg: ScenarioConfig, w: World, p_BX2: np.ndarray) -> np.ndarray:
    """Current velocity (B, X, 2) at points (B, X, 2): uniform drift plus a Rankine vortex."""
    out = np.broadcast_to(w.drift_B2[:, None, :], p_BX2.shape).copy()
    if cfg.vortex_speed > 0:
        rel = p_BX2 - w.vortex_c_B2[:, None, :]
        dist = np.hypot(rel[..., 0], rel[..., 1])
        R = cfg.vortex_radius
        prof = np.where(dist < R, dist / R, R / np.maximum(dist, 1e-9)) * cfg.vortex_speed
        tang = np.stack([-rel[..., 1], rel[..., 0]], axis=-1) / np.maximum(dist, 1e-9)[..., None]
        out += tang * (prof * w.vortex_sign_B[:, None])[..., None]
    return out


def set_actions(cfg: ScenarioConfig, w: World, actions_BN: np.ndarray) -> None:
    """Turn motion primitives into waypoints: hold = the current position, move = far ahead."""
    a = np.asarray(actions_BN, dtype=np.int64)
    lookahead = 2.0 * cfg.cruise_speed * cfg.dt  # beyond the step so it is never reached within it
    w.wp_BN2 = np.where((a == HOLD)[..., None], w.pos_BN2, w.pos_BN2 + ACTION_DIRS[a] * lookahead)
    w.action_BN = a


def integrate(cfg: ScenarioConfig, w: World, h: float, near: NearPairs) -> None:
    """One sub-step of h seconds: waypoint controller, rate limits, current drift, map walls."""
    to = w.wp_BN2 - w.pos_BN2
    d = np.hypot(to[..., 0], to[..., 1])
    unit = to / np.maximum(d, 1e-9)[..., None]
    hold = w.action_BN == HOLD
    want_g = np.where(hold, np.minimum(cfg.cruise_speed, cfg.controller_gain * d), cfg.cruise_speed)
    cur = current_at(cfg, w, w.pos_BN2)
    want_w = unit * want_g[..., None] - cur  # water-relative velocity that gives the wanted ground track
    want_spd = np.minimum(np.hypot(want_w[..., 0], want_w[..., 1]), cfg.max_speed)
    want_hdg = np.where(want_spd > 0.05, np.arctan2(want_w[..., 1], want_w[..., 0]), w.heading_BN)
    err = wrap_angle(want_hdg - w.heading_BN)
    max_turn = cfg.max_turn_rate * h
    w.heading_BN = wrap_angle(w.heading_BN + np.minimum(np.maximum(err, -max_turn), max_turn))
    # Slow down while pointing away from where we want to go; no reversing.
    want_spd = want_spd * np.maximum(np.cos(err), 0.0)
    max_dv = cfg.max_accel * h
    dv = np.minimum(np.maximum(want_spd - w.speed_BN, -max_dv), max_dv)
    w.speed_BN = np.minimum(np.maximum(w.speed_BN + dv, 0.0), cfg.max_speed)
    v_water = np.stack([np.cos(w.heading_BN), np.sin(w.heading_BN)], axis=-1) * w.speed_BN[..., None]
    w.vel_BN2 = v_water + cur
    old = w.pos_BN2
    new = old + w.vel_BN2 * h
    r = cfg.usv_radius
    new = np.minimum(np.maximum(new, r), np.array([cfg.map_w - r, cfg.map_h - r]))
    new = _push_out_of_obstacles(cfg, w, new, near)
    step = new - old
    w.path_len_BN += np.hypot(step[..., 0], step[..., 1])
    w.energy_used_BN += w.speed_BN**2 * h
    w.pos_BN2 = new


class NearPairs:
    """Vessel–obstacle pairs that can touch within one decision step (broad phase, once per step).

    A vessel moves at most (max_speed + current) · dt and an obstacle at most drift · dt, so
    every other pair is surely apart for the whole step; sub-steps check only these pairs.
    """

    def __init__(self, cfg: ScenarioConfig, w: World):
        slack = (cfg.max_speed + cfg.current_speed + cfg.vortex_speed + cfg.obstacle_drift_max) * cfg.dt + 1.0
        dx = w.pos_BN2[:, :, None, 0] - w.obs_pos_BM2[:, None, :, 0]
        dy = w.pos_BN2[:, :, None, 1] - w.obs_pos_BM2[:, None, :, 1]
        reach = w.obs_r_BM[:, None, :] + cfg.usv_radius + cfg.safety_margin + slack
        self.b, self.i, self.m = np.nonzero(dx * dx + dy * dy < reach * reach)

    def distances(self, w: World) -> tuple[np.ndarray, np.ndarray]:
        """(vector obstacle -> vessel (P, 2), distance (P,)) for the near pairs now."""
        rel = w.pos_BN2[self.b, self.i] - w.obs_pos_BM2[self.b, self.m]
        return rel, np.hypot(rel[:, 0], rel[:, 1])


def _push_out_of_obstacles(cfg: ScenarioConfig, w: World, p_BN2: np.ndarray, near: NearPairs) -> np.ndarray:
    """Hulls do not pass through obstacles: project a penetrating hull onto the contact circle."""
    if near.b.size == 0:
        return p_BN2
    rel = p_BN2[near.b, near.i] - w.obs_pos_BM2[near.b, near.m]
    dist = np.sqrt((rel**2).sum(-1))
    pen = np.maximum(w.obs_r_BM[near.b, near.m] + cfg.usv_radius - dist, 0.0)
    if not pen.any():
        return p_BN2
    out = p_BN2.copy()
    np.add.at(out, (near.b, near.i), rel / np.maximum(dist, 1e-9)[:, None] * pen[:, None])
    return out


def _walk_cap(cfg: ScenarioConfig, sub_BM: np.ndarray) -> np.ndarray:
    """(B, M) cap of each obstacle's own random-walk speed: floating debris vs submerged hazards."""
    sub_cap = cfg.submerged_drift_max if cfg.submerged_motion == "slow" else 0.0
    return np.where(sub_BM, sub_cap, cfg.obstacle_drift_max)


def _moves(cfg: ScenarioConfig, sub_BM: np.ndarray) -> np.ndarray:
    """(B, M) obstacles that ever move: a walk of their own, or floating in a current."""
    currents = (cfg.current_speed > 0 or cfg.vortex_speed > 0) and cfg.surface_current_factor > 0
    return (_walk_cap(cfg, sub_BM) > 0) | (~sub_BM & currents)


def move_obstacles(cfg: ScenarioConfig, w: World, h: float, rng: np.random.Generator) -> None:
    """Move obstacles for h seconds: floating ones ride the current plus a small walk of their own.

    Floating (surface) debris is advected by the current at its position and random-walks
    through the water (capped at `obstacle_drift_max`); it leaves the harbour across an edge
    and re-enters across the opposite one, fully outside first, so the current flows through
    and the debris density stays constant. Submerged hazards are moored, or creep at
    `submerged_drift_max` and bounce off the quays (`submerged_motion`).
    """
    moving = _moves(cfg, w.obs_sub_BM)
    if w.obs_r_BM.shape[1] == 0 or not moving.any():
        return
    cap = _walk_cap(cfg, w.obs_sub_BM)[..., None]
    if (cap > 0).any():
        walk = w.obs_walk_BM2 + rng.normal(0.0, cfg.obstacle_walk_sigma, w.obs_walk_BM2.shape)
        spd = np.linalg.norm(walk, axis=-1, keepdims=True)
        w.obs_walk_BM2 = walk * np.minimum(1.0, cap / np.maximum(spd, 1e-9))
    floating = ~w.obs_sub_BM[..., None]
    vel = w.obs_walk_BM2 + np.where(floating, current_at(cfg, w, w.obs_pos_BM2) * cfg.surface_current_factor, 0.0)
    p = w.obs_pos_BM2 + vel * h
    lim = np.array([cfg.map_w, cfg.map_h])
    r = w.obs_r_BM[..., None]
    # Floating debris: through-flow with periodic re-entry, [-r, L + r) in each axis.
    wrapped = np.mod(p + r, lim + 2 * r) - r
    # Submerged hazards: bounce their walk off the quays.
    low, high = p < r, p > lim - r
    bounce = ~floating & (low | high)
    w.obs_walk_BM2 = np.where(bounce, -w.obs_walk_BM2, w.obs_walk_BM2)
    clamped = np.minimum(np.maximum(p, r), lim - r)
    w.obs_pos_BM2 = np.where(floating, wrapped, clamped)
    w.obs_vel_BM2 = vel


def contact_events(cfg: ScenarioConfig, w: World, near: NearPairs, log: list | None = None) -> np.ndarray:
    """Update contact states; return new contact events per world (B,) (rising edges only).

    A vessel–obstacle event counts once; a vessel–vessel event counts once for the pair
    (and once in each vessel's own tally). With `log`, each event is appended as
    `(world, vessel, "obstacle", m)` or `(world, vessel i, "vessel", j)` with i < j.
    """
    B, N = w.pos_BN2.shape[:2]
    margin = cfg.safety_margin
    events = np.zeros(B, dtype=np.int64)
    _, d_o = near.distances(w)
    touching = d_o < w.obs_r_BM[near.b, near.m] + cfg.usv_radius + margin
    was = w.contact_obs_BNM[near.b, near.i, near.m]
    w.contact_obs_BNM[:] = False  # pairs outside the broad phase are surely apart
    w.contact_obs_BNM[near.b, near.i, near.m] = touching
    new_o = touching & ~was
    if new_o.any():
        np.add.at(w.collisions_BN, (near.b[new_o], near.i[new_o]), 1)
        events += np.bincount(near.b[new_o], minlength=B)
        if log is not None:
            log.extend((int(b), int(i), "obstacle", int(m)) for b, i, m in zip(near.b[new_o], near.i[new_o], near.m[new_o], strict=True))
    rel = w.pos_BN2[:, :, None, :] - w.pos_BN2[:, None, :, :]
    c_u = (rel[..., 0] ** 2 + rel[..., 1] ** 2) < (2 * cfg.usv_radius + margin) ** 2
    c_u &= ~np.eye(N, dtype=bool)[None]
    new_u = c_u & ~w.contact_usv_BNN
    w.contact_usv_BNN = c_u
    if new_u.any():
        w.collisions_BN += new_u.sum(axis=2)
        events += np.triu(new_u, 1).sum(axis=(1, 2))
        if log is not None:
            log.extend((int(b), int(i), "vessel", int(j)) for b, i, j in zip(*np.nonzero(np.triu(new_u, 1)), strict=True))
    return events


class CoverageStencil:
    """Cells whose centre lies within the swath radius of a point, as flat grid indices."""

    def __init__(self, cfg: ScenarioConfig):
        self.cell = cfg.cell_m
        self.H, self.W = cfg.grid_shape
        self.radius = cfg.swath_radius
        k = int(np.ceil(cfg.swath_radius / cfg.cell_m + 0.5))
        off = np.arange(-k, k + 1)
        self.drow, self.dcol = (a.ravel() for a in np.meshgrid(off, off, indexing="ij"))  # (K,)

    def cells(self, p_BX2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(flat index (B, X, K), valid (B, X, K), centre x, centre y) of candidate cells near points."""
        row0 = np.floor(p_BX2[..., 1] / self.cell).astype(np.int64)
        col0 = np.floor(p_BX2[..., 0] / self.cell).astype(np.int64)
        row = row0[..., None] + self.drow
        col = col0[..., None] + self.dcol
        cx = (col + 0.5) * self.cell
        cy = (row + 0.5) * self.cell
        inside = (row >= 0) & (row < self.H) & (col >= 0) & (col < self.W)
        near = (cx - p_BX2[..., 0:1]) ** 2 + (cy - p_BX2[..., 1:2]) ** 2 <= self.radius**2
        flat = np.minimum(np.maximum(row, 0), self.H - 1) * self.W + np.minimum(np.maximum(col, 0), self.W - 1)
        return flat, inside & near, cx, cy

    def mark(self, cover_BHW: np.ndarray, p_BX2: np.ndarray) -> None:
        """Mark every cell within the swath of each point as covered (in place)."""
        flat, valid, _, _ = self.cells(p_BX2)
        B = cover_BHW.shape[0]
        b = np.broadcast_to(np.arange(B)[:, None, None], flat.shape)
        cover_BHW.reshape(B, -1)[b[valid], flat[valid]] = True


def covered_count(w: World) -> np.ndarray:
    """Covered passable cells per world (B,)."""
    B = w.cover_BHW.shape[0]
    return np.count_nonzero((w.cover_BHW & w.passable_BHW).reshape(B, -1), axis=1)
