"""Collision anatomy: every contact event of an evaluation, classified, so each change is judged by it.

Per event (a rising edge of the sim's contact rule, as it counts collisions): what was hit
(another vessel, a surface obstacle, a submerged one); whether the vessel's entity frame just
before had it as a token, and for how many frames in a row; whether the vessel was near a quay;
whether the obstacle ran into a slow vessel (holding or drifting); and whether the same pair
touched within the last few steps (a repeat contact: sliding along one obstacle). Pure: reads
the sim's world and the frames the policy saw; `evaluation.run_episodes` drives it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from protocol.messages import EntityFrame, TokenType

KINDS = ("vessel", "surface", "submerged")


@dataclass(frozen=True)
class AnatomyConfig:
    quay_m: float = 10.0
    """A vessel within this of a quay (hull centre to wall) is 'near a quay'."""
    slow_m_s: float = 0.3
    """A vessel slower than this over ground was holding or drifting: the obstacle ran into it."""
    repeat_steps: int = 10
    """The same pair touching again within this many steps is a repeat contact."""
    match_m: float = 3.0
    """A token within this of an object's true relative position (or within its radius) is that object."""


@dataclass(frozen=True)
class CollisionEvent:
    seed: int
    step: int
    usv: int
    kind: str
    other: int
    """Obstacle index, or the other vessel's index."""
    seen_prev: bool
    """A token of it was in the vessel's last entity frame before the contact."""
    seen_frames: int
    """Consecutive frames up to the contact in which it was a token."""
    near_quay: bool
    obstacle_into_slow_vessel: bool
    repeat: bool
    vessel_speed_m_s: float


class CollisionAnatomy:
    """Observer of one world (`world` index of the sim) across episodes."""

    def __init__(self, cfg: AnatomyConfig | None = None, world: int = 0) -> None:
        self.cfg = cfg or AnatomyConfig()
        self.b = world
        self.events: list[CollisionEvent] = []
        self._seed = 0

    def episode_start(self, seed: int, sim) -> None:
        self._seed = int(seed)
        n, m = sim.n_usv, sim.w.obs_r_BM.shape[1]
        self._streak_obs = np.zeros((n, m), np.int64)
        self._streak_usv = np.zeros((n, n), np.int64)
        self._last_obs = np.full((n, m), -(10**9))
        self._last_usv = np.full((n, n), -(10**9))

    def before_step(self, sim, frames: list[EntityFrame]) -> None:
        """Note which objects each vessel's frame shows."""
        w, b = sim.w, self.b
        for i, f in enumerate(frames):
            seen_o, seen_u = _matches(f, w.pos_BN2[b, i], w.obs_pos_BM2[b], w.obs_r_BM[b], w.pos_BN2[b], i, self.cfg.match_m)
            self._streak_obs[i] = np.where(seen_o, self._streak_obs[i] + 1, 0)
            self._streak_usv[i] = np.where(seen_u, self._streak_usv[i] + 1, 0)

    def after_step(self, sim) -> None:
        """Classify the contact events of the step (the sim's own, sub-step by sub-step: `BatchedSim.step_events`)."""
        w, b, c = sim.w, self.b, self.cfg
        step = int(sim.step_index)
        speed = np.linalg.norm(w.vel_BN2[b], axis=-1)
        x, y = w.pos_BN2[b, :, 0], w.pos_BN2[b, :, 1]
        quay = np.minimum(np.minimum(x, sim.cfg.map_w - x), np.minimum(y, sim.cfg.map_h - y)) < c.quay_m
        for world, i, what, other in sim.step_events:
            if world != b:
                continue
            if what == "obstacle":
                m = other
                obs_speed = float(np.linalg.norm(w.obs_vel_BM2[b, m]))
                self.events.append(
                    CollisionEvent(
                        seed=self._seed, step=step, usv=i, kind="submerged" if w.obs_sub_BM[b, m] else "surface", other=m,
                        seen_prev=bool(self._streak_obs[i, m] > 0), seen_frames=int(self._streak_obs[i, m]), near_quay=bool(quay[i]),
                        obstacle_into_slow_vessel=bool(speed[i] < c.slow_m_s and obs_speed > 0.1), repeat=bool(step - self._last_obs[i, m] <= c.repeat_steps),
                        vessel_speed_m_s=float(speed[i]),
                    )  # fmt: skip
                )
                self._last_obs[i, m] = step
            else:
                j = other
                streak = max(self._streak_usv[i, j], self._streak_usv[j, i])
                self.events.append(
                    CollisionEvent(
                        seed=self._seed, step=step, usv=i, kind="vessel", other=j, seen_prev=bool(streak > 0), seen_frames=int(streak),
                        near_quay=bool(quay[i] or quay[j]), obstacle_into_slow_vessel=False,
                        repeat=bool(step - self._last_usv[i, j] <= c.repeat_steps), vessel_speed_m_s=float(speed[i]),
                    )  # fmt: skip
                )
                self._last_usv[i, j] = step

    def table(self, episodes: int) -> dict:
        """Counts per episode by class, and the events themselves."""
        ev = self.events
        per = max(int(episodes), 1)

        def rate(pred) -> float:
            return round(sum(1 for e in ev if pred(e)) / per, 3)

        rows = {
            "events": rate(lambda e: True),
            **{f"kind_{k}": rate(lambda e, k=k: e.kind == k) for k in KINDS},
            "never_seen": rate(lambda e: not e.seen_prev),
            "seen_in_previous_frame": rate(lambda e: e.seen_prev),
            "seen_under_3_frames": rate(lambda e: 0 < e.seen_frames < 3),
            "near_quay": rate(lambda e: e.near_quay),
            "obstacle_into_slow_vessel": rate(lambda e: e.obstacle_into_slow_vessel),
            "repeat_contact": rate(lambda e: e.repeat),
            "submerged_never_seen": rate(lambda e: e.kind == "submerged" and not e.seen_prev),
        }
        return {"per_episode": rows, "episodes": per, "config": asdict(self.cfg), "events": [asdict(e) for e in ev]}


