"""Classical coverage baselines: honest opponents for the learned policy.

Both planners see only what a vessel knows — its own noisy nav estimate, its radar/sonar
contacts (relative position, radius, type), its own coverage belief (built from its own
track and the teammates it sees), the map bounds, its index and the fleet size — and act
through the same 9 motion primitives, dynamics and noise as the learned policy.

* `Boustrophedon`: the map is cut into one vertical strip per vessel; each sweeps its strip
  in north–south lanes spaced 1.8 swath radii apart (10 % overlap), with reactive avoidance.
* `Frontier`: partitioned frontier exploration, the stronger online baseline. We chose it
  over DARP + spanning-tree coverage because DARP/STC plan offline on a known, static
  occupancy grid: in the complex harbour obstacles drift, currents and avoidance push
  vessels off their tour, GPS drifts, and without communication a vessel cannot re-run a
  joint division. Frontier exploration re-plans every step from the vessel's own belief, so
  it fills the gaps its detours leave; it keeps DARP's main idea — an equal-area, fixed
  division of the map known to every vessel from its index alone (a near-square block
  grid) — and only leaves its own region for uncovered cells elsewhere once it believes its
  region done, avoiding cells near teammates it sees. A target is the open cell nearest ahead,
  less `GAIN_M` metres for each open cell its swath would cover: it aims into open water, not
  along the edge of what it covered (which overlaps half the swath). Cells under a moving
  contact (debris riding the current) are closed only while it is there; a still contact's
  cells are closed for good. Distances are travel over the grid, not straight lines: cells
  near a contact (this step's, the last few steps' remembered, and every still one seen) cost
  `HAZARD_COST` times open water (`route_field`), so a target behind a contact is as far as
  the way round it, and with no straight line clear of hazard cells the vessel steers for the
  point of its route `ROUTE_AHEAD_M` on (`route_waypoint`) — reactive avoidance alone turned
  it back and forth in the gap between a contact and a quay.

Two entry points share one core (`act`): `act_sim(sim)` for the batched in-sim path of
`./fleet sim`, and `decide(frames)` over entity frames for the policy service.
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace

import numpy as np

from protocol.actions import ACTION_DIRS, HEADINGS_RAD, N_ACTIONS
from protocol.coverage import home_regions
from protocol.messages import N_KIN, N_TOKENS, EntityFrame, TokenType
from services.sim.config import ScenarioConfig
from services.sim.world import CoverageStencil

"""Heading of action k+1, radians counter-clockwise from east."""
LOOKAHEAD_M = 20.0
"""How far ahead a heading is checked for contacts: 8 s at cruise, time to turn past a drifting one."""
CLEARANCE_M = 6.0
"""Wanted gap between hulls / obstacle edges along the look-ahead, metres."""
EDGE_M = 2.0
"""Keep this far inside the quays..."""
EDGE_LOOK_M = 5.0
"""...checked this far ahead of the bow (the quays do not move; a short look suffices)."""
REACHED_M = 6.0
"""A waypoint counts as reached within this distance (noisy GPS, 2.5 m sigma)."""
STUCK_STEPS = 6
"""A frontier target we have not come closer to in this many steps is abandoned (likely blocked)."""
PROGRESS_M = 1.0
"""Coming this much closer to a target counts as progress."""
MEMORY_STEPS = 4
"""Contacts are remembered this many steps (8 s): past abeam, and across a missed sonar ping."""
GAIN_M = 8.0
"""A frontier target is worth this many metres of travel for each open cell its swath would cover."""
STILL_M_S = 0.25
"""A contact slower than this over ground (moored, or a slow hazard) closes its cells for good; a faster one only while it is there."""
HAZARD_MARGIN_M = 1.5
"""A route keeps this much water beyond hull and contact radius: cells closer are hazard cells."""
HAZARD_COST = 10.0
"""Entering a hazard cell costs this many times open water: routes go round contacts, never through."""
ROUTE_AHEAD_M = 15.0
"""With no straight line to the target, steer for the point of its route this far (travel) from the vessel."""
SQRT2 = math.sqrt(2.0)
OFF_MAP_M = -1e6
"""Where a point without a position fix is put: outside every grid."""


def avoid(desired_A: np.ndarray, nav_A7: np.ndarray, kin_AK7: np.ndarray, mask_AK: np.ndarray, cfg: ScenarioConfig) -> np.ndarray:
    """Reactive avoidance: the action (1..8) nearest the desired heading whose look-ahead is clear.

    For each heading at cruise speed, the closest approach to each contact over the look-ahead
    (contacts move with their own velocity: `rel_v` + own velocity; a static contact has
    rel_v = -own velocity) must leave the clearance between hull and contact edge, and the
    vessel must stay inside the harbour; if every heading is blocked, take the one with most room.
    """
    u = ACTION_DIRS[1:]  # (8, 2)
    horizon = LOOKAHEAD_M / cfg.cruise_speed
    rel = kin_AK7[:, None, :, 0:2].astype(np.float64)  # (A, 1, K, 2)
    v_contact = kin_AK7[:, None, :, 2:4] + nav_A7[:, None, None, 4:6]  # absolute contact velocity
    v_rel = v_contact - cfg.cruise_speed * u[None, :, None, :]  # (A, 8, K, 2)
    vv = (v_rel**2).sum(-1)
    t = np.clip(-(rel * v_rel).sum(-1) / np.maximum(vv, 1e-9), 0.0, horizon)
    closest = rel + v_rel * t[..., None]
    gap = np.hypot(closest[..., 0], closest[..., 1]) - kin_AK7[:, None, :, 4] - cfg.usv_radius
    gap = np.where(mask_AK[:, None, :], gap, np.inf).min(axis=2, initial=np.inf)  # (A, 8)
    ahead = nav_A7[:, None, 0:2] + u[None] * EDGE_LOOK_M
    inside = (
        (ahead[..., 0] > EDGE_M) & (ahead[..., 0] < cfg.map_w - EDGE_M) & (ahead[..., 1] > EDGE_M) & (ahead[..., 1] < cfg.map_h - EDGE_M)
    )
    turn = np.abs((HEADINGS_RAD[None, :] - desired_A[:, None] + np.pi) % (2 * np.pi) - np.pi)  # (A, 8)
    blocked = (gap < CLEARANCE_M) | ~inside
    cost = turn + np.where(blocked, 10.0 + np.clip(CLEARANCE_M - gap, 0, 20), 0.0)
    return cost.argmin(axis=1) + 1


@functools.lru_cache(maxsize=4)
def _grid_graph(H: int, W: int):
    """The 8-connected H×W grid as a CSR matrix (edges sorted by source cell) and each edge's target cell and step length (1 or √2 cells)."""
    from scipy.sparse import csr_matrix

    r, c = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    src, dst, step = [], [], []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            ok = bool(dy or dx) & (r + dy >= 0) & (r + dy < H) & (c + dx >= 0) & (c + dx < W)
            src.append((r * W + c)[ok])
            dst.append(((r + dy) * W + c + dx)[ok])
            step.append(np.full(int(ok.sum()), SQRT2 if dy and dx else 1.0))
    src, dst, step = np.concatenate(src), np.concatenate(dst), np.concatenate(step)
    order = np.lexsort((dst, src))
    src, dst, step = src[order], dst[order], step[order]
    graph = csr_matrix((step.copy(), dst, np.searchsorted(src, np.arange(H * W + 1))), shape=(H * W, H * W))
    return graph, dst, step


