"""The shield's two-step plans: an action is safe only if, after one step of it, the vessel can still stay clear."""

from __future__ import annotations

import numpy as np

from protocol.actions import ACTION_NAMES, HOLD, N_ACTIONS
from protocol.messages import ActionFlag, TokenType
from services.policy.decide import Decider, DeciderConfig
from services.policy.onnx_runtime import frames_to_arrays
from services.policy.shield import ShieldConfig, plan_slack, quay_margins, shield_margins
from services.sim.config import make_config
from tests.policy_frames import make_frame

OBST = int(TokenType.OBSTACLE_SURFACE)
W, NW, SW = (ACTION_NAMES.index(n) for n in ("W", "NW", "SW"))
HARBOUR = ShieldConfig.from_scenario(make_config("simple"))  # 200 m × 200 m, quays at x = 0 ...
CONSTANT_ONLY = ShieldConfig.from_scenario(make_config("simple"), lookahead_s=0.0)  # the one-action check alone


def closing_corner(x: float):
    """A vessel `x` m from the west quay; two floating obstacles ahead drift towards the quay and towards each other."""
    return make_frame(contacts=[(8, 12, -0.6, -0.3, 5.0, OBST), (8, -12, -0.6, 0.3, 5.0, OBST)], xy=(x, 100.0))


class Prefer:
    def __init__(self, *order: int) -> None:
        self.q = np.full(N_ACTIONS, -1.0, np.float32)
        for k, a in enumerate(order):
            self.q[a] = 10.0 - k
        self.name, self.feature_spec, self.feature_width = "prefer@1", "spec-test", None

    def evaluate(self, frames, batch):
        q = np.tile(self.q, (len(frames), 1))
        return q, q


def test_a_heading_clear_for_ten_seconds_that_runs_into_a_closing_corner_is_vetoed():
    frame = closing_corner(25.0)
    b = frames_to_arrays([frame])
    # judged alone over ten seconds, heading west is clear of both obstacles and of the quay ...
    assert shield_margins(b["kinematics"], b["mask"], HARBOUR)[0, W] >= HARBOUR.safety_distance_m
    assert quay_margins(b["kinematics"], np.array([frame.nav[:2]], float), HARBOUR)[0, W] >= HARBOUR.quay_clearance_m
    assert Decider(Prefer(W), DeciderConfig(shield=CONSTANT_ONLY)).decide(frame).action == W
    # ... but after one step of it no follow-up keeps clear: the plan check vetoes it, a diagonal stays open
    slack, _ = plan_slack(b["kinematics"], b["mask"], np.array([frame.nav[:2]], float), HARBOUR)
    assert slack[0, W] < 0 <= slack[0, NW]
    act = Decider(Prefer(W), DeciderConfig(shield=HARBOUR)).decide(frame)
    assert act.action in (NW, SW) and act.flags & ActionFlag.SHIELD_VETO and act.vetoed & (1 << W)


def test_when_no_plan_is_safe_the_vessel_takes_the_one_that_stays_clear_of_touching_longest():
    frame = make_frame(contacts=[(9, 9, -0.7, -0.7, 5.0, OBST)], xy=(4.5, 4.5))  # the harbour's corner, debris drifting in
    b = frames_to_arrays([frame])
    slack, ttc = plan_slack(b["kinematics"], b["mask"], np.array([frame.nav[:2]], float), HARBOUR)
    assert (slack < 0).all()
    assert ttc[0, HOLD] < ttc.max()  # holding is hit first
    act = Decider(Prefer(HOLD), DeciderConfig(shield=HARBOUR)).decide(frame)
    assert act.flags & ActionFlag.SHIELD_NO_SAFE and act.action != HOLD
    assert ttc[0, act.action] == ttc.max()
    assert act.vetoed == (1 << N_ACTIONS) - 1


def test_plans_in_open_water_with_nothing_near_are_all_safe():
    frame = make_frame(xy=(100.0, 100.0))
    b = frames_to_arrays([frame])
    slack, ttc = plan_slack(b["kinematics"], b["mask"], np.array([frame.nav[:2]], float), HARBOUR)
    assert (slack >= 0).all() and (ttc == HARBOUR.lookahead_s).all()
