"""Whole runs on the real sim + perception: determinism, checkpoint resume, and `./fleet train` end to end."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from services.mixer_trainer.config import TrainConfig
from services.mixer_trainer.trainer import CHECKPOINT, Trainer
from services.perception.encoders import random_bundle, save_encoder_bundle

TINY = [
    'task.overrides={"episode_steps": 6}',
    "task.n_envs=2",
    "task.shard_records=5",
    "experiment.budget_steps=36",  # 3 rounds of 2 worlds × 6 steps
    "experiment.checkpoint_every=1000000",
    "experiment.eval_episodes=0",
    "algorithm.learning_starts=6",
    "algorithm.batch_size=8",
    'model.agent="ggt"',
    'model.agent_overrides={"n_layers": 1, "d_model": 32, "ff_dim": 64, "q_hidden": 32}',
]


@pytest.fixture(scope="module")
def encoders():
    return random_bundle(0)


def tiny_config(*extra: str) -> TrainConfig:
    return TrainConfig().with_overrides(TINY + list(extra))


def weights(trainer: Trainer) -> dict[str, torch.Tensor]:
    sd = {f"agent.{k}": v for k, v in trainer.learner.agent.state_dict().items()}
    sd.update({f"mixer.{k}": v for k, v in trainer.learner.mixer.state_dict().items()})
    return sd


def assert_same_run(a: Trainer, b: Trainer) -> None:
    assert a.env_steps == b.env_steps and a.learner.updates == b.learner.updates
    assert a.history == b.history  # exact floats
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory, encoders):
    t = Trainer(tiny_config(), tmp_path_factory.mktemp("ref"), encoders=encoders)
    t.train()
    return t


def test_same_seed_replays_the_same_run_exactly(reference_run, tmp_path, encoders):
    again = Trainer(tiny_config(), tmp_path, encoders=encoders)
    again.train()
    assert reference_run.learner.updates > 10
    assert_same_run(reference_run, again)
    other = Trainer(tiny_config("experiment.seed=1"), tmp_path / "other", encoders=encoders)
    other.train()
    assert other.history != reference_run.history


def test_resume_from_checkpoint_equals_the_uninterrupted_run(reference_run, tmp_path, encoders):
    first = Trainer(tiny_config(), tmp_path, encoders=encoders)
    first.train(stop_after_rounds=1)
    saved = (tmp_path / CHECKPOINT).read_bytes()
    first.train(stop_after_rounds=2)  # the run goes on, writes more shards, then "dies" ...
    (tmp_path / CHECKPOINT).write_bytes(saved)  # ... leaving only the round-1 checkpoint behind
    resumed = Trainer(tiny_config(), tmp_path, encoders=encoders)
    assert resumed.resume() and resumed.env_steps == 12
    resumed.train()
    assert_same_run(reference_run, resumed)


def test_resume_refuses_a_changed_config(reference_run, tmp_path, encoders):
    first = Trainer(tiny_config(), tmp_path, encoders=encoders)
    first.train(stop_after_rounds=1)
    changed = Trainer(tiny_config("algorithm.lr=0.1"), tmp_path, encoders=encoders)
    with pytest.raises(ValueError, match="algorithm.lr"):
        changed.resume()


def test_shards_of_a_run_hold_every_collected_transition(reference_run):
    from services.mixer_trainer.shards import ShardReport, read_shards

    report = ShardReport()
    recs = list(read_shards([reference_run.out / "shards"], report))
    assert len(recs) == reference_run.env_steps and report.skipped == 0
    assert recs[0].obs_features.shape == (4, reference_run.shape.feature_dim)
    assert {r.feature_spec for r in recs} == {reference_run.collector.feature_spec.id}
    assert sum(r.truncated for r in recs) == len(reference_run.episodes) == 6


def test_fleet_train_writes_a_loadable_bundle_with_its_eval_card(tmp_path, encoders):
    from services.fleet.cli import main
    from services.policy.bundle import Registry

    enc = save_encoder_bundle(encoders, tmp_path / "enc.safetensors")
    args = ["train", "--scenario", "simple", "--agent", "ggt", "--mixer", "qmix", "--seed", "0", "--budget-steps", "24",
            "--out", str(tmp_path / "run"), "--registry", str(tmp_path / "models"), "--encoders", str(enc),
            "--eval-episodes", "1", "--quiet", "--no-tensorboard", "--set", "experiment.log_every=4"]
    for pair in TINY:
        if not pair.startswith(("experiment.budget_steps", "experiment.eval_episodes")):
            args += ["--set", pair]
    assert main(args) == 0
    bundle = Registry(tmp_path / "models").load("ggt-qmix-simple@1", expect_feature_spec=encoders.spec.id)
    card = bundle.header["eval_card"]
    assert card["seeds"] == [1000] and 0.0 <= card["summary"]["coverage_rate"]["mean"] <= 1.0
    assert bundle.header["provenance"]["env_steps"] == 24
    assert (tmp_path / "run" / "learning_curve.png").stat().st_size > 1000
    assert json.loads((tmp_path / "run" / "config.json").read_text())["model"]["agent"] == "ggt"
    names = {line.split(",")[2] for line in (tmp_path / "run" / "metrics.csv").read_text().splitlines()[1:]}
    assert {"charts/episodic_return", "charts/coverage", "charts/collisions", "losses/td_loss", "charts/SPS"} <= names
    q = bundle.agent(__import__("services.policy.model", fromlist=["x"]).batch_from_arrays(
        np.zeros((2, encoders.spec.total), np.float32), np.zeros((2, 16, 7), np.float32), np.ones((2, 16), bool)))
    assert q.shape == (2, 9)
    assert main(args) == 0  # the same command again: finished, nothing republished
    assert [r["version"] for r in Registry(tmp_path / "models").list()] == [1]
    shutil.rmtree(tmp_path / "run" / "shards")


def test_preloading_a_runs_shards_rebuilds_its_replay(reference_run, tmp_path, encoders):
    fresh = Trainer(tiny_config(), tmp_path, encoders=encoders)
    report = fresh.preload([reference_run.out / "shards"])
    assert report.records == reference_run.env_steps and report.skipped == 0
    assert len(fresh.replay) == len(reference_run.replay)
    for name, col in reference_run.replay.cols.items():
        assert np.array_equal(fresh.replay.cols[name][: len(fresh.replay)], col[: len(fresh.replay)]), name


def test_live_recorder_records_are_training_input(tmp_path, encoders):
    from services.mixer_trainer.shards import ShardWriter
    from services.mixer_trainer.transitions import record_from_frames
    from services.perception.pipeline import BatchedPerception
    from services.sim.config import make_config
    from services.sim.core import BatchedSim

    cfg = make_config("simple", episode_steps=6)
    sim = BatchedSim(cfg, batch=1, seed=5)
    perception = BatchedPerception(cfg.n_usv, 1, cfg, encoders)
    frames, state = perception.step(sim.time_s, sim.sensor_messages_batch(0)), sim.global_state()[0]
    with ShardWriter(tmp_path / "live" / "rec.mcap") as w:
        for k in range(3):
            actions = np.full(cfg.n_usv, 3)
            res = sim.step(actions[None])
            nxt, nxt_state = perception.step(sim.time_s, sim.sensor_messages_batch(0)), sim.global_state()[0]
            w.write(record_from_frames(frames, nxt, state, nxt_state, actions, float(res.reward_B[0]), False, k == 2, 7, k, "live@1"))
            frames, state = nxt, nxt_state
    trainer = Trainer(tiny_config(), tmp_path / "run", encoders=encoders)
    report = trainer.preload([tmp_path / "live"])
    assert report.records == 3 and report.skipped == 0 and len(trainer.replay) == 3
    assert trainer.replay.cols["actions"][:3].tolist() == [[3] * cfg.n_usv] * 3


DEMO = ["task.demo_policy=frontier", "task.demo_steps=12", "algorithm.pretrain_updates=5"]


def test_demonstrator_rounds_are_flagged_pretrained_on_and_resumed_exactly(tmp_path, encoders):
    from services.mixer_trainer.shards import ShardReport, read_shards

    ref = Trainer(tiny_config(*DEMO), tmp_path / "ref", encoders=encoders)
    ref.train()
    recs = list(read_shards([ref.out / "shards"], ShardReport()))
    tags = [r.bundle for r in recs]
    assert tags[:12] == ["baseline:frontier"] * 12 and set(tags[12:]) == {f"training:{ref.out.name}"}
    assert int(ref.replay.cols["demo"][: len(ref.replay)].sum()) == 12
    assert ref.pretrained and [e["demo"] for e in ref.episodes] == [True, True, False, False, False, False]
    # the demo actions are the planner's on the entity frames: replaying it on the same seed's frames gives the same actions
    from services.mixer_trainer.collector import Collector
    from services.mixer_trainer.trainer import round_seed
    from services.policy.baselines import make_policy

    col = Collector(ref.scenario, 2, encoders)
    col.begin(round_seed(0, 0))
    planner = make_policy("frontier", ref.scenario, batch=2)
    first = planner.decide(col.frames, slots=np.arange(2 * ref.scenario.n_usv)).reshape(2, -1)
    assert np.array_equal(recs[0].actions, first[0]) and np.array_equal(recs[1].actions, first[1])
    # updates = during the demo round after learning_starts + 5 pretraining updates + the online ones
    plain = Trainer(tiny_config(), tmp_path / "plain", encoders=encoders)
    plain.train()
    assert ref.learner.updates == plain.learner.updates + 5
    # resume after the demo round (before pretraining) equals the uninterrupted run
    first_half = Trainer(tiny_config(*DEMO), tmp_path / "half", encoders=encoders)
    first_half.train(stop_after_rounds=1)
    resumed = Trainer(tiny_config(*DEMO), tmp_path / "half", encoders=encoders)
    assert resumed.resume() and not resumed.pretrained
    resumed.train()
    assert_same_run(ref, resumed)


def test_preloaded_baseline_recordings_count_as_demonstrations(tmp_path, encoders):
    ref = Trainer(tiny_config(*DEMO), tmp_path / "ref", encoders=encoders)
    ref.train(stop_after_rounds=1)
    other = Trainer(tiny_config(), tmp_path / "other", encoders=encoders)
    rep = other.preload([ref.out / "shards"])
    assert rep.records == 12 and int(other.replay.cols["demo"][: len(other.replay)].sum()) == 12


def test_the_published_network_is_the_best_validation_snapshot(tmp_path, encoders):
    t = Trainer(tiny_config("experiment.select_every=12", "experiment.select_episodes=2"), tmp_path / "run", encoders=encoders)
    t.train()
    rows = t.selections
    assert [r["env_steps"] for r in rows] == [12, 24, 36]  # after every round once learning runs; the last is the final network
    best = max(rows, key=lambda r: r["score"])
    assert t.best_snapshot["row"] == best
    published = t.published_agent().state_dict()
    assert all(torch.equal(published[k], v) for k, v in t.best_snapshot["weights"].items())
    if best is not rows[-1]:
        assert any(not torch.equal(published[k], v) for k, v in t.learner.agent.state_dict().items())
    assert t.summary()["published"] == {"best validation snapshot": best}
    # a checkpoint carries the selections: a resumed run publishes the same snapshot
    t.save_checkpoint()
    again = Trainer(tiny_config("experiment.select_every=12", "experiment.select_episodes=2"), tmp_path / "run", encoders=encoders)
    assert again.resume() and again.selections == rows and again.best_snapshot["row"] == best


def test_a_runs_final_network_and_pretraining_alone_publish_as_bundles(tmp_path, encoders):
    """`snapshots final` publishes exactly the checkpoint's online agent; `snapshots pretrain` makes only
    pretraining updates on a run's demonstration shards and publishes a bundle at each count."""
    from services.mixer_trainer.snapshots import pretrain_scale, promote, publish_final
    from services.policy.bundle import BundleError, Registry

    ref = Trainer(tiny_config(*DEMO), tmp_path / "ref", encoders=encoders)
    ref.train()
    ref.save_checkpoint()
    reg = Registry(tmp_path / "reg")
    final = publish_final(ref.out, reg.root, encoders=encoders)
    got = reg.load(final).agent.state_dict()
    want = ref.learner.agent.state_dict()
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)

    rows = pretrain_scale(ref.out, 3, [4, 2], reg.root, tmp_path / "pre", encoders=encoders, log=lambda _: None)
    assert [r["updates"] for r in rows] == [2, 4] and [r["bundle"] for r in rows] == ["ggt-qmix-simple@2", "ggt-qmix-simple@3"]
    assert all(0.0 <= r["agreement"] <= 1.0 for r in rows)
    a, b = (reg.load(r["bundle"]).agent.state_dict() for r in rows)
    assert any(not torch.equal(a[k], b[k]) for k in a), "two more updates changed nothing"
    with pytest.raises(ValueError, match="fewer than"):
        pretrain_scale(ref.out, 999, [1], reg.root, tmp_path / "pre2", encoders=encoders)

    shipped = Registry(tmp_path / "models")  # `snapshots promote`: the same weights, card and spec, its export cached
    promoted = promote(final, reg.root, shipped.root)
    assert promoted == "ggt-qmix-simple@1" and shipped.onnx(promoted).cached
    p = shipped.load(promoted)
    assert all(torch.equal(p.agent.state_dict()[k], want[k]) for k in want) and p.feature_spec == reg.load(final).feature_spec
    assert p.header["provenance"]["promoted from"].endswith(final)
    (reg.root / "ggt-qmix-simple@1.safetensors").write_bytes(b"tampered")
    with pytest.raises(BundleError):
        promote(final, reg.root, shipped.root)
    assert [b["version"] for b in shipped.list()] == [1]


def test_compare_plot_draws_agents_over_their_seeds_and_refuses_a_missing_run(tmp_path):
    from services.mixer_trainer.plots import main as plots_main
    from services.mixer_trainer.trainer import RunLogger

    rng = np.random.default_rng(0)
    for run, level in (("a0", 0.8), ("a1", 0.85), ("b0", 0.6)):
        (tmp_path / run).mkdir()
        log = RunLogger(tmp_path / run, tensorboard=False)
        for step in range(100, 2100, 100):
            for _ in range(4):  # four worlds end each round
                log.scalar("charts/coverage", level + 0.05 * rng.random(), step)
                log.scalar("charts/collisions", rng.integers(0, 5), step)
            if step % 500 == 0:
                log.scalar("select/coverage", level, step)
        log.close()
    png = tmp_path / "agents.png"
    args = ["--group", f"ggt={tmp_path / 'a0'},{tmp_path / 'a1'}", "--group", f"mlp={tmp_path / 'b0'}", "--out", str(png), "--demo-steps", "500"]
    assert plots_main(args) == 0 and png.stat().st_size > 10_000
    with pytest.raises(SystemExit):
        plots_main(["--group", f"ggt={tmp_path / 'nowhere'}", "--out", str(png)])
