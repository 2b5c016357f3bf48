"""Multi-sensor tracking: own-ship filter, assignment, vectorised constant-velocity Kalman filter.

Pure logic, one tracker per vessel. Tracks live in the vessel's navigation frame (ENU, own
position from the own-ship filter). Radar contacts and sonar clusters update tracks;
camera detections only confirm them by bearing. Association is a gated
minimum-cost assignment (`services.perception.neighbours.linear_sum_assignment`, SciPy's algorithm) on Euclidean distance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.messages import TokenType
from services.perception.config import TrackerConfig
from services.perception.neighbours import linear_sum_assignment
from services.perception.sonar import LAYER_DEEP, LAYER_SHALLOW, LAYER_UNKNOWN

SOURCE_RADAR, SOURCE_SONAR = 0, 1


class OwnShipFilter:
    """Per-axis Kalman filter of own position: dead-reckon with nav velocity, correct with GPS.

    Dead reckoning integrates the mean of the previous and the current nav velocity (the
    trapezoid rule: a turn between two fixes no longer throws the prediction off), so the
    unmodelled-motion noise can be small and the estimate smooth: what stays put in the
    world (a moored hazard) stays put relative to it.
    """

    def __init__(
        self,
        gps_sigma_m: float = 1.0,
        velocity_sigma: float = 0.05,
        bounds_xy: tuple[float, float, float, float] | None = None,
        motion_noise_m2_per_s: float = 0.02,
        trapezoid: bool = True,
    ) -> None:
        self.bounds = bounds_xy
        """(x_min, y_min, x_max, y_max) the hull can reach: the quay walls stop a vessel (its reported velocity may not)."""
        self.r = gps_sigma_m**2
        self.q_per_s = velocity_sigma**2 + motion_noise_m2_per_s
        """Velocity noise plus unmodelled motion (stamp jitter, walls, push-outs) (m²/s)."""
        self.trapezoid = trapezoid
        self.jump_sigmas = 3.0
        """An innovation beyond this many sigmas is a real jump (a collision push-out): re-anchor on GPS."""
        self.xy = np.full(2, np.nan)
        self.var = np.inf
        self.t_s = np.nan
        self.v_prev = np.full(2, np.nan)

    def update(self, t_s: float, gps_xy: np.ndarray, v_xy: np.ndarray, gps_valid: bool) -> np.ndarray:
        v_now = np.asarray(v_xy, float)
        v = 0.5 * (v_now + self.v_prev) if self.trapezoid and np.isfinite(self.v_prev).all() else v_now
        self.v_prev = v_now.copy()
        if not np.isfinite(self.xy).all():
            if gps_valid:
                self.xy, self.var, self.t_s = np.asarray(gps_xy, float).copy(), self.r, t_s
            return self.xy
        dt = max(0.0, t_s - self.t_s)
        self.xy = self.xy + v * dt
        self.var += self.q_per_s * dt * max(dt, 1.0)
        self.t_s = t_s
        if gps_valid:
            innov2 = float(np.sum((np.asarray(gps_xy, float) - self.xy) ** 2)) / 2
            if innov2 > self.jump_sigmas**2 * (self.var + self.r):
                self.var = innov2
            k = self.var / (self.var + self.r)
            self.xy = self.xy + k * (np.asarray(gps_xy, float) - self.xy)
            self.var *= 1 - k
        if self.bounds is not None:
            self.xy = np.clip(self.xy, self.bounds[:2], self.bounds[2:])
        return self.xy


class CurrentEstimator:
    """The water's velocity where the vessel is, from its own nav alone.

    The hull moves through the water along its heading, so the ground velocity's component
    across the heading is the current's: nᵀ·v_ground = nᵀ·c with n ⟂ heading. Recursive least
    squares over the decisions (forgetting factor `memory`) solves for c once the headings
    have differed enough; until then `valid` is False.
    """

    def __init__(self, memory: float = 0.95, min_information: float = 2.0) -> None:
        self.memory = memory
        """Weight of the past per update: ~1 / (1 − memory) decisions of track."""
        self.min_information = min_information
        """Least eigenvalue of the information matrix (≈ decisions across two headings) before c is trusted."""
        self.reset()

    def reset(self) -> None:
        self.A_22 = np.eye(2) * 1e-3
        self.b_2 = np.zeros(2)

    def update(self, heading: float, v_ground_xy: np.ndarray) -> None:
        v = np.asarray(v_ground_xy, float)
        if not (np.isfinite(heading) and np.isfinite(v).all()):
            return
        n = np.array([-np.sin(heading), np.cos(heading)])
        self.A_22 = self.memory * self.A_22 + np.outer(n, n)
        self.b_2 = self.memory * self.b_2 + n * float(n @ v)

    @property
    def valid(self) -> bool:
        return bool(np.linalg.eigvalsh(self.A_22)[0] >= self.min_information)

    @property
    def current_xy(self) -> np.ndarray:
        """(2,) current estimate (m/s); zeros while not `valid`."""
        return np.linalg.solve(self.A_22, self.b_2) if self.valid else np.zeros(2)


@dataclass
class Contacts:
    """One sensor's contacts this decision, in the navigation frame."""

    xy_M2: np.ndarray
    size_M: np.ndarray
    """Radius estimate (m)."""
    source: int
    std_m: float | np.ndarray
    """Position noise (m): one for all contacts, or one per contact."""
    layer_M: np.ndarray | None = None
    """Sonar depth layer per contact (`sonar.LAYER_*`); None = unknown. Radar contacts are shallow."""

    @property
    def std_M(self) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.std_m, float), (len(self.xy_M2),))


