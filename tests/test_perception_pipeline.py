"""The whole per-vessel pipeline on the real simulator: frame layout, batched = single, accuracy, camera ROI."""

import numpy as np
import pytest

from protocol import decode, encode
from protocol.messages import N_TOKENS, NAV_COLUMNS, EntityFrame, StreamFlag, TokenType
from services.perception.camera import CameraPreprocessor, detect_objects
from services.perception.encoders import EncoderConfig, random_bundle
from services.perception.evaluate import DetectionScore, score_frame
from services.perception.pipeline import BatchedPerception, PerceptionPipeline
from services.sim.config import make_config
from services.sim.core import BatchedSim

SMALL = EncoderConfig(resnet_width=8, vision_dim=16, sonar_dim=8, state_dim=8, pointnet_widths=(16, 32), state_hidden=16)


@pytest.fixture(scope="module")
def enc():
    return random_bundle(0, SMALL)


def drive(sim, rng, act):
    change = rng.random(act.shape) < 0.2
    return np.where(change, rng.integers(1, 9, act.shape), act)


def test_frame_has_the_contract_layout_and_survives_the_wire(enc):
    cfg = make_config("simple")
    sim = BatchedSim(cfg, batch=1, seed=3)
    pipe = PerceptionPipeline(0, cfg.n_usv, cfg, enc)
    f = pipe.step(sim.time_s, sim.sensor_messages(0, 0))
    assert f.feature_spec == enc.spec.id == pipe.feature_spec.id
    assert f.features.shape == (enc.spec.total,) and np.isfinite(f.features).all()
    assert f.kinematics.shape == (N_TOKENS, 7) and f.mask[0] and f.types[0] == TokenType.SELF
    assert f.nav.shape == (len(NAV_COLUMNS),) and f.coverage_crop.shape == (16, 16)
    assert f.coverage_crop[8, 8] == 1.0  # own position is covered
    assert decode(encode(f), expect=EntityFrame) == f


def test_dropped_streams_reach_the_flags(enc):
    cfg = make_config("simple")
    sim = BatchedSim(cfg, batch=1, seed=3)
    pipe = PerceptionPipeline(0, cfg.n_usv, cfg, enc)
    msgs = sim.sensor_messages(0, 0)
    pipe.step(0.0, msgs)
    f = pipe.step(2.0, {"nav": None, "camera": None, "sonar": None, "radar": None})
    assert f.flags & StreamFlag.NAV_STALE and f.flags & StreamFlag.RADAR_STALE
    f = pipe.step(4.0, {})
    assert f.flags & StreamFlag.NAV_MISSING and np.isnan(f.stream_stamps_s).all()


def test_batched_perception_equals_single_vessel_pipelines(enc):
    cfg = make_config("complex", n_usv=3, n_obstacles=20)
    sim = BatchedSim(cfg, batch=2, seed=5)
    batched = BatchedPerception(cfg.n_usv, batch=2, cfg=cfg, encoders=enc)
    single = [PerceptionPipeline(i, cfg.n_usv, cfg, enc) for _ in range(2) for i in range(cfg.n_usv)]
    rng, act = np.random.default_rng(0), np.ones((2, cfg.n_usv), np.int64)
    for _ in range(6):
        msgs = [m for b in range(2) for m in sim.sensor_messages_batch(b)]
        fb = batched.step(sim.time_s, msgs)
        fs = [p.step(sim.time_s, m) for p, m in zip(single, msgs)]
        for a, b in zip(fb, fs):
            assert a.usv == b.usv and a.flags == b.flags
            assert np.array_equal(a.kinematics, b.kinematics) and np.array_equal(a.mask, b.mask)
            assert np.allclose(a.features, b.features, atol=1e-5)
        act = drive(sim, rng, act)
        sim.step(act)


