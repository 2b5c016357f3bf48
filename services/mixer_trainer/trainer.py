"""The training run, top to bottom: seed once, collect with ε-greedy, n-step into PER, update, log, checkpoint.

`Trainer(cfg, out_dir).train()` interleaves collection and learning: after every batched
collection step (one step of each of the E worlds) the learner makes
`updates_per_collect` updates once `learning_starts` environment steps are in the replay.

Demonstrations (optional, `task.demo_policy` / `task.demo_steps`): the first rounds are
acted by a classical planner (`services.policy.baselines`, the same code `fleet up` runs as
`baseline:NAME`), written to the shards as `baseline:NAME`, a demonstration's tag
(`transitions.is_demo_bundle`), so flagged `demo` in the replay;
the learner adds DQfD's large-margin term on those rows. After the demo rounds the learner
makes `algorithm.pretrain_updates` updates on the demonstrations alone, then collection
goes on ε-greedy with ε annealed over the rest of the budget.

`experiment.learner_process` moves the learner into a process of its own (`learner.LearnerProcess`,
Ape-X style): `_update` then sends the sampled batch and goes on collecting, priorities and losses
are applied as the reports come back, and the acting copy takes the learner's weights every
`experiment.weights_every` updates. The run is then not bit-reproducible (when weights arrive
depends on timing); the in-process default is.

Label fleets (optional, `task.label_fleets`): beside the scenario's fleet, worlds with other fleet
sizes are stepped with every collection step, acted by the demonstrator during the demonstrations
and by the agent (ε-greedy, shielded as the main fleet) after, and every frame is labelled with the
demonstrator's action. The frames go to a `replay.LabelBuffer`; each update adds the imitation term
on a sample of them (`algorithm.label_weight`). One bundle then learns how the planner divides the
work among 4 or 6 vessels too, not only among the scenario's 8. The label fleets' steps are counted
apart from the budget, and their state is not checkpointed (on resume they start new rounds and an
empty buffer).

`task.lane` picks the collector: `real` (sensors + perception, `collector.Collector`) or `fast`
(no sensors, the calibrated perception-error model, `fast_collector.FastCollector`; the agent then
reads only the state slice of the Self feature, docs/training.md "Fast lane").

Checkpoints are taken at episode-round boundaries (all E worlds reset together, see
`collector`), where the whole collector state is one seed. A checkpoint holds the learner
(online + target nets, optimiser), the replay's priorities and ring position, the RNG
states, counters and loss history; the replay's columns are rebuilt on resume from the
run's own shards (or saved beside the checkpoint when shards are off). Resuming gives
exactly the run that was never interrupted (tested).
"""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import numpy as np
import torch

from services.mixer_trainer.collector import Collector
from services.mixer_trainer.config import TrainConfig
from services.mixer_trainer.learner import Learner, LearnerProcess, beta_at, epsilon_at
from services.mixer_trainer.replay import LabelBuffer, NStepAccumulator, ReplayBuffer
from services.mixer_trainer.shards import read_shard, read_shards
from services.mixer_trainer.transitions import DEMO_BUNDLE_PREFIX, ShardReport, TransitionShape, record_to_step
from services.policy.model import AgentConfig

CHECKPOINT = "checkpoint.pt"


def round_seed(seed: int, round_index: int) -> int:
    """The simulator seed of episode round k of a run seeded `seed`, in [2**20, 2**31): never a held-out seed like 1000."""
    return 2**20 + int(np.random.SeedSequence([seed, round_index]).generate_state(1)[0] % (2**31 - 2**20))


def fast_lane_modalities(agent: str, agent_overrides: dict) -> tuple[str, ...]:
    """The Self-feature slices a fast-lane agent reads: only `state` (the lane renders no camera or sonar)."""
    mods = tuple(agent_overrides.get("modalities", ("state",)))
    if agent in ("vision_only", "sonar_only") or set(mods) != {"state"}:
        raise ValueError(
            f"task.lane=fast renders no camera or sonar, so the agent must read only the state slice of the Self feature; "
            f"got agent {agent!r} with modalities {list(mods)} (leave model.agent_overrides.modalities unset, or use task.lane=real)"
        )
    return ("state",)


def _git_commit() -> str:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


