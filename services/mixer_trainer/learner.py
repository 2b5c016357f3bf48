"""The TD learner: shared agent network + mixer, double-Q n-step targets, Huber loss, Adam, soft targets.

One update, top to bottom (`Learner.update`):
1. Q_i(o_i, ·) for every agent of the sampled transitions (one shared agent, B·N frames);
   the chosen actions' values Q_i(o_i, a_i). Attention agents run each frame cut to the tokens
   it uses (`group_by_tokens`: a complex frame holds ~3 valid tokens of 16), exactly.
2. Double-Q per agent (IGM): a*_i = argmax_a Q_i(o'_i, a) with the online network,
   valued by the target network Q̄_i(o'_i, a*_i).
3. Mix: Q_tot = mixer(Q_i, s), target y = R^(n) + γ^n·(1 - done)·mixer̄(Q̄_i, s') (the
   discount column already holds γ^k, or 0 after a terminal step). IQL: per-agent targets.
4. Loss = mean_b w_b · Huber(Q_tot − y); clip the gradient norm; Adam; τ-soft target update;
   |δ| back to the replay as new priorities.
5. Demonstrations (DQfD, Hester et al. 2018): on rows flagged `demo` the loss adds
   λ · mean_i [max_a (Q_i(o_i, a) + l(a_E,i, a)) − Q_i(o_i, a_E,i)], with l = margin for
   a ≠ a_E and 0 for a_E: the demonstrator's action must beat every other by the margin.
   It acts per agent on the utilities Q_i, so the greedy decentralised policy imitates.

`LearnerProcess` runs the same `Learner` in a process of its own (Ape-X, Horgan et al. 2018):
the trainer sends sampled batches down a pipe and gets |δ| and losses back, and every
`weights_every` updates the learner ships its agent weights to the trainer's acting copy, so
collection and learning overlap on two cores.
"""

from __future__ import annotations

import copy
import multiprocessing as mp
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from services.mixer_trainer.config import AlgorithmConfig
from services.mixer_trainer.mixers import build_mixer
from services.mixer_trainer.transitions import FRAME_COLUMNS, NEXT, NO_EXPERT, OPTIONAL_COLUMNS, expert_of, proposed_of
from services.policy.model import ATTENTION_MASK, AgentConfig, AttentionAgent, batch_from_arrays, build_agent

QFunction = Callable[[dict[str, torch.Tensor]], torch.Tensor]
"""Agent input dict of M frames → Q-values (M, 9)."""
FRAME_KEYS = frozenset(name for name in FRAME_COLUMNS if name != "state") | {NEXT + name for name in FRAME_COLUMNS if name != "state"}
"""A replay batch's columns the agent reads (`prepare` turns them into token groups); the rest go to the update itself."""
TOKEN_BUCKETS: tuple[int, ...] = (4, 6, 8, 16)
"""Token counts a batch is cut to (a frame goes to the smallest that holds its last valid token): complex frames
carry ~3 valid tokens of 16 and an attention layer's cost grows with the tokens, while each group is one more
network call (docs/training.md "Learner speed")."""


def agent_batch(cols: dict[str, np.ndarray], prefix: str = "") -> dict[str, torch.Tensor]:
    """The agent's input dict for every agent of B transitions (or E worlds): leading dim B·N; `prefix=NEXT`: next frames."""
    feats = cols[prefix + "features"]
    b, n = feats.shape[:2]

    def flat(x: np.ndarray) -> np.ndarray:
        return x.reshape(b * n, *x.shape[2:])

    glob, last, advice = (cols.get(prefix + k) for k in ("global", "last", "advice"))
    return batch_from_arrays(
        flat(feats), flat(cols[prefix + "kinematics"]), flat(cols[prefix + "mask"]), flat(cols[prefix + "crop"]),
        None if glob is None else flat(glob), None if last is None else flat(last), None if advice is None else flat(advice),
    )


