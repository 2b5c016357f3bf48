"""The sim as a Zenoh service: lockstep with a test client, failsafe, sensor faults, MCAP recording."""

from __future__ import annotations

import json
import threading
import time

import jsonschema
import numpy as np
import zenoh
from mcap.reader import make_reader

from protocol import decode, encode
from protocol.keys import Keys
from protocol.messages import Action, Clock, Nav, Truth
from services.sim.config import make_config
from services.sim.lockstep import ActionBook, SensorFaults
from services.sim.recording import SOURCE_KEY
from services.sim.service import SimService, SimServiceConfig
from services.transport import ZenohSettings, client_settings, open_session, process_zid

N = 2
STEPS = 6


def _scenario():
    return make_config("simple", n_usv=N, n_obstacles=3, episode_steps=STEPS)


def _start(zenoh_router, run_name, **kw) -> tuple[SimService, threading.Thread, threading.Event, list]:
    svc = SimService(_scenario(), SimServiceConfig(run=run_name, episodes=1, **kw), client_settings(zenoh_router))
    stop = threading.Event()
    out: list = []
    svc.start()
    th = threading.Thread(target=lambda: out.extend(svc.run(stop)), daemon=True)
    return svc, th, stop, out


def test_lockstep_advances_on_every_vessels_action(zenoh_router, zenoh_client, run_name):
    keys = Keys(run_name)
    clocks = zenoh_client.declare_subscriber(keys.sim_clock(), zenoh.handlers.FifoChannel(64))
    navs = zenoh_client.declare_subscriber(keys.sensor(1, "nav"), zenoh.handlers.FifoChannel(64))
    truths = zenoh_client.declare_subscriber(keys.truth(), zenoh.handlers.FifoChannel(64))
    pubs = [zenoh_client.declare_publisher(keys.action(i)) for i in range(N)]
    alive = zenoh_client.liveliness().declare_subscriber(keys.alive("sim"), zenoh.handlers.FifoChannel(8))
    time.sleep(0.3)
    svc, th, stop, results = _start(zenoh_router, run_name, deadline_s=10.0)
    try:
        th.start()
        assert alive.recv().kind == zenoh.SampleKind.PUT
        seen = []
        t0 = time.monotonic()
        while True:
            clock = decode(clocks.recv().payload.to_bytes(), expect=Clock)
            seen.append(clock.step)
            if clock.done:
                break
            for i, pub in enumerate(pubs):  # vessel 0 east, vessel 1 north; seq = the tick
                pub.put(encode(Action(usv=i, seq=clock.step, stamp_s=clock.stamp_s, action=1 if i == 0 else 3, flags=0, latency_ms=1.0, bundle="test", q_values=np.zeros(9, np.float32))))
        th.join(timeout=10)
        # ticks were paced by our actions, far faster than the 10 s deadline
        assert seen == list(range(STEPS + 1)) and time.monotonic() - t0 < 5.0
        assert results and results[0]["actions_on_time"] == N * STEPS and results[0]["failsafe_holds"] == 0
        nav = [decode(navs.recv().payload.to_bytes(), expect=Nav) for _ in range(STEPS + 1)]
        assert [n.usv for n in nav] == [1] * (STEPS + 1) and nav[-1].y > nav[0].y + 5  # vessel 1 went north
        truth = [decode(truths.recv().payload.to_bytes(), expect=Truth) for _ in range(STEPS + 1)]
        assert truth[-1].usv[0, 0] > truth[0].usv[0, 0] + 5  # vessel 0 went east
    finally:
        stop.set()
        th.join(timeout=5)
        svc.close()
        for ent in (clocks, navs, truths, alive, *pubs):
            ent.undeclare()


def test_missing_actions_hit_the_deadline_and_failsafe(zenoh_router, run_name, tmp_path):
    svc, th, stop, results = _start(zenoh_router, run_name, deadline_s=0.05, record=str(tmp_path / "run.mcap"))
    try:
        th.start()
        th.join(timeout=90)  # generous: the machine may be loaded (nothing here waits on wall time but the deadline)
        assert not th.is_alive(), "the sim service did not finish its steps"
        assert results[0]["actions_missing"] == N * STEPS
        assert results[0]["failsafe_holds"] == N * (STEPS - 1)  # first miss keeps the last command
    finally:
        stop.set()
        svc.close()
    with open(tmp_path / "run.mcap", "rb") as f:
        reader = make_reader(f)
        topics: dict[str, int] = {}
        schemas = set()
        for schema, channel, message in reader.iter_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            if channel.message_encoding == "protobuf":  # a Foxglove view: tests/test_recording_foxglove.py checks those
                schemas.add(schema.name)
                continue
            obj = json.loads(message.data)
            if schema is not None:
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
                if schema.name not in schemas:  # every message kind fits its schema
                    jsonschema.validate(obj, json.loads(schema.data))
                schemas.add(schema.name)
            if channel.topic.endswith("/sim/truth"):
                assert obj["_type"] == "truth" and obj["usv"]["shape"] == [N, 7]
    keys = Keys(run_name)
    assert topics[keys.truth()] == STEPS + 1 and topics[keys.sim_clock()] == STEPS + 1
    assert topics[keys.sensor(0, "camera")] == STEPS + 1 and topics["/foxglove/scene"] == STEPS + 1
    assert topics["/foxglove/coverage"] == STEPS + 1
    assert {"usv_fleet.nav", "usv_fleet.camera", "usv_fleet.truth", "foxglove.SceneUpdate", "foxglove.Grid", "usv_fleet.global_state"} <= schemas