def route_field(cost_AHW: np.ndarray, src_rc_A2: np.ndarray, cell_m: float) -> np.ndarray:
    """(A, H, W) travel cost, metres of open water, from each source cell to every cell (8-connected grid).

    Entering a cell costs its `cost` times the step (cell_m, or √2·cell_m on a diagonal): Dijkstra on
    that grid graph (SciPy's, one source per vessel; it replaced min-plus line sweeps, which the
    demonstrator's rounds spent most of their time in).
    """
    from scipy.sparse.csgraph import dijkstra

    A, H, W = cost_AHW.shape
    graph, dst, step = _grid_graph(H, W)
    graph = graph.copy()  # its own weights: the cached graph is shared
    length = step * float(cell_m)
    flat = np.asarray(cost_AHW, np.float64).reshape(A, H * W)
    out = np.empty((A, H * W))
    for a in range(A):
        graph.data[:] = flat[a, dst] * length
        out[a] = dijkstra(graph, directed=True, indices=int(src_rc_A2[a, 0] * W + src_rc_A2[a, 1]))
    return out.reshape(A, H, W)


def route_waypoint(field_AHW: np.ndarray, target_A: np.ndarray, ahead_m: float) -> np.ndarray:
    """(A,) flat cell: walk back from each target down the field towards its source, stop `ahead_m` from it."""
    A, H, W = field_AHW.shape
    pad = np.pad(field_AHW, ((0, 0), (1, 1), (1, 1)), constant_values=np.inf)
    r, c = target_A // W, target_A % W
    rows = np.arange(A)
    offsets = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx])
    for _ in range(H + W):
        walking = field_AHW[rows, r, c] > ahead_m
        if not walking.any():
            break
        nb = pad[rows[:, None], r[:, None] + 1 + offsets[:, 0], c[:, None] + 1 + offsets[:, 1]]  # (A, 8)
        k = nb.argmin(1)
        down = walking & (nb[rows, k] < field_AHW[rows, r, c])
        r, c = np.where(down, r + offsets[k, 0], r), np.where(down, c + offsets[k, 1], c)
    return r * W + c


