"""Agent networks: parameter counts, gated attention, NaN safety, batching, modality ablations."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from protocol.messages import TokenType
from services.policy.model import VARIANTS, AgentConfig, build_agent, count_parameters, frames_to_batch
from services.policy.trg import TRGConfig
from tests.policy_frames import DIMS, make_frame, random_frame


def _ggt_params(cfg: AgentConfig, feature_width: int) -> int:
    d, ff, kh, qh, c = cfg.d_model, cfg.ff_dim, cfg.kin_hidden, cfg.q_hidden, cfg.crop_size
    glob = (cfg.global_channels * cfg.global_size**2 * 2 * kh + 2 * kh) + (2 * kh * d + d) if cfg.use_global else 0
    embed = (feature_width * d + d) + (c * c * d + d) + (7 * kh + kh + kh * d + d) + 5 * d + glob
    block = 2 * d + (3 * d * d + 3 * d) + (d * d + d) + 2 * d + (d * ff + ff + ff * d + d)
    head = 2 * d + (d * qh + qh) + (qh * 9 + 9)
    return embed + cfg.n_layers * block + 2 * d + head


def test_parameter_counts_of_every_variant_at_default_widths():
    cfg = AgentConfig()
    counts = {v: count_parameters(build_agent(v, cfg)) for v in VARIANTS}
    assert counts["ggt"] == _ggt_params(cfg, 224) == 857_097
    assert _ggt_params(dataclasses.replace(cfg, use_global=False), 224) == 619_273 == count_parameters(build_agent("ggt", dataclasses.replace(cfg, use_global=False)))
    assert counts["transformer"] == counts["ggt"]  # same network, only the mask differs
    assert 0.55e6 <= counts["mlp"] <= 0.65e6  # paper: QMIX agent ≈0.6 M
    d = cfg.d_model
    assert counts["vision_only"] == counts["ggt"] - (64 + 32) * d
    assert counts["sonar_only"] == counts["ggt"] - (128 + 32) * d
    assert counts["state_only"] == counts["ggt"] - (128 + 64) * d
    block = count_parameters(build_agent("ggt", cfg).blocks[0])
    # no_tf: no blocks, no final norm, Q-head reads 2·d
    assert counts["no_tf"] == counts["ggt"] - 4 * block - 2 * d - (2 * d + d * cfg.q_hidden) + (4 * d + 2 * d * cfg.q_hidden)


def test_unknown_variant_is_refused_with_the_list():
    with pytest.raises(ValueError, match="ggt"):
        build_agent("gat")


def _ggt(**trg):
    torch.manual_seed(0)
    return build_agent("ggt", AgentConfig(feature_dims=DIMS, trg=TRGConfig(**trg))).eval()


def test_masked_attention_weight_is_exactly_zero_in_every_layer_and_head():
    agent = _ggt()
    frames = [random_frame(np.random.default_rng(s)) for s in range(8)]
    batch = frames_to_batch(frames)
    q, weights = agent.forward_with_attention(batch)
    mask = agent.mask(batch)
    assert len(weights) == 4 and weights[0].shape == (8, 4, 16, 16)
    blocked = torch.isneginf(mask).unsqueeze(1).expand_as(weights[0])
    assert blocked.any() and (~blocked).any()
    for w in weights:
        assert (w[blocked] == 0).all()
        assert (w[~blocked] > 0).all()
        assert torch.allclose(w.sum(-1), torch.ones(()))
    assert torch.isfinite(q).all()


def test_only_self_valid_gives_finite_q_even_with_garbage_behind_the_mask():
    f = make_frame()
    f.kinematics[1:] = np.nan  # padded rows hold NaN: they must not leak
    for v in VARIANTS:
        agent = build_agent(v, AgentConfig(feature_dims=DIMS)).eval()
        q = agent(frames_to_batch([f]))
        assert q.shape == (1, 9) and torch.isfinite(q).all(), v


def test_isolated_token_cannot_reach_self_under_gating_but_can_without():
    # contact 1 far away and static (no edge to anyone); contact 2 close (proximity edge)
    near = (5.0, 0.0, 0.0, 0.0, 1.0, int(TokenType.OBSTACLE_SURFACE))
    a = make_frame(contacts=[(29.0, 0.0, 0.0, 0.0, 1.0, 2), near])
    b = make_frame(contacts=[(29.0, 28.0, 0.0, 0.0, 4.0, 3), near])
    ggt = _ggt(cooperative_edges=False)
    transformer = build_agent("transformer", ggt.cfg)
    transformer.load_state_dict(ggt.state_dict())
    transformer.eval()
    qa, qb = ggt(frames_to_batch([a])), ggt(frames_to_batch([b]))
    assert torch.equal(qa, qb)
    assert not torch.allclose(transformer(frames_to_batch([a])), transformer(frames_to_batch([b])))


def test_batched_q_equals_one_frame_at_a_time():
    agent = _ggt()
    frames = [random_frame(np.random.default_rng(s), usv=s) for s in range(8)]
    q_all = agent(frames_to_batch(frames))
    for i, f in enumerate(frames):
        assert torch.allclose(q_all[i], agent(frames_to_batch([f]))[0], atol=1e-5)


def test_modality_ablation_ignores_the_other_slices():
    torch.manual_seed(0)
    agent = build_agent("vision_only", AgentConfig(feature_dims=DIMS)).eval()
    f = make_frame(seed=1)
    g = make_frame(seed=1)
    g.features[DIMS["vision"] :] = 123.0  # sonar and state slices changed
    h = make_frame(seed=1)
    h.features[0] += 1.0  # vision changed
    qf, qg, qh = (agent(frames_to_batch([x])) for x in (f, g, h))
    assert torch.equal(qf, qg) and not torch.equal(qf, qh)


def test_same_seed_builds_the_same_weights():
    def weights():
        torch.manual_seed(7)
        return build_agent("ggt", AgentConfig(feature_dims=DIMS)).state_dict()

    a, b = weights(), weights()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_config_round_trips_through_a_dict_and_refuses_unknown_fields():
    cfg = AgentConfig(feature_dims=DIMS, feature_spec="x", trg=TRGConfig(horizon_s=12.0), modalities=("sonar",))
    assert AgentConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown fields"):
        AgentConfig.from_dict({**cfg.to_dict(), "dropout": 0.1})
    assert dataclasses.replace(cfg).trg.horizon_s == 12.0


def test_wrong_feature_width_is_a_clear_error():
    agent = _ggt()
    with pytest.raises(ValueError, match="wide"):
        agent(frames_to_batch([make_frame(width=10)]))


@pytest.mark.parametrize("variant", VARIANTS)
def test_gradients_are_finite_through_masked_attention(variant):
    torch.manual_seed(0)
    agent = build_agent(variant, AgentConfig(feature_dims=DIMS)).train()
    frames = [make_frame()] + [random_frame(np.random.default_rng(s)) for s in range(5)]
    q = agent(frames_to_batch(frames))
    q.gather(1, torch.zeros(len(frames), 1, dtype=torch.long)).sum().backward()
    grads = [p.grad for p in agent.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_the_torch_batch_sanitises_exactly_as_the_numpy_batch_the_vessels_use():
    """`batch_from_arrays` (training, evaluation) and `onnx_runtime.batch_arrays` (the ONNX Runtime policy): the same rules."""
    from services.policy.model import batch_from_arrays
    from services.policy.onnx_runtime import batch_arrays

    rng = np.random.default_rng(1)
    m = 15
    feats, kin = rng.normal(size=(m, 224)).astype(np.float32), rng.normal(size=(m, 16, 7)).astype(np.float32)
    mask = rng.random((m, 16)) < 0.5
    crop = rng.choice([-1, 0, 1], (m, 16, 16)).astype(np.float16)  # the replay's dtype
    glob = rng.random((m, 3, 24, 24)).astype(np.float16)
    for x in (feats, kin):
        x.flat[::37], x.flat[5::41], x.flat[7::43] = np.nan, np.inf, -np.inf
    crop.flat[::13], glob.flat[::11], glob.flat[3::17] = np.nan, np.nan, np.inf
    want = batch_arrays(feats, kin, mask, crop, glob)
    got = batch_from_arrays(feats, kin, mask, crop, glob)
    assert set(got) == set(want)
    for k, v in want.items():
        assert got[k].dtype == torch.from_numpy(v).dtype and np.array_equal(got[k].numpy(), v, equal_nan=False), k
    with pytest.raises(ValueError, match="shapes do not fit"):
        batch_from_arrays(feats, kin[:, :8], mask)

