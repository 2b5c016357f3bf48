"""Frozen encoders: ResNet-18 for the camera, PointNet for sonar, MLP for the state.

The networks are torch modules (`Encoders`), which is what pretraining trains. A frozen
bundle runs them on one of two runtimes (`EncoderBundle.runtime_name`): `torch` (BatchNorm folded,
channels-last; the batched collector's, fastest per frame) or `numpy` (`NumpyEncoders`: the
same layers in NumPy, float32, BatchNorm folded), which the vessel's perception process uses
so that it never imports torch (~200 MB). `tests/test_lean_processes.py` holds the two to
each other (1e-4).

An encoder bundle is one safetensors file: fp16 weights plus, in its metadata, the JSON
config and the feature-spec id = sha256 over (canonical config JSON + every tensor's name,
shape and bytes). Loading (NumPy only) recomputes the id and refuses a bundle whose id does
not match.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from services.perception.config import DEFAULT_BUNDLE

STATE_DIM = 12
"""Inputs of the state MLP (see `state_vector`)."""


class EncoderBundleError(RuntimeError):
    """An encoder bundle that is missing, corrupt, or does not match its feature-spec id."""


@dataclass(frozen=True)
class EncoderConfig:
    """Architecture of the three encoders (part of the feature-spec id)."""

    resnet_width: int = 32
    """Channels of ResNet-18's first stage (64 is the classic width; 32 is 4x cheaper, see benchmark)."""
    vision_dim: int = 128
    sonar_dim: int = 64
    state_dim: int = 32
    pointnet_widths: tuple[int, ...] = (64, 128, 256)
    state_hidden: int = 64
    n_points: int = 1024
    sonar_scale_m: float = 60.0
    """Sonar coordinates are divided by the sonar range before the PointNet."""


@dataclass(frozen=True)
class FeatureSpec:
    """What the Self feature means: its layout and the bundle it came from."""

    id: str
    dims: dict = field(default_factory=dict)
    """{"vision": Fv, "sonar": Fs, "state": Fst}; features are laid out in that order."""

    @property
    def total(self) -> int:
        return sum(self.dims.values())


FEATURE_MODALITIES: tuple[str, ...] = ("vision", "sonar", "state")
"""The Self feature's slices, in their order in the vector (`FeatureSpec.dims`)."""
SPEC_MODALITY_SEP = ";"
"""An entity frame's `feature_spec` is the encoder bundle's id, or that id + ";" + the slices computed (comma-separated)."""


def check_modalities(modalities) -> tuple[str, ...]:
    """The modalities in layout order; refuses an unknown or an empty set."""
    got = tuple(modalities)
    bad = [m for m in got if m not in FEATURE_MODALITIES]
    if bad or not got:
        raise ValueError(f"modalities {list(got)}: choose from {list(FEATURE_MODALITIES)} (at least one)")
    return tuple(m for m in FEATURE_MODALITIES if m in got)


def frame_feature_spec(spec_id: str, modalities=FEATURE_MODALITIES) -> str:
    """The `feature_spec` an entity frame carries: `spec_id` when every slice is computed; else `spec_id;state` (say),
    the slices left out being zeros. A policy that reads a slice the frame lacks refuses it (`frame_provides`)."""
    mods = check_modalities(modalities)
    return spec_id if mods == FEATURE_MODALITIES else spec_id + SPEC_MODALITY_SEP + ",".join(mods)


def frame_provides(frame_spec: str, spec_id: str, needs=FEATURE_MODALITIES) -> bool:
    """Whether a frame of `frame_spec` carries every slice a policy trained on encoders `spec_id` reads (`needs`)."""
    base, sep, tail = frame_spec.partition(SPEC_MODALITY_SEP)
    if base != spec_id:
        return False
    return set(needs) <= (set(tail.split(",")) if sep else set(FEATURE_MODALITIES))


# ----------------------------------------------------------------------------- modules (torch: pretraining)

_TORCH_NAMES = ("BasicBlock", "ResNet18", "PointNet", "StateMLP", "Encoders", "fuse_resnet")


