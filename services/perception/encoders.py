"""Frozen encoders (torch): ResNet-18 for the camera, PointNet for sonar, MLP for the state.

An encoder bundle is one safetensors file: fp16 weights plus, in its metadata, the JSON
config and the feature-spec id = sha256 over (canonical config JSON + every tensor's name,
shape and bytes). Loading recomputes the id and refuses a bundle whose id does not match.
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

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


# ----------------------------------------------------------------------------- modules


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


# ----------------------------------------------------------------------------- bundle


@dataclass
class EncoderBundle:
    """Frozen encoders with their feature spec and card."""

    model: Encoders
    spec: FeatureSpec
    card: dict
    runtime: Encoders | None = None
    """Inference copy (BatchNorm folded, channels-last); built on first use."""

    def warm_up(self) -> None:
        """Build the inference copy and run it once, so the first real decision is not the slow one."""
        rt = copy.deepcopy(self.model).eval()
        rt.vision = fuse_resnet(rt.vision)
        self.runtime = rt
        with torch.inference_mode():
            rt(torch.zeros((1, 64, 64, 3), dtype=torch.uint8), torch.zeros((1, self.model.cfg.n_points, 3)), torch.zeros((1, STATE_DIM)))

    def encode(self, img_BHW3: np.ndarray, pts_BN3: np.ndarray, state_BS: np.ndarray) -> np.ndarray:
        """Batched Self features (B, F) as float32; fp32 inference, no autograd."""
        if self.runtime is None:
            self.warm_up()
        with torch.inference_mode():
            out = self.runtime(torch.from_numpy(np.ascontiguousarray(img_BHW3)), torch.from_numpy(np.ascontiguousarray(pts_BN3, np.float32)), torch.from_numpy(np.ascontiguousarray(state_BS, np.float32)))
        return out.numpy()


def _config_json(cfg: EncoderConfig) -> str:
    return json.dumps(asdict(cfg), sort_keys=True, separators=(",", ":"))


def spec_id(cfg: EncoderConfig, tensors: dict[str, torch.Tensor]) -> str:
    """Stable hash of the bundle: config JSON plus every tensor (name, dtype, shape, bytes) in name order."""
    h = hashlib.sha256(_config_json(cfg).encode())
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return "enc-" + h.hexdigest()[:16]


def _storage_tensors(model: Encoders) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in model.state_dict().items():
        out[k] = v.detach().clone().to(torch.float16) if v.is_floating_point() else v.detach().clone()
    return out


def make_bundle(model: Encoders, card: dict | None = None) -> EncoderBundle:
    """Freeze a model as it will be stored (fp16 round trip) and give it its feature spec."""
    tensors = _storage_tensors(model)
    frozen = Encoders(model.cfg)
    frozen.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in tensors.items()})
    frozen.eval().requires_grad_(False)
    cfg = model.cfg
    spec = FeatureSpec(id=spec_id(cfg, tensors), dims={"vision": cfg.vision_dim, "sonar": cfg.sonar_dim, "state": cfg.state_dim})
    return EncoderBundle(model=frozen, spec=spec, card=dict(card or {}))


def random_bundle(seed: int = 0, cfg: EncoderConfig = EncoderConfig()) -> EncoderBundle:
    """Untrained encoders (tests, and the first run before any pretraining)."""
    torch.manual_seed(seed)
    return make_bundle(Encoders(cfg), {"trained": False, "seed": seed})


def save_encoder_bundle(bundle: EncoderBundle, path: str | Path) -> Path:
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = _storage_tensors(bundle.model)
    meta = {"config": _config_json(bundle.model.cfg), "feature_spec": bundle.spec.id, "dims": json.dumps(bundle.spec.dims), "card": json.dumps(bundle.card, sort_keys=True)}
    save_file(tensors, str(path), metadata=meta)
    return path


def load_encoder_bundle(path: str | Path | None = None) -> EncoderBundle:
    """Load and verify a bundle (default: the shipped one under models/encoders/)."""
    from safetensors import safe_open

    path = Path(path or DEFAULT_BUNDLE)
    if not path.exists():
        raise EncoderBundleError(f"no encoder bundle at {path}; run `./fleet perception pretrain` to make one")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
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
    model = Encoders(cfg)
    try:
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in tensors.items()})
    except RuntimeError as exc:
        raise EncoderBundleError(f"encoder bundle {path} does not fit its config: {exc}") from exc
    model.eval().requires_grad_(False)
    return EncoderBundle(model=model, spec=FeatureSpec(id=want, dims=json.loads(meta["dims"])), card=card)


def parameter_counts(model: Encoders) -> dict[str, int]:
    return {name: sum(p.numel() for p in getattr(model, name).parameters()) for name in ("vision", "sonar", "state")}
