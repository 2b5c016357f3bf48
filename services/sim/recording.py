"""MCAP recording of a fleet run: every bus sample as JSON with its schema, plus Foxglove-native views.

Fleet messages (binary frames of `protocol.codec`) are written as `json` with their
`jsonschema` (`protocol.codec.json_schema` / `to_json`), one channel per key; JSON payloads
(fault events) go schemaless; anything else (bit-packed beacons) raw. These channels are the
training input and stay as they are. Beside them go views in Foxglove's published schemas
(`foxglove-schemas-protobuf`, schema encoding `protobuf`, so Foxglove opens them natively): the
world as `foxglove.SceneUpdate` on `/foxglove/scene` and the coverage as `foxglove.Grid` on
`/foxglove/coverage` (written by the sim), and, made here from what the bus carries
(`services.sim.foxglove.FoxgloveViews`), per vessel its camera image, sonar point cloud in the
hull frame, map -> hull transform, `LocationFix` of the vessel and of its beacon as the shore
hears it, and entity tokens, plus `/foxglove/log` for service events and faults. The mixer's
global state goes on `sim/state`. Channel list: docs/recording.md.

Every channel says who published its messages: channel metadata `source` (`SOURCE_KEY`) is
the fleet process named by the sample's Zenoh source id (`sim`, `perception-3`, `policy-3`,
see `services.transport.process_zid`), `unknown` for an id that names no fleet process, `none`
for a sample without source info; `zid` holds the raw id. A topic heard from two publishers
gets two channels, so a forged sample never hides among the real ones; a view carries the
`source` of the sample it was made from, and per-vessel views are made only from the process
that owns the key. What the recorder writes itself (`sim/applied`, `sim/state`, the scene,
coverage and log) is `source` `sim`.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import Message
from mcap.writer import Writer

from protocol.codec import REGISTRY, decode, json_schema, peek, to_json
from protocol.errors import ProtocolError
from services.sim.config import ScenarioConfig
from services.sim.foxglove import (
    LOG_TOPIC,
    SCHEMA_ENCODING,
    FoxgloveConfig,
    FoxgloveViews,
    View,
    coverage_grid,
    scene_update,
    schema_data,
)
from services.transport import parse_process_zid

log = logging.getLogger("sim")

__all__ = ["BackgroundRecorder", "McapRecorder", "coverage_grid", "record_time_s", "scene_update", "source_name", "write_truth_views"]

MAX_RAW_BYTES = 1024
"""Bit-packed beacons and status frames are <= 100 B; anything bigger that is not a fleet frame is junk."""
SCENE_TOPIC = "/foxglove/scene"
COVERAGE_TOPIC = "/foxglove/coverage"
STATE_TOPIC = "sim/state"
SOURCE_KEY = "source"
"""Channel metadata key: the fleet process that published the channel's messages."""
ZID_KEY = "zid"
"""Channel metadata key: that publisher's Zenoh id."""
SIM_SOURCE = "sim"
NO_SOURCE = "none"
"""`source` of samples that came without Zenoh source info (published by something that is not a fleet service)."""
UNKNOWN_SOURCE = "unknown"
"""`source` of samples whose Zenoh id names no fleet process."""

SCENE_UPDATE_SCHEMA = SceneUpdate
"""The scene's schema: Foxglove's published `foxglove.SceneUpdate` (the channel is protobuf-encoded)."""
GRID_SCHEMA = Grid
"""The coverage's schema: Foxglove's published `foxglove.Grid`."""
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
        "tick_ms": {"type": "number", "description": "wall ms from the tick's sensor samples to its last action (lockstep) or the tick's deadline (real time)"},
        "schedule_slips": {"type": "integer", "description": "real-time ticks of this episode so far that started late and were given a full period from then"},
        "last_action_ms": {"type": ["number", "null"], "description": "wall ms from the tick's first sensor sample going out to its last on-time action (null: none in time)"},
        "wall_s": {"type": "number", "description": "the sim's wall clock (monotonic seconds since it started) when the step was applied: steps per wall second"},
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


def record_time_s(scenario: ScenarioConfig, episode: int, t_s: float) -> float:
    """Recording time of sim time `t_s` in `episode`: episodes laid end to end (one spare step between), so the log never runs backwards."""
    return episode * episode_length_s(scenario) + t_s


def episode_length_s(scenario: ScenarioConfig) -> float:
    """Recording time one episode spans: its steps plus the final tick, at `dt` each."""
    return (scenario.episode_steps + 1) * scenario.dt


