"""The perception-error model of the training fast lane: exact at zero error, each error does what it says, calibrated
against the real pipeline."""

from __future__ import annotations

import json

import numpy as np
import pytest

from protocol.messages import TokenType
from services.mixer_trainer.calibrate_lane import frontier_steer
from services.perception.encoders import state_vector
from services.perception.error_model import (
    DEFAULT_MODEL_DIR,
    KINDS,
    CalibrationSettings,
    ErrorModelConfig,
    ErrorPerception,
    fit,
    lane_frames,
    load_error_model,
    record_real,
    score,
    state_vectors,
)
from services.perception.truth_frames import TruthPerception
from services.sim.config import make_config
from services.sim.core import BatchedSim


def table(value: float) -> dict[str, list[list[float]]]:
    return {k: [[value] * 4 for _ in range(3)] for k in KINDS}


@pytest.mark.parametrize("scenario", ["simple", "complex"])
def test_zero_error_frames_equal_the_truth_frames(scenario):
    cfg = make_config(scenario)
    B = 2
    sim = BatchedSim(cfg, batch=B, seed=11, sensors=False)
    lane = ErrorPerception(cfg, B, ErrorModelConfig.zero(), seed=0)
    ref = [TruthPerception(cfg) for _ in range(B)]
    rng = np.random.default_rng(0)
    compared = 0
    for _ in range(40):
        cols = lane.step(sim)
        for b in range(B):
            for i, f in enumerate(ref[b].step_truth(sim, b)):
                for attr, col in (("kinematics", "kinematics"), ("mask", "mask"), ("types", "types"), ("nav", "nav"), ("coverage_crop", "crop")):
                    np.testing.assert_array_equal(getattr(f, attr), cols[col][b, i], err_msg=f"{attr} of world {b} usv {i}")
                compared += int(f.mask.sum())
        sim.step(rng.integers(0, 9, (B, cfg.n_usv)))
    assert compared > 40 * B * cfg.n_usv * 1.5  # the frames held teammates and obstacles, not just Self


def test_state_vectors_equal_state_vector_row_by_row():
    rng = np.random.default_rng(0)
    nav = rng.uniform([0, 0, -3.2, 0, -3, -3, 0], [300, 300, 3.2, 3, 3, 3, 1], (50, 7)).astype(np.float32)
    nav[3, 2] = np.nan
    flags = rng.integers(0, 256, 50)
    got = state_vectors(nav, 300.0, 300.0, flags, 3.0)
    want = np.stack([state_vector(n, 300.0, 300.0, int(f), 3.0) for n, f in zip(nav, flags)])
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


def _one_submerged_world(behind: bool):
    """Complex world 0, usv 0 heading north with one submerged obstacle 15 m ahead (or behind); the rest far away."""
    cfg = make_config("complex")
    sim = BatchedSim(cfg, batch=1, seed=3, sensors=False)
    w = sim.w
    w.obs_pos_BM2[0] = [5.0, 5.0]  # the corner, out of everyone's range
    w.obs_sub_BM[0] = False
    w.pos_BN2[0, 0], w.heading_BN[0, 0] = [150.0, 150.0], np.pi / 2
    w.obs_pos_BM2[0, 0], w.obs_sub_BM[0, 0], w.obs_r_BM[0, 0] = [150.0, 135.0 if behind else 165.0], True, 4.0
    return cfg, sim


def _reports_submerged(lane, sim) -> bool:
    cols = lane.step(sim)
    return bool((cols["mask"][0, 0] & (cols["types"][0, 0] == int(TokenType.OBSTACLE_SUBMERGED))).any())


def test_a_submerged_obstacle_the_fan_never_held_is_not_a_token():
    cfg, sim = _one_submerged_world(behind=True)
    params = ErrorModelConfig.zero()
    params.submerged_needs_sighting = True
    lane = ErrorPerception(cfg, 1, params, seed=0)
    assert not any(_reports_submerged(lane, sim) for _ in range(5))
    sim.w.heading_BN[0, 0] = -np.pi / 2  # turn to face it: the fan holds it
    assert _reports_submerged(lane, sim)


@pytest.mark.parametrize("remember", [True, False])
def test_hazard_memory_keeps_a_held_hazard_outside_the_fan(remember):
    cfg, sim = _one_submerged_world(behind=False)
    params = ErrorModelConfig.zero()
    params.submerged_needs_sighting, params.remember_hazards = True, remember
    params.stay_reported = {k: 0.0 for k in KINDS}  # no coasting: what is left is the memory alone
    lane = ErrorPerception(cfg, 1, params, seed=0)
    assert _reports_submerged(lane, sim)
    sim.w.heading_BN[0, 0] = -np.pi / 2  # turn away: out of the fan
    assert _reports_submerged(lane, sim) == remember


def _lane_score(params: ErrorModelConfig, steps: int = 60, batch: int = 8) -> dict:
    cfg = make_config("complex")
    sim = BatchedSim(cfg, batch=batch, seed=21, sensors=False)
    lane = ErrorPerception(cfg, batch, params, seed=4)
    rng = np.random.default_rng(0)
    frames, truths = [], []
    for _ in range(steps):
        cols = lane.step(sim)
        frames.append([lane.frames(cols, b, sim.time_s) for b in range(batch)])
        truths.append([sim.truth(b) for b in range(batch)])
        sim.step(rng.integers(1, 9, (batch, cfg.n_usv)))
    return score([frames], truths)


