"""The agent's input arrays, and its ONNX Runtime path: export (graph incl. the TRG mask), INT8 dynamic quantisation.

`batch_arrays` / `frames_to_arrays` define the agent's named inputs (`features`, `kinematics`,
`mask`, `crop`) as NumPy arrays; `services.policy.model.frames_to_batch` wraps them as torch
tensors for training. The exported graph takes those inputs and returns `q` (B, 9); the batch
size is dynamic. `OnnxPolicy` plugs into `Decider` like a learned bundle; it is how a vessel's
policy process runs a bundle (the export cached beside it in the registry, `bundle.py`), so
the process never imports torch. Only `export_onnx` needs torch.
"""

from __future__ import annotations

import functools
import io
import logging
import tempfile
import threading
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from protocol.actions import NO_ACTION
from protocol.messages import N_KIN, N_TOKENS, EntityFrame
from services.perception.encoders import FEATURE_MODALITIES

INPUTS: tuple[str, ...] = ("features", "kinematics", "mask", "crop", "global", "last", "advice")
"""The agent's named inputs; a graph takes the first four and those its network reads (`global` since entity frame v2,
`last` and `advice`, int64, with `AgentConfig.last_action` / `AgentConfig.advice`)."""
ACTION_INPUTS: dict[str, str] = {
    "last": "each vessel's last applied action (AgentConfig.last_action)",
    "advice": "the planner's action on each frame (AgentConfig.advice)",
}
"""The per-frame action inputs (int64, one per frame; `NO_ACTION` where there is none) and what each is (for refusals)."""
_EXPORTING = threading.Lock()
"""torch.onnx.export keeps global state: two threads exporting at once fail."""