class McapRecorder:
    """Writes bus samples, the sim's own records and the Foxglove views to one MCAP file; `close()` writes the index.

    `scenario`: the run's scenario (geodetic origin, episode length for the views' timestamps; default:
    `ScenarioConfig()`'s). `foxglove`: which views to write (`FoxgloveConfig`; default all, camera as JPEG).
    """

    def __init__(self, path: str | Path, scenario: ScenarioConfig | None = None, foxglove: FoxgloveConfig | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        scenario = scenario if scenario is not None else ScenarioConfig()
        self.foxglove = foxglove if foxglove is not None else FoxgloveConfig()
        self.views = FoxgloveViews(
            self.foxglove,
            origin=(scenario.geo_origin_lat_deg, scenario.geo_origin_lon_deg, scenario.geo_origin_alt_m),
            episode_length_s=episode_length_s(scenario),
            dt_s=scenario.dt,
        )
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

    def _schema(self, name: str, schema: dict | type[Message] | None) -> int:
        if schema is None:
            return 0
        if name not in self._schemas:
            if isinstance(schema, dict):
                self._schemas[name] = self._writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
            else:
                self._schemas[name] = self._writer.register_schema(name=name, encoding=SCHEMA_ENCODING, data=schema_data(schema))
        return self._schemas[name]

    def _channel(self, topic: str, encoding: str, schema_name: str, schema: dict | type[Message] | None, source: str, zid: str | None) -> int:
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
        self, topic: str, schema_name: str, schema: dict | type[Message] | None, obj: Any, t_s: float, source: str = SIM_SOURCE, zid: str | None = None
    ) -> None:
        """One message the recorder writes itself; `source`/`zid`: who published it (default: the sim).

        `schema` a JSON Schema (or None): `obj` goes out as JSON. `schema` a Foxglove protobuf class
        (`SCENE_UPDATE_SCHEMA`, `GRID_SCHEMA`): `obj` must be an instance and goes out protobuf-encoded."""
        if isinstance(schema, type) and issubclass(schema, Message):
            if not isinstance(obj, schema):
                raise TypeError(f"{topic}: a {schema.DESCRIPTOR.full_name} channel needs a {schema.__name__} message, got {type(obj).__name__}")
            self.write_foxglove(topic, obj, t_s, source, zid)
            return
        self._write(self._channel(topic, "json", schema_name, schema, source, zid), t_s, json.dumps(obj).encode())
        if topic == APPLIED_TOPIC and self.foxglove.enabled:
            self._write_views(self.views.applied(obj, t_s), source, zid)

    def write_foxglove(self, topic: str, msg: Message, t_s: float, source: str = SIM_SOURCE, zid: str | None = None) -> None:
        """One message of Foxglove's published schemas (`foxglove-schemas-protobuf`), protobuf-encoded."""
        cls = type(msg)
        self._write(self._channel(topic, SCHEMA_ENCODING, cls.DESCRIPTOR.full_name, cls, source, zid), t_s, msg.SerializeToString())

    def log(self, t_s: float, level: str, name: str, message: str) -> None:
        """A line on `/foxglove/log` (level DEBUG / INFO / WARNING / ERROR; `name`: the process it is about)."""
        if self.foxglove.enabled:
            self._write_views([self.views.log(t_s, level, name, message)], SIM_SOURCE, None)

    def write_sample(self, topic: str, payload: bytes, t_s: float, source: str = NO_SOURCE, zid: str | None = None) -> None:
        """One bus sample: a fleet frame as JSON with its schema, JSON text schemaless, else raw bytes; then its Foxglove views.

        `source` / `zid`: its publisher (`source_name` of the sample's Zenoh source id)."""
        msg = None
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
                    if self.dropped[topic] == 1:
                        self.log(t_s, "WARNING", "recorder", f"undecodable samples over {MAX_RAW_BYTES} B on {topic} from {source}: counted, not recorded")
                else:
                    self._write(self._channel(topic, "application/octet-stream", "", None, source, zid), t_s, bytes(payload))
            else:
                self._write(self._channel(topic, "json", "", None, source, zid), t_s, json.dumps(obj).encode())
        else:
            self.write_json(topic, f"usv_fleet.{cls.SPEC.name}", json_schema(cls), to_json(msg), t_s, source, zid)
        if self.foxglove.enabled:
            self._write_views(self.views.sample(topic, msg, bytes(payload), t_s, source, zid), source, zid)

    def _write_views(self, views: list[View], source: str, zid: str | None) -> None:
        for topic, msg, t_s in views:
            # the log is the recorder's own channel; a view of a sample keeps the sample's publisher
            self.write_foxglove(topic, msg, t_s, *((SIM_SOURCE, None) if topic == LOG_TOPIC else (source, zid)))

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()


