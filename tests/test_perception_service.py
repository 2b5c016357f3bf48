"""perception-i over a real Zenoh router: own streams only, frames out, faults survived."""

import time

import numpy as np

from protocol import decode, encode
from protocol.keys import Keys
from protocol.messages import Camera, Clock, EntityFrame, Nav, Radar, Sonar
from services.perception.encoders import EncoderConfig, random_bundle
from services.perception.pipeline import PerceptionPipeline
from services.perception.service import PerceptionService, PerceptionServiceConfig
from services.transport import client_settings

SMALL = EncoderConfig(resnet_width=8, vision_dim=16, sonar_dim=8, state_dim=8, pointnet_widths=(16, 32), state_hidden=16)


def samples(usv: int, step: int, x0: float):
    t = 2.0 * step
    nav = Nav(usv=usv, seq=step, stamp_s=t + 0.03, x=x0 + 2.0 * t, y=50.0, heading=0.0, speed=2.0, vx=2.0, vy=0.0, energy=0.9, gps_valid=True)
    cam = Camera(usv=usv, seq=step, stamp_s=t - 0.02, image=np.full((64, 64, 3), 60, np.uint8))
    radar = Radar(usv=usv, seq=step, stamp_s=t, contacts=np.array([[20.0, 0.2, 4.0]], np.float32))
    sonar = Sonar(usv=usv, seq=step, stamp_s=t + 0.01, points=np.zeros((0, 3), np.float32))
    out = {"nav": nav, "camera": cam, "radar": radar}
    if step % 2 == 0:
        out["sonar"] = sonar
    return out


