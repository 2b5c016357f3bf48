"""ONNX Runtime path: the exported graph (TRG included) gives the eager Q-values; INT8 stays close."""

from __future__ import annotations

import numpy as np
import torch

from protocol.messages import ActionFlag
from services.policy import onnx_runtime
from services.policy.decide import Decider
from services.policy.model import AgentConfig, build_agent, frames_to_batch
from tests.policy_frames import DIMS, SPEC, make_frame, random_frame


def test_onnx_export_matches_eager_for_any_batch_size_and_padding():
    torch.manual_seed(0)
    agent = build_agent("ggt", AgentConfig(feature_dims=DIMS)).eval()
    model = onnx_runtime.export_onnx(agent)
    sess = onnx_runtime.session(model)
    for n in (1, 3, 17):
        frames = [random_frame(np.random.default_rng(100 * n + i)) for i in range(n)]
        batch = frames_to_batch(frames)
        with torch.inference_mode():
            q = agent(batch).numpy()
        assert np.abs(onnx_runtime.run(sess, batch) - q).max() < 1e-4
    int8 = onnx_runtime.session(onnx_runtime.quantize_int8(model))
    batch = frames_to_batch([random_frame(np.random.default_rng(i)) for i in range(64)])
    with torch.inference_mode():
        q = agent(batch).numpy()
    assert np.abs(onnx_runtime.run(int8, batch) - q).max() < 0.1


def test_onnx_policy_drives_the_decider():
    torch.manual_seed(0)
    agent = build_agent("ggt", AgentConfig(feature_dims=DIMS, feature_spec=SPEC)).eval()
    d = Decider(onnx_runtime.OnnxPolicy("ggt@1", SPEC, agent.cfg.feature_width, onnx_runtime.export_onnx(agent)))
    f = make_frame(seed=4)
    a = d.decide(f)
    with torch.inference_mode():
        q = agent(frames_to_batch([f]))[0].numpy()
    assert np.allclose(a.q_values, q, atol=1e-4) and a.bundle == "ggt@1"
    assert d.decide(make_frame(spec="other")).flags == ActionFlag.FAILSAFE


def test_service_loads_a_bundle_into_onnx_runtime(tmp_path):
    import pytest

    from services.policy.bundle import BundleError, Registry
    from services.policy.service import load_policy

    torch.manual_seed(0)
    reg = Registry(tmp_path)
    reg.publish(build_agent("ggt", AgentConfig(feature_dims=DIMS, feature_spec=SPEC)), "ggt")
    eager, onnx = load_policy("ggt@1", reg), load_policy("ggt@1", reg, runtime="onnx")
    assert isinstance(onnx, onnx_runtime.OnnxPolicy) and onnx.name == eager.name == "ggt@1"
    frames = [random_frame(np.random.default_rng(i)) for i in range(4)]
    batch = frames_to_batch(frames)
    assert np.abs(onnx.evaluate(frames, batch)[0] - eager.evaluate(frames, batch)[0]).max() < 1e-4
    one = onnx_runtime.OnnxPolicy("x", None, 0, onnx_runtime.export_onnx(eager.bundle.agent), one_frame=True)
    assert one._any is None  # a vessel's policy builds only the batch-1 session
    singles = np.concatenate([one.evaluate([f], frames_to_batch([f]))[0] for f in frames])
    assert np.abs(singles - eager.evaluate(frames, batch)[0]).max() < 1e-4
    assert one._any is None and np.abs(one.evaluate(frames, batch)[0] - singles).max() < 1e-4  # a batch: the general session
    with pytest.raises(BundleError, match="unknown runtime"):
        load_policy("ggt@1", reg, runtime="tensorrt")
