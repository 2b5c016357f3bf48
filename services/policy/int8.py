"""INT8 recipes for a policy network on ONNX Runtime (docs/architecture.md §6, "INT8").

One job: turn a policy bundle's fp32 ONNX graph (`onnx_runtime.export_onnx`) into an INT8 graph
whose greedy action agrees with fp32, calibrated on real entity frames. Seams:
`collect_frames` (entity frames from the real sim + perception pipeline), `RECIPES` /
`quantize` (dynamic or static, per-channel weights, fp32 islands by module scope, optional
error-feedback rounding of the weights), `agreement` (argmax agreement and ties), and
`write_int8_model` / `load_int8_policy` (an INT8 file tied to one bundle's weights, for the
policy process). Offline tool: `python -m services.policy.int8 BUNDLE --out FILE.onnx`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from protocol.actions import NO_ACTION
from services.policy import onnx_runtime
from services.policy.baselines import make_advisor
from services.policy.bundle import BundleError, LoadedBundle, Registry
from services.policy.decide import advisor_for
from services.policy.model import batch_from_arrays

META_KEY = "usv_fleet_int8"
"""ONNX metadata key holding the JSON that ties an INT8 file to its bundle and recipe."""
WEIGHT_OPS = ("MatMul", "Gemm")
"""The only op types quantised: the TRG's additive −∞ mask, LayerNorm and softmax stay fp32."""


# ----------------------------------------------------------------------------- real frames


@dataclass(frozen=True)
class FrameSource:
    """Where calibration or evaluation frames come from: seeded episodes of the real sim + perception."""

    scenario: str = "complex"
    """Scenario the bundle is deployed in."""
    seed: int = 100
    """First world's seed; evaluation frames must use other seeds than calibration frames."""
    worlds: int = 2
    """Episodes run side by side (B worlds × N vessels frames per step)."""
    steps: int = 64
    """Decision steps per episode."""
    epsilon: float = 0.1
    """Share of random actions, so frames also cover states the greedy policy rarely visits."""


@dataclass
class Frames:
    """Stacked entity frames as the exported graph reads them (B frames)."""

    features_BF: np.ndarray
    kinematics_BTK: np.ndarray
    mask_BT: np.ndarray
    crop_BCC: np.ndarray
    source: dict = field(default_factory=dict)
    global_BKGG: np.ndarray | None = None
    """The global views, for a network that reads them (`AgentConfig.use_global`); None: a graph without that input."""
    last_B: np.ndarray | None = None
    """Each frame's last applied action, for a network that reads it (`AgentConfig.last_action`); None: a graph without it."""
    advice_B: np.ndarray | None = None
    """The advising planner's action on each frame (`AgentConfig.advice`); None: a graph without that input."""

    def __len__(self) -> int:
        return len(self.features_BF)

    def feed(self, sl: slice = slice(None)) -> dict[str, np.ndarray]:
        """ONNX Runtime inputs for frames `sl`."""
        out = {"features": self.features_BF[sl], "kinematics": self.kinematics_BTK[sl], "mask": self.mask_BT[sl], "crop": self.crop_BCC[sl]}
        if self.global_BKGG is not None:
            out["global"] = self.global_BKGG[sl]
        if self.last_B is not None:
            out["last"] = self.last_B[sl]
        return out if self.advice_B is None else {**out, "advice": self.advice_B[sl]}

    def batch(self, sl: slice = slice(None)) -> dict[str, torch.Tensor]:
        """The agent's input dict for frames `sl`."""
        glob = None if self.global_BKGG is None else self.global_BKGG[sl]
        last = None if self.last_B is None else self.last_B[sl]
        advice = None if self.advice_B is None else self.advice_B[sl]
        return batch_from_arrays(self.features_BF[sl], self.kinematics_BTK[sl], self.mask_BT[sl], self.crop_BCC[sl], glob, last, advice)

    def chunks(self, size: int = 64) -> Iterator[dict[str, np.ndarray]]:
        for i in range(0, len(self), size):
            yield self.feed(slice(i, i + size))


