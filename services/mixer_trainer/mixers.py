"""Value-decomposition mixers: QMIX (monotonic hypernetwork mixer), VDN (sum), IQL (none).

One contract for all of them, checked on entry: `mixer(q_BN, state_BS) -> q_tot_B1`, with
`q_BN` the chosen per-agent Q-values (B, n_agents) and `state_BS` the global state (B, S).
QMIX follows pymarl / EPyMARL `QMixer` (two-layer hypernetworks, `mixing_embed_dim` 32,
`hypernet_embed` 64): weights from the state through `abs` (so ∂Q_tot/∂Q_i ≥ 0, IGM),
ELU hidden layer, state-dependent bias and a state-value head V(s).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def check_mixer_inputs(q_BN: torch.Tensor, state_BS: torch.Tensor, n_agents: int, state_dim: int) -> None:
    """Raise ValueError naming the wrong shape; the mixers call this on entry."""
    if q_BN.ndim != 2 or q_BN.shape[1] != n_agents:
        raise ValueError(f"mixer needs per-agent Q of shape (B, {n_agents}), got {tuple(q_BN.shape)}")
    if state_BS.ndim != 2 or state_BS.shape != (q_BN.shape[0], state_dim):
        raise ValueError(f"mixer needs a global state of shape ({q_BN.shape[0]}, {state_dim}), got {tuple(state_BS.shape)}")


class QMixer(nn.Module):
    """Monotonic mixing network conditioned on the global state (Rashid et al. 2018, pymarl)."""

    def __init__(self, n_agents: int, state_dim: int, embed_dim: int = 32, hypernet_embed: int = 64) -> None:
        super().__init__()
        self.n_agents, self.state_dim, self.embed_dim = n_agents, state_dim, embed_dim
        self.hyper_w_1 = nn.Sequential(nn.Linear(state_dim, hypernet_embed), nn.ReLU(), nn.Linear(hypernet_embed, embed_dim * n_agents))
        self.hyper_w_final = nn.Sequential(nn.Linear(state_dim, hypernet_embed), nn.ReLU(), nn.Linear(hypernet_embed, embed_dim))
        self.hyper_b_1 = nn.Linear(state_dim, embed_dim)
        self.V = nn.Sequential(nn.Linear(state_dim, embed_dim), nn.ReLU(), nn.Linear(embed_dim, 1))

    def forward(self, q_BN: torch.Tensor, state_BS: torch.Tensor) -> torch.Tensor:
        check_mixer_inputs(q_BN, state_BS, self.n_agents, self.state_dim)
        B = q_BN.shape[0]
        q_B1N = q_BN.view(B, 1, self.n_agents)
        w1_BNE = torch.abs(self.hyper_w_1(state_BS)).view(B, self.n_agents, self.embed_dim)
        b1_B1E = self.hyper_b_1(state_BS).view(B, 1, self.embed_dim)
        hidden_B1E = F.elu(torch.bmm(q_B1N, w1_BNE) + b1_B1E)
        w_final_BE1 = torch.abs(self.hyper_w_final(state_BS)).view(B, self.embed_dim, 1)
        v_B11 = self.V(state_BS).view(B, 1, 1)
        return (torch.bmm(hidden_B1E, w_final_BE1) + v_B11).view(B, 1)


class VDNMixer(nn.Module):
    """Q_tot = Σ_i Q_i (Sunehag et al. 2017); the state is checked but unused."""

    def __init__(self, n_agents: int, state_dim: int) -> None:
        super().__init__()
        self.n_agents, self.state_dim = n_agents, state_dim

    def forward(self, q_BN: torch.Tensor, state_BS: torch.Tensor) -> torch.Tensor:
        check_mixer_inputs(q_BN, state_BS, self.n_agents, self.state_dim)
        return q_BN.sum(dim=1, keepdim=True)


MIXERS = ("qmix", "vdn", "iql")
"""Mixer names `build_mixer` knows; `iql` means no mixer (each agent learns its own TD target)."""


def build_mixer(name: str, n_agents: int, state_dim: int, embed_dim: int = 32, hypernet_embed: int = 64) -> nn.Module | None:
    """A mixer by name; `iql` gives None (independent learners, per-agent TD loss)."""
    if name == "qmix":
        return QMixer(n_agents, state_dim, embed_dim, hypernet_embed)
    if name == "vdn":
        return VDNMixer(n_agents, state_dim)
    if name == "iql":
        return None
    raise ValueError(f"unknown mixer {name!r}; choose one of {', '.join(MIXERS)}")