def batch_arrays(
    features_BF: np.ndarray, kinematics_BTK: np.ndarray, mask_BT: np.ndarray, crop_BCC: np.ndarray | None = None,
    global_BKGG: np.ndarray | None = None, last_B: np.ndarray | None = None, advice_B: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """The agent's input dict from stacked arrays (B may be B·N); float32 / bool / int64 (`last_B`), padded tokens zeroed.

    Padded tokens are zeroed so nothing non-finite in them can leak through attention; NaN
    in the crop reads as outside the harbour (-1), in the global view as nothing seen (0).
    """
    feats, kin, mask = np.asarray(features_BF, np.float32), np.asarray(kinematics_BTK, np.float32), np.asarray(mask_BT, bool)
    if kin.ndim != 3 or kin.shape[1:] != (N_TOKENS, N_KIN) or mask.shape != kin.shape[:2] or feats.shape[0] != kin.shape[0]:
        raise ValueError(f"batch shapes do not fit: features {tuple(feats.shape)}, kinematics {tuple(kin.shape)}, mask {tuple(mask.shape)}")
    kin = np.where(mask[..., None], np.nan_to_num(kin), np.float32(0.0))
    out = {"features": np.nan_to_num(feats), "kinematics": kin, "mask": mask}
    if crop_BCC is not None:
        out["crop"] = np.nan_to_num(np.asarray(crop_BCC, np.float32), nan=-1.0)
    if global_BKGG is not None:
        out["global"] = np.nan_to_num(np.asarray(global_BKGG, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    for key, given in (("last", last_B), ("advice", advice_B)):
        if given is not None:
            a = np.asarray(given, np.int64)
            if a.shape != (len(feats),):
                raise ValueError(f"{key!r} actions are {a.shape}, expected ({len(feats)},): one per frame")
            out[key] = a
    return out


def frames_to_arrays(frames: Sequence[EntityFrame], last_B: np.ndarray | None = None, advice_B: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Stack entity frames into the agent's input dict (leading dim B = len(frames)); no crop (global view) when any frame
    lacks one; `last_B` the vessels' last applied actions (`decide.Decider` keeps them), `advice_B` the planner's actions
    on the frames (`AgentConfig.advice`); None: not given."""
    if not frames:
        raise ValueError("frames_to_batch needs at least one entity frame")

    def stacked(arrays: list[np.ndarray]) -> np.ndarray | None:
        return np.stack(arrays) if all(a.shape == arrays[0].shape and a.size for a in arrays) else None

    return batch_arrays(
        np.stack([f.features for f in frames]), np.stack([f.kinematics for f in frames]), np.stack([f.mask for f in frames]),
        stacked([f.coverage_crop for f in frames]), stacked([f.coverage_global for f in frames]), last_B, advice_B,
    )


BATCH_DIM = "B"
"""The name of the exported graphs' batch dimension (`export_onnx`)."""


def export_onnx(agent, opset: int = 17) -> bytes:
    """The agent (an `nn.Module` from `build_agent`) as an ONNX model (TorchScript exporter; the TRG is traced into the graph)."""
    import torch
    from torch import nn

    class _DictInput(nn.Module):
        def __init__(self, agent: nn.Module) -> None:
            super().__init__()
            self.agent = agent

        def forward(self, features, kinematics, mask, crop, *extra):
            batch = {"features": features, "kinematics": kinematics, "mask": mask, "crop": crop}
            return self.agent({**batch, **dict(zip(names[4:], extra, strict=True))})

    cfg = agent.cfg
    example = (
        torch.zeros(2, cfg.feature_width),
        torch.zeros(2, N_TOKENS, N_KIN),
        torch.ones(2, N_TOKENS, dtype=torch.bool),
        torch.zeros(2, cfg.crop_size, cfg.crop_size),
    )
    names = list(INPUTS[:4])
    if getattr(cfg, "use_global", False):  # a graph only takes the inputs its network reads
        example, names = (*example, torch.zeros(2, cfg.global_channels, cfg.global_size, cfg.global_size)), [*names, "global"]
    if getattr(cfg, "last_action", False):
        example, names = (*example, torch.tensor([0, 1], dtype=torch.long)), [*names, "last"]
    if getattr(cfg, "advice", ""):
        example, names = (*example, torch.tensor([1, 0], dtype=torch.long)), [*names, "advice"]
    buf = io.BytesIO()
    with _EXPORTING, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about shape checks that are constant per config
        torch.onnx.export(
            _DictInput(agent.eval()),
            example,
            buf,
            dynamo=False,
            input_names=names,
            output_names=["q"],
            dynamic_axes={name: {0: BATCH_DIM} for name in (*names, "q")},
            opset_version=opset,
        )
    return buf.getvalue()


@functools.cache
def int8_reduce_range() -> bool:
    """True on a CPU without VNNI (`avx512_vnni` / `avx_vnni`): ONNX Runtime's u8 x s8 products there go
    through pmaddubsw, whose int16 sums saturate with 8-bit weights; 7-bit weights (`reduce_range`, the
    quantiser's documented remedy) keep them exact. Measured: on an AVX2-only AMD EPYC the full 8-bit
    range failed the INT8 tests' bounds that a VNNI machine passed (the default recipe agreed on 47 of 48
    held-out real frames; an untrained agent's |ΔQ| was 0.106 against the 0.1 bound); with 7-bit weights
    they pass."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return True
    return not ("avx512_vnni" in flags or "avx_vnni" in flags)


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
            quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8, reduce_range=int8_reduce_range())
            return dst.read_bytes()
    finally:
        root.setLevel(level)


def session(model: bytes, threads: int = 1, batch: int | None = None):
    """An ONNX Runtime CPU session pinned to `threads` intra-op threads.

    `batch` fixes the graph's batch dimension (`BATCH_DIM`): ONNX Runtime then folds the graph's
    shape arithmetic into constants, and a vessel's one-frame decision runs ~30 % faster (0.39 →
    0.27 ms for ggt-qmix-complex@3, the same Q-values bit for bit); such a session takes only that batch.
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if batch is not None:
        opts.add_free_dimension_override_by_name(BATCH_DIM, int(batch))
    return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])


def feature_width(sess) -> int:
    """Width of the Self feature the session's graph takes."""
    return int(sess.get_inputs()[INPUTS.index("features")].shape[-1])


def run(sess, batch: dict) -> np.ndarray:
    """Q (B, 9) for a batch dict from `frames_to_arrays` (or `frames_to_batch`'s tensors)."""
    wanted = {i.name: i for i in sess.get_inputs()}
    feed = {name: np.asarray(batch[name]) for name in INPUTS if name in batch and name in wanted}
    n = len(feed["features"])
    if "crop" not in feed:
        side = wanted["crop"].shape[-1]
        feed["crop"] = np.full((n, side, side), -1.0, np.float32)
    if "global" in wanted and "global" not in feed:
        feed["global"] = np.zeros((n, *wanted["global"].shape[1:]), np.float32)
    if "global" in feed:
        k = wanted["global"].shape[1]
        if isinstance(k, int) and feed["global"].ndim == 4 and feed["global"].shape[1] > k:
            feed["global"] = np.ascontiguousarray(feed["global"][:, :k])  # a graph from before the home-region channel
        elif isinstance(k, int) and feed["global"].ndim == 4 and feed["global"].shape[1] < k:
            raise ValueError(f"global view is {tuple(feed['global'].shape[1:])}, this agent needs {tuple(wanted['global'].shape[1:])}")
    for key, what in ACTION_INPUTS.items():
        if key in wanted:
            if key not in feed:
                raise ValueError(f"this agent reads {what}; the batch has no {key!r}")
            feed[key] = np.clip(feed[key].astype(np.int64), 0, NO_ACTION)
    return sess.run(["q"], feed)[0]


class OnnxPolicy:
    """A Decider policy backed by an ONNX Runtime session (same name and feature spec as its bundle)."""

    def __init__(
        self, name: str, feature_spec: str | None, feature_width: int, model, threads: int = 1,
        modalities: tuple[str, ...] = FEATURE_MODALITIES, one_frame: bool = False,
    ) -> None:  # fmt: skip
        """`model`: ONNX bytes, or a session already built by `session()`; `modalities`: the Self-feature slices it reads.

        `one_frame` (ONNX bytes only): decide one frame at a time on a session with the batch fixed to 1 (a vessel's
        policy process); a batch of several frames then gets a general session, built the first time one comes."""
        self.name, self.feature_spec, self.feature_width, self.modalities = name, feature_spec, feature_width, tuple(modalities)
        self.advisor = None
        """The planner whose action the graph reads (`advice` input), set by whoever loads a bundle with `AgentConfig.advice`."""
        self._model, self._threads = (bytes(model), threads) if isinstance(model, bytes | bytearray) else (None, threads)
        self._one = session(self._model, threads, batch=1) if one_frame and self._model is not None else None
        self._any = model if self._model is None else (None if self._one is not None else session(self._model, threads))

    @property
    def sess(self):
        """The session for batches of any size."""
        if self._any is None:
            self._any = session(self._model, self._threads)
        return self._any

    def evaluate(self, frames: Sequence[EntityFrame], batch: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray | None]:
        one = self._one is not None and len(batch["features"]) == 1
        q = run(self._one if one else self.sess, batch)
        return q, q
