"""Transition shards: round trip, and every kind of damage is skipped with a count, the rest kept."""

from __future__ import annotations

import ast
import dataclasses
import json
import logging
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from protocol.codec import encode, json_schema, to_json
from protocol.messages import GLOBAL_CHANNELS, N_KIN, N_TOKENS, TransitionRecord
from services.mixer_trainer.replay import NStepAccumulator, ReplayBuffer
from services.mixer_trainer.shards import (
    MESSAGE_ENCODING,
    SCHEMA_NAME,
    ShardReport,
    ShardWriter,
    read_shard,
    read_shards,
)
from services.mixer_trainer.transitions import FRAME, NEXT, TransitionShape, is_demo_bundle, record_to_step


def make_record(i: int, n: int = 3, f: int = 8, s: int = 5) -> TransitionRecord:
    rng = np.random.default_rng(i)
    return TransitionRecord(
        episode=i // 10, step=i % 10, bundle="test@1", feature_spec="fs-test", reward=float(i) * 0.5,
        done=i % 10 == 9, truncated=False, actions=rng.integers(0, 9, n).astype(np.uint8),
        obs_features=rng.normal(size=(n, f)).astype(np.float32),
        obs_kinematics=rng.normal(size=(n, N_TOKENS, N_KIN)).astype(np.float32),
        obs_mask=rng.random((n, N_TOKENS)) > 0.5, obs_flags=np.zeros(n, np.uint16),
        obs_crop=rng.random((n, 4, 4)).astype(np.float32), state=rng.normal(size=s).astype(np.float32),
        next_features=rng.normal(size=(n, f)).astype(np.float32),
        next_kinematics=rng.normal(size=(n, N_TOKENS, N_KIN)).astype(np.float32),
        next_mask=rng.random((n, N_TOKENS)) > 0.5, next_flags=np.ones(n, np.uint16),
        next_crop=rng.random((n, 4, 4)).astype(np.float32), next_state=rng.normal(size=s).astype(np.float32),
        obs_global=rng.random((n, GLOBAL_CHANNELS, 3, 3)).astype(np.float32), next_global=rng.random((n, GLOBAL_CHANNELS, 3, 3)).astype(np.float32),
            obs_last=rng.integers(0, 10, n).astype(np.uint8), next_last=rng.integers(0, 9, n).astype(np.uint8),
            obs_advice=rng.integers(0, 10, n).astype(np.uint8), next_advice=rng.integers(0, 10, n).astype(np.uint8),
    )


def write_shard(path, n=20):
    with ShardWriter(path, metadata={"scenario": "simple"}) as w:
        for i in range(n):
            w.write(make_record(i))
    return [make_record(i) for i in range(n)]


def steps(records):
    return [(r.episode, r.step) for r in records]


def test_shard_round_trip_keeps_every_record(tmp_path):
    want = write_shard(tmp_path / "a.mcap")
    report = ShardReport()
    got = list(read_shard(tmp_path / "a.mcap", report))
    assert got == want
    assert report.records == 20 and report.skipped == 0 and report.truncated_files == 0


def test_shard_is_a_valid_mcap_with_json_schema_channel(tmp_path):
    from mcap.reader import make_reader

    write_shard(tmp_path / "a.mcap", n=3)
    with open(tmp_path / "a.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        (channel,) = summary.channels.values()
        schema = summary.schemas[channel.schema_id]
        assert (schema.name, schema.encoding, channel.message_encoding) == (SCHEMA_NAME, "jsonschema", MESSAGE_ENCODING)
        assert json.loads(schema.data) == json_schema(TransitionRecord)
        assert summary.statistics.message_count == 3


def test_truncated_shard_keeps_records_before_the_cut(tmp_path, caplog):
    write_shard(tmp_path / "a.mcap")
    data = (tmp_path / "a.mcap").read_bytes()
    frame_12 = encode(make_record(12))
    cut = data.index(frame_12) + len(frame_12) // 2  # the writer died inside record 12
    (tmp_path / "cut.mcap").write_bytes(data[:cut])
    report = ShardReport()
    with caplog.at_level(logging.WARNING):
        got = list(read_shard(tmp_path / "cut.mcap", report))
    assert steps(got) == steps(make_record(i) for i in range(12))
    assert report.truncated_files == 1 and report.corrupt == 0
    assert "killed writer" in caplog.text


def test_truncated_at_every_offset_never_raises(tmp_path):
    write_shard(tmp_path / "a.mcap", n=4)
    data = (tmp_path / "a.mcap").read_bytes()
    for cut in range(0, len(data), 97):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        report = ShardReport()
        got = list(read_shard(tmp_path / "cut.mcap", report))
        assert got == [make_record(i) for i in range(len(got))]


def test_killed_writer_shard_is_readable(tmp_path):
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import os, signal
        from tests.test_trainer_shards import make_record
        from services.mixer_trainer.shards import ShardWriter
        w = ShardWriter({str(path)!r})
        for i in range(30):
            w.write(make_record(i))
        w.flush()
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=str(Path(__file__).parents[1]))
    assert proc.returncode == -9
    report = ShardReport()
    got = list(read_shard(path, report))
    assert got == [make_record(i) for i in range(30)]
    assert report.truncated_files == 1


