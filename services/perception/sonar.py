"""Sonar point-cloud chain: motion compensation, SOR, DBSCAN clutter filter, fixed-count cloud.

Pure logic. Each kept cluster becomes a contact by a geometric circle fit to its visible
arc (`fit_arc`). Two interchangeable backends with the same definitions: `open3d` (Open3D's
`remove_statistical_outlier`, `cluster_dbscan`, `voxel_down_sample`) and `numpy` (grid-hashed
neighbour search, `services.perception.neighbours`: no SciPy in the vessel's process), which follows
Open3D's definitions to the order of its sums, so both give the same clouds (`tests/test_lean_processes.py` holds them to it on real sweeps) and a vessel need not
load Open3D (~190 MB). `benchmarks/perception.py` measures both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.perception.config import SonarConfig
from services.perception.neighbours import connected_components, knn_distances, pairs_within


@dataclass
class SonarResult:
    """Output of the filter chain for one sweep."""

    clusters_world_K3: np.ndarray
    """Per kept cluster: centroid x, y (world) and horizontal radius (m)."""
    cluster_sizes_K: np.ndarray
    """Points per kept cluster."""
    cluster_layer_K: np.ndarray
    """Depth layer per kept cluster: LAYER_SHALLOW (a hull or floating object), LAYER_DEEP (below
    every hull: a submerged hazard) or LAYER_UNKNOWN (depth split off)."""
    cloud_body_N3: np.ndarray
    """Fixed-count filtered cloud in the vessel frame (x forward, y left, z up), for the PointNet."""
    n_raw: int
    n_after_sor: int
    n_after_dbscan: int


LAYER_UNKNOWN, LAYER_SHALLOW, LAYER_DEEP = -1, 0, 1


def body_to_world(points_N3: np.ndarray, x: float, y: float, heading: float) -> np.ndarray:
    """Rotate by heading and translate: vessel frame (x forward, y left) -> ENU world."""
    c, s = np.cos(heading), np.sin(heading)
    out = np.empty_like(points_N3, dtype=np.float64)
    out[:, 0] = x + c * points_N3[:, 0] - s * points_N3[:, 1]
    out[:, 1] = y + s * points_N3[:, 0] + c * points_N3[:, 1]
    out[:, 2] = points_N3[:, 2]
    return out


def world_to_body(points_N3: np.ndarray, x: float, y: float, heading: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    dx, dy = points_N3[:, 0] - x, points_N3[:, 1] - y
    out = np.empty_like(points_N3, dtype=np.float32)
    out[:, 0] = c * dx + s * dy
    out[:, 1] = -s * dx + c * dy
    out[:, 2] = points_N3[:, 2]
    return out


# ----------------------------------------------------------------------------- numpy backend


def sor_numpy(points_N3: np.ndarray, k: int, std_ratio: float) -> np.ndarray:
    """Keep mask, Open3D's definition: a point's mean distance to its k nearest points (itself
    included) under the cloud's mean + std_ratio·(sample) std; sums run in Open3D's order."""
    n = len(points_N3)
    if n <= k:
        return np.ones(n, bool)
    d = knn_distances(points_N3, k)
    total = d[:, 0].copy()
    for j in range(1, k):  # left to right, as std::accumulate does
        total += d[:, j]
    mean_d = total / k
    valid = mean_d > 0
    m = valid.sum()
    if m < 2:
        return np.zeros(n, bool)
    cloud_mean = np.cumsum(np.where(valid, mean_d, 0.0))[-1] / m
    dev = np.where(valid, mean_d - cloud_mean, 0.0)
    std = np.sqrt(np.cumsum(dev * dev)[-1] / (m - 1))
    return valid & (mean_d < cloud_mean + std_ratio * std)


def dbscan_numpy(points_N3: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """DBSCAN labels (-1 = noise), Open3D's definition: a core point has ≥ min_points within eps (itself included),
    clusters numbered by their first core point, a border point in the lowest-numbered cluster it touches."""
    n = len(points_N3)
    if n == 0:
        return np.zeros(0, np.int64)
    pairs = pairs_within(points_N3, eps)
    counts = np.ones(n, np.int64)
    np.add.at(counts, pairs[:, 0], 1)
    np.add.at(counts, pairs[:, 1], 1)
    core = counts >= min_points
    labels = np.full(n, -1, np.int64)
    if not core.any():
        return labels
    cc = pairs[core[pairs[:, 0]] & core[pairs[:, 1]]]
    comp = connected_components(n, cc)
    core_idx = np.flatnonzero(core)
    _, dense = np.unique(comp[core_idx], return_inverse=True)
    labels[core_idx] = dense
    # A border point joins the first cluster that reaches it: Open3D grows clusters in label order.
    border = np.full(n, np.iinfo(np.int64).max)
    for src, dst in ((0, 1), (1, 0)):
        sel = core[pairs[:, src]] & ~core[pairs[:, dst]]
        np.minimum.at(border, pairs[sel, dst], labels[pairs[sel, src]])
    reached = border < np.iinfo(np.int64).max
    labels[reached] = border[reached]
    return labels


def voxel_numpy(points_N3: np.ndarray, voxel: float) -> np.ndarray:
    """Mean point per occupied voxel, Open3D's grid (anchored half a voxel below the cloud's
    minimum); voxels in lexicographic key order (the fixed-count rule sorts them anyway)."""
    if len(points_N3) == 0:
        return points_N3
    keys = np.floor((points_N3 - (points_N3.min(axis=0) - voxel * 0.5)) / voxel).astype(np.int64)
    _, inv, cnt = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    out = np.zeros((len(cnt), 3))
    np.add.at(out, inv.ravel(), points_N3)
    return out / cnt[:, None]


# ----------------------------------------------------------------------------- open3d backend


def _o3d_cloud(points_N3: np.ndarray):
    import open3d as o3d

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points_N3, np.float64))
    return pc


def sor_open3d(points_N3: np.ndarray, k: int, std_ratio: float) -> np.ndarray:
    n = len(points_N3)
    if n <= k:
        return np.ones(n, bool)
    _, idx = _o3d_cloud(points_N3).remove_statistical_outlier(nb_neighbors=k, std_ratio=std_ratio)
    keep = np.zeros(n, bool)
    keep[np.asarray(idx, np.int64)] = True
    return keep


def dbscan_open3d(points_N3: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    if len(points_N3) == 0:
        return np.zeros(0, np.int64)
    return np.asarray(_o3d_cloud(points_N3).cluster_dbscan(eps=eps, min_points=min_points, print_progress=False), np.int64)


def voxel_open3d(points_N3: np.ndarray, voxel: float) -> np.ndarray:
    if len(points_N3) == 0:
        return points_N3
    return np.asarray(_o3d_cloud(points_N3).voxel_down_sample(voxel).points)


BACKENDS = {
    "numpy": (sor_numpy, dbscan_numpy, voxel_numpy),
    "open3d": (sor_open3d, dbscan_open3d, voxel_open3d),
}


# ----------------------------------------------------------------------------- chain


def arc_centre(xy_K2: np.ndarray, sensor_xy: tuple[float, float]) -> tuple[float, float, float]:
    """Centre and radius of a round target from echoes on the arc that faces the sensor.

    Algebraic (Kåsa) circle fit; when the fit is implausible (too flat an arc, centre on the
    sensor's side) the centre is put one half-width behind the echoes' centroid. Biased on
    arcs cut short by the fan's edge or the range (radii ~1 m small); `fit_arc` is the default.
    """
    centroid, u, half = _arc_frame(xy_K2, sensor_xy)
    if len(xy_K2) >= 8:
        p = xy_K2 - centroid
        A = np.c_[2 * p, np.ones(len(p))]
        sol, *_ = np.linalg.lstsq(A, (p**2).sum(axis=1), rcond=None)
        cx, cy = sol[0], sol[1]
        r = float(np.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0)))
        centre = centroid + np.array([cx, cy])
        behind = float((centre - centroid) @ u)
        if 0.5 <= r <= 2.0 * half + 1.0 and behind > 0 and r <= 12.0:
            return float(centre[0]), float(centre[1]), r
    centre = centroid + u * half * 0.6
    return float(centre[0]), float(centre[1]), half


def _arc_frame(xy_K2: np.ndarray, sensor_xy: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, float]:
    """(centroid, unit line of sight sensor -> centroid, half the arc's width across that line)."""
    centroid = xy_K2.mean(axis=0)
    los = centroid - np.asarray(sensor_xy, float)
    d = float(np.linalg.norm(los))
    u = los / d if d > 1e-6 else np.array([1.0, 0.0])
    across = (xy_K2 - centroid) @ np.array([-u[1], u[0]])
    if len(xy_K2) >= 3:
        lo, hi = np.quantile(across, (0.03, 0.97))
        half = max(0.5, float(hi - lo) / 2)
    else:
        half = 0.5
    return centroid, u, half


def fit_arc(xy_K2: np.ndarray, sensor_xy: tuple[float, float], cfg: SonarConfig | None = None) -> tuple[float, float, float]:
    """Centre and radius of a round target by a geometric circle fit to its visible arc.

    Levenberg–Marquardt on the echoes' distances to the circle (|p − c| − r), started one
    half-width behind the centroid, with a weak prior on the radius so a short, flat arc
    stays plausible. A forward sonar sees only the near face; this fit is unbiased on such
    arcs where the algebraic one shrinks them. Falls back like `arc_centre` when the
    centre lands on the sensor's side.
    """
    cfg = cfg or SonarConfig()
    p = np.asarray(xy_K2, float)
    centroid, u, half = _arc_frame(p, sensor_xy)
    if len(p) < 8:
        c = centroid + u * half * 0.6
        return float(c[0]), float(c[1]), half
    r_lo, r_hi = cfg.fit_radius_m
    x = np.array([*(centroid + u * max(half, 1.0) * 0.6), max(half, 1.0)])
    w2 = (cfg.fit_noise_m / cfg.fit_radius_prior_std_m) ** 2

    def cost(v: np.ndarray) -> float:
        ex, ey = p[:, 0] - v[0], p[:, 1] - v[1]
        e = np.sqrt(ex * ex + ey * ey) - v[2]
        return float(e @ e + w2 * (v[2] - cfg.fit_radius_prior_m) ** 2)

    c_now, lam = cost(x), 1e-2
    J = np.empty((len(p), 3))
    J[:, 2] = -1.0
    for _ in range(cfg.fit_iterations):
        dx, dy = p[:, 0] - x[0], p[:, 1] - x[1]
        rho = np.maximum(np.sqrt(dx * dx + dy * dy), 1e-9)
        J[:, 0], J[:, 1] = -dx / rho, -dy / rho
        JTJ, g = J.T @ J, J.T @ (rho - x[2])
        JTJ[2, 2] += w2
        g[2] += w2 * (x[2] - cfg.fit_radius_prior_m)
        while lam <= 1e6:
            step = np.linalg.solve(JTJ + lam * np.diag(np.diag(JTJ) + 1e-9), -g)
            xn = x + step
            xn[2] = min(max(xn[2], r_lo), r_hi)
            cn = cost(xn)
            if cn < c_now:
                x, c_now, lam = xn, cn, lam * 0.3
                break
            lam *= 10
        if lam > 1e6 or np.abs(step).max() < cfg.fit_tolerance_m:
            break
    if (x[:2] - centroid) @ u <= 0:
        c = centroid + u * half * 0.6
        return float(c[0]), float(c[1]), half
    return float(x[0]), float(x[1]), float(x[2])


def fixed_count(points_N3: np.ndarray, n: int) -> np.ndarray:
    """Deterministic fixed-size cloud: sort by (x, y, z); more than n -> evenly spaced picks;
    fewer -> repeat cyclically (a max-pooling PointNet is blind to repeats); none -> zeros."""
    out = np.zeros((n, 3), np.float32)
    m = len(points_N3)
    if m == 0:
        return out
    order = np.lexsort((points_N3[:, 2], points_N3[:, 1], points_N3[:, 0]))
    pts = points_N3[order]
    idx = np.linspace(0, m - 1, n).round().astype(np.int64) if m > n else np.arange(n) % m
    out[:] = pts[idx]
    return out


def process_sweep(
    points_N3: np.ndarray, pose_xyh: tuple[float, float, float], cfg: SonarConfig | None = None
) -> SonarResult:
    """Run the chain on one sweep given the vessel pose (x, y, heading) at the sweep's stamp."""
    cfg = cfg or SonarConfig()
    sor, dbscan, voxel = BACKENDS[cfg.backend]

    def fit(xy_K2: np.ndarray, sensor_xy: tuple[float, float]) -> tuple[float, float, float]:
        return fit_arc(xy_K2, sensor_xy, cfg) if cfg.use_arc_fit else arc_centre(xy_K2, sensor_xy)

    pts = np.asarray(points_N3, np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    n_raw = len(pts)
    world = body_to_world(pts, *pose_xyh)
    if cfg.use_sor and len(world):
        world = world[sor(world, cfg.sor_neighbors, cfg.sor_std_ratio)]
    n_sor = len(world)
    clusters, sizes, layers = [], [], []
    if cfg.use_dbscan and len(world):
        labels = dbscan(world, cfg.dbscan_eps_m, cfg.dbscan_min_points)
        keep = np.zeros(len(world), bool)
        deep = world[:, 2] < cfg.deep_z_m
        for lab in range(int(labels.max(initial=-1)) + 1):
            sel = labels == lab
            if sel.sum() < cfg.min_cluster_points:
                continue
            keep |= sel
            # Debris floating over a moored hazard echoes as one cluster: split it by depth.
            parts = [(sel & ~deep, LAYER_SHALLOW), (sel & deep, LAYER_DEEP)] if cfg.use_depth_split else []
            parts = [(m, layer) for m, layer in parts if m.sum() >= cfg.min_cluster_points]
            if not parts:
                layer = LAYER_UNKNOWN if not cfg.use_depth_split else (LAYER_DEEP if (sel & deep).sum() > (sel & ~deep).sum() else LAYER_SHALLOW)
                parts = [(sel, layer)]
            for m, layer in parts:
                clusters.append(fit(world[m, :2], pose_xyh[:2]))
                sizes.append(int(m.sum()))
                layers.append(layer)
        world = world[keep]
    elif len(world):
        # Without DBSCAN, contacts come from a coarse grid over every surviving point.
        keys = np.floor(world[:, :2] / (2 * cfg.dbscan_eps_m)).astype(np.int64)
        _, inv = np.unique(keys, axis=0, return_inverse=True)
        inv = inv.ravel()
        for lab in range(int(inv.max()) + 1):
            c = world[inv == lab, :2]
            clusters.append(fit(c, pose_xyh[:2]))
            sizes.append(len(c))
            layers.append(LAYER_UNKNOWN)
    n_db = len(world)
    down = voxel(world, cfg.voxel_m) if len(world) else world
    body = world_to_body(down, *pose_xyh) if len(down) else np.zeros((0, 3), np.float32)
    return SonarResult(
        clusters_world_K3=np.asarray(clusters, np.float64).reshape(-1, 3),
        cluster_sizes_K=np.asarray(sizes, np.int64),
        cluster_layer_K=np.asarray(layers, np.int8),
        cloud_body_N3=fixed_count(body, cfg.n_points),
        n_raw=n_raw,
        n_after_sor=n_sor,
        n_after_dbscan=n_db,
    )
