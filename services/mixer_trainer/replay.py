"""Prioritized experience replay (proportional, Schaul et al. 2016) over n-step multi-agent transitions.

- `SumTree`: array sum-tree; vectorised batch updates and stratified batch sampling (numpy).
- `ReplayBuffer`: fixed-capacity ring of column arrays, in RAM or as disk-backed
  `np.memmap` files when `capacity × bytes_per_transition` exceeds the RAM budget.
  Priorities p_i = (|δ_i| + ε)^α; new transitions get the running max priority;
  importance weights w_i = (N·P(i))^-β, normalised by the batch maximum (as in CleanRL /
  Dopamine), β annealed by the learner.
- `NStepAccumulator`: turns each environment's stream of 1-step transitions into n-step
  ones (discounted reward sum, bootstrap from the frame n steps on, discount 0 after a
  terminal step; a truncated episode bootstraps from its last next-frame).

The columns, their shapes and dtypes are `transitions.TransitionShape.columns`: the frame
pair (obs and `next_*`), `actions`, `reward` (n-step return), `discount` (γ^k or 0) and
`demo` (a demonstrator acted: the learner's large-margin imitation term applies to these rows only).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from services.mixer_trainer.transitions import (
    FRAME_COLUMNS,
    NO_EXPERT,
    OPTIONAL_COLUMNS,
    TransitionShape,
    expert_of,
    next_side,
    pair,
    proposed_of,
)


class SumTree:
    """Binary sum-tree over `capacity` leaves (float64); index 1 is the root."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.size = 1 << max(1, math.ceil(math.log2(capacity)))
        self.tree = np.zeros(2 * self.size, dtype=np.float64)

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def get(self, idx: np.ndarray) -> np.ndarray:
        return self.tree[self.size + np.asarray(idx)]

    def update(self, idx: np.ndarray, values: np.ndarray) -> None:
        """Set leaves `idx` to `values` (last write wins for repeated indices) and refresh the sums."""
        node = self.size + np.asarray(idx, dtype=np.int64)
        self.tree[node] = values
        node = np.unique(node // 2)
        while node[0] >= 1:
            self.tree[node] = self.tree[2 * node] + self.tree[2 * node + 1]
            if node[0] == 1:
                break
            node = np.unique(node // 2)

    def find(self, mass: np.ndarray) -> np.ndarray:
        """Leaf index whose prefix-sum interval contains each `mass` in [0, total)."""
        mass = np.asarray(mass, dtype=np.float64).copy()
        node = np.ones(mass.shape, dtype=np.int64)
        while node[0] < self.size:
            left = 2 * node
            left_sum = self.tree[left]
            go_right = mass >= left_sum
            mass = np.where(go_right, mass - left_sum, mass)
            node = np.where(go_right, left + 1, left)
        return np.minimum(node - self.size, self.capacity - 1)


class ReplayBuffer:
    """Prioritized ring buffer of n-step transitions; see the module docstring for the columns."""

    def __init__(
        self,
        shape: TransitionShape,
        capacity: int,
        alpha: float = 0.6,
        eps: float = 1e-3,
        ram_budget_bytes: int = 4 << 30,
        disk_dir: str | Path | None = None,
    ) -> None:
        self.shape, self.capacity, self.alpha, self.eps = shape, capacity, alpha, eps
        self.on_disk = capacity * shape.bytes_per_transition > ram_budget_bytes
        if self.on_disk and disk_dir is None:
            raise ValueError(
                f"replay of {capacity} × {shape.bytes_per_transition} B exceeds the RAM budget of "
                f"{ram_budget_bytes} B; pass disk_dir for memmap storage or lower the capacity"
            )
        self.cols: dict[str, np.ndarray] = {}
        for name, (s, dtype) in shape.columns().items():
            if self.on_disk:
                Path(disk_dir).mkdir(parents=True, exist_ok=True)
                self.cols[name] = np.lib.format.open_memmap(Path(disk_dir) / f"{name}.npy", mode="w+", dtype=dtype, shape=(capacity, *s))
            else:
                self.cols[name] = np.zeros((capacity, *s), dtype=dtype)
        self.tree = SumTree(capacity)
        self.max_priority = 1.0
        self.cursor = 0
        self.count = 0
        self.kept = 0
        """Slots [0, kept) are never overwritten (`keep`): the ring runs over [kept, capacity)."""

    def __len__(self) -> int:
        return self.count

    def add(self, batch: dict[str, np.ndarray]) -> np.ndarray:
        """Append M transitions (every column with a leading M); returns their slots."""
        m = len(batch["reward"]) if batch else 0
        if m == 0:
            return np.zeros(0, dtype=np.int64)
        batch = {**{k: np.full(m, v) for k, v in OPTIONAL_COLUMNS.items()}, "proposed": proposed_of(batch), "expert": expert_of(batch), **batch}
        missing = set(self.cols) - set(batch)
        if missing:
            raise ValueError(f"replay batch lacks columns {sorted(missing)}")
        ring = self.capacity - self.kept
        if m > ring:
            raise ValueError(f"{m} transitions do not fit the {ring} slots after the {self.kept} kept ones")
        idx = self.kept + (self.cursor - self.kept + np.arange(m)) % ring
        for name, col in self.cols.items():
            col[idx] = batch[name]
        self.tree.update(idx, np.full(m, self.max_priority**self.alpha))
        self.cursor = int(self.kept + (self.cursor - self.kept + m) % ring)
        self.count = min(self.capacity, self.count + m)
        return idx

    def keep(self) -> int:
        """Never overwrite what the replay holds now (DQfD keeps its demonstrations for good); returns the kept slots.

        Call it once the demonstrations are in and before the ring wraps; later transitions cycle over the rest."""
        if self.count == self.capacity and self.cursor != 0:
            raise ValueError("the replay has wrapped: what it holds is no longer the first transitions")
        self.kept = self.count
        if self.kept >= self.capacity:
            raise ValueError(f"keeping all {self.capacity} slots leaves none for new transitions")
        self.cursor = self.kept
        return self.kept

    def sample(self, batch_size: int, beta: float, rng: np.random.Generator) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
        """(slots, columns, importance weights) of a stratified, priority-proportional sample."""
        if self.count == 0:
            raise ValueError("cannot sample from an empty replay")
        total = self.tree.total
        bounds = np.linspace(0.0, total, batch_size + 1)
        mass = rng.uniform(bounds[:-1], bounds[1:])
        idx = self.tree.find(np.minimum(mass, np.nextafter(total, 0.0)))
        idx = np.minimum(idx, self.count - 1)
        p = self.tree.get(idx) / total
        weights = (self.count * np.maximum(p, 1e-12)) ** (-beta)
        weights = (weights / weights.max()).astype(np.float32)
        return idx, {name: np.asarray(col[idx]) for name, col in self.cols.items()}, weights

    def update_priorities(self, idx: np.ndarray, td_abs: np.ndarray) -> None:
        prio = np.abs(np.asarray(td_abs, dtype=np.float64)) + self.eps
        self.max_priority = max(self.max_priority, float(prio.max()))
        self.tree.update(idx, prio**self.alpha)

    def state_dict(self) -> dict:
        """Everything but the columns (those are saved with `save_columns`)."""
        return {
            "tree": self.tree.tree.copy(),
            "max_priority": self.max_priority,
            "cursor": self.cursor,
            "count": self.count,
            "kept": self.kept,
        }

    def load_state_dict(self, d: dict) -> None:
        self.tree.tree[:] = d["tree"]
        self.max_priority, self.cursor, self.count = float(d["max_priority"]), int(d["cursor"]), int(d["count"])
        self.kept = int(d.get("kept", 0))

    def save_columns(self, path: str | Path) -> None:
        np.savez(path, **{k: np.asarray(v[: self.count]) for k, v in self.cols.items()})

    def load_columns(self, path: str | Path) -> None:
        with np.load(path) as z:
            for k, col in self.cols.items():
                if k == "expert" and k not in z:  # saved before the demonstrator labelled agent frames
                    col[: self.count] = NO_EXPERT
                    continue
                col[: len(z[k])] = z[k]


class NStepAccumulator:
    """Per-environment n-step return builder; feed 1-step transitions, get n-step ones out.

    `push` takes, for E environments at once, a step (`transitions.step_columns`: the frame
    pair, `actions`, `reward`, `done` (terminal), `truncated`, optionally `demo`). It returns
    the finished n-step transitions (possibly none).
    """

    def __init__(self, n_envs: int, n_step: int, gamma: float) -> None:
        if n_step < 1:
            raise ValueError(f"n_step must be ≥ 1, got {n_step}")
        self.n_envs, self.n_step, self.gamma = n_envs, n_step, gamma
        self.pending: list[list[dict[str, np.ndarray]]] = [[] for _ in range(n_envs)]

    def push(self, step: dict[str, np.ndarray], live_E: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Add one step of every env (`live_E` False: that env's episode is over, skip it)."""
        out: list[dict[str, np.ndarray]] = []
        for e in range(self.n_envs):
            if live_E is not None and not live_E[e]:
                continue
            t = {k: v[e] for k, v in step.items()}
            q = self.pending[e]
            q.append(t)
            ended = bool(t["done"]) or bool(t["truncated"])
            if len(q) == self.n_step:
                out.append(self._emit(q))
                q.pop(0)
            if ended:
                while q:
                    out.append(self._emit(q))
                    q.pop(0)
        if not out:
            return {}
        return {k: np.stack([o[k] for o in out]) for k in out[0]}

    def _emit(self, q: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        """The n-step transition starting at q[0], over q[0..len(q)-1]."""
        ret, disc = 0.0, 1.0
        last = q[-1]
        for t in q:
            ret += disc * float(t["reward"])
            disc *= self.gamma
            if t["done"]:
                disc = 0.0
                last = t
                break
        first = q[0]
        tr = pair(first, next_side(last))
        tr["actions"] = first["actions"]
        tr["proposed"] = proposed_of(first)
        tr["expert"] = expert_of(first)
        tr["reward"] = np.float32(ret)
        tr["discount"] = np.float32(disc)
        tr["demo"] = np.bool_(first.get("demo", OPTIONAL_COLUMNS["demo"]))
        return tr


class LabelBuffer:
    """A ring of single agent frames, each with the action a demonstrator chose for it (`task.label_fleets`).

    One row is one vessel's frame (the obs side of a step: `transitions.FRAME_COLUMNS` but the mixer's `state`)
    and its label. Rows carry no team reward and no fleet: frames of fleets of any size share one ring, and the
    learner's imitation term on them needs nothing else. Sampling is uniform; columns keep a fleet axis of
    one (`(n, 1, ...)`), so `learner.agent_batch` reads a sample as it reads a replay batch.
    """

    FRAME_KEYS = tuple(name for name in FRAME_COLUMNS if name != "state")

    def __init__(self, shape: TransitionShape, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"label buffer capacity must be ≥ 1 frame, got {capacity}")
        one = TransitionShape(1, shape.feature_dim, shape.state_dim, shape.crop_size, shape.n_tokens, shape.n_kin,
                              shape.global_channels, shape.global_size).columns()  # fmt: skip
        self.capacity = capacity
        self.cols = {name: np.zeros((capacity, *one[name][0]), dtype=one[name][1]) for name in self.FRAME_KEYS}
        self.cols["expert"] = np.zeros((capacity, 1), dtype=np.uint8)
        self.cursor = 0
        self.count = 0

    def __len__(self) -> int:
        return self.count

    def add(self, step: dict[str, np.ndarray], live_E: np.ndarray, labels_EN: np.ndarray) -> int:
        """The obs-side frames of the live worlds of a step (`transitions.step_columns`, (E, N, ...)), each with its
        label; a frame labelled `NO_EXPERT` is left out. Returns the frames added."""
        labels = np.asarray(labels_EN)[live_E].reshape(-1)
        keep = labels != NO_EXPERT
        m = int(keep.sum())
        if m == 0:
            return 0
        if m > self.capacity:
            raise ValueError(f"{m} frames do not fit a label buffer of {self.capacity}")
        idx = (self.cursor + np.arange(m)) % self.capacity
        for name in self.FRAME_KEYS:
            col = np.asarray(step[name])[live_E]
            self.cols[name][idx, 0] = col.reshape(-1, *col.shape[2:])[keep]
        self.cols["expert"][idx, 0] = labels[keep]
        self.cursor = int((self.cursor + m) % self.capacity)
        self.count = min(self.capacity, self.count + m)
        return m

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """n frames drawn uniformly (with replacement), columns `(n, 1, ...)`, labels in `expert`."""
        if self.count == 0:
            raise ValueError("cannot sample from an empty label buffer")
        idx = rng.integers(0, self.count, n)
        return {name: col[idx] for name, col in self.cols.items()}
