"""Scoring entity frames against ground truth (benchmark and tests). Pure logic.

An obstacle token matches a true obstacle when their relative positions are within
`gate_m` (Hungarian assignment). Truth set: the `MAX_OBSTACLES` nearest obstacles whose
centre is within `ENTITY_RANGE_M` of the vessel, in every direction: one behind the vessel
or outside every sensor's view counts the same as one ahead (a vessel that saw it before
and remembers it gets the hit). A token that matches neither an obstacle nor a teammate
within 35 m is a false positive; a token on a teammate is one too. Recall, position and
radius errors are also split by type (surface, submerged) under the same one matching.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from protocol.messages import ENTITY_RANGE_M, MAX_OBSTACLES, EntityFrame, TokenType, Truth

OBSTACLE_TYPES = (int(TokenType.OBSTACLE_SURFACE), int(TokenType.OBSTACLE_SUBMERGED))


@dataclass
class DetectionScore:
    tp: int = 0
    fp: int = 0
    fn: int = 0
    pos_sq: list = field(default_factory=list)
    vel_sq: list = field(default_factory=list)
    type_ok: int = 0
    mate_tp: int = 0
    mate_fn: int = 0
    mate_fp: int = 0
    tp_by_kind: list = field(default_factory=lambda: [0, 0])
    """True positives per true kind: [surface, submerged]."""
    n_by_kind: list = field(default_factory=lambda: [0, 0])
    """Truth obstacles in the truth set per kind: [surface, submerged]."""
    pos_sq_by_kind: list = field(default_factory=lambda: [[], []])
    radius_err_by_kind: list = field(default_factory=lambda: [[], []])
    """Token radius minus true radius (m) per matched pair, per true kind."""
    matched: list = field(default_factory=list)
    """(truth obstacle index, distance m) per matched pair of this frame (first-seen ranges)."""

    def add(self, other: DetectionScore) -> None:
        for k in ("tp", "fp", "fn", "type_ok", "mate_tp", "mate_fn", "mate_fp"):
            setattr(self, k, getattr(self, k) + getattr(other, k))
        self.pos_sq += other.pos_sq
        self.vel_sq += other.vel_sq
        for kind in (0, 1):
            self.tp_by_kind[kind] += other.tp_by_kind[kind]
            self.n_by_kind[kind] += other.n_by_kind[kind]
            self.pos_sq_by_kind[kind] += other.pos_sq_by_kind[kind]
            self.radius_err_by_kind[kind] += other.radius_err_by_kind[kind]

    def summary(self) -> dict:
        def rate(a, b):
            return float(a / b) if b else float("nan")

        def stats(kind: int) -> dict:
            err = np.asarray(self.radius_err_by_kind[kind], float)
            pos = self.pos_sq_by_kind[kind]
            return {
                "recall": rate(self.tp_by_kind[kind], self.n_by_kind[kind]),
                "n_truth": self.n_by_kind[kind],
                "pos_rmse_m": float(np.sqrt(np.mean(pos))) if pos else float("nan"),
                "radius_err_mean_m": float(err.mean()) if len(err) else float("nan"),
                "radius_err_abs_m": float(np.abs(err).mean()) if len(err) else float("nan"),
            }

        all_err = np.asarray(self.radius_err_by_kind[0] + self.radius_err_by_kind[1], float)
        return {
            "recall": rate(self.tp, self.tp + self.fn),
            "precision": rate(self.tp, self.tp + self.fp),
            "pos_rmse_m": float(np.sqrt(np.mean(self.pos_sq))) if self.pos_sq else float("nan"),
            "vel_rmse_ms": float(np.sqrt(np.mean(self.vel_sq))) if self.vel_sq else float("nan"),
            "type_accuracy": rate(self.type_ok, self.tp),
            "teammate_recall": rate(self.mate_tp, self.mate_tp + self.mate_fn),
            "teammate_precision": rate(self.mate_tp, self.mate_tp + self.mate_fp),
            "n_truth": self.tp + self.fn,
            "radius_err_mean_m": float(all_err.mean()) if len(all_err) else float("nan"),
            "radius_err_abs_m": float(np.abs(all_err).mean()) if len(all_err) else float("nan"),
            "surface": stats(0),
            "submerged": stats(1),
        }


def _match(pred_P2: np.ndarray, true_T2: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray]:
    if len(pred_P2) == 0 or len(true_T2) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    cost = np.linalg.norm(pred_P2[:, None] - true_T2[None], axis=2)
    r, c = linear_sum_assignment(np.where(cost > gate, 1e6, cost))
    ok = cost[r, c] <= gate
    return r[ok], c[ok]


def score_frame(frame: EntityFrame, truth: Truth, gate_m: float = 4.0) -> DetectionScore:
    """Detection score of one vessel's frame against the truth of the same step."""
    me = truth.usv[frame.usv]
    own_xy, own_v = me[0:2].astype(float), me[4:6].astype(float)
    obs = truth.obstacles.astype(float)
    rel_obs = obs[:, :2] - own_xy
    d = np.linalg.norm(rel_obs, axis=1)
    near = np.flatnonzero(d <= ENTITY_RANGE_M)
    near = near[np.argsort(d[near])][:MAX_OBSTACLES]
    mates = np.array([j for j in range(len(truth.usv)) if j != frame.usv], int)
    rel_mates = truth.usv[mates, :2].astype(float) - own_xy if len(mates) else np.zeros((0, 2))
    mates_near = mates[np.linalg.norm(rel_mates, axis=1) <= ENTITY_RANGE_M] if len(mates) else mates

    m, kin = frame.mask, frame.kinematics.astype(float)
    is_obs = m & np.isin(frame.types, OBSTACLE_TYPES)
    is_mate = m & (frame.types == int(TokenType.TEAMMATE))
    s = DetectionScore()
    pred = kin[is_obs]
    r, c = _match(pred[:, :2], rel_obs[near], gate_m)
    s.tp, s.fn = len(r), len(near) - len(r)
    kind_near = (obs[near, 5] > 0.5).astype(int)
    s.n_by_kind = [int((kind_near == 0).sum()), int((kind_near == 1).sum())]
    for pi, ti in zip(r, c):
        j, kind = near[ti], int(kind_near[ti])
        s.pos_sq.append(float(np.sum((pred[pi, :2] - rel_obs[j]) ** 2)))
        s.vel_sq.append(float(np.sum((pred[pi, 2:4] - (obs[j, 3:5] - own_v)) ** 2)))
        want = int(TokenType.OBSTACLE_SUBMERGED) if kind else int(TokenType.OBSTACLE_SURFACE)
        s.type_ok += int(pred[pi, 5]) == want
        s.tp_by_kind[kind] += 1
        s.pos_sq_by_kind[kind].append(s.pos_sq[-1])
        s.radius_err_by_kind[kind].append(float(pred[pi, 4] - obs[j, 2]))
        s.matched.append((int(j), float(d[j])))
    # Unmatched obstacle tokens: false positives unless they sit on some obstacle further out.
    rest = np.setdiff1d(np.arange(len(pred)), r)
    if len(rest):
        far = np.flatnonzero(d <= ENTITY_RANGE_M + gate_m)
        far = np.setdiff1d(far, near[c])
        r2, _ = _match(pred[rest, :2], rel_obs[far], gate_m)
        s.fp = len(rest) - len(r2)
    mp = kin[is_mate]
    rm, _ = _match(mp[:, :2], rel_mates[np.isin(mates, mates_near)] if len(mates) else np.zeros((0, 2)), gate_m)
    s.mate_tp, s.mate_fn, s.mate_fp = len(rm), len(mates_near) - len(rm), len(mp) - len(rm)
    return s


def ghost_clusters(clusters_world_K3: np.ndarray, truth: Truth, slack_m: float = 3.0) -> int:
    """Sonar clusters that lie on no obstacle or vessel (within radius + slack)."""
    if len(clusters_world_K3) == 0:
        return 0
    objs = np.concatenate([truth.obstacles[:, [0, 1, 2]], np.c_[truth.usv[:, :2], np.full(len(truth.usv), 2.0)]]).astype(float)
    d = np.linalg.norm(clusters_world_K3[:, None, :2] - objs[None, :, :2], axis=2) - objs[None, :, 2]
    return int((d.min(axis=1) > slack_m).sum())