def collect_frames(agent: nn.Module, source: FrameSource, encoders=None) -> Frames:
    """Entity frames of `source`'s episodes through `BatchedPerception`, the sim driven by `agent` (ε-greedy)."""
    from services.perception.pipeline import BatchedPerception
    from services.sim.config import make_config
    from services.sim.core import BatchedSim

    cfg = make_config(source.scenario)
    sim = BatchedSim(cfg, batch=source.worlds, seed=source.seed, sensors=True)
    per = BatchedPerception(n_usv=sim.n_usv, batch=source.worlds, cfg=cfg, encoders=encoders)
    rng = np.random.default_rng(source.seed)
    parts: list[dict[str, torch.Tensor]] = []
    last = np.full(source.worlds * sim.n_usv, NO_ACTION, np.int64)
    advisor = make_advisor(getattr(agent.cfg, "advice", ""), cfg, batch=source.worlds)
    slots = np.arange(source.worlds * sim.n_usv)
    for _ in range(source.steps):
        msgs = [m for b in range(source.worlds) for m in sim.sensor_messages_batch(b)]
        frames = per.step(sim.time_s, msgs)
        advice = None if advisor is None else np.asarray(advisor.decide(frames, slots=slots), np.int64)
        batch = batch_from_arrays(*_stack(frames), last, advice if advice is not None else np.full(len(slots), NO_ACTION))
        with torch.inference_mode():
            act = agent(batch).argmax(-1).numpy()
        explore = rng.random(act.shape) < source.epsilon
        act = np.where(explore, rng.integers(0, 9, act.shape), act)
        sim.step(act.reshape(source.worlds, sim.n_usv))
        parts.append(batch)
        last = act
    cat = {k: torch.cat([p[k] for p in parts]).numpy() for k in ("features", "kinematics", "mask", "crop", "global", "last", "advice")}
    glob = cat["global"][:, : agent.cfg.global_channels] if getattr(agent.cfg, "use_global", False) else None  # the channels its graph takes
    last_B = cat["last"] if getattr(agent.cfg, "last_action", False) else None
    advice_B = cat["advice"] if getattr(agent.cfg, "advice", "") else None
    return Frames(cat["features"], cat["kinematics"], cat["mask"], cat["crop"], source=asdict(source), global_BKGG=glob, last_B=last_B,
                  advice_B=advice_B)


def _stack(frames) -> tuple[np.ndarray, ...]:
    return (
        np.stack([f.features for f in frames]),
        np.stack([f.kinematics for f in frames]),
        np.stack([f.mask for f in frames]),
        np.stack([f.coverage_crop for f in frames]),
        np.stack([f.coverage_global for f in frames]),
    )


# ----------------------------------------------------------------------------- recipes


@dataclass(frozen=True)
class Int8Recipe:
    """One way to quantise the agent graph."""

    name: str
    mode: str
    """`dynamic` (activation ranges per call) or `static` (ranges from calibration frames, QDQ)."""
    per_channel: bool
    """One weight scale per output channel instead of one per matrix."""
    keep_fp32: tuple[str, ...] = ()
    """Node-name scopes of the exported graph left in fp32 (`/attn/`, `/q_head/`, `/embed/self_proj/`)."""
    error_feedback: bool = False
    """Round the weights column by column, pushing each rounding error onto the columns not yet
    rounded, weighted by the calibration inputs' second moments (GPTQ), instead of to nearest."""
    doc: str = ""


ATTENTION = "/attn/"
Q_HEAD = "/q_head/"
SELF_PROJ = "/embed/self_proj/"

EMBED = "/embed/"

RECIPES: dict[str, Int8Recipe] = {
    r.name: r
    for r in (
        Int8Recipe("dynamic", "dynamic", False, doc="ORT dynamic, one scale per weight matrix (onnx_runtime.quantize_int8)"),
        Int8Recipe("dynamic-pc", "dynamic", True, doc="ORT dynamic, per-channel weights"),
        Int8Recipe("static-pc", "static", True, doc="static QDQ, per-channel weights, activation ranges from real frames"),
        Int8Recipe("static-pc-attn32", "static", True, (ATTENTION,), doc="static-pc, attention in fp32"),
        Int8Recipe("static-pc-attn32-q32", "static", True, (ATTENTION, Q_HEAD), doc="static-pc, attention and Q-head in fp32"),
        Int8Recipe("dynamic-pc-attn32-q32", "dynamic", True, (ATTENTION, Q_HEAD), doc="dynamic-pc, attention and Q-head in fp32"),
        Int8Recipe("dynamic-pc-ef", "dynamic", True, error_feedback=True, doc="dynamic-pc, error-feedback weight rounding"),
        Int8Recipe("dynamic-pc-ef-attn32-q32", "dynamic", True, (ATTENTION, Q_HEAD), True, doc="dynamic-pc-ef, attention and Q-head in fp32"),
        Int8Recipe("dynamic-pc-ef-attn32-q32-self32", "dynamic", True, (ATTENTION, Q_HEAD, SELF_PROJ), True,
                   doc="dynamic-pc-ef-attn32-q32, the Self-feature projection in fp32 too"),
        Int8Recipe("dynamic-pc-ef-ff", "dynamic", True, (ATTENTION, Q_HEAD, EMBED), True,
                   doc="dynamic-pc-ef, only the blocks' feed-forward layers in INT8 (attention, Q-head, embedding fp32)"),
    )
}
DEFAULT_RECIPE = "dynamic-pc-ef-ff"
"""The recipe `write_int8_model` uses unless told otherwise: the one that agreed ≥ 99 % on held-out
frames of `ggt-qmix-complex@2` (benchmarks/policy_inference.py, section 5)."""