@functools.cache
def _torch_modules() -> dict:
    """The trainable torch modules by name, defined on first use: inference never imports torch."""
    import torch
    from torch import nn

    class BasicBlock(nn.Module):
        def __init__(self, cin: int, cout: int, stride: int) -> None:
            super().__init__()
            self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
            self.bn1 = nn.BatchNorm2d(cout)
            self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
            self.bn2 = nn.BatchNorm2d(cout)
            self.down = None
            if stride != 1 or cin != cout:
                self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            idn = x if self.down is None else self.down(x)
            y = torch.relu(self.bn1(self.conv1(x)))
            return torch.relu(self.bn2(self.conv2(y)) + idn)

    class ResNet18(nn.Module):
        """ResNet-18 (He et al.): 7×7/2 stem, max-pool, four stages of two basic blocks, avg-pool."""

        def __init__(self, width: int = 64, out_dim: int = 128) -> None:
            super().__init__()
            w = width
            self.stem = nn.Sequential(nn.Conv2d(3, w, 7, 2, 3, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))
            chans = [w, 2 * w, 4 * w, 8 * w]
            layers, cin = [], w
            for i, c in enumerate(chans):
                layers += [BasicBlock(cin, c, 1 if i == 0 else 2), BasicBlock(c, c, 1)]
                cin = c
            self.layers = nn.Sequential(*layers)
            self.head = nn.Linear(8 * w, out_dim)

        def forward(self, img_B3HW: torch.Tensor) -> torch.Tensor:
            x = self.layers(self.stem(img_B3HW))
            return torch.relu(self.head(x.mean(dim=(2, 3))))

    def _fuse_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
        std = (bn.running_var + bn.eps).sqrt()
        out = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding, bias=True)
        out.weight.data = conv.weight.data * (bn.weight.data / std)[:, None, None, None]
        out.bias.data = bn.bias.data - bn.running_mean * bn.weight.data / std
        return out

    def fuse_resnet(net: ResNet18) -> ResNet18:
        """Inference copy with every BatchNorm folded into its conv, channels-last (≈1.5× faster on one CPU thread)."""
        r = copy.deepcopy(net).eval()
        r.stem[0], r.stem[1] = _fuse_conv_bn(r.stem[0], r.stem[1]), nn.Identity()
        for b in r.layers:
            b.conv1, b.bn1 = _fuse_conv_bn(b.conv1, b.bn1), nn.Identity()
            b.conv2, b.bn2 = _fuse_conv_bn(b.conv2, b.bn2), nn.Identity()
            if b.down is not None:
                b.down = nn.Sequential(_fuse_conv_bn(b.down[0], b.down[1]))
        return r.to(memory_format=torch.channels_last).requires_grad_(False)

    class PointNet(nn.Module):
        """Shared per-point MLP, max-pool over points, linear head (Qi et al., without T-nets)."""

        def __init__(self, widths: tuple[int, ...] = (64, 128, 256), out_dim: int = 64) -> None:
            super().__init__()
            mods, cin = [], 3
            for c in widths:
                mods += [nn.Linear(cin, c), nn.ReLU(inplace=True)]
                cin = c
            self.mlp = nn.Sequential(*mods)
            self.head = nn.Linear(cin, out_dim)

        def forward(self, pts_BN3: torch.Tensor) -> torch.Tensor:
            return torch.relu(self.head(self.mlp(pts_BN3).amax(dim=1)))

    class StateMLP(nn.Module):
        def __init__(self, hidden: int = 64, out_dim: int = 32) -> None:
            super().__init__()
            self.net = nn.Sequential(nn.Linear(STATE_DIM, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out_dim), nn.ReLU(inplace=True))

        def forward(self, s_BS: torch.Tensor) -> torch.Tensor:
            return self.net(s_BS)

    class Encoders(nn.Module):
        """The three encoders together; `forward` returns the Self feature [vision | sonar | state]."""

        def __init__(self, cfg: EncoderConfig = EncoderConfig()) -> None:
            super().__init__()
            self.cfg = cfg
            self.vision = ResNet18(cfg.resnet_width, cfg.vision_dim)
            self.sonar = PointNet(tuple(cfg.pointnet_widths), cfg.sonar_dim)
            self.state = StateMLP(cfg.state_hidden, cfg.state_dim)

        def parts(self, img_BHW3: torch.Tensor, pts_BN3: torch.Tensor, state_BS: torch.Tensor) -> tuple[torch.Tensor, ...]:
            img = (img_BHW3.permute(0, 3, 1, 2).float() / 127.5 - 1.0).contiguous(memory_format=torch.channels_last)
            pts = pts_BN3.float() / self.cfg.sonar_scale_m
            return self.vision(img), self.sonar(pts), self.state(state_BS.float())

        def forward(self, img_BHW3: torch.Tensor, pts_BN3: torch.Tensor, state_BS: torch.Tensor) -> torch.Tensor:
            return torch.cat(self.parts(img_BHW3, pts_BN3, state_BS), dim=1)

    return {name: value for name, value in locals().items() if name in _TORCH_NAMES}


