"""Entity builder and coverage belief: tracks -> 16 tokens with mask; own egocentric coverage crop and global view.

Pure logic. Token 0 is Self: rel_x = rel_y = 0, (rel_vx, rel_vy) = own velocity estimate,
radius = own hull radius, type SELF, confidence 1. Then up to 5 teammates and up to 10
obstacles within 30 m, each group by distance; the rest is padding (zeros, type PAD, mask
False). Columns follow `protocol.messages.KINEMATICS_COLUMNS`.
"""

from __future__ import annotations

import numpy as np

from protocol.coverage import CELL_M, SWATH_RADIUS_M, CoverageGrid
from protocol.messages import (
    ENTITY_RANGE_M,
    GLOBAL_CHANNELS,
    GLOBAL_SIZE,
    MAX_OBSTACLES,
    MAX_TEAMMATES,
    N_KIN,
    N_TOKENS,
    TokenType,
)


def build_entities(
    rel_xy_T2: np.ndarray,
    rel_v_T2: np.ndarray,
    radius_T: np.ndarray,
    types_T: np.ndarray,
    conf_T: np.ndarray,
    own_v_xy: np.ndarray,
    own_radius: float,
    range_m: float = ENTITY_RANGE_M,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(kinematics (16, 7), mask (16,), types (16,)) from per-track relative state."""
    kin = np.zeros((N_TOKENS, N_KIN), np.float32)
    mask = np.zeros(N_TOKENS, bool)
    types = np.full(N_TOKENS, int(TokenType.PAD), np.uint8)
    kin[0] = (0.0, 0.0, own_v_xy[0], own_v_xy[1], own_radius, int(TokenType.SELF), 1.0)
    mask[0], types[0] = True, int(TokenType.SELF)
    dist = np.linalg.norm(rel_xy_T2, axis=1) if len(rel_xy_T2) else np.zeros(0)
    near = dist <= range_m
    mates = np.flatnonzero(near & (types_T == int(TokenType.TEAMMATE)))
    obst = np.flatnonzero(near & np.isin(types_T, (int(TokenType.OBSTACLE_SURFACE), int(TokenType.OBSTACLE_SUBMERGED))))
    order = [*mates[np.argsort(dist[mates], kind="stable")][:MAX_TEAMMATES], *obst[np.argsort(dist[obst], kind="stable")][:MAX_OBSTACLES]]
    for row, i in enumerate(order, start=1):
        kin[row] = (*rel_xy_T2[i], *rel_v_T2[i], radius_T[i], types_T[i], conf_T[i])
        mask[row], types[row] = True, types_T[i]
    return kin, mask, types


def global_block_cells(rows: int, cols: int, size: int = GLOBAL_SIZE) -> int:
    """Cells per side of one block of the global view: the smallest with the whole harbour in view from any position in it
    (the own cell sits k//2 cells into the centre block, so (G − G//2)·k − k//2 cells lie ahead of it; complex: 6 cells, 30 m)."""
    k, extent = 1, max(rows, cols)
    while (size - size // 2) * k - k // 2 < extent:
        k += 1
    return k


ROW_SUM_MIN_GRIDS = 16
"""`global_views` takes the corners' sums as matrix products from this many grids on (the fast lane's B·N); below, NumPy's cumsum is cheaper."""


class RegionSums:
    """Summed-area tables of home regions, built once: a region is fixed for an episode (`protocol.coverage.home_regions`),
    so `global_views` need not sum it again at every step (the fast lane's B·N regions were a third of its frame time).

    `masks_RHW` are R region masks; `index_B` picks each of B grids' region (default: grid b has region b)."""

    def __init__(self, masks_RHW: np.ndarray, index_B: np.ndarray | None = None) -> None:
        m = np.asarray(masks_RHW, bool)
        if m.ndim != 3:
            raise ValueError(f"region masks must be (R, H, W), got shape {m.shape}")
        R, H, W = m.shape
        self.shape = (H, W)
        self.table = np.zeros((R, H + 1, W + 1), np.int32)
        self.table[:, 1:, 1:] = m.cumsum(1, dtype=np.int32).cumsum(2)  # counts of cells
        self.index = np.arange(R) if index_B is None else np.asarray(index_B, np.int64)
        if self.index.ndim != 1 or (len(self.index) and not (0 <= self.index.min() and self.index.max() < R)):
            raise ValueError(f"region index must pick rows of the {R} regions, got {self.index}")


def global_views(
    grid_BHW: np.ndarray, xy_B2: np.ndarray, cell_m: float, size: int = GLOBAL_SIZE, region_BHW: np.ndarray | RegionSums | None = None
) -> np.ndarray:
    """(B, 3, G, G) egocentric global views of B belief grids (1 = believed covered), centred on each position.

    The whole harbour at a coarse scale (Theile, Bayerlein et al.'s global map for coverage
    planning): block (i, j) spans `global_block_cells` cells each way, block (G//2, G//2) holds
    the vessel's own cell; channel 0 is the share of the block's cells that lie in the harbour and
    are believed uncovered (the work left there), channel 1 the share that lies in the harbour,
    channel 2 the share in the vessel's home region (`region_BHW`, `protocol.coverage.home_regions`:
    the division of labour every vessel knows from its index; zeros when None; or their `RegionSums`, summed once). North-up, row i
    northward like the crop. A position that is not finite gives all zeros. Exact block sums from
    summed-area tables (corners clipped to the harbour)."""
    g = np.asarray(grid_BHW, np.float32)
    B, H, W = g.shape
    k = global_block_cells(H, W, size)
    xy = np.asarray(xy_B2, np.float64).reshape(B, 2)
    ok = np.isfinite(xy).all(1)
    xy = np.where(ok[:, None], xy, 0.0)
    # block edges in cells: the own cell sits in the middle of the centre block
    r0 = np.floor(xy[:, 1] / cell_m).astype(np.int64) - (size // 2) * k - k // 2
    c0 = np.floor(xy[:, 0] / cell_m).astype(np.int64) - (size // 2) * k - k // 2
    edges = np.arange(size + 1) * k
    re = np.clip(r0[:, None] + edges[None], 0, H)  # (B, G+1)
    ce = np.clip(c0[:, None] + edges[None], 0, W)
    out = np.empty((B, GLOBAL_CHANNELS, size, size), np.float32)
    out[:, 1] = (re[:, 1:] - re[:, :-1])[:, :, None] * (ce[:, 1:] - ce[:, :-1])[:, None, :]  # the block's cells in the harbour
    if B >= ROW_SUM_MIN_GRIDS:
        # Many grids (the fast lane's B·N): the covered cells' prefix sums at the block corners alone, as two batched
        # products with 0/1 matrices ([r < re] · grid · [c < ce]), instead of summing every grid whole. Exact for a belief
        # of 0 / 1 cells (integer sums in float32), as every belief here is; uncovered = the block's cells less the covered.
        gc = g if g.size and 0.0 <= g.min() and g.max() <= 1.0 else np.clip(g, np.float32(0.0), np.float32(1.0))
        rows_m = (np.arange(H)[None, None, :] < re[:, :, None]).astype(np.float32)  # (B, G+1, H)
        cols_m = (np.arange(W)[None, :, None] < ce[:, None, :]).astype(np.float32)  # (B, W, G+1)
        cov = np.matmul(np.matmul(rows_m, gc), cols_m)  # (B, G+1, G+1)
        out[:, 0] = out[:, 1] - (cov[:, 1:, 1:] - cov[:, :-1, 1:] - cov[:, 1:, :-1] + cov[:, :-1, :-1])
    else:
        # One grid (a vessel's perception): the summed-area table of the uncovered cells, only where it is read.
        rows = np.zeros((B, H + 1, W + 1), np.float32)
        np.cumsum(np.float32(1.0) - np.clip(g, np.float32(0.0), np.float32(1.0)), axis=1, out=rows[:, 1:, 1:])
        sat = rows[np.arange(B)[:, None], re]  # (B, G+1, W+1): the row edges' partial sums
        np.cumsum(sat, axis=2, out=sat)
        corner = np.take_along_axis(sat, np.broadcast_to(ce[:, None, :], (B, size + 1, size + 1)), 2).astype(np.float64)
        out[:, 0] = corner[:, 1:, 1:] - corner[:, :-1, 1:] - corner[:, 1:, :-1] + corner[:, :-1, :-1]
    if region_BHW is None:
        out[:, 2] = 0.0
    else:
        sums = region_BHW if isinstance(region_BHW, RegionSums) else RegionSums(np.asarray(region_BHW, bool).reshape(B, H, W))
        if sums.shape != (H, W) or len(sums.index) != B:
            raise ValueError(f"regions of {len(sums.index)} grids of {sums.shape} for {B} grids of {(H, W)}")
        flat = sums.table.reshape(-1)  # the corners' counts read straight from each grid's table
        at = (sums.index[:, None, None] * (H + 1) + re[:, :, None]) * (W + 1) + ce[:, None, :]
        rc = flat[at]  # (B, G+1, G+1) integer counts
        out[:, 2] = rc[:, 1:, 1:] - rc[:, :-1, 1:] - rc[:, 1:, :-1] + rc[:, :-1, :-1]
    out /= np.float32(k * k)
    out[~ok] = 0.0
    assert out.shape[1] == GLOBAL_CHANNELS
    return out


class CoverageBelief:
    """One vessel's belief of covered cells, from its own track and the teammates it observes."""

    def __init__(self, map_w: float, map_h: float, cell_m: float = CELL_M, swath_m: float = SWATH_RADIUS_M, crop: int = 16) -> None:
        self.cell_m, self.swath_m, self.crop = cell_m, swath_m, crop
        self._cov = CoverageGrid(map_w, map_h, cell_m, swath_m)
        self.rows, self.cols = self._cov.shape
        self.grid = np.zeros((self.rows, self.cols), np.float32)

    def reset(self) -> None:
        self.grid[:] = 0.0

    def mark(self, xy_K2: np.ndarray) -> None:
        """Mark cells whose centre lies within the swath of any of the positions."""
        for x, y in np.asarray(xy_K2, float).reshape(-1, 2):
            if not (np.isfinite(x) and np.isfinite(y)):
                continue
            rs, cs, covered = self._cov.disc(float(x), float(y))
            self.grid[rs, cs] = np.maximum(self.grid[rs, cs], covered.astype(np.float32))

    def crop_at(self, x: float, y: float) -> np.ndarray:
        """C×C egocentric crop, north-up, Self at (C//2, C//2); -1 outside the harbour."""
        c = self.crop
        out = np.full((c, c), -1.0, np.float32)
        if not (np.isfinite(x) and np.isfinite(y)):
            return out
        r0 = int(np.floor(y / self.cell_m)) - c // 2
        c0 = int(np.floor(x / self.cell_m)) - c // 2
        rr0, rr1 = max(0, r0), min(self.rows, r0 + c)
        cc0, cc1 = max(0, c0), min(self.cols, c0 + c)
        if rr0 < rr1 and cc0 < cc1:
            out[rr0 - r0 : rr1 - r0, cc0 - c0 : cc1 - c0] = self.grid[rr0:rr1, cc0:cc1]
        return out

    def global_at(self, x: float, y: float, size: int = GLOBAL_SIZE, region_HW: np.ndarray | RegionSums | None = None) -> np.ndarray:
        """(3, G, G) egocentric global view of this belief (`global_views`; `region_HW`: the vessel's home region, or its `RegionSums`)."""
        region = region_HW if region_HW is None or isinstance(region_HW, RegionSums) else np.asarray(region_HW)[None]
        return global_views(self.grid[None], np.array([[x, y]]), self.cell_m, size, region)[0]
