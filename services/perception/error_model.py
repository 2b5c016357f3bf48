"""Vectorised perception-error model: entity frames for all B worlds × N vessels from the sim's truth.

The training fast lane (docs/training.md, "Fast lane"): `BatchedSim(sensors=False)` + this model
+ the agent, instead of rendering camera and sonar and running the real pipeline. Pure NumPy
(the state encoder aside), no Open3D, OpenCV or image/point encoders. The frames have exactly
the layout perception publishes (`protocol.messages.EntityFrame`, filled as
`services.perception.entities.build_entities` fills it): Self, up to 5 teammates, up to 10
obstacles within 30 m, each group by distance, padded; nav per `NAV_COLUMNS`; the 16×16 crop
of a per-vessel coverage belief marked from the vessel's own (noisy) position and the
teammates it reports.

Errors (`ErrorModelConfig`, each with its default and reason; `ErrorModelConfig.zero()` turns
them all off, and then the frames equal `truth_frames.TruthPerception`'s, tested):
- whether a true object is reported: per (vessel, object) a latent N(0, 1) that wanders (AR(1));
  the object is reported while it lies under the threshold of its current bin, so its report rate
  is the calibrated rate by type × range bin × bearing bin at every step, and reports come in runs
  as the real pipeline's do (the correlation is fitted to its P(reported next | reported now):
  tracks coast, they do not flicker); a submerged obstacle the sonar fan has never held is not a token outside the fan;
  once held, `remember_hazards` keeps it at the out-of-fan rate (the hazard map);
- position (radial bias, isotropic std), velocity (std), radius (bias, std), type confusion,
  confidence, Poisson false positives per frame;
- nav: AR(1) position error (the own-ship filter's error wanders), heading and velocity noise;
  stream flags drawn at their calibrated rates.

`python -m services.mixer_trainer.calibrate_lane calibrate ...` (planners steering; `python -m services.perception.error_model calibrate --policy wander` without them) measures all of them on the real
pipeline (`BatchedSim(sensors=True)` + `BatchedPerception`) and writes the JSON this module loads.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.coverage import CoverageGrid, home_regions
from protocol.messages import ENTITY_RANGE_M, MAX_OBSTACLES, MAX_TEAMMATES, N_KIN, N_TOKENS, EntityFrame, TokenType
from services.perception.entities import RegionSums, global_views

KINDS: tuple[str, ...] = ("teammate", "surface", "submerged")
"""Kinds of true object the model reports, in table order."""
KIND_TYPE = {"teammate": int(TokenType.TEAMMATE), "surface": int(TokenType.OBSTACLE_SURFACE), "submerged": int(TokenType.OBSTACLE_SUBMERGED)}
CONFUSED_AS = {"teammate": int(TokenType.OBSTACLE_SURFACE), "surface": int(TokenType.OBSTACLE_SUBMERGED), "submerged": int(TokenType.OBSTACLE_SURFACE)}
"""The wrong type a kind is reported as when it is confused (radar sees a hull as debris; sonar sees surface debris first)."""
N_FLAG_BITS = 8
ZERO_FEATURE_SPEC = "truth"
"""Feature-spec id of frames built without an encoder bundle (as `truth_frames`): a learned policy refuses them."""


CONDITIONS: tuple[str, ...] = ("plain", "closing", "crowded", "crowded_closing")
"""Report-rate conditions of an object (index closing + 2 · crowded): `ErrorModelConfig.p_report_when`."""


def crowded_obstacles(pos_BM2: np.ndarray, r_BM: np.ndarray, gap_m: float) -> np.ndarray:
    """(B, M) an obstacle's surface lies within `gap_m` of another obstacle's surface."""
    gap = _norm(pos_BM2[:, :, None] - pos_BM2[:, None]) - r_BM[:, :, None] - r_BM[:, None]
    M = pos_BM2.shape[1]
    gap[:, np.arange(M), np.arange(M)] = np.inf
    return (gap < gap_m).any(-1) if M else np.zeros(r_BM.shape, bool)


def _per_kind(value: float) -> dict[str, float]:
    return {k: float(value) for k in KINDS}


@dataclass
class ErrorModelConfig:
    """Parameters of the error model; `calibrate` measures them on the real pipeline (JSON in models/perception_error/)."""

    range_bins_m: list[float] = field(default_factory=lambda: [0.0, 10.0, 20.0, 30.0])
    """Range bin edges of the report-rate table (the last bin extends to any range)."""
    bearing_bins_deg: list[float] = field(default_factory=lambda: [0.0, 45.0, 65.0, 120.0, 180.0])
    """|Bearing from the bow| bin edges: 65° is the sonar fan's edge (130° fan), 45° the camera's."""
    p_report: dict[str, list[list[float]]] = field(
        default_factory=lambda: {
            "teammate": [[0.95] * 4] * 3,
            "surface": [[0.9] * 4] * 3,
            "submerged": [[0.7, 0.6, 0.4, 0.4], [0.7, 0.6, 0.4, 0.4], [0.6, 0.5, 0.3, 0.3]],
        }
    )
    """Per kind, [range bin][bearing bin]: probability a true object there is reported (stationary rate), for an object
    neither closing nor crowded (`CONDITIONS`); the others have their own tables in `p_report_when`."""
    p_report_when: dict[str, dict[str, list[list[float]]]] = field(default_factory=dict)
    """Per condition (`closing`, `crowded`, `crowded_closing`), per kind, the same table. Where the real pipeline misses
    an object is not random: it sees what a vessel heads for far better, and it loses objects that crowd each other (their
    sonar clusters and radar returns merge), not isolated ones (measured, complex, within 15 m surface distance: submerged
    reported 0.87 isolated vs 0.52 crowded, surface 0.98 vs 0.90; ahead in the fan, submerged 0.81 closing vs 0.26 not). One
    rate per bin for all spreads the misses onto the isolated hazard a vessel steers for: frontier deployed then collides
    3.8-6.4 times per episode in the lane (0.7 through the real pipeline), three quarters of it on objects the frame did not
    show. A condition left out uses `p_report`."""
    closing_m_s: float = 1.0
    """Closing speed (m/s, from the true distance one decision step apart) above which an object counts as closing."""
    crowd_gap_m: float = 6.0
    """An obstacle whose surface lies within this of another obstacle's is crowded (teammates never are)."""
    report_corr: dict[str, float] = field(default_factory=lambda: {"teammate": 0.9, "surface": 0.9, "submerged": 0.85})
    """`report_process="latent"` only: lag-one correlation of the latent report variable, fitted so that P(reported next
    step | reported now) is the real pipeline's (`stay_reported`)."""
    stay_reported: dict[str, float] = field(default_factory=lambda: _per_kind(float("nan")))
    """The measured P(reported next step | reported now) per kind, all conditions together."""
    stay_when: dict[str, dict[str, float]] = field(default_factory=dict)
    """Per condition (`CONDITIONS`, all four), per kind: P(reported next step | reported now), measured; missing: `stay_reported`."""
    report_process: str = "markov"
    """How reports of one object follow each other. `markov`: a two-state chain per (vessel, object), reported again with
    P = the condition's `stay_when`, recovering from a miss with the P that keeps its marginal the bin's rate at every step
    (`ErrorPerception._markov`), so misses are short where the real pipeline's are (an isolated hazard ahead) and long
    where they are (a crowded one). `latent`: a
    wandering N(0, 1) under the bin's threshold (`report_corr`), the earlier model: a deep draw hides an object for many
    steps wherever it is, and the frontier planner then collided 4.3 times per episode in the lane (0.7 really)."""
    submerged_needs_sighting: bool = True
    """A submerged obstacle is only ever reported after the forward sonar fan has held it (radar and camera miss it)."""
    remember_hazards: bool = True
    """Once the fan has held a submerged hazard, it is reported outside the fan at the table's out-of-fan rate (the
    hazard map); False: it only coasts out (persistence) and is not reported again until the fan holds it again."""
    sonar_fov_deg: float = 130.0
    """The sonar fan (the scenario's `sonar_fov`; `for_scenario` copies it)."""
    sonar_range_m: float = 60.0
    """The sonar's range (the scenario's `sonar_range`; `for_scenario` copies it)."""
    range_bias_m: dict[str, float] = field(default_factory=lambda: _per_kind(0.0))
    """Mean radial position error (m; + = reported further away): sonar ranges the near surface, then fits a circle."""
    pos_std_m: dict[str, float] = field(default_factory=lambda: {"teammate": 0.8, "surface": 0.8, "submerged": 1.2})
    """Per-axis position error std (m) of a reported object after the bias."""
    vel_std_ms: dict[str, float] = field(default_factory=lambda: {"teammate": 0.4, "surface": 0.2, "submerged": 0.2})
    """Per-axis relative-velocity error std (m/s) against truth minus the own nav velocity."""
    radius_bias_m: dict[str, float] = field(default_factory=lambda: _per_kind(0.0))
    """Mean reported-minus-true radius (m)."""
    radius_std_m: dict[str, float] = field(default_factory=lambda: {"teammate": 0.3, "surface": 0.8, "submerged": 1.0})
    """Std of the reported radius around the bias (m)."""
    p_confused: dict[str, float] = field(default_factory=lambda: _per_kind(0.0))
    """Probability per frame a reported object carries the wrong type (`CONFUSED_AS`)."""
    confidence: dict[str, float] = field(default_factory=lambda: _per_kind(1.0))
    """Confidence column of a reported object (the tracker's mean for that kind)."""
    fp_per_frame: float = 0.1
    """Mean false-positive obstacle tokens per frame (Poisson), placed uniformly within the entity range."""
    fp_submerged_frac: float = 0.7
    """Share of false positives typed submerged (most ghosts are sonar clusters)."""
    fp_radius_m: tuple[float, float] = (2.0, 6.0)
    """Uniform radius range of a false positive (m)."""
    fp_confidence: float = 0.5
    """Confidence column of a false positive."""
    nav_pos_std_m: float = 1.0
    """Stationary std per axis of the own-position error in the frame's nav (the own-ship filter's output)."""
    nav_pos_corr: float = 0.9
    """Lag-one correlation of that error per decision step (the filter smooths: its error wanders slowly)."""
    nav_heading_std_rad: float = 0.02
    """Heading error std (rad)."""
    nav_vel_std_ms: float = 0.05
    """Per-axis velocity error std of the nav fix (m/s)."""
    flag_rates: list[float] = field(default_factory=lambda: [0.0] * N_FLAG_BITS)
    """P(bit k of `EntityFrame.flags` set) per frame (`StreamFlag`: missing nav, camera, sonar, radar, then stale)."""
    source: dict = field(default_factory=dict)
    """Provenance of a calibration: scenario, seeds, episodes, steps, when, the perception settings."""

    @classmethod
    def zero(cls) -> ErrorModelConfig:
        """Every error off: the frames are the truth frames (`truth_frames.TruthPerception`)."""
        ones = [[1.0] * 4] * 3
        return cls(
            p_report={k: [list(r) for r in ones] for k in KINDS}, submerged_needs_sighting=False,
            range_bias_m=_per_kind(0.0), pos_std_m=_per_kind(0.0), vel_std_ms=_per_kind(0.0), radius_bias_m=_per_kind(0.0),
            radius_std_m=_per_kind(0.0), p_confused=_per_kind(0.0), confidence=_per_kind(1.0), fp_per_frame=0.0,
            nav_pos_std_m=0.0, nav_heading_std_rad=0.0, nav_vel_std_ms=0.0, flag_rates=[0.0] * N_FLAG_BITS,
        )

    def for_scenario(self, scenario_cfg) -> ErrorModelConfig:
        """A copy with the sonar fan and range of the scenario."""
        return dataclasses.replace(self, sonar_fov_deg=float(np.degrees(scenario_cfg.sonar_fov)), sonar_range_m=float(scenario_cfg.sonar_range))

    def validate(self) -> None:
        """Raise ValueError naming every field that is out of range or of the wrong shape."""
        problems = []
        nr, nb = len(self.range_bins_m) - 1, len(self.bearing_bins_deg) - 1
        for k in KINDS:
            t = np.asarray(self.p_report.get(k, []), float)
            if t.shape != (nr, nb):
                problems.append(f"p_report[{k!r}] has shape {t.shape}, need (range bins {nr}, bearing bins {nb})")
            elif ((t < 0) | (t > 1)).any():
                problems.append(f"p_report[{k!r}] must lie in [0, 1]")
            for cond, tables in self.p_report_when.items():
                tc = np.asarray(tables.get(k, []), float)
                if cond not in CONDITIONS[1:] or tc.shape != (nr, nb) or ((tc < 0) | (tc > 1)).any():
                    problems.append(f"p_report_when[{cond!r}][{k!r}]: conditions are {list(CONDITIONS[1:])}, tables ({nr}, {nb}) in [0, 1]; got shape {tc.shape}")
            for name in ("report_corr", "p_confused", "range_bias_m", "pos_std_m", "vel_std_ms", "radius_bias_m", "radius_std_m", "confidence"):
                if k not in getattr(self, name):
                    problems.append(f"{name} lacks kind {k!r}")
        if any(not 0 <= v < 1 for v in self.report_corr.values()) or any(not 0 <= v <= 1 for v in self.p_confused.values()):
            problems.append("report_corr must lie in [0, 1) and p_confused in [0, 1]")
        if self.report_process not in ("markov", "latent"):
            problems.append(f"report_process must be 'markov' or 'latent', got {self.report_process!r}")
        for cond, stays in self.stay_when.items():
            if cond not in CONDITIONS or any(not 0 <= float(stays.get(k, 0.5)) <= 1 for k in KINDS):
                problems.append(f"stay_when[{cond!r}]: conditions are {list(CONDITIONS)}, values in [0, 1]")
        if min([*self.pos_std_m.values(), *self.vel_std_ms.values(), *self.radius_std_m.values(), self.nav_pos_std_m, self.nav_vel_std_ms, self.nav_heading_std_rad]) < 0:
            problems.append("standard deviations must be >= 0")
        if not 0 <= self.nav_pos_corr < 1 or self.fp_per_frame < 0 or len(self.flag_rates) != N_FLAG_BITS:
            problems.append(f"need 0 <= nav_pos_corr < 1, fp_per_frame >= 0 and {N_FLAG_BITS} flag_rates")
        if problems:
            raise ValueError("perception error model: " + "; ".join(problems))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ErrorModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"perception error model has unknown fields {sorted(unknown)}; known: {sorted(known)}")
        out = cls(**{**d, "fp_radius_m": tuple(d.get("fp_radius_m", (2.0, 6.0)))})
        out.validate()
        return out

    def save(self, path: str | Path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> ErrorModelConfig:
        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(f"no perception error model at {p}; make one with `python -m services.mixer_trainer.calibrate_lane calibrate --out {p}`")
        return cls.from_dict(json.loads(p.read_text()))


DEFAULT_MODEL_DIR = Path(__file__).resolve().parents[2] / "models" / "perception_error"
"""Calibrated models, one JSON per scenario (`<scenario>.json`)."""


def load_error_model(scenario: str, path: str | Path | None = None) -> ErrorModelConfig:
    """The calibrated model of a scenario (models/perception_error/<scenario>.json) or the file at `path`."""
    return ErrorModelConfig.load(path if path else DEFAULT_MODEL_DIR / f"{scenario}.json")


def state_vectors(nav_A7: np.ndarray, map_w: float, map_h: float, flags_A: np.ndarray, max_speed: float = 3.0) -> np.ndarray:
    """`encoders.state_vector` for A vessels at once (A, 12) float32 (tested equal row by row)."""
    n = np.where(np.isfinite(nav_A7), nav_A7, 0.0).astype(np.float64)
    x, y, hd, spd, vx, vy, en = (n[:, k] for k in range(7))
    f = np.asarray(flags_A, np.int64)
    return np.stack(
        [x / map_w * 2 - 1, y / map_h * 2 - 1, np.cos(hd), np.sin(hd), spd / max_speed, vx / max_speed, vy / max_speed, en,
         (f & 0x0F != 0).astype(float), (f & 0xF0 != 0).astype(float), np.minimum(x, map_w - x) / 50.0, np.minimum(y, map_h - y) / 50.0],
        axis=1,
    ).astype(np.float32)


def _norm(v_2: np.ndarray) -> np.ndarray:
    """Length along the last axis, computed as `np.linalg.norm(..., axis=-1)` computes it (same rounding as the reference)."""
    x, y = v_2[..., 0], v_2[..., 1]
    return np.sqrt(x * x + y * y)  # a two-term add.reduce is this one addition: bit for bit linalg.norm


def _f32(a: np.ndarray) -> np.ndarray:
    """Truth as the wire carries it (`Truth` arrays are float32), back in float64: the reference does the same."""
    return np.asarray(a, np.float32).astype(np.float64)


class BatchedCoverageBelief:
    """Every vessel's coverage belief (B, N, H, W) and crops, vectorised; the rule of `entities.CoverageBelief`."""

    def __init__(self, batch: int, n_usv: int, map_w: float, map_h: float, cell_m: float, swath_m: float, crop: int = 16) -> None:
        self.grid_def = CoverageGrid(map_w, map_h, cell_m, swath_m)
        self.rows, self.cols = self.grid_def.shape
        self.B, self.N, self.crop, self.cell_m, self.swath_m = batch, n_usv, crop, cell_m, swath_m
        self.regions = home_regions(n_usv, map_w, map_h, cell_m)  # (N, H, W): each vessel's home region
        self._region_sums = RegionSums(self.regions, np.tile(np.arange(n_usv), batch))  # grid b·N + i has vessel i's
        # stored with a crop-wide border of -1 (outside the harbour), so a crop is one window of it
        self._pad = crop
        self._padded = np.full((batch, n_usv, self.rows + 2 * crop, self.cols + 2 * crop), -1.0, np.float32)
        self.grid = self._padded[:, :, crop : crop + self.rows, crop : crop + self.cols]
        """(B, N, H, W) view: 1 = believed covered."""
        self._windows = np.lib.stride_tricks.sliding_window_view(self._padded, (crop, crop), axis=(2, 3))
        k = self.grid_def.reach_cells
        self._off = np.arange(-k, k + 1)

    def reset(self) -> None:
        self.grid[:] = 0.0

    def mark(self, xy_BNQ2: np.ndarray, valid_BNQ: np.ndarray) -> None:
        """Mark, in vessel (b, i)'s belief, every cell whose centre lies within the swath of one of its Q positions."""
        ok = valid_BNQ & np.isfinite(xy_BNQ2).all(-1)
        b, i, q = np.nonzero(ok)
        x, y = xy_BNQ2[b, i, q, 0], xy_BNQ2[b, i, q, 1]
        r = np.floor(y / self.cell_m).astype(np.int64)[:, None, None] + self._off[None, :, None]
        c = np.floor(x / self.cell_m).astype(np.int64)[:, None, None] + self._off[None, None, :]
        dy = (r + 0.5) * self.cell_m - y[:, None, None]
        dx = (c + 0.5) * self.cell_m - x[:, None, None]
        hit = (dy**2 + dx**2 <= self.swath_m**2) & (r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols)
        p = np.nonzero(hit)
        self.grid[b[p[0]], i[p[0]], r[p[0], p[1], 0], c[p[0], 0, p[2]]] = 1.0

    def crops(self, xy_BN2: np.ndarray) -> np.ndarray:
        """(B, N, C, C) egocentric crops, north-up, Self at (C//2, C//2); -1 outside the harbour (or without a position)."""
        C, pad = self.crop, self._pad
        ok = np.isfinite(xy_BN2).all(-1)
        xy = np.where(ok[..., None], xy_BN2, 0.0)
        r0 = np.floor(xy[..., 1] / self.cell_m).astype(np.int64) - C // 2 + pad
        c0 = np.floor(xy[..., 0] / self.cell_m).astype(np.int64) - C // 2 + pad
        # a window wholly in the border is all -1, whichever it is: clip to the nearest one there
        far = ~ok | (r0 < 0) | (c0 < 0) | (r0 > self.rows + pad) | (c0 > self.cols + pad)
        r0, c0 = np.where(far, 0, r0), np.where(far, 0, c0)
        out = self._windows[np.arange(self.B)[:, None], np.arange(self.N)[None, :], r0, c0]
        out[far] = -1.0
        return out

    def global_views(self, xy_BN2: np.ndarray) -> np.ndarray:
        """(B, N, 3, G, G) egocentric global views (`entities.global_views`, each vessel's home region in channel 2)."""
        B, N = self.B, self.N
        g = global_views(self.grid.reshape(B * N, self.rows, self.cols), np.asarray(xy_BN2).reshape(B * N, 2), self.cell_m, region_BHW=self._region_sums)
        return g.reshape(B, N, *g.shape[1:])


class ErrorPerception:
    """Entity frames of all B worlds × N vessels of a `BatchedSim` from its truth, with calibrated errors."""

    def __init__(self, scenario_cfg, batch: int, params: ErrorModelConfig | None = None, encoders=None, seed: int = 0, crop_cells: int = 16) -> None:
        self.cfg, self.B, self.N = scenario_cfg, int(batch), int(scenario_cfg.n_usv)
        self.params = (params or ErrorModelConfig()).for_scenario(scenario_cfg)
        self.params.validate()
        self.encoders = encoders
        self.feature_spec_id = encoders.spec.id if encoders is not None else ZERO_FEATURE_SPEC
        self.feature_dims = dict(encoders.spec.dims) if encoders is not None else {"vision": 0, "sonar": 0, "state": 0}
        self.feature_width = sum(self.feature_dims.values())
        c = scenario_cfg
        self.belief = BatchedCoverageBelief(self.B, self.N, c.map_w, c.map_h, c.cell_m, c.swath_radius, crop_cells)
        p = self.params
        self._rb, self._bb = np.asarray(p.range_bins_m, float), np.radians(np.asarray(p.bearing_bins_deg, float))
        tables = [p.p_report] + [p.p_report_when.get(cond, p.p_report) for cond in CONDITIONS[1:]]
        self._table = np.stack([np.stack([np.asarray(t[k], float) for k in KINDS]) for t in tables])  # (4, 3, R, Bb): CONDITIONS
        from scipy.special import ndtri

        self._threshold = ndtri(self._table)  # reported when the latent N(0, 1) lies below: -inf at 0, +inf at 1
        self._per_kind = {name: np.array([getattr(p, name)[k] for k in KINDS], float) for name in
                          ("report_corr", "p_confused", "range_bias_m", "pos_std_m", "vel_std_ms", "radius_bias_m", "radius_std_m", "confidence")}
        fallback = {k: p.stay_reported[k] if np.isfinite(p.stay_reported[k]) else 0.9 for k in KINDS}
        self._stay = np.array([[float(p.stay_when.get(cond, {}).get(k, fallback[k])) for k in KINDS] for cond in CONDITIONS])  # (4, 3)
        self._confused = np.array([CONFUSED_AS[k] for k in KINDS], np.uint8)
        self._kind_type = np.array([KIND_TYPE[k] for k in KINDS], np.uint8)
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        """New episode: no tracks, no sightings, empty beliefs, a fresh nav error; `seed` restarts the noise."""
        if seed is not None:
            self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x9E3779B9]))
        K = self.N + self.cfg.n_obstacles
        self.latent_BNK = self.rng.standard_normal((self.B, self.N, K))
        self.on_BNK = np.zeros((self.B, self.N, K), bool)  # `markov`: reported last step
        self.p_BNK = np.zeros((self.B, self.N, K))  # `markov`: last step's rate (the chain's marginal then)
        self.fresh = True  # `markov`: the first step draws every object from its bin's rate
        self.seen_BNK = np.zeros((self.B, self.N, K), bool)
        self.dist_BNK = np.full((self.B, self.N, K), np.nan)  # last step's true distances: nothing closes on the first
        self.nav_err_BN2 = self.rng.normal(0.0, self.params.nav_pos_std_m, (self.B, self.N, 2))
        self.belief.reset()
        self.seq = 0

    # ------------------------------------------------------------------ the step
    def step(self, sim) -> dict[str, np.ndarray]:
        """Frame columns of every vessel now: features (B,N,F), kinematics (B,N,16,7), mask, types, nav (B,N,7), crop, flags."""
        p, c, w, rng = self.params, self.cfg, sim.w, self.rng
        B, N = self.B, self.N
        pos, vel, hd = _f32(w.pos_BN2), _f32(w.vel_BN2), _f32(w.heading_BN)
        opos, ovel, orad, osub = _f32(w.obs_pos_BM2), _f32(w.obs_vel_BM2), _f32(w.obs_r_BM), np.asarray(w.obs_sub_BM, bool)
        M = opos.shape[1]
        energy = np.clip(1.0 - _f32(w.energy_used_BN) / c.energy_capacity, 0.0, 1.0)

        # Nav: the own estimate, with a slowly wandering position error.
        rho = p.nav_pos_corr
        self.nav_err_BN2 = rho * self.nav_err_BN2 + np.sqrt(1 - rho**2) * rng.normal(0.0, p.nav_pos_std_m, (B, N, 2))
        own = pos + self.nav_err_BN2
        own_v = vel + rng.normal(0.0, p.nav_vel_std_ms, (B, N, 2))
        own_hd = hd + rng.normal(0.0, p.nav_heading_std_rad, (B, N))
        if p.nav_heading_std_rad > 0:
            own_hd = (own_hd + np.pi) % (2 * np.pi) - np.pi
        nav = np.concatenate([own, own_hd[..., None], np.hypot(own_v[..., 0], own_v[..., 1])[..., None], own_v, energy[..., None]], -1)

        # Candidates k: the N vessels (self masked out), then the M obstacles; truth relative to the true own pose.
        cpos = np.concatenate([pos, opos], 1)  # (B, K, 2)
        cvel = np.concatenate([vel, ovel], 1)
        crad = np.concatenate([np.full((B, N), float(c.usv_radius)), orad], 1)
        kind = np.concatenate([np.zeros((B, N), np.int64), np.where(osub, 2, 1)], 1)  # index into KINDS
        rel = cpos[:, None] - pos[:, :, None]  # (B, N, K, 2)
        dist = _norm(rel)
        is_self = np.zeros((B, N, N + M), bool)
        is_self[:, np.arange(N), np.arange(N)] = True

        # Which objects are reported this frame.
        bearing = np.abs((np.arctan2(rel[..., 1], rel[..., 0]) - hd[..., None] + np.pi) % (2 * np.pi) - np.pi)
        rbin = np.clip(np.searchsorted(self._rb, dist, side="right") - 1, 0, len(self._rb) - 2)
        bbin = np.clip(np.searchsorted(self._bb, bearing, side="right") - 1, 0, len(self._bb) - 2)
        kb = np.broadcast_to(kind[:, None], dist.shape)
        closing = ((self.dist_BNK - dist) > p.closing_m_s * c.dt).astype(np.int64)  # NaN (first step) compares False
        self.dist_BNK = dist
        crowded = np.concatenate([np.zeros((B, N), bool), crowded_obstacles(opos, orad, p.crowd_gap_m)], 1)  # (B, K)
        cond = closing + 2 * crowded[:, None, :].astype(np.int64)  # index into CONDITIONS
        pi = self._table[cond, kb, rbin, bbin]
        sub = kb == 2
        if p.submerged_needs_sighting:
            in_fan = (bearing < np.radians(p.sonar_fov_deg) / 2) & (dist <= p.sonar_range_m)
            out = sub & ~in_fan
            pi = np.where(out & ~(self.seen_BNK & p.remember_hazards), 0.0, pi)
        if p.report_process == "markov":
            on = self._markov(pi, self._stay[cond, kb]) & ~is_self
        else:
            # Reported while a slowly wandering N(0, 1) lies under the bin's threshold: P(reported) is the bin's rate at
            # every step and reports come in runs.
            rho = self._per_kind["report_corr"][kind][:, None]  # (B, 1, K)
            self.latent_BNK = rho * self.latent_BNK + np.sqrt(1 - rho**2) * rng.standard_normal(dist.shape)
            thr = self._threshold[cond, kb, rbin, bbin]
            if p.submerged_needs_sighting:
                thr = np.where(pi == 0.0, -np.inf, thr)
            on = (self.latent_BNK < thr) & ~is_self
        if p.submerged_needs_sighting:
            self.seen_BNK |= sub & in_fan  # the fan has held it: from now on the hazard map may know it

        # Reported values, drawn only where they can reach a token: reported and within range of it after the errors.
        reach = ENTITY_RANGE_M + max(abs(v) for v in p.range_bias_m.values()) + 6.0 * max(p.pos_std_m.values())
        sel = np.nonzero(on & (dist <= max(reach, c.radar_range)))
        ks, n_sel = kb[sel], len(sel[0])
        pk = self._per_kind
        rel_rep = np.zeros_like(rel)
        rel_rep[sel] = rel[sel] * (1 + pk["range_bias_m"][ks] / np.maximum(dist[sel], 1e-9))[:, None] + rng.normal(size=(n_sel, 2)) * pk["pos_std_m"][ks][:, None]
        relv_rep = np.zeros_like(rel)
        relv_rep[sel] = cvel[sel[0], sel[2]] - own_v[sel[0], sel[1]] + rng.normal(size=(n_sel, 2)) * pk["vel_std_ms"][ks][:, None]
        rad_rep = np.zeros_like(dist)
        # hulls are 2 m, obstacles 3-8 m: only a noisy radius ever reaches the 0.5 m floor
        rad_rep[sel] = np.maximum(crad[sel[0], sel[2]] + pk["radius_bias_m"][ks] + rng.normal(size=n_sel) * pk["radius_std_m"][ks], 0.5)
        typ = np.zeros(dist.shape, np.uint8)
        typ[sel] = np.where(rng.random(n_sel) < pk["p_confused"][ks], self._confused[ks], self._kind_type[ks])
        conf = np.zeros_like(dist)
        conf[sel] = pk["confidence"][ks]
        on = np.zeros_like(on)
        on[sel] = True

        # The entity range applies to the true distance: the calibrated rates already hold what the real pipeline
        # loses at the 30 m edge to its own errors (gating the noisy distance again would lose it twice).
        in_range = dist <= ENTITY_RANGE_M

        # False positives: Poisson per frame, uniform in the entity-range disc, static over ground.
        n_fp = rng.poisson(p.fp_per_frame, (B, N)) if p.fp_per_frame > 0 else np.zeros((B, N), np.int64)
        F = int(n_fp.max()) if n_fp.size else 0
        if F:
            fp_valid = np.arange(F) < n_fp[..., None]
            rr = ENTITY_RANGE_M * np.sqrt(rng.random((B, N, F)))
            th = rng.uniform(-np.pi, np.pi, (B, N, F))
            fp_rel = np.stack([rr * np.cos(th), rr * np.sin(th)], -1)
            fp_typ = np.where(rng.random((B, N, F)) < p.fp_submerged_frac, int(TokenType.OBSTACLE_SUBMERGED), int(TokenType.OBSTACLE_SURFACE))
            rel_rep = np.concatenate([rel_rep, fp_rel], 2)
            in_range = np.concatenate([in_range, rr <= ENTITY_RANGE_M], 2)
            relv_rep = np.concatenate([relv_rep, np.broadcast_to(-own_v[:, :, None], (B, N, F, 2))], 2)
            rad_rep = np.concatenate([rad_rep, rng.uniform(*p.fp_radius_m, (B, N, F))], 2)
            typ = np.concatenate([typ, fp_typ.astype(typ.dtype)], 2)
            conf = np.concatenate([conf, np.full((B, N, F), p.fp_confidence)], 2)
            on = np.concatenate([on, fp_valid], 2)

        kin, mask, types = self._entities(rel_rep, relv_rep, rad_rep, typ, conf, on & in_range, own_v)

        # Coverage belief: own estimate and the teammates reported within radar range (all of them, not only the 5 tokens).
        mate = on & (typ == int(TokenType.TEAMMATE))
        mate &= _norm(rel_rep) <= c.radar_range
        marks = np.concatenate([own[:, :, None], rel_rep + own[:, :, None]], 2)
        self.belief.mark(marks, np.concatenate([np.ones((B, N, 1), bool), mate], 2))
        crop = self.belief.crops(own)
        global_view = self.belief.global_views(own)

        flags = np.zeros((B, N), np.uint16)
        for bit, rate in enumerate(p.flag_rates):
            if rate > 0:
                flags |= ((rng.random((B, N)) < rate) << bit).astype(np.uint16)
        self.seq += 1
        nav32 = nav.astype(np.float32)
        return {
            "features": self._features(nav32, flags), "kinematics": kin, "mask": mask, "types": types,
            "nav": nav32, "crop": crop, "flags": flags, "global": global_view,
        }

    def _markov(self, p_BNK: np.ndarray, stay_BNK: np.ndarray) -> np.ndarray:
        """This step's reports, a two-state chain whose marginal is the bin's rate p at every step, however p changes.

        Reported again with P(s'), recovered from a miss with P(q') = (p − p_prev·s')/(1 − p_prev): s' is the condition's
        measured stay, moved into [(p − 1 + p_prev)/p_prev, p/p_prev] where q' would leave [0, 1]; the first step draws p."""
        p = np.clip(p_BNK, 0.0, 1.0)
        u = self.rng.random(p.shape)
        if self.fresh:
            on = u < p
        else:
            pp = self.p_BNK
            safe = np.maximum(pp, 1e-12)
            stay = np.clip(stay_BNK, np.clip((p - 1.0 + pp) / safe, 0.0, 1.0), np.clip(p / safe, 0.0, 1.0))
            q = np.where(pp < 1.0, (p - pp * stay) / np.maximum(1.0 - pp, 1e-12), p)
            on = np.where(self.on_BNK, u < stay, u < np.clip(q, 0.0, 1.0))
        self.on_BNK, self.p_BNK, self.fresh = on, p, False
        return on

    def _entities(self, rel, relv, rad, typ, conf, on, own_v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`build_entities` for every vessel at once: teammates by (reported) distance (≤ 5), then obstacles (≤ 10); `on` already in range."""
        B, N = on.shape[:2]
        d = _norm(rel)
        near = on
        groups = []
        for want, cap in ((typ == int(TokenType.TEAMMATE), MAX_TEAMMATES), (np.isin(typ, (int(TokenType.OBSTACLE_SURFACE), int(TokenType.OBSTACLE_SUBMERGED))), MAX_OBSTACLES)):
            key = np.where(near & want, d, np.inf)
            order = np.argsort(key, axis=2, kind="stable")[..., :cap]
            groups.append((order, np.isfinite(np.take_along_axis(key, order, 2))))
        (mo, mv), (oo, ov) = groups
        idx = np.concatenate([mo, oo], 2)  # (B, N, 15)
        valid = np.concatenate([mv, ov], 2)
        # rows: the valid teammates first, then the valid obstacles, contiguous after Self
        rank = np.cumsum(valid, axis=2) - 1
        row = np.where(valid, rank + 1, N_TOKENS)  # invalid ones go to a dump row
        cols = np.stack(
            [np.take_along_axis(rel[..., 0], idx, 2), np.take_along_axis(rel[..., 1], idx, 2),
             np.take_along_axis(relv[..., 0], idx, 2), np.take_along_axis(relv[..., 1], idx, 2),
             np.take_along_axis(rad, idx, 2), np.take_along_axis(typ, idx, 2).astype(np.float64), np.take_along_axis(conf, idx, 2)],
            -1,
        ).astype(np.float32)
        kin = np.zeros((B, N, N_TOKENS + 1, N_KIN), np.float32)
        bi = np.arange(B)[:, None, None], np.arange(N)[None, :, None]
        kin[bi[0], bi[1], row] = cols
        kin = kin[:, :, :N_TOKENS]
        kin[:, :, 0, 2:4] = own_v.astype(np.float32)
        kin[:, :, 0, 4] = self.cfg.usv_radius
        kin[:, :, 0, 5] = int(TokenType.SELF)
        kin[:, :, 0, 6] = 1.0
        n_valid = valid.sum(2)
        mask = np.arange(N_TOKENS) <= n_valid[..., None]
        types = np.where(mask, kin[..., 5].astype(np.uint8), np.uint8(TokenType.PAD)).astype(np.uint8)
        return kin, mask, types

    def _features(self, nav_BN7: np.ndarray, flags_BN: np.ndarray) -> np.ndarray:
        """Self features: zeros for vision and sonar (nothing rendered), the frozen state encoder on the nav estimate."""
        B, N = self.B, self.N
        out = np.zeros((B, N, self.feature_width), np.float32)
        if self.encoders is None:
            return out
        import torch

        c = self.cfg
        sv = state_vectors(nav_BN7.reshape(B * N, 7), c.map_w, c.map_h, flags_BN.reshape(-1), c.max_speed)
        with torch.inference_mode():
            st = self.encoders.model.state(torch.from_numpy(sv)).numpy()
        lo = self.feature_dims["vision"] + self.feature_dims["sonar"]
        out[..., lo:] = st.reshape(B, N, -1)
        return out

    def frames(self, cols: dict[str, np.ndarray], b: int, stamp_s: float) -> list[EntityFrame]:
        """World b's vessels' `EntityFrame`s from one `step`'s columns (tests, evaluation)."""
        return [
            EntityFrame(
                usv=i, seq=self.seq - 1, stamp_s=float(stamp_s), feature_spec=self.feature_spec_id, flags=int(cols["flags"][b, i]),
                features=cols["features"][b, i], kinematics=cols["kinematics"][b, i], mask=cols["mask"][b, i], types=cols["types"][b, i],
                nav=cols["nav"][b, i], coverage_crop=cols["crop"][b, i], stream_stamps_s=np.full(4, float(stamp_s)),
                coverage_global=cols["global"][b, i],
            )
            for i in range(self.N)
        ]


# ============================================================================== calibration on the real pipeline
@dataclass
class CalibrationSettings:
    """How `calibrate` drives the real pipeline."""

    episodes: int = 4
    """Episodes (one world each, seeds `seed0`, `seed0 + 1`, ...)."""
    steps: int = 120
    """Decision steps per episode: long enough for the fleet to spread out and meet obstacles."""
    policy: str = "mixed"
    """Who steers the recorded episodes: `wander` (random legs), `frontier` (the deployed frontier planner, the fast
    lane's demonstrator) or `mixed` (even worlds frontier, odd ones wander). What perception reports depends on how the
    vessel drives: within 15 m, the real pipeline under the frontier reported isolated submerged hazards in 99.6 % of
    frames and crowded ones in 95.9 %, under wander 87 % and 52 % (seeds 1000-1003 / 5000-5005); a lane calibrated on
    wander alone was blind where the planner drives."""
    seed0: int = 5_000
    """First sim seed: away from training round seeds (>= 2**20) and held-out evaluation seeds (1000...)."""
    keep_action_p: float = 0.9
    """The wander policy keeps a vessel's heading with this probability per step (a leg of ~10 steps = 50 m)."""
    gate_m: float = 4.0
    """Match gate between a token and a true object (as `evaluate.score_frame`)."""
    lane_repeats: int = 16
    """Error-model runs (noise seeds) along the recorded trajectory when comparing: its reports come in runs, so one is noisy."""
    min_bin_count: int = 20
    """A table bin with fewer true objects takes its range bin's rate over all bearings (then the kind's)."""


MAX_CORR = 0.995
"""Report correlation at most this: at 1 a report, once dropped, would never come back."""


def fit_report_corr(rate: float, stay: float) -> float:
    """The latent correlation ρ at which P(reported at t+1 | reported at t) = `stay` for an object reported at `rate`."""
    from scipy.special import ndtri
    from scipy.stats import multivariate_normal

    if not 0 < rate < 1:
        return 0.0
    z = ndtri(rate)

    def stay_at(rho: float) -> float:
        return float(multivariate_normal([0, 0], [[1, rho], [rho, 1]]).cdf([z, z]) / rate)

    lo, hi = 0.0, MAX_CORR
    if stay <= stay_at(lo):
        return lo
    if stay >= stay_at(hi):
        return hi
    for _ in range(30):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if stay_at(mid) < stay else (lo, mid)
    return (lo + hi) / 2


def wander_actions(rng: np.random.Generator, prev_BN: np.ndarray | None, shape: tuple[int, int], keep_p: float) -> np.ndarray:
    """The calibration's baseline policy: each vessel holds a random heading (actions 1-8) and changes it with p = 1 - keep_p.

    Perception sits below the planners (docs/architecture.md §10), so the calibration brings its own behaviour."""
    fresh = rng.integers(1, 9, shape)
    if prev_BN is None:
        return fresh
    return np.where(rng.random(shape) < keep_p, prev_BN, fresh)


@dataclass
class Recording:
    """One real-pipeline rollout: per step, the world arrays the error model reads, the truth and the real frames of every world."""

    scenario: str
    seeds: list[int]
    worlds: list[dict[str, np.ndarray]] = field(default_factory=list)
    truths: list[list] = field(default_factory=list)
    frames: list[list[list[EntityFrame]]] = field(default_factory=list)
    """frames[t][b][i]: vessel i of world b at step t, as the real pipeline built it (everything but the encoders)."""
    wall_s: float = 0.0
    dt: float = 2.0
    """Sim seconds between recorded steps (the scenario's decision step)."""


WORLD_FIELDS = ("pos_BN2", "vel_BN2", "heading_BN", "obs_pos_BM2", "obs_vel_BM2", "obs_r_BM", "obs_sub_BM", "energy_used_BN")
"""What `ErrorPerception.step` reads of `sim.w`."""


Steer = Callable[[Any], Callable[[list[EntityFrame]], np.ndarray]]
"""A factory: scenario config -> an actor (one world's N entity frames -> N actions), e.g. the deployed frontier planner
(`services.mixer_trainer.calibrate_lane.frontier_steer`: planners live on a floor above perception)."""


def record_real(scenario_cfg, settings: CalibrationSettings | None = None, perception_settings=None, steer: Steer | None = None) -> Recording:
    """Run the real pipeline (`BatchedSim(sensors=True)` + `BatchedPerception`, all episodes as one batch) under the wander policy.

    Detection statistics do not depend on the encoders: each vessel's `prepare` (sync, filters, sonar chain,
    tracker, hazard map, entities, coverage belief) is everything before them, so the encoders are not run."""
    from services.perception.encoders import random_bundle
    from services.perception.pipeline import BatchedPerception
    from services.sim.core import BatchedSim

    settings = settings or CalibrationSettings()
    B, N = settings.episodes, scenario_cfg.n_usv
    seeds = [settings.seed0 + k for k in range(B)]
    sims = [BatchedSim(scenario_cfg, batch=1, seed=s, sensors=True) for s in seeds]  # one seed per episode, as `./fleet eval` runs
    perception = BatchedPerception(N, B, scenario_cfg, random_bundle(0), perception_settings)
    rec = Recording(scenario_cfg.name, seeds, dt=float(scenario_cfg.dt))
    rng = np.random.default_rng(settings.seed0)
    actions = None
    if settings.policy not in ("wander", "frontier", "mixed"):
        raise ValueError(f"calibration policy must be wander, frontier or mixed, got {settings.policy!r}")
    steered = [settings.policy == "frontier" or (settings.policy == "mixed" and b % 2 == 0) for b in range(B)]
    if any(steered) and steer is None:
        raise ValueError(
            f"calibration policy {settings.policy!r} needs a planner to steer with: run `python -m services.mixer_trainer.calibrate_lane`"
            " (or --policy wander)"
        )
    planners = {b: steer(scenario_cfg) for b in range(B) if steered[b]}
    for sim, s in zip(sims, seeds):
        sim.reset(seed=s)
    t0 = time.perf_counter()
    for _ in range(settings.steps):
        msgs = [m for sim in sims for m in sim.sensor_messages_batch(0)]
        prep = [p.prepare(float(sims[0].time_s), m) for p, m in zip(perception.pipes, msgs)]
        frames = [p.finish(q, np.zeros(0, np.float32)) for p, q in zip(perception.pipes, prep)]
        rec.frames.append([frames[b * N : (b + 1) * N] for b in range(B)])
        rec.truths.append([sim.truth(0) for sim in sims])
        rec.worlds.append({k: np.concatenate([getattr(sim.w, k) for sim in sims]).copy() for k in WORLD_FIELDS})
        actions = wander_actions(rng, actions, (B, N), settings.keep_action_p)
        for b, act in planners.items():
            actions[b] = np.asarray(act(rec.frames[-1][b]), np.int64).reshape(N)
        for b, sim in enumerate(sims):
            sim.step(actions[b : b + 1].astype(np.int64))
    rec.wall_s = time.perf_counter() - t0
    return rec


class _Replayed:
    """A recorded step in `BatchedSim`'s shape, for `ErrorPerception.step` (it reads only `w`)."""

    def __init__(self, world: dict[str, np.ndarray]) -> None:
        self.w = type("W", (), world)


def lane_frames(rec: Recording, scenario_cfg, params: ErrorModelConfig, noise_seed: int = 0) -> list[list[list[EntityFrame]]]:
    """The error model's frames along the same trajectory as the recording (same seeds, same states)."""
    ep = ErrorPerception(scenario_cfg, len(rec.seeds), params, encoders=None, seed=noise_seed)
    out = []
    for t, world in enumerate(rec.worlds):
        cols = ep.step(_Replayed(world))
        out.append([ep.frames(cols, b, rec.truths[t][b].stamp_s) for b in range(len(rec.seeds))])
    return out


def score(runs: list[list[list[list[EntityFrame]]]], truths: list[list]) -> dict:
    """`evaluate.score_frame` pooled over every frame of one or more runs along the recording's trajectory
    (`runs[r][t][b][i]`): recall by type, position RMSE, false positives per frame."""
    from services.perception.evaluate import DetectionScore, score_frame

    total, n = DetectionScore(), 0
    for frames in runs:
        for ft, tt in zip(frames, truths):
            for fb, truth in zip(ft, tt):
                for f in fb:
                    total.add(score_frame(f, truth))
                    n += 1
    s = total.summary()
    s["fp_per_frame"] = total.fp / max(n, 1)
    s["frames"] = n
    return s


def _bearing(rel_K2: np.ndarray, heading: float) -> np.ndarray:
    return np.abs((np.arctan2(rel_K2[:, 1], rel_K2[:, 0]) - heading + np.pi) % (2 * np.pi) - np.pi)


def _match(pred_P2: np.ndarray, true_T2: np.ndarray, gate: float) -> dict[int, int]:
    """Truth index → token index, Hungarian within the gate (the rule of `evaluate.score_frame`)."""
    from scipy.optimize import linear_sum_assignment

    if len(pred_P2) == 0 or len(true_T2) == 0:
        return {}
    cost = np.linalg.norm(pred_P2[:, None] - true_T2[None], axis=2)
    r, c = linear_sum_assignment(np.where(cost > gate, 1e6, cost))
    return {int(ci): int(ri) for ri, ci in zip(r, c) if cost[ri, ci] <= gate}


def fit(rec: Recording, settings: CalibrationSettings | None = None, base: ErrorModelConfig | None = None) -> ErrorModelConfig:
    """Measure every parameter of the error model on a recording of the real pipeline."""
    settings = settings or CalibrationSettings()
    p = copy.deepcopy(base or ErrorModelConfig())
    rb, bb = np.asarray(p.range_bins_m), np.radians(np.asarray(p.bearing_bins_deg))
    nr, nbb = len(rb) - 1, len(bb) - 1
    hits = np.zeros((len(CONDITIONS), 3, nr, nbb))  # [condition][kind][range bin][bearing bin]
    tot = np.zeros((len(CONDITIONS), 3, nr, nbb))
    step_s = float(rec.dt)
    prev_d: dict[tuple, float] = {}
    stay, stay_n = np.zeros(3), np.zeros(3)
    stay_c, stay_cn = np.zeros((len(CONDITIONS), 3)), np.zeros((len(CONDITIONS), 3))
    radial, resid, vel_e, rad_e, confused, conf = ([[] for _ in KINDS] for _ in range(6))
    fp, fp_sub, fp_rad, n_frames = 0, 0, [], 0
    nav_e, hd_e, navv_e, flags = [], [], [], []
    prev: dict[tuple, bool] = {}
    sighted: set[tuple] = set()
    """(world, vessel, submerged object) once held by the sonar fan: only these may be reported outside it (the model's rule)."""
    unsighted_out = np.zeros(2)  # [reported, total] submerged objects outside the fan never sighted: the rule says 0
    half_fan = np.radians(p.sonar_fov_deg) / 2
    obstacle_types = (int(TokenType.OBSTACLE_SURFACE), int(TokenType.OBSTACLE_SUBMERGED))
    for ft, tt in zip(rec.frames, rec.truths):
        cur: dict[tuple, bool] = {}
        cur_d: dict[tuple, float] = {}
        for b, (fb, truth) in enumerate(zip(ft, tt)):
            usv, obs = truth.usv.astype(float), truth.obstacles.astype(float)
            for i, f in enumerate(fb):
                n_frames += 1
                own, own_v, hd = usv[i, :2], usv[i, 4:6], float(usv[i, 2])
                nav = f.nav.astype(float)
                nav_e.append(nav[:2] - own)
                hd_e.append((nav[2] - hd + np.pi) % (2 * np.pi) - np.pi)
                navv_e.append(nav[4:6] - own_v)
                flags.append(int(f.flags))
                kin, m = f.kinematics.astype(float), f.mask
                nav_v = nav[4:6] if np.isfinite(nav[4:6]).all() else own_v
                mates = np.array([j for j in range(len(usv)) if j != i])
                groups = []
                rel_m = usv[mates, :2] - own
                dm = np.linalg.norm(rel_m, axis=1)
                near_m = np.flatnonzero(dm <= ENTITY_RANGE_M)
                near_m = near_m[np.argsort(dm[near_m], kind="stable")][:MAX_TEAMMATES]
                tok_m = np.flatnonzero(m & (f.types == int(TokenType.TEAMMATE)))
                groups.append((np.zeros(len(near_m), int), rel_m[near_m], usv[mates[near_m]][:, 4:6], np.full(len(near_m), 2.0), mates[near_m], tok_m))
                crowd_of = {int(m_): False for m_ in mates}
                rel_o = obs[:, :2] - own
                do = np.linalg.norm(rel_o, axis=1)
                crowd = np.concatenate([np.zeros(len(usv), bool), crowded_obstacles(obs[None, :, :2], obs[None, :, 2], p.crowd_gap_m)[0]])
                # every object's distance, in range or not: one entering the range is closing, as the lane sees it
                cur_d.update({(b, i, int(j)): float(dj) for j, dj in zip(mates, dm)})
                cur_d.update({(b, i, 1000 + j): float(dj) for j, dj in enumerate(do)})
                held = (obs[:, 5] > 0.5) & (_bearing(rel_o, hd) < half_fan) & (do <= p.sonar_range_m)
                sighted.update((b, i, 1000 + int(j)) for j in np.flatnonzero(held))
                near_o = np.flatnonzero(do <= ENTITY_RANGE_M)
                near_o = near_o[np.argsort(do[near_o], kind="stable")][:MAX_OBSTACLES]
                tok_o = np.flatnonzero(m & np.isin(f.types, obstacle_types))
                groups.append((np.where(obs[near_o, 5] > 0.5, 2, 1), rel_o[near_o], obs[near_o, 3:5], obs[near_o, 2], 1000 + near_o, tok_o))
                for g, (kinds, rel, v, r, ids, toks) in enumerate(groups):
                    match = _match(kin[toks, :2], rel, settings.gate_m)
                    d = np.linalg.norm(rel, axis=1)
                    ri = np.clip(np.searchsorted(rb, d, side="right") - 1, 0, nr - 1)
                    brg = _bearing(rel, hd)
                    bi = np.clip(np.searchsorted(bb, brg, side="right") - 1, 0, nbb - 1)
                    for k in range(len(rel)):
                        kd, got = int(kinds[k]), k in match
                        key = (b, i, int(ids[k]))
                        cur[key] = got
                        cl = int(prev_d.get(key, np.inf) - d[k] > p.closing_m_s * step_s)
                        cl += 2 * int(crowd_of.get(int(ids[k]), False) if ids[k] < 1000 else crowd[len(usv) + int(ids[k]) - 1000])
                        in_fan = brg[k] < half_fan and d[k] <= p.sonar_range_m
                        if kd == 2 and p.submerged_needs_sighting and not in_fan and key not in sighted:
                            unsighted_out += (got, 1)
                        else:
                            tot[cl, kd, ri[k], bi[k]] += 1
                            hits[cl, kd, ri[k], bi[k]] += got
                        if prev.get(key):
                            stay[kd] += got
                            stay_n[kd] += 1
                            stay_c[cl, kd] += got
                            stay_cn[cl, kd] += 1
                        if got:
                            row = kin[toks[match[k]]]
                            e = row[:2] - rel[k]
                            u = rel[k] / max(d[k], 1e-9)
                            radial[kd].append(float(e @ u))
                            resid[kd].append(e)
                            vel_e[kd].append(row[2:4] - (v[k] - nav_v))
                            rad_e[kd].append(float(row[4] - r[k]))
                            confused[kd].append(int(round(row[5])) != KIND_TYPE[KINDS[kd]])
                            conf[kd].append(float(row[6]))
                    if g == 1:  # unmatched obstacle tokens not on any obstacle within range + gate: false positives
                        rest = [toks[q] for q in range(len(toks)) if q not in set(match.values())]
                        far = np.flatnonzero(do <= ENTITY_RANGE_M + settings.gate_m)
                        far = np.setdiff1d(far, near_o[list(match)] if match else [])
                        on_far = _match(kin[rest, :2], rel_o[far], settings.gate_m) if rest else {}
                        real_fp = [q for q in range(len(rest)) if q not in set(on_far.values())]
                        fp += len(real_fp)
                        for q in real_fp:
                            fp_sub += int(round(kin[rest[q], 5])) == int(TokenType.OBSTACLE_SUBMERGED)
                            fp_rad.append(float(kin[rest[q], 4]))
        prev, prev_d = cur, cur_d

    # Report-rate table, with thin bins falling back to their range bin's rate over all bearings, then to the kind's.
    # Closing objects' bins fall back to the same bin of the rest when thin (then to the range bin of their own).
    def rate_table(h: np.ndarray, t: np.ndarray, prior: list[list[float]], fallback: np.ndarray | None) -> list[list[float]]:
        if t.sum() < settings.min_bin_count:  # too few of this kind seen: keep the prior table
            return prior
        overall = h.sum() / t.sum()
        if fallback is not None:  # the parent's bins, scaled to this condition's own level on its own samples
            expected = float((t * fallback).sum() / t.sum())
            fallback = np.clip(fallback * (overall / expected if expected > 0 else 1.0), 0.0, 1.0)
        rows = []
        for r in range(nr):
            row_rate = h[r].sum() / t[r].sum() if t[r].sum() >= settings.min_bin_count else overall
            rows.append([
                float(h[r, j] / t[r, j]) if t[r, j] >= settings.min_bin_count else float(fallback[r, j] if fallback is not None else row_rate)
                for j in range(nbb)
            ])
        return rows

    both_h, both_t = hits.sum(0), tot.sum(0)
    p.p_report = {k: rate_table(hits[0, kd], tot[0, kd], p.p_report[k], None) for kd, k in enumerate(KINDS)}
    # thin bins of a condition fall back to the same bin of its parent: crowded_closing -> crowded -> plain, closing -> plain
    parent = {"closing": None, "crowded": None, "crowded_closing": "crowded"}
    p.p_report_when = {}
    for c, cond in enumerate(CONDITIONS):
        if c == 0:
            continue
        up = p.p_report_when[parent[cond]] if parent[cond] else p.p_report
        p.p_report_when[cond] = {k: rate_table(hits[c, kd], tot[c, kd], up[k], np.asarray(up[k], float)) for kd, k in enumerate(KINDS)}
    for kd, k in enumerate(KINDS):
        if stay_n[kd] >= settings.min_bin_count and both_t[kd].sum() >= settings.min_bin_count:
            p.stay_reported[k] = float(stay[kd] / stay_n[kd])
            p.stay_when = {
                cond: {k2: float(stay_c[c, kd2] / stay_cn[c, kd2]) for kd2, k2 in enumerate(KINDS) if stay_cn[c, kd2] >= settings.min_bin_count}
                for c, cond in enumerate(CONDITIONS)
            }
            p.report_corr[k] = fit_report_corr(both_h[kd].sum() / both_t[kd].sum(), p.stay_reported[k])
    for kd, k in enumerate(KINDS):
        if not radial[kd]:
            continue
        bias = float(np.mean(radial[kd]))
        e = np.asarray(resid[kd])
        p.range_bias_m[k] = bias
        # E|e - bias·u|² = E|e|² - bias²: what is left after the radial bias, split over two axes
        p.pos_std_m[k] = float(np.sqrt(max(np.mean(np.sum(e**2, axis=1)) - bias**2, 0.0) / 2))
        p.vel_std_ms[k] = float(np.sqrt(np.mean(np.sum(np.asarray(vel_e[kd]) ** 2, axis=1)) / 2))
        p.radius_bias_m[k] = float(np.mean(rad_e[kd]))
        p.radius_std_m[k] = float(np.std(rad_e[kd]))
        p.p_confused[k] = float(np.mean(confused[kd]))
        p.confidence[k] = float(np.mean(conf[kd]))
    p.source["unsighted_outside_fan"] = {"reported": int(unsighted_out[0]), "of": int(unsighted_out[1])}
    p.fp_per_frame = fp / max(n_frames, 1)
    p.fp_submerged_frac = fp_sub / fp if fp else p.fp_submerged_frac
    if len(fp_rad) >= 5:
        p.fp_radius_m = (float(np.percentile(fp_rad, 10)), float(np.percentile(fp_rad, 90)))
    ne = np.asarray(nav_e, float).reshape(len(rec.frames), -1, 2)  # (T, vessels, 2)
    ok = np.isfinite(ne).all(-1)
    p.nav_pos_std_m = float(np.sqrt(np.mean(ne[ok] ** 2)))
    both = ok[1:] & ok[:-1]
    if both.any():
        x0, x1 = ne[:-1][both].ravel(), ne[1:][both].ravel()
        p.nav_pos_corr = float(np.clip(np.sum(x0 * x1) / max(np.sum(x0 * x0), 1e-12), 0.0, 0.999))
    hd_a, nv = np.asarray(hd_e, float), np.asarray(navv_e, float)
    p.nav_heading_std_rad = float(np.sqrt(np.nanmean(hd_a**2)))
    p.nav_vel_std_ms = float(np.sqrt(np.nanmean(nv**2)))
    fl = np.asarray(flags, np.int64)
    p.flag_rates = [float(((fl >> k) & 1).mean()) for k in range(N_FLAG_BITS)]
    p.validate()
    return p


def calibrate(scenario: str, settings: CalibrationSettings, perception_settings=None, steer: Steer | None = None) -> tuple[ErrorModelConfig, dict]:
    """Record the real pipeline, fit the model, and score both on the same trajectory; (model, report)."""
    from services.sim.config import make_config

    cfg = make_config(scenario)
    rec = record_real(cfg, settings, perception_settings, steer)
    model = fit(rec, settings, ErrorModelConfig().for_scenario(cfg))
    real = score([rec.frames], rec.truths)
    lane = score([lane_frames(rec, cfg, model, noise_seed=k) for k in range(settings.lane_repeats)], rec.truths)
    model.source = {
        **model.source,
        "scenario": scenario, "seeds": rec.seeds, "steps": settings.steps, "frames": real["frames"],
        "calibrated_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "real_pipeline_wall_s": round(rec.wall_s, 1),
        "perception_settings": dataclasses.asdict(perception_settings) if perception_settings is not None else "PerceptionConfig defaults",
        "policy": f"{settings.policy} (wander: keep heading p={settings.keep_action_p}; frontier: deployed)",
    }
    return model, {"real": real, "lane": lane}


def comparison_table(report: dict) -> str:
    rows = [("recall, surface", ("surface", "recall")), ("recall, submerged", ("submerged", "recall")), ("recall, teammates", ("teammate_recall",)),
            ("position RMSE m", ("pos_rmse_m",)), ("velocity RMSE m/s", ("vel_rmse_ms",)), ("precision", ("precision",)),
            ("false positives / frame", ("fp_per_frame",)), ("type accuracy", ("type_accuracy",))]

    def get(d, path):
        for k in path:
            d = d[k]
        return d

    lines = [f"{'statistic':<26}{'real pipeline':>15}{'error model':>13}"]
    lines += [f"{name:<26}{get(report['real'], path):>15.3f}{get(report['lane'], path):>13.3f}" for name, path in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None, steer: Steer | None = None, prog: str = "python -m services.perception.error_model") -> int:
    """The calibration command; `steer` drives the frontier / mixed policies (`services.mixer_trainer.calibrate_lane`)."""
    ap = argparse.ArgumentParser(prog=prog, description="The fast lane's perception-error model (docs/training.md).")
    sub = ap.add_subparsers(dest="command", required=True)
    c = sub.add_parser("calibrate", help="measure the model on the real pipeline and write its JSON")
    c.add_argument("--scenario", default="complex")
    c.add_argument("--episodes", type=int, default=CalibrationSettings.episodes)
    c.add_argument("--steps", type=int, default=CalibrationSettings.steps)
    c.add_argument("--seed", type=int, default=CalibrationSettings.seed0, help="first sim seed")
    c.add_argument("--policy", default=CalibrationSettings.policy if steer is not None else "wander", choices=("wander", "frontier", "mixed"),
                   help="who steers the recorded episodes (frontier, mixed: through services.mixer_trainer.calibrate_lane)")  # fmt: skip
    c.add_argument("--out", default=None, help="default: models/perception_error/<scenario>.json")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.steps < 2:
        ap.error("need --episodes >= 1 and --steps >= 2")
    settings = CalibrationSettings(episodes=args.episodes, steps=args.steps, seed0=args.seed, policy=args.policy)
    t0 = time.process_time()
    try:
        model, report = calibrate(args.scenario, settings, steer=steer)
    except ValueError as exc:
        ap.error(str(exc))
    out = Path(args.out) if args.out else DEFAULT_MODEL_DIR / f"{args.scenario}.json"
    model.source["comparison"] = {"real": {k: v for k, v in report["real"].items()}, "lane": {k: v for k, v in report["lane"].items()}}
    model.save(out)
    print(comparison_table(report))
    print(f"{report['real']['frames']} frames, {time.process_time() - t0:.0f} CPU-s; wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