def weight_nodes(model) -> list[tuple[str, str, str, bool]]:
    """(node name, activation input, weight initializer, weight is (out, in)) of every MatMul/Gemm with a constant weight."""
    init = {i.name for i in model.graph.initializer}
    out = []
    for n in model.graph.node:
        if n.op_type in WEIGHT_OPS and len(n.input) > 1 and n.input[1] in init:
            trans_b = next((a.i for a in n.attribute if a.name == "transB"), 0)
            out.append((n.name, n.input[0], n.input[1], n.op_type == "Gemm" and bool(trans_b)))
    return out


def excluded_nodes(model, scopes: tuple[str, ...]) -> list[str]:
    """Names of the MatMul/Gemm nodes under `scopes`; a Gemm also under the name ORT's dynamic quantiser gives it."""
    names = [n.name for n in model.graph.node if n.op_type in WEIGHT_OPS and any(s in n.name for s in scopes)]
    gemms = {n.name for n in model.graph.node if n.op_type == "Gemm"}
    return names + [f"{n}_MatMul" for n in names if n in gemms]


class _Reader:
    """A CalibrationDataReader over `Frames` (ORT's protocol: `get_next` until None)."""

    def __init__(self, frames: Frames) -> None:
        self._it = frames.chunks()

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)

    def rewind(self) -> None:  # ORT calls this between calibration passes on some versions
        pass


@contextlib.contextmanager
def _quiet():
    """ORT's quantiser logs a warning per (integer) mask tensor it rightly leaves alone."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        yield
    finally:
        root.setLevel(level)


def quantize(model_fp32: bytes, recipe: Int8Recipe | str, calibration: Frames | None = None) -> bytes:
    """The INT8 graph of `model_fp32` under `recipe`; static and error-feedback recipes need `calibration`."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_dynamic, quantize_static

    recipe = RECIPES[recipe] if isinstance(recipe, str) else recipe
    if recipe.mode not in ("dynamic", "static"):
        raise ValueError(f"recipe {recipe.name!r}: mode {recipe.mode!r}, need 'dynamic' or 'static'")
    if (recipe.mode == "static" or recipe.error_feedback) and (calibration is None or len(calibration) == 0):
        raise ValueError(f"recipe {recipe.name!r} needs calibration frames (collect_frames); got none")
    graph = onnx.load_from_string(model_fp32)
    exclude = excluded_nodes(graph, recipe.keep_fp32) or None
    with tempfile.TemporaryDirectory() as tmp, _quiet():
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(model_fp32)
        if recipe.mode == "dynamic":
            quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8, per_channel=recipe.per_channel, op_types_to_quantize=list(WEIGHT_OPS),
                             nodes_to_exclude=exclude, reduce_range=onnx_runtime.int8_reduce_range())  # fmt: skip
        else:
            quantize_static(
                str(src), str(dst), _Reader(calibration), quant_format=QuantFormat.QDQ, per_channel=recipe.per_channel,
                activation_type=QuantType.QInt8, weight_type=QuantType.QInt8, op_types_to_quantize=list(WEIGHT_OPS),
                nodes_to_exclude=exclude, calibrate_method=CalibrationMethod.MinMax, reduce_range=onnx_runtime.int8_reduce_range(),
            )
        out = dst.read_bytes()
    if recipe.error_feedback:
        out = _error_feedback(graph, onnx.load_from_string(out), calibration)
    return out


# ----------------------------------------------------------------------------- error-feedback rounding


