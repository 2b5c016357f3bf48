"""MCAP recording of a fleet run: every bus sample as JSON with its schema, plus Foxglove views.

Fleet messages (binary frames of `protocol.codec`) are written as `json` with their
`jsonschema` (`protocol.codec.json_schema` / `to_json`), one channel per key; JSON payloads
(fault events) go schemaless; anything else (bit-packed beacons) raw. The world also goes out
as `foxglove.SceneUpdate` on `/foxglove/scene` (vessels, obstacles, in frame `map`) and the
coverage as `foxglove.Grid` on `/foxglove/coverage`, and the
mixer's global state on `sim/state`, so a recording opens meaningfully in Foxglove and
carries what a trainer needs.

Every channel says who published its messages: channel metadata `source` (`SOURCE_KEY`) is
the fleet process named by the sample's Zenoh source id (`sim`, `perception-3`, `policy-3`,
see `services.transport.process_zid`), `unknown` for an id that names no fleet process, `none`
for a sample without source info; `zid` holds the raw id. A topic heard from two publishers
gets two channels, so a forged sample never hides among the real ones. What the recorder
writes itself (`sim/applied`, `sim/state`, the Foxglove views) is `source` `sim`.
"""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import Writer

from protocol.codec import REGISTRY, decode, json_schema, peek, to_json
from protocol.errors import ProtocolError
from protocol.messages import Truth
from services.transport import parse_process_zid

MAX_RAW_BYTES = 1024
"""Bit-packed beacons and status frames are <= 100 B; anything bigger that is not a fleet frame is junk."""
SCENE_TOPIC = "/foxglove/scene"
COVERAGE_TOPIC = "/foxglove/coverage"
STATE_TOPIC = "sim/state"
MAP_FRAME = "map"
SOURCE_KEY = "source"
"""Channel metadata key: the fleet process that published the channel's messages."""
ZID_KEY = "zid"
"""Channel metadata key: that publisher's Zenoh id."""
SIM_SOURCE = "sim"
NO_SOURCE = "none"
"""`source` of samples that came without Zenoh source info (published by something that is not a fleet service)."""
UNKNOWN_SOURCE = "unknown"
"""`source` of samples whose Zenoh id names no fleet process."""

_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_PRIM = {"type": "object", "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR}}
SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene (subset of Foxglove's schema that we fill).",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "frame_id": {"type": "string"},
                    "id": {"type": "string"},
                    "lifetime": _TIME,
                    "frame_locked": {"type": "boolean"},
                    "metadata": {"type": "array", "items": {"type": "object"}},
                    "arrows": {"type": "array", "items": {"type": "object"}},
                    "cubes": {"type": "array", "items": _PRIM},
                    "spheres": {"type": "array", "items": _PRIM},
                    "cylinders": {"type": "array", "items": _PRIM},
                    "lines": {"type": "array", "items": {"type": "object"}},
                    "triangles": {"type": "array", "items": {"type": "object"}},
                    "texts": {"type": "array", "items": {"type": "object"}},
                    "models": {"type": "array", "items": {"type": "object"}},
                },
            },
        },
    },
}
GRID_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Grid",
    "description": "A 2D grid of data (Foxglove's schema; the coverage grid, 1 = covered).",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": _POSE,
        "column_count": {"type": "integer"},
        "cell_size": {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}},
        "row_stride": {"type": "integer"},
        "cell_stride": {"type": "integer"},
        "fields": {"type": "array", "items": {"type": "object", "properties": {"name": {"type": "string"}, "offset": {"type": "integer"}, "type": {"type": "integer"}}}},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}
APPLIED_TOPIC = "sim/applied"
APPLIED_SCHEMA: dict[str, Any] = {
    "title": "usv_fleet.applied_commands",
    "description": "The command every vessel got at a step and its source (policy: arrived in time, kept: last one for one tick, hold: failsafe), and the step's shared reward.",
    "type": "object",
    "properties": {
        "step": {"type": "integer"}, "episode": {"type": "integer"},
        "actions": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 8}},
        "source": {"type": "array", "items": {"enum": ["policy", "kept", "hold"]}},
        "reward": {"type": "number"}, "collisions": {"type": "integer"},
        "done": {"type": "boolean"}, "truncated": {"type": "boolean"},
        "tick_ms": {"type": "number", "description": "wall ms from the tick's sensor samples to its last action"},
    },
    "required": ["step", "episode", "actions", "source", "reward", "collisions", "done", "truncated"],
}
STATE_SCHEMA: dict[str, Any] = {
    "title": "usv_fleet.global_state",
    "description": "The mixer's global state of the sim at a step (BatchedSim.global_state layout).",
    "type": "object",
    "properties": {"step": {"type": "integer"}, "episode": {"type": "integer"}, "state": {"type": "array", "items": {"type": "number"}}},
}


def source_name(zid: str) -> str:
    """The fleet process a publisher's Zenoh id names (`perception-3`), or `unknown` / `none` ("" = no source info)."""
    if not zid:
        return NO_SOURCE
    return parse_process_zid(zid) or UNKNOWN_SOURCE


def _time(t_s: float) -> dict[str, int]:
    sec = int(math.floor(t_s))
    return {"sec": sec, "nsec": int(round((t_s - sec) * 1e9)) % 1_000_000_000}


def _quat_z(yaw: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}