@dataclass
class TokenGroups:
    """M frames split into groups that each run cut to their longest frame's tokens (`group_by_tokens`)."""

    batches: list[dict[str, torch.Tensor]]
    """One agent input dict per group, its tokens cut to the group's size."""
    order_M: torch.Tensor
    """Row of frame m in the groups' outputs concatenated: `torch.cat(outputs)[order_M]` is in frame order."""

    def q(self, q_fn: QFunction) -> torch.Tensor:
        """Q (M, 9) of the M frames, in their order (differentiable)."""
        return torch.cat([q_fn(b) for b in self.batches]).index_select(0, self.order_M)

    def to_arrays(self) -> tuple[list[dict[str, np.ndarray]], np.ndarray]:
        """The groups as NumPy arrays, to cross a pipe as plain buffers (`from_arrays` on the other side)."""
        return [{k: v.numpy() for k, v in b.items()} for b in self.batches], self.order_M.numpy()

    @classmethod
    def from_arrays(cls, packed: tuple[list[dict[str, np.ndarray]], np.ndarray]) -> TokenGroups:
        batches, order = packed
        return cls([{k: torch.from_numpy(v) for k, v in b.items()} for b in batches], torch.from_numpy(order))

    def share_masks(self, agent: AttentionAgent) -> TokenGroups:
        """Build each group's attention mask once (`model.ATTENTION_MASK`), for every network of `agent`'s variant that
        reads these frames after (the TRG has no weights: the online and target networks build the same one)."""
        with torch.no_grad():
            for b in self.batches:
                b[ATTENTION_MASK] = agent.mask(b)
        return self


@dataclass
class PreparedFrames:
    """One update's frames, ready for the networks (`Learner.prepare`): the sample's both sides and the label frames."""

    obs: TokenGroups
    nxt: TokenGroups
    labels: TokenGroups | None = None
    label_actions: torch.Tensor | None = None
    """(L,) the demonstrator's action for each label frame."""

    def to_arrays(self) -> tuple:
        """For a pipe: plain NumPy buffers (`from_arrays`)."""
        return (self.obs.to_arrays(), self.nxt.to_arrays(), None if self.labels is None else self.labels.to_arrays(),
                None if self.label_actions is None else self.label_actions.numpy())  # fmt: skip

    @classmethod
    def from_arrays(cls, packed: tuple) -> PreparedFrames:
        obs, nxt, labels, actions = packed
        return cls(TokenGroups.from_arrays(obs), TokenGroups.from_arrays(nxt), None if labels is None else TokenGroups.from_arrays(labels),
                   None if actions is None else torch.from_numpy(actions))  # fmt: skip


def group_by_tokens(batch: dict[str, torch.Tensor], buckets: tuple[int, ...] = TOKEN_BUCKETS) -> TokenGroups:
    """Split a batch by the tokens each frame needs: up to its last valid token, rounded up to a bucket.

    Exact for the attention agents (`ggt`, `transformer`, `*_only`): a padded token has no edge to a valid
    one, so no valid token attends to it and the Q-head (which reads Self) cannot see it;
    `tests/test_trainer_fast_lane.py` holds the cut call equal to the full one. Not for `mlp`/`no_tf`.
    """
    mask = batch["mask"]
    t = mask.shape[1]
    last = (mask * torch.arange(1, t + 1)).amax(dim=1)
    edges = torch.tensor([b for b in buckets if b < t] + [t])
    size = edges[torch.searchsorted(edges, last)]
    batches, rows = [], []
    for s in torch.unique(size).tolist():
        idx = torch.nonzero(size == s).squeeze(1)
        sub = {k: v.index_select(0, idx) for k, v in batch.items()}
        sub["kinematics"], sub["mask"] = sub["kinematics"][:, :s], sub["mask"][:, :s]
        batches.append(sub)
        rows.append(idx)
    return TokenGroups(batches, torch.argsort(torch.cat(rows)))


def trimmed_q(q_fn: QFunction, batch: dict[str, torch.Tensor], buckets: tuple[int, ...] = TOKEN_BUCKETS) -> torch.Tensor:
    """Q (M, 9) of M frames, each run with its padded tail cut off (`group_by_tokens`; attention agents only)."""
    return group_by_tokens(batch, buckets).q(q_fn)