class LabelFleet:
    """One fleet size of `task.label_fleets`: its collector, its own demonstrator and rounds."""

    def __init__(self, n_usv: int, collector, demonstrator, seed: int) -> None:
        self.n_usv, self.collector, self.demonstrator = n_usv, collector, demonstrator
        self.rng = np.random.default_rng([seed, n_usv])
        """ε-greedy draws of this fleet: the main fleet's stream stays what it is without label fleets."""
        self.seed = seed
        self.round = 0
        self.in_round = False
        self.env_steps = 0
        self.episodes: list[dict] = []

    def round_seed(self) -> int:
        """The sim seed of this fleet's next round: apart from the main fleet's rounds (and from held-out seeds)."""
        return round_seed(self.seed * 1_000 + self.n_usv, 1_000_000 + self.round)


class Trainer:
    """One training run in `out_dir` (config.json, metrics.csv, tb/, shards/, checkpoint.pt)."""

    def __init__(self, cfg: TrainConfig, out_dir: str | Path, encoders=None, perception_settings=None, logger=None) -> None:
        from services.sim.config import make_config, parse_overrides

        self.cfg, self.out = cfg, Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.git_commit = _git_commit()
        """The code the run starts with (the tree may move on while it trains); empty outside a git checkout."""
        ex, alg = cfg.experiment, cfg.algorithm
        torch.set_num_threads(ex.torch_threads)
        torch.manual_seed(ex.seed)
        self.rng = np.random.default_rng(ex.seed)
        if encoders is None:
            from services.perception.pipeline import load_encoder_bundle

            encoders = load_encoder_bundle()
        overrides = parse_overrides([f"{k}={v}" for k, v in cfg.task.overrides.items()])
        self.scenario = make_config(cfg.task.scenario, **overrides)
        shard_dir = self.out / "shards" if cfg.task.shards else None
        agent_overrides = dict(cfg.model.agent_overrides)
        if cfg.task.lane == "fast":
            agent_overrides["modalities"] = fast_lane_modalities(cfg.model.agent, agent_overrides)
        self.collector = self._collector(self.scenario, cfg.task.n_envs, encoders, perception_settings, shard_dir)
        spec = self.collector.feature_spec
        crop = self.collector.crop_cells
        self.agent_cfg = AgentConfig(feature_dims=dict(spec.dims), feature_spec=spec.id, crop_size=crop, **agent_overrides)
        n, s = self.collector.n_agents, self.collector.state_dim
        self.learner = Learner(alg, cfg.model.agent, self.agent_cfg, n, s)
        self.remote: LearnerProcess | None = None
        """The learner process while `train` runs with `experiment.learner_process`; `self.learner` is then the acting copy."""
        if cfg.task.lane == "fast":
            self.collector.trim_tokens = self.learner.trim_tokens  # exact for the attention agents, see learner.group_by_tokens
        self.shape = TransitionShape(n_agents=n, feature_dim=spec.total, state_dim=s, crop_size=crop)
        self.replay = ReplayBuffer(self.shape, alg.buffer_capacity, alg.per_alpha, alg.per_eps, disk_dir=self.out / "replay")
        self.nstep = NStepAccumulator(cfg.task.n_envs, alg.n_step, alg.gamma)
        self.logger = logger
        self.env_steps = 0
        self.round = 0
        self.in_round = False
        self.round_is_demo = False
        self.pretrained = False
        if self.agent_cfg.advice:  # the planner the agent reads beside its frames, in every collector (label fleets: below)
            from services.policy.baselines import make_advisor

            self.collector.advisor = make_advisor(self.agent_cfg.advice, self.scenario, batch=cfg.task.n_envs, seed=ex.seed)
        self.demonstrator = None
        if cfg.task.demo_policy:
            from services.policy.baselines import make_policy

            self.demonstrator = make_policy(cfg.task.demo_policy, self.scenario, batch=cfg.task.n_envs, seed=ex.seed)
        if cfg.task.expert_labels:
            if self.demonstrator is None:
                raise ValueError("task.expert_labels needs a demonstrator to label the agent's frames: set task.demo_policy")
            self.collector.expert = self.demonstrator
        self.label_fleets: list[LabelFleet] = []
        self.labels: LabelBuffer | None = None
        if cfg.task.label_fleets:
            self._make_label_fleets(encoders, perception_settings)
        self.history: list[float] = []
        self.agreement: list[float] = []
        self.episodes: list[dict] = []
        self.wall_s = 0.0
        self.selections: list[dict] = []
        """Validation evaluations (`experiment.select_every`): env_steps, updates, coverage, collisions, score."""
        self.best_snapshot: dict | None = None
        """The best-scoring evaluation's agent weights (CPU copies) and its row of `selections`."""
        self._last_select = 0
        cfg.save(self.out / "config.json")

    def _collector(self, scenario, n_envs: int, encoders, perception_settings, shard_dir) -> Collector:
        """The lane's collector for `scenario` (`task.lane`), with the runtime shield when `task.shield`."""
        task = self.cfg.task
        if task.lane == "real":
            collector = Collector(
                scenario, n_envs, encoders, perception_settings, shard_dir=shard_dir,
                shard_records=task.shard_records, bundle_tag=f"training:{self.out.name}",
            )
        elif task.lane == "fast":
            from services.mixer_trainer.fast_collector import FastCollector
            from services.perception.error_model import load_error_model

            collector = FastCollector(
                scenario, n_envs, encoders, load_error_model(task.scenario, task.error_model or None),
                shard_dir=shard_dir, shard_records=task.shard_records, bundle_tag=f"training:{self.out.name}",
            )
        else:
            raise ValueError(f"task.lane={task.lane!r} must be 'real' (sensors + perception) or 'fast' (perception-error model)")
        if task.shield:
            from services.policy.shield import ShieldConfig

            collector.shield = ShieldConfig.from_scenario(scenario)  # the scenario's, as `python -m services.policy` builds it
        return collector

    def _make_label_fleets(self, encoders, perception_settings) -> None:
        from services.policy.baselines import make_policy
        from services.sim.config import make_config, parse_overrides

        task, alg = self.cfg.task, self.cfg.algorithm
        if self.demonstrator is None:
            raise ValueError("task.label_fleets needs a demonstrator to act and label in the other fleets: set task.demo_policy")
        sizes = [int(n) for n in task.label_fleets]
        if len(set(sizes)) != len(sizes) or min(sizes) < 1 or self.scenario.n_usv in sizes:
            raise ValueError(f"task.label_fleets={task.label_fleets} must be distinct fleet sizes ≥ 1 other than the scenario's {self.scenario.n_usv}")
        overrides = parse_overrides([f"{k}={v}" for k, v in task.overrides.items()])
        for n in sizes:
            scenario = make_config(task.scenario, **{**overrides, "n_usv": n})
            collector = self._collector(scenario, task.label_envs, encoders, perception_settings, None)
            collector.trim_tokens = self.collector.trim_tokens
            demonstrator = make_policy(task.demo_policy, scenario, batch=task.label_envs, seed=self.cfg.experiment.seed)
            collector.expert = demonstrator
            if self.agent_cfg.advice:
                from services.policy.baselines import make_advisor

                collector.advisor = make_advisor(self.agent_cfg.advice, scenario, batch=task.label_envs, seed=self.cfg.experiment.seed)
            self.label_fleets.append(LabelFleet(n, collector, demonstrator, self.cfg.experiment.seed))
        self.labels = LabelBuffer(self.shape, alg.label_capacity)

    def _step_label_fleets(self, eps: float) -> None:
        """One collection step of every label fleet; their labelled frames into the label buffer."""
        for fleet in self.label_fleets:
            c = fleet.collector
            if not fleet.in_round:
                c.begin(fleet.round_seed())
                fleet.demonstrator.reset()
                fleet.in_round = True
            if self.round_is_demo:
                out = c.step(None, 0.0, fleet.rng, actions_EN=c.demo_actions(fleet.demonstrator))
                labels = out.transitions["proposed"]  # what the planner chose, before the shield
            else:
                out = c.step(self.learner.act_q, eps, fleet.rng)
                labels = out.transitions["expert"]
            self.labels.add(out.transitions, out.live_E, labels)
            fleet.env_steps += int(out.live_E.sum())
            for ep in out.finished:
                fleet.episodes.append({**ep, "env_steps": self.env_steps, "demo": self.round_is_demo})
                if self.logger is not None:
                    self.logger.scalar(f"label_fleets/n{fleet.n_usv}/coverage", ep["coverage_rate"], self.env_steps)
                    self.logger.scalar(f"label_fleets/n{fleet.n_usv}/collisions", ep["collisions"], self.env_steps)
            if out.all_done:
                fleet.in_round = False
                fleet.round += 1

    # ------------------------------------------------------------------ the loop
    def train(self, stop_after_rounds: int | None = None, progress=None, stop_when=None) -> None:
        """Run until the step budget, `stop_after_rounds` rounds (checkpointed; tests) or `stop_when()` at a round end."""
        ex = self.cfg.experiment
        if ex.learner_process:
            self.remote = LearnerProcess(self.learner, self.cfg.model.agent, self.agent_cfg, ex.torch_threads, ex.weights_every)
        try:
            self._train(stop_after_rounds, progress, stop_when)
        finally:
            if self.remote is not None:
                remote, self.remote = self.remote, None
                try:
                    self._drain(remote)
                finally:
                    remote.close()

    def _train(self, stop_after_rounds: int | None, progress, stop_when) -> None:
        alg, ex = self.cfg.algorithm, self.cfg.experiment
        t0, last_ckpt = time.perf_counter() - self.wall_s, self.env_steps
        sps_t, sps_steps = time.perf_counter(), self.env_steps
        demo_steps = self.cfg.task.demo_steps if self.demonstrator is not None else 0
        while self.env_steps < ex.budget_steps:
            if not self.in_round:
                if self.env_steps >= demo_steps and not self.pretrained:
                    self._pretrain(progress)
                self.round_is_demo = self.env_steps < demo_steps
                self.collector.bundle_tag = f"{DEMO_BUNDLE_PREFIX}{self.cfg.task.demo_policy}" if self.round_is_demo else f"training:{self.out.name}"
                self.collector.begin(round_seed(ex.seed, self.round))
                if self.round_is_demo or self.collector.expert is not None:
                    self.demonstrator.reset()
                self.in_round = True
            if self.round_is_demo:
                eps = float("nan")
                out = self.collector.step(None, 0.0, self.rng, actions_EN=self.collector.demo_actions(self.demonstrator))
            else:
                eps = epsilon_at(self.env_steps - demo_steps, ex.budget_steps - demo_steps, alg)
                out = self.collector.step(self.learner.act_q, eps, self.rng)
            if self.label_fleets:
                self._step_label_fleets(eps)
            n_new = int(out.live_E.sum())
            self.replay.add(self.nstep.push(out.transitions, out.live_E))
            self.env_steps += n_new
            if progress is not None:
                progress.update(n_new)
            for ep in out.finished:
                ep = {**ep, "env_steps": self.env_steps, "wall_s": round(time.perf_counter() - t0, 2), "demo": self.round_is_demo}
                self.episodes.append(ep)
                self._log_episode(ep)
                if progress is not None:
                    recent = self.episodes[-5:]
                    progress.set_postfix(
                        cov=f"{np.mean([e['coverage_rate'] for e in recent]):.3f}",
                        col=f"{np.mean([e['collisions'] for e in recent]):.1f}",
                        td=f"{np.mean(self.history[-50:]):.3g}" if self.history else "-",
                        eps="demo" if self.round_is_demo else f"{eps:.2f}",
                    )
            if self.env_steps >= alg.learning_starts:
                for _ in range(alg.updates_per_collect):
                    self._update()
            if self.logger is not None and self.env_steps // ex.log_every != (self.env_steps - n_new) // ex.log_every:
                now = time.perf_counter()
                self.logger.scalar("charts/SPS", (self.env_steps - sps_steps) / max(now - sps_t, 1e-9), self.env_steps)
                if not self.round_is_demo:
                    self.logger.scalar("charts/epsilon", eps, self.env_steps)
                if self.history:
                    self.logger.scalar("losses/td_loss", float(np.mean(self.history[-50:])), self.env_steps)
                sps_t, sps_steps = now, self.env_steps
            if out.all_done:
                self.in_round = False
                self.round += 1
                self.wall_s = time.perf_counter() - t0
                if ex.select_every and not self.round_is_demo and self.env_steps - self._last_select >= ex.select_every:
                    self.select_snapshot()
                if self.env_steps - last_ckpt >= ex.checkpoint_every or stop_after_rounds == self.round:
                    self.save_checkpoint()
                    last_ckpt = self.env_steps
                if stop_after_rounds == self.round or (stop_when is not None and stop_when()):
                    return
        self.wall_s = time.perf_counter() - t0
        self.collector.close()
        if ex.select_every and (not self.selections or self.selections[-1]["env_steps"] != self.env_steps):
            self.select_snapshot()  # the final network is a candidate too

    def select_snapshot(self) -> dict:
        """Evaluate the agent greedily on the validation seeds through the real pipeline; keep it if it scores best."""
        from services.mixer_trainer.evaluation import greedy_actions, run_episodes

        ex = self.cfg.experiment
        if self.remote is not None:
            self._drain(self.remote)
        seeds = list(range(ex.select_seed, ex.select_seed + ex.select_episodes))
        agent = self.learner.agent.eval()
        rows = run_episodes(greedy_actions(agent, self.scenario), self.scenario, seeds, self.collector.perception.encoders)
        cov = float(np.mean([r["coverage_rate"] for r in rows]))
        col = float(np.mean([r["collisions"] for r in rows]))
        row = {"env_steps": self.env_steps, "updates": self.learner.updates, "coverage": cov, "collisions": col,
               "score": cov - ex.select_collision_cost * col}  # fmt: skip
        self.selections.append(row)
        self._last_select = self.env_steps
        if self.best_snapshot is None or row["score"] > self.best_snapshot["row"]["score"]:
            self.best_snapshot = {"row": row, "weights": {k: v.detach().clone() for k, v in agent.state_dict().items()}}
        if self.logger is not None:
            for k in ("coverage", "collisions", "score"):
                self.logger.scalar(f"select/{k}", row[k], self.env_steps)
        return row

    def published_agent(self) -> torch.nn.Module:
        """What `./fleet train` publishes: the best validation snapshot with `experiment.select_every`, else the last network."""
        if self.best_snapshot is None:
            return self.learner.agent
        agent = copy.deepcopy(self.learner.agent)
        agent.load_state_dict(self.best_snapshot["weights"])
        return agent.eval()

    def _pretrain(self, progress=None) -> None:
        """`pretrain_updates` updates on the demonstrations alone (all the replay holds now), once."""
        n = self.cfg.algorithm.pretrain_updates if len(self.replay) else 0
        for k in range(n):
            self._update()
            if progress is not None and k % 50 == 0:
                progress.set_postfix(pretrain=f"{k}/{n}", td=f"{np.mean(self.history[-50:]):.3g}", agree=f"{self.recent_agreement():.2f}")
        if self.remote is not None:
            self._drain(self.remote)  # collection goes on with the pretrained weights, not ones from mid-way
        self.pretrained = True
        if self.cfg.algorithm.keep_demos and 0 < len(self.replay) < self.replay.capacity and not self.replay.kept:
            self.replay.keep()  # the demonstrations collected so far (all the replay holds) stay for good

    def _update(self) -> None:
        alg = self.cfg.algorithm
        beta = beta_at(self.env_steps, self.cfg.experiment.budget_steps, alg)
        idx, cols, weights = self.replay.sample(alg.batch_size, beta, self.rng)
        labels = None
        if self.labels is not None and len(self.labels):
            labels = self.labels.sample(alg.label_batch, self.label_fleets[0].rng)
        if self.remote is None:
            self._learned(idx, self.learner.update(cols, weights, labels))
            return
        self.remote.submit(idx, cols, weights, labels)
        for done_idx, out in self.remote.results():
            self._learned(done_idx, out)

    def _drain(self, remote: LearnerProcess) -> None:
        """Wait for every batch in flight, then take the learner process's whole state into `self.learner`."""
        for done_idx, out in remote.results(wait_until=0):
            self._learned(done_idx, out)
        remote.sync()

    def _learned(self, idx: np.ndarray, out: dict) -> None:
        """One update's report: new priorities for its slots, the loss history, the logged scalars."""
        self.replay.update_priorities(idx, out["td_abs"])
        self.history.append(out["td_loss"])
        self.agreement.append(out["demo_agreement"])
        if self.logger is not None and out.get("updates", self.learner.updates) % 50 == 0:
            self.logger.scalar("losses/q_values", out["q_mean"], self.env_steps)
            self.logger.scalar("losses/grad_norm", out["grad_norm"], self.env_steps)
            if self.cfg.task.expert_labels and "expert_loss" in out:
                self.logger.scalar("losses/expert_loss", out["expert_loss"], self.env_steps)
            if self.labels is not None and "label_loss" in out:
                self.logger.scalar("losses/label_loss", out["label_loss"], self.env_steps)
            if self.cfg.task.shield and "veto_loss" in out:
                self.logger.scalar("losses/veto_loss", out["veto_loss"], self.env_steps)
                self.logger.scalar("charts/vetoed_share", out["vetoed_share"], self.env_steps)
            if self.demonstrator is not None:
                self.logger.scalar("losses/margin_loss", out["margin_loss"], self.env_steps)
                if np.isfinite(self.recent_agreement()):
                    self.logger.scalar("charts/demo_agreement", self.recent_agreement(), self.env_steps)

    def recent_agreement(self, n: int = 50) -> float:
        """Greedy-vs-demonstrator action agreement over the last n updates' demo rows (NaN if none)."""
        recent = np.asarray(self.agreement[-n:], dtype=float)
        recent = recent[np.isfinite(recent)]
        return float(recent.mean()) if len(recent) else float("nan")

    def _log_episode(self, ep: dict) -> None:
        if self.logger is None:
            return
        s = self.env_steps
        self.logger.scalar("charts/episodic_return", ep["return"], s)
        self.logger.scalar("charts/coverage", ep["coverage_rate"], s)
        self.logger.scalar("charts/collisions", ep["collisions"], s)
        self.logger.scalar("charts/episodic_length", ep["steps"], s)

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self) -> Path:
        """Write checkpoint.pt atomically; only at a round boundary (nothing half-collected)."""
        if self.in_round:
            raise RuntimeError("checkpoints are taken between episode rounds; this run is inside one")
        if self.remote is not None:
            self._drain(self.remote)
        self.collector.close()  # each checkpoint ends a shard, so the shards before it are exactly the replay
        state = {
            "config": self.cfg.to_dict(),
            "learner": self.learner.state_dict(),
            "replay": self.replay.state_dict(),
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "env_steps": self.env_steps,
            "round": self.round,
            "history": list(self.history),
            "agreement": list(self.agreement),
            "pretrained": self.pretrained,
            "episodes": list(self.episodes),
            "wall_s": self.wall_s,
            "shard_index": self.collector.shard_index,
            "episode_id": self.collector.episode_id,
            "shards": self.cfg.task.shards,
            "selections": list(self.selections),
            "best_snapshot": self.best_snapshot,
            "last_select": self._last_select,
        }
        if not self.cfg.task.shards:
            self.replay.save_columns(self.out / "replay_columns.npz")
        tmp = self.out / (CHECKPOINT + ".tmp")
        torch.save(state, tmp)
        tmp.replace(self.out / CHECKPOINT)
        return self.out / CHECKPOINT

    def resume(self) -> bool:
        """Load checkpoint.pt if there is one (True); rebuilds the replay from the run's shards."""
        path = self.out / CHECKPOINT
        if not path.exists():
            return False
        state = torch.load(path, weights_only=False)
        diff = TrainConfig.from_dict(state["config"]).diff(self.cfg)
        changed = [d for d in diff if not d.startswith(("experiment.budget_steps", "experiment.checkpoint_every", "experiment.log_every"))]
        if changed:
            raise ValueError(f"checkpoint {path} was made with another config ({'; '.join(changed)}); use a new --out")
        self.learner.load_state_dict(state["learner"])
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        self.env_steps, self.round, self.wall_s = state["env_steps"], state["round"], state["wall_s"]
        self.history, self.episodes = list(state["history"]), list(state["episodes"])
        self.agreement, self.pretrained = list(state.get("agreement", [])), bool(state.get("pretrained", False))
        self.collector.shard_index, self.collector.episode_id = state["shard_index"], state["episode_id"]
        self.selections, self.best_snapshot = list(state.get("selections", [])), state.get("best_snapshot")
        self._last_select = int(state.get("last_select", 0))
        self._rebuild_replay(state)
        self.replay.load_state_dict(state["replay"])
        return True

    def _rebuild_replay(self, state: dict) -> None:
        if not state["shards"]:
            self.replay.load_columns(self.out / "replay_columns.npz")
            return
        keep = [self.collector.shard_path(i) for i in range(state["shard_index"])]
        for stale in self.collector.shard_dir.glob("shard-*.mcap"):
            if stale not in keep:
                stale.unlink()  # written after the checkpoint by the run that died: not part of this history
        report = ShardReport()
        acc = NStepAccumulator(self.cfg.task.n_envs, self.cfg.algorithm.n_step, self.cfg.algorithm.gamma)
        live = np.zeros(self.cfg.task.n_envs, dtype=bool)
        for path in keep:
            for rec in read_shard(path, report):
                e = rec.episode % self.cfg.task.n_envs
                live[:] = False
                live[e] = True
                step = {k: np.repeat(v, self.cfg.task.n_envs, axis=0) for k, v in record_to_step(rec).items()}
                self.replay.add(acc.push(step, live))
        if report.skipped or report.truncated_files:
            raise ValueError(f"shards of {self.out} are damaged ({report}); cannot resume exactly, start a new run")

    def preload(self, paths: list[str | Path]) -> ShardReport:
        """Fill the replay from existing shards (e.g. a `./fleet up --record` run) before collecting.

        Records are grouped by episode id for the n-step returns; records whose shapes do not
        fit this run (other fleet size or feature spec) are skipped and counted as foreign.
        """
        report = ShardReport()
        alg = self.cfg.algorithm
        pending: dict[int, NStepAccumulator] = {}
        spec = self.collector.feature_spec.id
        advisor = None
        if self.agent_cfg.advice:  # a live recording's records get the advice the vessels' processes read (its own planner)
            from services.policy.baselines import make_advisor

            advisor = make_advisor(self.agent_cfg.advice, self.scenario)
        for rec in read_shards(paths, report, advisor=advisor):
            if rec.feature_spec != spec or rec.obs_features.shape != (self.shape.n_agents, self.shape.feature_dim) or rec.state.shape != (self.shape.state_dim,):
                report.records -= 1
                report.foreign += 1
                report.warn("shape", f"skipping shard records of feature spec {rec.feature_spec!r} / shape {rec.obs_features.shape}; this run needs {spec!r} / {(self.shape.n_agents, self.shape.feature_dim)}")
                continue
            acc = pending.setdefault(rec.episode, NStepAccumulator(1, alg.n_step, alg.gamma))
            self.replay.add(acc.push(record_to_step(rec)))
            if rec.done or rec.truncated:
                del pending[rec.episode]
        return report

    def summary(self) -> dict:
        """Counters for the bundle's provenance."""
        return {
            "git_commit": self.git_commit,
            "env_steps": self.env_steps,
            "updates": self.learner.updates,
            "episodes": len(self.episodes),
            "wall_s": round(self.wall_s, 1),
            "config": self.cfg.to_dict(),
            "selections": list(self.selections),
            "label_fleets": [
                {"n_usv": f.n_usv, "env_steps": f.env_steps, "episodes": len(f.episodes),
                 "coverage_last5": float(np.mean([e["coverage_rate"] for e in f.episodes[-5:]])) if f.episodes else None}
                for f in self.label_fleets
            ],  # fmt: skip
            "published": "last network" if self.best_snapshot is None else {"best validation snapshot": self.best_snapshot["row"]},
        }


