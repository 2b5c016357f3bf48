"""ONNX Runtime path for an agent network: export (graph incl. the TRG mask), INT8 dynamic quantisation.

The exported graph takes the batch dict's tensors as named inputs (`features`, `kinematics`,
`mask`, `crop`) and returns `q` (B, 9); the batch size is dynamic. `OnnxPolicy` plugs into
`Decider` like a learned bundle. Used by `benchmarks/policy_inference.py`; opt-in for
deployment.
"""

from __future__ import annotations

import io
import logging
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from protocol.messages import N_KIN, N_TOKENS, EntityFrame

INPUTS: tuple[str, ...] = ("features", "kinematics", "mask", "crop")


class _DictInput(nn.Module):
    def __init__(self, agent: nn.Module) -> None:
        super().__init__()
        self.agent = agent

    def forward(self, features, kinematics, mask, crop):
        return self.agent({"features": features, "kinematics": kinematics, "mask": mask, "crop": crop})


def export_onnx(agent: nn.Module, opset: int = 17) -> bytes:
    """The agent as an ONNX model (TorchScript exporter; the TRG is traced into the graph)."""
    cfg = agent.cfg
    example = (
        torch.zeros(2, cfg.feature_width),
        torch.zeros(2, N_TOKENS, N_KIN),
        torch.ones(2, N_TOKENS, dtype=torch.bool),
        torch.zeros(2, cfg.crop_size, cfg.crop_size),
    )
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about shape checks that are constant per config
        torch.onnx.export(
            _DictInput(agent.eval()),
            example,
            buf,
            dynamo=False,
            input_names=list(INPUTS),
            output_names=["q"],
            dynamic_axes={name: {0: "B"} for name in (*INPUTS, "q")},
            opset_version=opset,
        )
    return buf.getvalue()


def quantize_int8(model: bytes) -> bytes:
    """ONNX Runtime dynamic quantisation: int8 weights for MatMul/Gemm, activations quantised per call."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # the quantiser warns on the (integer) mask tensors it rightly leaves alone
    try:
        with tempfile.TemporaryDirectory() as tmp:
            src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
            src.write_bytes(model)
            quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8)
            return dst.read_bytes()
    finally:
        root.setLevel(level)


def session(model: bytes, threads: int = 1):
    """An ONNX Runtime CPU session pinned to `threads` intra-op threads."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])


def run(sess, batch: dict[str, torch.Tensor]) -> np.ndarray:
    """Q (B, 9) for a batch dict from `frames_to_batch`."""
    feed = {name: batch[name].numpy() for name in INPUTS if name in batch}
    if "crop" not in feed:
        side = sess.get_inputs()[INPUTS.index("crop")].shape[-1]
        feed["crop"] = np.full((len(feed["features"]), side, side), -1.0, np.float32)
    return sess.run(["q"], feed)[0]


class OnnxPolicy:
    """A Decider policy backed by an ONNX Runtime session (same name and feature spec as its bundle)."""

    def __init__(self, name: str, feature_spec: str | None, feature_width: int, model, threads: int = 1) -> None:
        """`model`: ONNX bytes, or a session already built by `session()`."""
        self.name, self.feature_spec, self.feature_width = name, feature_spec, feature_width
        self.sess = session(model, threads) if isinstance(model, bytes | bytearray) else model

    def evaluate(self, frames: Sequence[EntityFrame], batch: dict[str, torch.Tensor]) -> tuple[np.ndarray, np.ndarray | None]:
        q = run(self.sess, batch)
        return q, q
