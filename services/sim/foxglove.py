"""Foxglove-native views of a fleet recording, in Foxglove's published schemas (docs/recording.md).

Pure logic: fleet messages in, protobuf messages of `foxglove-schemas-protobuf` out (the schema
classes Foxglove publishes; an MCAP channel of them opens natively in Foxglove). `FoxgloveViews`
turns the bus samples the recorder hears into, per vessel, the camera image, the sonar point cloud
in the hull frame, the map -> hull transform, a `LocationFix` of where the vessel is and one of where
its beacon tells the shore it is, its entity tokens as a `SceneUpdate`, and `foxglove.Log` lines for
service events and faults. Positions go on the map through the scenario's geodetic origin
(`ScenarioConfig.geo_origin_*`) and a local tangent plane (`local_to_geodetic`).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector2_pb2 import Vector2
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.duration_pb2 import Duration
from google.protobuf.message import Message
from google.protobuf.timestamp_pb2 import Timestamp

from protocol.beacon import Alarm, Beacon, Mode, Status, decode_beacon, decode_status, fix_time_s
from protocol.errors import ProtocolError
from protocol.messages import Action, ActionFlag, Camera, EntityFrame, ShoreCommand, Sonar, TokenType, Truth
from protocol.messages import Command as ShoreCommandKind

MAP_FRAME = "map"
"""The harbour's local ENU frame (x east, y north, metres): the parent of every hull frame."""
TOPIC_PREFIX = "/foxglove"
LOG_TOPIC = f"{TOPIC_PREFIX}/log"
SCHEMA_ENCODING = "protobuf"
"""MCAP schema encoding of the views: a serialized `FileDescriptorSet` of the published schema."""

WGS84_A_M = 6378137.0
WGS84_F = 1 / 298.257223563
_E2 = WGS84_F * (2 - WGS84_F)

CAMERA_FORMATS = ("raw", "jpeg", "png")
LOG_LEVELS = {name: Log.Level.Value(name) for name in ("DEBUG", "INFO", "WARNING", "ERROR")}


@dataclass(frozen=True)
class FoxgloveConfig:
    """Which Foxglove views a recording carries and how (docs/recording.md)."""

    enabled: bool = True
    """Write the per-vessel views and the log at all (off: our own channels plus the scene and coverage, as before issue 17)."""
    camera_images: bool = True
    """Write each vessel's camera as a Foxglove image: the largest view; off for a lighter recording (our camera channel stays)."""
    camera_format: str = "jpeg"
    """raw (foxglove.RawImage rgb8), jpeg or png (foxglove.CompressedImage via OpenCV). JPEG: 2.1 kB a frame against 12.3 kB
    raw and 8.9 kB png on complex-scenario frames (benchmarks/recording_size.py); the exact pixels stay in our camera channel."""
    jpeg_quality: int = 90
    """OpenCV JPEG quality, 0-100: 90 keeps the noise, glare and tearing an analyst looks for visible."""
    token_lifetime_s: float = 4.0
    """How long a vessel's entity tokens stay drawn without a newer frame: two decision steps, so a silent
    perception process shows as tokens vanishing, not frozen."""

    def __post_init__(self) -> None:
        if self.camera_format not in CAMERA_FORMATS:
            raise ValueError(f"camera_format {self.camera_format!r} must be one of {CAMERA_FORMATS}")
        if not 0 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality={self.jpeg_quality} must be in 0..100")
        if not self.token_lifetime_s > 0:
            raise ValueError(f"token_lifetime_s={self.token_lifetime_s} must be > 0")


# ----------------------------------------------------------------------------- topics and frames


def hull_frame(usv: int) -> str:
    """The hull frame of vessel `usv` (x forward, y left, z up; origin at the hull centre): `usv_3`."""
    return f"usv_{int(usv)}"


def vessel_topics(usv: int) -> dict[str, str]:
    """The Foxglove topics of one vessel, by view: camera, sonar, tf, location, shore_location, entities."""
    v = f"{TOPIC_PREFIX}/{hull_frame(usv)}"
    return {
        "camera": f"{v}/camera", "sonar": f"{v}/sonar", "tf": f"{v}/tf", "location": f"{v}/location",
        "shore_location": f"{TOPIC_PREFIX}/shore/{hull_frame(usv)}/location", "entities": f"{v}/entities",
    }


