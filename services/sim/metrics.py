"""The five episode metrics of docs/metrics.md, computed over B worlds at once."""

from __future__ import annotations

import numpy as np

from services.sim.config import ScenarioConfig
from services.sim.world import CoverageStencil

EPISODE_METRICS: tuple[str, ...] = ("coverage_rate", "collisions", "synergy", "path_efficiency", "energy")
"""The five episode metrics, in table order (docs/metrics.md gives the formulas)."""
MILESTONE_COVERAGE = 0.9
"""Coverage at which an episode's milestone metrics are taken: after it, an episode that runs on to its last step
drags κ and path efficiency down for every policy alike."""
MILESTONE_METRICS: tuple[str, ...] = ("reached_90", "time_to_90_s", "synergy_to_90", "path_efficiency_to_90")
"""Share of episodes that reach 90 % coverage; over those, sim seconds to it and κ and path efficiency up to it."""


def summarise(rows: list[dict], metrics: tuple[str, ...] = EPISODE_METRICS) -> dict[str, dict[str, float]]:
    """{metric: {mean, std, min, max, n}} over the episodes that have the metric (population std, ddof 0; n of them:
    the milestone metrics exist only for episodes that reached the milestone); absent metrics are left out."""
    out = {}
    for m in metrics:
        v = np.array([r[m] for r in rows if m in r], dtype=np.float64)
        if len(v):
            out[m] = {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()), "max": float(v.max()), "n": int(len(v))}
    return out


def cpa_distance(rel_p: np.ndarray, rel_v: np.ndarray, horizon_s: float) -> np.ndarray:
    """Closest distance over t in [0, horizon] of a relative track p + v·t; shapes (..., 2) -> (...)."""
    vv = (rel_v**2).sum(-1)
    t = np.clip(-(rel_p * rel_v).sum(-1) / np.maximum(vv, 1e-12), 0.0, horizon_s)
    return np.linalg.norm(rel_p + rel_v * t[..., None], axis=-1)


def proactive_avoidance(
    cfg: ScenarioConfig, p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, v1: np.ndarray
) -> np.ndarray:
    """(B, N) the step's action averted a projected teammate conflict.

    Without the action (vessel i keeps v0 for the horizon) some teammate j, also keeping its
    v0, comes within d_min = 2 hull diameters; after the action, i's new track (p1, v1) stays
    clear of every such teammate's unchanged track (p0_j + v0_j·dt, v0_j).
    """
    N = p0.shape[1]
    d_min = 4.0 * cfg.usv_radius
    H = cfg.synergy_horizon_s
    off = ~np.eye(N, dtype=bool)[None]
    before = cpa_distance(p0[:, None] - p0[:, :, None], v0[:, None] - v0[:, :, None], H)  # (B, i, j)
    risky = (before < d_min) & off
    pj = p0 + v0 * cfg.dt
    after = cpa_distance(pj[:, None] - p1[:, :, None], v0[:, None] - v1[:, :, None], H)
    return risky.any(axis=2) & ~(risky & (after < d_min)).any(axis=2)


def efficient_coverage(
    cfg: ScenarioConfig, stencil: CoverageStencil, p1: np.ndarray, before_BHW: np.ndarray, passable_BHW: np.ndarray
) -> np.ndarray:
    """(B, N) the vessel newly covered a passable cell that is nearer to it than to any teammate.

    Cells are those in its swath at the end of the step, unvisited by anyone before the step,
    within the sensing radius.
    """
    B, N = p1.shape[:2]
    flat, valid, cx, cy = stencil.cells(p1)  # (B, N, K)
    b = np.arange(B)[:, None, None]
    fresh = valid & ~before_BHW.reshape(B, -1)[b, flat] & passable_BHW.reshape(B, -1)[b, flat]
    bb, ii, kk = np.nonzero(fresh)
    fx, fy = cx[bb, ii, kk], cy[bb, ii, kk]
    d2 = (fx[:, None] - p1[bb, :, 0]) ** 2 + (fy[:, None] - p1[bb, :, 1]) ** 2  # (F, N) to every vessel
    own = d2[np.arange(bb.size), ii]
    d2[np.arange(bb.size), ii] = np.inf
    mine = (own < d2.min(axis=1, initial=np.inf)) & (own <= cfg.synergy_sensing_radius**2)
    out = np.zeros((B, N), dtype=bool)
    out[bb[mine], ii[mine]] = True
    return out


def path_efficiency(cfg: ScenarioConfig, newly_covered_cells: np.ndarray, path_len_m: np.ndarray) -> np.ndarray:
    """Ideal path length (newly covered area / swath width) over actual path length (B,)."""
    ideal = newly_covered_cells * cfg.cell_m**2 / (2.0 * cfg.swath_radius)
    return np.where(path_len_m > 0, ideal / np.maximum(path_len_m, 1e-9), 0.0)
