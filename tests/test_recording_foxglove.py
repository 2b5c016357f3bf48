"""The recording's Foxglove-native channels, checked message by message against Foxglove's published
schemas (the `foxglove-schemas-protobuf` package): from real sim output fed to the real recorder
(fast), and from a real complex-scenario fleet run (slow)."""

from __future__ import annotations

import importlib
import json
import math
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
from google.protobuf.descriptor_pb2 import FileDescriptorProto, FileDescriptorSet
from google.protobuf.descriptor_pool import DescriptorPool
from google.protobuf.message import Message
from google.protobuf.unknown_fields import UnknownFieldSet
from mcap.reader import make_reader

from protocol import encode
from protocol.beacon import Mode
from protocol.keys import SENSOR_STREAMS, Keys
from protocol.messages import Action, ActionFlag, Clock, ShoreCommand
from services.perception.truth_frames import TruthPerception
from services.policy.onboard import OnboardReporter
from services.sim.config import make_config
from services.sim.core import BatchedSim
from services.sim.foxglove import FoxgloveConfig, local_to_geodetic, vessel_topics
from services.sim.recording import (
    APPLIED_SCHEMA,
    APPLIED_TOPIC,
    COVERAGE_TOPIC,
    GRID_SCHEMA,
    SCENE_TOPIC,
    SCENE_UPDATE_SCHEMA,
    SOURCE_KEY,
    McapRecorder,
    coverage_grid,
    record_time_s,
    scene_update,
    source_name,
)
from services.transport import process_zid
from tests.e2e import FleetRun

# ----------------------------------------------------------------------------- the validator


def published_class(schema_name: str) -> type[Message]:
    """The package's own class for `foxglove.X` (looked up in foxglove_schemas_protobuf, not in our code)."""
    package, short = schema_name.split(".")
    assert package == "foxglove", schema_name
    return getattr(importlib.import_module(f"foxglove_schemas_protobuf.{short}_pb2"), short)


def _no_unknown_fields(msg: Message, where: str) -> None:
    assert len(UnknownFieldSet(msg)) == 0, f"{where}: fields outside the published schema"
    for fd, value in msg.ListFields():
        if fd.message_type is None:
            continue
        for i, sub in enumerate(value if fd.is_repeated else [value]):
            _no_unknown_fields(sub, f"{where}.{fd.name}[{i}]")


def _check_schema(name: str, data: bytes) -> None:
    """The recorded schema is the published one: a self-contained descriptor set whose file equals the package's."""
    fds = FileDescriptorSet.FromString(data)
    pool = DescriptorPool()
    for f in fds.file:  # dependencies first: every import must be in the set
        pool.Add(f)
    desc = pool.FindMessageTypeByName(name)
    published = FileDescriptorProto()
    published_class(name).DESCRIPTOR.file.CopyToProto(published)
    recorded = next(f for f in fds.file if f.name == desc.file.name)
    assert recorded == published, f"{name}: recorded schema differs from foxglove-schemas-protobuf's"


def _check_semantics(topic: str, msg: Message, log_ns: int) -> None:
    name = msg.DESCRIPTOR.full_name
    if name not in ("foxglove.SceneUpdate",):
        assert msg.timestamp.ToNanoseconds() == log_ns, f"{topic}: message stamp is not its log time"
    if name == "foxglove.RawImage":
        assert msg.encoding == "rgb8" and msg.step == 3 * msg.width and len(msg.data) == msg.step * msg.height
    elif name == "foxglove.CompressedImage":
        img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
        assert msg.format in ("jpeg", "png") and img is not None and img.shape == (64, 64, 3)
    elif name == "foxglove.PointCloud":
        assert [(f.name, f.offset, f.type) for f in msg.fields] == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]
        assert msg.point_stride == 12 and len(msg.data) % 12 == 0 and msg.frame_id.startswith("usv_")
        assert np.isfinite(np.frombuffer(msg.data, "<f4")).all()
    elif name == "foxglove.FrameTransform":
        assert msg.parent_frame_id == "map" and topic == f"/foxglove/{msg.child_frame_id}/tf"
        assert abs(msg.rotation.z**2 + msg.rotation.w**2 - 1) < 1e-6
    elif name == "foxglove.LocationFix":
        assert -90 <= msg.latitude <= 90 and -180 <= msg.longitude <= 180 and len(msg.position_covariance) == 9
        assert 0 <= msg.heading < 2 * math.pi
    elif name == "foxglove.SceneUpdate":
        for e in msg.entities:
            assert e.frame_id == "map" and e.id and e.timestamp.ToNanoseconds() == log_ns
    elif name == "foxglove.Grid":
        assert len(msg.data) % msg.row_stride == 0 and msg.cell_stride == 1 and msg.column_count == msg.row_stride
    elif name == "foxglove.Log":
        assert msg.level in (1, 2, 3, 4) and msg.message and msg.name


