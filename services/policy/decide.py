"""Entity frame → Action: greedy policy, failsafe, shore commands, safety shield, live swap.

Pure library code (no Zenoh): the policy service decides with it, and held-out evaluation runs it
(`./fleet eval --deployed`); training collectors act greedily on the agent and build none.
Order of rules per frame, first match wins:
1. failsafe hold (FAILSAFE) — feature spec of the frame ≠ the policy's, nav missing, or
   camera, sonar and radar all missing (the vessel cannot see), or non-finite features;
   also when the policy itself raises (counted as `policy_error`);
2. shore HOLD (HOLD_COMMANDED) until RESUME;
3. shore RETURN_TO_START (RETURNING): steer the primitive nearest the bearing to the
   first nav fix this vessel had, hold within `arrival_radius_m` of it;
4. the policy's greedy action (argmax Q).
Rules 3 and 4 then pass the runtime safety shield (`services.policy.shield`: quays, contacts, escape;
SHIELD_VETO when it changes the action, `Action.vetoed` the unsafe actions).
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from protocol.actions import HEADINGS_RAD, N_ACTIONS, NO_ACTION
from protocol.messages import Action, ActionFlag, Command, EntityFrame, StreamFlag
from services.perception.encoders import FEATURE_MODALITIES, frame_provides
from services.policy.onnx_runtime import frames_to_arrays
from services.policy.shield import ShieldConfig, shield_batch

if TYPE_CHECKING:
    from services.policy.bundle import LoadedBundle

if TYPE_CHECKING:
    from services.policy.bundle import LoadedBundle

EXTEROCEPTION_MISSING = StreamFlag.CAMERA_MISSING | StreamFlag.SONAR_MISSING | StreamFlag.RADAR_MISSING
FAILSAFE_REASONS: tuple[str, ...] = (
    "feature_spec_mismatch",
    "nav_missing",
    "sensors_missing",
    "feature_width_mismatch",
    "non_finite_input",
    "policy_error",
)
COUNTERS: tuple[str, ...] = (
    "decisions",
    "failsafe",
    *(f"failsafe_{r}" for r in FAILSAFE_REASONS),
    "shield_vetoes",
    "shield_quay",
    "shield_escapes",
    "shield_no_safe_action",
    "swaps",
    *(f"command_{c.name.lower()}" for c in Command),
)
"""Every counter a Decider keeps, present from the start (other threads may copy them at any time)."""


@dataclass(frozen=True)
class DeciderConfig:
    shield: ShieldConfig = field(default_factory=ShieldConfig)
    arrival_radius_m: float = 5.0
    """Return-to-start holds once this close to the start position (one coverage cell)."""


class Policy(Protocol):
    """What a Decider drives: a learned bundle or a classical baseline."""

    name: str
    """Bundle string published in every Action (`ggt-qmix-complex@3`, `baseline:boustrophedon`)."""
    feature_spec: str | None
    """Feature-spec id the policy needs; None = any (baselines read kinematics and nav only)."""
    modalities: tuple[str, ...]
    """The Self-feature slices it reads (`encoders.FEATURE_MODALITIES`); a frame that lacks one is refused."""

    def evaluate(self, frames: Sequence[EntityFrame], batch: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray | None]:
        """(scores (B, 9) ranking the actions, Q-values (B, 9) or None); `batch` is `frames_to_arrays(frames)`."""
        ...


class LearnedPolicy:
    """A loaded policy bundle in eager PyTorch (`--runtime torch`); scores are its Q-values.

    A bundle whose agent reads a planner's advice (`AgentConfig.advice`) gets that planner as `advisor`, built for
    `scenario_cfg` (the harbour and fleet it plans on; default: the complex harbour); the `Decider` runs it."""

    def __init__(self, bundle: LoadedBundle, scenario_cfg=None) -> None:
        self.bundle = bundle
        self.name = bundle.ref
        self.feature_spec: str | None = bundle.feature_spec
        self.feature_width = bundle.agent.cfg.feature_width
        self.modalities = tuple(bundle.agent.cfg.modalities)
        self.advisor = advisor_for(getattr(bundle.agent.cfg, "advice", ""), scenario_cfg)

    def evaluate(self, frames: Sequence[EntityFrame], batch: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray | None]:
        import torch

        with torch.inference_mode():
            q = self.bundle.agent({k: torch.from_numpy(np.require(v, requirements=["C", "W"])) for k, v in batch.items()}).float().numpy()
        return q, q


class BaselinePolicy:
    """A classical baseline from `services.policy.baselines`, scored for the shield's fallback.

    Its chosen action scores highest; other headings by how close they point to it (cosine),
    hold between a right-angle turn and turning back: a vetoed baseline swerves, not stops.
    """

    def __init__(self, name: str, baseline) -> None:
        self.name = f"baseline:{name}"
        self.feature_spec: str | None = None
        self.feature_width = None
        self.modalities: tuple[str, ...] = ()
        self.baseline = baseline

    def evaluate(self, frames: Sequence[EntityFrame], batch: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray | None]:
        actions = np.clip(np.asarray(self.baseline.decide(list(frames)), dtype=np.int64).reshape(len(frames)), 0, N_ACTIONS - 1)
        return baseline_scores(actions), None


def advisor_for(advice: str, scenario_cfg=None):
    """The planner a learned policy reads beside its frames (`AgentConfig.advice`), one slot per vessel of the
    scenario's fleet; None for "" (no advice)."""
    if not advice:
        return None
    from services.policy.baselines import make_advisor
    from services.sim.config import make_config

    return make_advisor(advice, scenario_cfg if scenario_cfg is not None else make_config("complex"))