class RunLogger:
    """CSV (`metrics.csv`: env_step, wall_s, name, value) and TensorBoard (`tb/`) side by side."""

    def __init__(self, out_dir: str | Path, tensorboard: bool = True, keep_until_step: int | None = None, wall_offset_s: float = 0.0) -> None:
        """On resume: `keep_until_step` drops rows a dead run logged after its last checkpoint,
        `wall_offset_s` (the run's wall time so far) keeps the wall_s column continuous."""
        self.out = Path(out_dir)
        path = self.out / "metrics.csv"
        if keep_until_step is not None and path.exists():
            lines = path.read_text().splitlines(keepends=True)
            path.write_text("".join(lines[:1] + [ln for ln in lines[1:] if int(ln.split(",", 1)[0]) <= keep_until_step]))
        self.csv = open(self.out / "metrics.csv", "a", buffering=1)  # noqa: SIM115 - closed in close()
        if self.csv.tell() == 0:
            self.csv.write("env_step,wall_s,name,value\n")
        self.t0 = time.time() - wall_offset_s
        self.tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(self.out / "tb"))

    def scalar(self, name: str, value: float, step: int) -> None:
        self.csv.write(f"{step},{time.time() - self.t0:.2f},{name},{float(value):.6g}\n")
        if self.tb is not None:
            self.tb.add_scalar(name, float(value), step)

    def close(self) -> None:
        self.csv.close()
        if self.tb is not None:
            self.tb.close()


def read_metrics(path: str | Path) -> dict[str, np.ndarray]:
    """metrics.csv → {name: array of (env_step, value) rows}."""
    rows: dict[str, list[tuple[float, float]]] = {}
    with open(path) as f:
        next(f)
        for line in f:
            step, _, name, value = line.rstrip("\n").split(",")
            rows.setdefault(name, []).append((float(step), float(value)))
    return {k: np.array(v) for k, v in rows.items()}


def save_json(path: str | Path, obj) -> None:
    Path(path).write_text(json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")