def _raw_shard(path, channels):
    """channels: list of (schema name, schema version, message encoding, list of payload bytes)."""
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.NONE, use_chunking=False)
        w.start()
        for name, version, enc, payloads in channels:
            schema = json_schema(TransitionRecord)
            schema["properties"]["_version"]["const"] = version
            sid = w.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
            cid = w.register_channel(topic="/transitions", message_encoding=enc, schema_id=sid)
            for k, p in enumerate(payloads):
                w.add_message(cid, log_time=k, data=p, publish_time=k)
        w.finish()


def _as_version(frame: bytes, version: int) -> bytes:
    return frame[:3] + bytes([version]) + frame[4:]


def test_unknown_schema_version_is_skipped_and_counted(tmp_path, caplog):
    now, later = TransitionRecord.VERSION, TransitionRecord.VERSION + 1
    v1 = [encode(make_record(i)) for i in range(5)]
    v2 = [_as_version(encode(make_record(i)), later) for i in range(5, 9)]
    _raw_shard(tmp_path / "v.mcap", [(SCHEMA_NAME, later, MESSAGE_ENCODING, v2), (SCHEMA_NAME, now, MESSAGE_ENCODING, v1)])
    report = ShardReport()
    with caplog.at_level(logging.WARNING):
        got = list(read_shard(tmp_path / "v.mcap", report))
    assert got == [make_record(i) for i in range(5)]
    assert report.unknown_version == 4
    assert f"schema version {later}" in caplog.text


def test_frame_of_unknown_version_inside_a_current_channel_is_skipped(tmp_path):
    frames = [encode(make_record(i)) for i in range(4)]
    frames[2] = _as_version(frames[2], 7)
    _raw_shard(tmp_path / "v.mcap", [(SCHEMA_NAME, TransitionRecord.VERSION, MESSAGE_ENCODING, frames)])
    report = ShardReport()
    got = list(read_shard(tmp_path / "v.mcap", report))
    assert steps(got) == steps(make_record(i) for i in (0, 1, 3))
    assert report.unknown_version == 1 and report.corrupt == 0


def test_corrupt_record_payload_is_skipped_and_the_rest_kept(tmp_path, caplog):
    write_shard(tmp_path / "a.mcap")
    data = bytearray((tmp_path / "a.mcap").read_bytes())
    at = bytes(data).index(encode(make_record(7))) + 200
    data[at] ^= 0xFF
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    report = ShardReport()
    with caplog.at_level(logging.WARNING):
        got = list(read_shard(tmp_path / "bad.mcap", report))
    assert steps(got) == steps(make_record(i) for i in range(20) if i != 7)
    assert report.corrupt == 1 and report.truncated_files == 0
    assert "CRC" in caplog.text


def test_corrupt_mcap_record_length_resynchronises_on_next_record(tmp_path):
    write_shard(tmp_path / "a.mcap")
    data = bytearray((tmp_path / "a.mcap").read_bytes())
    for k, bogus in ((5, 2**40), (11, 100)):  # one huge length, one too small: both break the framing
        frame_at = bytes(data).index(encode(make_record(k)))
        length_at = frame_at - 30  # opcode(1) | length(8) | channel(2) | seq(4) | log(8) | publish(8) | frame
        data[length_at : length_at + 8] = bogus.to_bytes(8, "little")
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    report = ShardReport()
    got = list(read_shard(tmp_path / "bad.mcap", report))
    assert steps(got) == steps(make_record(i) for i in range(20) if i not in (5, 11))
    assert report.corrupt == 2


