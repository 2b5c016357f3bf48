"""The per-frame action inputs. The last applied action (`AgentConfig.last_action`): the network reads it, every lane
records what was applied, the n-step row pairs it, the Decider keeps it per vessel. The planner's advice
(`AgentConfig.advice`): the planner runs on every frame beside the network in the collectors, the Decider and the
evaluator, and gives what it would have done. A batch without an input the network reads is refused by name."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from protocol.actions import ACTION_NAMES, HOLD, NO_ACTION
from protocol.messages import GLOBAL_CHANNELS, GLOBAL_SIZE, StreamFlag
from services.mixer_trainer.fast_collector import FastCollector
from services.mixer_trainer.replay import LabelBuffer, NStepAccumulator, ReplayBuffer
from services.mixer_trainer.transitions import FRAME_COLUMNS, TransitionShape
from services.perception.encoders import random_bundle
from services.perception.error_model import ErrorModelConfig
from services.policy import onnx_runtime
from services.policy.baselines import make_advisor
from services.policy.decide import Decider, DeciderConfig, advisor_for
from services.policy.model import AgentConfig, build_agent, frames_to_batch
from services.policy.shield import ShieldConfig
from services.sim.config import make_config
from tests.policy_frames import DIMS, SPEC, make_frame

EAST = ACTION_NAMES.index("E")


def _frames(n: int) -> list:
    rng = np.random.default_rng(5)
    return [dataclasses.replace(make_frame(usv=k, seed=k), coverage_global=rng.random((GLOBAL_CHANNELS, GLOBAL_SIZE, GLOBAL_SIZE)).astype(np.float32))
            for k in range(n)]  # fmt: skip


INPUTS = {"last": ({"last_action": True}, "last applied action", "last_emb"), "advice": ({"advice": "frontier"}, "planner's action", "advice_emb")}


@pytest.mark.parametrize("variant", ["ggt", "transformer", "mlp"])
@pytest.mark.parametrize("key", sorted(INPUTS))
def test_the_network_reads_an_action_input_exports_it_and_refuses_a_batch_without_it(variant, key):
    frames = _frames(3)
    torch.manual_seed(0)
    option, what, weights = INPUTS[key]
    agent = build_agent(variant, AgentConfig(feature_dims=dict(DIMS), d_model=32, n_layers=1, mlp_hidden=32, **option)).eval()
    given = np.array([NO_ACTION, HOLD, EAST])

    def arrays(a):
        return {key: a} if a is not None else {}

    with torch.no_grad():
        q = agent(frames_to_batch(frames, **{f"{key}_B": given}))
        other = agent(frames_to_batch(frames, **{f"{key}_B": np.array([EAST, EAST, HOLD])}))
        with pytest.raises(ValueError, match=what):
            agent(frames_to_batch(frames))
    assert not torch.allclose(q, other)
    sess = onnx_runtime.session(onnx_runtime.export_onnx(agent))
    assert key in [i.name for i in sess.get_inputs()]
    np.testing.assert_allclose(onnx_runtime.run(sess, onnx_runtime.frames_to_arrays(frames, **{f"{key}_B": given})), q.numpy(), atol=1e-5)
    with pytest.raises(ValueError, match=what):
        onnx_runtime.run(sess, onnx_runtime.frames_to_arrays(frames))
    # a config saved before the field has no weights for it, and its graph no input
    old = {k: v for k, v in AgentConfig(feature_dims=dict(DIMS), d_model=32, n_layers=1).to_dict().items() if k not in option}
    plain = build_agent(variant, AgentConfig.from_dict(old))
    assert not any(weights in k for k in plain.state_dict())
    assert key not in [i.name for i in onnx_runtime.session(onnx_runtime.export_onnx(plain)).get_inputs()]


class SpyQ:
    """A policy preferring east that records the `last` column of every batch it is given."""

    name, feature_spec, feature_width = "spy@1", SPEC, None

    def __init__(self) -> None:
        self.seen: list[list[int]] = []

    def evaluate(self, frames, batch):
        self.seen.append(batch["last"].tolist())
        q = np.zeros((len(frames), 9), np.float32)
        q[:, EAST] = 1.0
        return q, q


def test_the_decider_feeds_each_vessel_the_action_it_applied_last():
    spy = SpyQ()
    decider = Decider(spy, DeciderConfig(shield=ShieldConfig(enabled=False)))
    assert [a.action for a in decider.decide_batch([make_frame(usv=0), make_frame(usv=1)])] == [EAST, EAST]
    assert spy.seen[-1] == [NO_ACTION, NO_ACTION]  # nothing applied yet
    blind = make_frame(usv=1, seq=1, flags=int(StreamFlag.NAV_MISSING))
    assert [a.action for a in decider.decide_batch([make_frame(usv=0, seq=1), blind])] == [EAST, HOLD]  # vessel 1 holds: failsafe
    assert spy.seen[-1] == [EAST]  # only vessel 0 reached the policy
    decider.decide_batch([make_frame(usv=1, seq=2), make_frame(usv=0, seq=2)])
    assert spy.seen[-1] == [HOLD, EAST]  # vessel 1 applied the hold, vessel 0 east; in the frames' order
    decider.decide(make_frame(usv=0, seq=0))  # an earlier stamp: the sim began a new episode
    assert spy.seen[-1] == [NO_ACTION]
    fresh = Decider(spy, DeciderConfig(shield=ShieldConfig(enabled=False)))
    fresh.decide(make_frame(usv=0, seq=3))
    assert spy.seen[-1] == [NO_ACTION]  # a new Decider (an episode, a restarted process) starts without one


def test_the_fast_lane_records_the_applied_action_on_both_sides_and_the_n_step_row_pairs_it():
    cfg = make_config("complex")
    col = FastCollector(cfg, 2, random_bundle(0), ErrorModelConfig())
    col.shield = ShieldConfig.from_scenario(cfg)
    col.begin(seed=3)
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    agent = build_agent("ggt", AgentConfig(feature_dims=dict(col.feature_spec.dims), d_model=32, n_layers=1, modalities=("state",), last_action=True))
    shape = TransitionShape(cfg.n_usv, col.feature_spec.total, col.state_dim, crop_size=col.crop_cells)
    acc, replay = NStepAccumulator(n_envs=2, n_step=3, gamma=0.9), ReplayBuffer(shape, capacity=64)
    steps, rows = [], []
    for _ in range(5):
        out = col.step(agent.eval(), 0.5, rng)  # the agent acts on its frames' `last`, half the actions at random, then the shield
        steps.append(out.transitions)
        got = acc.push(out.transitions, out.live_E)
        if got:
            rows.append(got)
    assert (steps[0]["last"] == NO_ACTION).all()
    for t, s in enumerate(steps):
        np.testing.assert_array_equal(s["next_last"], s["actions"])  # what the shield let through, not what was chosen
        if t:
            np.testing.assert_array_equal(s["last"], steps[t - 1]["actions"])
    first = rows[0]  # the 3-step row from step 0: its next side is step 2's next frames
    np.testing.assert_array_equal(first["last"], steps[0]["last"])
    np.testing.assert_array_equal(first["next_last"], steps[2]["actions"])
    slots = replay.add(first)
    np.testing.assert_array_equal(replay.cols["next_last"][slots], steps[2]["actions"])
    labels = LabelBuffer(shape, capacity=64)
    labels.add(steps[1], np.ones(2, bool), np.zeros((2, cfg.n_usv), np.uint8))
    np.testing.assert_array_equal(labels.cols["last"][: 2 * cfg.n_usv, 0], steps[0]["actions"].reshape(-1))
    assert "last" in FRAME_COLUMNS
    col.close()


class SpyAdvised(SpyQ):
    """A learned policy's stand-in with the real frontier planner as its advisor; records the `advice` it is given."""

    def __init__(self, scenario) -> None:
        super().__init__()
        self.advisor = advisor_for("frontier", scenario)
        self.advice: list[list[int]] = []

    def evaluate(self, frames, batch):
        self.advice.append(batch["advice"].tolist())
        return super().evaluate(frames, batch)