PUBLISHED: dict[str, type[Message]] = {
    cls.DESCRIPTOR.full_name: cls
    for cls in (CompressedImage, FrameTransform, Grid, LocationFix, Log, PointCloud, RawImage, SceneUpdate)
}
"""Every Foxglove schema a recording carries, by name: the published class a reader parses each channel with."""


def schema_data(cls: type[Message]) -> bytes:
    """The MCAP schema of a protobuf class: its file and every file it imports, as a `FileDescriptorSet`."""
    fds, seen = FileDescriptorSet(), set()

    def add(fd: FileDescriptor) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())

    add(cls.DESCRIPTOR.file)
    return fds.SerializeToString()


# ----------------------------------------------------------------------------- geometry


def local_to_geodetic(x_m: float, y_m: float, lat0_deg: float, lon0_deg: float, alt0_m: float = 0.0) -> tuple[float, float, float]:
    """(latitude deg, longitude deg, altitude m) of local (x east, y north) metres from the origin.

    Local tangent plane on the WGS-84 ellipsoid: north metres over the meridian radius of curvature at the
    origin, east metres over the radius of the point's own parallel. Against the exact ENU -> ECEF -> geodetic
    conversion the error is about x^2 tan(lat) / 2R (north): 1.4 cm at 300 m from a 63.4 deg N origin, 16 cm at 1 km.
    """
    phi0 = math.radians(lat0_deg)
    w0 = 1.0 - _E2 * math.sin(phi0) ** 2
    lat = lat0_deg + math.degrees(y_m / (WGS84_A_M * (1.0 - _E2) / w0**1.5))
    phi = math.radians(lat)
    r_parallel = WGS84_A_M / math.sqrt(1.0 - _E2 * math.sin(phi) ** 2) * math.cos(phi)
    lon = lon0_deg + math.degrees(x_m / r_parallel)
    return lat, (lon + 180.0) % 360.0 - 180.0, alt0_m


def compass_heading(heading_rad: float) -> float:
    """Our heading (rad counter-clockwise from east) as Foxglove's (rad clockwise from north, in [0, 2 pi))."""
    return (math.pi / 2 - heading_rad) % (2 * math.pi)


def stamp(t_s: float) -> Timestamp:
    ns = max(int(round(t_s * 1e9)), 0)
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def yaw(heading_rad: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(heading_rad / 2), w=math.cos(heading_rad / 2))


def pose(x: float, y: float, z: float = 0.0, heading_rad: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=yaw(heading_rad))


def rgba(r: float, g: float, b: float, a: float = 1.0) -> Color:
    return Color(r=r, g=g, b=b, a=a)


VESSEL_COLOURS = [rgba(*c) for c in ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
                                     (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
                                     (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))]  # fmt: skip
"""One colour per vessel (matplotlib's tab10), the same on the map, in the scene and in figures."""
TOKEN_COLOURS = {
    TokenType.SELF: rgba(0.95, 0.95, 1.0, 0.9), TokenType.TEAMMATE: rgba(0.2, 0.8, 0.3, 0.8),
    TokenType.OBSTACLE_SURFACE: rgba(1.0, 0.55, 0.1, 0.8), TokenType.OBSTACLE_SUBMERGED: rgba(0.55, 0.35, 0.9, 0.8),
}
TOKEN_LABELS = {TokenType.SELF: "self", TokenType.TEAMMATE: "mate", TokenType.OBSTACLE_SURFACE: "surface", TokenType.OBSTACLE_SUBMERGED: "submerged"}


def vessel_colour(usv: int) -> Color:
    return VESSEL_COLOURS[int(usv) % len(VESSEL_COLOURS)]


# ----------------------------------------------------------------------------- one message per view


def camera_image(cam: Camera, t_s: float, cfg: FoxgloveConfig = FoxgloveConfig()) -> RawImage | CompressedImage:
    """The camera frame in the hull frame: `RawImage` rgb8, or `CompressedImage` jpeg / png (`cfg.camera_format`)."""
    img = np.ascontiguousarray(cam.image, dtype=np.uint8)
    h, w = img.shape[:2]
    if cfg.camera_format == "raw":
        return RawImage(timestamp=stamp(t_s), frame_id=hull_frame(cam.usv), width=w, height=h, encoding="rgb8", step=3 * w, data=img.tobytes())
    params = [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality] if cfg.camera_format == "jpeg" else []
    ok, buf = cv2.imencode(f".{cfg.camera_format}", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"OpenCV could not encode usv {cam.usv}'s camera frame as {cfg.camera_format}")
    return CompressedImage(timestamp=stamp(t_s), frame_id=hull_frame(cam.usv), data=buf.tobytes(), format=cfg.camera_format)


