"""Entity frames built from the sim's ground truth, in exactly the layout perception publishes.

The privileged view: every obstacle and teammate within the entity range, at its true place,
size and velocity, nav without noise, a coverage belief marked from true positions. It
measures what perception costs (`./fleet eval --perception truth`: the same planner and
shield on perfect input) and is the base a perception-error model perturbs. The Self
feature is zeros under the feature spec `truth`: planners and the shield never read it.
"""

from __future__ import annotations

import numpy as np

from protocol.coverage import home_regions
from protocol.messages import EntityFrame, TokenType
from services.perception.entities import CoverageBelief, RegionSums, build_entities

TRUTH_FEATURE_SPEC = "truth"
"""Feature-spec id of truth frames: a learned policy refuses them (failsafe), planners don't care."""


class TruthPerception:
    """`BatchedPerception`'s seam (`reset`, `step`) for one world, fed by `BatchedSim` truth."""

    def __init__(self, scenario_cfg, feature_width: int = 0, crop_cells: int = 16) -> None:
        self.cfg = scenario_cfg
        self.n_usv = int(scenario_cfg.n_usv)
        self.feature_width = int(feature_width)
        self.beliefs = [
            CoverageBelief(scenario_cfg.map_w, scenario_cfg.map_h, scenario_cfg.cell_m, scenario_cfg.swath_radius, crop_cells)
            for _ in range(self.n_usv)
        ]
        self.regions = home_regions(self.n_usv, scenario_cfg.map_w, scenario_cfg.map_h, scenario_cfg.cell_m)
        self._region_sums = [RegionSums(r[None]) for r in self.regions]
        self.seq = 0

    def reset(self) -> None:
        for b in self.beliefs:
            b.reset()
        self.seq = 0

    def step_truth(self, sim, b: int = 0) -> list[EntityFrame]:
        """One frame per vessel of world `b` of `sim`, from its truth now."""
        truth = sim.truth(b)
        usv = np.asarray(truth.usv, np.float64)  # x, y, heading, speed, vx, vy, energy_used
        obs = np.asarray(truth.obstacles, np.float64)  # x, y, r, vx, vy, submerged
        energy = np.clip(1.0 - usv[:, 6] / self.cfg.energy_capacity, 0.0, 1.0)
        frames = []
        for i in range(self.n_usv):
            own = usv[i, :2]
            mates = np.delete(np.arange(self.n_usv), i)
            rel = np.concatenate([usv[mates, :2] - own, obs[:, :2] - own])
            relv = np.concatenate([usv[mates, 4:6], obs[:, 3:5]]) - usv[i, 4:6]
            radius = np.concatenate([np.full(len(mates), self.cfg.usv_radius), obs[:, 2]])
            types = np.concatenate(
                [
                    np.full(len(mates), int(TokenType.TEAMMATE)),
                    np.where(obs[:, 5] > 0.5, int(TokenType.OBSTACLE_SUBMERGED), int(TokenType.OBSTACLE_SURFACE)),
                ]
            ).astype(np.uint8)
            kin, mask, tok_types = build_entities(rel, relv, radius, types, np.ones(len(rel), np.float32), usv[i, 4:6], self.cfg.usv_radius)
            seen_mates = rel[: len(mates)][np.linalg.norm(rel[: len(mates)], axis=1) <= self.cfg.radar_range] + own
            self.beliefs[i].mark(np.vstack([own[None], seen_mates]))
            nav = np.array([*usv[i, :2], usv[i, 2], np.hypot(*usv[i, 4:6]), *usv[i, 4:6], energy[i]], np.float32)
            frames.append(
                EntityFrame(
                    usv=i,
                    seq=self.seq,
                    stamp_s=float(truth.stamp_s),
                    feature_spec=TRUTH_FEATURE_SPEC,
                    flags=0,
                    features=np.zeros(self.feature_width, np.float32),
                    kinematics=kin,
                    mask=mask,
                    types=tok_types,
                    nav=nav,
                    coverage_crop=self.beliefs[i].crop_at(float(own[0]), float(own[1])),
                    stream_stamps_s=np.full(4, float(truth.stamp_s)),
                    coverage_global=self.beliefs[i].global_at(float(own[0]), float(own[1]), region_HW=self._region_sums[i]),
                )
            )
        self.seq += 1
        return frames