def _input_moments(graph, names: list[str], frames: Frames) -> dict[str, np.ndarray]:
    """XᵀX (in × in, float64) of each named activation over every calibration row (frames × tokens)."""
    import onnx

    probe = onnx.ModelProto()
    probe.CopyFrom(graph)
    have = {o.name for o in probe.graph.output}
    for n in names:
        if n not in have:
            probe.graph.output.append(onnx.helper.make_empty_tensor_value_info(n))
            have.add(n)
    sess = onnx_runtime.session(probe.SerializeToString())
    moments: dict[str, np.ndarray] = {}
    for feed in frames.chunks(256):
        for n, x in zip(names, sess.run(names, feed)):
            x = x.reshape(-1, x.shape[-1]).astype(np.float64)
            moments[n] = moments.get(n, 0.0) + x.T @ x
    return moments


def error_feedback_round(w_OI: np.ndarray, scale_O: np.ndarray, xtx_II: np.ndarray, damp: float = 0.01) -> np.ndarray:
    """int8 (out, in) weights on the grid `scale_O`, minimising ‖X·Wᵀ − X·Qᵀ‖ column by column (GPTQ)."""
    w = w_OI.astype(np.float64).copy()
    h = xtx_II.copy()
    dead = np.diag(h) == 0  # inputs never seen non-zero: round to nearest, push nothing
    h[dead, dead] = 1.0
    h += damp * np.mean(np.diag(h)) * np.eye(len(h))
    u = np.linalg.cholesky(np.linalg.inv(h)).T
    s = np.maximum(scale_O.astype(np.float64), 1e-12)
    q = np.zeros(w.shape, np.int8)
    for j in range(w.shape[1]):
        qj = np.clip(np.round(w[:, j] / s), -127, 127)
        q[:, j] = qj
        err = (w[:, j] - qj * s) / u[j, j]
        w[:, j + 1 :] -= np.outer(err, u[j, j + 1 :])
    return q


def _error_feedback(graph_fp32, graph_int8, frames: Frames) -> bytes:
    """Re-round every quantised weight of `graph_int8` with `error_feedback_round`, keeping ORT's scales."""
    from onnx import numpy_helper

    init = {i.name: i for i in graph_int8.graph.initializer}
    fp32 = {i.name: i for i in graph_fp32.graph.initializer}
    axis_of = {n.input[0]: next((a.i for a in n.attribute if a.name == "axis"), 1) for n in graph_int8.graph.node if n.op_type == "DequantizeLinear"}
    jobs = []
    for _, x, w, out_in in weight_nodes(graph_fp32):
        for qname in (f"{w}_quantized", f"{w}_Transposed_quantized"):
            if qname in init and qname.replace("_quantized", "_scale") in init:
                # stored (out, in) when a DequantizeLinear reads it along axis 0; else (in, out)
                stored_oi = axis_of.get(qname, 1) == 0
                jobs.append((x, w, out_in, qname, stored_oi))
    moments = _input_moments(graph_fp32, sorted({j[0] for j in jobs}), frames)
    for x, w, out_in, qname, stored_oi in jobs:
        w_fp = numpy_helper.to_array(fp32[w])
        w_oi = w_fp if out_in else w_fp.T
        scale = numpy_helper.to_array(init[qname.replace("_quantized", "_scale")]).reshape(-1)
        if scale.size != w_oi.shape[0]:
            continue  # per-tensor scale: nothing per channel to keep, left as ORT rounded it
        q_oi = error_feedback_round(w_oi, scale, moments[x])
        init[qname].CopyFrom(numpy_helper.from_array(q_oi if stored_oi else np.ascontiguousarray(q_oi.T), qname))
    return graph_int8.SerializeToString()


# ----------------------------------------------------------------------------- agreement


TIE_EPS = 1e-3
"""Frames whose top-2 fp32 Q-values lie this close are ties: either action is the policy's choice."""


def agreement(q_ref_BA: np.ndarray, q_BA: np.ndarray, tie_eps: float = TIE_EPS) -> dict:
    """Argmax agreement of `q_BA` with the fp32 reference, its disagreements and how many of them are ties."""
    top2 = np.sort(q_ref_BA, -1)[:, -2:]
    tie = (top2[:, 1] - top2[:, 0]) < tie_eps
    differ = q_BA.argmax(-1) != q_ref_BA.argmax(-1)
    return {
        "frames": int(len(q_BA)),
        "argmax_agreement": float(1.0 - differ.mean()),
        "disagreements": int(differ.sum()),
        "ties": int(tie.sum()),
        "tie_disagreements": int((differ & tie).sum()),
        "max_abs_dq": float(np.abs(q_BA - q_ref_BA).max()),
    }


