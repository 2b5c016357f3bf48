"""Persistent local map of moored submerged hazards, in the vessel's navigation frame.

Pure logic, one map per vessel, nothing shared. A forward sonar sees a submerged hazard
only while it lies in the 130° fan; wrecks, piles and rocks are moored, so once seen they
stay where they are. The map keeps every sonar-only, non-hull cluster the pipeline hands it
as a static landmark (x, y, radius) with a growing position variance (the vessel's own
GPS-filtered frame wanders), fuses re-sightings, reports confirmed entries at any bearing,
and forgets an entry that the sonar should have seen but did not, one that drifts (floating
debris beyond radar range), or one a radar track sits on (a surface object).
Non-finite inputs are ignored and counted (`rejected_nonfinite`); they never reach an entry.
"""

from __future__ import annotations

import numpy as np

from services.perception.config import HazardMapConfig
from services.perception.neighbours import linear_sum_assignment

FIELDS = ("xy_E2", "var_E", "radius_E", "hits_E", "misses_E", "first_t_E", "last_t_E", "sums_E7")


class HazardMap:
    """Static landmarks of one vessel: position, variance, radius, hits, in-view misses."""

    def __init__(self, cfg: HazardMapConfig | None = None) -> None:
        self.cfg = cfg or HazardMapConfig()
        self.rejected_nonfinite = 0
        """Cluster rows (or poses) with a NaN/inf value, ignored since the last reset."""
        self.forgotten: dict[str, int] = {}
        """Entries dropped since the last reset, by reason (missed, ghost, floating, merged, surface, capacity)."""
        self.reset()

    def reset(self) -> None:
        self.xy_E2 = np.zeros((0, 2))
        self.var_E = np.zeros(0)
        self.radius_E = np.zeros(0)
        self.hits_E = np.zeros(0)
        self.misses_E = np.zeros(0)
        self.first_t_E = np.zeros(0)
        self.last_t_E = np.zeros(0)
        self.sums_E7 = np.zeros((0, 7))
        """Least-squares sums of the sightings (n, Σt, Σt², Σx, Σy, Σtx, Σty; t from the first one)."""
        self.t_s = np.nan
        self.rejected_nonfinite = 0
        self.forgotten = dict.fromkeys(("missed", "ghost", "floating", "merged", "surface", "capacity"), 0)

    @property
    def n(self) -> int:
        return len(self.xy_E2)

    def _predict(self, t_s: float) -> None:
        dt = 0.0 if not np.isfinite(self.t_s) else max(0.0, t_s - self.t_s)
        self.t_s = t_s
        self.var_E = self.var_E + self.cfg.frame_drift_m2_per_s * dt

    def update(
        self,
        t_s: float,
        xy_K2: np.ndarray,
        radius_K: np.ndarray,
        std_K: np.ndarray,
        own_xy: np.ndarray,
        heading: float,
        own_var_m2: float,
        fov_rad: float,
        range_m: float,
    ) -> None:
        """Fuse one sonar ping's eligible clusters (nav frame) and count in-view misses.

        `own_var_m2` is the own-ship filter's position variance: each sighting is placed
        with the vessel's own position, so it is as uncertain as that plus the fit.
        """
        c = self.cfg
        xy_K2 = np.asarray(xy_K2, float).reshape(-1, 2)
        radius_K = np.asarray(radius_K, float).reshape(-1)
        std_K = np.broadcast_to(np.asarray(std_K, float), radius_K.shape)
        if len(xy_K2) != len(radius_K):
            raise ValueError(f"hazard map: {len(xy_K2)} cluster positions but {len(radius_K)} radii")
        pose_ok = bool(np.isfinite(own_xy).all() and np.isfinite(heading) and np.isfinite(t_s))
        if not pose_ok:
            self.rejected_nonfinite += len(xy_K2)
            return
        ok = np.isfinite(xy_K2).all(axis=1) & np.isfinite(radius_K) & np.isfinite(std_K) & (radius_K > 0)
        self.rejected_nonfinite += int((~ok).sum())
        xy_K2, radius_K, std_K = xy_K2[ok], radius_K[ok], std_K[ok]
        own_var = float(own_var_m2) if np.isfinite(own_var_m2) else c.own_var_floor_m2
        self._predict(t_s)
        meas_var = std_K**2 + max(own_var, c.own_var_floor_m2)
        hit = np.zeros(self.n, bool)
        matched = np.zeros(len(xy_K2), bool)
        if self.n and len(xy_K2):
            cost = np.linalg.norm(self.xy_E2[:, None] - xy_K2[None], axis=2)
            gate = c.gate_m + np.minimum(self.radius_E, 6.0)[:, None]
            far = cost > gate
            rows, cols = linear_sum_assignment(np.where(far, 1e6, cost))
            good = ~far[rows, cols]
            e, k = rows[good], cols[good]
            gain = self.var_E[e] / (self.var_E[e] + meas_var[k])
            self.xy_E2[e] += gain[:, None] * (xy_K2[k] - self.xy_E2[e])
            self.var_E[e] *= 1 - gain
            w = np.minimum(self.hits_E[e], c.radius_memory)
            self.radius_E[e] = (w * self.radius_E[e] + radius_K[k]) / (w + 1)
            self.hits_E[e] += 1
            self.misses_E[e] = 0
            self.last_t_E[e] = t_s
            self.sums_E7[e] += _sums(xy_K2[k], t_s - self.first_t_E[e])
            hit[e], matched[k] = True, True
        # In the fan and well inside the range, yet no echo: a miss (the sonar misses ~10 %).
        if self.n:
            rel = self.xy_E2 - own_xy
            dist = np.linalg.norm(rel, axis=1)
            bearing = np.angle(np.exp(1j * (np.arctan2(rel[:, 1], rel[:, 0]) - heading)))
            in_view = (dist < range_m - c.view_margin_m) & (np.abs(bearing) < fov_rad / 2 - c.view_margin_rad) & (dist > c.min_view_range_m)
            self.misses_E[in_view & ~hit] += 1
        new = np.flatnonzero(~matched)
        if len(new):
            self._append(xy_K2[new], meas_var[new], radius_K[new], t_s)
        self._prune(t_s)

    def _append(self, xy_K2: np.ndarray, var_K: np.ndarray, radius_K: np.ndarray, t_s: float) -> None:
        k = len(xy_K2)
        self.xy_E2 = np.concatenate([self.xy_E2, xy_K2])
        self.var_E = np.concatenate([self.var_E, var_K])
        self.radius_E = np.concatenate([self.radius_E, radius_K])
        self.hits_E = np.concatenate([self.hits_E, np.ones(k)])
        self.misses_E = np.concatenate([self.misses_E, np.zeros(k)])
        self.first_t_E = np.concatenate([self.first_t_E, np.full(k, t_s)])
        self.last_t_E = np.concatenate([self.last_t_E, np.full(k, t_s)])
        self.sums_E7 = np.concatenate([self.sums_E7, _sums(xy_K2, np.zeros(k))])

    def _prune(self, t_s: float) -> None:
        c = self.cfg
        confirmed = self.hits_E >= c.confirm_hits
        missed = self.misses_E >= np.where(confirmed, c.max_misses, c.max_misses_tentative)
        # A tentative entry not seen again soon was a ghost or a passing echo.
        ghost = ~missed & ~confirmed & (t_s - self.last_t_E > c.tentative_max_s)
        # Moored hazards stay put: an entry whose sightings move off at current speed floats.
        floating = ~missed & ~ghost & self.proven_span() & (np.linalg.norm(self.drift_velocity(), axis=1) > c.moored_max_speed)
        keep = ~(missed | ghost | floating)
        for name, m in (("missed", missed), ("ghost", ghost), ("floating", floating)):
            self.forgotten[name] += int(m.sum())
        # Two entries closer than the larger radius are one hazard (a split arc, a sighting
        # beyond the gate): keep the better-known one.
        if keep.sum() > 1:
            d = np.linalg.norm(self.xy_E2[:, None] - self.xy_E2[None], axis=2)
            same = d < np.maximum(self.radius_E[:, None], self.radius_E[None, :])
            rank = self.hits_E - self.misses_E
            for i, j in zip(*np.nonzero(np.triu(same, 1))):
                if keep[i] and keep[j]:
                    keep[j if rank[i] >= rank[j] else i] = False
                    self.forgotten["merged"] += 1
        if keep.sum() > c.max_entries:  # bounded memory: forget the longest unseen
            order = np.argsort(-np.where(keep, self.last_t_E, -np.inf), kind="stable")
            self.forgotten["capacity"] += int(keep.sum()) - c.max_entries
            keep = np.zeros_like(keep)
            keep[order[: c.max_entries]] = True
        self._select(keep)

    def _select(self, keep: np.ndarray) -> None:
        for name in FIELDS:
            setattr(self, name, getattr(self, name)[keep])

    def drop_near(self, xy_S2: np.ndarray, radius_S: np.ndarray) -> None:
        """Forget entries a surface (radar) track sits on: that echo came from a floating object."""
        xy_S2 = np.asarray(xy_S2, float).reshape(-1, 2)
        if self.n == 0 or len(xy_S2) == 0:
            return
        ok = np.isfinite(xy_S2).all(axis=1)
        xy_S2, radius_S = xy_S2[ok], np.asarray(radius_S, float).reshape(-1)[ok]
        d = np.linalg.norm(self.xy_E2[:, None] - xy_S2[None], axis=2)
        on = (d < np.maximum(np.maximum(self.radius_E[:, None], radius_S[None]), self.cfg.gate_m * 0.4)).any(axis=1)
        self.forgotten["surface"] += int(on.sum())
        self._select(~on)

    def proven_span(self) -> np.ndarray:
        """Entries sighted over long enough for the drift test to tell moored from floating."""
        return (self.last_t_E - self.first_t_E >= self.cfg.drift_min_span_s) & (self.sums_E7[:, 0] >= self.cfg.drift_min_sightings)

    def drift_velocity(self) -> np.ndarray:
        """(E, 2) least-squares velocity of each entry's sightings (m/s; 0 until two times differ)."""
        n, st, stt = self.sums_E7[:, 0], self.sums_E7[:, 1], self.sums_E7[:, 2]
        den = n * stt - st**2
        num = n[:, None] * self.sums_E7[:, 5:7] - st[:, None] * self.sums_E7[:, 3:5]
        return np.where((den > 1e-6)[:, None], num / np.maximum(den, 1e-6)[:, None], 0.0)

    def confirmed(self) -> np.ndarray:
        """Entries worth reporting: enough sightings over long enough to be known moored (the
        tracker reports what is seen now; the map adds what was proven to stay put)."""
        return (self.hits_E >= self.cfg.confirm_hits) & self.proven_span()

    def confidence(self) -> np.ndarray:
        """As a track's: more sightings raise it, misses and a grown variance lower it."""
        fade = np.clip(self.cfg.full_confidence_var_m2 / np.maximum(self.var_E, 1e-9), 0.0, 1.0)
        return ((1.0 - 0.5**self.hits_E) * 0.7**self.misses_E * (0.5 + 0.5 * fade)).astype(np.float32)


def _sums(xy_K2: np.ndarray, t_K: np.ndarray) -> np.ndarray:
    """(K, 7) least-squares terms of sightings at positions xy and times t."""
    t = np.asarray(t_K, float)
    return np.c_[np.ones(len(t)), t, t * t, xy_K2, t[:, None] * xy_K2]