def __getattr__(name: str):
    """`Encoders`, `ResNet18`, `fuse_resnet`, ...: the torch definitions, built on first access (PEP 562)."""
    if name in _TORCH_NAMES:
        return _torch_modules()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def state_vector(nav_7: np.ndarray, map_w: float, map_h: float, flags: int, max_speed: float = 3.0) -> np.ndarray:
    """State MLP input (12,): position in the map, walls, heading, velocity, energy, stream flags."""
    x, y, heading, speed, vx, vy, energy = (float(v) if np.isfinite(v) else 0.0 for v in nav_7)
    return np.array(
        [
            x / map_w * 2 - 1,
            y / map_h * 2 - 1,
            np.cos(heading),
            np.sin(heading),
            speed / max_speed,
            vx / max_speed,
            vy / max_speed,
            energy,
            float(flags & 0x0F != 0),  # some stream missing
            float(flags & 0xF0 != 0),  # some stream stale
            min(x, map_w - x) / 50.0,
            min(y, map_h - y) / 50.0,
        ],
        np.float32,
    )


# ----------------------------------------------------------------------------- inference (NumPy)


def _fold_bn(w: dict[str, np.ndarray], conv: str, bn: str, eps: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """Conv weight (kh·kw·Cin, Cout) and bias with BatchNorm folded in (float32, as `fuse_resnet` folds)."""
    std = np.sqrt(w[f"{bn}.running_var"] + np.float32(eps))
    scale = w[f"{bn}.weight"] / std
    kernel = w[f"{conv}.weight"] * scale[:, None, None, None]  # (Cout, Cin, kh, kw)
    bias = w[f"{bn}.bias"] - w[f"{bn}.running_mean"] * w[f"{bn}.weight"] / std
    return np.ascontiguousarray(kernel.transpose(2, 3, 1, 0).reshape(-1, len(kernel))), bias.astype(np.float32)


@functools.lru_cache(maxsize=64)
def _patch_index(h: int, w: int, c: int, k: int, stride: int, pad: int) -> tuple[np.ndarray, int, int, bool]:
    """(gather index, Ho, Wo, per element) of a convolution's (kh, kw, C) patches in its padded input.

    Narrow inputs (the RGB stem) are gathered element by element, wide ones a whole channel run
    (one pixel) at a time; either way `np.take` copies each patch row once (fancy indexing with
    `x[:, idx]` costs ~4x more, and `sliding_window_view` + reshape copies through a strided view).
    """
    hp, wp = h + 2 * pad, w + 2 * pad
    ho, wo = (hp - k) // stride + 1, (wp - k) // stride + 1
    oy, ox = np.meshgrid(np.arange(ho) * stride, np.arange(wo) * stride, indexing="ij")
    dy, dx = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    pixel = ((oy.reshape(-1, 1) + dy.reshape(1, -1)) * wp + ox.reshape(-1, 1) + dx.reshape(1, -1)).reshape(-1)
    per_element = c < 16
    idx = (pixel[:, None] * c + np.arange(c)).reshape(-1) if per_element else pixel
    idx = idx.astype(np.intp)
    idx.flags.writeable = False
    return idx, ho, wo, per_element


def _conv(x_BHWC: np.ndarray, kernel_KO: np.ndarray, bias_O: np.ndarray, k: int, stride: int, pad: int, add: np.ndarray | None = None, relu: bool = True) -> np.ndarray:
    """2-D convolution, channels last, as one matrix product over the (kh, kw, C) patches;
    then + bias (+ `add`, the residual) and ReLU, in place on the product."""
    b, h, w, c = x_BHWC.shape
    idx, ho, wo, per_element = _patch_index(h, w, c, k, stride, pad)
    if pad:
        xp = np.zeros((b, h + 2 * pad, w + 2 * pad, c), np.float32)
        xp[:, pad : pad + h, pad : pad + w] = x_BHWC
    else:
        xp = np.ascontiguousarray(x_BHWC)
    src = xp.reshape(b, -1) if per_element else xp.reshape(b, -1, c)
    out = np.take(src, idx, axis=1).reshape(b * ho * wo, k * k * c) @ kernel_KO
    out += bias_O
    if add is not None:
        out += add.reshape(out.shape)
    if relu:
        np.maximum(out, np.float32(0.0), out=out)
    return out.reshape(b, ho, wo, -1)


def _distinct_rows(p_N3: np.ndarray) -> np.ndarray:
    """Rows of one `sonar.fixed_count` cloud that include every distinct point, in few rows.

    A sweep with fewer echoes than the cloud holds is its sorted echoes repeated cyclically, so
    the first period has them all (checked: the rest must repeat it exactly); a denser one is
    evenly spaced picks, all distinct; anything else goes through `np.unique`.
    """
    again = np.flatnonzero((p_N3[1:] == p_N3[0]).all(axis=1))
    if not len(again):
        return p_N3
    m = int(again[0]) + 1
    if np.array_equal(p_N3[m:], p_N3[: len(p_N3) - m]):
        return p_N3[:m]
    return np.unique(p_N3, axis=0)


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, np.float32(0.0))