class Learner:
    """Online and target agent + mixer, the optimiser, and `update` (see the module docstring)."""

    def __init__(self, cfg: AlgorithmConfig, agent_name: str, agent_cfg: AgentConfig, n_agents: int, state_dim: int) -> None:
        self.cfg, self.n_agents, self.state_dim = cfg, n_agents, state_dim
        self.agent = build_agent(agent_name, agent_cfg)
        self.mixer = build_mixer(cfg.mixer, n_agents, state_dim, cfg.mixing_embed_dim, cfg.hypernet_embed)
        self.target_agent = copy.deepcopy(self.agent)
        self.target_mixer = copy.deepcopy(self.mixer)
        for p in self._target_params():
            p.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self._online_params(), lr=cfg.lr, eps=cfg.adam_eps, fused=True)  # one kernel for all parameters
        self.updates = 0
        self.trim_tokens = isinstance(self.agent, AttentionAgent)
        """Run frames cut to their tokens (`group_by_tokens`): exact for the attention agents only."""

    def _frames(self, cols: dict[str, np.ndarray], prefix: str = "") -> TokenGroups:
        """The B·N frames of one side of the sample, grouped once for every network that reads them."""
        batch = agent_batch(cols, prefix)
        if self.trim_tokens:
            return group_by_tokens(batch)
        return TokenGroups([batch], torch.arange(batch["mask"].shape[0]))

    def _online_params(self) -> list[nn.Parameter]:
        return list(self.agent.parameters()) + (list(self.mixer.parameters()) if self.mixer is not None else [])

    def _target_params(self) -> list[nn.Parameter]:
        return list(self.target_agent.parameters()) + (list(self.target_mixer.parameters()) if self.target_mixer is not None else [])

    @torch.no_grad()
    def act_q(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Online Q (M, 9) for M frames (collection)."""
        self.agent.eval()
        return self.agent(batch)

    def prepare(self, cols: dict[str, np.ndarray], labels: dict[str, np.ndarray] | None = None) -> PreparedFrames:
        """The sample's frames as the networks read them: tensors, grouped by tokens, each group's attention mask built
        once for every pass over it. Needs no weights, so a learner process gets it done by the trainer (`LearnerProcess`)."""
        prep = PreparedFrames(self._frames(cols), self._frames(cols, NEXT))
        if labels is not None:
            prep.labels = self._frames(labels)
            prep.label_actions = torch.as_tensor(labels["expert"].reshape(-1).astype(np.int64))
        if self.trim_tokens:
            for groups in (prep.obs, prep.nxt, prep.labels):
                if groups is not None:
                    groups.share_masks(self.agent)  # the next frames' masks serve the online and the target pass
        return prep

    def update(
        self, cols: dict[str, np.ndarray], weights_B: np.ndarray, labels: dict[str, np.ndarray] | None = None,
        prepared: PreparedFrames | None = None,
    ) -> dict[str, float | np.ndarray]:
        """One gradient step on a replay sample; returns losses and |δ| (B,) for the priorities.

        `labels`: a `replay.LabelBuffer` sample (frames of other fleet sizes with the demonstrator's action); its
        imitation term, weighted `label_weight`, joins the step. `prepared`: `prepare(cols, labels)` done already
        (then `cols` needs only the columns beside the frames)."""
        cfg = self.cfg
        self.agent.train()
        b, n = cols["actions"].shape
        prep = prepared if prepared is not None else self.prepare(cols, labels)
        obs, nxt = prep.obs, prep.nxt
        q_BNA = obs.q(self.agent).view(b, n, -1)
        actions_BN = torch.as_tensor(cols["actions"].astype(np.int64))
        q_taken_BN = q_BNA.gather(-1, actions_BN.unsqueeze(-1)).squeeze(-1)
        with torch.no_grad():  # the next frames need no backward: two no-grad passes, not one graph
            best_BN = nxt.q(self.agent).view(b, n, -1).argmax(-1, keepdim=True)
            q_next_BN = nxt.q(self.target_agent).view(b, n, -1).gather(-1, best_BN).squeeze(-1)
            reward_B = torch.as_tensor(cols["reward"], dtype=torch.float32)
            discount_B = torch.as_tensor(cols["discount"], dtype=torch.float32)
        weights = torch.as_tensor(weights_B, dtype=torch.float32)
        if self.mixer is not None:
            state_BS = torch.as_tensor(cols["state"], dtype=torch.float32)
            q_tot_B = self.mixer(q_taken_BN, state_BS).squeeze(-1)
            with torch.no_grad():
                next_state_BS = torch.as_tensor(cols["next_state"], dtype=torch.float32)
                target_B = reward_B + discount_B * self.target_mixer(q_next_BN, next_state_BS).squeeze(-1)
            td_B = q_tot_B - target_B
            loss = (weights * F.huber_loss(q_tot_B, target_B, reduction="none", delta=cfg.huber_delta)).mean()
            td_abs = td_B.detach().abs()
            q_mean = q_tot_B.detach().mean()
        else:  # IQL: every agent regresses on the shared reward with its own bootstrap
            target_BN = reward_B.unsqueeze(1) + discount_B.unsqueeze(1) * q_next_BN
            per_agent = F.huber_loss(q_taken_BN, target_BN, reduction="none", delta=cfg.huber_delta).mean(1)
            loss = (weights * per_agent).mean()
            td_abs = (q_taken_BN - target_BN).detach().abs().mean(1)
            q_mean = q_taken_BN.detach().mean()
        margin_loss = torch.zeros(())
        demo_B = torch.as_tensor(np.asarray(cols.get("demo", np.full(b, OPTIONAL_COLUMNS["demo"])), dtype=bool))
        if cfg.demo_weight > 0 and bool(demo_B.any()):
            margin_loss = imitation_loss(q_BNA[demo_B].flatten(0, 1), actions_BN[demo_B].flatten(), cfg)
            loss = loss + cfg.demo_weight * margin_loss * demo_B.float().mean()
        expert_loss = torch.zeros(())
        if cfg.expert_weight > 0:
            expert_BN = torch.as_tensor(expert_of(cols).astype(np.int64))
            labelled_BN = (expert_BN != NO_EXPERT) & ~demo_B[:, None]
            if bool(labelled_BN.any()):
                expert_loss = imitation_loss(q_BNA[labelled_BN], expert_BN[labelled_BN], cfg)
                loss = loss + cfg.expert_weight * expert_loss * labelled_BN.float().mean()
        label_loss = torch.zeros(())
        if prep.labels is not None and cfg.label_weight > 0:
            q_LA = prep.labels.q(self.agent)
            label_loss = imitation_loss(q_LA, prep.label_actions, cfg)
            loss = loss + cfg.label_weight * label_loss
        veto_loss = torch.zeros(())
        proposed_BN = torch.as_tensor(proposed_of(cols).astype(np.int64))
        vetoed_BN = proposed_BN != actions_BN
        if cfg.veto_weight > 0 and bool(vetoed_BN.any()):
            veto_loss = shield_veto_loss(q_BNA[vetoed_BN], proposed_BN[vetoed_BN], actions_BN[vetoed_BN], cfg.veto_margin)
            loss = loss + cfg.veto_weight * veto_loss * vetoed_BN.float().mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(self._online_params(), cfg.grad_clip_norm)
        self.optimizer.step()
        self._soft_update()
        self.updates += 1
        return {
            "td_loss": float(loss.detach()), "q_mean": float(q_mean), "grad_norm": float(grad_norm), "td_abs": td_abs.numpy(),
            "margin_loss": float(margin_loss.detach()), "demo_agreement": demo_agreement(q_BNA.detach(), actions_BN, demo_B),
            "veto_loss": float(veto_loss.detach()), "expert_loss": float(expert_loss.detach()),
            "label_loss": float(label_loss.detach()), "vetoed_share": float(vetoed_BN.float().mean()),
        }

    @torch.no_grad()
    def _soft_update(self) -> None:
        tau = self.cfg.tau
        target, online = self._target_params(), self._online_params()
        torch._foreach_mul_(target, 1.0 - tau)  # one call for all parameters: the same per-element arithmetic
        torch._foreach_add_(target, online, alpha=tau)

    def state_dict(self) -> dict:
        return {
            "agent": self.agent.state_dict(),
            "target_agent": self.target_agent.state_dict(),
            "mixer": self.mixer.state_dict() if self.mixer is not None else {},
            "target_mixer": self.target_mixer.state_dict() if self.target_mixer is not None else {},
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, d: dict) -> None:
        self.agent.load_state_dict(d["agent"])
        self.target_agent.load_state_dict(d["target_agent"])
        if self.mixer is not None:
            self.mixer.load_state_dict(d["mixer"])
            self.target_mixer.load_state_dict(d["target_mixer"])
        self.optimizer.load_state_dict(d["optimizer"])
        self.updates = int(d["updates"])


UPDATES_IN_FLIGHT = 2
"""Batches the trainer keeps queued at the learner process: one being learned on, one waiting, so it never idles
on the pipe; more would only make the priorities staler."""


class LearnerProcess:
    """A `Learner` in its own process: `submit` batches, `results` gives (slots, report) back, `sync` the full state.

    Reports come back in submission order. The child process only learns; the trainer keeps the replay,
    the acting copy (`acting`, updated in place whenever weights arrive) and the checkpoints.
    """

    def __init__(self, acting: Learner, agent_name: str, agent_cfg: AgentConfig, torch_threads: int, weights_every: int) -> None:
        if weights_every < 1:
            raise ValueError(f"experiment.weights_every must be ≥ 1 update, got {weights_every}")
        self.acting = acting
        ctx = mp.get_context("spawn")  # fork would copy the parent's torch thread pools
        self._conn, child = ctx.Pipe()
        args = (child, acting.cfg, agent_name, agent_cfg, acting.n_agents, acting.state_dim, torch_threads, weights_every)
        self._proc = ctx.Process(target=_learner_main, args=args, name="mixer-learner", daemon=True)
        self._proc.start()
        child.close()
        self.in_flight = 0
        self.load_state_dict(acting.state_dict())

    def submit(self, idx: np.ndarray, cols: dict[str, np.ndarray], weights_B: np.ndarray, labels: dict[str, np.ndarray] | None = None) -> None:
        """Queue one update. The frames are prepared here (`Learner.prepare`: tensors, token groups, attention masks),
        on the trainer's core, so the learner's core only runs the networks; only the other columns go along."""
        prep = self.acting.prepare(cols, labels)
        rest = {k: v for k, v in cols.items() if k not in FRAME_KEYS}
        self._send(("update", idx, rest, weights_B, prep.to_arrays()))
        self.in_flight += 1

    def results(self, wait_until: int = UPDATES_IN_FLIGHT) -> list[tuple[np.ndarray, dict]]:
        """Reports that have arrived; blocks until at most `wait_until` batches are still in flight."""
        out = []
        while self.in_flight and (self.in_flight > wait_until or self._conn.poll()):
            kind, idx, report, agent_weights = self._recv()
            if agent_weights is not None:
                self.acting.agent.load_state_dict(agent_weights)
            self.in_flight -= 1
            out.append((idx, report))
        return out

    def state_dict(self) -> dict:
        """The child's full learner state (after every batch in flight is learned; call `results(0)` first)."""
        if self.in_flight:
            raise RuntimeError(f"{self.in_flight} batches are still in flight; collect them with results(0) first")
        self._send(("get_state",))
        return self._recv()[1]

    def load_state_dict(self, d: dict) -> None:
        self._send(("set_state", d))

    def sync(self) -> None:
        """Load the child's whole state (nets, targets, optimiser, count) into the acting copy."""
        self.acting.load_state_dict(self.state_dict())

    def close(self) -> None:
        if self._proc.is_alive():
            try:
                self._conn.send(("close",))
            except OSError:  # it is exiting already
                pass
            self._proc.join(timeout=30)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        self._conn.close()

    def _send(self, msg: tuple) -> None:
        if not self._proc.is_alive():
            raise RuntimeError(f"the learner process exited with code {self._proc.exitcode}; see its traceback above")
        self._conn.send(msg)

    def _recv(self) -> tuple:
        try:
            msg = self._conn.recv()
        except EOFError as e:
            raise RuntimeError(f"the learner process died (exit code {self._proc.exitcode}); see its traceback above") from e
        if msg[0] == "error":
            raise RuntimeError(f"the learner process failed: {msg[1]}")
        return msg


def _learner_main(conn, cfg, agent_name, agent_cfg, n_agents, state_dim, torch_threads, weights_every) -> None:
    """The learner process: one message in, one answer out, until `close`."""
    import traceback

    torch.set_num_threads(torch_threads)
    learner = Learner(cfg, agent_name, agent_cfg, n_agents, state_dim)
    while True:
        msg = conn.recv()
        try:
            if msg[0] == "update":
                _, idx, cols, weights, packed = msg
                report = learner.update(cols, weights, prepared=PreparedFrames.from_arrays(packed))
                ship = learner.state_dict()["agent"] if learner.updates % weights_every == 0 else None
                conn.send(("report", idx, {**report, "updates": learner.updates}, ship))
            elif msg[0] == "get_state":
                conn.send(("state", learner.state_dict()))
            elif msg[0] == "set_state":
                learner.load_state_dict(msg[1])
            elif msg[0] == "close":
                return
        except Exception:  # the trainer raises it with this text; the child has nothing more to do
            conn.send(("error", traceback.format_exc()))
            return


def imitation_loss(q_LA: torch.Tensor, actions_L: torch.Tensor, cfg: AlgorithmConfig) -> torch.Tensor:
    """The imitation term over L agent rows towards `actions_L`, in the form `cfg.demo_loss` names (`margin` or `ce`)."""
    if cfg.demo_loss == "ce":
        return F.cross_entropy(q_LA / cfg.demo_temperature, actions_L)
    return large_margin_loss(q_LA.unsqueeze(0), actions_L.unsqueeze(0), cfg.demo_margin)


def large_margin_loss(q_DNA: torch.Tensor, actions_DN: torch.Tensor, margin: float) -> torch.Tensor:
    """DQfD's supervised term, mean over D demo transitions × N agents: max_a(Q + l) − Q(a_E) ≥ 0."""
    if q_DNA.shape[0] == 0:
        return torch.zeros(())
    bonus = torch.full_like(q_DNA, margin).scatter(-1, actions_DN.unsqueeze(-1), 0.0)
    q_demo = q_DNA.gather(-1, actions_DN.unsqueeze(-1)).squeeze(-1)
    return ((q_DNA + bonus).max(-1).values - q_demo).mean()


def shield_veto_loss(q_VA: torch.Tensor, proposed_V: torch.Tensor, taken_V: torch.Tensor, margin: float) -> torch.Tensor:
    """Mean over V vetoed agent-steps of max(0, Q(a_chosen) − Q(a_taken) + margin): the shield's choice must beat the vetoed one."""
    q_vetoed = q_VA.gather(-1, proposed_V.unsqueeze(-1)).squeeze(-1)
    q_taken = q_VA.gather(-1, taken_V.unsqueeze(-1)).squeeze(-1)
    return F.relu(q_vetoed - q_taken + margin).mean()


def demo_agreement(q_BNA: torch.Tensor, actions_BN: torch.Tensor, demo_B: torch.Tensor) -> float:
    """Share of the demo rows' agents whose greedy action is the demonstrator's (NaN without demo rows)."""
    if not bool(demo_B.any()):
        return float("nan")
    return float((q_BNA[demo_B].argmax(-1) == actions_BN[demo_B]).float().mean())


def epsilon_at(step: int, budget_steps: int, cfg: AlgorithmConfig) -> float:
    """Linear ε from eps_start to eps_end over exploration_fraction of the budget, then flat."""
    span = max(1.0, cfg.exploration_fraction * budget_steps)
    frac = min(1.0, step / span)
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def beta_at(step: int, budget_steps: int, cfg: AlgorithmConfig) -> float:
    """Importance-weight exponent annealed linearly from per_beta_start to 1 over the budget."""
    return cfg.per_beta_start + min(1.0, step / max(1, budget_steps)) * (1.0 - cfg.per_beta_start)
