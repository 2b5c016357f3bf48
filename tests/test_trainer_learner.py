"""Learner: double-Q targets per agent through the target mixer, IQL per-agent targets, schedules, configs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from protocol.actions import NO_ACTION
from services.mixer_trainer.config import AlgorithmConfig, TrainConfig
from services.mixer_trainer.learner import Learner, agent_batch, beta_at, epsilon_at
from services.mixer_trainer.transitions import TransitionShape
from services.policy.model import AgentConfig

N, S = 3, 6
AGENT_CFG = AgentConfig(feature_dims={"vision": 4, "sonar": 2, "state": 2}, crop_size=4, mlp_hidden=16)


def sample_cols(b: int = 5, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    shape = TransitionShape(n_agents=N, feature_dim=8, state_dim=S, crop_size=4)
    cols = {}
    inputs = ("last", "advice", "next_last", "next_advice")  # per-frame action inputs: none here (draws as before they existed)
    for name, (s, dtype) in shape.columns().items():
        if name in inputs:
            cols[name] = np.full((b, *s), NO_ACTION, dtype)
            continue
        cols[name] = rng.random((b, *s)) > 0.3 if dtype == np.bool_ else rng.normal(size=(b, *s)).astype(dtype)
    cols["actions"] = rng.integers(0, 9, (b, N)).astype(np.uint8)
    cols["proposed"] = cols["actions"].copy()  # nothing vetoed
    cols["discount"] = np.array([0.9, 0.0, 0.81, 0.9, 0.5], np.float32)[:b]
    return cols


def manual_targets(learner: Learner, cols) -> tuple[torch.Tensor, torch.Tensor]:
    b = len(cols["reward"])
    with torch.no_grad():
        q = learner.agent(agent_batch(cols)).view(b, N, -1)
        q_taken = q.gather(-1, torch.as_tensor(cols["actions"].astype(np.int64)).unsqueeze(-1)).squeeze(-1)
        best = learner.agent(agent_batch(cols, "next_")).view(b, N, -1).argmax(-1, keepdim=True)
        q_next = learner.target_agent(agent_batch(cols, "next_")).view(b, N, -1).gather(-1, best).squeeze(-1)
    return q_taken, q_next


def test_qmix_td_error_uses_online_argmax_target_value_and_target_mixer():
    torch.manual_seed(0)
    learner = Learner(AlgorithmConfig(mixer="qmix"), "mlp", AGENT_CFG, N, S)
    with torch.no_grad():  # make the target nets differ from the online ones, as after training
        for p in list(learner.target_agent.parameters()) + list(learner.target_mixer.parameters()):
            p.add_(torch.randn_like(p) * 0.3)
    cols = sample_cols()
    q_taken, q_next = manual_targets(learner, cols)
    with torch.no_grad():
        q_tot = learner.mixer(q_taken, torch.as_tensor(cols["state"])).squeeze(-1)
        y = torch.as_tensor(cols["reward"]) + torch.as_tensor(cols["discount"]) * learner.target_mixer(q_next, torch.as_tensor(cols["next_state"])).squeeze(-1)
    out = learner.update(cols, np.ones(5, np.float32))
    np.testing.assert_allclose(out["td_abs"], (q_tot - y).abs().numpy(), rtol=1e-5, atol=1e-6)
    assert learner.updates == 1


def test_iql_regresses_each_agent_on_its_own_bootstrap():
    torch.manual_seed(1)
    learner = Learner(AlgorithmConfig(mixer="iql"), "mlp", AGENT_CFG, N, S)
    assert learner.mixer is None
    cols = sample_cols(seed=3)
    q_taken, q_next = manual_targets(learner, cols)
    y = torch.as_tensor(cols["reward"])[:, None] + torch.as_tensor(cols["discount"])[:, None] * q_next
    out = learner.update(cols, np.ones(5, np.float32))
    np.testing.assert_allclose(out["td_abs"], (q_taken - y).abs().mean(1).numpy(), rtol=1e-5, atol=1e-6)


def test_soft_target_update_moves_targets_by_tau():
    torch.manual_seed(2)
    learner = Learner(AlgorithmConfig(mixer="vdn", tau=0.25), "mlp", AGENT_CFG, N, S)
    before = [p.clone() for p in learner.target_agent.parameters()]
    learner.update(sample_cols(), np.ones(5, np.float32))
    for t0, t1, p in zip(before, learner.target_agent.parameters(), learner.agent.parameters()):
        torch.testing.assert_close(t1, 0.75 * t0 + 0.25 * p)


def test_gradient_norm_is_clipped():
    torch.manual_seed(3)
    learner = Learner(AlgorithmConfig(mixer="vdn", grad_clip_norm=1e-3, lr=1.0), "mlp", AGENT_CFG, N, S)
    cols = sample_cols()
    cols["reward"][:] = 1e4  # a huge TD error
    before = [p.clone() for p in learner.agent.parameters()]
    learner.update(cols, np.ones(5, np.float32))
    # Adam's first step moves each weight by about lr whatever the gradient scale; clipping shows in the reported norm
    assert any(not torch.equal(a, b) for a, b in zip(before, learner.agent.parameters()))
    grads = [p.grad for p in learner.agent.parameters() if p.grad is not None]
    assert torch.linalg.vector_norm(torch.stack([g.norm() for g in grads])) <= 1e-3 * 1.01


def test_epsilon_anneals_from_one_to_point_zero_five_then_stays():
    cfg = AlgorithmConfig(exploration_fraction=0.5)
    assert epsilon_at(0, 1000, cfg) == 1.0
    assert epsilon_at(250, 1000, cfg) == pytest.approx(0.525)
    assert epsilon_at(500, 1000, cfg) == pytest.approx(0.05)
    assert epsilon_at(900, 1000, cfg) == pytest.approx(0.05)
    assert beta_at(0, 1000, cfg) == pytest.approx(0.4) and beta_at(1000, 1000, cfg) == pytest.approx(1.0)


def test_config_round_trips_and_diffs_field_by_field(tmp_path):
    a = TrainConfig()
    b = a.with_overrides(["algorithm.lr=0.001", 'model.agent="mlp"', 'task.overrides={"n_usv": 2}'])
    b.save(tmp_path / "c.json")
    assert TrainConfig.load(tmp_path / "c.json") == b
    assert a.diff(b) == ["algorithm.lr: 0.0005 -> 0.001", "task.overrides: {} -> {'n_usv': 2}", "model.agent: 'ggt' -> 'mlp'"]
    with pytest.raises(ValueError, match="known field"):
        a.with_overrides(["algorithm.learning_rate=1"])


def test_every_config_field_has_a_docstring_line():
    import ast
    import inspect

    from services.mixer_trainer import config

    tree = ast.parse(inspect.getsource(config))
    for cls in [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name != "TrainConfig"]:
        body = cls.body
        for i, node in enumerate(body):
            if isinstance(node, ast.AnnAssign):
                nxt = body[i + 1] if i + 1 < len(body) else None
                assert isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant), f"{cls.name}.{node.target.id} lacks a docstring"


def test_large_margin_loss_is_zero_only_when_the_demo_action_leads_by_the_margin():
    from services.mixer_trainer.learner import large_margin_loss

    a = torch.tensor([[2]])
    q = torch.zeros(1, 1, 9)
    q[0, 0, 2] = 1.0  # leads every other action by 1.0 > margin 0.8
    assert float(large_margin_loss(q, a, 0.8)) == 0.0
    q[0, 0, 5] = 0.5  # leads action 5 by 0.5 only: loss = 0.5 + 0.8 - 1.0
    assert float(large_margin_loss(q, a, 0.8)) == pytest.approx(0.3)
    q[0, 0, 5] = 3.0  # another action is preferred: loss = 3.0 + 0.8 - 1.0
    assert float(large_margin_loss(q, a, 0.8)) == pytest.approx(2.8)
    assert float(large_margin_loss(q[:0], a[:0], 0.8)) == 0.0


def test_demo_rows_teach_the_greedy_policy_the_demonstrators_actions():
    torch.manual_seed(0)
    learner = Learner(AlgorithmConfig(mixer="qmix", lr=3e-3), "mlp", AGENT_CFG, N, S)
    cols = sample_cols(b=5, seed=7)
    cols["demo"] = np.array([True, True, True, True, False])
    w = np.ones(5, np.float32)
    before = learner.update(cols, w)["demo_agreement"]
    for _ in range(150):
        out = learner.update(cols, w)
    assert out["demo_agreement"] == 1.0 and before < 0.6
    assert out["margin_loss"] < 0.1
    # without demo rows the term is off: nothing to imitate, agreement undefined
    cols["demo"][:] = False
    out = learner.update(cols, w)
    assert out["margin_loss"] == 0.0 and np.isnan(out["demo_agreement"])
    # the cross-entropy form imitates too
    ce = Learner(AlgorithmConfig(mixer="qmix", lr=3e-3, demo_loss="ce"), "mlp", AGENT_CFG, N, S)
    cols["demo"][:4] = True
    for _ in range(150):
        out = ce.update(cols, w)
    assert out["demo_agreement"] == 1.0 and out["margin_loss"] < 0.5
    cols["demo"][:] = False
    # and with λ = 0 the demo rows are plain TD rows
    off = Learner(AlgorithmConfig(mixer="qmix", demo_weight=0.0), "mlp", AGENT_CFG, N, S)
    cols["demo"][:] = True
    assert off.update(cols, w)["margin_loss"] == 0.0


def test_expert_labels_teach_the_agents_own_rows_and_leave_demo_and_unlabelled_rows_alone():
    from services.mixer_trainer.transitions import NO_EXPERT

    torch.manual_seed(0)
    learner = Learner(AlgorithmConfig(mixer="qmix", lr=3e-3, expert_weight=1.0, demo_weight=0.0), "mlp", AGENT_CFG, N, S)
    cols = sample_cols(b=5, seed=11)
    cols["demo"][:] = False
    cols["expert"] = ((cols["actions"].astype(int) + 4) % 9).astype(np.uint8)  # the demonstrator would have done otherwise
    cols["expert"][4] = NO_EXPERT  # row 4: nobody labelled it
    w = np.ones(5, np.float32)
    assert learner.update(cols, w)["expert_loss"] > 0
    for _ in range(150):
        out = learner.update(cols, w)
    with torch.no_grad():
        greedy = learner.agent(agent_batch(cols)).view(5, N, -1).argmax(-1).numpy()
    assert (greedy[:4] == cols["expert"][:4]).all() and out["expert_loss"] < 0.1
    cols["demo"][:] = True  # demo rows have their own term (on the actions taken)
    assert learner.update(cols, w)["expert_loss"] == 0.0
    cols["demo"][:] = False
    assert Learner(AlgorithmConfig(mixer="qmix"), "mlp", AGENT_CFG, N, S).update(cols, w)["expert_loss"] == 0.0  # λ = 0: off


def test_label_frames_of_another_fleet_size_teach_the_agent_and_weigh_nothing_when_off():
    from services.mixer_trainer.replay import LabelBuffer

    torch.manual_seed(0)
    learner = Learner(AlgorithmConfig(mixer="qmix", lr=3e-3, demo_weight=0.0, label_weight=1.0), "mlp", AGENT_CFG, N, S)
    cols, w = sample_cols(b=5, seed=12), np.ones(5, np.float32)
    other = sample_cols(b=4, seed=13)  # frames of a fleet of N = 3 go in as 12 single frames
    buf = LabelBuffer(TransitionShape(n_agents=N, feature_dim=8, state_dim=S, crop_size=4), capacity=64)
    wanted = ((other["actions"].astype(int) + 2) % 9).astype(np.uint8)
    wanted[3, 0] = 255  # NO_EXPERT: left out
    assert buf.add(other, np.ones(4, bool), wanted) == 11 and len(buf) == 11
    labels = {k: v[:11] for k, v in buf.cols.items()}  # every frame once, in order
    assert labels["features"].shape == (11, 1, 8)
    assert learner.update(cols, w, labels)["label_loss"] > 0
    for _ in range(150):
        out = learner.update(cols, w, labels)
    with torch.no_grad():
        greedy = learner.agent(agent_batch(labels)).argmax(-1).numpy()
    assert (greedy == labels["expert"][:, 0]).all() and out["label_loss"] < 0.1
    off = Learner(AlgorithmConfig(mixer="qmix", label_weight=0.0), "mlp", AGENT_CFG, N, S)
    assert off.update(cols, w, labels)["label_loss"] == 0.0
    assert buf.sample(5, np.random.default_rng(0))["kinematics"].shape[:2] == (5, 1)


def test_shield_veto_term_pushes_a_vetoed_action_below_the_one_the_shield_took():
    from services.mixer_trainer.learner import shield_veto_loss

    q = torch.zeros(1, 9)
    q[0, 4] = 1.0  # the vetoed action 4 leads the taken action 0 by 1.0: loss 1.0 + 0.8
    assert float(shield_veto_loss(q, torch.tensor([4]), torch.tensor([0]), 0.8)) == pytest.approx(1.8)
    q[0, 0] = 2.0  # the taken one leads by 1.0 > margin
    assert float(shield_veto_loss(q, torch.tensor([4]), torch.tensor([0]), 0.8)) == 0.0

    torch.manual_seed(0)
    learner = Learner(AlgorithmConfig(mixer="qmix", lr=3e-3), "mlp", AGENT_CFG, N, S)
    cols = sample_cols(b=5, seed=9)
    cols["proposed"] = ((cols["actions"].astype(int) + 3) % 9).astype(np.uint8)
    cols["proposed"][3:] = cols["actions"][3:]  # rows 3, 4: nothing vetoed
    w = np.ones(5, np.float32)
    b = agent_batch(cols)
    pick = lambda q, a: q.view(5, N, -1).gather(-1, torch.as_tensor(a.astype(np.int64)).unsqueeze(-1)).squeeze(-1)  # noqa: E731
    out = learner.update(cols, w)
    assert out["vetoed_share"] == pytest.approx(9 / 15) and out["veto_loss"] > 0
    for _ in range(150):
        out = learner.update(cols, w)
    with torch.no_grad():
        q = learner.agent(b)
    gap = (pick(q, cols["actions"]) - pick(q, cols["proposed"]))[:3]
    assert bool((gap > 0.5).all()) and out["veto_loss"] < 0.1  # the greedy choice left the vetoed actions
    off = Learner(AlgorithmConfig(mixer="qmix", veto_weight=0.0), "mlp", AGENT_CFG, N, S)
    assert off.update(cols, w)["veto_loss"] == 0.0


def test_named_recipe_applies_before_explicit_overrides():
    import argparse

    from services.mixer_trainer import cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    cfg = cli.build_config(p.parse_args(["--recipe", "dqfd", "--set", "task.demo_steps=800"]))
    assert cfg.task.demo_policy == "frontier" and cfg.task.demo_steps == 800 and cfg.algorithm.pretrain_updates == 1500
    assert cli.build_config(p.parse_args([])).task.demo_policy == ""
    with pytest.raises(SystemExit, match="unknown --recipe"):
        cli.build_config(p.parse_args(["--recipe", "nope"]))