def test_obstacles_are_found_in_the_simple_scenario(enc):
    cfg = make_config("simple")
    sim = BatchedSim(cfg, batch=1, seed=777)
    pipes = [PerceptionPipeline(i, cfg.n_usv, cfg, enc) for i in range(cfg.n_usv)]
    rng, act = np.random.default_rng(1), np.full((1, cfg.n_usv), 3, np.int64)
    total = DetectionScore()
    for k in range(30):
        truth = sim.truth(0)
        for i, p in enumerate(pipes):
            f = p.step(sim.time_s, sim.sensor_messages(0, i))
            if k >= 3:
                total.add(score_frame(f, truth))
        act = drive(sim, rng, act)
        sim.step(act)
    s = total.summary()
    assert s["n_truth"] > 20
    assert s["recall"] > 0.8 and s["precision"] > 0.8 and s["pos_rmse_m"] < 2.0
    assert s["teammate_recall"] > 0.7


def test_camera_roi_detector_finds_a_bright_object_ahead():
    from services.sim.sensors import BACKGROUND

    img = np.broadcast_to(BACKGROUND[:, None, :], (64, 64, 3)).astype(np.float32).copy()
    img[22:36, 30:35] = (200, 150, 100)  # a rusty buoy just right of centre
    det = detect_objects(np.clip(img, 0, 255).astype(np.uint8))
    assert len(det) == 1
    assert -0.1 < det[0, 0] < 0.0 and 0.05 < det[0, 1] < 0.15
    blank = detect_objects(np.broadcast_to(BACKGROUND[:, None, :], (64, 64, 3)).astype(np.uint8).copy())
    assert len(blank) == 0


def test_camera_smoothing_averages_recent_frames():
    cam = CameraPreprocessor()
    a = cam.process(np.zeros((64, 64, 3), np.uint8)).image_HW3
    b = cam.process(np.full((64, 64, 3), 200, np.uint8)).image_HW3
    assert a.mean() < b.mean() < 200  # the new frame dominates but the old one still weighs in


def frame_with(rel_xy, types, heading_truth: float):
    """A frame of one vessel at (100, 100) heading `heading_truth`, tokens at `rel_xy`, and its truth."""
    from protocol.messages import Truth
    from services.perception.entities import build_entities

    rel = np.asarray(rel_xy, float).reshape(-1, 2)
    n = len(rel)
    kin, mask, tok = build_entities(rel, np.zeros((n, 2)), np.full(n, 5.0), np.asarray(types, np.uint8), np.ones(n), np.zeros(2), 2.0)
    f = EntityFrame(usv=0, seq=1, stamp_s=0.0, feature_spec="enc-test", flags=0, features=np.zeros(4, np.float32), kinematics=kin, mask=mask, types=tok,
                    nav=np.zeros(len(NAV_COLUMNS), np.float32), coverage_crop=np.zeros((16, 16), np.float32), stream_stamps_s=np.zeros(4),
                    coverage_global=np.zeros((2, 24, 24), np.float32))
    usv = np.array([[100.0, 100.0, heading_truth, 2.5, 0.0, 2.5, 0.0]], np.float32)
    obstacles = np.array([[100.0, 80.0, 5.0, 0.0, 0.0, 1.0], [100.0, 120.0, 5.0, 0.0, 0.0, 1.0]], np.float32)  # 20 m astern, 20 m ahead
    truth = Truth(step=0, stamp_s=0.0, scenario="t", seed=0, usv=usv, obstacles=obstacles, coverage=np.zeros((2, 2), np.uint8), collisions=np.zeros(1, np.uint32), coverage_rate=0.0)
    return f, truth


def test_a_remembered_hazard_behind_the_vessel_scores_like_one_ahead():
    sub = int(TokenType.OBSTACLE_SUBMERGED)
    both = score_frame(*frame_with([[0.0, -20.5], [0.0, 20.3]], [sub, sub], np.pi / 2))
    assert (both.tp, both.fn, both.fp) == (2, 0, 0) and both.tp_by_kind == [0, 2]
    ahead_only = score_frame(*frame_with([[0.0, 20.3]], [sub], np.pi / 2))
    assert (ahead_only.tp, ahead_only.fn) == (1, 1)  # truth behind the vessel is in the truth set
    behind_only = score_frame(*frame_with([[0.0, -20.5]], [sub], np.pi / 2))
    assert (behind_only.tp, behind_only.fn) == (1, 1) and behind_only.matched[0][0] == 0
    assert behind_only.radius_err_by_kind[1] == [0.0]
