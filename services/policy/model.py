"""Agent networks (docs/architecture.md §6): the Graph-Gated Transformer and the variants it is compared with.

`build_agent(name, AgentConfig)` gives an `nn.Module` whose forward takes the batch dict of
`frames_to_batch` / `batch_from_arrays` and returns Q-values (B, 9). Variants:
`ggt` (TRG-gated attention), `transformer` (padding mask only, "Standard TransQMIX"),
`mlp` (QMIX baseline agent), `no_tf` (token embeddings pooled, no attention), and the
modality ablations `vision_only`, `sonar_only`, `state_only` (GGT whose Self token sees
only that slice of the feature; the other slices are dropped, not learned on).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from protocol.actions import N_ACTIONS, NO_ACTION
from protocol.messages import ENTITY_RANGE_M, GLOBAL_CHANNELS, GLOBAL_SIZE, N_KIN, N_TOKENS, EntityFrame, TokenType
from services.perception.encoders import FEATURE_MODALITIES
from services.policy.onnx_runtime import ACTION_INPUTS, frames_to_arrays
from services.policy.trg import COL, TRGConfig, attention_mask, build_trg, padding_adjacency

MODALITIES: tuple[str, ...] = FEATURE_MODALITIES
"""Order of the slices in `EntityFrame.features` (the feature spec lays them out so)."""
N_TYPES = 5
"""Type embedding rows: SELF, TEAMMATE, OBSTACLE_SURFACE, OBSTACLE_SUBMERGED, then PAD."""
PAD_INDEX = N_TYPES - 1
assert max(t for t in TokenType if t != TokenType.PAD) == PAD_INDEX - 1


@dataclass
class AgentConfig:
    """Hyper-parameters of an agent network; saved in every policy bundle."""

    feature_dims: dict[str, int] = field(default_factory=lambda: {"vision": 128, "sonar": 64, "state": 32})
    """Widths of the [vision | sonar | state] slices of the Self feature (perception's feature spec)."""
    feature_spec: str = ""
    """Feature-spec id the network was trained on; frames with another id are refused."""
    d_model: int = 128
    """Token width (paper: 4 layers, a handful of heads, d_model 128 best)."""
    n_layers: int = 4
    """Gated attention blocks; the paper found 1 layer clearly worse."""
    n_heads: int = 4
    """Attention heads per block."""
    ff_dim: int = 256
    """Hidden width of each block's feed-forward part."""
    kin_hidden: int = 64
    """Hidden width of the kinematics MLP embedding teammates and obstacles."""
    q_hidden: int = 128
    """Hidden width of the Q-head MLP."""
    mlp_hidden: int = 230
    """Hidden width of the two layers of the `mlp` (QMIX) agent: 0.59 M parameters at default widths with the three-channel
    global view (paper ≈0.6 M; bundles from before keep their width in their saved config: 530 before the view, 290 with
    its first two channels)."""
    crop_size: int = 16
    """Side of `EntityFrame.coverage_crop` in cells (docs/contracts.md)."""
    use_crop: bool = True
    """Add a projection of the coverage crop to the Self token (the map the coverage task needs)."""
    use_global: bool = True
    """Add an MLP embedding of the frame's global view (`EntityFrame.coverage_global`, v2) to the Self token;
    a bundle saved before the field existed loads with False (it never read the view)."""
    map_encoder: str = "linear"
    """How the attention agents read the coverage crop and the global view: "linear" (a projection of the flattened
    crop, two layers over the flattened view) or "cnn" (three small convolutions each, as in Theile, Bayerlein et
    al.'s global-local maps, then a projection): the maps' neighbourhoods are shared weights, not per-cell ones."""
    global_channels: int = GLOBAL_CHANNELS
    global_size: int = GLOBAL_SIZE
    """Shape of the global view the network reads (channels, side in blocks)."""
    last_action: bool = False
    """Read the action the vessel applied on the step before (pymarl's `obs_last_action`; `protocol.actions.NO_ACTION`
    before its first decision): an embedding added to the Self token (the `mlp` agent: a one-hot input). The policy
    process keeps it per vessel (`decide.Decider`); a bundle saved before the field loads with False."""
    advice: str = ""
    """Read the action a classical planner (`services.policy.baselines`, e.g. "frontier") would take on the same frame
    (the network's `advice` input, `NO_ACTION` where the planner gives none): an embedding added to the Self token (`mlp`:
    one-hot), as in residual policy learning. The planner runs beside the network on what the vessel knows (its own
    entity frames and the harbour chart): the collectors, the evaluator and the `Decider` build it from the scenario.
    "" (default, and every bundle saved before the field): no advice."""
    pos_scale_m: float = ENTITY_RANGE_M
    """Relative positions are divided by this before embedding."""
    vel_scale_m_s: float = 3.0
    """Relative velocities are divided by this (the vessels' top speed)."""
    modalities: tuple[str, ...] = MODALITIES
    """Feature slices the Self token reads (the modality ablations keep one)."""
    trg: TRGConfig = field(default_factory=TRGConfig)
    """Thresholds and switches of the Tactical Relational Graph."""

    @property
    def feature_width(self) -> int:
        return sum(int(self.feature_dims[m]) for m in MODALITIES)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["modalities"] = list(self.modalities)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> AgentConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"agent config has unknown fields {sorted(unknown)}; known: {sorted(known)}")
        d = dict(d)
        trg_known = {f.name for f in dataclasses.fields(TRGConfig)}
        trg = d.pop("trg", {}) or {}
        if set(trg) - trg_known:
            raise ValueError(f"TRG config has unknown fields {sorted(set(trg) - trg_known)}")
        d.setdefault("use_global", False)  # saved before the global view: the network has no weights for it
        d.setdefault("global_channels", 2)  # saved before the home-region channel
        d.setdefault("map_encoder", "linear")  # saved before the convolutional map encoder
        d.setdefault("last_action", False)  # saved before the last-action input
        d.setdefault("advice", "")  # saved before the planner's advice input
        if d["map_encoder"] not in MAP_ENCODERS:
            raise ValueError(f"unknown map_encoder {d['map_encoder']!r}; expected one of {MAP_ENCODERS}")
        missing = [m for m in MODALITIES if m not in d.get("feature_dims", {m: 0 for m in MODALITIES})]
        if missing:
            raise ValueError(f"feature_dims lacks {missing}; need {list(MODALITIES)}")
        return cls(**{**d, "modalities": tuple(d.get("modalities", MODALITIES)), "trg": TRGConfig(**trg)})