def test_foreign_channel_is_skipped_and_json_channel_is_read(tmp_path):
    json_frames = [json.dumps(to_json(make_record(i))).encode() for i in range(3)]
    _raw_shard(
        tmp_path / "m.mcap",
        [("foxglove.LocationFix", 1, "json", [b"{}", b"{}"]), (SCHEMA_NAME, TransitionRecord.VERSION, "json", json_frames)],
    )
    report = ShardReport()
    got = list(read_shards([tmp_path], report))
    assert got == [make_record(i) for i in range(3)]
    assert report.foreign == 2 and report.files == 1


def test_a_shard_record_fills_exactly_the_replays_columns(tmp_path):
    write_shard(tmp_path / "a.mcap", n=10)
    shape = TransitionShape(n_agents=3, feature_dim=8, state_dim=5, crop_size=4, global_size=3)
    buf, acc = ReplayBuffer(shape, capacity=10), NStepAccumulator(n_envs=1, n_step=3, gamma=0.9)
    for rec in read_shard(tmp_path / "a.mcap"):
        rows = acc.push(record_to_step(rec))
        if rows:
            assert set(rows) == set(shape.columns())
            assert {k: v.shape[1:] for k, v in rows.items()} == {k: s for k, (s, _) in shape.columns().items()}
            buf.add(rows)
    assert len(buf) == 10  # the last record is terminal: every start of the episode became a row
    record_frame_fields = {col.record for col in FRAME.values()} | {NEXT + name for name in FRAME}
    assert record_frame_fields <= {f.name for f in dataclasses.fields(TransitionRecord)}


def test_a_record_is_a_demonstration_iff_its_policy_tag_starts_with_baseline():
    for tag, demo in [("baseline:frontier", True), ("training:run", False), ("live", False), ("ggt-qmix@baseline:x", False)]:
        rec = dataclasses.replace(make_record(0), bundle=tag)
        assert is_demo_bundle(tag) == demo and record_to_step(rec)["demo"].tolist() == [demo]


def test_trainer_modules_import_each_other_without_a_cycle():
    package = Path(__file__).resolve().parents[1] / "services" / "mixer_trainer"
    graph = {}
    for path in package.glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):  # lazy imports inside functions count too
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("services.mixer_trainer."):
                deps.add(node.module.split(".")[2])
        graph[path.stem] = deps - {path.stem}
    done: set[str] = set()

    def visit(mod: str, chain: tuple[str, ...]) -> None:
        assert mod not in chain, f"import cycle: {' -> '.join((*chain, mod))}"
        if mod not in done:
            for dep in graph.get(mod, ()):
                visit(dep, (*chain, mod))
            done.add(mod)

    for mod in graph:
        visit(mod, ())


# ----------------------------------------------------------------------------- live recordings: who published what

LIVE_N, LIVE_STEPS = 2, 4


