"""Exact NumPy stand-ins for the SciPy calls the vessel's perception makes at run time.

`knn_distances` and `pairs_within` replace `scipy.spatial.cKDTree(...).query` and `.query_pairs`,
`connected_components` replaces `scipy.sparse.csgraph.connected_components` (undirected), and
`linear_sum_assignment` replaces `scipy.optimize.linear_sum_assignment`, so the perception process need
not import SciPy (~50 MB RSS). Each gives SciPy's results (`tests/test_perception_neighbours.py` holds
them to it): distances are summed as cKDTree sums them, ((dx² + dy²) + dz²) and one square root at the
end, and the assignment is SciPy's own algorithm, step for step. Neighbour searches hash the cloud into
a uniform grid: with integer cells (cx, cy, cz) keyed x-major, the cells cz-1, cz, cz+1 of one (cx, cy)
column are consecutive keys, so a column of three cells is one contiguous run of the key-sorted points.
"""

from __future__ import annotations

import numpy as np

_MAX_CELLS = 2**16
"""Cells per axis at most (coarser cells stay exact, only slower): keys fit int64 and cell indices stay
far from the float rounding that could misfile a point on a cell face."""
_PAD = 2
"""Empty cells kept on each side of every axis, so the widest block searched (5 cells) never wraps."""
_SLACK = 1e-9
"""Relative margin (of a cell) by which a radius is held inside what a block of cells guarantees."""
_SAMPLE = 16
"""Points whose k-th neighbour distances set the kNN grid's cell size."""
_CHUNK = 16384
"""Elements per working array at most: a block of rows stays in cache, and clear of the sizes at which
malloc hands pages back to the system (each fresh page then costs a fault)."""