def test_action_book_failsafe_keeps_last_command_once_then_holds():
    book = ActionBook(2)
    assert book.offer(0, 5, 3, tick=5) and book.offer(1, 5, 7, tick=5) and book.complete()
    assert book.resolve()[0].tolist() == [3, 7]
    assert not book.offer(1, 4, 2, tick=6)  # late: for a past tick
    book.offer(0, 6, 4, tick=6)
    a, fs = book.resolve()
    assert a.tolist() == [4, 7] and fs.tolist() == [False, False]  # vessel 1 keeps its last command
    a, fs = book.resolve()
    assert a.tolist() == [4, 0] and fs.tolist() == [False, True]  # then holds
    assert book.counts["late"] == 1 and not book.offer(5, 7, 1, tick=7) and book.counts["invalid"] == 1
    assert not book.offer(1, 7, 3, tick=7, key_usv=0) and book.counts["forged"] == 1 and book.received == {}  # usv 0's key never steers usv 1


def test_sensor_faults_drop_and_delay_a_stream():
    f = SensorFaults()
    f.command(json.dumps({"phase": "start", "kind": "sensor_drop", "usv": 1, "stream": "sonar", "duration_s": 10}))
    f.command(json.dumps({"phase": "start", "kind": "sensor_delay", "usv": 0, "stream": "camera", "delay_s": 3.0}))
    assert f.filter(0.0, 1, "sonar", "ping") is None and f.filter(0.0, 1, "nav", "fix") == "fix"
    assert f.filter(0.0, 0, "camera", "frame") is None
    assert f.due(2.0) == [] and f.due(4.0) == [(0, "camera", "frame")]
    f.command(json.dumps({"phase": "end", "kind": "sensor_drop", "usv": 1, "stream": "sonar"}))
    assert f.filter(4.0, 1, "sonar", "ping") == "ping"
    f.command("{not json")
    assert f.errors and "refused" in f.errors[0]


def test_realtime_ticks_on_the_wall_clock_and_holds_silent_vessels(zenoh_router, zenoh_client, run_name):
    keys = Keys(run_name)
    clocks = zenoh_client.declare_subscriber(keys.sim_clock(), zenoh.handlers.FifoChannel(64))
    pub = zenoh_client.declare_publisher(keys.action(0))
    time.sleep(0.3)
    svc, th, stop, results = _start(zenoh_router, run_name, mode="realtime", rate=10.0)
    try:
        th.start()
        stamps = []
        while True:
            clock = decode(clocks.recv().payload.to_bytes(), expect=Clock)
            stamps.append(time.monotonic())
            if clock.step == 0:  # vessel 0 acts once, for tick 0 only; vessel 1 never
                pub.put(encode(Action(usv=0, seq=0, stamp_s=0.0, action=1, flags=0, latency_ms=1.0, bundle="t", q_values=np.zeros(9, np.float32))))
            if clock.done:
                break
        th.join(timeout=10)
        gaps = np.diff(stamps)
        assert abs(np.median(gaps) - 0.1) < 0.03  # 10 steps per wall second
        r = results[0]
        on_time = r["actions_on_time"]  # 1, unless a loaded machine delivered it after the 100 ms tick
        assert on_time in (0, 1) and r["actions_missing"] == N * STEPS - on_time
        # a commanded vessel keeps its command one more tick, then holds; a silent one holds from its 2nd miss
        assert r["failsafe_holds"] == (STEPS - 1 - on_time) + (STEPS - 1)
    finally:
        stop.set()
        th.join(timeout=5)
        svc.close()
        clocks.undeclare()
        pub.undeclare()