def _hand_over_advisor(old, new) -> None:
    """A swap mid-episode keeps the planner that advises: where the outgoing and incoming policies read the same
    planner on the same harbour, the incoming one takes over the outgoing one's (its belief holds the water covered so
    far; a fresh one would advise as if the episode had just begun)."""
    a, b = getattr(old, "advisor", None), getattr(new, "advisor", None)
    if a is not None and b is not None and a is not b and type(a) is type(b) and a.cfg == b.cfg:
        new.advisor = a


def baseline_scores(actions_B: np.ndarray) -> np.ndarray:
    """(B, 9) scores ranking every action by closeness to the chosen one (chosen = 2)."""
    ang = HEADINGS_RAD
    chosen_ang = HEADINGS_RAD[np.maximum(actions_B, 1) - 1]
    scores = np.zeros((len(actions_B), N_ACTIONS), np.float32)
    scores[:, 1:] = np.cos(ang[None, :] - chosen_ang[:, None])
    scores[:, 0] = -0.5
    scores[actions_B == 0, 1:] = 0.0
    scores[np.arange(len(actions_B)), actions_B] = 2.0
    return scores


def failsafe_reason(
    frame: EntityFrame, feature_spec: str | None, feature_width: int | None, modalities: tuple[str, ...] = FEATURE_MODALITIES
) -> str | None:
    """Why this frame must not reach the policy, or None. Names are the counter keys. A frame of the policy's
    encoders that computes only some Self-feature slices (`encoders.frame_feature_spec`) passes when it has
    every slice the policy reads (`modalities`)."""
    if feature_spec is not None and not frame_provides(frame.feature_spec, feature_spec, modalities):
        return "feature_spec_mismatch"
    if frame.flags & StreamFlag.NAV_MISSING:
        return "nav_missing"
    if frame.flags & EXTEROCEPTION_MISSING == EXTEROCEPTION_MISSING:
        return "sensors_missing"
    if feature_width is not None and frame.features.shape != (feature_width,):
        return "feature_width_mismatch"
    if not (np.isfinite(frame.features).all() and np.isfinite(frame.nav).all()):
        return "non_finite_input"
    return None


@dataclass
class _VesselState:
    mode: Command = Command.RESUME
    start_xy: tuple[float, float] | None = None
    last_action: int = NO_ACTION
    """The action this Decider sent the vessel last (after the shield and failsafe), the agent's `last` input."""
    last_stamp_s: float = -math.inf
    """Stamp of the frame it answered; an earlier stamp is a new episode (the sim restarted): no last action then."""


