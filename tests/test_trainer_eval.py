"""`./fleet eval`: a learned bundle and a classical baseline through the same command, mean ± std out."""

from __future__ import annotations

import json

import pytest

from services.fleet.cli import main
from services.perception.encoders import FEATURE_MODALITIES, random_bundle, save_encoder_bundle
from services.policy.bundle import Registry
from services.policy.model import AgentConfig, build_agent


@pytest.fixture
def setup(tmp_path):
    enc = random_bundle(0)
    path = save_encoder_bundle(enc, tmp_path / "enc.safetensors")
    agent = build_agent("mlp", AgentConfig(feature_dims=dict(enc.spec.dims), feature_spec=enc.spec.id, mlp_hidden=16))
    ref = Registry(tmp_path / "models").publish(agent, "mlp-qmix-simple")
    return tmp_path, path, ref


@pytest.mark.parametrize("policy", ["bundle", "baseline:boustrophedon"])
@pytest.mark.parametrize("deployed", [False, True])
def test_eval_prints_and_writes_mean_std_table(setup, policy, deployed, capsys):
    tmp_path, enc, ref = setup
    name = ref if policy == "bundle" else policy
    out = tmp_path / "eval" / "res"
    rc = main(["eval", "--bundle", name, "--scenario", "simple", "--set", "episode_steps=6", "--episodes", "2", "--seeds", "1000-1001",
               "--registry", str(tmp_path / "models"), "--encoders", str(enc), "--out", str(out)] + (["--deployed"] if deployed else []))
    assert rc == 0
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["policy"] == name and ("shield" in report["mode"]) and report["seeds"] == [1000, 1001] and len(report["episodes"]) == 2
    assert {"coverage_rate", "collisions", "synergy", "path_efficiency", "energy"} <= set(report["summary"])
    # perception computes what the policy reads, as a vessel's does: the state slice for a planner, all for this agent
    assert report["feature_slices"] == (list(FEATURE_MODALITIES) if policy == "bundle" else ["state"])
    assert report["sensor_phases"] == "staggered"
    assert "±" in out.with_suffix(".md").read_text() and "coverage_rate" in capsys.readouterr().out


def test_eval_refuses_too_few_seeds(setup):
    tmp_path, enc, _ = setup
    assert main(["eval", "--bundle", "baseline:hold", "--scenario", "simple", "--episodes", "5", "--seeds", "1-2", "--encoders", str(enc)]) == 2


def test_seed_ranges_parse():
    from services.mixer_trainer.evaluation import parse_seeds

    assert parse_seeds("1000-1003") == [1000, 1001, 1002, 1003]
    assert parse_seeds("1,5, 7") == [1, 5, 7]
    with pytest.raises(ValueError):
        parse_seeds("9-3")


@pytest.mark.parametrize("perception", ["truth", "error"])
def test_eval_through_ground_truth_or_the_fast_lanes_error_model(setup, perception, capsys):
    """The same policy and seeds through other entity frames: the bound, and the training lane's gap."""
    tmp_path, enc, _ = setup
    out = tmp_path / "eval" / perception
    rc = main(["eval", "--bundle", "baseline:frontier", "--deployed", "--scenario", "complex", "--set", "episode_steps=6", "--episodes", "2",
               "--seeds", "1000-1001", "--encoders", str(enc), "--perception", perception, "--anatomy", "--out", str(out)])  # fmt: skip
    assert rc == 0
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["perception"] == perception and len(report["episodes"]) == 2
    assert ("error-model" in report["mode"]) == (perception == "error") and "anatomy" in report
    again = tmp_path / "eval" / f"{perception}-again"
    main(["eval", "--bundle", "baseline:frontier", "--deployed", "--scenario", "complex", "--set", "episode_steps=6", "--episodes", "2",
          "--seeds", "1000-1001", "--encoders", str(enc), "--perception", perception, "--out", str(again)])  # fmt: skip
    assert json.loads(again.with_suffix(".json").read_text())["episodes"] == report["episodes"]  # seeded per episode: reproducible


def test_unknown_perception_is_refused():
    from services.mixer_trainer.evaluation import run_episodes
    from services.sim.config import make_config

    with pytest.raises(ValueError, match="perception must be one of"):
        run_episodes(lambda frames: [0] * len(frames), make_config("simple"), [1], None, perception="dreams")