# ----------------------------------------------------------------------------- batches


def batch_from_arrays(
    features_BF: np.ndarray | torch.Tensor,
    kinematics_BTK: np.ndarray | torch.Tensor,
    mask_BT: np.ndarray | torch.Tensor,
    crop_BCC: np.ndarray | torch.Tensor | None = None,
    global_BKGG: np.ndarray | torch.Tensor | None = None,
    last_B: np.ndarray | torch.Tensor | None = None,
    advice_B: np.ndarray | torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The agent's input dict as tensors (e.g. from a `TransitionRecord`'s `obs_*`; B may be B·N); `last_B` each
    vessel's last applied action (`AgentConfig.last_action`), `advice_B` the planner's action (`AgentConfig.advice`).

    `onnx_runtime.batch_arrays`'s rules (float32 / bool, padded tokens zeroed, NaN in the crop read as outside, in
    the global view as nothing seen), the same values (`tests/test_policy_model.py`), run in torch: the learner's
    float16 replay columns convert, and the sanitising passes run, several times faster than in NumPy."""
    feats, kin, mask = _tensor(features_BF).float(), _tensor(kinematics_BTK).float(), _tensor(mask_BT).bool()
    if kin.ndim != 3 or kin.shape[1:] != (N_TOKENS, N_KIN) or mask.shape != kin.shape[:2] or feats.shape[0] != kin.shape[0]:
        raise ValueError(f"batch shapes do not fit: features {tuple(feats.shape)}, kinematics {tuple(kin.shape)}, mask {tuple(mask.shape)}")
    out = {
        "features": torch.nan_to_num(feats),
        "kinematics": torch.where(mask.unsqueeze(-1), torch.nan_to_num(kin), torch.zeros((), dtype=torch.float32)),
        "mask": mask,
    }
    if crop_BCC is not None:
        out["crop"] = torch.nan_to_num(_tensor(crop_BCC).float(), nan=-1.0)
    if global_BKGG is not None:
        out["global"] = torch.nan_to_num(_tensor(global_BKGG).float(), nan=0.0, posinf=0.0, neginf=0.0)
    if last_B is not None:
        out["last"] = _tensor(last_B).long()
    if advice_B is not None:
        out["advice"] = _tensor(advice_B).long()
    return out


def _tensor(x: np.ndarray | torch.Tensor) -> torch.Tensor:
    return x.detach().cpu() if torch.is_tensor(x) else torch.from_numpy(np.require(x, requirements=["C", "W"]))  # decoded frames are read-only


def _tensors(arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.require(v, requirements=["C", "W"])) for k, v in arrays.items()}  # decoded frames are read-only


def frames_to_batch(frames: Sequence[EntityFrame], last_B: np.ndarray | None = None, advice_B: np.ndarray | None = None) -> dict[str, torch.Tensor]:
    """Stack entity frames into the agent's input dict (leading dim B = len(frames)): `onnx_runtime.frames_to_arrays` as tensors."""
    return _tensors(frames_to_arrays(frames, last_B, advice_B))