def test_report_rate_and_position_noise_come_out_as_configured():
    params = ErrorModelConfig.zero()
    params.p_report = table(0.6)
    params.stay_reported = {k: 0.8 for k in KINDS}
    params.pos_std_m = {k: 0.7 for k in KINDS}
    s = _lane_score(params)
    assert abs(s["surface"]["recall"] - 0.6) < 0.05 and abs(s["teammate_recall"] - 0.6) < 0.05, s
    assert abs(s["pos_rmse_m"] - 0.7 * np.sqrt(2)) < 0.1, s["pos_rmse_m"]
    assert s["fp_per_frame"] == 0.0


def test_false_positives_come_at_the_configured_rate():
    params = ErrorModelConfig.zero()
    params.fp_per_frame = 1.5
    s = _lane_score(params, steps=30)
    assert abs(s["fp_per_frame"] - 1.5) < 0.2, s["fp_per_frame"]
    assert s["surface"]["recall"] == 1.0  # false positives take no true object's place


def test_bad_parameters_are_refused_with_the_field_named(tmp_path):
    d = ErrorModelConfig().to_dict()
    d["p_report"]["surface"] = [[0.5, 0.5]]
    with pytest.raises(ValueError, match=r"p_report\['surface'\] has shape"):
        ErrorModelConfig.from_dict(d)
    with pytest.raises(ValueError, match="unknown fields"):
        ErrorModelConfig.from_dict({"gps": 1})
    with pytest.raises(FileNotFoundError, match="calibrate"):
        load_error_model("complex", tmp_path / "missing.json")
    p = tmp_path / "m.json"
    ErrorModelConfig(fp_per_frame=0.25).save(p)
    assert ErrorModelConfig.load(p).fp_per_frame == 0.25


@pytest.mark.parametrize("scenario", ["simple", "complex"])
def test_the_shipped_model_loads_and_records_its_calibration(scenario):
    m = load_error_model(scenario)
    assert m.source["scenario"] == scenario and m.source["frames"] > 0
    assert json.loads((DEFAULT_MODEL_DIR / f"{scenario}.json").read_text())["source"]["calibrated_utc"]


def _calibrated_vs_real(settings: CalibrationSettings, repeats: int, scenario: str = "complex") -> tuple[dict, dict]:
    cfg = make_config(scenario)
    rec = record_real(cfg, settings, steer=frontier_steer)
    model = fit(rec, settings, ErrorModelConfig().for_scenario(cfg))
    real = score([rec.frames], rec.truths)
    lane = score([lane_frames(rec, cfg, model, noise_seed=k) for k in range(repeats)], rec.truths)
    return real, lane


def _assert_close(real: dict, lane: dict, recall_tol: float, submerged_tol: float) -> None:
    stats = [("surface", real["surface"]["recall"], lane["surface"]["recall"], recall_tol),
             ("teammate", real["teammate_recall"], lane["teammate_recall"], recall_tol)]
    if real["submerged"]["n_truth"]:  # the simple harbour has no submerged hazards
        stats.append(("submerged", real["submerged"]["recall"], lane["submerged"]["recall"], submerged_tol))
    for name, r, l_, tol in stats:
        assert np.isfinite(r) and abs(r - l_) <= tol, f"{name} recall: real {r:.3f}, lane {l_:.3f} (tolerance {tol})"
    assert abs(real["pos_rmse_m"] - lane["pos_rmse_m"]) <= 0.3, (real["pos_rmse_m"], lane["pos_rmse_m"])


def test_calibrated_lane_matches_the_real_pipeline_small():
    """Default-suite size (~30 CPU-s): four episodes of 100 steps, the lane run 16 times along the same trajectory (its
    reports come in runs, so one run of it is noisy). Measured: submerged recall 0.712 vs 0.722 real here, 0.798 vs 0.799
    on seeds 7000-7003; at 4 × 60 steps (~300 submerged samples) the spread is too wide for ±0.03."""
    real, lane = _calibrated_vs_real(CalibrationSettings(episodes=4, steps=100, seed0=5_000), repeats=16)
    _assert_close(real, lane, recall_tol=0.03, submerged_tol=0.03)


def test_calibrated_lane_matches_the_real_pipeline_simple():
    """The simple harbour (four vessels, no submerged hazards): four episodes of 100 steps on seeds the shipped
    `simple.json` was not fitted on."""
    real, lane = _calibrated_vs_real(CalibrationSettings(episodes=4, steps=100, seed0=7_000), repeats=16, scenario="simple")
    assert real["submerged"]["n_truth"] == 0 and real["surface"]["n_truth"] > 0
    _assert_close(real, lane, recall_tol=0.03, submerged_tol=0.03)


@pytest.mark.slow
def test_calibrated_lane_matches_the_real_pipeline():
    """Twice the shipped calibration's size, on other seeds: 8 episodes of 150 steps."""
    real, lane = _calibrated_vs_real(CalibrationSettings(episodes=8, steps=150, seed0=6_000), repeats=16)
    _assert_close(real, lane, recall_tol=0.03, submerged_tol=0.03)
