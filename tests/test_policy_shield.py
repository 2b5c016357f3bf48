"""The safety shield knows the quays, leaves a contact along its normal, and says why it vetoed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.actions import ACTION_NAMES, HOLD, N_ACTIONS
from protocol.messages import ActionFlag, TokenType
from services.policy.decide import Decider, DeciderConfig
from services.policy.model import frames_to_batch
from services.policy.shield import ShieldConfig, shield_margins
from services.sim.config import make_config
from tests.policy_frames import SPEC, make_frame

OBST = int(TokenType.OBSTACLE_SURFACE)
EAST, WEST, NORTH, SOUTH = (ACTION_NAMES.index(n) for n in ("E", "W", "N", "S"))
HARBOUR = ShieldConfig.from_scenario(make_config("simple"))  # 200 m × 200 m


class Prefer:
    """Q-values that rank the given actions first, in order."""

    def __init__(self, *order: int) -> None:
        self.q = np.full(N_ACTIONS, -1.0, np.float32)
        for k, a in enumerate(order):
            self.q[a] = 10.0 - k
        self.name, self.feature_spec, self.feature_width = "prefer@1", SPEC, None

    def evaluate(self, frames, batch):
        q = np.tile(self.q, (len(frames), 1))
        return q, q


def decide(frame, *order, shield=HARBOUR):
    d = Decider(Prefer(*order), DeciderConfig(shield=shield))
    return d.decide(frame), d


def test_the_shield_takes_its_speeds_and_chart_from_the_scenario():
    cfg = make_config("complex")
    s = ShieldConfig.from_scenario(cfg)
    assert (s.harbour_w_m, s.harbour_h_m, s.cruise_speed_m_s, s.max_accel_m_s2) == (300.0, 300.0, cfg.cruise_speed, cfg.max_accel)


def test_a_quay_ahead_vetoes_the_heading_into_it_and_says_so():
    a, d = decide(make_frame(xy=(195.0, 100.0)), EAST, NORTH)  # 5 m from the east quay, hull 2 m
    assert a.action == NORTH
    assert a.flags & ActionFlag.SHIELD_VETO and a.flags & ActionFlag.SHIELD_QUAY
    assert a.vetoed >> EAST & 1 and not a.vetoed >> NORTH & 1
    assert d.counters["shield_quay"] == 1 and d.counters["shield_vetoes"] == 1


def test_leaving_a_quay_is_never_vetoed_and_open_water_knows_no_quay():
    a, _ = decide(make_frame(xy=(195.0, 100.0)), WEST)
    assert a.action == WEST and a.flags == 0
    assert a.vetoed == sum(1 << k for k in (EAST, ACTION_NAMES.index("NE"), ACTION_NAMES.index("SE")))  # only the headings at the quay
    a, _ = decide(make_frame(xy=(100.0, 100.0)), EAST)
    assert a.action == EAST and a.vetoed == 0
    uncharted = ShieldConfig()  # no harbour size: no quays
    a, _ = decide(make_frame(xy=(199.0, 100.0)), EAST, shield=uncharted)
    assert a.action == EAST


def test_in_contact_the_vessel_leaves_along_the_outward_normal_instead_of_sliding():
    # an obstacle's surface 0.5 m east of the hull: the sim counts this as a contact
    frame = make_frame(contacts=[(6.5, 0.0, 0.0, 0.0, 4.0, OBST)])
    a, d = decide(frame, NORTH)  # greedy slides north along its face
    assert a.action == WEST
    assert a.flags & ActionFlag.SHIELD_ESCAPE and a.flags & ActionFlag.SHIELD_VETO
    assert d.counters["shield_escapes"] == 1


def test_the_escape_never_runs_into_a_quay():
    # in contact with an obstacle to the east, pinned 1.5 m from the west quay: no escape west; slide rather than hit the quay
    a, _ = decide(make_frame(xy=(3.5, 100.0), contacts=[(6.5, 0.0, 0.0, 0.0, 4.0, OBST)]), NORTH)
    assert not a.flags & ActionFlag.SHIELD_ESCAPE and a.action == NORTH
    # 8 m from it, the escape west is taken: it clears the quay within the step
    a, _ = decide(make_frame(xy=(10.0, 100.0), contacts=[(6.5, 0.0, 0.0, 0.0, 4.0, OBST)]), NORTH)
    assert a.flags & ActionFlag.SHIELD_ESCAPE and a.action == WEST


def test_an_uncertain_track_is_given_a_wider_berth():
    near_miss = [(12.0, 7.2, 0.0, 0.0, 1.0, OBST)]  # passes 7.2 - 1 - 2 = 4.2 m clear when heading east
    sure = frames_to_batch([make_frame(contacts=near_miss)])
    m_sure = shield_margins(sure["kinematics"], sure["mask"], HARBOUR)[0, EAST]
    unsure_kin = sure["kinematics"].clone()
    unsure_kin[0, 1, 6] = 0.2  # confidence of the contact's track
    m_unsure = shield_margins(unsure_kin, sure["mask"], HARBOUR)[0, EAST]
    assert m_sure == pytest.approx(4.2, abs=0.05) and m_sure >= HARBOUR.safety_distance_m
    assert m_unsure == pytest.approx(4.2 - 0.8 * HARBOUR.uncertainty_m, abs=0.05) and m_unsure < HARBOUR.safety_distance_m


def test_when_nothing_is_safe_the_vessel_takes_the_most_slack_and_says_so():
    # closing contacts on every side: every action, hold included, closes on one of them
    ring = [(14.0 * math.cos(k * math.pi / 4), 14.0 * math.sin(k * math.pi / 4), -1.5 * math.cos(k * math.pi / 4), -1.5 * math.sin(k * math.pi / 4), 2.0, OBST) for k in range(8)]
    a, d = decide(make_frame(contacts=ring), EAST)
    assert a.flags & ActionFlag.SHIELD_NO_SAFE
    assert a.vetoed == (1 << N_ACTIONS) - 1
    assert d.counters["shield_no_safe_action"] == 1


def test_a_shield_config_that_makes_every_move_unsafe_holds_and_says_so():
    paranoid = ShieldConfig.from_scenario(make_config("simple"), quay_clearance_m=1e6)
    a, d = decide(make_frame(xy=(100.0, 100.0)), EAST, NORTH, shield=paranoid)
    assert a.action == HOLD
    assert a.flags & ActionFlag.SHIELD_VETO and a.flags & ActionFlag.SHIELD_QUAY
    assert a.vetoed == sum(1 << k for k in range(1, N_ACTIONS))  # every move, not hold
    assert d.counters["decisions"] == 1


@pytest.mark.parametrize("field,value", [("safety_distance_m", float("nan")), ("horizon_s", -1.0), ("sample_s", 0.0), ("quay_clearance_m", float("inf"))])
def test_a_nonsense_shield_config_is_refused_with_the_field_named(field, value):
    with pytest.raises(ValueError, match="shield config"):
        ShieldConfig(**{field: value})