def test_the_decider_runs_the_advising_planner_on_every_frame_and_feeds_its_action():
    scenario = make_config("complex")
    spy, reference = SpyAdvised(scenario), make_advisor("frontier", scenario)
    decider = Decider(spy, DeciderConfig(shield=ShieldConfig(enabled=False)))
    steps = [
        [make_frame(usv=0, seq=0, xy=(40.0, 40.0)), make_frame(usv=1, seq=0, xy=(200.0, 60.0))],
        [make_frame(usv=0, seq=1, xy=(43.0, 40.0)), make_frame(usv=1, seq=1, xy=(200.0, 60.0), flags=int(StreamFlag.NAV_MISSING))],
        [make_frame(usv=0, seq=2, xy=(46.0, 41.0)), make_frame(usv=1, seq=2, xy=(198.0, 62.0))],
    ]
    for frames in steps:
        want = reference.decide(frames)  # the planner sees every frame, the failsafe one too, as in the collectors
        decider.decide_batch(frames)
        learned = [i for i, f in enumerate(frames) if not f.flags & int(StreamFlag.NAV_MISSING)]
        assert spy.advice[-1] == [int(want[i]) for i in learned]
    assert all(a < NO_ACTION for a in spy.advice[-1])
    decider.decide_batch([make_frame(usv=0, seq=0, xy=(40.0, 40.0))])  # the sim restarted: the planner starts afresh
    reference.reset()
    assert spy.advice[-1] == [int(reference.decide([make_frame(usv=0, seq=0, xy=(40.0, 40.0))])[0])]


