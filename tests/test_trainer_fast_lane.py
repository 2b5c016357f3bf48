"""The training fast lane (`task.lane = "fast"`): error-model frames, the real lane's transitions, exact trimmed acting."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.mixer_trainer.collector import Collector
from services.mixer_trainer.config import TrainConfig
from services.mixer_trainer.fast_collector import FastCollector, trimmed_q
from services.mixer_trainer.learner import agent_batch
from services.mixer_trainer.shards import read_shards
from services.mixer_trainer.trainer import Trainer
from services.perception.encoders import random_bundle
from services.perception.error_model import ErrorModelConfig
from services.policy.model import AgentConfig, build_agent
from services.sim.config import make_config
from tests.test_trainer_run import TINY as RUN_TINY

TINY = [*RUN_TINY, 'task.lane="fast"']
"""The trainer tests' tiny run, in the fast lane."""


@pytest.fixture(scope="module")
def encoders():
    return random_bundle(0)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("pem") / "model.json"
    ErrorModelConfig(fp_per_frame=0.3).save(path)
    return path


def tiny(model_file, *extra: str) -> TrainConfig:
    return TrainConfig().with_overrides(TINY + [f'task.error_model="{model_file}"', *extra])


def random_frames(m: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
    """M frames in the perception layout: Self, then 0..15 valid tokens contiguous, padding after."""
    n_valid = rng.integers(0, 16, m)
    mask = np.arange(16)[None] <= n_valid[:, None]
    kin = np.zeros((m, 16, 7), np.float32)
    kin[..., :2] = rng.uniform(-30, 30, (m, 16, 2))
    kin[..., 2:4] = rng.normal(0, 1.5, (m, 16, 2))
    kin[..., 4] = rng.uniform(2, 8, (m, 16))
    kin[..., 5] = rng.integers(1, 4, (m, 16))
    kin[:, 0, :2], kin[:, 0, 5] = 0.0, 0
    kin[..., 6] = 1.0
    crop = rng.choice([-1.0, 0.0, 1.0], (m, 16, 16)).astype(np.float32)
    cols = {"features": rng.normal(size=(m, 1, 224)).astype(np.float32), "kinematics": kin[:, None], "mask": mask[:, None], "crop": crop[:, None]}
    return agent_batch(cols)


@pytest.mark.parametrize("variant", ["ggt", "transformer"])
def test_trimmed_acting_equals_the_full_call(variant):
    torch.manual_seed(0)
    agent = build_agent(variant, AgentConfig(n_layers=2, d_model=32, ff_dim=64, q_hidden=32)).eval()
    batch = random_frames(200, np.random.default_rng(1))
    with torch.no_grad():
        full = agent(batch)
        cut = trimmed_q(agent, batch)
    assert torch.allclose(full, cut, atol=1e-5), (full - cut).abs().max()
    assert (full.argmax(1) == cut.argmax(1)).float().mean() > 0.99


def test_fast_collector_steps_have_the_real_collectors_columns(encoders):
    cfg = make_config("simple", episode_steps=4)
    real = Collector(cfg, 2, encoders)
    fast = FastCollector(cfg, 2, encoders, ErrorModelConfig())
    agent = build_agent("ggt", AgentConfig(feature_dims=dict(encoders.spec.dims), n_layers=1, d_model=32, ff_dim=64, q_hidden=32)).eval()
    outs = []
    for col in (real, fast):
        col.begin(3)
        outs.append(col.step(agent, 0.5, np.random.default_rng(0)))
    a, b = (o.transitions for o in outs)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].shape == b[k].shape and a[k].dtype == b[k].dtype, k
    assert fast.feature_spec.id == real.feature_spec.id == encoders.spec.id
    lo = encoders.spec.dims["vision"] + encoders.spec.dims["sonar"]
    assert not b["features"][..., :lo].any()  # nothing rendered: vision and sonar slices are zeros
    assert np.abs(b["features"][..., lo:]).sum() > 0  # the state encoder ran
    np.testing.assert_array_equal(a["state"], b["state"])  # same seed, same world: the mixer's state agrees


def test_fast_lane_agent_reads_only_the_state_slice(encoders, model_file, tmp_path):
    t = Trainer(tiny(model_file), tmp_path / "run", encoders=encoders)
    assert t.agent_cfg.modalities == ("state",) and t.collector.trim_tokens
    t.collector.begin(0)
    obs = t.collector.obs
    noisy = dict(obs, features=obs["features"].copy())
    lo = encoders.spec.dims["vision"] + encoders.spec.dims["sonar"]
    noisy["features"][..., :lo] = np.random.default_rng(0).normal(size=noisy["features"][..., :lo].shape)
    with torch.no_grad():
        assert torch.equal(t.learner.act_q(agent_batch(obs)), t.learner.act_q(agent_batch(noisy)))