def _max_pool(x_BHWC: np.ndarray) -> np.ndarray:
    """3x3 max pool, stride 2, padding 1, of a non-negative (post-ReLU) input: zero padding is then exact."""
    b, h, w, c = x_BHWC.shape
    xp = np.zeros((b, h + 2, w + 2, c), np.float32)
    xp[:, 1 : h + 1, 1 : w + 1] = x_BHWC
    ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    out = xp[:, 0 : 2 * ho : 2, 0 : 2 * wo : 2].copy()
    for dy in range(3):
        for dx in range(3):
            if dy or dx:
                np.maximum(out, xp[:, dy : dy + 2 * ho : 2, dx : dx + 2 * wo : 2], out=out)
    return out


class NumpyEncoders:
    """The frozen `Encoders` forward in NumPy (float32, BatchNorm folded): Self features [vision | sonar | state]."""

    def __init__(self, cfg: EncoderConfig, weights: dict[str, np.ndarray], vision_session=None, vision: bool = True) -> None:
        """`vision_session`: an ONNX Runtime session of the vision net (`export_vision_onnx`) to run it
        instead of the NumPy convolutions (`benchmarks/encoder_runtime.py`); its NumPy weights are then not built.
        `vision=False`: no vision net at all (a fleet whose policy reads no vision slice); `vision` then refuses."""
        self.has_vision = vision
        keep = (lambda k: not k.startswith("vision.")) if vision_session is not None or not vision else (lambda k: True)
        w = {k: np.asarray(v, np.float32) for k, v in weights.items() if not k.endswith("num_batches_tracked") and keep(k)}
        self.cfg = cfg
        self.vision_session = vision_session
        self._sonar_last: tuple = (None, None)  # (clouds' shape and bytes, their features) of the last `sonar` call
        if vision_session is None and vision:
            self.stem = _fold_bn(w, "vision.stem.0", "vision.stem.1")
            self.blocks = []  # (conv1, conv2, down or None, stride) per basic block
            for i in range(8):
                p = f"vision.layers.{i}"
                down = _fold_bn(w, f"{p}.down.0", f"{p}.down.1") if f"{p}.down.0.weight" in w else None
                stride = 2 if i in (2, 4, 6) else 1
                self.blocks.append((_fold_bn(w, f"{p}.conv1", f"{p}.bn1"), _fold_bn(w, f"{p}.conv2", f"{p}.bn2"), down, stride))
            self.vision_head = (w["vision.head.weight"].T.copy(), w["vision.head.bias"])
        n_sonar = len(cfg.pointnet_widths)
        self.pointnet = [(w[f"sonar.mlp.{2 * j}.weight"].T.copy(), w[f"sonar.mlp.{2 * j}.bias"]) for j in range(n_sonar)]
        self.sonar_head = (w["sonar.head.weight"].T.copy(), w["sonar.head.bias"])
        self.state_mlp = [(w[f"state.net.{j}.weight"].T.copy(), w[f"state.net.{j}.bias"]) for j in (0, 2)]

    def vision(self, img_BHW3: np.ndarray) -> np.ndarray:
        if not self.has_vision:
            raise RuntimeError("these encoders were built without the vision net (vision=False)")
        x = np.asarray(img_BHW3).astype(np.float32) / np.float32(127.5) - np.float32(1.0)
        if self.vision_session is not None:
            return self.vision_session.run(None, {VISION_INPUT: np.ascontiguousarray(x.transpose(0, 3, 1, 2))})[0]
        x = _max_pool(_conv(x, *self.stem, k=7, stride=2, pad=3))
        for conv1, conv2, down, stride in self.blocks:
            idn = x if down is None else _conv(x, *down, k=1, stride=stride, pad=0, relu=False)
            y = _conv(x, *conv1, k=3, stride=stride, pad=1)
            x = _conv(y, *conv2, k=3, stride=1, pad=1, add=idn)
        w, b = self.vision_head
        return _relu(x.mean(axis=(1, 2)) @ w + b)

    def sonar(self, pts_BN3: np.ndarray) -> np.ndarray:
        """PointNet over each cloud's distinct points only: the max-pool is blind to repeats, and a sweep
        with fewer echoes than `n_points` comes padded by repeating them (`sonar.fixed_count`), so a
        sparse sweep costs what its echoes cost, not 1024 points' worth. A ping comes every second
        decision and perception holds the last cloud in between: the same clouds as the last call
        give the last call's features without running the net again."""
        pts = np.ascontiguousarray(pts_BN3, np.float32)
        key = (pts.shape, pts.tobytes())
        if key == self._sonar_last[0]:
            return self._sonar_last[1].copy()
        distinct = [_distinct_rows(p) for p in pts]
        starts = np.cumsum([0] + [len(d) for d in distinct[:-1]])
        x = np.concatenate(distinct) / np.float32(self.cfg.sonar_scale_m)  # one 2-D product per layer (stacked ones are far slower)
        for w, b in self.pointnet:
            x = _relu(x @ w + b)
        w, b = self.sonar_head
        out = _relu(np.maximum.reduceat(x, starts, axis=0) @ w + b)
        self._sonar_last = (key, out.copy())
        return out

    def state(self, state_BS: np.ndarray) -> np.ndarray:
        x = np.asarray(state_BS, np.float32)
        for w, b in self.state_mlp:
            x = _relu(x @ w + b)
        return x

    def __call__(self, img_BHW3: np.ndarray, pts_BN3: np.ndarray, state_BS: np.ndarray, modalities: tuple[str, ...] = FEATURE_MODALITIES) -> np.ndarray:
        """[vision | sonar | state] (B, F); a slice not in `modalities` is not computed and reads zeros."""
        b, cfg = len(state_BS), self.cfg
        parts = {
            "vision": (lambda: self.vision(img_BHW3), cfg.vision_dim),
            "sonar": (lambda: self.sonar(pts_BN3), cfg.sonar_dim),
            "state": (lambda: self.state(state_BS), cfg.state_dim),
        }
        return np.concatenate([run() if m in modalities else np.zeros((b, dim), np.float32) for m, (run, dim) in parts.items()], axis=1)