_XYZ_FIELDS = [PackedElementField(name=n, offset=4 * k, type=PackedElementField.FLOAT32) for k, n in enumerate("xyz")]


def sonar_cloud(sonar: Sonar, t_s: float) -> PointCloud:
    """The sonar ping as a `PointCloud` in the hull frame (the sonar's sensor frame: x forward, y left, z up)."""
    pts = np.ascontiguousarray(sonar.points, dtype="<f4").reshape(-1, 3)
    return PointCloud(timestamp=stamp(t_s), frame_id=hull_frame(sonar.usv), pose=pose(0.0, 0.0), point_stride=12, fields=_XYZ_FIELDS, data=pts.tobytes())


def hull_transform(usv: int, x: float, y: float, heading_rad: float, t_s: float) -> FrameTransform:
    """map -> `usv_<i>`: where the hull is and which way it points (from the sim's truth)."""
    return FrameTransform(timestamp=stamp(t_s), parent_frame_id=MAP_FRAME, child_frame_id=hull_frame(usv),
                          translation=Vector3(x=x, y=y, z=0.0), rotation=yaw(heading_rad))  # fmt: skip


def location_fix(
    usv: int, x: float, y: float, heading_rad: float, t_s: float, origin: tuple[float, float, float],
    velocity: tuple[float, float] | None = None, sigma_m: float | None = None, source: str = "truth",
) -> LocationFix:
    """Where a vessel is on Earth from local metres; `sigma_m` None: covariance unknown, else diagonal."""
    lat, lon, alt = local_to_geodetic(x, y, *origin)
    fix = LocationFix(timestamp=stamp(t_s), frame_id=hull_frame(usv), latitude=lat, longitude=lon, altitude=alt,
                      heading=compass_heading(heading_rad), color=vessel_colour(usv),
                      metadata=[KeyValuePair(key="usv", value=str(usv)), KeyValuePair(key="source", value=source)])  # fmt: skip
    if sigma_m is None:
        fix.position_covariance.extend([0.0] * 9)
        fix.position_covariance_type = LocationFix.UNKNOWN
    else:
        v = float(sigma_m) ** 2
        fix.position_covariance.extend([v, 0, 0, 0, v, 0, 0, 0, 0])
        fix.position_covariance_type = LocationFix.DIAGONAL_KNOWN
    if velocity is not None:
        fix.velocity.CopyFrom(Vector3(x=float(velocity[0]), y=float(velocity[1]), z=0.0))
    return fix


def entity_tokens(frame: EntityFrame, t_s: float, lifetime_s: float) -> SceneUpdate:
    """One vessel's entity tokens on the map, where that vessel believes they are (its nav estimate + each
    token's relative position): a disc per valid token coloured by type, a label, and a line from Self to it."""
    ident = f"{hull_frame(frame.usv)}/tokens"
    x0, y0 = float(frame.nav[0]), float(frame.nav[1])
    if not (math.isfinite(x0) and math.isfinite(y0)):  # no own position: nothing can be placed
        return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=stamp(t_s), type=SceneEntityDeletion.MATCHING_ID, id=ident)])
    ent = SceneEntity(timestamp=stamp(t_s), frame_id=MAP_FRAME, id=ident, lifetime=_duration(lifetime_s), frame_locked=False,
                      metadata=[KeyValuePair(key="usv", value=str(frame.usv)), KeyValuePair(key="seq", value=str(frame.seq)),
                                KeyValuePair(key="flags", value=str(int(frame.flags))), KeyValuePair(key="feature_spec", value=frame.feature_spec)])  # fmt: skip
    lines = LinePrimitive(type=LinePrimitive.LINE_LIST, pose=pose(0.0, 0.0), thickness=0.15, scale_invariant=False, color=vessel_colour(frame.usv))
    for k in np.flatnonzero(frame.mask):
        rx, ry, _vx, _vy, radius, _type, conf = (float(v) for v in frame.kinematics[k])
        kind = TokenType(int(frame.types[k])) if int(frame.types[k]) in TOKEN_LABELS else TokenType.OBSTACLE_SURFACE
        x, y = x0 + rx, y0 + ry
        z = -1.0 if kind == TokenType.OBSTACLE_SUBMERGED else 0.3
        d = 2.0 * max(radius, 0.5)
        ent.cylinders.append(CylinderPrimitive(pose=pose(x, y, z), size=Vector3(x=d, y=d, z=0.6), bottom_scale=1.0, top_scale=1.0, color=TOKEN_COLOURS[kind]))
        ent.texts.append(TextPrimitive(pose=pose(x, y, 2.0), billboard=True, font_size=12.0, scale_invariant=True,
                                       color=rgba(1, 1, 1), text=f"{frame.usv}:{k} {TOKEN_LABELS[kind]} {conf:.2f}"))  # fmt: skip
        if kind != TokenType.SELF:
            lines.points.extend([Point3(x=x0, y=y0, z=0.3), Point3(x=x, y=y, z=z)])
    if lines.points:
        ent.lines.append(lines)
    return SceneUpdate(entities=[ent])