def test_fast_lane_refuses_an_agent_that_reads_vision(encoders, model_file, tmp_path):
    cfg = tiny(model_file, 'model.agent_overrides={"n_layers": 1, "d_model": 32, "ff_dim": 64, "q_hidden": 32, "modalities": ["vision", "state"]}')
    with pytest.raises(ValueError, match="state slice"):
        Trainer(cfg, tmp_path / "run", encoders=encoders)


def test_unknown_lane_is_refused(encoders, model_file, tmp_path):
    with pytest.raises(ValueError, match="task.lane"):
        Trainer(tiny(model_file, 'task.lane="quick"'), tmp_path / "run", encoders=encoders)


def test_missing_error_model_says_how_to_make_one(encoders, tmp_path):
    cfg = TrainConfig().with_overrides(TINY + [f'task.error_model="{tmp_path / "none.json"}"'])
    with pytest.raises(FileNotFoundError, match="calibrate"):
        Trainer(cfg, tmp_path / "run", encoders=encoders)


def test_fast_lane_run_is_deterministic_and_resumes_exactly(encoders, model_file, tmp_path):
    a = Trainer(tiny(model_file), tmp_path / "a", encoders=encoders)
    a.train()
    b = Trainer(tiny(model_file), tmp_path / "b", encoders=encoders)
    b.train(stop_after_rounds=1)
    c = Trainer(tiny(model_file), tmp_path / "b", encoders=encoders)
    assert c.resume()
    c.train()
    assert a.env_steps == c.env_steps == 36 and a.learner.updates == c.learner.updates > 0
    assert a.history == c.history
    for (k, va), vc in zip(a.learner.agent.state_dict().items(), c.learner.agent.state_dict().values()):
        assert torch.equal(va, vc), k
    recs = list(read_shards([tmp_path / "a" / "shards"]))
    assert len(recs) == 36 and {r.feature_spec for r in recs} == {encoders.spec.id}


def test_fast_lane_demonstrations_act_on_the_lanes_frames(encoders, model_file, tmp_path):
    t = Trainer(tiny(model_file, 'task.demo_policy="frontier"', "task.demo_steps=12"), tmp_path / "run", encoders=encoders)
    t.train(stop_after_rounds=1)
    assert t.env_steps == 12 and t.episodes and t.episodes[0]["demo"]
    recs = list(read_shards([tmp_path / "run" / "shards"]))
    assert {r.bundle for r in recs} == {"baseline:frontier"}
    assert len({tuple(r.actions) for r in recs}) > 1  # the planner moved the vessels


def test_the_demonstrator_labels_the_frames_the_agent_acts_in(encoders, model_file, tmp_path):
    from services.mixer_trainer.transitions import NO_EXPERT

    extra = ('task.demo_policy="frontier"', "task.demo_steps=12", "task.expert_labels=true", "algorithm.expert_weight=1.0")
    t = Trainer(tiny(model_file, *extra), tmp_path / "run", encoders=encoders)
    t.train(stop_after_rounds=2)
    n = t.replay.count
    demo, expert = t.replay.cols["demo"][:n], t.replay.cols["expert"][:n]
    assert demo.any() and (~demo).any()
    assert (expert[demo] == NO_EXPERT).all()  # demonstrations carry their own actions
    assert (expert[~demo] < 9).all() and len(np.unique(expert[~demo])) > 1  # every agent frame labelled, and not by one action
    with pytest.raises(ValueError, match="needs a demonstrator"):
        Trainer(tiny(model_file, "task.expert_labels=true"), tmp_path / "none", encoders=encoders)


