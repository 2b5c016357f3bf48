"""Scenario parameters of the simulator (docs/architecture.md §4): one typed dataclass, two named scenarios.

Every number that shapes the world, the sensors or the reward lives here with a default and
a one-line reason. `make_config("complex", current_speed=0.8)` builds a scenario with
overrides; `parse_overrides(["current_speed=0.8"])` turns CLI `--set k=v` strings into them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields, replace
from typing import Any

from protocol.coverage import CELL_M, SWATH_RADIUS_M, grid_shape


@dataclass(frozen=True)
class ScenarioConfig:
    """One scenario: map, fleet, obstacles, currents, sensors, reward. SI units unless named."""

    name: str = "simple"
    """Scenario name, carried into truth messages and recordings."""

    # --- map and timing -----------------------------------------------------------------
    map_w: float = 200.0
    """Harbour width (x, east), metres."""
    map_h: float = 200.0
    """Harbour height (y, north), metres."""
    cell_m: float = CELL_M
    """Coverage grid cell size (`protocol.coverage`: 5 m)."""
    dt: float = 2.0
    """Sim seconds per decision step (docs/architecture.md §2)."""
    substeps: int = 4
    """Integration sub-steps per decision step: 0.5 s keeps turns smooth and contacts unmissed."""
    episode_steps: int = 300
    """Decision steps per episode before truncation."""
    done_coverage: float = 0.99
    """Coverage rate at which an episode terminates early (task complete)."""

    # --- geodetic origin (where the local frame's (0, 0) lies on Earth, for maps) ----------
    geo_origin_lat_deg: float = 63.434322
    """WGS-84 latitude of local (0, 0): Trondheim harbour at the Ravnkloa-Brattøra crossing, NTNU's
    autonomous-ferry test water (a real harbour where USVs are trialled); the harbour itself is synthetic."""
    geo_origin_lon_deg: float = 10.392677
    """WGS-84 longitude of local (0, 0), degrees east (with `geo_origin_lat_deg`)."""
    geo_origin_alt_m: float = 0.0
    """Altitude of local (0, 0) above the WGS-84 ellipsoid, metres: the sea surface, to a few tens of metres."""

    # --- fleet ----------------------------------------------------------------------------
    n_usv: int = 4
    """Vessels in the fleet."""
    usv_radius: float = 2.0
    """Hull radius: a 3-5 m USV (the paper's operations context) as a 4 m disc."""
    max_speed: float = 3.0
    """Top speed through water (docs/architecture.md §4)."""
    cruise_speed: float = 2.5
    """Speed of a motion primitive: leaves 0.5 m/s of authority to fight the current."""
    max_accel: float = 0.5
    """Bounded acceleration, m/s^2: 0 to cruise in 5 s, like a small electric hull."""
    max_turn_rate: float = 0.6
    """Bounded turn rate, rad/s (~34 deg/s): a full reversal takes about 5 s."""
    controller_gain: float = 0.5
    """Hold-station gain, 1/s: desired ground speed = gain x distance to the held point."""
    energy_capacity: float = 4000.0
    """Battery in energy units (sum of |v|^2 dt): ~60 % of it for an episode at cruise."""
    start_spacing: float = 12.0
    """Spacing of the launch slots along the south quay, metres."""
    start_y: float = 8.0
    """Distance of the launch slots from the south quay, metres."""

    # --- obstacles ------------------------------------------------------------------------
    n_obstacles: int = 15
    """Obstacles per world (docs/architecture.md §4)."""
    obstacle_radius_min: float = 3.0
    """Smallest obstacle radius, metres (docs/architecture.md §4)."""
    obstacle_radius_max: float = 8.0
    """Largest obstacle radius, metres (docs/architecture.md §4)."""
    obstacle_drift_max: float = 0.0
    """Largest speed of a floating obstacle's own random walk through the water, m/s (complex: 0.15, wind drift of a few % of a breeze)."""
    obstacle_walk_sigma: float = 0.05
    """Random-walk std of an obstacle's own velocity per step, m/s (only where its drift cap is > 0)."""
    surface_current_factor: float = 1.0
    """Share of the local current a floating obstacle moves with: 1 = debris drifts with the water."""
    submerged_fraction: float = 0.0
    """Share of obstacles below the surface: seen by sonar only."""
    submerged_motion: str = "moored"
    """moored: wrecks, piles and rocks stay put (the current does not move them); slow: they creep at submerged_drift_max."""
    submerged_drift_max: float = 0.05
    """Largest random-walk speed of a submerged hazard when submerged_motion is slow, m/s (a dragging mooring)."""
    start_clearance: float = 25.0
    """No obstacle centre closer than this to a launch slot, metres: no collision at t=0."""
    safety_margin: float = 1.0
    """Added to the sum of radii for a contact (docs/architecture.md §4 collision rule), metres."""

    # --- current field --------------------------------------------------------------------
    current_speed: float = 0.0
    """Uniform drift speed, m/s, random direction per episode (complex: 0.55)."""
    vortex_speed: float = 0.0
    """Peak tangential speed of the vortex, m/s (complex: 0.25, so the total lies in 0.3-0.8 m/s)."""
    vortex_radius: float = 60.0
    """Radius of the vortex core where the tangential speed peaks, metres."""

    # --- coverage and reward --------------------------------------------------------------
    swath_radius: float = SWATH_RADIUS_M
    """A cell is covered when its centre lies within this distance of a vessel (`protocol.coverage`: 7.5 m)."""
    w_cov: float = 100.0
    """Reward per unit of coverage-rate increase: +1 per percentage point covered."""
    w_col: float = 5.0
    """Penalty per collision event: several times a step's coverage reward (~0.5-1)."""
    w_energy: float = 0.001
    """Penalty per (m/s)^2 of speed through water per vessel per step."""

    # --- synergy metric -------------------------------------------------------------------
    synergy_horizon_s: float = 10.0
    """Look-ahead for proactive teammate avoidance (the paper: 'a short horizon'), seconds."""
    synergy_sensing_radius: float = 30.0
    """Sensing radius within which newly covered cells count as efficient coverage, metres."""

    # --- nav / GPS ------------------------------------------------------------------------
    gps_sigma: float = 1.0
    """GPS position noise std, metres (docs/architecture.md §4)."""
    velocity_sigma: float = 0.05
    """Velocity noise std, m/s (GNSS Doppler)."""
    heading_sigma: float = 0.02
    """Heading noise std, rad (compass)."""
    multipath_radius_min: float = 0.0
    """Obstacles at least this large cause GPS multipath outages; 0 = none (complex: 6 m)."""
    multipath_range: float = 15.0
    """Distance from a large obstacle's edge within which multipath can strike, metres."""
    multipath_prob: float = 0.5
    """Chance of a GPS outage per fix while within multipath range."""

    # --- sensor rates, timestamps, dropouts -----------------------------------------------
    nav_period: int = 1
    """Nav sample every this many decision steps (docs/architecture.md §2)."""
    camera_period: int = 1
    """Camera frame every this many decision steps (docs/architecture.md §2)."""
    sonar_period: int = 2
    """Sonar ping every this many decision steps (docs/architecture.md §2: every second step)."""
    radar_period: int = 1
    """Radar sweep every this many decision steps (docs/architecture.md §2)."""
    stagger_sensors: bool = True
    """Vessel i's camera, sonar and radar run `i % period` steps out of phase with vessel 0's (`sensor_phase`): the
    fleet's sensors are not clocked together, so a fleet's sonar work is spread over the steps instead of landing
    on every second one (16 vessels in real time: the even ticks had taken 120 ms, the odd ones 80). Nav stays in
    phase (its dead reckoning steps by `nav_period`). False: every vessel samples on steps divisible by the period."""
    stamp_jitter_s: float = 0.1
    """Std of a sample's timestamp around the step time, s: well inside the ±25 % sync window."""
    nav_dropout: float = 0.0
    """Chance a nav sample is lost."""
    camera_dropout: float = 0.0
    """Chance a camera frame is lost."""
    sonar_dropout: float = 0.0
    """Chance a sonar ping is lost."""
    radar_dropout: float = 0.0
    """Chance a radar sweep is lost."""

    # --- camera ---------------------------------------------------------------------------
    camera_fov: float = 1.5707963267948966
    """Horizontal field of view, rad (90 deg, docs/architecture.md §5)."""
    camera_range: float = 120.0
    """Farthest object drawn, metres: beyond this it is under a pixel."""
    camera_height: float = 1.5
    """Camera height above the sea, metres: sets where objects meet the horizon."""
    camera_noise: float = 4.0
    """Pixel noise std, grey levels (simple: mild)."""
    camera_glare: float = 0.0
    """Strength of the sun-glare blob, 0-1 (complex: 0.6)."""
    camera_turbidity: float = 0.0
    """Contrast loss towards grey, 0-1 (complex: 0.35)."""
    camera_tearing_prob: float = 0.0
    """Chance a frame is torn (rows shifted from a row on) (complex: 0.1)."""

    # --- sonar ----------------------------------------------------------------------------
    sonar_fov: float = 2.2689280275926285
    """Forward field of view, rad (130 deg, docs/architecture.md §5)."""
    sonar_range: float = 60.0
    """Maximum range, metres (docs/architecture.md §5)."""
    sonar_points_per_target: int = 96
    """Echo points per obstacle in view: above the DBSCAN min_points of 50 (the paper's)."""
    sonar_range_sigma: float = 0.3
    """Range noise std, metres."""
    sonar_bearing_sigma: float = 0.01
    """Bearing noise std, rad."""
    sonar_miss_prob: float = 0.0
    """Chance an obstacle in view gives no echo (complex: 10 % false negatives)."""
    sonar_ghost_prob: float = 0.0
    """Chance per true echo of an extra ghost cluster at a random place (complex: 5 %)."""
    sonar_clutter_clusters: int = 0
    """Fish schools per ping: loose clusters below min_points (complex: 3)."""
    sonar_clutter_points: int = 30
    """Points per fish school: below DBSCAN min_points, so a clutter filter removes them."""
    submerged_depth: float = 1.5
    """Depth of a submerged obstacle's top, metres: under the hull's draught of sight."""

    # --- radar ----------------------------------------------------------------------------
    radar_range: float = 30.0
    """Radar range, metres (docs/architecture.md §5)."""
    radar_range_sigma: float = 0.5
    """Radar range noise std, metres."""
    radar_bearing_sigma: float = 0.02
    """Radar bearing noise std, rad."""
    radar_miss_prob: float = 0.02
    """Chance a surface contact is not reported in a sweep."""

    # --- global state ---------------------------------------------------------------------
    state_grid: int = 10
    """The mixer's state holds the coverage as a state_grid x state_grid block average."""

    def __post_init__(self) -> None:
        problems = []
        if self.n_usv < 1:
            problems.append(f"n_usv={self.n_usv} must be >= 1")
        if self.n_obstacles < 0:
            problems.append(f"n_obstacles={self.n_obstacles} must be >= 0")
        if not 0 < self.cruise_speed <= self.max_speed:
            problems.append(f"cruise_speed={self.cruise_speed} must be in (0, max_speed={self.max_speed}]")
        if self.obstacle_radius_min > self.obstacle_radius_max:
            problems.append("obstacle_radius_min must not exceed obstacle_radius_max")
        if self.substeps < 1 or self.episode_steps < 1:
            problems.append("substeps and episode_steps must be >= 1")
        for name in ("nav_period", "camera_period", "sonar_period", "radar_period"):
            if getattr(self, name) < 1:
                problems.append(f"{name}={getattr(self, name)} must be >= 1")
        if self.map_w <= 0 or self.map_h <= 0 or self.cell_m <= 0:
            problems.append("map_w, map_h and cell_m must be > 0")
        if self.submerged_motion not in SUBMERGED_MOTIONS:
            problems.append(f"submerged_motion={self.submerged_motion!r} must be one of {SUBMERGED_MOTIONS}")
        if self.obstacle_drift_max < 0 or self.submerged_drift_max < 0 or self.surface_current_factor < 0:
            problems.append("obstacle_drift_max, submerged_drift_max and surface_current_factor must be >= 0")
        if not -89.0 <= self.geo_origin_lat_deg <= 89.0:  # the local tangent plane degenerates at the poles
            problems.append(f"geo_origin_lat_deg={self.geo_origin_lat_deg} must be in [-89, 89] degrees")
        if not -180.0 <= self.geo_origin_lon_deg <= 180.0:
            problems.append(f"geo_origin_lon_deg={self.geo_origin_lon_deg} must be in [-180, 180] degrees")
        if not -500.0 <= self.geo_origin_alt_m <= 9000.0:
            problems.append(f"geo_origin_alt_m={self.geo_origin_alt_m} must be in [-500, 9000] metres")
        if problems:
            raise ValueError(f"scenario {self.name!r}: " + "; ".join(problems))

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(rows, cols) of the coverage grid: rows along y, cols along x."""
        return grid_shape(self.map_w, self.map_h, self.cell_m)


SUBMERGED_MOTIONS = ("moored", "slow")
"""How submerged hazards move (`ScenarioConfig.submerged_motion`)."""


SCENARIOS: dict[str, ScenarioConfig] = {
    "simple": ScenarioConfig(),
    "complex": ScenarioConfig(
        name="complex",
        map_w=300.0,
        map_h=300.0,
        episode_steps=400,
        n_usv=8,
        n_obstacles=50,
        obstacle_drift_max=0.15,
        submerged_fraction=0.3,
        current_speed=0.55,
        vortex_speed=0.25,
        gps_sigma=2.5,
        multipath_radius_min=6.0,
        camera_noise=8.0,
        camera_glare=0.6,
        camera_turbidity=0.35,
        camera_tearing_prob=0.1,
        sonar_miss_prob=0.1,
        sonar_ghost_prob=0.05,
        sonar_clutter_clusters=3,
        nav_dropout=0.01,
        camera_dropout=0.02,
        sonar_dropout=0.05,
        radar_dropout=0.02,
    ),
}


def field_names() -> tuple[str, ...]:
    return tuple(f.name for f in fields(ScenarioConfig))


def sensor_phase(cfg: ScenarioConfig, stream: str, usv: int) -> int:
    """Steps by which vessel `usv`'s `stream` runs ahead of vessel 0's: it samples on the steps where
    `sensor_due(step, period, phase)` (`stagger_sensors`; nav is never staggered)."""
    period = int(getattr(cfg, f"{stream}_period"))
    return usv % period if cfg.stagger_sensors and stream != "nav" else 0


def sensor_due(step, period: int, phase):
    """Whether a stream of this period and phase samples at `step` (ints or arrays of phases)."""
    return (step + phase) % period == 0


def make_config(name: str = "complex", **overrides: Any) -> ScenarioConfig:
    """The named scenario with `overrides` applied; unknown names raise ValueError."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; expected one of {sorted(SCENARIOS)}")
    valid = field_names()
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise ValueError(f"unknown scenario parameter(s) {unknown}; valid ones are: {', '.join(valid)}")
    return replace(SCENARIOS[name], **overrides)