# ----------------------------------------------------------------------------- vision on ONNX Runtime

RUNTIMES = ("torch", "numpy", "onnx")
VISION_INPUT = "img"
"""The exported vision net's input: (B, 3, H, W) float32, the camera image scaled to [-1, 1]."""
VISION_SUFFIX = ".vision.onnx"
VISION_FORMAT = "usv-fleet-vision-onnx-1"
"""Written in every vision export record; change it when `export_vision_onnx` changes what it produces."""


def export_vision_onnx(bundle: EncoderBundle) -> bytes:
    """The bundle's vision net (BatchNorm folded) as an ONNX graph with a dynamic batch (needs torch)."""
    import io
    import warnings

    import torch

    net = _torch_modules()["fuse_resnet"](bundle.model.vision).to(memory_format=torch.contiguous_format).eval()
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (torch.zeros(1, 3, 64, 64),), buf, dynamo=False, input_names=[VISION_INPUT], output_names=["vision"],
                          dynamic_axes={VISION_INPUT: {0: "B"}, "vision": {0: "B"}}, opset_version=17)  # fmt: skip
    return buf.getvalue()


def vision_session(export: Path, export_sha256: str):
    """(an ONNX Runtime session of the vision export at `export` on one thread, how its graph was optimised).

    The graph optimised for this CPU comes from `vision_cache` (made once, loaded with optimisation off:
    no optimiser in the vessel's process); where there is no cache, ONNX Runtime optimises it here."""
    import onnxruntime as ort

    from services.perception import vision_cache

    def session(graph: Path, level):
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1  # one core per vessel process
        opts.enable_cpu_mem_arena = opts.enable_mem_pattern = False  # a few small tensors: no arena to keep
        opts.graph_optimization_level = level
        return ort.InferenceSession(str(graph), opts, providers=["CPUExecutionProvider"])  # from the file: no copy in Python

    graph, how = vision_cache.optimised(export, export_sha256)
    if graph is not None:
        try:
            return session(graph, ort.GraphOptimizationLevel.ORT_DISABLE_ALL), how
        except Exception as exc:  # noqa: BLE001 - a cache ONNX Runtime cannot load is rebuilt next time
            graph.unlink(missing_ok=True)
            how = f"cached graph unusable ({type(exc).__name__}), removed"
    return session(export, ort.GraphOptimizationLevel.ORT_ENABLE_ALL), f"{how}; optimised in process"