def test_label_fleets_of_other_sizes_are_labelled_by_the_demonstrator_and_taught(encoders, model_file, tmp_path):
    extra = ('task.demo_policy="frontier"', "task.demo_steps=12", "task.label_fleets=[2, 3]", "task.label_envs=2", "algorithm.label_batch=16")
    t = Trainer(tiny(model_file, *extra), tmp_path / "run", encoders=encoders)
    assert [(f.n_usv, f.collector.n_agents, f.collector.n_envs) for f in t.label_fleets] == [(2, 2, 2), (3, 3, 2)]
    t.train(stop_after_rounds=2)  # a demo round (the planner acts) and an agent round (it labels)
    per_round = 6 * 2 * (2 + 3)  # steps × worlds × vessels of both label fleets
    assert len(t.labels) == 2 * per_round
    assert [f.env_steps for f in t.label_fleets] == [24, 24] and t.env_steps == 24  # counted apart from the budget
    labels = t.labels.cols["expert"][: len(t.labels), 0]
    assert (labels < 9).all() and len(np.unique(labels)) > 1
    assert all(len(f.episodes) == 4 for f in t.label_fleets)
    rows = t.summary()["label_fleets"]
    assert [r["n_usv"] for r in rows] == [2, 3] and all(r["coverage_last5"] > 0 for r in rows)
    remote = Trainer(tiny(model_file, *extra, "experiment.learner_process=true"), tmp_path / "remote", encoders=encoders)
    remote.train(stop_after_rounds=2)  # the label frames cross the pipe prepared, as the replay's do
    assert len(remote.labels) == len(t.labels) and remote.learner.updates == t.learner.updates
    assert remote.history[0] == t.history[0] and np.isfinite(remote.history).all()
    for bad in ("task.label_fleets=[4]", "task.label_fleets=[2, 2]"):  # the scenario's own size; twice the same
        with pytest.raises(ValueError, match="distinct fleet sizes"):
            Trainer(tiny(model_file, 'task.demo_policy="frontier"', bad), tmp_path / "bad", encoders=encoders)
    with pytest.raises(ValueError, match="needs a demonstrator"):
        Trainer(tiny(model_file, "task.label_fleets=[2]"), tmp_path / "none", encoders=encoders)


def test_fast_lane_run_with_a_learner_process_makes_every_update_and_ends_with_its_weights(encoders, model_file, tmp_path):
    a = Trainer(tiny(model_file), tmp_path / "a", encoders=encoders)
    a.train()
    b = Trainer(tiny(model_file, "experiment.learner_process=true", "experiment.weights_every=2"), tmp_path / "b", encoders=encoders)
    before = {k: v.clone() for k, v in b.learner.agent.state_dict().items()}
    b.train()
    assert b.remote is None  # the process is closed when the run ends
    assert b.env_steps == a.env_steps and b.learner.updates == a.learner.updates == len(b.history) > 0
    assert b.history[0] == a.history[0]  # same replay, rng and weights: the process's first update is the in-process one
    assert np.isfinite(b.history).all()
    assert any(not torch.equal(before[k], v) for k, v in b.learner.agent.state_dict().items())


def test_real_lane_demonstrations_act_on_the_entity_frames_the_agent_stores(encoders):
    """The demonstrator reads what the vessel's perception made of its sensors, as a deployed planner does."""
    from services.policy.baselines import make_policy

    cfg = make_config("simple", episode_steps=6)
    col = Collector(cfg, 2, encoders)
    demo, mirror, sim_view = (make_policy("frontier", cfg, batch=2) for _ in range(3))
    col.begin(5)
    differs = 0
    for _ in range(5):
        frames = list(col.frames)
        assert len(frames) == 2 * cfg.n_usv and frames[cfg.n_usv].usv == 0  # world-major: world 1 starts over at usv 0
        actions = col.demo_actions(demo)
        expected = mirror.decide(frames, slots=np.arange(2 * cfg.n_usv)).reshape(2, cfg.n_usv)
        assert np.array_equal(actions, expected)
        differs += int(not np.array_equal(actions, sim_view.act_sim(col.sim)))
        col.step(None, 0.0, np.random.default_rng(0), actions_EN=actions)
    assert differs  # the same planner on the sim's own (raw, untracked) view steers otherwise at least once


@pytest.mark.parametrize("lane", ["real", "fast"])
def test_collected_actions_pass_the_shield_as_deployed(encoders, lane):
    """With `task.shield`, a vessel told to run south onto the quay it launched beside is turned away, and the
    transition stores the action it took."""
    from services.policy.shield import ShieldConfig

    cfg = make_config("simple", episode_steps=6)
    col = Collector(cfg, 2, encoders) if lane == "real" else FastCollector(cfg, 2, encoders, ErrorModelConfig())
    col.shield = ShieldConfig.from_scenario(cfg)
    col.begin(5)
    south = np.full((2, cfg.n_usv), 7)  # action 7 heads 270°: straight at the south quay, 8 m off
    turned = 0
    for _ in range(4):
        out = col.step(None, 0.0, np.random.default_rng(0), actions_EN=south)
        taken = out.transitions["actions"].reshape(2, cfg.n_usv)
        turned += int((taken != 7).sum())
        assert col.shield_vetoes == turned  # the replay holds the action taken, not the one asked for
        assert np.all(col.sim.w.pos_BN2[..., 1] > cfg.usv_radius)  # never onto the quay
    assert turned > 0


def test_a_shielded_fast_lane_run_trains_and_counts_its_vetoes(encoders, model_file, tmp_path):
    t = Trainer(tiny(model_file, "task.shield=true"), tmp_path / "run", encoders=encoders)
    t.train()
    assert t.env_steps > 0 and t.collector.shield is not None and t.collector.shield_vetoes >= 0