def _coerce(name: str, typ: Any, text: str) -> Any:
    typ = typ if isinstance(typ, str) else getattr(typ, "__name__", str(typ))
    try:
        if typ == "bool":
            low = text.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(text)
        if typ == "int":
            return int(text)
        if typ == "float":
            return float(text)
        if typ == "str":
            return text
    except ValueError:
        raise ValueError(f"--set {name}={text!r}: expected a {typ}") from None
    raise ValueError(f"--set {name}: parameter of type {typ} cannot be set from the command line")


def parse_overrides(items: list[str] | tuple[str, ...] | None) -> dict[str, Any]:
    """`["current_speed=0.8", "n_usv=4"]` -> `{"current_speed": 0.8, "n_usv": 4}`, typed by field."""
    types = {f.name: f.type for f in dataclasses.fields(ScenarioConfig)}
    out: dict[str, Any] = {}
    for item in items or ():
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like name=value, e.g. current_speed=0.8")
        name, _, text = item.partition("=")
        name = name.strip()
        if name not in types:
            raise ValueError(f"unknown scenario parameter {name!r}; valid ones are: {', '.join(types)}")
        out[name] = _coerce(name, types[name], text.strip())
    return out


def add_scenario_arguments(parser, scenario_help: str = "scenario (docs/architecture.md §4)", default: str = "complex", overrides: bool = True) -> None:
    """`--scenario NAME` and (unless `overrides=False`) repeatable `--set K=V`, shared by every command line."""
    parser.add_argument("--scenario", default=default, choices=sorted(SCENARIOS), help=scenario_help)
    if overrides:
        parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V",
                            help="scenario override, e.g. n_usv=4 (repeatable)")  # fmt: skip


def scenario_from_args(args) -> ScenarioConfig:
    """The scenario a command line asked for; ValueError names a bad override."""
    return make_config(args.scenario, **parse_overrides(args.overrides))