class Tracker:
    """Tracks of one vessel: state (x, y, vx, vy), covariance, and bookkeeping per track."""

    def __init__(self, cfg: TrackerConfig | None = None) -> None:
        self.cfg = cfg or TrackerConfig()
        self.reset()

    def reset(self) -> None:
        self.X_T4 = np.zeros((0, 4))
        self.P_T44 = np.zeros((0, 4, 4))
        self.hits_T = np.zeros(0)
        self.misses_T = np.zeros(0)
        self.radar_hits_T = np.zeros(0)
        self.sonar_hits_T = np.zeros(0)
        self.deep_hits_T = np.zeros(0)
        self.shallow_hits_T = np.zeros(0)
        self.camera_hits_T = np.zeros(0)
        self.size_T = np.zeros(0)
        self.mate_votes_T = np.zeros(0)
        self.last_hit_T = np.zeros(0)
        self.t_s = np.nan
        self.hit_now_T = np.zeros(0, bool)
        self.current_xy: np.ndarray | None = None
        """The vessel's own current estimate (m/s), or None: floating debris drifts with it."""

    @property
    def n(self) -> int:
        return len(self.X_T4)

    # ------------------------------------------------------------------ Kalman filter
    def predict(self, t_s: float) -> None:
        dt = 0.0 if not np.isfinite(self.t_s) else max(0.0, t_s - self.t_s)
        self.t_s = t_s
        self.hit_now_T = np.zeros(self.n, bool)
        if dt == 0.0 or self.n == 0:
            return
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        # Vessels manoeuvre; debris only drifts: per-track white-acceleration noise.
        obstacle = self.types() != int(TokenType.TEAMMATE)
        q_T = np.where(obstacle, self.cfg.obstacle_accel_std, self.cfg.accel_std) ** 2
        g = np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
        Q = np.zeros((self.n, 4, 4))
        Q[:, 0, 0] = Q[:, 1, 1] = g[0, 0] * q_T
        Q[:, 0, 2] = Q[:, 2, 0] = Q[:, 1, 3] = Q[:, 3, 1] = g[0, 1] * q_T
        Q[:, 2, 2] = Q[:, 3, 3] = g[1, 1] * q_T
        self.X_T4 = self.X_T4 @ F.T
        self.P_T44 = F @ self.P_T44 @ F.T + Q
        # Debris drifts slowly: a non-vessel track's speed beyond that is estimation noise.
        speed = np.linalg.norm(self.X_T4[:, 2:], axis=1)
        cap = obstacle & (speed > self.cfg.obstacle_max_speed)
        self.X_T4[cap, 2:] *= (self.cfg.obstacle_max_speed / speed[cap])[:, None]

    def _kf_update(self, idx: np.ndarray, z_K2: np.ndarray, std_K: np.ndarray) -> None:
        P = self.P_T44[idx]
        S = P[:, :2, :2] + np.eye(2) * (np.asarray(std_K, float) ** 2)[:, None, None]
        K = P[:, :, :2] @ np.linalg.inv(S)  # (K, 4, 2)
        y = z_K2 - self.X_T4[idx, :2]
        self.X_T4[idx] += np.einsum("kij,kj->ki", K, y)
        self.P_T44[idx] = P - K @ P[:, :2, :]

    # ------------------------------------------------------------------ association
    def associate(self, c: Contacts, teammate_flags_M: np.ndarray | None = None) -> np.ndarray:
        """Match contacts to tracks, update matched tracks, start tracks for the rest.

        Returns the track index each contact went to (valid until `end_step` prunes)."""
        m = len(c.xy_M2)
        track_M = np.full(m, -1, np.int64)
        if m == 0:
            return track_M
        matched = np.zeros(m, bool)
        if self.n:
            cost = np.linalg.norm(self.X_T4[None, :, :2] - c.xy_M2[:, None, :], axis=2)
            # A contact may sit anywhere on a large object: the gate grows with the track's size.
            big = cost > self.cfg.gate_m + np.minimum(self.size_T, 6.0)[None, :]
            # Depth layers never share a track: a hazard's deep echo is not the debris above it.
            layer = self._layers(c)
            deep_track, shallow_track = self.deep_hits_T > 0, (self.shallow_hits_T > 0) | (self.radar_hits_T > 0)
            big |= ((layer == LAYER_DEEP)[:, None] & shallow_track[None]) | ((layer == LAYER_SHALLOW)[:, None] & deep_track[None])
            rows, cols = linear_sum_assignment(np.where(big, 1e6, cost))
            ok = ~big[rows, cols]
            rows, cols = rows[ok], cols[ok]
            if len(rows):
                # Sonar arcs of a large surface object are biased; radar already places it well.
                move = np.ones(len(rows), bool) if c.source == SOURCE_RADAR else self.radar_hits_T[cols] == 0
                if move.any():
                    self._kf_update(cols[move], c.xy_M2[rows[move]], c.std_M[rows[move]])
                self.hits_T[cols] += 1
                self.misses_T[cols] = 0
                self.hit_now_T[cols] = True
                self.last_hit_T[cols] = self.t_s
                a = 0.3  # size: exponential average, radar sizes weigh fully, sonar extents half
                self.size_T[cols] = (1 - a) * self.size_T[cols] + a * c.size_M[rows]
                if c.source == SOURCE_RADAR:
                    self.radar_hits_T[cols] += 1
                    if teammate_flags_M is not None:
                        self.mate_votes_T[cols] += np.where(teammate_flags_M[rows], 1.0, -1.0)
                else:
                    self.sonar_hits_T[cols] += 1
                self.deep_hits_T[cols] += layer[rows] == LAYER_DEEP
                self.shallow_hits_T[cols] += (layer[rows] == LAYER_SHALLOW) & (c.source == SOURCE_SONAR)
                matched[rows] = True
                track_M[rows] = cols
        new = np.flatnonzero(~matched)
        if len(new):
            k = len(new)
            track_M[new] = self.n + np.arange(k)
            X = np.zeros((k, 4))
            X[:, :2] = c.xy_M2[new]
            P = np.zeros((k, 4, 4))
            P[:, 0, 0] = P[:, 1, 1] = c.std_M[new] ** 2
            radar = c.source == SOURCE_RADAR
            vel_std = np.full(k, self.cfg.init_vel_std if radar else self.cfg.obstacle_init_vel_std)
            layer = self._layers(c)[new]
            votes = np.zeros(k)
            if radar and teammate_flags_M is not None:
                votes = np.where(teammate_flags_M[new], 1.0, -1.0)
            # Floating debris starts at the current's velocity, a moored hazard at rest.
            drifting = (layer == LAYER_SHALLOW) & (votes <= 0)
            if self.current_xy is not None and drifting.any():
                X[drifting, 2:] = self.current_xy
                vel_std[drifting] = self.cfg.drift_init_vel_std
            vel_std[layer == LAYER_DEEP] = self.cfg.moored_init_vel_std
            P[:, 2, 2] = P[:, 3, 3] = vel_std**2
            self.X_T4 = np.concatenate([self.X_T4, X])
            self.P_T44 = np.concatenate([self.P_T44, P])
            self.hits_T = np.concatenate([self.hits_T, np.ones(k)])
            self.misses_T = np.concatenate([self.misses_T, np.zeros(k)])
            self.radar_hits_T = np.concatenate([self.radar_hits_T, np.full(k, float(radar))])
            self.sonar_hits_T = np.concatenate([self.sonar_hits_T, np.full(k, float(not radar))])
            self.deep_hits_T = np.concatenate([self.deep_hits_T, (layer == LAYER_DEEP).astype(float)])
            self.shallow_hits_T = np.concatenate([self.shallow_hits_T, ((layer == LAYER_SHALLOW) & (not radar)).astype(float)])
            self.camera_hits_T = np.concatenate([self.camera_hits_T, np.zeros(k)])
            self.size_T = np.concatenate([self.size_T, c.size_M[new]])
            self.mate_votes_T = np.concatenate([self.mate_votes_T, votes])
            self.hit_now_T = np.concatenate([self.hit_now_T, np.ones(k, bool)])
            self.last_hit_T = np.concatenate([self.last_hit_T, np.full(k, self.t_s)])
        return track_M

    @staticmethod
    def _layers(c: Contacts) -> np.ndarray:
        if c.source == SOURCE_RADAR:
            return np.full(len(c.xy_M2), LAYER_SHALLOW, np.int8)
        return np.full(len(c.xy_M2), LAYER_UNKNOWN, np.int8) if c.layer_M is None else np.asarray(c.layer_M, np.int8)

    def confirm_by_camera(self, own_xy: np.ndarray, heading: float, detections_D3: np.ndarray, fov_rad: float) -> None:
        """Count camera confirmations: a track whose bearing lies inside a detection's width."""
        if self.n == 0 or len(detections_D3) == 0:
            return
        rel = self.X_T4[:, :2] - own_xy
        bearing = np.angle(np.exp(1j * (np.arctan2(rel[:, 1], rel[:, 0]) - heading)))
        d = np.abs(bearing[:, None] - detections_D3[None, :, 0])
        tol = np.maximum(detections_D3[None, :, 1] / 2, np.deg2rad(3.0))
        seen = ((d <= tol).any(axis=1)) & (np.abs(bearing) <= fov_rad / 2)
        self.camera_hits_T[seen] += 1

    def end_step(self, observable_T: np.ndarray) -> None:
        """Count misses (a full miss when the track was observable, a fraction otherwise), prune, merge."""
        if self.n == 0:
            return
        missed = ~self.hit_now_T
        self.misses_T[missed] += np.where(observable_T[missed], 1.0, self.cfg.unobserved_miss)
        keep = self.misses_T < self.cfg.max_misses + 0.5
        # Two tracks on one object: keep the one with more hits.
        if keep.sum() > 1:
            xy = self.X_T4[:, :2]
            d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
            # Centres inside the larger one's radius: one object (obstacles do not overlap).
            near = d < np.maximum(self.cfg.gate_m * 0.4, self.cfg.merge_frac * np.maximum(self.size_T[:, None], self.size_T[None, :]))
            deep, shallow = self.deep_hits_T > 0, (self.shallow_hits_T > 0) | (self.radar_hits_T > 0)
            near &= ~((deep[:, None] & shallow[None]) | (shallow[:, None] & deep[None]))  # a hazard under debris is two objects
            rank = self.hits_T + 100.0 * (self.radar_hits_T > 0)  # radar places surface objects best
            for i, j in zip(*np.nonzero(np.triu(near, 1))):
                if keep[i] and keep[j]:
                    keep[j if rank[i] >= rank[j] else i] = False
        self._select(keep)

    def _select(self, keep: np.ndarray) -> None:
        for name in ("X_T4", "P_T44", "hits_T", "misses_T", "radar_hits_T", "sonar_hits_T", "deep_hits_T", "shallow_hits_T", "camera_hits_T", "size_T", "mate_votes_T", "hit_now_T", "last_hit_T"):
            setattr(self, name, getattr(self, name)[keep])

    # ------------------------------------------------------------------ outputs
    def confirmed(self) -> np.ndarray:
        """Tracks worth reporting: enough hits (more for sonar-only ones, where ghosts live), and
        either seen lately or a slow, well-established track coasting out of view."""
        c = self.cfg
        need = np.where(self.radar_hits_T > 0, c.confirm_hits, c.confirm_hits_sonar)
        speed = np.linalg.norm(self.X_T4[:, 2:], axis=1)
        if self.current_xy is not None:  # drifting with the current is slow relative to the water
            speed = np.minimum(speed, np.linalg.norm(self.X_T4[:, 2:] - self.current_xy, axis=1))
        recent = self.misses_T <= 1.0
        coasting = (self.hits_T >= c.coast_min_hits) & (speed <= c.coast_max_speed) & (self.t_s - self.last_hit_T <= c.coast_max_s)
        # A hull-sized echo that radar never saw is a teammate beyond radar range, not debris.
        hull = (self.radar_hits_T == 0) & (self.size_T < c.teammate_size_m[1] + 0.1)
        return (self.hits_T >= need) & (recent | coasting) & ~hull

    def types(self) -> np.ndarray:
        """TokenType per track: teammate by radar size votes or by a hull-sized track moving faster
        than any debris drifts; surface when radar saw it or its echoes are shallow; else submerged."""
        t = np.full(self.n, int(TokenType.OBSTACLE_SUBMERGED), np.uint8)
        t[(self.radar_hits_T > 0) | ((self.shallow_hits_T > 0) & (self.deep_hits_T == 0))] = int(TokenType.OBSTACLE_SURFACE)
        speed = np.linalg.norm(self.X_T4[:, 2:], axis=1)
        fast = (speed > self.cfg.teammate_min_speed) & (self.size_T <= self.cfg.teammate_size_m[1] + 1.0) & (self.hits_T >= 3)
        t[((self.radar_hits_T > 0) & (self.mate_votes_T > 0)) | fast] = int(TokenType.TEAMMATE)
        return t

    def confidence(self) -> np.ndarray:
        hits = self.hits_T + 0.5 * self.camera_hits_T
        return ((1.0 - 0.5**hits) * 0.7**self.misses_T).astype(np.float32)
