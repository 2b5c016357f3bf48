"""The coverage grid, defined once: 5 m cells over the harbour, a cell covered by a 7.5 m swath.

Row r spans y in [r·cell, (r+1)·cell), column c spans x likewise; a cell is covered when its
centre lies within the swath radius of a vessel's position. The sim's truth grid, each vessel's
coverage belief, the policy's crop and the shore's estimate from beacon trails all use these
numbers and this rule, so their grids compare cell for cell (docs/architecture.md §4, §11).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CELL_M = 5.0
"""Coverage grid cell size, metres: fine enough for a 7.5 m swath, coarse enough for a 10 B beacon trail."""
SWATH_RADIUS_M = 7.5
"""A cell is covered when its centre lies within this distance of a vessel."""


@dataclass(frozen=True)
class CoverageGrid:
    """The grid of one harbour: its shape and the cells one position covers."""

    map_w_m: float
    map_h_m: float
    cell_m: float = CELL_M
    swath_m: float = SWATH_RADIUS_M

    def __post_init__(self) -> None:
        if not (self.map_w_m > 0 and self.map_h_m > 0 and self.cell_m > 0 and self.swath_m >= 0):
            raise ValueError(f"coverage grid needs map sizes and cell > 0 and swath >= 0, got {self}")

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols): rows along y (north), cols along x (east)."""
        return grid_shape(self.map_w_m, self.map_h_m, self.cell_m)

    @property
    def reach_cells(self) -> int:
        """Cells either side of a position's own cell that its swath can reach."""
        return int(math.ceil(self.swath_m / self.cell_m)) + 1

    def disc(self, x: float, y: float) -> tuple[slice, slice, np.ndarray]:
        """(rows, cols, covered) for one position: `covered` is the bool block `grid[rows, cols]` the swath covers."""
        rows, cols = self.shape
        r0, c0, k = int(math.floor(y / self.cell_m)), int(math.floor(x / self.cell_m)), self.reach_cells
        rs = slice(max(0, r0 - k), max(0, min(rows, r0 + k + 1)))
        cs = slice(max(0, c0 - k), max(0, min(cols, c0 + k + 1)))
        dy = (np.arange(rs.start, rs.stop) + 0.5) * self.cell_m - y
        dx = (np.arange(cs.start, cs.stop) + 0.5) * self.cell_m - x
        return rs, cs, dy[:, None] ** 2 + dx[None, :] ** 2 <= self.swath_m**2


def grid_shape(map_w_m: float, map_h_m: float, cell_m: float = CELL_M) -> tuple[int, int]:
    """(rows, cols) of the coverage grid over a map_w × map_h harbour (at least one cell each way)."""
    return max(1, int(round(map_h_m / cell_m))), max(1, int(round(map_w_m / cell_m)))


def home_regions(n_usv: int, map_w_m: float, map_h_m: float, cell_m: float = CELL_M) -> np.ndarray:
    """(N, rows, cols) bool: each vessel's home region, an equal-area near-square block division of the grid.

    Known to every vessel from its index and the fleet's size alone (no link needed): the frontier
    planner works its own region first, and the policy sees its region in the global view
    (`coverage_global` channel 2). Vessels 0..nx-1 (launched west to east) get the south row."""
    if n_usv < 1:
        raise ValueError(f"home regions need at least one vessel, got {n_usv}")
    H, W = grid_shape(map_w_m, map_h_m, cell_m)
    nx = max(d for d in range(1, n_usv + 1) if n_usv % d == 0 and d * d <= n_usv * map_w_m / map_h_m) if n_usv > 1 else 1
    ny = n_usv // nx
    rows = np.minimum(np.arange(H) * ny // H, ny - 1)
    cols = np.minimum(np.arange(W) * nx // W, nx - 1)
    owner = rows[:, None] * nx + cols[None, :]
    return owner[None] == np.arange(n_usv)[:, None, None]