def log_line(t_s: float, level: str, name: str, message: str) -> Log:
    """One `foxglove.Log` line: `level` DEBUG / INFO / WARNING / ERROR, `name` the process it is about."""
    return Log(timestamp=stamp(t_s), level=LOG_LEVELS[level], message=message, name=name, file="", line=0)


def _duration(t_s: float) -> Duration:
    ns = int(round(t_s * 1e9))
    return Duration(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


# ----------------------------------------------------------------------------- the world views (scene, coverage)


def scene_update(truth: Truth, t_s: float, usv_radius: float = 2.0) -> SceneUpdate:
    """The world as the sim knows it: a hull-sized cube, heading arrow and label per vessel, a cylinder per obstacle."""
    entities = []
    for i, (x, y, hdg, *_rest) in enumerate(np.asarray(truth.usv, dtype=float)):
        ent = SceneEntity(timestamp=stamp(t_s), frame_id=MAP_FRAME, id=f"usv/{i}", lifetime=_duration(0.0), frame_locked=False)
        ent.cubes.append(CubePrimitive(pose=pose(x, y, 0.5, hdg), size=Vector3(x=2 * usv_radius, y=usv_radius, z=1.0), color=vessel_colour(i)))
        ent.arrows.append(ArrowPrimitive(pose=pose(x, y, 1.2, hdg), shaft_length=usv_radius, shaft_diameter=0.3, head_length=1.0,
                                         head_diameter=0.8, color=vessel_colour(i)))  # fmt: skip
        ent.texts.append(TextPrimitive(pose=pose(x, y, 3.0), billboard=True, font_size=14.0, scale_invariant=True, color=rgba(1, 1, 1), text=f"usv {i}"))
        entities.append(ent)
    obstacles = SceneEntity(timestamp=stamp(t_s), frame_id=MAP_FRAME, id="obstacles", lifetime=_duration(0.0), frame_locked=False)
    for x, y, r, _vx, _vy, sub in np.asarray(truth.obstacles, dtype=float):
        colour = rgba(0.4, 0.3, 0.8, 0.5) if sub else rgba(0.6, 0.35, 0.15, 0.9)
        obstacles.cylinders.append(CylinderPrimitive(pose=pose(x, y, -1.5 if sub else 0.5), size=Vector3(x=2 * r, y=2 * r, z=1.0),
                                                     bottom_scale=1.0, top_scale=1.0, color=colour))  # fmt: skip
    entities.append(obstacles)
    return SceneUpdate(entities=entities)


def coverage_grid(truth: Truth, t_s: float, cell_m: float) -> Grid:
    """The coverage as a `Grid` on the map (row 0 = south, column 0 = west; one uint8 per cell, 1 = covered)."""
    cov = np.ascontiguousarray(truth.coverage, dtype=np.uint8)
    rows, cols = cov.shape
    return Grid(timestamp=stamp(t_s), frame_id=MAP_FRAME, pose=pose(0.0, 0.0, -0.1), column_count=cols,
                cell_size=Vector2(x=cell_m, y=cell_m), row_stride=cols, cell_stride=1,
                fields=[PackedElementField(name="covered", offset=0, type=PackedElementField.UINT8)], data=cov.tobytes())  # fmt: skip


# ----------------------------------------------------------------------------- the views of a bus


_SENSOR = re.compile(r"^fleet/[^/]+/sim/usv/(\d+)/(camera|sonar)$")
_TRUTH = re.compile(r"^fleet/[^/]+/sim/truth$")
_VESSEL = re.compile(r"^fleet/[^/]+/usv/(\d+)/(entities|action|beacon|status)$")
_SHORE_CMD = re.compile(r"^fleet/[^/]+/shore/cmd/(\d+)$")
_FAULTS = re.compile(r"^fleet/[^/]+/faults$")
_SERVICE_KEY = re.compile(r"^fleet/[^/]+/(sim/(usv/\d+/[a-z]+|truth|clock)|usv/\d+/(entities|action|beacon|status)|shore/cmd/\d+)$")
"""Keys one fleet service owns (sim, perception-i, policy-i, shore): a sample on them from anything else is logged."""
_SHORE_LINK = re.compile(r"^fleet/[^/]+/usv/\d+/(beacon|status)$")
"""Beacon and status frames: published by policy-i without Zenoh source info (what a radio would carry); the router's
ACL holds the key to policy-i, and the frame names its vessel."""
_OWNER = {"camera": "sim", "sonar": "sim", "entities": "perception", "action": "policy", "beacon": "policy", "status": "policy"}
"""The fleet process kind that publishes each per-vessel key (a sample from anyone else is not drawn)."""

View = tuple[str, Message, float]
"""(topic, Foxglove message, log time s) of one view message."""


@dataclass
class FoxgloveViews:
    """Turns the samples a recorder hears into Foxglove views. One instance per recording (it keeps state:
    each vessel's last mode, alarms and bundle, the publishers seen, the current episode's time offset).

    `episode_length_s`: the recording time one episode takes (episodes are laid end to end, so a message's own
    sim stamp plus its episode's offset is its recording time). `origin`: lat deg, lon deg, alt m of local (0, 0).
    """

    cfg: FoxgloveConfig
    origin: tuple[float, float, float]
    episode_length_s: float
    dt_s: float
    errors: int = 0
    """Views that could not be made from a decoded message (logged once each on the log channel, never raised)."""
    _zids: dict[str, set[str]] = field(default_factory=dict)
    _warned: set[tuple[str, str]] = field(default_factory=set)
    _offset_s: float = 0.0
    _status: dict[int, Status] = field(default_factory=dict)
    _failsafe: dict[int, bool] = field(default_factory=dict)
    _holding: set[int] = field(default_factory=set)

    def recording_time(self, t_log_s: float, stamp_s: float) -> float:
        """A message's recording time from its own sim stamp: its episode is the one whose offset, added to the
        stamp, lands at or before when it was heard (a sample is heard after it is stamped, by less than an episode)."""
        lag_margin_s = self.dt_s  # sensor stamps jitter around the step time by ~0.1 s; a step is ample
        offset_s = max(math.floor((t_log_s - stamp_s + lag_margin_s) / self.episode_length_s), 0) * self.episode_length_s
        self._offset_s = max(self._offset_s, offset_s)  # the current episode's, for frames without a sim stamp (beacons)
        return offset_s + stamp_s

    # ------------------------------------------------------------------ entry points
    def sample(self, topic: str, msg: Any, raw: bytes, t_s: float, source: str, zid: str | None) -> list[View]:
        """Views of one bus sample: `msg` the decoded fleet message (None: not a fleet frame), `raw` its bytes."""
        out = self._publisher_events(topic, t_s, source, zid)
        try:
            out += self._views(topic, msg, raw, t_s, source)
        except (ValueError, TypeError, KeyError, IndexError, OverflowError) as exc:
            self.errors += 1
            out += self._warn_once(("view", topic), t_s, "recorder", f"no Foxglove view of a sample on {topic}: {exc}")
        return out

    def applied(self, rec: dict, t_s: float) -> list[View]:
        """Log lines from the sim's applied commands: a vessel starts or stops being held by the sim's failsafe."""
        out: list[View] = []
        for i, src in enumerate(rec.get("source", ())):
            held = src == "hold"
            if held and i not in self._holding:
                out.append(self.log(t_s, "WARNING", "sim", f"usv {i}: no action in time at step {rec.get('step')}; the sim holds it (failsafe)"))
            elif not held and i in self._holding:
                out.append(self.log(t_s, "INFO", "sim", f"usv {i}: acting again at step {rec.get('step')}"))
            (self._holding.add if held else self._holding.discard)(i)
        return out

    def log(self, t_s: float, level: str, name: str, message: str) -> View:
        return LOG_TOPIC, log_line(t_s, level, name, message), t_s

    # ------------------------------------------------------------------ per kind
    def _views(self, topic: str, msg: Any, raw: bytes, t_s: float, source: str) -> list[View]:
        if (m := _SENSOR.match(topic)) is not None:
            usv, stream = int(m.group(1)), m.group(2)
            if not self._owned(stream, source, usv, msg):
                return []
            t = self.recording_time(t_s, float(msg.stamp_s))
            if stream == "camera" and isinstance(msg, Camera):
                return [(vessel_topics(usv)["camera"], camera_image(msg, t, self.cfg), t)] if self.cfg.camera_images else []
            if stream == "sonar" and isinstance(msg, Sonar):
                return [(vessel_topics(usv)["sonar"], sonar_cloud(msg, t), t)]
            return []
        if _TRUTH.match(topic) is not None and isinstance(msg, Truth) and source == "sim":
            t = self.recording_time(t_s, float(msg.stamp_s))
            out: list[View] = []
            for i, (x, y, hdg, _speed, vx, vy, _e) in enumerate(np.asarray(msg.usv, dtype=float)):
                out.append((vessel_topics(i)["tf"], hull_transform(i, x, y, hdg, t), t))
                out.append((vessel_topics(i)["location"], location_fix(i, x, y, hdg, t, self.origin, (vx, vy), sigma_m=0.0), t))
            return out
        if (m := _VESSEL.match(topic)) is not None:
            usv, kind = int(m.group(1)), m.group(2)
            if kind == "beacon" or kind == "status":
                return self._shore_link(usv, kind, raw, t_s, source)
            if not self._owned(kind, source, usv, msg):
                return []
            t = self.recording_time(t_s, float(msg.stamp_s))
            if kind == "entities" and isinstance(msg, EntityFrame):
                return [(vessel_topics(usv)["entities"], entity_tokens(msg, t, self.cfg.token_lifetime_s), t)]
            if kind == "action" and isinstance(msg, Action):
                return self._action_events(msg, t, source)
            return []
        if (m := _SHORE_CMD.match(topic)) is not None and isinstance(msg, ShoreCommand) and source == "shore":
            t = self.recording_time(t_s, float(msg.stamp_s))
            try:
                name = ShoreCommandKind(int(msg.command)).name
            except ValueError:
                name = f"unknown command {msg.command}"
            return [self.log(t, "INFO", "shore", f"shore commands usv {int(m.group(1))}: {name}")]
        if _FAULTS.match(topic) is not None:
            return self._fault_event(raw, t_s, source)
        return []

    def _owned(self, kind: str, source: str, usv: int, msg: Any) -> bool:
        """A per-vessel view is drawn only from the process that owns the key, and only for the key's own vessel."""
        owner = _OWNER[kind] if _OWNER[kind] == "sim" else f"{_OWNER[kind]}-{usv}"
        return source == owner and msg is not None and int(getattr(msg, "usv", -1)) == usv

    def _shore_link(self, usv: int, kind: str, raw: bytes, t_s: float, source: str) -> list[View]:
        if source not in (f"policy-{usv}", "none"):  # shore-link frames go out without Zenoh source info (radio payload)
            return []
        try:
            frame = decode_beacon(raw) if kind == "beacon" else decode_status(raw)
        except ProtocolError as exc:
            return self._warn_once((kind, f"{usv}"), t_s, f"policy-{usv}", f"usv {usv}: undecodable {kind} frame ({exc}); recorded raw")
        if frame.usv != usv:
            return []
        if isinstance(frame, Beacon):
            t = self._offset_s + fix_time_s(frame.seq, max(t_s - self._offset_s, 0.0))
            return [(vessel_topics(usv)["shore_location"], location_fix(usv, frame.x, frame.y, frame.heading, t, self.origin, source="beacon"), t)]
        return self._status_events(frame, self.recording_time(t_s, float(frame.time_s)))

    def _status_events(self, st: Status, t: float) -> list[View]:
        name, out = f"policy-{st.usv}", []
        old = self._status.get(st.usv)
        if old is None or old.mode != st.mode:
            level = "WARNING" if st.mode in (Mode.FAILSAFE, Mode.UNKNOWN, Mode.IDLE) else "INFO"
            out.append(self.log(t, level, name, f"usv {st.usv}: mode {st.mode.name}" + ("" if old is None else f" (was {old.mode.name})")))
        before = int(old.alarms) if old is not None else 0
        raised, cleared = Alarm(int(st.alarms) & ~before), Alarm(before & ~int(st.alarms))
        if raised:
            out.append(self.log(t, "WARNING", name, f"usv {st.usv}: alarm {_flag_names(raised)}"))
        if cleared:
            out.append(self.log(t, "INFO", name, f"usv {st.usv}: alarm cleared {_flag_names(cleared)}"))
        if old is not None and old.bundle != st.bundle:
            out.append(self.log(t, "INFO", name, f"usv {st.usv}: policy bundle {st.bundle} (was {old.bundle})"))
        self._status[st.usv] = st
        return out

    def _action_events(self, a: Action, t: float, source: str) -> list[View]:
        out, flags = [], ActionFlag(int(a.flags))
        failsafe = bool(flags & ActionFlag.FAILSAFE)
        if failsafe != self._failsafe.get(int(a.usv), False):
            text = "failsafe hold (cannot decide)" if failsafe else "deciding again"
            out.append(self.log(t, "WARNING" if failsafe else "INFO", source, f"usv {a.usv}: {text} at step {a.seq}"))
        self._failsafe[int(a.usv)] = failsafe
        if flags & ActionFlag.SWAPPED:
            out.append(self.log(t, "INFO", source, f"usv {a.usv}: first decision of bundle {a.bundle} (live swap) at step {a.seq}"))
        if flags & ActionFlag.SHIELD_NO_SAFE:
            out.append(self.log(t, "WARNING", source, f"usv {a.usv}: no safe action at step {a.seq}; took the one with most slack"))
        elif flags & ActionFlag.SHIELD_VETO:
            vetoed = [k for k in range(16) if int(a.vetoed) >> k & 1]
            out.append(self.log(t, "DEBUG", source, f"usv {a.usv}: shield vetoed actions {vetoed} at step {a.seq}; took {a.action}"))
        return out

    def _fault_event(self, raw: bytes, t_s: float, source: str) -> list[View]:
        try:
            ev = json.loads(raw)
        except (ValueError, UnicodeDecodeError):
            return self._warn_once(("faults", source), t_s, "recorder", f"a fault event that is not JSON from {source}; recorded raw")
        if not isinstance(ev, dict):
            return self._warn_once(("faults", source), t_s, "recorder", f"a fault event that is not a JSON object from {source}; recorded as is")
        phase = ev.get("phase", "?")
        detail = " ".join(f"{k}={v}" for k, v in ev.items() if k not in ("phase", "t_s", "kind"))
        return [self.log(t_s, "WARNING" if phase == "start" else "INFO", "fault-player", f"fault {phase}: {ev.get('kind', '?')} {detail}")]

    def _publisher_events(self, topic: str, t_s: float, source: str, zid: str | None) -> list[View]:
        """A fleet process's first sample (it came up), a known process under a new Zenoh id (it restarted),
        and a sample on a fleet service's key from something that is not a fleet process."""
        if _SERVICE_KEY.match(topic) is None:  # the fault injector's keys, faults: published by `fleet up` itself
            return []
        if source == "unknown" or (source == "none" and _SHORE_LINK.match(topic) is None):
            return self._warn_once(("foreign", topic), t_s, "recorder", f"a publisher that is no fleet process ({source}, zid {zid}) wrote on {topic}")
        seen = self._zids.setdefault(source, set())
        if not zid or zid in seen:
            return []
        seen.add(zid)
        if len(seen) == 1:
            return [self.log(t_s, "INFO", source, f"{source} is on the bus (Zenoh id {zid})")]
        return [self.log(t_s, "WARNING", source, f"{source} is back under a new Zenoh id {zid} (restarted)")]

    def _warn_once(self, key: tuple[str, str], t_s: float, name: str, message: str) -> list[View]:
        if key in self._warned:
            return []
        self._warned.add(key)
        return [self.log(t_s, "WARNING", name, message + " (further ones are not logged)")]


def _flag_names(flags) -> str:
    return "|".join(f.name for f in type(flags) if f & flags) or str(int(flags))