def q_values(sess, frames: Frames, batch: int = 1) -> np.ndarray:
    """Q (B, 9) of an ONNX Runtime session over `frames`, `batch` frames per call (1: as deployed;
    a dynamic recipe's activation ranges are per call, so its Q-values depend on the batch)."""
    return np.concatenate([sess.run(["q"], feed)[0] for feed in frames.chunks(batch)])


# ----------------------------------------------------------------------------- deployment


def write_int8_model(bundle: LoadedBundle, path: str | Path, recipe: str = DEFAULT_RECIPE, calibration: Frames | None = None,
                     source: FrameSource | None = None) -> dict:
    """Quantise `bundle` with `recipe` (calibrating on `calibration`, else on `source`'s episodes) into `path`; its metadata."""
    import onnx

    rec = RECIPES[recipe]
    if calibration is None and (rec.mode == "static" or rec.error_feedback):
        calibration = collect_frames(bundle.agent, source or FrameSource())
    model = onnx.load_from_string(quantize(onnx_runtime.export_onnx(bundle.agent), rec, calibration))
    meta = {
        "bundle": bundle.ref,
        "weights_sha256": bundle.header["weights_sha256"],
        "feature_spec": bundle.feature_spec,
        "recipe": asdict(rec),
        "calibration": {"frames": len(calibration), **calibration.source} if calibration is not None else None,
    }
    model.metadata_props.add(key=META_KEY, value=json.dumps(meta))
    path = Path(path)
    path.write_bytes(model.SerializeToString())
    return meta


def read_int8_meta(path: str | Path) -> dict:
    """The metadata `write_int8_model` stored in an INT8 file."""
    import onnx

    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one kind of refusal
        raise BundleError(f"INT8 model {path} is not a readable ONNX file: {exc}") from exc
    props = {p.key: p.value for p in model.metadata_props}
    if META_KEY not in props:
        raise BundleError(f"INT8 model {path} has no {META_KEY} metadata; write it with services.policy.int8.write_int8_model")
    return json.loads(props[META_KEY])


def load_int8_policy(path: str | Path, bundle: LoadedBundle, threads: int = 1, scenario_cfg=None) -> onnx_runtime.OnnxPolicy:
    """A Decider policy on the INT8 file at `path`, refused unless it was made from `bundle`'s weights. A bundle that
    reads a planner's advice gets that planner as `advisor`, for `scenario_cfg` (default: the complex harbour)."""
    meta = read_int8_meta(path)
    if meta.get("weights_sha256") != bundle.header["weights_sha256"]:
        raise BundleError(f"INT8 model {path} was made from {meta.get('bundle')} (other weights), not {bundle.ref}; rewrite it for this bundle")
    policy = onnx_runtime.OnnxPolicy(bundle.ref, bundle.feature_spec, bundle.agent.cfg.feature_width, Path(path).read_bytes(), threads, bundle.agent.cfg.modalities)
    policy.advisor = advisor_for(getattr(bundle.agent.cfg, "advice", ""), scenario_cfg)
    return policy


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Write the INT8 ONNX model of a policy bundle, calibrated on real frames.")
    ap.add_argument("bundle", help="registry reference, e.g. ggt-qmix-complex@latest")
    ap.add_argument("--out", required=True, type=Path, help="where to write the .onnx file")
    ap.add_argument("--recipe", default=DEFAULT_RECIPE, choices=sorted(RECIPES))
    ap.add_argument("--registry", type=Path, default=None, help="registry folder (default models/)")
    ap.add_argument("--seed", type=int, default=FrameSource.seed, help="first calibration episode's seed")
    ap.add_argument("--worlds", type=int, default=FrameSource.worlds)
    ap.add_argument("--steps", type=int, default=FrameSource.steps)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    reg = Registry(args.registry) if args.registry else Registry()
    try:
        bundle = reg.load(args.bundle)
    except BundleError as exc:
        print(f"int8: {exc}", file=sys.stderr)
        return 2
    meta = write_int8_model(bundle, args.out, args.recipe, source=FrameSource(seed=args.seed, worlds=args.worlds, steps=args.steps))
    print(json.dumps(meta, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