def _live_recording(path, named: bool):
    """A fleet recording of LIVE_STEPS steps (the recorder's own writer when `named`; else the layout recordings
    had before publishers were named), with a forged entity frame for usv 0 after every real one and a forged action."""
    from mcap.writer import Writer as McapWriter

    from protocol.keys import Keys
    from protocol.messages import Action
    from services.mixer_trainer.live import APPLIED_TOPIC, STATE_TOPIC
    from services.sim.recording import McapRecorder
    from tests.policy_frames import make_frame

    keys = Keys("rec")
    real = {(i, k): make_frame(usv=i, seq=k, seed=10 * k + i, xy=(60.0 + 25.0 * k, 100.0 + 60.0 * i)) for i in range(LIVE_N) for k in range(LIVE_STEPS + 1)}
    messages = []  # (topic, source, JSON)
    for k in range(LIVE_STEPS + 1):
        messages.append((STATE_TOPIC, "sim", {"step": k, "episode": 0, "state": [float(k)] * 3}))
        for i in range(LIVE_N):
            messages.append((keys.entities(i), f"perception-{i}", to_json(real[(i, k)])))
        messages.append((keys.entities(0), "unknown", to_json(make_frame(usv=0, seq=k, seed=999))))  # same key, same step
        action = Action(usv=1, seq=k, stamp_s=2.0 * k, action=1, flags=0, latency_ms=1.0, bundle="evil@1", q_values=np.zeros(9, np.float32))
        messages.append((keys.action(1), "policy-0", to_json(action)))  # another vessel's process on usv 1's key
        if k < LIVE_STEPS:
            applied = {"step": k, "episode": 0, "actions": [1, 2], "source": ["policy", "policy"], "reward": 0.5, "collisions": 0,
                       "done": k == LIVE_STEPS - 1, "truncated": False}  # fmt: skip
            messages.append((APPLIED_TOPIC, "sim", applied))
    if named:
        rec = McapRecorder(path)
        for n, (topic, source, obj) in enumerate(messages):
            rec.write_json(topic, "", None, obj, float(n), source=source)
        rec.close()
    else:
        with open(path, "wb") as f:
            w = McapWriter(f)
            w.start()
            channels = {}
            for n, (topic, _, obj) in enumerate(messages):
                if topic not in channels:
                    channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=0)
                w.add_message(channels[topic], log_time=n, data=json.dumps(obj).encode(), publish_time=n)
            w.finish()
    return real


def test_live_recording_takes_frames_and_actions_only_from_the_vessels_own_services(tmp_path, caplog):
    from services.mixer_trainer.live import transitions_from_recording

    real = _live_recording(tmp_path / "run.mcap", named=True)
    report = ShardReport()
    with caplog.at_level(logging.WARNING):
        got = list(transitions_from_recording(tmp_path / "run.mcap", report))
    assert [r.step for r in got] == list(range(LIVE_STEPS))
    for r in got:  # vessel 0's features are its perception's, never the forged frame published after it
        assert np.array_equal(r.obs_features[0], real[(0, r.step)].features) and np.array_equal(r.next_features[0], real[(0, r.step + 1)].features)
        assert r.bundle != "evil@1"
    assert report.foreign_source == 2 * (LIVE_STEPS + 1) and report.incomplete == 0
    assert "not 'perception-0'" in caplog.text


def test_a_recording_without_publisher_names_is_refused_unless_asked_for(tmp_path, caplog):
    from services.mixer_trainer.live import transitions_from_recording

    _live_recording(tmp_path / "old.mcap", named=False)
    report = ShardReport()
    with caplog.at_level(logging.WARNING):
        assert list(read_shards([tmp_path / "old.mcap"], report)) == []
    assert report.records == 0 and report.foreign_source == 5 * (LIVE_STEPS + 1) + LIVE_STEPS  # every message a transition is built from
    assert "allow_unattributed=True" in caplog.text
    trusting = ShardReport()
    assert len(list(transitions_from_recording(tmp_path / "old.mcap", trusting, allow_unattributed=True))) == LIVE_STEPS
    assert trusting.foreign_source == 0


def test_a_live_recording_gets_the_advice_its_vessels_read_computed_again(tmp_path):
    """A recording does not carry a planner's advice: read with an advisor, each record's two sides hold what that
    planner says on the frames fed in step order; without one, `NO_ACTION`."""
    from protocol.actions import NO_ACTION
    from services.mixer_trainer.live import transitions_from_recording
    from services.policy.baselines import make_advisor
    from services.sim.config import make_config

    real = _live_recording(tmp_path / "run.mcap", named=True)
    cfg = make_config("complex", n_usv=LIVE_N)
    reference = make_advisor("frontier", cfg)
    want = [reference.decide([real[(i, k)] for i in range(LIVE_N)]).tolist() for k in range(LIVE_STEPS + 1)]
    got = list(transitions_from_recording(tmp_path / "run.mcap", ShardReport(), advisor=make_advisor("frontier", cfg)))
    assert [r.obs_advice.tolist() for r in got] == want[:LIVE_STEPS]
    assert [r.next_advice.tolist() for r in got] == want[1:]
    plain = list(transitions_from_recording(tmp_path / "run.mcap", ShardReport()))
    assert all((r.obs_advice == NO_ACTION).all() and (r.next_advice == NO_ACTION).all() for r in plain)