# ----------------------------------------------------------------------------- building blocks


def relative_position_encoding(pos_BT2: torch.Tensor, dim: int, scale_m: float) -> torch.Tensor:
    """Fixed sinusoidal encoding of relative (x, y) position, (B, T, dim); wavelengths 2π·scale/16 … 2π·scale."""
    n = dim // 4
    freqs = torch.logspace(0, math.log10(16.0), n, device=pos_BT2.device) / scale_m
    ang = pos_BT2.unsqueeze(-1) * freqs  # (B, T, 2, n)
    enc = torch.cat([ang.sin(), ang.cos()], dim=-1).flatten(-2)
    return F.pad(enc, (0, dim - enc.shape[-1]))


class GatedBlock(nn.Module):
    """Pre-norm Transformer block whose self-attention takes an additive (0 / -inf) mask.

    The mask is (B, T, T), one per frame, shared by the heads. Without attention weights the block runs its
    `nn.MultiheadAttention`'s own parameters through one fused QKV projection and `scaled_dot_product_attention`
    with the mask broadcast over the heads (the module's own call wants it copied per head, (B·heads, T, T)); with
    weights (`need_weights`, the explainer) it calls the module. Both compute the same attention."""

    def __init__(self, d: int, heads: int, ff: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.ReLU(), nn.Linear(ff, d))

    def forward(self, x_BTD: torch.Tensor, mask_BTT: torch.Tensor, need_weights: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        h = self.norm1(x_BTD)
        if need_weights:
            heads = self.attn.num_heads
            a, w = self.attn(h, h, h, attn_mask=mask_BTT.repeat_interleave(heads, dim=0), need_weights=True, average_attn_weights=False)
        else:
            a, w = self._attend_masked(h, h, mask_BTT), None
        x = x_BTD + a
        return x + self.ff(self.norm2(x)), w

    def self_only(self, x_BTD: torch.Tensor, mask_BTT: torch.Tensor) -> torch.Tensor:
        """The block's output for the Self token alone (B, 1, D): its row of `forward`, for a last block whose
        other tokens nobody reads (the Q-head reads Self), without their queries and feed-forward."""
        h = self.norm1(x_BTD)
        x = x_BTD[:, :1] + self._attend_masked(h[:, :1], h, mask_BTT[:, :1])
        return x + self.ff(self.norm2(x))

    def _attend_masked(self, q_BQD: torch.Tensor, kv_BTD: torch.Tensor, mask_BQT: torch.Tensor) -> torch.Tensor:
        """Multi-head attention of the queries over the tokens with the module's weights; mask (B, Q, T) for every head."""
        attn = self.attn
        b, nq, d = q_BQD.shape
        heads = attn.num_heads
        if q_BQD is kv_BTD:
            q, k, v = F.linear(kv_BTD, attn.in_proj_weight, attn.in_proj_bias).chunk(3, dim=-1)
        else:
            w_q, w_kv = attn.in_proj_weight.split([d, 2 * d])
            b_q, b_kv = attn.in_proj_bias.split([d, 2 * d])
            q = F.linear(q_BQD, w_q, b_q)
            k, v = F.linear(kv_BTD, w_kv, b_kv).chunk(2, dim=-1)
        o = F.scaled_dot_product_attention(_split_heads(q, heads), _split_heads(k, heads), _split_heads(v, heads), attn_mask=mask_BQT.unsqueeze(1))
        return attn.out_proj(o.transpose(1, 2).reshape(b, nq, d))


def _split_heads(x_BTD: torch.Tensor, heads: int) -> torch.Tensor:
    """(B, T, D) → (B, heads, T, D / heads)."""
    b, t, d = x_BTD.shape
    return x_BTD.reshape(b, t, heads, d // heads).transpose(1, 2)


class TokenEmbedding(nn.Module):
    """Self token from the fused feature (+ coverage crop); others from kinematics; + type and position."""

    def __init__(self, cfg: AgentConfig) -> None:
        super().__init__()
        self.cfg = cfg
        offsets = np.cumsum([0] + [int(cfg.feature_dims[m]) for m in MODALITIES])
        keep = [i for k, m in enumerate(MODALITIES) if m in cfg.modalities for i in range(offsets[k], offsets[k + 1])]
        self.register_buffer("keep_idx", torch.tensor(keep, dtype=torch.long), persistent=False)
        self.self_proj = nn.Sequential(nn.Linear(len(keep), cfg.d_model), nn.ReLU())
        self.crop_proj = crop_embedding(cfg, cfg.d_model) if cfg.use_crop else None
        self.global_mlp = global_embedding(cfg, cfg.d_model) if cfg.use_global else None
        self.kin_mlp = nn.Sequential(nn.Linear(N_KIN, cfg.kin_hidden), nn.ReLU(), nn.Linear(cfg.kin_hidden, cfg.d_model))
        self.type_emb = nn.Embedding(N_TYPES, cfg.d_model)
        self.last_emb = nn.Embedding(N_ACTIONS + 1, cfg.d_model) if cfg.last_action else None
        self.advice_emb = nn.Embedding(N_ACTIONS + 1, cfg.d_model) if cfg.advice else None

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        cfg = self.cfg
        kin, feats = batch["kinematics"], batch["features"]
        if feats.shape[-1] != cfg.feature_width:
            raise ValueError(f"features are {feats.shape[-1]} wide, this agent needs {cfg.feature_width} ({cfg.feature_dims})")
        self_tok = self.self_proj(feats.index_select(-1, self.keep_idx))
        if self.crop_proj is not None:
            crop = batch.get("crop")
            if crop is None:
                crop = torch.full((feats.shape[0], cfg.crop_size, cfg.crop_size), -1.0)
            if crop.shape[-2:] != (cfg.crop_size, cfg.crop_size):
                raise ValueError(f"coverage crop is {tuple(crop.shape[-2:])}, this agent needs {cfg.crop_size}×{cfg.crop_size}")
            self_tok = self_tok + self.crop_proj(crop.unsqueeze(1) if cfg.map_encoder == "cnn" else crop.flatten(-2))
        if self.global_mlp is not None:
            g = global_input(batch, cfg)
            self_tok = self_tok + self.global_mlp(g if cfg.map_encoder == "cnn" else g.flatten(1))
        if self.last_emb is not None:
            self_tok = self_tok + self.last_emb(last_input(batch, feats.shape[0]))
        if self.advice_emb is not None:
            self_tok = self_tok + self.advice_emb(action_input(batch, "advice", feats.shape[0]))
        pos = kin[..., 0:2]
        # the type column goes through the type embedding; its slot carries the range instead
        scaled = torch.cat(
            [
                pos / cfg.pos_scale_m,
                kin[..., 2:4] / cfg.vel_scale_m_s,
                kin[..., COL["radius"] : COL["radius"] + 1] / 10.0,
                torch.linalg.vector_norm(pos, dim=-1, keepdim=True) / cfg.pos_scale_m,
                kin[..., COL["confidence"] : COL["confidence"] + 1],
            ],
            -1,
        )
        tokens = self.kin_mlp(scaled)
        tokens = torch.cat([self_tok.unsqueeze(1), tokens[:, 1:]], dim=1)
        return tokens + self.type_emb(token_types(batch)) + relative_position_encoding(pos, cfg.d_model, cfg.pos_scale_m)


MAP_ENCODERS: tuple[str, ...] = ("linear", "cnn")
"""`AgentConfig.map_encoder` values."""


def _conv_stack(c_in: int, side: int) -> tuple[nn.Module, int]:
    """Two 3×3 convolutions of 16 channels, stride 2, and a flatten: (module, flat width)."""
    net = nn.Sequential(
        nn.Conv2d(c_in, 16, 3, stride=2, padding=1), nn.ReLU(),
        nn.Conv2d(16, 16, 3, stride=2, padding=1), nn.ReLU(),
        nn.Flatten(1),
    )  # fmt: skip
    out = math.ceil(math.ceil(side / 2) / 2)  # two stride-2 halvings, rounded up
    return net, 16 * out * out


def global_embedding(cfg: AgentConfig, d_out: int) -> nn.Module:
    """Where the work left lies, relative to the vessel: "linear", two layers over the flattened view (B, K·G·G);
    "cnn", `_conv_stack` over the view (B, K, G, G), then the same two layers over its output."""
    if cfg.map_encoder == "cnn":
        conv, width = _conv_stack(cfg.global_channels, cfg.global_size)
        return nn.Sequential(conv, nn.Linear(width, cfg.kin_hidden * 2), nn.ReLU(), nn.Linear(cfg.kin_hidden * 2, d_out))
    return nn.Sequential(nn.Linear(cfg.global_channels * cfg.global_size**2, cfg.kin_hidden * 2), nn.ReLU(), nn.Linear(cfg.kin_hidden * 2, d_out))


def crop_embedding(cfg: AgentConfig, d_out: int) -> nn.Module:
    """The coverage crop: "linear", a projection of the flattened crop (B, C·C); "cnn", `_conv_stack` over it as one
    channel (B, 1, C, C), then a projection."""
    if cfg.map_encoder == "cnn":
        conv, width = _conv_stack(1, cfg.crop_size)
        return nn.Sequential(conv, nn.Linear(width, d_out))
    return nn.Linear(cfg.crop_size * cfg.crop_size, d_out)


def global_input(batch: dict[str, torch.Tensor], cfg: AgentConfig) -> torch.Tensor:
    """(B, K, G, G) the batch's global view, zeros (no view) when it has none; refuses another shape.

    A view with more channels than the agent was trained on (frames with the home-region channel,
    read by a bundle from before it) gives the agent its first K, the ones it knows."""
    g = batch.get("global")
    shape = (cfg.global_channels, cfg.global_size, cfg.global_size)
    if g is None:
        return torch.zeros((batch["features"].shape[0], *shape))
    if g.ndim == 4 and g.shape[1] > cfg.global_channels:
        g = g[:, : cfg.global_channels]
    if tuple(g.shape[1:]) != shape:
        raise ValueError(f"global view is {tuple(g.shape[1:])}, this agent needs {shape}")
    return g


def action_input(batch: dict[str, torch.Tensor], key: str, n: int) -> torch.Tensor:
    """(B,) an action input (`ACTION_INPUTS`) as embedding indices; refuses a batch without it (no silent default: a
    policy process that forgot it would decide on "no action" every step). Out of range reads as `NO_ACTION`."""
    x = batch.get(key)
    if x is None:
        raise ValueError(f"this agent reads {ACTION_INPUTS[key]}; the batch has no {key!r}")
    if tuple(x.shape) != (n,):
        raise ValueError(f"{key!r} is {tuple(x.shape)}, expected ({n},): one action per frame")
    return x.long().clamp(0, NO_ACTION)


def last_input(batch: dict[str, torch.Tensor], n: int) -> torch.Tensor:
    """(B,) each vessel's last applied action (`action_input`)."""
    return action_input(batch, "last", n)


def token_types(batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B, T) type index in [0, N_TYPES): the kinematics type column, PAD where the mask is False."""
    t = batch["kinematics"][..., COL["type"]].round().long().clamp(0, N_TYPES - 2)
    return torch.where(batch["mask"], t, torch.full_like(t, PAD_INDEX))


def _q_head(d_in: int, hidden: int) -> nn.Module:
    return nn.Sequential(nn.LayerNorm(d_in), nn.Linear(d_in, hidden), nn.ReLU(), nn.Linear(hidden, N_ACTIONS))


# ----------------------------------------------------------------------------- agents


ATTENTION_MASK = "attention_mask"
"""Optional key of an attention agent's input: the batch's `AttentionAgent.mask`, computed once by a caller that runs
several networks of one variant on the same frames (the learner's online and target passes); absent, it is built."""


class AttentionAgent(nn.Module):
    """Token embedding → L gated attention blocks → Q-head on the Self token (`ggt`, `transformer`)."""

    def __init__(self, cfg: AgentConfig, gated: bool) -> None:
        super().__init__()
        self.cfg, self.gated = cfg, gated
        self.embed = TokenEmbedding(cfg)
        self.blocks = nn.ModuleList(GatedBlock(cfg.d_model, cfg.n_heads, cfg.ff_dim) for _ in range(cfg.n_layers))
        self.norm = nn.LayerNorm(cfg.d_model)
        self.q_head = _q_head(cfg.d_model, cfg.q_hidden)

    def mask(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Additive attention mask (B, T, T) for this batch."""
        valid = batch["mask"]
        if self.gated:
            adj = build_trg(batch["kinematics"], valid, batch.get("crop"), self.cfg.trg).adjacency
        else:
            adj = padding_adjacency(valid)
        return attention_mask(adj, valid)

    def forward_with_attention(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Q (B, 9) and the attention weights of every layer, each (B, heads, T, T)."""
        return self._run(batch, need_weights=True)

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return self._run(batch, need_weights=False)[0]

    def _run(self, batch: dict[str, torch.Tensor], need_weights: bool) -> tuple[torch.Tensor, list[torch.Tensor]]:
        x = self.embed(batch)
        mask = batch[ATTENTION_MASK] if ATTENTION_MASK in batch else self.mask(batch)  # (B, T, T): every head reads the same one
        weights = []
        for i, block in enumerate(self.blocks):
            if i == len(self.blocks) - 1 and not need_weights:
                x = block.self_only(x, mask)  # after the last block only Self is read: its row alone
                break
            x, w = block(x, mask, need_weights)
            if w is not None:
                weights.append(w)
        return self.q_head(self.norm(x[:, 0])), weights


class PooledAgent(nn.Module):
    """`no_tf`: the same token embedding, no attention; Self ⊕ masked mean of the others → Q-head."""

    def __init__(self, cfg: AgentConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.embed = TokenEmbedding(cfg)
        self.q_head = _q_head(2 * cfg.d_model, cfg.q_hidden)

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        x = self.embed(batch)
        others = batch["mask"].clone()
        others[:, 0] = False
        w = others.float().unsqueeze(-1)
        pooled = (x * w).sum(1) / w.sum(1).clamp_min(1.0)
        return self.q_head(torch.cat([x[:, 0], pooled], -1))


class MLPAgent(nn.Module):
    """`mlp`: the QMIX baseline agent, a plain MLP over the flattened frame (≈0.6 M parameters)."""

    def __init__(self, cfg: AgentConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d_in = cfg.feature_width + N_TOKENS * N_KIN + cfg.crop_size * cfg.crop_size
        d_in += cfg.global_channels * cfg.global_size**2 if cfg.use_global else 0
        d_in += N_ACTIONS + 1 if cfg.last_action else 0
        d_in += N_ACTIONS + 1 if cfg.advice else 0
        h = cfg.mlp_hidden
        self.net = nn.Sequential(nn.Linear(d_in, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, N_ACTIONS))

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        cfg = self.cfg
        kin = batch["kinematics"]
        scale = torch.tensor([cfg.pos_scale_m, cfg.pos_scale_m, cfg.vel_scale_m_s, cfg.vel_scale_m_s, 10.0, 1.0, 1.0])
        crop = batch.get("crop")
        if crop is None:
            crop = torch.full((kin.shape[0], cfg.crop_size, cfg.crop_size), -1.0)
        parts = [batch["features"], (kin / scale).flatten(1), crop.flatten(1)]
        if cfg.use_global:
            parts.append(global_input(batch, cfg).flatten(1))
        if cfg.last_action:
            parts.append(F.one_hot(last_input(batch, kin.shape[0]), N_ACTIONS + 1).float())
        if cfg.advice:
            parts.append(F.one_hot(action_input(batch, "advice", kin.shape[0]), N_ACTIONS + 1).float())
        return self.net(torch.cat(parts, -1))


VARIANTS: tuple[str, ...] = ("ggt", "transformer", "mlp", "no_tf", "vision_only", "sonar_only", "state_only")


def build_agent(name: str, cfg: AgentConfig | None = None) -> nn.Module:
    """An agent network by variant name; the returned module carries `.variant` and `.cfg`."""
    cfg = dataclasses.replace(cfg) if cfg is not None else AgentConfig()
    if name.endswith("_only"):
        modality = name.removesuffix("_only")
        if modality not in MODALITIES:
            raise ValueError(f"unknown agent variant {name!r}; expected one of {VARIANTS}")
        cfg.modalities = (modality,)
    if name in ("ggt", "vision_only", "sonar_only", "state_only"):
        agent: nn.Module = AttentionAgent(cfg, gated=True)
    elif name == "transformer":
        agent = AttentionAgent(cfg, gated=False)
    elif name == "no_tf":
        agent = PooledAgent(cfg)
    elif name == "mlp":
        agent = MLPAgent(cfg)
    else:
        raise ValueError(f"unknown agent variant {name!r}; expected one of {VARIANTS}")
    agent.variant = name
    return agent


def count_parameters(agent: nn.Module) -> int:
    return sum(p.numel() for p in agent.parameters())