class Decider:
    """Turns entity frames into Actions for one or more vessels; thread-safe stage/rollback of policies."""

    def __init__(self, policy: Policy, cfg: DeciderConfig = DeciderConfig()) -> None:
        self.cfg = cfg
        self._active: Policy = policy
        self._previous: Policy | None = None
        self._pending: Policy | None = None
        self._lock = threading.Lock()
        self._swapped = False
        self._vessels: dict[int, _VesselState] = {}
        self.counters: Counter[str] = Counter(dict.fromkeys(COUNTERS, 0))
        self.last_failsafe: str | None = None
        """Reason of the latest failsafe hold (a `FAILSAFE_REASONS` name), for logs."""

    # --- policy slots ----------------------------------------------------------------
    @property
    def policy(self) -> Policy:
        return self._active

    @property
    def pending(self) -> Policy | None:
        return self._pending

    def stage(self, policy: Policy) -> None:
        """Make `policy` active from the next decision on (already loaded: switching costs nothing)."""
        with self._lock:
            self._pending = policy

    def rollback(self) -> str:
        """Cancel a staged swap, or stage the previous policy again; returns the name that will act."""
        with self._lock:
            if self._pending is not None:
                self._pending = None
                return self._active.name
            if self._previous is None:
                raise RuntimeError(f"nothing to roll back to: {self._active.name} is the only policy this process has run")
            self._pending = self._previous
            return self._previous.name

    def _apply_pending(self) -> None:
        with self._lock:
            if self._pending is not None:
                old, new = self._active, self._pending
                self._previous, self._active, self._pending = old, new, None
                self._swapped = True
                self.counters["swaps"] += 1
                _hand_over_advisor(old, new)

    # --- shore commands ----------------------------------------------------------------
    def command(self, command: int, usv: int = 0) -> None:
        """Apply a shore command (HOLD, RESUME, RETURN_TO_START) to vessel `usv`."""
        self._vessel(usv).mode = Command(command)
        self.counters[f"command_{Command(command).name.lower()}"] += 1

    def mode(self, usv: int = 0) -> Command:
        return self._vessel(usv).mode

    def start_position(self, usv: int = 0) -> tuple[float, float] | None:
        return self._vessel(usv).start_xy

    def _vessel(self, usv: int) -> _VesselState:
        return self._vessels.setdefault(int(usv), _VesselState())

    # --- decisions ---------------------------------------------------------------------
    def decide(self, frame: EntityFrame) -> Action:
        return self.decide_batch([frame])[0]

    def decide_batch(self, frames: Sequence[EntityFrame]) -> list[Action]:
        """One Action per frame (same order); one policy evaluation for the whole batch."""
        t0 = time.perf_counter()
        self._apply_pending()
        policy = self._active
        n = len(frames)
        actions = np.zeros(n, np.int64)
        flags = np.zeros(n, np.int64)
        q_out: list[np.ndarray] = [np.zeros(0, np.float32)] * n
        scores = np.zeros((n, N_ACTIONS), np.float32)
        steer = np.zeros(n, bool)  # frames whose action passes the shield
        learned: list[int] = []
        advisor = getattr(policy, "advisor", None)
        restarted = False
        for i, f in enumerate(frames):
            st = self._vessel(f.usv)
            if float(f.stamp_s) < st.last_stamp_s:
                st.last_action, restarted = NO_ACTION, True
            if st.start_xy is None and not f.flags & StreamFlag.NAV_MISSING and np.isfinite(f.nav[:2]).all():
                st.start_xy = (float(f.nav[0]), float(f.nav[1]))
            reason = failsafe_reason(f, policy.feature_spec, getattr(policy, "feature_width", None), getattr(policy, "modalities", FEATURE_MODALITIES))
            if reason is not None:
                flags[i] |= ActionFlag.FAILSAFE
                self.counters["failsafe"] += 1
                self.counters[f"failsafe_{reason}"] += 1
                self.last_failsafe = reason
            elif st.mode == Command.HOLD:
                flags[i] |= ActionFlag.HOLD_COMMANDED
            elif st.mode == Command.RETURN_TO_START:
                flags[i] |= ActionFlag.RETURNING
                scores[i], steer[i] = self._return_scores(f, st)
            else:
                learned.append(i)
                steer[i] = True
        advice = None
        if advisor is not None:  # on every frame, as in training: the planner's belief follows the whole episode
            if restarted:
                advisor.reset()
            try:
                advice = np.asarray(advisor.decide(list(frames)), np.int64)
            except ValueError:  # a frame the planner cannot place (a vessel outside its fleet): no advice
                advice = np.full(n, NO_ACTION, np.int64)
        if learned:
            last = np.array([self._vessel(frames[i].usv).last_action for i in learned], np.int64)
            batch = frames_to_arrays([frames[i] for i in learned], last, None if advice is None else advice[learned])
            try:
                s, q = policy.evaluate([frames[i] for i in learned], batch)
            except Exception as exc:  # noqa: BLE001 - a failing policy must not stop the vessel deciding: hold
                steer[learned] = False
                flags[learned] |= ActionFlag.FAILSAFE
                self.counters["failsafe"] += len(learned)
                self.counters["failsafe_policy_error"] += len(learned)
                self.last_failsafe = f"policy_error ({type(exc).__name__}: {exc})"
            else:
                scores[learned] = s
                if q is not None:
                    for k, i in enumerate(learned):
                        q_out[i] = q[k].astype(np.float32)
        vetoed_bits = np.zeros(n, np.int64)
        idx = np.flatnonzero(steer)
        if idx.size:
            sel = scores[idx]
            if self.cfg.shield.enabled:
                cfg = self.cfg.shield
                sb = batch if learned == idx.tolist() else frames_to_arrays([frames[i] for i in idx])
                own_xy = np.array([frames[i].nav[:2] for i in idx], np.float64)
                d = shield_batch(sel, sb["kinematics"], sb["mask"], own_xy, cfg)
                chosen = d.actions_B
                flags[idx] |= d.flags_B
                vetoed_bits[idx] = d.vetoed_B
                for flag, counter in ((ActionFlag.SHIELD_VETO, "shield_vetoes"), (ActionFlag.SHIELD_QUAY, "shield_quay"), (ActionFlag.SHIELD_ESCAPE, "shield_escapes"), (ActionFlag.SHIELD_NO_SAFE, "shield_no_safe_action")):
                    self.counters[counter] += int(((d.flags_B & flag) != 0).sum())
            else:
                chosen = sel.argmax(-1)
            actions[idx] = chosen
        if self._swapped:
            flags |= ActionFlag.SWAPPED
            self._swapped = False
        for i, f in enumerate(frames):
            st = self._vessel(f.usv)
            st.last_action, st.last_stamp_s = int(actions[i]), float(f.stamp_s)
        self.counters["decisions"] += n
        latency_ms = (time.perf_counter() - t0) * 1e3
        return [
            Action(
                usv=int(f.usv),
                seq=int(f.seq),
                stamp_s=float(f.stamp_s),
                action=int(actions[i]),
                flags=int(flags[i]),
                latency_ms=float(latency_ms),
                bundle=policy.name,
                q_values=q_out[i],
                vetoed=int(vetoed_bits[i]),
            )
            for i, f in enumerate(frames)
        ]

    def _return_scores(self, frame: EntityFrame, st: _VesselState) -> tuple[np.ndarray, bool]:
        """Scores ranking the primitives by how well they point home; (hold-only, False) once arrived."""
        s = np.full(N_ACTIONS, -2.0, np.float32)
        if st.start_xy is None:
            s[0] = 0.0
            return s, False
        dx, dy = st.start_xy[0] - float(frame.nav[0]), st.start_xy[1] - float(frame.nav[1])
        if math.hypot(dx, dy) <= self.cfg.arrival_radius_m:
            s[0] = 0.0
            return s, False
        bearing = math.atan2(dy, dx)
        s[1:] = np.cos(bearing - HEADINGS_RAD)
        return s, True
