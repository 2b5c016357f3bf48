"""INT8 recipes (services/policy/int8.py): calibrated on real frames, the INT8 graph keeps fp32's greedy action."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper

from protocol.messages import ActionFlag
from services.policy import int8, onnx_runtime
from services.policy.bundle import BundleError, Registry
from services.policy.decide import Decider, LearnedPolicy
from tests.policy_frames import make_frame

AGREE_MIN = 0.95
"""On 48 held-out frames: the default recipe measured 99 %+ on thousands; a broken quantiser lands far below."""


MAX_DQ = 0.25
"""Largest |ΔQ| the default recipe may give on those frames (measured 0.10; plain dynamic 0.33, static per-channel 0.83)."""


@pytest.fixture(scope="module")
def bundle():
    return Registry().load("ggt-qmix-complex@latest")


@pytest.fixture(scope="module")
def frames(bundle):
    torch.set_num_threads(1)
    cal = int8.collect_frames(bundle.agent, int8.FrameSource(seed=100, worlds=1, steps=6))
    held = int8.collect_frames(bundle.agent, int8.FrameSource(seed=7, worlds=1, steps=6))
    return cal, held


@pytest.fixture(scope="module")
def default_model(bundle, frames):
    return int8.quantize(onnx_runtime.export_onnx(bundle.agent), int8.DEFAULT_RECIPE, frames[0])


def _agreement(bundle, model: bytes, held: int8.Frames) -> dict:
    with torch.inference_mode():
        q_ref = bundle.agent(held.batch()).numpy()
    return int8.agreement(q_ref, int8.q_values(onnx_runtime.session(model), held))


def test_frames_come_from_the_real_pipeline(bundle, frames):
    cal, held = frames
    assert len(cal) == len(held) == 6 * 8  # one complex world: 8 vessels a step
    assert cal.features_BF.shape[1] == bundle.agent.cfg.feature_width
    assert cal.mask_BT[:, 0].all() and cal.mask_BT.sum() > len(cal)  # Self always, some tracked contacts
    assert not np.array_equal(cal.features_BF, held.features_BF)  # other seeds, other frames


def test_default_recipe_agrees_with_fp32_on_held_out_real_frames(bundle, frames, default_model):
    a = _agreement(bundle, default_model, frames[1])
    assert a["argmax_agreement"] >= AGREE_MIN, a
    assert a["max_abs_dq"] < MAX_DQ, a
    assert any(n.op_type == "MatMulInteger" for n in onnx.load_from_string(default_model).graph.node)


def test_a_broken_quantiser_fails_the_agreement_bound(bundle, frames, default_model):
    model = onnx.load_from_string(default_model)
    for init in model.graph.initializer:  # every INT8 weight scale off by 8x: what a wrong axis or range would do
        if init.name.endswith("_scale") and init.data_type == onnx.TensorProto.FLOAT and init.dims:
            init.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(init) * 8.0, init.name))
    assert _agreement(bundle, model.SerializeToString(), frames[1])["argmax_agreement"] < AGREE_MIN


def test_error_feedback_rounding_beats_rounding_to_nearest():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((512, 32)) @ rng.standard_normal((32, 32))  # correlated inputs
    w = rng.standard_normal((16, 32))
    scale = np.abs(w).max(1) / 127
    nearest = np.clip(np.round(w / scale[:, None]), -127, 127)
    fed = int8.error_feedback_round(w, scale, x.T @ x).astype(np.float64)
    err = lambda q: np.linalg.norm(x @ (w - q * scale[:, None]).T)  # noqa: E731
    assert err(fed) < 0.8 * err(nearest)


def test_kept_scopes_stay_fp32(bundle, frames):
    model = onnx.load_from_string(int8.quantize(onnx_runtime.export_onnx(bundle.agent), "dynamic-pc-attn32-q32"))
    quantised = [n.name for n in model.graph.node if n.op_type == "MatMulInteger"]
    assert quantised and not any(s in n for n in quantised for s in (int8.ATTENTION, int8.Q_HEAD))


def test_static_recipe_without_frames_is_refused(bundle):
    with pytest.raises(ValueError, match="needs calibration frames"):
        int8.quantize(onnx_runtime.export_onnx(bundle.agent), "static-pc", None)


def test_written_model_drives_the_decider_only_for_its_own_bundle(bundle, frames, tmp_path):
    path = tmp_path / "complex.int8.onnx"
    meta = int8.write_int8_model(bundle, path, calibration=frames[0])
    assert meta["bundle"] == bundle.ref and meta["recipe"]["name"] == int8.DEFAULT_RECIPE
    policy = int8.load_int8_policy(path, bundle)
    f = make_frame(seed=3, spec=bundle.feature_spec, width=bundle.agent.cfg.feature_width)
    a = Decider(policy).decide(f)
    q = Decider(LearnedPolicy(bundle)).decide(f).q_values  # fp32 on the same frame, fed what the bundle reads
    assert a.bundle == bundle.ref and np.abs(np.asarray(a.q_values) - np.asarray(q)).max() < 0.5
    other = Registry().load("ggt-qmix-simple@latest")
    with pytest.raises(BundleError, match="other weights"):
        int8.load_int8_policy(path, other)
    bare = tmp_path / "bare.onnx"
    bare.write_bytes(onnx_runtime.export_onnx(bundle.agent))
    with pytest.raises(BundleError, match="no usv_fleet_int8 metadata"):
        int8.load_int8_policy(bare, bundle)
    assert Decider(policy).decide(make_frame(spec="other")).flags == ActionFlag.FAILSAFE


def test_an_advised_bundle_calibrates_on_the_planners_advice_and_its_int8_policy_reads_it(bundle, tmp_path):
    """A bundle reading the frontier planner's advice: calibration frames carry the planner's actions, and the INT8
    policy carries the planner too, so through the Decider it acts as its fp32 bundle does on the same frames."""
    import dataclasses

    from protocol.actions import NO_ACTION
    from services.policy.decide import DeciderConfig
    from services.policy.model import build_agent
    from services.policy.shield import ShieldConfig

    torch.manual_seed(1)
    reg = Registry(tmp_path / "models")
    ref = reg.publish(build_agent(bundle.header["variant"], dataclasses.replace(bundle.agent.cfg, advice="frontier")), "ggt-qmix-complex")
    advised = reg.load(ref)
    cal = int8.collect_frames(advised.agent, int8.FrameSource(seed=100, worlds=1, steps=4))
    assert cal.advice_B is not None and (cal.advice_B < NO_ACTION).all() and len(set(cal.advice_B.tolist())) > 1
    int8.write_int8_model(advised, tmp_path / "advised.int8.onnx", calibration=cal)
    policy = int8.load_int8_policy(tmp_path / "advised.int8.onnx", advised)
    assert policy.advisor is not None and policy.advisor.name == "frontier"
    no_shield = DeciderConfig(shield=ShieldConfig(enabled=False))
    fp32, quantised = Decider(LearnedPolicy(advised), no_shield), Decider(policy, no_shield)
    frames = [make_frame(usv=i, seed=i, spec=advised.feature_spec, width=advised.agent.cfg.feature_width, xy=(40.0 + 30 * i, 50.0)) for i in range(8)]
    a, b = fp32.decide_batch(frames), quantised.decide_batch(frames)
    assert [x.action for x in a] == [x.action for x in b]
    assert max(np.abs(np.asarray(x.q_values) - np.asarray(y.q_values)).max() for x, y in zip(a, b)) < 0.5