def wait_for(pred, timeout=10.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_vessel_0_perception_never_receives_vessel_1_streams(zenoh_router, zenoh_client, run_name):
    keys = Keys(run_name)
    pipe = PerceptionPipeline(0, 2, None, random_bundle(0, SMALL))
    svc = PerceptionService(PerceptionServiceConfig(usv=0, run=run_name), pipe, client_settings(zenoh_router))
    seen_keys: list[str] = []
    handle = svc.handle
    svc.handle = lambda key, payload, now: (seen_keys.append(key), handle(key, payload, now))[1]
    frames: list[EntityFrame] = []
    frames_1: list[bytes] = []
    sub = zenoh_client.declare_subscriber(keys.entities(0), lambda s: frames.append(decode(s.payload.to_bytes(), expect=EntityFrame)))
    sub1 = zenoh_client.declare_subscriber(keys.entities(1), lambda s: frames_1.append(s.payload.to_bytes()))
    svc.start()
    try:
        assert wait_for(lambda: any(True for _ in zenoh_client.liveliness().get(keys.alive("perception", 0))), 5)
        pubs = {(u, s): zenoh_client.declare_publisher(keys.sensor(u, s)) for u in (0, 1) for s in ("nav", "camera", "sonar", "radar")}
        time.sleep(0.5)
        for step in range(4):
            for u, x0 in ((0, 10.0), (1, 200.0)):
                for stream, msg in samples(u, step, x0).items():
                    pubs[(u, stream)].put(encode(msg))
            time.sleep(0.15)
        assert wait_for(lambda: len(frames) >= 4)
        assert all(k.startswith(keys.sensors_of(0)[:-1]) or k == "clock" for k in seen_keys)
        assert len(seen_keys) >= 12 and not any("/usv/1/" in k for k in seen_keys)
        assert svc.counters["foreign_vessel"] == 0
        assert [f.seq for f in frames[:4]] == [0, 1, 2, 3]
        assert all(f.usv == 0 and f.nav[0] < 100 for f in frames)  # vessel 0's own nav, never vessel 1's
        assert frames_1 == []  # nobody speaks for vessel 1
    finally:
        svc.stop()
        sub.undeclare()
        sub1.undeclare()


def test_service_survives_malformed_duplicated_out_of_order_and_foreign_frames(zenoh_router, zenoh_client, run_name):
    keys = Keys(run_name)
    pipe = PerceptionPipeline(0, 2, None, random_bundle(0, SMALL))
    svc = PerceptionService(PerceptionServiceConfig(usv=0, run=run_name), pipe, client_settings(zenoh_router))
    frames: list[EntityFrame] = []
    sub = zenoh_client.declare_subscriber(keys.entities(0), lambda s: frames.append(decode(s.payload.to_bytes(), expect=EntityFrame)))
    svc.start()
    try:
        pubs = {s: zenoh_client.declare_publisher(keys.sensor(0, s)) for s in ("nav", "camera", "sonar", "radar")}
        clock = zenoh_client.declare_publisher(keys.sim_clock())
        time.sleep(0.5)
        pubs["nav"].put(b"not a frame")
        pubs["camera"].put(encode(samples(0, 0, 0.0)["nav"]))  # a nav frame on the camera key
        foreign = samples(0, 0, 0.0)["nav"]
        foreign.usv = 1
        pubs["nav"].put(encode(foreign))
        for step in (0, 2, 1, 3):  # step 1 arrives after step 2: out of order
            msgs = samples(0, step, 0.0)
            for stream, msg in msgs.items():
                pubs[stream].put(encode(msg))
                pubs[stream].put(encode(msg))  # duplicated
            time.sleep(0.1)
        clock.put(encode(Clock(step=5, stamp_s=10.0, episode=0, done=False)))  # a tick with no samples at all
        assert wait_for(lambda: svc.counters["frames"] >= 4 and any(f.seq == 5 for f in frames))
        c = svc.counters
        assert c["malformed"] >= 2 and c["foreign_vessel"] == 1 and c["duplicate"] >= 4
        assert c["after_decision"] >= 1  # the out-of-order step 1 came after step 2's decision
        last = next(f for f in frames if f.seq == 5)
        assert last.flags & 0x0F  # nothing arrived for step 5: streams flagged missing or stale
        assert svc._thread.is_alive()
    finally:
        svc.stop()
        sub.undeclare()


def test_service_process_runs_the_shipped_bundle_and_exits_cleanly_on_sigterm(zenoh_router, zenoh_client, run_name):
    import signal
    import subprocess
    import sys

    keys = Keys(run_name)
    frames: list[EntityFrame] = []
    sub = zenoh_client.declare_subscriber(keys.entities(0), lambda s: frames.append(decode(s.payload.to_bytes(), expect=EntityFrame)))
    proc = subprocess.Popen([sys.executable, "-m", "services.perception", "--usv", "0", "--scenario", "simple", "--router", zenoh_router, "--run", run_name],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        assert wait_for(lambda: any(True for _ in zenoh_client.liveliness().get(keys.alive("perception", 0))), 60)
        pubs = {s: zenoh_client.declare_publisher(keys.sensor(0, s)) for s in ("nav", "camera", "sonar", "radar")}
        time.sleep(0.3)
        for step in range(2):
            for stream, msg in samples(0, step, 10.0).items():
                pubs[stream].put(encode(msg))
            time.sleep(0.2)
        assert wait_for(lambda: len(frames) >= 2, 20)
        from services.perception.encoders import load_encoder_bundle

        shipped = load_encoder_bundle().spec
        assert frames[0].feature_spec == shipped.id and frames[0].features.shape == (shipped.total,)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sub.undeclare()


def test_a_step_waits_for_sonar_only_where_this_vessels_phase_pings(zenoh_router, zenoh_client, run_name):
    # Vessel 1 of a staggered fleet pings on odd steps (`sensor_phase`): its even steps are decided as soon as nav,
    # camera and radar are in, its odd ones wait (here: a 5 s grace) for the sonar.
    from services.sim.config import make_config, sensor_phase

    keys = Keys(run_name)
    phase = sensor_phase(make_config("complex", n_usv=2), "sonar", 1)
    assert phase == 1
    pipe = PerceptionPipeline(1, 2, None, random_bundle(0, SMALL))
    svc = PerceptionService(PerceptionServiceConfig(usv=1, run=run_name, grace_s=5.0, sonar_phase=phase), pipe, client_settings(zenoh_router))
    frames: list[EntityFrame] = []
    sub = zenoh_client.declare_subscriber(keys.entities(1), lambda s: frames.append(decode(s.payload.to_bytes(), expect=EntityFrame)))
    svc.start()
    try:
        pubs = {s: zenoh_client.declare_publisher(keys.sensor(1, s)) for s in ("nav", "camera", "sonar", "radar")}
        time.sleep(0.5)
        for step in (0, 1):
            for stream, msg in samples(1, step, 10.0).items():
                if stream != "sonar":
                    pubs[stream].put(encode(msg))
        assert wait_for(lambda: len(frames) >= 1, 3.0) and frames[0].seq == 0  # step 0: no sonar due, decided at once
        time.sleep(1.0)
        assert len(frames) == 1  # step 1 waits for its sonar
        pubs["sonar"].put(encode(Sonar(usv=1, seq=0, stamp_s=2.01, points=np.zeros((0, 3), np.float32))))
        assert wait_for(lambda: len(frames) >= 2, 3.0) and frames[1].seq == 1
    finally:
        svc.stop()
        sub.undeclare()
