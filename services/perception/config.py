"""Perception settings: every number that matters, with its reason (STYLE: config dataclasses)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from protocol.coverage import CELL_M, SWATH_RADIUS_M

DEFAULT_BUNDLE = Path(__file__).resolve().parents[2] / "models" / "encoders" / "encoders.safetensors"
"""The shipped encoder bundle (committed; `./fleet perception pretrain` rewrites it)."""


@dataclass(frozen=True)
class SyncConfig:
    """Per-stream buffering and nearest-sample selection (docs/architecture.md §2, the paper's "Sync")."""

    period_s: float = 2.0
    """Decision period: one sim step (2 s default)."""
    window_frac: float = 0.25
    """A sample counts for a decision when within ±window_frac·period of it (paper: ±50 ms of 100 ms)."""
    buffer_periods: float = 2.0
    """Each stream keeps samples no older than this many periods (paper: 200 ms of a 100 ms cycle)."""
    carry_cycles: int = 1
    """A stream with no fresh sample reuses its last valid one for this many decisions, marked stale."""


@dataclass(frozen=True)
class CameraConfig:
    """Camera preprocessing and the classical ROI detector."""

    smooth_frames: int = 3
    """Temporal smoothing: mean of the last N frames (2–3 in the paper)."""
    clahe_clip: float = 2.0
    """CLAHE clip limit: enough to recover contrast lost to turbidity without blowing up noise."""
    clahe_tiles: int = 4
    """CLAHE tile grid (tiles × tiles) on a 64×64 frame: 16-pixel tiles."""
    fov_rad: float = 1.5707963267948966
    """Horizontal field of view (90°)."""
    horizon_band: tuple[float, float] = (0.25, 0.85)
    """Rows (fraction of height) searched for objects: below the sky, above the near-bow sea."""
    min_area_px: int = 4
    """Blobs smaller than this are noise."""
    diff_thresh: float = 28.0
    """Min |pixel − local sea level| (grey levels) for a pixel to belong to an object."""


@dataclass(frozen=True)
class SonarConfig:
    """Sonar point-cloud filter chain (docs/architecture.md §5)."""

    sor_neighbors: int = 8
    """Statistical outlier removal: neighbours per point."""
    sor_std_ratio: float = 2.0
    """SOR: drop points whose mean neighbour distance exceeds mean + ratio·std."""
    dbscan_eps_m: float = 1.5
    """DBSCAN neighbourhood radius: a few times the spacing of echoes along an 8 m obstacle's arc."""
    dbscan_min_points: int = 6
    """DBSCAN core-point density (neighbours within eps, itself included)."""
    min_cluster_points: int = 30
    """Clusters with fewer points are dropped as clutter (a target echoes ~96, a fish school 30 loose ones)."""
    voxel_m: float = 0.5
    """Voxel size of the down-sampling before the fixed-count rule."""
    n_points: int = 1024
    """Fixed point count handed to the PointNet."""
    backend: str = "numpy"
    """`numpy` (SciPy cKDTree) or `open3d`: the same clouds (numpy follows Open3D's definitions); numpy spares a vessel ~190 MB of Open3D."""
    use_sor: bool = True
    use_dbscan: bool = True
    use_depth_split: bool = True
    """Split each cluster into echoes above and below `deep_z_m`: a shallow part is a hull or
    floating object, a deep part a submerged hazard (False, ablation: one contact, no layer)."""
    deep_z_m: float = -1.6
    """Echo depth (z, m, up positive) below which nothing floating reaches: hulls and debris
    draw ≤ 1.5 m (0.1 m margin), a submerged hazard's top lies deeper."""
    use_arc_fit: bool = True
    """Geometric circle fit per cluster (`sonar.fit_arc`); False (ablation): the algebraic fit with its fallback."""
    fit_radius_m: tuple[float, float] = (0.5, 12.0)
    """Radius bounds of the circle fit: a hull is 2 m, obstacles 3–8 m; beyond 12 m an arc is a wall."""
    fit_radius_prior_m: float = 5.5
    """Weak prior radius that keeps a short, flat arc's fit plausible: the middle of the 3–8 m obstacles."""
    fit_radius_prior_std_m: float = 3.0
    """Spread of that prior: wide, so ~50 echoes on a 60° arc outweigh it."""
    fit_noise_m: float = 0.3
    """Echo noise the prior is weighed against: the sonar's range noise."""
    fit_iterations: int = 12
    """Levenberg–Marquardt iterations at most (it converges in 3–6 on a clean arc)."""
    fit_tolerance_m: float = 0.01
    """The fit stops once a step moves the circle by less than this: a tenth of the echo noise."""


@dataclass(frozen=True)
class TrackerConfig:
    """Contact association and constant-velocity Kalman filter."""

    gate_m: float = 5.0
    """Max distance between a track's prediction and a contact for them to associate."""
    accel_std: float = 0.2
    """Process noise: white acceleration (m/s²); drifting debris and 3 m/s vessels turn gently."""
    radar_std_m: float = 1.0
    sonar_std_m: float = 1.5
    camera_bearing_only: bool = True
    """Camera detections only confirm tracks (bearing, no range), they never create one."""
    confirm_hits: int = 2
    """Hits before a track is reported (a single ghost does not become an entity)."""
    confirm_hits_sonar: int = 2
    """Hits before a sonar-only track is reported: ghost clusters are dense but rarely in one place twice."""
    coast_min_hits: int = 3
    """Hits before a track is still reported while coasting out of view."""
    obstacle_max_speed: float = 1.2
    """Speed cap of non-vessel tracks (m/s): debris drifts ≤ 0.5 m/s plus current ≤ 0.8 m/s."""
    coast_max_s: float = 12.0
    """How long a coasting track is still reported after its last hit: unseen debris drifts up to 0.5 m/s."""
    coast_max_speed: float = 0.8
    """Only tracks slower than this (m/s) are still reported while coasting out of view (drifting debris)."""
    merge_frac: float = 1.0
    """Two tracks closer than this fraction of the larger one's radius are merged (one object)."""
    max_misses: int = 3
    """Decisions without a hit before a track is dropped (sonar comes every second step)."""
    teammate_size_m: tuple[float, float] = (1.5, 2.5)
    """Radar radius band of a teammate: hulls are of known size (usv_radius ± 0.5 m, see `from_scenario`);
    obstacles are 3–8 m, so the band never admits one."""
    teammate_min_speed: float = 1.2
    """A hull-sized track faster than this (m/s) is a vessel: debris drifts at most 0.5 m/s plus current."""
    unobserved_miss: float = 0.15
    """Miss counted per decision while a track is out of every sensor's view: kept ~25 decisions."""
    obstacle_accel_std: float = 0.03
    """Process noise of non-vessel tracks (m/s²): debris velocity random-walks by ~0.05 m/s per step."""
    obstacle_init_vel_std: float = 0.5
    """Initial velocity uncertainty of a sonar-born track (m/s): sonar sees debris, which drifts ≤ 0.5 m/s."""
    init_vel_std: float = 1.5
    """Initial velocity uncertainty of a new track (m/s)."""
    drift_init_vel_std: float = 0.3
    """Initial velocity uncertainty of a floating object's track started at the own current
    estimate (m/s): its own walk ≤ 0.15 m/s, the current varies by ~0.25 m/s across the vortex."""
    moored_init_vel_std: float = 0.1
    """Initial velocity uncertainty of a deep (submerged) track (m/s): moored, or creeping ≤ 0.05 m/s."""
    use_current: bool = True
    """Estimate the current from nav (`tracking.CurrentEstimator`) and start floating tracks with it."""
    current_memory: float = 0.95
    """Forgetting factor of the current estimate per decision: ~20 decisions, ~100 m of track (the
    vortex changes the current by ~0.25 m/s over 60 m); median error 0.06 m/s on the complex harbour."""
    current_min_information: float = 2.0
    """Least eigenvalue of its information matrix (≈ decisions on each of two headings) before it is used."""


@dataclass(frozen=True)
class HazardMapConfig:
    """Persistent map of moored submerged hazards (`services/perception/hazard_map.py`)."""

    gate_m: float = 4.0
    """Max distance from an entry to a sighting for them to fuse (plus the entry's radius, up to 6 m)."""
    confirm_hits: int = 2
    """Sightings before an entry is reported: a ghost cluster is rarely in one place twice."""
    max_misses: int = 3
    """Pings that should have seen a confirmed entry but did not before it is forgotten (10 % of pings miss)."""
    max_misses_tentative: int = 1
    """The same for an entry seen once."""
    tentative_max_s: float = 10.0
    """An entry seen once and not again within this time was a ghost or a passing echo."""
    frame_drift_m2_per_s: float = 0.05
    """Variance growth per second: the vessel's own GPS-filtered frame wanders (~1.5 m over 40 s)."""
    own_var_floor_m2: float = 0.5
    """Least own-position variance added to each sighting: its errors are correlated over a minute."""
    full_confidence_var_m2: float = 2.0
    """An entry at this position variance or less keeps full confidence; beyond, confidence fades to half."""
    radius_memory: int = 8
    """Radius = running mean of the last ~this many sightings' circle fits."""
    moored_max_speed: float = 0.4
    """An entry whose sightings move faster than this (m/s) floats: debris rides a 0.3–0.8 m/s current,
    while the own frame's wander alone shows a moored hazard moving at up to ~0.3 m/s over 8 s."""
    drift_min_span_s: float = 8.0
    """Span of sightings before the drift test applies: the own frame wanders ~1.3 m over a few seconds."""
    drift_min_sightings: int = 3
    """Sightings before the drift test applies (and before the map reports an entry)."""
    view_margin_m: float = 4.0
    """An entry counts as in view when this much inside the sonar's range..."""
    view_margin_rad: float = 0.12
    """...and this much inside the fan's edge (arcs at the edge break up)."""
    min_view_range_m: float = 3.0
    """Closer than this the sonar sees only part of a big hazard: no misses counted."""
    max_entries: int = 128
    """Bounded memory: the harbour holds 15 submerged hazards; ghosts and debris come and go."""


@dataclass(frozen=True)
class PerceptionConfig:
    """Everything perception needs, one axis per part."""

    sync: SyncConfig = field(default_factory=SyncConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    sonar: SonarConfig = field(default_factory=SonarConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    hazard_map: HazardMapConfig = field(default_factory=HazardMapConfig)
    use_hazard_map: bool = True
    """Remember moored submerged hazards beyond the sonar fan; False (ablation): tracker only."""
    crop_cells: int = 16
    """Egocentric coverage crop size (docs/contracts.md)."""
    use_tracker: bool = True
    """False (ablation): entities straight from this decision's contacts, no tracks kept."""
    ownship_motion_noise_m2_per_s: float = 0.02
    """Own-ship filter: unmodelled motion between fixes (walls, push-outs, stamp jitter) once
    dead reckoning uses the trapezoid rule; 0.2 without it (turns between fixes)."""
    ownship_trapezoid: bool = True
    """Own-ship filter dead-reckons with the mean of the previous and current nav velocity."""
    # The rest describes the vessel and its sensors; `from_scenario` copies it from the sim's config.
    cell_m: float = CELL_M
    swath_m: float = SWATH_RADIUS_M
    """A cell is covered when its centre lies within this radius of a vessel (`protocol.coverage`)."""
    map_w: float = 300.0
    map_h: float = 300.0
    usv_radius: float = 2.0
    max_speed: float = 3.0
    gps_sigma: float = 1.0
    velocity_sigma: float = 0.05
    radar_range_m: float = 30.0
    sonar_range_m: float = 60.0
    sonar_fov_rad: float = 2.2689280275926285
    """130°."""

    @staticmethod
    def from_scenario(scenario, base: PerceptionConfig | None = None) -> PerceptionConfig:
        """Fill the vessel/sensor description from a `services.sim.config.ScenarioConfig`."""
        base = base or PerceptionConfig()
        if scenario is None:
            return base
        return replace(
            base,
            sync=replace(base.sync, period_s=float(scenario.dt)),
            camera=replace(base.camera, fov_rad=float(scenario.camera_fov)),
            cell_m=float(scenario.cell_m),
            swath_m=float(scenario.swath_radius),
            map_w=float(scenario.map_w),
            map_h=float(scenario.map_h),
            usv_radius=float(scenario.usv_radius),
            tracker=replace(base.tracker, teammate_size_m=(float(scenario.usv_radius) - 0.5, float(scenario.usv_radius) + 0.5)),
            max_speed=float(scenario.max_speed),
            gps_sigma=float(scenario.gps_sigma),
            velocity_sigma=float(scenario.velocity_sigma),
            radar_range_m=float(scenario.radar_range),
            sonar_range_m=float(scenario.sonar_range),
            sonar_fov_rad=float(scenario.sonar_fov),
        )