def _matches(frame: EntityFrame, own_true: np.ndarray, obs_xy: np.ndarray, obs_r: np.ndarray, usv_xy: np.ndarray, i: int, gate_m: float):
    """(obstacles seen (M,), vessels seen (N,)) by the tokens of one frame, against true relative positions."""
    kin, mask, types = frame.kinematics, frame.mask, frame.types
    valid = mask & (np.arange(len(mask)) > 0)
    obst = valid & np.isin(types, (int(TokenType.OBSTACLE_SURFACE), int(TokenType.OBSTACLE_SUBMERGED)))
    others = valid & ~obst  # teammates, or anything perception did not call an obstacle
    seen_o = np.zeros(len(obs_xy), bool)
    seen_u = np.zeros(len(usv_xy), bool)
    if obst.any() and len(obs_xy):
        rel_true = obs_xy - own_true  # (M, 2)
        d = np.linalg.norm(kin[obst, None, 0:2] - rel_true[None], axis=-1)  # (tokens, M)
        seen_o = (d <= np.maximum(gate_m, obs_r)[None]).any(0)
    if others.any():
        rel_true = usv_xy - own_true
        d = np.linalg.norm(kin[others, None, 0:2] - rel_true[None], axis=-1)
        seen_u = (d <= gate_m).any(0) & (np.arange(len(usv_xy)) != i)
    return seen_o, seen_u


def markdown(table: dict) -> str:
    """The anatomy as a Markdown table: events per episode by class."""
    lines = [f"| collision anatomy ({table['episodes']} episodes) | per episode |", "|---|---|"]
    lines += [f"| {k.replace('_', ' ')} | {v:.2f} |" for k, v in table["per_episode"].items()]
    return "\n".join(lines)