def foxglove_channels(path: Path) -> dict[str, list[tuple[int, Message, dict]]]:
    """Topic -> [(log time ns, message, channel metadata)] of every protobuf channel, each message parsed by the
    published class and checked for fields outside the schema; no /foxglove/ topic may be anything else."""
    out: dict[str, list] = defaultdict(list)
    checked: set[int] = set()
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding != "protobuf":
                assert not channel.topic.startswith("/foxglove"), f"{channel.topic} is {channel.message_encoding}, not protobuf"
                continue
            assert schema is not None and schema.encoding == "protobuf"
            if schema.id not in checked:
                _check_schema(schema.name, schema.data)
                checked.add(schema.id)
            msg = published_class(schema.name).FromString(message.data)
            _no_unknown_fields(msg, channel.topic)
            _check_semantics(channel.topic, msg, message.log_time)
            out[channel.topic].append((message.log_time, msg, dict(channel.metadata)))
    return out


def assert_complete(channels: dict, n_usv: int) -> None:
    """Every vessel has every view, each on its own topic, from the process that owns it."""
    owner = {"camera": "sim", "sonar": "sim", "tf": "sim", "location": "sim", "entities": "perception", "shore_location": "policy"}
    for i in range(n_usv):
        for view, topic in vessel_topics(i).items():
            assert channels.get(topic), f"usv {i}: no {view} view on {topic}"
            want = {owner[view] if owner[view] == "sim" else f"{owner[view]}-{i}"}
            if view == "shore_location":  # policy-i sends shore-link frames without Zenoh source info
                want |= {"none"}
            assert {m[SOURCE_KEY] for _, _, m in channels[topic]} <= want, topic
    assert channels[SCENE_TOPIC] and channels[COVERAGE_TOPIC] and channels["/foxglove/log"]


# ----------------------------------------------------------------------------- fast: real sim output, real recorder