class BackgroundRecorder:
    """A `McapRecorder` on a thread of its own: the sim's tick only hands it work.

    Decoding every bus sample, building its Foxglove views, JSON and compression took the sim's
    loop ~100 ms per tick at 8 vessels (the tick's own work is ~35 ms), so a real-time tick
    started late 123 of 150 times. Here the loop and the Zenoh callbacks enqueue, and one
    writer thread does the rest in the order it was handed: `call(fn, ...)` runs
    `fn(recorder, ...)`; `sample(...)` (from any thread) holds a bus sample until the next
    `drain(t_s)`, which writes every sample that arrived before it stamped `t_s` (the sim
    drains after each tick's publications, as it did when it wrote them itself).

    In real time the writer also keeps out of the decision tick: `hold()` (at a tick's deadline,
    through the step and the next tick's publications, until its vessels have decided) pauses it
    before its next item, `release()` (the tick's last action is in) lets it go on. With many vessels it is most of the sim process's
    CPU, which the vessels' perception and policy would otherwise share with it while they
    decide; in the tick's slack it costs them nothing. It never waits longer than `max_hold_s` per hold (a
    fleet with no slack is still recorded, late), and the recording is the same either way.
    """

    def __init__(self, recorder: McapRecorder, max_hold_s: float = 0.2) -> None:
        self.recorder = recorder
        self.max_hold_s = max_hold_s
        self._slack = threading.Event()
        self._slack.set()
        self._held_since = 0.0
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._held: list[tuple[str, bytes, str]] = []  # writer thread only
        self.last_sample_s = 0.0
        """`time.monotonic()` of the latest bus sample handed over (0: none yet)."""
        self.backlog_max = 0
        """Most items waiting for the writer at any drain: how far it fell behind the loop."""
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def sample(self, key: str, payload: bytes, zid: str) -> None:
        """A bus sample (`zid`: its publisher's Zenoh id, "" without source info); safe from any thread."""
        self.last_sample_s = time.monotonic()
        self._q.put(("sample", (key, payload, zid)))

    def call(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run `fn(recorder, *args)` on the writer thread, after everything handed over before it."""
        self._q.put(("call", (fn, args)))

    def hold(self) -> None:
        """The writer pauses before its next item, at most `max_hold_s` from the start of this hold (a hold while held
        goes on from the first)."""
        if self._slack.is_set():
            self._held_since = time.monotonic()
            self._slack.clear()

    def release(self) -> None:
        """The decision tick is over (every action in, or the deadline): the writer goes on."""
        self._slack.set()

    def _wait_for_slack(self) -> None:
        if not self._slack.is_set():
            left = self._held_since + self.max_hold_s - time.monotonic()
            if left > 0:
                self._slack.wait(left)

    def drain(self, t_s: float, own_zid: str) -> None:
        """Write the samples that arrived before now at recording time `t_s`; `own_zid`'s are the sim's own."""
        self.backlog_max = max(self.backlog_max, self._q.qsize())
        self._q.put(("drain", (t_s, own_zid)))

    def close(self) -> None:
        """Write everything handed over, stop the thread and close the file (idempotent)."""
        self.release()
        if self._thread.is_alive():
            self._q.put(("stop", None))
            self._thread.join()
        self.recorder.close()

    def _run(self) -> None:
        while True:
            kind, arg = self._q.get()
            if kind == "stop":
                return
            try:
                if kind == "sample":
                    self._held.append(arg)
                elif kind == "call":
                    fn, args = arg
                    self._wait_for_slack()
                    fn(self.recorder, *args)
                else:
                    t_s, own = arg
                    held, self._held = self._held, []
                    for key, payload, zid in held:
                        self._wait_for_slack()
                        source = SIM_SOURCE if zid == own else source_name(zid)
                        self.recorder.write_sample(key, payload, t_s, source=source, zid=zid or None)
            except Exception:  # noqa: BLE001 - one bad record must not end the recording
                self.errors += 1
                if self.errors == 1:
                    log.exception("recorder: a record could not be written (further failures are only counted)")


def write_truth_views(recorder: McapRecorder, truth, t_s: float, usv_radius: float, cell_m: float) -> None:
    """The sim's per-tick Foxglove scene and coverage grid, built from its `Truth` (on the writer thread)."""
    recorder.write_json(SCENE_TOPIC, "foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA, scene_update(truth, t_s, usv_radius), t_s)
    recorder.write_json(COVERAGE_TOPIC, "foxglove.Grid", GRID_SCHEMA, coverage_grid(truth, t_s, cell_m), t_s)