def _vision_paths(path: Path) -> tuple[Path, Path]:
    cache = path.with_name(path.stem + VISION_SUFFIX)
    return cache, cache.with_name(cache.name + ".json")


def current_vision_export(path: Path, spec: str) -> tuple[Path, str] | None:
    """(the vision export cached beside bundle file `path`, its SHA-256), or None unless its record names
    this feature spec and its own bytes (hashed in chunks: the 11 MB graph never sits in memory)."""
    cache, record = _vision_paths(Path(path))
    try:
        rec = json.loads(record.read_text())
        digest = hashlib.sha256()
        with open(cache, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
    except (OSError, ValueError):
        return None
    sha = digest.hexdigest()
    ok = isinstance(rec, dict) and rec.get("format") == VISION_FORMAT and rec.get("feature_spec") == spec
    return (cache, sha) if ok and rec.get("onnx_sha256") == sha else None


def write_vision_export(bundle: EncoderBundle, path: Path | None = None) -> Path:
    """Export the bundle's vision net and cache it beside the bundle file (the graph first, then its record)."""
    path = Path(path or bundle.path)
    model = export_vision_onnx(bundle)
    cache, record = _vision_paths(path)
    cache.write_bytes(model)
    rec = {"format": VISION_FORMAT, "feature_spec": bundle.spec.id, "onnx_sha256": hashlib.sha256(model).hexdigest()}
    record.write_text(json.dumps(rec, indent=2, sort_keys=True) + "\n")
    return cache


# ----------------------------------------------------------------------------- bundle


@dataclass
class EncoderBundle:
    """Frozen encoders: their config, weights as stored (fp16), feature spec and card."""

    cfg: EncoderConfig
    weights: dict[str, np.ndarray]
    spec: FeatureSpec
    card: dict
    runtime_name: str = "torch"
    """Where `encode` runs: "torch" (fused copy of `model`), "numpy" (`NumpyEncoders`: no torch in the
    process) or "onnx" (`NumpyEncoders` with the vision net on ONNX Runtime, from the export cached
    beside the bundle; NumPy when there is no current export)."""
    runtime: object = None
    """The inference network; built on first use (`warm_up`)."""
    path: Path | None = None
    """The file the bundle was loaded from (where its vision export is cached)."""
    runtime_note: str = ""
    """What `warm_up` built, in words (a vessel logs it)."""
    modalities: tuple[str, ...] = FEATURE_MODALITIES
    """The Self-feature slices `encode` computes (the rest are zeros): a vessel computes only what its policy reads."""
    _model: object = None

    @property
    def model(self):
        """The torch `Encoders` with these weights (pretraining, benchmarks); imports torch on first use."""
        if self._model is None:
            import torch

            model = _torch_modules()["Encoders"](self.cfg)
            model.load_state_dict({k: torch.from_numpy(v.astype(np.float32) if np.issubdtype(v.dtype, np.floating) else v.copy()) for k, v in self.weights.items()})
            self._model = model.eval().requires_grad_(False)
        return self._model

    def warm_up(self) -> None:
        """Build the inference network and run it once, so the first real decision is not the slow one."""
        self.modalities = check_modalities(self.modalities)
        if self.runtime_name in ("numpy", "onnx") and "vision" not in self.modalities:
            self.runtime_note = f"computing {', '.join(self.modalities)} only: no vision net"
            self.runtime = NumpyEncoders(self.cfg, self.weights, vision=False)
        elif self.runtime_name == "onnx":
            export = current_vision_export(self.path, self.spec.id) if self.path is not None else None
            if export is None:
                self.runtime_note = f"no current vision export beside {self.path}: NumPy convolutions (`./fleet perception export-onnx` makes it)"
                self.runtime = NumpyEncoders(self.cfg, self.weights)
            else:
                sess, how = vision_session(*export)
                self.runtime_note = f"vision on ONNX Runtime ({how})"
                self.runtime = NumpyEncoders(self.cfg, self.weights, vision_session=sess)
        elif self.runtime_name == "numpy":
            self.runtime = NumpyEncoders(self.cfg, self.weights)
        elif self.runtime_name == "torch":
            rt = copy.deepcopy(self.model).eval()
            rt.vision = _torch_modules()["fuse_resnet"](rt.vision)
            self.runtime = rt
        else:
            raise EncoderBundleError(f"unknown encoder runtime {self.runtime_name!r}; expected {', '.join(RUNTIMES)}")
        self.encode(np.zeros((1, 64, 64, 3), np.uint8), np.zeros((1, self.cfg.n_points, 3), np.float32), np.zeros((1, STATE_DIM), np.float32))

    def encode(self, img_BHW3: np.ndarray, pts_BN3: np.ndarray, state_BS: np.ndarray) -> np.ndarray:
        """Batched Self features (B, F) as float32; fp32 inference, no autograd."""
        if self.runtime is None:
            self.warm_up()
        if self.runtime_name in ("numpy", "onnx"):
            return self.runtime(img_BHW3, pts_BN3, state_BS, self.modalities)
        import torch

        with torch.inference_mode():
            out = self.runtime(torch.from_numpy(np.ascontiguousarray(img_BHW3)), torch.from_numpy(np.ascontiguousarray(pts_BN3, np.float32)), torch.from_numpy(np.ascontiguousarray(state_BS, np.float32)))
        out = out.numpy()
        if self.modalities != FEATURE_MODALITIES:  # the same zeros as the NumPy runtimes give
            start = 0
            for m in FEATURE_MODALITIES:
                width = int(self.spec.dims[m])
                if m not in self.modalities:
                    out[:, start : start + width] = 0.0
                start += width
        return out


def _config_json(cfg: EncoderConfig) -> str:
    return json.dumps(asdict(cfg), sort_keys=True, separators=(",", ":"))


def _record(t) -> tuple[str, np.ndarray]:
    """(torch dtype name, array) of a stored tensor given as a NumPy array or a torch tensor."""
    if isinstance(t, np.ndarray):
        return f"torch.{t.dtype.name}", np.array(t, order="C", copy=None)  # (ascontiguousarray would make a 0-d tensor 1-d)
    return str(t.dtype), t.detach().cpu().contiguous().numpy()


def spec_id(cfg: EncoderConfig, tensors: dict) -> str:
    """Stable hash of the bundle: config JSON plus every tensor (name, dtype, shape, bytes) in name order."""
    h = hashlib.sha256(_config_json(cfg).encode())
    for name in sorted(tensors):
        dtype, arr = _record(tensors[name])
        h.update(name.encode())
        h.update(dtype.encode())
        h.update(str(tuple(arr.shape)).encode())
        h.update(arr.tobytes())
    return "enc-" + h.hexdigest()[:16]


def _storage_tensors(model) -> dict[str, np.ndarray]:
    """The state dict as stored: floating tensors in fp16, NumPy arrays."""
    out = {}
    for k, v in model.state_dict().items():
        arr = v.detach().cpu().numpy()
        out[k] = arr.astype(np.float16) if np.issubdtype(arr.dtype, np.floating) else arr.copy()
    return out


def make_bundle(model, card: dict | None = None) -> EncoderBundle:
    """Freeze a torch `Encoders` as it will be stored (fp16 round trip) and give it its feature spec."""
    tensors = _storage_tensors(model)
    cfg = model.cfg
    spec = FeatureSpec(id=spec_id(cfg, tensors), dims={"vision": cfg.vision_dim, "sonar": cfg.sonar_dim, "state": cfg.state_dim})
    return EncoderBundle(cfg=cfg, weights=tensors, spec=spec, card=dict(card or {}))


def random_bundle(seed: int = 0, cfg: EncoderConfig = EncoderConfig()) -> EncoderBundle:
    """Untrained encoders (tests, and the first run before any pretraining)."""
    import torch

    torch.manual_seed(seed)
    return make_bundle(_torch_modules()["Encoders"](cfg), {"trained": False, "seed": seed})


def save_encoder_bundle(bundle: EncoderBundle, path: str | Path) -> Path:
    from safetensors.numpy import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = bundle.weights
    meta = {"config": _config_json(bundle.cfg), "feature_spec": bundle.spec.id, "dims": json.dumps(bundle.spec.dims), "card": json.dumps(bundle.card, sort_keys=True)}
    save_file(tensors, str(path), metadata=meta)
    return path


def load_encoder_bundle(path: str | Path | None = None, runtime: str = "torch", modalities=FEATURE_MODALITIES) -> EncoderBundle:
    """Load and verify a bundle (default: the shipped one under models/encoders/) without torch; `runtime` and
    `modalities` (the slices it computes) as in `EncoderBundle`."""
    from safetensors.numpy import load

    path = Path(path or DEFAULT_BUNDLE)
    if not path.exists():
        raise EncoderBundleError(f"no encoder bundle at {path}; run `./fleet perception pretrain` to make one")
    try:
        data = path.read_bytes()
        meta = json.loads(data[8 : 8 + int.from_bytes(data[:8], "little")]).get("__metadata__") or {}
        tensors = load(data)  # (safe_open's NumPy view makes 0-d tensors 1-d, which would change the id)
        raw = json.loads(meta["config"])
        raw["pointnet_widths"] = tuple(raw["pointnet_widths"])
        cfg = EncoderConfig(**raw)
        want = meta["feature_spec"]
        card = json.loads(meta.get("card", "{}"))
    except EncoderBundleError:
        raise
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one error for the caller
        raise EncoderBundleError(f"encoder bundle {path} is unreadable ({type(exc).__name__}: {exc}); re-run pretraining or restore the file") from exc
    got = spec_id(cfg, tensors)
    if got != want:
        raise EncoderBundleError(f"encoder bundle {path} hashes to {got} but claims {want}: corrupt or edited; restore it")
    if runtime not in RUNTIMES:
        raise EncoderBundleError(f"unknown encoder runtime {runtime!r}; expected {', '.join(RUNTIMES)}")
    try:
        mods = check_modalities(modalities)
    except ValueError as exc:
        raise EncoderBundleError(str(exc)) from exc
    bundle = EncoderBundle(cfg=cfg, weights=tensors, spec=FeatureSpec(id=want, dims=json.loads(meta["dims"])), card=card, runtime_name=runtime, path=path, modalities=mods)
    try:
        NumpyEncoders(cfg, bundle.weights)
    except (KeyError, ValueError) as exc:
        raise EncoderBundleError(f"encoder bundle {path} does not fit its config: {type(exc).__name__}: {exc}") from exc
    return bundle


def parameter_counts(model) -> dict[str, int]:
    return {name: sum(p.numel() for p in getattr(model, name).parameters()) for name in ("vision", "sonar", "state")}
