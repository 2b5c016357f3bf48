"""Pure tick logic of the sim service: which action each vessel gets, and injected sensor faults.

`ActionBook` collects the vessels' `Action`s for the current tick and resolves them by the
failsafe rule of docs/architecture.md §2: a late or missing action means the vessel keeps its last command
for one tick, then holds station. `SensorFaults` applies the fault injector's sensor-stream
faults (drop, delay) to what the sim publishes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from protocol.actions import HOLD, N_ACTIONS
from protocol.keys import SENSOR_STREAMS


@dataclass
class ActionBook:
    """Actions received for the current tick, and the failsafe for the ones that are missing."""

    n_usv: int
    received: dict[int, int] = field(default_factory=dict)  # usv -> action for the current tick
    last: np.ndarray = field(init=False)
    missed: np.ndarray = field(init=False)
    counts: dict[str, int] = field(default_factory=lambda: {"on_time": 0, "late": 0, "missing": 0, "invalid": 0, "forged": 0})
    """`forged`: an action whose `usv` is not the vessel its key names (refused: one vessel's key never steers another)."""

    def __post_init__(self) -> None:
        self.last = np.zeros(self.n_usv, dtype=np.int64)
        self.missed = np.zeros(self.n_usv, dtype=np.int64)

    def offer(self, usv: int, seq: int, action: int, tick: int, key_usv: int | None = None) -> bool:
        """Take an action for tick `seq`; only actions for the current tick count. True if taken.

        `key_usv`: the vessel named by the key it came on (`fleet/<run>/usv/<i>/action`); it must be `usv`.
        """
        if key_usv is not None and key_usv != usv:
            self.counts["forged"] += 1
            return False
        if not (0 <= usv < self.n_usv) or not (0 <= action < N_ACTIONS):
            self.counts["invalid"] += 1
            return False
        if seq != tick:
            self.counts["late"] += seq < tick
            return False
        self.received[usv] = int(action)
        return True

    def complete(self, expected: set[int] | None = None) -> bool:
        """Every expected vessel (default: all) has acted for this tick: lockstep may advance."""
        if expected is None:
            return len(self.received) == self.n_usv
        return expected.issubset(self.received)

    def resolve(self) -> tuple[np.ndarray, np.ndarray]:
        """(actions (N,), failsafe (N,) bool) for this tick; clears the book for the next one."""
        actions = np.zeros(self.n_usv, dtype=np.int64)
        failsafe = np.zeros(self.n_usv, dtype=bool)
        for i in range(self.n_usv):
            if i in self.received:
                actions[i] = self.received[i]
                self.missed[i] = 0
                self.counts["on_time"] += 1
            else:
                self.missed[i] += 1
                self.counts["missing"] += 1
                actions[i] = self.last[i] if self.missed[i] == 1 else HOLD
                failsafe[i] = self.missed[i] > 1
        self.last = actions.copy()
        self.received = {}
        return actions, failsafe


@dataclass
class _Fault:
    kind: str
    usv: int
    stream: str
    delay_s: float = 0.0


class SensorFaults:
    """Active sensor-stream faults from `Keys.sim_control()` JSON: drop or delay one vessel's stream."""

    def __init__(self) -> None:
        self.active: dict[tuple[int, str], _Fault] = {}
        self._delayed: list[tuple[float, int, str, object]] = []  # (release time, usv, stream, message)
        self.errors: list[str] = []

    def command(self, text: str | bytes) -> None:
        """Apply one control message, e.g. {"phase": "start", "kind": "sensor_drop", "usv": 2, "stream": "sonar"}."""
        try:
            obj = json.loads(text)
            kind, phase, usv, stream = obj["kind"], obj["phase"], int(obj["usv"]), obj["stream"]
            if kind not in ("sensor_drop", "sensor_delay") or phase not in ("start", "end") or stream not in SENSOR_STREAMS:
                raise ValueError(f"kind {kind!r}, phase {phase!r}, stream {stream!r}")
        except (ValueError, KeyError, TypeError) as exc:
            self.errors.append(f"sim control message refused ({exc}): {text[:200]!r}")
            return
        if phase == "start":
            self.active[(usv, stream)] = _Fault(kind, usv, stream, float(obj.get("delay_s", 0.0)))
        else:
            self.active.pop((usv, stream), None)

    def filter(self, now_s: float, usv: int, stream: str, msg: object) -> object | None:
        """The message to publish now (None when dropped or held back for a delay)."""
        f = self.active.get((usv, stream))
        if f is None:
            return msg
        if f.kind == "sensor_delay":
            self._delayed.append((now_s + f.delay_s, usv, stream, msg))
        return None

    def due(self, now_s: float) -> list[tuple[int, str, object]]:
        """Delayed messages whose release time has come (oldest first)."""
        ready = [d for d in self._delayed if d[0] <= now_s + 1e-9]
        self._delayed = [d for d in self._delayed if d[0] > now_s + 1e-9]
        return [(u, s, m) for _, u, s, m in sorted(ready, key=lambda d: d[0])]