class ContactMemory:
    """The last few steps' contacts per vessel slot, kept in the vessel's own odometry frame.

    A forward sonar loses an obstacle once it is abeam, and a missed ping blinds it for a
    step; remembering contacts for `MEMORY_STEPS` steps (moved by their own velocity, and
    placed by dead reckoning rather than GPS, whose noise is larger) covers both.
    """

    def __init__(self, slots: int, k: int, dt: float):
        self.dt = dt
        self.odo = np.zeros((slots, 2))
        self.pos = np.zeros((slots, MEMORY_STEPS, k, 2))  # contact position in odometry frame
        self.vel = np.zeros((slots, MEMORY_STEPS, k, 2))  # contact absolute velocity
        self.rows = np.zeros((slots, MEMORY_STEPS, k, N_KIN))
        self.valid = np.zeros((slots, MEMORY_STEPS, k), dtype=bool)

    def reset(self) -> None:
        self.odo[:] = 0.0
        self.valid[:] = False

    def update(self, slot: np.ndarray, nav: np.ndarray, kin: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Store this step's contacts; return (current + remembered contacts, mask) relative to now."""
        self.odo[slot] += nav[:, 4:6] * self.dt
        self.pos[slot] = np.roll(self.pos[slot], 1, axis=1) + self.vel[slot] * self.dt
        self.vel[slot] = np.roll(self.vel[slot], 1, axis=1)
        self.rows[slot] = np.roll(self.rows[slot], 1, axis=1)
        self.valid[slot] = np.roll(self.valid[slot], 1, axis=1)
        self.pos[slot, 0] = self.odo[slot][:, None] + kin[:, :, 0:2]
        self.vel[slot, 0] = kin[:, :, 2:4] + nav[:, None, 4:6]
        self.rows[slot, 0] = kin
        self.valid[slot, 0] = mask & (kin[:, :, 5] != TokenType.TEAMMATE)  # teammates move: radar sees them anew
        A = len(slot)
        old = self.rows[slot, 1:].reshape(A, -1, N_KIN).copy()
        old[:, :, 0:2] = (self.pos[slot, 1:] - self.odo[slot][:, None, None]).reshape(A, -1, 2)
        old[:, :, 2:4] = (self.vel[slot, 1:] - nav[:, None, None, 4:6]).reshape(A, -1, 2)
        return np.concatenate([kin, old], axis=1), np.concatenate([mask, self.valid[slot, 1:].reshape(A, -1)], axis=1)


class _Planner:
    """State per vessel slot (slot = b·n_usv + usv) and the shared belief bookkeeping."""

    name = "planner"

    def __init__(self, cfg: ScenarioConfig, batch: int = 1):
        self.cfg = cfg
        self.n_usv = cfg.n_usv
        self.slots = batch * cfg.n_usv
        self.stencil = CoverageStencil(cfg)
        self.obstacle_stencil = CoverageStencil(replace(cfg, swath_radius=cfg.obstacle_radius_max))
        self.memory = ContactMemory(self.slots, N_TOKENS, cfg.dt)
        H, W = cfg.grid_shape
        self.belief = np.zeros((self.slots, H, W), dtype=bool)
        self.blocked = np.zeros((self.slots, H, W), dtype=bool)  # closed for good: under still contacts, given-up targets
        self.occupied = np.zeros((self.slots, H, W), dtype=bool)  # closed now: under moving contacts this step
        self.still = np.zeros((self.slots, H, W), dtype=bool)  # under a still contact once: routes go round it
        self.hazard_stencil = CoverageStencil(replace(cfg, swath_radius=cfg.obstacle_radius_max + cfg.usv_radius + HAZARD_MARGIN_M))
        cy = (np.arange(H) + 0.5) * cfg.cell_m
        cx = (np.arange(W) + 0.5) * cfg.cell_m
        self.cell_xy = np.stack(np.meshgrid(cx, cy), axis=-1).reshape(-1, 2)  # (H*W, 2)

    def reset(self) -> None:
        self.belief[:] = False
        self.blocked[:] = False
        self.occupied[:] = False
        self.still[:] = False
        self.memory.reset()

    def _observe(self, slot: np.ndarray, nav: np.ndarray, kin: np.ndarray, mask: np.ndarray, tracked: bool = True) -> None:
        """Mark the own swath and seen teammates' swaths covered; cells under still obstacles blocked, under moving ones occupied.

        `tracked`: the contacts carry tracked velocities (entity frames), so a still one is a moored
        hazard whose cells routes avoid for good; untracked contacts (`act_sim`) all look still.
        """
        team = mask & (kin[:, :, 5] == TokenType.TEAMMATE)
        pts = np.concatenate([nav[:, None, 0:2], nav[:, None, 0:2] + kin[:, :, 0:2]], axis=1)  # (A, 1+K, 2)
        pts = np.where(np.isfinite(pts), pts, OFF_MAP_M)  # a nav dropout marks nothing
        valid = np.concatenate([np.ones((len(slot), 1), bool), team], axis=1)
        flat, ok, _, _ = self.stencil.cells(pts)
        ok &= valid[..., None]
        rows = np.broadcast_to(slot[:, None, None], flat.shape)
        self.belief.reshape(self.slots, -1)[rows[ok], flat[ok]] = True
        obst = mask & (kin[:, :, 5] != TokenType.TEAMMATE)
        self.occupied[slot] = False
        if obst.any():
            a, k = np.nonzero(obst)
            centre = np.where(np.isfinite(nav[a, 0:2]), nav[a, 0:2] + kin[a, k, 0:2], OFF_MAP_M)
            flat, ok, cx, cy = self.obstacle_stencil.cells(centre[None])  # (1, P, K')
            ok &= (cx - centre[None, :, 0:1]) ** 2 + (cy - centre[None, :, 1:2]) ** 2 < kin[a, k, 4][None, :, None] ** 2
            rows = np.broadcast_to(slot[a][None, :, None], flat.shape)
            speed = np.hypot(kin[a, k, 2] + nav[a, 4], kin[a, k, 3] + nav[a, 5])  # over ground: rel_v + own v
            still = np.broadcast_to((speed < STILL_M_S)[None, :, None], flat.shape)
            self.blocked.reshape(self.slots, -1)[rows[ok & still], flat[ok & still]] = True
            if tracked:
                self.still.reshape(self.slots, -1)[rows[ok & still], flat[ok & still]] = True
            self.occupied.reshape(self.slots, -1)[rows[ok & ~still], flat[ok & ~still]] = True

    def act(self, slot: np.ndarray, nav: np.ndarray, kin: np.ndarray, mask: np.ndarray, tracked: bool = True) -> np.ndarray:
        """Actions (A,) for vessels in `slot` (A,) from nav (A, 7), contacts (A, K, 7), mask (A, K).

        `tracked=False`: the contacts' velocities are unknown (taken as static), as in `act_sim`.
        """
        slot = np.asarray(slot, dtype=np.int64)
        nav = np.asarray(nav, dtype=np.float64)
        kin = np.asarray(kin, dtype=np.float64)
        mask = np.asarray(mask, dtype=bool)
        if kin.shape[1] < N_TOKENS:  # the sim's view has no Self row: pad to the entity-frame width
            pad = N_TOKENS - kin.shape[1]
            kin = np.concatenate([kin, np.zeros((len(kin), pad, N_KIN))], axis=1)
            mask = np.concatenate([mask, np.zeros((len(mask), pad), dtype=bool)], axis=1)
        self._observe(slot, nav, kin, mask, tracked)
        all_kin, all_mask = self.memory.update(slot, nav, kin, mask)
        self._contacts = (all_kin, all_mask)
        desired = self._desired_heading(slot, nav)
        return avoid(desired, nav, all_kin, all_mask, self.cfg)

    def _hazard(self, slot: np.ndarray, nav: np.ndarray) -> np.ndarray:
        """(A, H, W) bool: cells a hull cannot enter with `HAZARD_MARGIN_M` to spare — near this step's and remembered
        obstacle contacts, and next to cells still contacts were ever seen on."""
        kin, mask = self._contacts
        H, W = self.cfg.grid_shape
        A = len(slot)
        still = self.still[slot]
        hazard = still.copy()
        hazard[:, 1:] |= still[:, :-1]
        hazard[:, :-1] |= still[:, 1:]
        hazard[:, :, 1:] |= still[:, :, :-1]
        hazard[:, :, :-1] |= still[:, :, 1:]
        obst = mask & (kin[:, :, 5] != TokenType.TEAMMATE)
        if obst.any():
            a, k = np.nonzero(obst)
            centre = np.where(np.isfinite(nav[a, 0:2]), nav[a, 0:2] + kin[a, k, 0:2], OFF_MAP_M)
            flat, ok, cx, cy = self.hazard_stencil.cells(centre[None])  # (1, P, K')
            reach = kin[a, k, 4] + self.cfg.usv_radius + HAZARD_MARGIN_M
            ok &= (cx - centre[None, :, 0:1]) ** 2 + (cy - centre[None, :, 1:2]) ** 2 < reach[None, :, None] ** 2
            rows = np.broadcast_to(a[None, :, None], flat.shape)
            hazard.reshape(A, -1)[rows[ok], flat[ok]] = True
        return hazard

    def _desired_heading(self, slot: np.ndarray, nav: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    # --- entry points -------------------------------------------------------------------
    def act_sim(self, sim) -> np.ndarray:
        """Batched in-sim path: actions (B, n_usv) from what every vessel of `sim` knows now."""
        nav, kin, mask = sim.vessel_view()
        slot = np.arange(sim.batch * sim.n_usv)
        return self.act(slot, nav, kin, mask, tracked=False).reshape(sim.batch, sim.n_usv)

    def decide(self, frames: list[EntityFrame], tracked: bool = True, slots: np.ndarray | None = None) -> np.ndarray:
        """Actions (len(frames),) from entity frames; `tracked` as for `act`.

        `slots`: each frame's vessel slot (b·n_usv + usv) when the frames come from several worlds
        (training collectors); default: one world, slot = frame.usv.
        """
        if not frames:
            return np.zeros(0, dtype=np.int64)
        slot = np.array([f.usv for f in frames], dtype=np.int64) if slots is None else np.asarray(slots, dtype=np.int64)
        if len(slot) != len(frames):
            raise ValueError(f"{len(slot)} slots for {len(frames)} frames")
        if slot.max() >= self.slots:
            raise ValueError(f"frame from usv {slot.max()} but this planner was built for {self.n_usv} vessels")
        nav = np.stack([np.asarray(f.nav, np.float64) for f in frames])
        kin = np.stack([np.asarray(f.kinematics, np.float64) for f in frames])
        types = np.stack([np.asarray(f.types) for f in frames])
        mask = np.stack([np.asarray(f.mask, bool) for f in frames]) & (types != TokenType.SELF) & (types != TokenType.PAD)
        kin = kin.copy()
        kin[:, :, 5] = types  # the token type is authoritative
        return self.act(slot, nav, kin, mask, tracked)


class Boustrophedon(_Planner):
    """Partitioned boustrophedon: one vertical strip per vessel, north–south lanes."""

    name = "boustrophedon"

    def __init__(self, cfg: ScenarioConfig, batch: int = 1):
        super().__init__(cfg, batch)
        strip = cfg.map_w / cfg.n_usv
        lane = 1.8 * cfg.swath_radius
        n_lanes = max(1, math.ceil(strip / lane))
        lanes_x = np.arange(n_lanes) * min(lane, strip / n_lanes) + min(lane, strip / n_lanes) / 2  # (L,)
        y_lo, y_hi = cfg.swath_radius * 0.8, cfg.map_h - cfg.swath_radius * 0.8
        wps = []
        for k in range(n_lanes):  # lane k runs north when even, south when odd
            ys = (y_lo, y_hi) if k % 2 == 0 else (y_hi, y_lo)
            wps += [(lanes_x[k], ys[0]), (lanes_x[k], ys[1])]
        tour = np.array(wps)  # (2L, 2) in strip coordinates
        offsets = np.arange(cfg.n_usv) * strip
        self.tours = tour[None] + np.stack([offsets, np.zeros_like(offsets)], axis=1)[:, None]  # (N, 2L, 2)
        self.wp_idx = np.zeros(self.slots, dtype=np.int64)

    def reset(self) -> None:
        super().reset()
        self.wp_idx[:] = 0

    def _desired_heading(self, slot: np.ndarray, nav: np.ndarray) -> np.ndarray:
        usv = slot % self.n_usv
        n_wp = self.tours.shape[1]
        for _ in range(2):  # at most two waypoints can be passed in one step
            idx = np.minimum(self.wp_idx[slot], n_wp - 1)
            wp = self.tours[usv, idx]
            reached = np.linalg.norm(wp - nav[:, 0:2], axis=1) < REACHED_M
            # A lane end also counts as reached once the vessel is level with it (drift, detours).
            lane_end = (idx % 2 == 1) & (np.abs(wp[:, 1] - nav[:, 1]) < REACHED_M)
            self.wp_idx[slot] = np.where(reached | lane_end, self.wp_idx[slot] + 1, self.wp_idx[slot])
        done = self.wp_idx[slot] >= n_wp
        idx = np.minimum(self.wp_idx[slot], n_wp - 1)
        wp = np.where(done[:, None], self.tours[usv, 0], self.tours[usv, idx])  # tour done: start again
        self.wp_idx[slot] = np.where(done, 0, self.wp_idx[slot])
        to = wp - nav[:, 0:2]
        return np.arctan2(to[:, 1], to[:, 0])


def block_regions(cfg: ScenarioConfig) -> np.ndarray:
    """(N, H, W) bool: the vessels' home regions (`protocol.coverage.home_regions`) on the scenario's grid."""
    return home_regions(cfg.n_usv, cfg.map_w, cfg.map_h, cfg.cell_m)


class Frontier(_Planner):
    """Partitioned frontier exploration over the vessel's own coverage belief."""

    name = "frontier"

    def __init__(self, cfg: ScenarioConfig, batch: int = 1):
        super().__init__(cfg, batch)
        self.regions = block_regions(cfg).reshape(cfg.n_usv, -1)  # (N, H*W)
        self.target = np.full(self.slots, -1, dtype=np.int64)
        self.age = np.zeros(self.slots, dtype=np.int64)  # steps since the target last came closer
        self.best = np.full(self.slots, np.inf)  # closest we have been to the target
        # SciPy's import and the grid graph (~0.3 s) are paid here, at load, not on a vessel's first decision
        route_field(np.ones((1, *cfg.grid_shape)), np.zeros((1, 2), np.int64), cfg.cell_m)

    def reset(self) -> None:
        super().reset()
        self.target[:] = -1
        self.age[:] = 0
        self.best[:] = np.inf

    def _desired_heading(self, slot: np.ndarray, nav: np.ndarray) -> np.ndarray:
        A = len(slot)
        rows = np.arange(A)
        belief = self.belief[slot].reshape(A, -1)
        occupied = self.occupied[slot].reshape(A, -1)
        open_ = ~belief & ~self.blocked[slot].reshape(A, -1) & ~occupied  # (A, H*W)
        hazard = self._hazard(slot, nav)
        H, W = self.cfg.grid_shape
        fix = np.isfinite(nav[:, 0:2]).all(1)  # a nav dropout: no position to route from (the heading is kept)
        xy0 = np.where(fix[:, None], nav[:, 0:2], 0.0)
        here = np.stack([np.clip(xy0[:, 1] // self.cfg.cell_m, 0, H - 1), np.clip(xy0[:, 0] // self.cfg.cell_m, 0, W - 1)], 1).astype(np.int64)
        field = route_field(1.0 + (HAZARD_COST - 1.0) * hazard, here, self.cfg.cell_m)  # (A, H, W) travel from here
        route = field.reshape(A, -1)
        cur = self.target[slot]
        have = cur >= 0
        dist = route[rows, np.maximum(cur, 0)]
        closer = fix & (dist < self.best[slot] - PROGRESS_M)
        self.best[slot] = np.where(closer, dist, self.best[slot])
        self.age[slot] = np.where(closer, 0, self.age[slot] + fix)  # no fix, no progress to judge
        still = have & open_[rows, np.maximum(cur, 0)] & (self.age[slot] < STUCK_STEPS)
        # A target we stopped closing on (behind an obstacle) is given up, unless a moving contact is on it now.
        stale = have & ~still & (self.age[slot] >= STUCK_STEPS) & ~occupied[rows, np.maximum(cur, 0)]
        if stale.any():
            self.blocked.reshape(self.slots, -1)[slot[stale], cur[stale]] = True
        need = ~still & fix
        if need.any():
            s = np.flatnonzero(need)
            self.target[slot[s]] = self._choose(slot[s], nav[s], open_[s], route[s])
            self.age[slot[s]] = 0
            self.best[slot[s]] = np.inf
        tgt = self.target[slot]
        xy = np.where((tgt >= 0)[:, None], self.cell_xy[np.maximum(tgt, 0)], nav[:, 0:2])
        # No straight line clear of hazard cells: steer for the point of the route `ROUTE_AHEAD_M` on.
        blocked = fix & (tgt >= 0) & ~self._line_clear(xy0, np.where(fix[:, None], xy, 0.0), hazard)
        if blocked.any():
            b = np.flatnonzero(blocked)
            xy[b] = self.cell_xy[route_waypoint(field[b], tgt[b], ROUTE_AHEAD_M)]
        to = xy - nav[:, 0:2]
        hdg = np.arctan2(to[:, 1], to[:, 0])
        return np.where(fix & (tgt >= 0) & (np.hypot(to[:, 0], to[:, 1]) > 1e-6), hdg, nav[:, 2])

    def _line_clear(self, a_A2: np.ndarray, b_A2: np.ndarray, hazard_AHW: np.ndarray) -> np.ndarray:
        """(A,) True where the segment a→b (sampled every half cell, the start cell left out) crosses no hazard cell."""
        H, W = self.cfg.grid_shape
        n = int(math.ceil(math.hypot(self.cfg.map_w, self.cfg.map_h) / (0.5 * self.cfg.cell_m))) + 1
        f = np.linspace(0.0, 1.0, n)
        p = a_A2[:, None] + (b_A2 - a_A2)[:, None] * f[None, :, None]  # (A, n, 2)
        r = np.clip((p[..., 1] // self.cfg.cell_m).astype(np.int64), 0, H - 1)
        c = np.clip((p[..., 0] // self.cfg.cell_m).astype(np.int64), 0, W - 1)
        hit = hazard_AHW[np.arange(len(a_A2))[:, None], r, c]
        start = (r == r[:, :1]) & (c == c[:, :1])
        return ~(hit & ~start).any(1)

    def _choose(self, slot: np.ndarray, nav: np.ndarray, open_: np.ndarray, route: np.ndarray | None = None) -> np.ndarray:
        """Nearest open cell by route (`route`: (A, H*W) travel to each cell; None: straight lines), own region first,
        preferring cells ahead (fewer turns) and in open water."""
        usv = slot % self.n_usv
        rel = self.cell_xy[None] - nav[:, None, 0:2]  # (A, C, 2)
        dist = np.hypot(rel[..., 0], rel[..., 1]) if route is None else route
        turn = np.abs((np.arctan2(rel[..., 1], rel[..., 0]) - nav[:, 2:3] + np.pi) % (2 * np.pi) - np.pi)
        cost = dist + 8.0 * turn - GAIN_M * self._swath_gain(open_) + np.where(self.regions[usv], 0.0, 1e4)
        # A cell the swath would cover from here is no goal; aim a little beyond it.
        cost = np.where(open_ & (dist > self.cfg.swath_radius * 0.5), cost, np.inf)
        best = cost.argmin(axis=1)
        found = np.isfinite(cost[np.arange(len(slot)), best])
        return np.where(found, best, -1)

    def _swath_gain(self, open_: np.ndarray) -> np.ndarray:
        """(A, H*W): how many open cells a swath centred on each cell would cover (cell centres within the swath radius)."""
        H, W = self.cfg.grid_shape
        r = int(self.cfg.swath_radius // self.cfg.cell_m)
        grid = np.pad(open_.reshape(len(open_), H, W).astype(np.float32), ((0, 0), (r, r), (r, r)))
        gain = np.zeros((len(open_), H, W), np.float32)
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                if math.hypot(dx, dy) * self.cfg.cell_m <= self.cfg.swath_radius:
                    gain += grid[:, r + dy : r + dy + H, r + dx : r + dx + W]
        return gain.reshape(len(open_), -1)


class RandomPolicy:
    """Uniformly random primitives (seeded): the floor every planner must beat."""

    name = "random"

    def __init__(self, cfg: ScenarioConfig, batch: int = 1, seed: int = 0):
        self.cfg, self.batch = cfg, batch
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def act_sim(self, sim) -> np.ndarray:
        return self.rng.integers(0, N_ACTIONS, size=(sim.batch, sim.n_usv))

    def decide(self, frames: list[EntityFrame], tracked: bool = True, slots: np.ndarray | None = None) -> np.ndarray:
        return self.rng.integers(0, N_ACTIONS, size=len(frames))


class HoldPolicy:
    """Every vessel holds station: zero coverage gain, the failsafe's behaviour."""

    name = "hold"

    def __init__(self, cfg: ScenarioConfig, batch: int = 1, seed: int = 0):
        self.cfg, self.batch = cfg, batch

    def reset(self) -> None:
        pass

    def act_sim(self, sim) -> np.ndarray:
        return np.zeros((sim.batch, sim.n_usv), dtype=np.int64)

    def decide(self, frames: list[EntityFrame], tracked: bool = True, slots: np.ndarray | None = None) -> np.ndarray:
        return np.zeros(len(frames), dtype=np.int64)


POLICIES = {"boustrophedon": Boustrophedon, "frontier": Frontier, "random": RandomPolicy, "hold": HoldPolicy}


def make_policy(name: str, cfg: ScenarioConfig, batch: int = 1, seed: int = 0):
    """A baseline by name (`boustrophedon`, `frontier`, `random`, `hold`)."""
    if name not in POLICIES:
        raise ValueError(f"unknown baseline {name!r}; expected one of {sorted(POLICIES)}")
    cls = POLICIES[name]
    return cls(cfg, batch, seed) if name in ("random", "hold") else cls(cfg, batch)


def make_advisor(advice: str, cfg: ScenarioConfig, batch: int = 1, seed: int = 0):
    """The planner an agent with `AgentConfig.advice` reads beside its frames (`make_policy(advice, ...)`); None for ""."""
    return make_policy(advice, cfg, batch=batch, seed=seed) if advice else None