def test_in_a_demonstration_round_the_advice_is_what_the_demonstrator_chose(tmp_path):
    """The fast lane's advisor and the demonstrator are two instances of one planner on the same frames: advice and the
    demonstrator's choice agree on every frame, and the trainer's greedy validation runs with the advisor."""
    from services.mixer_trainer.config import TrainConfig
    from services.mixer_trainer.trainer import Trainer
    from tests.test_trainer_fast_lane import TINY

    model = tmp_path / "pem.json"
    ErrorModelConfig(fp_per_frame=0.3).save(model)
    overrides = [*TINY, f'task.error_model="{model}"', 'task.demo_policy="frontier"', "task.demo_steps=12", "task.shield=true",
                 'model.agent_overrides={"n_layers": 1, "d_model": 32, "ff_dim": 64, "q_hidden": 32, "advice": "frontier"}']  # fmt: skip
    t = Trainer(TrainConfig().with_overrides(overrides), tmp_path / "run", encoders=random_bundle(0))
    assert t.agent_cfg.advice == "frontier" and t.collector.advisor is not None
    t.train(stop_after_rounds=2)  # a demo round, then an agent round
    n = t.replay.count
    demo = t.replay.cols["demo"][:n]
    assert demo.any() and (~demo).any()
    np.testing.assert_array_equal(t.replay.cols["advice"][:n][demo], t.replay.cols["proposed"][:n][demo])
    row = t.select_snapshot()  # greedy through the real pipeline, the planner advising
    assert 0.0 <= row["coverage"] <= 1.0


def test_the_advice_stands_in_for_the_same_planners_labels():
    """With the demonstrator's own planner advising, the labels of the agent's frames are its advice: what a planner
    of its own, fed the same frames in the same order, decides."""
    cfg = make_config("complex")
    col = FastCollector(cfg, 2, random_bundle(0), ErrorModelConfig())
    col.advisor, col.expert = make_advisor("frontier", cfg, batch=2), make_advisor("frontier", cfg, batch=2)
    reference = make_advisor("frontier", cfg, batch=2)
    torch.manual_seed(0)
    agent = build_agent("ggt", AgentConfig(feature_dims=dict(col.feature_spec.dims), d_model=32, n_layers=1, modalities=("state",), advice="frontier"))
    col.begin(seed=4)
    rng = np.random.default_rng(1)
    for _ in range(6):
        want = col.demo_actions(reference)
        out = col.step(agent.eval(), 0.3, rng)
        np.testing.assert_array_equal(out.transitions["advice"], want)
        np.testing.assert_array_equal(out.transitions["expert"], want)
    col.close()


def test_a_swap_mid_episode_keeps_the_advising_planners_belief():
    scenario = make_config("complex")
    first, second, reference = SpyAdvised(scenario), SpyAdvised(scenario), make_advisor("frontier", scenario)
    decider = Decider(first, DeciderConfig(shield=ShieldConfig(enabled=False)))
    path = [make_frame(usv=0, seq=k, xy=(40.0 + 12.0 * k, 40.0 + 3.0 * k)) for k in range(8)]
    for f in path[:5]:
        reference.decide([f])
        decider.decide_batch([f])
    decider.stage(second)
    for f in path[5:]:
        want = int(reference.decide([f])[0])
        decider.decide_batch([f])
        assert second.advice[-1] == [want]
    assert second.advisor is first.advisor
    other = SpyAdvised(make_config("complex", n_usv=2))  # another fleet: a planner of its own
    own = other.advisor
    decider.stage(other)
    decider.decide_batch([path[-1]])
    assert other.advisor is own