def _entity(t_s: float, ident: str, **prims: list) -> dict[str, Any]:
    base = {k: [] for k in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")}
    base.update(prims)
    return {
        "timestamp": _time(t_s), "frame_id": MAP_FRAME, "id": ident, "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False, "metadata": [], **base,
    }


def scene_update(truth: Truth, t_s: float, usv_radius: float = 2.0) -> dict[str, Any]:
    """Foxglove SceneUpdate of the world: a cube + label per vessel, a cylinder per obstacle."""
    entities = []
    for i, (x, y, hdg, *_rest) in enumerate(np.asarray(truth.usv, dtype=float)):
        pose = {"position": {"x": x, "y": y, "z": 0.5}, "orientation": _quat_z(hdg)}
        cube = {"pose": pose, "size": {"x": 2 * usv_radius, "y": usv_radius, "z": 1.0}, "color": {"r": 0.95, "g": 0.95, "b": 1.0, "a": 1.0}}
        text = {
            "pose": {"position": {"x": x, "y": y, "z": 3.0}, "orientation": _quat_z(0.0)}, "billboard": True,
            "font_size": 14.0, "scale_invariant": True, "color": {"r": 1, "g": 1, "b": 1, "a": 1}, "text": f"usv {i}",
        }
        entities.append(_entity(t_s, f"usv/{i}", cubes=[cube], texts=[text]))
    cyl = []
    for x, y, r, _vx, _vy, sub in np.asarray(truth.obstacles, dtype=float):
        colour = {"r": 0.4, "g": 0.3, "b": 0.8, "a": 0.5} if sub else {"r": 0.6, "g": 0.35, "b": 0.15, "a": 0.9}
        z = -1.5 if sub else 0.5
        cyl.append({
            "pose": {"position": {"x": x, "y": y, "z": z}, "orientation": _quat_z(0.0)},
            "size": {"x": 2 * r, "y": 2 * r, "z": 1.0}, "bottom_scale": 1.0, "top_scale": 1.0, "color": colour,
        })
    entities.append(_entity(t_s, "obstacles", cylinders=cyl))
    return {"deletions": [], "entities": entities}


def coverage_grid(truth: Truth, t_s: float, cell_m: float) -> dict[str, Any]:
    """Foxglove Grid of the coverage (row 0 = south, column 0 = west; one uint8 per cell)."""
    cov = np.ascontiguousarray(truth.coverage, dtype=np.uint8)
    rows, cols = cov.shape
    return {
        "timestamp": _time(t_s), "frame_id": MAP_FRAME,
        "pose": {"position": {"x": 0.0, "y": 0.0, "z": -0.1}, "orientation": _quat_z(0.0)},
        "column_count": cols, "cell_size": {"x": cell_m, "y": cell_m}, "row_stride": cols, "cell_stride": 1,
        "fields": [{"name": "covered", "offset": 0, "type": 1}],  # 1 = UINT8
        "data": base64.b64encode(cov.tobytes()).decode(),
    }


class McapRecorder:
    """Writes bus samples and Foxglove views to one MCAP file; `close()` writes the index."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="usv-fleet-twin sim")
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str, str, str], int] = {}
        self._seq = 0
        self.count = 0
        self.dropped: dict[str, int] = {}
        """Undecodable payloads over `MAX_RAW_BYTES` per topic: counted, not written (a flood of junk
        must not slow the sim's loop or fill the disk)."""

    def _schema(self, name: str, schema: dict | None) -> int:
        if schema is None:
            return 0
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
        return self._schemas[name]

    def _channel(self, topic: str, encoding: str, schema_name: str, schema: dict | None, source: str, zid: str | None) -> int:
        key = (topic, schema_name, source, zid or "")
        if key not in self._channels:
            meta = {SOURCE_KEY: source} | ({ZID_KEY: zid} if zid else {})
            self._channels[key] = self._writer.register_channel(
                topic=topic, message_encoding=encoding, schema_id=self._schema(schema_name, schema), metadata=meta
            )
        return self._channels[key]

    def _write(self, channel: int, t_s: float, data: bytes) -> None:
        ns = max(int(round(t_s * 1e9)), 0)
        self._seq += 1
        self._writer.add_message(channel, log_time=ns, data=data, publish_time=ns, sequence=self._seq)
        self.count += 1

    def write_json(
        self, topic: str, schema_name: str, schema: dict | None, obj: Any, t_s: float, source: str = SIM_SOURCE, zid: str | None = None
    ) -> None:
        """One JSON message; `source`/`zid`: who published it (default: the sim, for what the recorder writes itself)."""
        self._write(self._channel(topic, "json", schema_name, schema, source, zid), t_s, json.dumps(obj).encode())

    def write_sample(self, topic: str, payload: bytes, t_s: float, source: str = NO_SOURCE, zid: str | None = None) -> None:
        """One bus sample: a fleet frame as JSON with its schema, JSON text schemaless, else raw bytes.

        `source` / `zid`: its publisher (`source_name` of the sample's Zenoh source id)."""
        try:
            type_id, _ = peek(payload)
            cls = REGISTRY[type_id]
            msg = decode(payload, expect=cls)
        except (ProtocolError, KeyError):
            try:
                obj = json.loads(payload)
            except (ValueError, UnicodeDecodeError):
                if len(payload) > MAX_RAW_BYTES:
                    self.dropped[topic] = self.dropped.get(topic, 0) + 1
                    return
                self._write(self._channel(topic, "application/octet-stream", "", None, source, zid), t_s, bytes(payload))
                return
            self.write_json(topic, "", None, obj, t_s, source, zid)
            return
        self.write_json(topic, f"usv_fleet.{cls.SPEC.name}", json_schema(cls), to_json(msg), t_s, source, zid)

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()