def _record_sim_run(path: Path, steps: int = 6, n_usv: int = 3, foxglove: FoxgloveConfig | None = None) -> dict:
    """Drive the real sim, truth-built entity frames and the onboard reporter for `steps`, feeding every sample
    (with its publisher's id) and the sim's own records to the recorder as the sim service does."""
    scenario = make_config("complex", n_usv=n_usv, episode_steps=steps)
    keys, sim, perception = Keys("fox"), BatchedSim(scenario, batch=1, seed=3, sensors=True), TruthPerception(scenario)
    reporters = [OnboardReporter(i) for i in range(n_usv)]
    zids = {name: process_zid(name) for name in ("sim", "shore", *(f"{k}-{i}" for k in ("perception", "policy") for i in range(n_usv)))}
    rec = McapRecorder(path, scenario=scenario, foxglove=foxglove)
    fed: dict = defaultdict(list)

    def put(key: str, payload: bytes, who: str, t: float) -> None:
        rec.write_sample(key, payload, t, source=source_name(zids.get(who, "")), zid=zids.get(who))

    rec.write_sample(keys.fault_events(), json.dumps({"t_s": 0.0, "phase": "start", "kind": "sensor_drop", "usv": 1, "stream": "sonar"}).encode(), 0.0)
    for k in range(steps + 1):
        t = record_time_s(scenario, 0, sim.time_s)
        for i, msgs in enumerate(sim.sensor_messages_batch(0)):
            for stream in SENSOR_STREAMS:
                if msgs[stream] is not None:
                    put(keys.sensor(i, stream), encode(msgs[stream]), "sim", t)
                    fed[stream].append((i, msgs[stream]))
        truth = sim.truth(0)
        put(keys.truth(), encode(truth), "sim", t)
        put(keys.sim_clock(), encode(Clock(step=k, stamp_s=sim.time_s, episode=0, done=k == steps)), "sim", t)
        rec.write_json(SCENE_TOPIC, "foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA, scene_update(truth, t, scenario.usv_radius), t)
        rec.write_json(COVERAGE_TOPIC, "foxglove.Grid", GRID_SCHEMA, coverage_grid(truth, t, scenario.cell_m), t)
        fed["truth"].append(truth)
        for frame in perception.step_truth(sim):
            i = frame.usv
            put(keys.entities(i), encode(frame), f"perception-{i}", t)
            fed["entities"].append(frame)
            flags = ActionFlag.SHIELD_VETO if (k + i) % 3 == 0 else ActionFlag(0)
            flags |= ActionFlag.FAILSAFE if (i == 2 and k in (4, 5)) else ActionFlag(0)
            put(keys.action(i), encode(Action(usv=i, seq=k, stamp_s=frame.stamp_s, action=1 + k % 8, flags=int(flags), latency_ms=3.0,
                                              bundle="baseline:frontier", q_values=np.zeros(9, np.float32), vetoed=0b110 if flags & ActionFlag.SHIELD_VETO else 0)),  # fmt: skip
                f"policy-{i}", t)
            mode = Mode.FAILSAFE if flags & ActionFlag.FAILSAFE else Mode.COVERAGE
            for out in reporters[i].step(frame, mode=mode, coverage=None, bundle="baseline:frontier"):
                put(keys.beacon(i) if out.kind == "beacon" else keys.status(i), out.frame, "radio", t)  # no source info, as policy-i sends them
                fed[out.kind].append((i, out.frame))
        if k == 4:  # perception-1 restarted: the same process under a new Zenoh id
            zids["perception-1"] = process_zid("perception-1")
        if k == 1:
            put(keys.shore_command(0), encode(ShoreCommand(usv=0, seq=0, stamp_s=sim.time_s, command=1)), "shore", t)
        if k == steps:
            break
        res = sim.step(np.array([[1 + (k + i) % 8 for i in range(n_usv)]]))
        applied = {"step": k, "episode": 0, "actions": [1] * n_usv, "source": ["hold" if (i == 1 and k >= 3) else "policy" for i in range(n_usv)],
                   "reward": float(res.reward_B[0]), "collisions": int(res.collisions_B[0]), "done": False, "truncated": False}  # fmt: skip
        rec.write_json(APPLIED_TOPIC, APPLIED_SCHEMA["title"], APPLIED_SCHEMA, applied, record_time_s(scenario, 0, sim.time_s))
    # what must not be drawn: a forged frame on usv 0's key, a corrupt beacon from the real policy-1
    put(keys.entities(0), encode(fed["entities"][1]), "anonymous", t)
    put(keys.beacon(1), b"\x40" + bytes(9), "radio", t)
    rec.write_sample(keys.beacon(0), fed["beacon"][0][1], t, source=source_name("abc123"), zid="abc123")  # a foreign publisher
    rec.close()
    return {"scenario": scenario, "fed": fed, "recorder": rec}


def test_every_foxglove_view_of_real_sim_output_fits_the_published_schemas(tmp_path):
    run = _record_sim_run(tmp_path / "run.mcap")
    channels = foxglove_channels(tmp_path / "run.mcap")
    assert_complete(channels, 3)
    fed = run["fed"]
    for i in range(3):
        topics = vessel_topics(i)
        assert len(channels[topics["camera"]]) == sum(1 for u, _ in fed["camera"] if u == i)
        assert len(channels[topics["sonar"]]) == sum(1 for u, _ in fed["sonar"] if u == i)
        assert len(channels[topics["tf"]]) == len(channels[topics["location"]]) == len(fed["truth"])
        assert len(channels[topics["entities"]]) == sum(1 for f in fed["entities"] if f.usv == i)  # the forged frame drew nothing
        assert len(channels[topics["shore_location"]]) == sum(1 for u, kind in fed["beacon"] if u == i)  # the corrupt one neither
    for (_, cloud, _), (_, sonar) in zip(channels[vessel_topics(0)["sonar"]], [s for s in fed["sonar"] if s[0] == 0]):
        assert np.array_equal(np.frombuffer(cloud.data, "<f4").reshape(-1, 3), sonar.points)  # the ping itself, in the hull frame
        assert cloud.timestamp.ToNanoseconds() == round(sonar.stamp_s * 1e9)  # stamped with the sample's own time
    truth = fed["truth"][-1]
    _, tf, _ = channels[vessel_topics(2)["tf"]][-1]
    assert (tf.translation.x, tf.translation.y) == pytest.approx(tuple(truth.usv[2, :2]), abs=1e-4)
    assert 2 * math.atan2(tf.rotation.z, tf.rotation.w) == pytest.approx(float(truth.usv[2, 2]), abs=1e-5)
    log = [m.message for _, m, _ in channels["/foxglove/log"]]
    for expected in ("fault start: sensor_drop", "perception-0 is on the bus", "perception-1 is back under a new Zenoh id", "usv 2: failsafe hold", "usv 2: deciding again",
                     "usv 2: mode FAILSAFE", "usv 1: no action in time at step 3", "shore commands usv 0: HOLD",
                     "shield vetoed actions [1, 2]", "no fleet process (none", "no fleet process (unknown, zid abc123) wrote on fleet/fox/usv/0/beacon",
                     "usv 1: undecodable beacon frame"):  # fmt: skip
        assert any(expected in line for line in log), (expected, log)
    assert run["recorder"].views.errors == 0


def test_views_are_placed_on_the_map_through_the_scenarios_geodetic_origin(tmp_path):
    run = _record_sim_run(tmp_path / "run.mcap", steps=2)
    s = run["scenario"]
    truth = run["fed"]["truth"][-1]
    _, fix, _ = foxglove_channels(tmp_path / "run.mcap")[vessel_topics(1)["location"]][-1]
    lat, lon, _ = local_to_geodetic(float(truth.usv[1, 0]), float(truth.usv[1, 1]), s.geo_origin_lat_deg, s.geo_origin_lon_deg)
    assert (fix.latitude, fix.longitude) == pytest.approx((lat, lon), abs=1e-9)
    assert fix.heading == pytest.approx((math.pi / 2 - float(truth.usv[1, 2])) % (2 * math.pi), abs=1e-6)  # clockwise from north


def _enu_to_geodetic_exact(x: float, y: float, lat0: float, lon0: float) -> tuple[float, float]:
    """East/north metres on the tangent plane at the origin -> WGS-84 lat/lon, through ECEF (no approximation)."""
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    p0, l0 = math.radians(lat0), math.radians(lon0)
    n0 = a / math.sqrt(1 - e2 * math.sin(p0) ** 2)
    ecef0 = np.array([n0 * math.cos(p0) * math.cos(l0), n0 * math.cos(p0) * math.sin(l0), n0 * (1 - e2) * math.sin(p0)])
    east = np.array([-math.sin(l0), math.cos(l0), 0.0])
    north = np.array([-math.sin(p0) * math.cos(l0), -math.sin(p0) * math.sin(l0), math.cos(p0)])
    X, Y, Z = ecef0 + x * east + y * north
    lon, p = math.atan2(Y, X), math.hypot(X, Y)
    lat = math.atan2(Z, p * (1 - e2))
    for _ in range(10):
        n = a / math.sqrt(1 - e2 * math.sin(lat) ** 2)
        lat = math.atan2(Z + e2 * n * math.sin(lat), p)
    return math.degrees(lat), math.degrees(lon)


@pytest.mark.parametrize("reach_m, tolerance_m", [(300.0, 0.02), (1000.0, 0.2)])
def test_local_tangent_plane_stays_within_its_documented_error(reach_m, tolerance_m):
    s = make_config("complex")
    r_m = 6371000.0
    for x, y in ((reach_m, 0.0), (0.0, reach_m), (reach_m, reach_m), (-reach_m / 2, reach_m)):
        lat, lon, alt = local_to_geodetic(x, y, s.geo_origin_lat_deg, s.geo_origin_lon_deg, s.geo_origin_alt_m)
        lat_x, lon_x = _enu_to_geodetic_exact(x, y, s.geo_origin_lat_deg, s.geo_origin_lon_deg)
        err_m = r_m * math.hypot(math.radians(lat - lat_x), math.radians(lon - lon_x) * math.cos(math.radians(lat)))
        assert err_m < tolerance_m, (x, y, err_m)
        assert alt == s.geo_origin_alt_m


@pytest.mark.parametrize("override, message", [
    ({"geo_origin_lat_deg": 91.0}, "geo_origin_lat_deg=91.0 must be in [-89, 89]"),
    ({"geo_origin_lon_deg": float("nan")}, "geo_origin_lon_deg=nan must be in [-180, 180]"),
    ({"geo_origin_alt_m": 1e6}, "geo_origin_alt_m=1000000.0 must be in [-500, 9000]"),
])  # fmt: skip
def test_a_bad_geodetic_origin_is_refused_with_its_range(override, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        make_config("complex", **override)


@pytest.mark.parametrize("fmt", ["raw", "png", "jpeg"])
def test_camera_views_carry_the_frame_in_each_format(tmp_path, fmt):
    run = _record_sim_run(tmp_path / "run.mcap", steps=1, n_usv=2, foxglove=FoxgloveConfig(camera_format=fmt))
    channels = foxglove_channels(tmp_path / "run.mcap")
    (_, img, _), (_, cam) = channels[vessel_topics(1)["camera"]][0], [c for c in run["fed"]["camera"] if c[0] == 1][0]
    if fmt == "raw":
        pixels = np.frombuffer(img.data, np.uint8).reshape(64, 64, 3)
    else:
        pixels = cv2.cvtColor(cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    error = np.abs(pixels.astype(int) - cam.image.astype(int)).mean()
    assert error == 0 if fmt != "jpeg" else error < 6, error  # raw and png are exact; jpeg loses a little


def test_a_lighter_recording_leaves_out_only_the_camera_images(tmp_path):
    _record_sim_run(tmp_path / "full.mcap", steps=2, n_usv=2)
    _record_sim_run(tmp_path / "light.mcap", steps=2, n_usv=2, foxglove=FoxgloveConfig(camera_images=False))
    _record_sim_run(tmp_path / "plain.mcap", steps=2, n_usv=2, foxglove=FoxgloveConfig(enabled=False))
    full, light, plain = (set(foxglove_channels(tmp_path / f"{n}.mcap")) for n in ("full", "light", "plain"))
    assert full - light == {vessel_topics(i)["camera"] for i in range(2)}
    assert plain == {SCENE_TOPIC, COVERAGE_TOPIC}  # only the sim's world views, as before the Foxglove channels


# ----------------------------------------------------------------------------- slow: a real fleet


@pytest.mark.slow
def test_a_complex_fleet_recording_validates_channel_for_channel(tmp_path, run_name):
    n_usv, steps = 3, 16
    faults = tmp_path / "faults.yaml"
    faults.write_text("faults:\n  - {at_s: 6, kind: sensor_drop, usv: 1, stream: sonar, duration_s: 8}\n  - {at_s: 10, kind: kill, process: perception-2}\n")
    rec = tmp_path / "run.mcap"
    fleet = FleetRun(
        args=["--mode", "lockstep", "--episodes", "1", "--scenario", "complex", "--n-usv", str(n_usv), "--set", f"episode_steps={steps}",
              "--bundle", "baseline:frontier", "--no-shore", "--faults", str(faults), "--record", str(rec)],  # fmt: skip
        tmp=tmp_path, run=run_name,
    )
    fleet.start()
    assert fleet.wait(420) == 0, fleet.output[-3000:]
    channels = foxglove_channels(rec)
    assert_complete(channels, n_usv)
    for i in range(n_usv):
        assert len(channels[vessel_topics(i)["tf"]]) == steps + 1  # one transform per tick (truth)
        assert len(channels[vessel_topics(i)["camera"]]) >= steps - 2  # 2 % dropouts in the complex harbour
    log = [m.message for _, m, _ in channels["/foxglove/log"]]
    for expected in ("fault start: sensor_drop", "fault end: sensor_drop", "fault start: kill", "process=perception-2",
                     "usv 2: no action in time", "usv 1: alarm SONAR_MISSING", *(f"policy-{i} is on the bus" for i in range(n_usv))):  # fmt: skip
        assert any(expected in line for line in log), (expected, log)
    assert not any("no fleet process" in line for line in log), log  # every sample came from the process that owns its key
