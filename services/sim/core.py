"""`BatchedSim`: B independent harbour worlds advanced together (docs/contracts.md).

    sim = BatchedSim(make_config("complex"), batch=16, seed=0)
    res = sim.step(actions_BN)                  # int (B, n_usv) in [0, 9)
    msgs = sim.sensor_messages(b, usv)          # nav/camera/sonar/radar due now (None = not due / dropped)

Reproducible: the same (config, batch, seed, actions) give the same episode. The world and
the sensors draw from separate random streams, so switching sensors off leaves the physics
unchanged.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from protocol.actions import N_ACTIONS
from protocol.keys import SENSOR_STREAMS
from protocol.messages import (
    MAX_OBSTACLES,
    MAX_TEAMMATES,
    N_KIN,
    Camera,
    Nav,
    Radar,
    Sonar,
    TokenType,
    Truth,
)
from services.sim import metrics, sensors
from services.sim.config import ScenarioConfig, sensor_due, sensor_phase
from services.sim.world import (
    CoverageStencil,
    NearPairs,
    contact_events,
    covered_count,
    integrate,
    move_obstacles,
    new_world,
    set_actions,
)

MAX_CONTACTS = MAX_TEAMMATES + MAX_OBSTACLES


@dataclass
class StepResult:
    """What one step did, per world."""

    reward_B: np.ndarray
    collisions_B: np.ndarray  # contact events this step
    done_B: np.ndarray  # coverage reached cfg.done_coverage
    truncated_B: np.ndarray  # episode_steps reached (and not done)
    coverage_B: np.ndarray  # coverage rate after the step
    coverage_gain_B: np.ndarray  # newly covered passable cells this step
    energy_B: np.ndarray  # sum over vessels of |v|^2 this step


def _streams(sensors_on: bool | Iterable[str]) -> frozenset[str]:
    if sensors_on is True:
        return frozenset(SENSOR_STREAMS)
    if sensors_on is False or sensors_on is None:
        return frozenset()
    chosen = frozenset(sensors_on)
    unknown = chosen - set(SENSOR_STREAMS)
    if unknown:
        raise ValueError(f"unknown sensor streams {sorted(unknown)}; expected some of {SENSOR_STREAMS}")
    return chosen


class BatchedSim:
    """B worlds of one scenario; `sensors` = True (all), False (none) or a set of stream names."""

    def __init__(self, cfg: ScenarioConfig, batch: int = 1, seed: int = 0, sensors: bool | Iterable[str] = True):
        if batch < 1:
            raise ValueError(f"batch={batch} must be >= 1")
        self.cfg = cfg
        self.batch = int(batch)
        self.n_usv = cfg.n_usv
        self.streams = _streams(sensors)
        self._phase = {s: np.array([sensor_phase(cfg, s, i) for i in range(self.n_usv)]) for s in SENSOR_STREAMS}
        self.stencil = CoverageStencil(cfg)
        self._base_seed = int(seed)
        self.episode = -1
        self.reset(seed)

    # ------------------------------------------------------------------ episode control
    def reset(self, seed: int | None = None) -> None:
        """Start a new episode in every world; `seed` restarts the seed sequence."""
        if seed is not None:
            if int(seed) < 0:
                raise ValueError(f"seed {seed} must be >= 0")
            self._base_seed = int(seed)
            self.episode = -1
        self.episode += 1
        world_ss, sensor_ss = np.random.SeedSequence([self._base_seed, self.episode]).spawn(2)
        self._rng = np.random.default_rng(world_ss)
        self._srng = np.random.default_rng(sensor_ss)
        self.w = new_world(self.cfg, self.batch, self._rng)
        self.step_index = 0
        self.time_s = 0.0
        self._n_passable = np.maximum(self.w.passable_BHW.sum(axis=(1, 2)), 1)
        # Launch slots are covered before anyone moves: that is not progress.
        self.stencil.mark(self.w.cover_BHW, self.w.pos_BN2)
        self._initial_cells = covered_count(self.w)
        self._count = self._initial_cells.copy()
        self._coop = np.zeros((self.batch, self.n_usv), dtype=np.int64)
        self._energy = np.zeros(self.batch)
        self._collisions = np.zeros(self.batch, dtype=np.int64)
        # The step coverage first reached `MILESTONE_COVERAGE`, and κ's and the path's sums then (metrics "..._to_90").
        self._milestone_step = np.full(self.batch, -1, dtype=np.int64)
        self._milestone_coop = np.zeros(self.batch, dtype=np.int64)
        self._milestone_cells = np.zeros(self.batch, dtype=np.int64)
        self._milestone_path = np.zeros(self.batch)
        self._sst = sensors.new_sensor_state(self.cfg, self.w, self._srng)
        self._contacts: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray] | None] = {"radar": None, "sonar": None}
        """Per stream: (vessel index, contact rows, sample time per row) of each vessel's latest sample."""
        self._render()

    @property
    def seed(self) -> int:
        return self._base_seed

    def step(self, actions_BN: np.ndarray) -> StepResult:
        """Advance every world by one decision step (cfg.dt seconds) under the given actions."""
        cfg, w = self.cfg, self.w
        a = np.asarray(actions_BN)
        if a.shape != (self.batch, self.n_usv) or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"actions must be an int array of shape ({self.batch}, {self.n_usv}), got {a.dtype} {a.shape}")
        if a.size and (a.min() < 0 or a.max() >= N_ACTIONS):
            raise ValueError(f"actions must lie in [0, {N_ACTIONS}), got min {a.min()} max {a.max()}")
        p0, v0 = w.pos_BN2.copy(), w.vel_BN2.copy()
        before = w.cover_BHW.copy()
        count0 = self._count
        set_actions(cfg, w, a)
        h = cfg.dt / cfg.substeps
        coll = np.zeros(self.batch, dtype=np.int64)
        energy = np.zeros((self.batch, self.n_usv))
        near = NearPairs(cfg, w)
        # Obstacles (≤ ~1 m/s with the current) move once per step, by at most ~2 m; vessels are integrated finely.
        move_obstacles(cfg, w, cfg.dt, self._rng)
        self.step_events: list[tuple[int, int, str, int]] = []
        """This step's contact events: (world, vessel, "obstacle" | "vessel", obstacle or other vessel)."""
        for s in range(cfg.substeps):
            integrate(cfg, w, h, near)
            coll += contact_events(cfg, w, near, self.step_events)
            if s % 2 == 1 or s == cfg.substeps - 1:
                # Every second sub-step: marks <= 4 m apart, far inside the 7.5 m swath radius.
                self.stencil.mark(w.cover_BHW, w.pos_BN2)
            energy += w.speed_BN**2 / cfg.substeps
        self._count = covered_count(w)
        gain = self._count - count0
        energy_B = energy.sum(axis=1)
        reward = cfg.w_cov * gain / self._n_passable - cfg.w_col * coll - cfg.w_energy * energy_B
        coop = metrics.proactive_avoidance(cfg, p0, v0, w.pos_BN2, w.vel_BN2)
        coop |= metrics.efficient_coverage(cfg, self.stencil, w.pos_BN2, before, w.passable_BHW)
        self._coop += coop
        self._energy += energy_B
        self._collisions += coll
        self.step_index += 1
        self.time_s = self.step_index * cfg.dt
        cov = self.coverage_rate()
        first = (self._milestone_step < 0) & (cov >= metrics.MILESTONE_COVERAGE)
        if first.any():
            self._milestone_step[first] = self.step_index
            self._milestone_coop[first] = self._coop[first].sum(axis=1)
            self._milestone_cells[first] = (self._count - self._initial_cells)[first]
            self._milestone_path[first] = w.path_len_BN[first].sum(axis=1)
        done = cov >= cfg.done_coverage
        truncated = (self.step_index >= cfg.episode_steps) & ~done
        self._render()
        return StepResult(reward, coll, done, np.broadcast_to(truncated, done.shape).copy(), cov, gain, energy_B)

    def coverage_rate(self) -> np.ndarray:
        """Covered passable cells / passable cells, per world (B,)."""
        return self._count / self._n_passable

    def start_positions(self, b: int) -> np.ndarray:
        """(n_usv, 2) launch slots of world b: the return-to-start targets."""
        return self.w.start_BN2[b].copy()

    # ------------------------------------------------------------------ sensors
    def _render(self) -> None:
        """Sample every stream that is due at this step (each vessel's own phase, `sensor_phase`; per-vessel dropouts)."""
        cfg, w, st, rng = self.cfg, self.w, self._sst, self._srng
        B, N = self.batch, self.n_usv
        self._samples: dict[str, dict | None] = {}
        self._due: dict[str, np.ndarray] = {}
        for stream in SENSOR_STREAMS:
            due_N = sensor_due(self.step_index, getattr(cfg, f"{stream}_period"), self._phase[stream])
            if stream not in self.streams or not due_N.any():
                self._samples[stream] = None
                continue
            self._due[stream] = due_N
            dropped = (rng.random((B, N)) < getattr(cfg, f"{stream}_dropout")) | ~due_N  # not due: no sample, as if lost
            stamp = np.maximum(self.time_s + rng.normal(0.0, cfg.stamp_jitter_s, (B, N)), 0.0)
            seq = st.seq[stream].copy()
            st.seq[stream] += due_N
            sample = {"dropped": dropped, "stamp": stamp, "seq": seq}
            if stream == "nav":
                sample["data"] = sensors.render_nav(cfg, w, st, rng)
                self._last_nav = sample["data"].reshape(B * N, -1)  # the vessels' latest own estimate
            elif stream == "camera":
                sample["data"] = sensors.render_cameras(cfg, w, st, rng)
            elif stream == "radar":
                sample["data"] = sensors.render_radar(cfg, w, st, rng, ~dropped)
            else:
                sample["data"], sample["contacts"] = sensors.render_sonar(cfg, w, rng, ~dropped)
            self._samples[stream] = sample
        self._update_contacts()

    def _update_contacts(self) -> None:
        """Radar and sonar contacts relative to the vessel (north-up, metres), placed with its own heading."""
        if "nav" not in self.streams:
            return
        flat = self._last_nav
        for stream in ("radar", "sonar"):
            s = self._samples.get(stream)
            if s is None:
                continue
            rag = s["contacts"] if stream == "sonar" else s["data"]
            agent = np.repeat(np.arange(self.batch * self.n_usv), np.diff(rag.offsets))
            rows = rag.rows.astype(np.float64)
            ang = flat[agent, 2] + rows[:, 1]
            centre_range = rows[:, 0] + (rows[:, 2] if stream == "sonar" else 0.0)  # sonar ranges the near surface
            rel = centre_range[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
            # Neither sensor gives identity; a contact the size of a hull is taken for a teammate.
            other = TokenType.OBSTACLE_SURFACE if stream == "radar" else TokenType.OBSTACLE_SUBMERGED
            small = rows[:, 2] <= self.cfg.usv_radius + 0.5
            kind = np.where(small, float(TokenType.TEAMMATE), float(other))[:, None]
            new = (agent, np.concatenate([rel, rows[:, 2:3], kind], 1), np.full(len(agent), self.time_s))
            old, due_A = self._contacts[stream], np.tile(self._due[stream], self.batch)
            if old is not None and not due_A.all():  # vessels out of phase keep their last sample's contacts
                keep = ~due_A[old[0]]
                new = tuple(np.concatenate([o[keep], n]) for o, n in zip(old, new))
            self._contacts[stream] = new

    def vessel_view(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What each vessel knows, as entity-frame arrays over all B·N vessels.

        Returns nav (B·N, 7) per `NAV_COLUMNS` (its own noisy estimate), contact kinematics
        (B·N, 15, 7) per `KINEMATICS_COLUMNS` from its latest radar and sonar samples, nearest
        first (radar contacts of hull size typed as teammates; untracked, so relative velocity is
        minus the own velocity, as for a static object), and their validity mask (B·N, 15).
        """
        A = self.batch * self.n_usv
        if "nav" not in self.streams:
            raise ValueError("vessel_view needs the nav stream: create the sim with sensors=True or including 'nav'")
        nav = self._last_nav
        kin = np.zeros((A, MAX_CONTACTS, N_KIN), dtype=np.float32)
        mask = np.zeros((A, MAX_CONTACTS), dtype=bool)
        parts = [c for c in self._contacts.values() if c is not None]
        if parts:
            agent = np.concatenate([p[0] for p in parts])
            rows = np.concatenate([p[1] for p in parts])
            # A contact from an older sample moves back by the vessel's own (dead-reckoned) travel since.
            age = self.time_s - np.concatenate([p[2] for p in parts])
            rel = rows[:, 0:2] - nav[agent, 4:6] * age[:, None]
            dist = np.hypot(rel[:, 0], rel[:, 1])
            order = np.lexsort((dist, agent))
            agent, rel, rows = agent[order], rel[order], rows[order]
            first = np.searchsorted(agent, agent, side="left")
            rank = np.arange(len(agent)) - first
            keep = rank < MAX_CONTACTS
            a, k = agent[keep], rank[keep]
            kin[a, k, 0:2] = rel[keep]
            kin[a, k, 2:4] = -nav[a, 4:6]  # no tracking here: contacts taken as static
            kin[a, k, 4] = rows[keep, 2]
            kin[a, k, 5] = rows[keep, 3]
            kin[a, k, 6] = 1.0
            mask[a, k] = True
        return nav[:, :7].astype(np.float32), kin, mask

    def sensor_messages(self, b: int, usv: int) -> dict[str, object | None]:
        """Messages of vessel `usv` in world `b` sampled at this step (None = not due or dropped)."""
        a = b * self.n_usv + usv
        out: dict[str, object | None] = {}
        for stream in SENSOR_STREAMS:
            s = self._samples.get(stream)
            if s is None or s["dropped"][b, usv]:
                out[stream] = None
                continue
            head = {"usv": usv, "seq": int(s["seq"][b, usv]), "stamp_s": float(s["stamp"][b, usv])}
            if stream == "nav":
                x, y, hd, spd, vx, vy, en, ok = (float(v) for v in s["data"][b, usv].astype(np.float32))  # f32 on the wire
                out[stream] = Nav(**head, x=x, y=y, heading=hd, speed=spd, vx=vx, vy=vy, energy=en, gps_valid=bool(ok))
            elif stream == "camera":
                out[stream] = Camera(**head, image=s["data"][b, usv])
            elif stream == "sonar":
                out[stream] = Sonar(**head, points=s["data"].of(a))
            else:
                out[stream] = Radar(**head, contacts=s["data"].of(a))
        return out

    def sensor_messages_batch(self, b: int) -> list[dict[str, object | None]]:
        """`sensor_messages(b, i)` for every vessel i of world b."""
        return [self.sensor_messages(b, i) for i in range(self.n_usv)]

    # ------------------------------------------------------------------ truth and state
    def truth(self, b: int) -> Truth:
        """Ground truth of world b now."""
        w = self.w
        usv = np.concatenate(
            [w.pos_BN2[b], w.heading_BN[b, :, None], w.speed_BN[b, :, None], w.vel_BN2[b], w.energy_used_BN[b, :, None]],
            axis=1,
        )
        obs = np.concatenate([w.obs_pos_BM2[b], w.obs_r_BM[b, :, None], w.obs_vel_BM2[b], w.obs_sub_BM[b, :, None]], axis=1)
        return Truth(
            step=self.step_index,
            stamp_s=self.time_s,
            scenario=self.cfg.name,
            seed=self._base_seed,
            usv=usv.astype(np.float32),
            obstacles=obs.astype(np.float32),
            coverage=w.cover_BHW[b].astype(np.uint8),
            collisions=w.collisions_BN[b].astype(np.uint32),
            coverage_rate=float(self.coverage_rate()[b]),
        )

    @property
    def state_dim(self) -> int:
        return self.n_usv * 6 + self.cfg.state_grid**2 + self.cfg.n_obstacles * 4 + 1

    def global_state(self) -> np.ndarray:
        """(B, S) float32 for the mixer: vessels, coarse coverage, obstacles, time (all ~[-1, 1]).

        Layout: per vessel x/w, y/h, cos, sin heading, vx/3, vy/3; coverage block means on a
        state_grid² grid; per obstacle x/w, y/h, radius/10, submerged; episode progress.
        """
        cfg, w = self.cfg, self.w
        B = self.batch
        scale = np.array([cfg.map_w, cfg.map_h])
        ves = np.concatenate(
            [w.pos_BN2 / scale, np.cos(w.heading_BN)[..., None], np.sin(w.heading_BN)[..., None], w.vel_BN2 / cfg.max_speed],
            axis=-1,
        ).reshape(B, -1)
        g = cfg.state_grid
        H, W = cfg.grid_shape
        if H % g == 0 and W % g == 0:  # the usual case: equal blocks, a reshape does it
            cov = w.cover_BHW.reshape(B, g, H // g, g, W // g).mean(axis=(2, 4)).reshape(B, -1)
        else:
            rows = np.minimum(np.arange(H) * g // H, g - 1)
            cols = np.minimum(np.arange(W) * g // W, g - 1)
            block = np.zeros((B, g, g))
            np.add.at(block, (slice(None), rows[:, None], cols[None, :]), w.cover_BHW.astype(np.float64))
            counts = np.zeros((g, g))
            np.add.at(counts, (rows[:, None], cols[None, :]), 1.0)
            cov = (block / counts).reshape(B, -1)
        obs = np.concatenate(
            [w.obs_pos_BM2 / scale, w.obs_r_BM[..., None] / 10.0, w.obs_sub_BM[..., None].astype(float)], axis=-1
        ).reshape(B, -1)
        t = np.full((B, 1), self.step_index / cfg.episode_steps)
        return np.concatenate([ves, cov, obs, t], axis=1).astype(np.float32)

    def episode_metrics(self, b: int) -> dict[str, float]:
        """The five metrics of docs/metrics.md for world b's episode so far."""
        w = self.w
        steps = max(self.step_index, 1)
        new_cells = float(self._count[b] - self._initial_cells[b])
        path = float(w.path_len_BN[b].sum())
        return {
            "coverage_rate": float(self.coverage_rate()[b]),
            "collisions": int(self._collisions[b]),
            "synergy": float(self._coop[b].sum() / (steps * self.n_usv)) if self.step_index else 0.0,
            "path_efficiency": float(metrics.path_efficiency(self.cfg, np.array(new_cells), np.array(path))),
            "energy": float(self._energy[b]),
            "steps": int(self.step_index),
            "path_length_m": path,
            **self._milestone_metrics(b),
        }

    def _milestone_metrics(self, b: int) -> dict[str, float]:
        """`reached_90` (0/1); once reached, the sim seconds to 90 % coverage and κ and path efficiency up to that step."""
        k = int(self._milestone_step[b])
        if k < 0:
            return {"reached_90": 0.0}
        cells, path = np.array(float(self._milestone_cells[b])), np.array(float(self._milestone_path[b]))
        return {
            "reached_90": 1.0,
            "time_to_90_s": k * self.cfg.dt,
            "synergy_to_90": float(self._milestone_coop[b] / (k * self.n_usv)),
            "path_efficiency_to_90": float(metrics.path_efficiency(self.cfg, cells, path)),
        }