def test_lockstep_waits_only_for_live_policies(zenoh_router, zenoh_client, run_name):
    keys = Keys(run_name)
    token = zenoh_client.liveliness().declare_token(keys.alive("policy", 0))  # vessel 1's policy never shows up
    clocks = zenoh_client.declare_subscriber(keys.sim_clock(), zenoh.handlers.FifoChannel(64))
    pub = zenoh_client.declare_publisher(keys.action(0))
    time.sleep(0.3)
    svc, th, stop, results = _start(zenoh_router, run_name, deadline_s=10.0)
    try:
        th.start()
        t0 = time.monotonic()
        while True:
            clock = decode(clocks.recv().payload.to_bytes(), expect=Clock)
            if clock.done:
                break
            pub.put(encode(Action(usv=0, seq=clock.step, stamp_s=clock.stamp_s, action=3, flags=0, latency_ms=1.0, bundle="t", q_values=np.zeros(9, np.float32))))
        th.join(timeout=10)
        assert time.monotonic() - t0 < 5.0  # never sat out a 10 s deadline for the absent vessel
        assert results[0]["actions_on_time"] == STEPS and results[0]["failsafe_holds"] == STEPS - 1
    finally:
        stop.set()
        th.join(timeout=5)
        svc.close()
        for ent in (token, clocks, pub):
            ent.undeclare()


def test_an_action_for_another_vessel_on_a_vessels_key_is_refused(zenoh_router, zenoh_client, run_name):
    keys = Keys(run_name)
    clocks = zenoh_client.declare_subscriber(keys.sim_clock(), zenoh.handlers.FifoChannel(64))
    truths = zenoh_client.declare_subscriber(keys.truth(), zenoh.handlers.FifoChannel(64))
    on_0 = zenoh_client.declare_publisher(keys.action(0))
    time.sleep(0.3)
    svc, th, stop, results = _start(zenoh_router, run_name, deadline_s=0.3)
    try:
        th.start()
        while not (clock := decode(clocks.recv().payload.to_bytes(), expect=Clock)).done:
            # someone on vessel 0's key tries to send vessel 1 north
            on_0.put(encode(Action(usv=1, seq=clock.step, stamp_s=clock.stamp_s, action=3, flags=0, latency_ms=1.0, bundle="x", q_values=np.zeros(9, np.float32))))
        th.join(timeout=30)
        r = results[0]
        assert r["actions_forged"] == STEPS and r["actions_on_time"] == 0 and r["failsafe_holds"] == N * (STEPS - 1)
        truth = [decode(truths.recv().payload.to_bytes(), expect=Truth) for _ in range(STEPS + 1)]
        assert abs(truth[-1].usv[1, 1] - truth[0].usv[1, 1]) < 1.0  # vessel 1 held station
    finally:
        stop.set()
        th.join(timeout=5)
        svc.close()
        for ent in (clocks, truths, on_0):
            ent.undeclare()


def test_the_recording_names_the_publisher_of_every_sample(zenoh_router, run_name, tmp_path):
    """Each channel says which fleet process published it (from the Zenoh source id): the sim's own samples,
    perception-0's frames, and anything else on the same key in a channel of its own."""
    from protocol.codec import to_json
    from tests.policy_frames import make_frame

    keys = Keys(run_name)
    sessions = {name: open_session(ZenohSettings(connect=(zenoh_router,), extra={"id": json.dumps(process_zid(name))})) for name in ("perception-0", "perception-1")}
    sessions["anonymous"] = open_session(client_settings(zenoh_router))
    svc, th, stop, _ = _start(zenoh_router, run_name, deadline_s=0.05, record=str(tmp_path / "run.mcap"))
    try:
        time.sleep(0.5)
        for name, s in sessions.items():
            pub = s.declare_publisher(keys.entities(0))
            time.sleep(0.2)
            frame = encode(make_frame(usv=0, seq=0, seed=len(name)))
            if name == "anonymous":
                pub.put(frame)  # no source info: not a fleet service
            else:
                pub.put(frame, source_info=zenoh.SourceInfo(pub.id, 1))
        time.sleep(0.3)
        th.start()
        th.join(timeout=90)
        assert not th.is_alive()
    finally:
        stop.set()
        svc.close()
        for s in sessions.values():
            s.close()
    sources: dict[str, set[str]] = {}
    frames: dict[str, dict] = {}
    with open(tmp_path / "run.mcap", "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            sources.setdefault(channel.topic, set()).add(channel.metadata.get(SOURCE_KEY))
            if channel.topic == keys.entities(0):
                frames[channel.metadata[SOURCE_KEY]] = json.loads(message.data)
    assert sources[keys.entities(0)] == {"perception-0", "perception-1", "none"}
    assert frames["perception-0"] == to_json(make_frame(usv=0, seq=0, seed=len("perception-0")))
    for topic in (keys.sim_clock(), keys.truth(), keys.sensor(1, "nav"), "sim/applied", "sim/state", "/foxglove/scene"):
        assert sources[topic] == {"sim"}, topic
