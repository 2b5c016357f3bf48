"""Pretraining: auxiliary labels from truth, and a tiny end-to-end run that writes a loadable bundle."""

import json

import numpy as np

from protocol.messages import Truth
from services.perception.encoders import load_encoder_bundle
from services.perception.pretrain import TARGET_RANGE_M, PretrainConfig, aux_targets, pretrain
from services.sim.config import make_config


def truth_with(obstacles):
    usv = np.array([[100.0, 100.0, 0.0, 2.0, 2.0, 0.0, 0.0], [150.0, 150.0, 0.0, 0.0, 0.0, 0.0, 0.0]], np.float32)
    return Truth(step=0, stamp_s=0.0, scenario="complex", seed=0, usv=usv, obstacles=np.asarray(obstacles, np.float32).reshape(-1, 6),
                 coverage=np.zeros((60, 60), np.uint8), collisions=np.zeros(2, np.uint32), coverage_rate=0.0)


def test_an_obstacle_dead_ahead_fills_the_middle_sectors():
    cfg = make_config("complex")
    t = aux_targets(truth_with([[120.0, 100.0, 4.0, 0.0, 0.0, 0.0]]), 0, cfg)
    assert t["v_occ"][3] == 1 and t["v_occ"][4] == 1 and t["v_occ"][0] == 0 and t["v_occ"][7] == 0
    assert np.isclose(t["v_rng"][3], 16.0 / TARGET_RANGE_M)
    assert t["s_occ"][3] == 1 and t["s_sub"].sum() == 0


def test_a_submerged_obstacle_is_sonar_only():
    cfg = make_config("complex")
    t = aux_targets(truth_with([[120.0, 100.0, 4.0, 0.0, 0.0, 1.0]]), 0, cfg)
    assert t["v_occ"].sum() == 0 and t["s_sub"][3] == 1 and t["s_occ"][3] == 1


def test_tiny_pretraining_run_writes_a_loadable_bundle_with_card_and_plot(tmp_path):
    cfg = PretrainConfig(minutes=0.05, train_episodes=1, steps_per_episode=4, heldout_episodes=1, scenarios=("simple",), threads=1, resnet_width=8)
    out = tmp_path / "enc.safetensors"
    card = pretrain(cfg, out, tmp_path / "enc.png", log=lambda *_: None)
    b = load_encoder_bundle(out)
    assert b.spec.id == card["feature_spec"] and b.card["trained"]
    assert 0.0 <= b.card["heldout"]["vision_occupancy_acc"] <= 1.0
    assert json.loads((tmp_path / "enc.card.json").read_text())["recipe"]["resnet_width"] == 8
    assert (tmp_path / "enc.png").stat().st_size > 1000
