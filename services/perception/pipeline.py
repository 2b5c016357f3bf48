"""One vessel's perception step, and the batched path that runs the same code for many.

`PerceptionPipeline.step(t, messages) -> EntityFrame`: sync -> nav filter and current
estimate -> camera -> sonar chain -> tracker -> hazard map -> entities -> coverage belief ->
encoders. `BatchedPerception`
runs everything but the encoders per vessel and the encoders once for the whole batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from protocol.coverage import home_regions
from protocol.keys import SENSOR_STREAMS
from protocol.messages import NAV_COLUMNS, EntityFrame, TokenType
from services.perception.camera import CameraPreprocessor
from services.perception.config import PerceptionConfig
from services.perception.encoders import (
    EncoderBundle,
    FeatureSpec,
    frame_feature_spec,
    load_encoder_bundle,
    state_vector,
)
from services.perception.entities import CoverageBelief, RegionSums, build_entities
from services.perception.hazard_map import HazardMap
from services.perception.sonar import LAYER_DEEP, SonarResult, process_sweep
from services.perception.sync import SyncBuffer
from services.perception.tracking import SOURCE_RADAR, SOURCE_SONAR, Contacts, CurrentEstimator, OwnShipFilter, Tracker

__all__ = ["PerceptionPipeline", "BatchedPerception", "load_encoder_bundle", "Prepared"]


@dataclass
class Prepared:
    """Everything of one decision except the encoder output."""

    usv: int
    seq: int
    t_s: float
    flags: int
    image_HW3: np.ndarray
    cloud_N3: np.ndarray
    state_S: np.ndarray
    kinematics: np.ndarray
    mask: np.ndarray
    types: np.ndarray
    nav: np.ndarray
    crop: np.ndarray
    stamps_s: np.ndarray
    global_view: np.ndarray


def teammate_flags(size_M: np.ndarray, cfg: PerceptionConfig) -> np.ndarray:
    """A radar contact is a teammate when its size lies in the hull band (USVs are of known size)."""
    lo, hi = cfg.tracker.teammate_size_m
    return (size_M >= lo) & (size_M <= hi)


def sonar_contact_std(clusters_K3: np.ndarray, sizes_K: np.ndarray, own_xy: np.ndarray, heading: float, cfg: PerceptionConfig) -> np.ndarray:
    """Position noise per sonar cluster: arcs cut short by the range or the fan's edge, or seen
    with few echoes, fit worse."""
    if len(clusters_K3) == 0:
        return np.zeros(0)
    rel = clusters_K3[:, :2] - own_xy
    rng = np.linalg.norm(rel, axis=1)
    bearing = np.abs(np.angle(np.exp(1j * (np.arctan2(rel[:, 1], rel[:, 0]) - heading))))
    half = np.arcsin(np.clip(clusters_K3[:, 2] / np.maximum(rng, 1e-6), 0, 1))
    clipped = (rng + clusters_K3[:, 2] > cfg.sonar_range_m - 2.0) | (bearing + half > cfg.sonar_fov_rad / 2 - 0.05)
    return cfg.tracker.sonar_std_m * np.sqrt(96.0 / np.maximum(sizes_K, 10)) * np.where(clipped, 4.0, 1.0)


class PerceptionPipeline:
    """Per-vessel perception state and step. `cfg` is the sim's ScenarioConfig (or None)."""

    def __init__(self, usv: int, n_usv: int = 1, cfg=None, encoders: EncoderBundle | None = None, settings: PerceptionConfig | None = None) -> None:
        self.usv, self.n_usv = int(usv), int(n_usv)
        self.settings = PerceptionConfig.from_scenario(cfg, settings)
        self.encoders = encoders if encoders is not None else load_encoder_bundle()
        s = self.settings
        if s.sonar.backend == "open3d":
            import open3d  # noqa: F401 - a ~1 s import: pay it here, not inside the first decision
        self.sync = SyncBuffer(s.sync)
        self.ownship = self._ownship()
        self.camera = CameraPreprocessor(s.camera)
        self.tracker = Tracker(s.tracker if s.use_tracker else replace(s.tracker, confirm_hits=1, confirm_hits_sonar=1))
        self.coverage = CoverageBelief(s.map_w, s.map_h, s.cell_m, s.swath_m, s.crop_cells)
        # its home region, from its index and the fleet's size (the global view's channel 2)
        self.region = home_regions(self.n_usv, s.map_w, s.map_h, s.cell_m)[self.usv] if 0 <= self.usv < self.n_usv else None
        self._region_sums = None if self.region is None else RegionSums(self.region[None])  # summed once, not every step
        self.hazards = HazardMap(s.hazard_map)
        self.current = CurrentEstimator(s.tracker.current_memory, s.tracker.current_min_information)
        self.last_sonar: SonarResult | None = None
        self.last_nav: np.ndarray | None = None
        self.last_t = -math.inf
        self.seq = 0

    @property
    def feature_spec(self) -> FeatureSpec:
        return self.encoders.spec

    def _ownship(self) -> OwnShipFilter:
        s = self.settings
        r = s.usv_radius
        return OwnShipFilter(s.gps_sigma, s.velocity_sigma, (r, r, s.map_w - r, s.map_h - r), s.ownship_motion_noise_m2_per_s, s.ownship_trapezoid)

    def reset(self) -> None:
        """New episode: forget buffers, tracks and coverage."""
        s = self.settings
        self.sync = SyncBuffer(s.sync)
        self.ownship = self._ownship()
        self.camera.reset()
        self.tracker.reset()
        self.coverage.reset()
        self.hazards.reset()
        self.current.reset()
        self.last_sonar, self.last_nav, self.last_t, self.seq = None, None, -math.inf, 0

    def push(self, messages: dict) -> None:
        for stream in SENSOR_STREAMS:
            msg = messages.get(stream)
            if msg is not None:
                self.sync.push(stream, msg)

    # ------------------------------------------------------------------ the step
    def prepare(self, t_s: float, messages: dict | None = None, seq: int | None = None) -> Prepared:
        """Everything up to (not including) the encoders."""
        s = self.settings
        if t_s < self.last_t:
            self.reset()
        self.last_t = t_s
        if messages:
            self.push(messages)
        sel = self.sync.select(t_s)
        nav_msg, cam_msg, sonar_msg, radar_msg = (sel.messages[k] for k in SENSOR_STREAMS)

        # Own ship: filtered position, heading and velocity at the decision time.
        if nav_msg is not None:
            v = np.array([nav_msg.vx, nav_msg.vy], float)
            gps_ok = bool(nav_msg.gps_valid) and np.isfinite([nav_msg.x, nav_msg.y]).all()
            xy = self.ownship.update(float(nav_msg.stamp_s), np.array([nav_msg.x, nav_msg.y], float), v, gps_ok and sel.fresh["nav"])
            nav = np.array([xy[0], xy[1], nav_msg.heading, nav_msg.speed, v[0], v[1], nav_msg.energy], np.float32)
            nav_t = float(nav_msg.stamp_s)
            self.last_nav = nav
            if sel.fresh["nav"]:
                self.current.update(float(nav_msg.heading), v)
        elif self.last_nav is not None:
            nav, nav_t = self.last_nav.copy(), self.ownship.t_s
        else:
            nav, nav_t = np.full(len(NAV_COLUMNS), np.nan, np.float32), t_s
        have_pose = bool(np.isfinite(nav[:3]).all())
        own_xy = nav[:2].astype(float) + (nav[4:6].astype(float) * (t_s - nav_t) if have_pose else 0.0)
        heading = float(nav[2]) if have_pose else 0.0

        def pose_at(stamp: float) -> tuple[float, float, float]:
            xy = own_xy + nav[4:6].astype(float) * (stamp - t_s)
            return float(xy[0]), float(xy[1]), heading

        # Camera.
        if cam_msg is not None:
            cam = self.camera.process(cam_msg.image, fresh=sel.fresh["camera"], for_encoder="vision" in self.encoders.modalities)
            image, detections = cam.image_HW3, cam.detections_D3 if sel.fresh["camera"] else np.zeros((0, 3))
        else:
            image, detections = np.zeros((64, 64, 3), np.uint8), np.zeros((0, 3))

        # Tracker: predict, then radar contacts and sonar clusters (fresh samples only).
        if not s.use_tracker:
            self.tracker.reset()
        self.tracker.predict(t_s)
        self.tracker.current_xy = self.current.current_xy if s.tracker.use_current and self.current.valid else None
        if have_pose and radar_msg is not None and sel.fresh["radar"]:
            c = np.asarray(radar_msg.contacts, float).reshape(-1, 3)
            c = c[np.isfinite(c).all(axis=1)]
            x0, y0, h0 = pose_at(float(radar_msg.stamp_s))
            ang = h0 + c[:, 1]
            xy = np.stack([x0 + c[:, 0] * np.cos(ang), y0 + c[:, 0] * np.sin(ang)], axis=1)
            self.tracker.associate(Contacts(xy, c[:, 2], SOURCE_RADAR, s.tracker.radar_std_m), teammate_flags(c[:, 2], s))
        if have_pose and sonar_msg is not None and sel.fresh["sonar"]:
            self.last_sonar = process_sweep(sonar_msg.points, pose_at(float(sonar_msg.stamp_s)), s.sonar)
            cl = self.last_sonar.clusters_world_K3
            std = sonar_contact_std(cl, self.last_sonar.cluster_sizes_K, own_xy, heading, s)
            layer = self.last_sonar.cluster_layer_K
            track = self.tracker.associate(Contacts(cl[:, :2], cl[:, 2], SOURCE_SONAR, std, layer))
            if s.use_hazard_map:
                # A submerged hazard: deep echoes, or (depth split off) a track radar never hit; larger than a hull.
                tr = self.tracker
                below = (layer == LAYER_DEEP) if s.sonar.use_depth_split else (tr.radar_hits_T[track] == 0)
                # A fit at the radius bound is no single circle (two hazards' arcs in one cluster).
                plausible = (cl[:, 2] > s.tracker.teammate_size_m[1] + 0.1) & (cl[:, 2] < s.sonar.fit_radius_m[1] - 0.5)
                eligible = below & plausible & (tr.size_T[track] > s.tracker.teammate_size_m[1] + 0.1)
                self.hazards.update(t_s, cl[eligible, :2], cl[eligible, 2], std[eligible], own_xy, heading, self.ownship.var, s.sonar_fov_rad, s.sonar_range_m)
        elif sonar_msg is None:
            self.last_sonar = None
        if have_pose:
            self.tracker.confirm_by_camera(own_xy, heading, detections, s.camera.fov_rad)
        self.tracker.end_step(self._observable(own_xy, heading, sel.fresh["radar"], sel.fresh["sonar"]))

        # Entities from confirmed tracks and remembered hazards.
        tr = self.tracker
        conf = tr.confirmed()
        xy, vel, size, types, confidence = tr.X_T4[conf, :2], tr.X_T4[conf, 2:], tr.size_T[conf], tr.types()[conf], tr.confidence()[conf]
        if s.use_hazard_map:
            surface = (tr.radar_hits_T >= 2) & (tr.types() == int(TokenType.OBSTACLE_SURFACE))
            self.hazards.drop_near(tr.X_T4[surface, :2], tr.size_T[surface])
            xy, vel, size, types, confidence = self._with_hazards(xy, vel, size, types, confidence)
        if have_pose:
            rel, relv = xy - own_xy, vel - nav[4:6]
        else:
            rel, relv, size, types, confidence = np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.uint8), np.zeros(0)
        kin, mask, tok_types = build_entities(rel, relv, size, types, confidence, np.nan_to_num(nav[4:6]), s.usv_radius)

        # Coverage belief: own position and observed teammates.
        if have_pose:
            mates = rel[types == int(TokenType.TEAMMATE)] + own_xy
            self.coverage.mark(np.vstack([own_xy[None], mates]))
        crop = self.coverage.crop_at(float(own_xy[0]), float(own_xy[1])) if have_pose else np.full((s.crop_cells, s.crop_cells), -1.0, np.float32)
        at = own_xy if have_pose else np.full(2, np.nan)
        global_view = self.coverage.global_at(float(at[0]), float(at[1]), region_HW=self._region_sums)

        cloud = self.last_sonar.cloud_body_N3 if self.last_sonar is not None else np.zeros((s.sonar.n_points, 3), np.float32)
        self.seq = self.seq + 1 if seq is None else int(seq)
        return Prepared(
            usv=self.usv,
            seq=self.seq,
            t_s=float(t_s),
            flags=int(sel.flags),
            image_HW3=image,
            cloud_N3=cloud,
            state_S=state_vector(nav, s.map_w, s.map_h, sel.flags, s.max_speed),
            kinematics=kin,
            mask=mask,
            types=tok_types,
            nav=nav.astype(np.float32),
            crop=crop,
            stamps_s=np.asarray(sel.stamps_s, np.float64),
            global_view=global_view,
        )

    def _with_hazards(self, xy, vel, size, types, confidence):
        """Confirmed map entries replace the sonar-only tracks on them (the map averages every
        sighting of a hazard that does not move); the rest of the tracks stay. "On" = within
        the map's gate or the smaller of the two radii (a track inside the entry's hazard is that
        hazard; a good track beside an entry fitted too large to two touching hazards stays)."""
        hz = self.hazards
        keep_e = hz.confirmed()
        if not keep_e.any():
            return xy, vel, size, types, confidence
        exy = hz.xy_E2[keep_e]
        sub = types == int(TokenType.OBSTACLE_SUBMERGED)
        if len(xy) and sub.any():
            d = np.linalg.norm(xy[:, None] - exy[None], axis=2)
            reach = np.maximum(np.minimum(hz.radius_E[keep_e][None], size[:, None]), self.settings.hazard_map.gate_m)
            on_entry = (d < reach).any(axis=1)
            drop = sub & on_entry
            xy, vel, size, types, confidence = xy[~drop], vel[~drop], size[~drop], types[~drop], confidence[~drop]
        n = len(exy)
        return (
            np.concatenate([xy, exy]),
            np.concatenate([vel, np.zeros((n, 2))]),
            np.concatenate([size, hz.radius_E[keep_e]]),
            np.concatenate([types, np.full(n, int(TokenType.OBSTACLE_SUBMERGED), np.uint8)]),
            np.concatenate([confidence, hz.confidence()[keep_e]]),
        )

    def _observable(self, own_xy: np.ndarray, heading: float, radar_fresh: bool, sonar_fresh: bool) -> np.ndarray:
        s, tr = self.settings, self.tracker
        if tr.n == 0:
            return np.zeros(0, bool)
        rel = tr.X_T4[:, :2] - own_xy
        dist = np.linalg.norm(rel, axis=1)
        surface = (tr.radar_hits_T > 0) | ((tr.shallow_hits_T > 0) & (tr.deep_hits_T == 0))  # shallow echoes: radar sees it too
        by_radar = radar_fresh & surface & (dist < s.radar_range_m - 2.0)
        bearing = np.angle(np.exp(1j * (np.arctan2(rel[:, 1], rel[:, 0]) - heading)))
        by_sonar = sonar_fresh & (dist < s.sonar_range_m - 3.0) & (np.abs(bearing) < s.sonar_fov_rad / 2 - 0.1)
        return by_radar | by_sonar

    def finish(self, p: Prepared, features_F: np.ndarray) -> EntityFrame:
        return EntityFrame(
            usv=self.usv,
            seq=p.seq,
            stamp_s=p.t_s,
            feature_spec=frame_feature_spec(self.encoders.spec.id, self.encoders.modalities),
            flags=p.flags,
            features=np.asarray(features_F, np.float32),
            kinematics=p.kinematics,
            mask=p.mask,
            types=p.types,
            nav=p.nav,
            coverage_crop=p.crop,
            stream_stamps_s=p.stamps_s,
            coverage_global=p.global_view,
        )

    def step(self, t_s: float, messages: dict | None = None, seq: int | None = None) -> EntityFrame:
        """One decision: the entity frame for sim time `t_s` given the messages that arrived."""
        p = self.prepare(t_s, messages, seq)
        feats = self.encoders.encode(p.image_HW3[None], p.cloud_N3[None], p.state_S[None])[0]
        return self.finish(p, feats)