def _as_cloud(points_N3: np.ndarray) -> np.ndarray:
    """The points as a contiguous (N, 3) float64 array; non-finite points are refused, as cKDTree refuses them."""
    p = np.ascontiguousarray(points_N3, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"expected an (N, 3) array of points, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("points must be finite")
    return p


def _grid(p_N3: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int, float]:
    """Points' cells: (cell coordinates, order by key, sorted keys, x stride, y stride, cell size used)."""
    lo = p_N3.min(axis=0)
    cell = max(cell, float((p_N3.max(axis=0) - lo).max()) / _MAX_CELLS)
    if not cell > 0.0:  # every point in one place: any cell size will do
        cell = 1.0
    q = (p_N3 - lo) / cell
    c = q.astype(np.int64) + _PAD  # q >= 0, so this floors
    ny, nz = int(c[:, 1].max()) + _PAD + 1, int(c[:, 2].max()) + _PAD + 1
    key = (c[:, 0] * ny + c[:, 1]) * nz + c[:, 2]
    order = np.argsort(key, kind="stable")
    return q, order, key[order], ny * nz, nz, cell


def _runs(keys_sorted: np.ndarray, lo_keys: np.ndarray, hi_keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted positions [start, stop) of the points whose keys lie in [lo_keys, hi_keys]."""
    return np.searchsorted(keys_sorted, lo_keys, "left"), np.searchsorted(keys_sorted, hi_keys, "right")


def _padded(starts_RK: np.ndarray, stops_RK: np.ndarray, pad: int) -> np.ndarray:
    """(R, W) each row's runs laid end to end, then `pad` up to the longest row's length W."""
    lens = stops_RK - starts_RK
    total = lens.sum(axis=1)
    width = int(total.max())
    # A ragged arange as a running sum: step 1, and at each run's first column a jump from the last run's end.
    step = np.zeros((len(lens), width + 1), np.int64)
    first = np.arange(len(lens))[:, None] * (width + 1) + (np.cumsum(lens, axis=1) - lens)[:, 1:]
    np.add.at(step.ravel(), first.ravel(), (starts_RK[:, 1:] - stops_RK[:, :-1]).ravel())
    step[:, 0] += starts_RK[:, 0]
    idx = np.cumsum(step[:, :width], axis=1) + np.arange(width)
    idx[np.arange(width) >= total[:, None]] = pad
    return idx


def _k_smallest(xyz_3M: np.ndarray, query_R: np.ndarray, idx_RW: np.ndarray, k: int) -> np.ndarray:
    """(R, k) smallest squared distances, ascending, from each query column of xyz to the columns in its idx row.

    Summed x, y, z in that order, as cKDTree sums; a row with fewer than k candidates ends in inf.
    """
    d2 = xyz_3M[0][idx_RW] - xyz_3M[0][query_R][:, None]
    d2 *= d2
    for axis in (1, 2):
        d = xyz_3M[axis][idx_RW] - xyz_3M[axis][query_R][:, None]
        d *= d
        d2 += d
    if d2.shape[1] < k:
        d2 = np.concatenate([d2, np.full((len(d2), k - d2.shape[1]), np.inf)], axis=1)
    elif d2.shape[1] > k:
        d2 = np.partition(d2, k - 1, axis=1)[:, :k]
    return np.sort(d2, axis=1)


def knn_distances(points_N3: np.ndarray, k: int) -> np.ndarray:
    """(N, k) distances from each point to its k nearest points (itself first, at 0.0), ascending: cKDTree.query."""
    p = _as_cloud(points_N3)
    n = len(p)
    if not 1 <= k <= n:
        raise ValueError(f"need 1 <= k <= N, got k={k} for N={n}")
    # Cell size: the 90th percentile of a sample's k-th neighbour distances, so that most points' k nearest
    # lie in the 27 cells around them.
    sample = np.linspace(0, n - 1, min(n, _SAMPLE)).astype(np.int64)
    kth = _k_smallest(p.T.copy(), sample, np.broadcast_to(np.arange(n), (len(sample), n)), k)[:, -1]
    q, order, keys, sx, sy, cell = _grid(p, float(np.sqrt(np.sort(kth)[(9 * (len(kth) - 1)) // 10])))
    xyz = np.concatenate([p[order], np.full((1, 3), np.inf)]).T.copy()  # key order; column n pads
    frac = q[order] - np.floor(q[order])
    margin = np.minimum(frac, 1.0 - frac).min(axis=1) - _SLACK
    best = np.empty((n, k))
    todo = np.arange(n)
    for ring in (1, 2):
        # The (2 ring + 1)³ cells around each point hold every point nearer than ring + margin cells.
        off = np.arange(-ring, ring + 1)
        base = keys[todo, None] + (off[:, None] * sx + off[None, :] * sy).ravel()
        starts, stops = _runs(keys, base - ring, base + ring)
        rows = max(1, _CHUNK // int((stops - starts).sum(axis=1).max()))
        for a in range(0, len(todo), rows):
            block = slice(a, a + rows)
            best[todo[block]] = _k_smallest(xyz, todo[block], _padded(starts[block], stops[block], n), k)
        reach = cell * (ring + margin[todo])
        todo = todo[best[todo, -1] > reach * reach]
        if not len(todo):
            break
    rows = max(1, _CHUNK // n)
    for a in range(0, len(todo), rows):  # farther out than two cells: against the whole cloud
        part = todo[a : a + rows]
        best[part] = _k_smallest(xyz, part, np.broadcast_to(np.arange(n), (len(part), n)), k)
    out = np.empty((n, k))
    out[order] = np.sqrt(best)
    return out


def pairs_within(points_N3: np.ndarray, eps: float) -> np.ndarray:
    """(P, 2) pairs i < j with squared distance <= eps², sorted lexicographically: cKDTree.query_pairs as a set.

    SciPy returns them in another order; callers must not depend on the order. A negative eps acts as |eps|,
    as in cKDTree (which squares it); NaN finds nothing.
    """
    p = _as_cloud(points_N3)
    n = len(p)
    eps = abs(float(eps))
    if n < 2 or np.isnan(eps):
        return np.zeros((0, 2), np.int64)
    _, order, keys, sx, sy, _ = _grid(p, eps * (1.0 + _SLACK))
    xyz = p[order].T.copy()
    # Half the block, so each pair comes once: this cell after the point and the cell above it, then four
    # of the eight neighbouring columns (the other four see this one).
    base = keys[:, None] + np.array([sy, sx - sy, sx, sx + sy])
    starts, stops = _runs(keys, base - 1, base + 1)
    starts = np.concatenate([np.arange(1, n + 1)[:, None], starts], axis=1)
    stops = np.concatenate([np.searchsorted(keys, keys + 1, "right")[:, None], stops], axis=1)
    lens = stops - starts
    ends = np.cumsum(lens.sum(axis=1))
    bounds = np.unique(np.r_[0, np.searchsorted(ends, np.arange(_CHUNK, ends[-1], _CHUNK), "right"), n])
    found = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        flat = lens[a:b].ravel()
        run_at = np.cumsum(flat) - flat
        cand = np.repeat(starts[a:b].ravel() - run_at, flat) + np.arange(int(flat.sum()))
        me = np.repeat(np.arange(a, b), lens[a:b].sum(axis=1))
        d2 = xyz[0][cand] - xyz[0][me]
        d2 *= d2
        for axis in (1, 2):
            d = xyz[axis][cand] - xyz[axis][me]
            d *= d
            d2 += d
        near = d2 <= eps * eps
        i, j = order[me[near]], order[cand[near]]
        found.append(np.minimum(i, j) * n + np.maximum(i, j))
    key = np.concatenate(found)
    key.sort()
    pairs = np.empty((len(key), 2), np.int64)
    np.floor_divide(key, n, out=pairs[:, 0])
    np.remainder(key, n, out=pairs[:, 1])
    return pairs


def connected_components(n: int, pairs_P2: np.ndarray) -> np.ndarray:
    """(n,) labels of the undirected graph's components, numbered by lowest node: scipy.sparse.csgraph's."""
    edges = np.asarray(pairs_P2, dtype=np.int64).reshape(-1, 2)
    if len(edges) and (edges.min() < 0 or edges.max() >= n):
        raise ValueError(f"edge endpoints must lie in [0, {n})")
    parent = np.arange(n, dtype=np.int64)
    a, b = edges[:, 0], edges[:, 1]
    while True:
        ra, rb = parent[a], parent[b]
        split = ra != rb
        if not split.any():
            break
        # Hook the higher root under the lower (parents only ever point down), then flatten to the roots.
        np.minimum.at(parent, np.maximum(ra[split], rb[split]), np.minimum(ra[split], rb[split]))
        while True:
            up = parent[parent]
            if np.array_equal(up, parent):
                break
            parent = up
    roots = parent == np.arange(n)
    return (np.cumsum(roots, dtype=np.int64) - 1)[parent]


def linear_sum_assignment(cost_MN: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost assignment (row_ind ascending, col_ind): SciPy's shortest augmenting path (Crouse 2016)."""
    cost = np.asarray(cost_MN)
    if cost.ndim != 2:
        raise ValueError(f"expected a matrix (2-D array), got a {cost.ndim}-D array")
    cost = cost.astype(np.float64, casting="safe")
    if cost.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    transpose = cost.shape[1] < cost.shape[0]
    if transpose:
        cost = np.ascontiguousarray(cost.T)
    if np.isnan(cost).any() or (cost == -np.inf).any():
        raise ValueError("matrix contains invalid numeric entries")
    nr, nc = cost.shape
    u, v = np.zeros(nr), np.zeros(nc)
    short = np.empty(nc)
    path = np.full(nc, -1)
    col4row, row4col = np.full(nr, -1), np.full(nc, -1)
    for cur in range(nr):
        # Shortest augmenting path from row `cur`; `remaining` is SciPy's column list, swap-removed as it is.
        remaining = np.arange(nc - 1, -1, -1)
        n_rem = nc
        in_rows, in_cols = np.zeros(nr, bool), np.zeros(nc, bool)
        short.fill(np.inf)
        min_val, i, sink = 0.0, cur, -1
        while sink == -1:
            in_rows[i] = True
            rem = remaining[:n_rem]
            r = min_val + cost[i, rem] - u[i] - v[rem]
            better = r < short[rem]
            path[rem[better]] = i
            short[rem[better]] = r[better]
            s = short[rem]
            lowest = s.min()
            if lowest == np.inf:
                raise ValueError("cost matrix is infeasible")
            # SciPy keeps the first minimum, or the last one that is an unassigned column (a sink).
            at = s == lowest
            free = np.flatnonzero(at & (row4col[rem] == -1))
            index = int(free[-1]) if len(free) else int(np.argmax(at))
            min_val = float(lowest)
            j = int(rem[index])
            if row4col[j] == -1:
                sink = j
            else:
                i = int(row4col[j])
            in_cols[j] = True
            n_rem -= 1
            remaining[index] = remaining[n_rem]
        u[cur] += min_val
        in_rows[cur] = False
        u[in_rows] += min_val - short[col4row[in_rows]]
        v[in_cols] -= min_val - short[in_cols]
        j = sink
        while True:
            i = int(path[j])
            row4col[j] = i
            col4row[i], j = j, int(col4row[i])
            if i == cur:
                break
    if transpose:
        rows = np.argsort(col4row)
        return col4row[rows].astype(np.int64), rows.astype(np.int64)
    return np.arange(nr, dtype=np.int64), col4row.astype(np.int64)