class BatchedPerception:
    """Many vessels (B worlds × N vessels, flattened) with one encoder call per decision."""

    def __init__(self, n_usv: int, batch: int = 1, cfg=None, encoders: EncoderBundle | None = None, settings: PerceptionConfig | None = None) -> None:
        self.encoders = encoders if encoders is not None else load_encoder_bundle()
        self.n_usv, self.batch = n_usv, batch
        self.pipes = [PerceptionPipeline(i % n_usv, n_usv, cfg, self.encoders, settings) for i in range(batch * n_usv)]

    @property
    def feature_spec(self) -> FeatureSpec:
        return self.encoders.spec

    def reset(self, b: int | None = None) -> None:
        """Reset world b's vessels (all worlds when b is None)."""
        for k, p in enumerate(self.pipes):
            if b is None or k // self.n_usv == b:
                p.reset()

    def step(self, t_s: float | list[float], messages: list[dict]) -> list[EntityFrame]:
        """Frames for every vessel; `messages[k]` is vessel k's dict (k = b·n_usv + i)."""
        ts = t_s if isinstance(t_s, list | tuple | np.ndarray) else [t_s] * len(self.pipes)
        if len(messages) != len(self.pipes):
            raise ValueError(f"got {len(messages)} message dicts, need batch·n_usv = {len(self.pipes)}")
        prep = [p.prepare(float(t), m) for p, t, m in zip(self.pipes, ts, messages)]
        feats = self.encoders.encode(np.stack([q.image_HW3 for q in prep]), np.stack([q.cloud_N3 for q in prep]), np.stack([q.state_S for q in prep]))
        return [p.finish(q, f) for p, q, f in zip(self.pipes, prep, feats)]
