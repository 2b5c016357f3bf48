"""Decider: greedy choice, failsafe rule, shore commands, safety shield, staged swap and rollback."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from protocol.actions import ACTION_NAMES
from protocol.messages import ActionFlag, Command, StreamFlag, TokenType
from services.policy.decide import COUNTERS, BaselinePolicy, Decider, DeciderConfig
from services.policy.model import frames_to_batch
from services.policy.shield import ShieldConfig, shield_choose, shield_margins
from tests.policy_frames import SPEC, make_frame

OBST = int(TokenType.OBSTACLE_SURFACE)
EAST, WEST, NORTH, SOUTH = ACTION_NAMES.index("E"), ACTION_NAMES.index("W"), ACTION_NAMES.index("N"), ACTION_NAMES.index("S")


class FixedQ:
    """A policy whose Q-values are given: lets a test pick the greedy action."""

    def __init__(self, q, name="fixed@1", feature_spec=SPEC):
        self.q = np.asarray(q, np.float32)
        self.name, self.feature_spec, self.feature_width = name, feature_spec, None
        self.calls = 0

    def evaluate(self, frames, batch):
        self.calls += 1
        q = np.tile(self.q, (len(frames), 1))
        return q, q


def prefer(*order):
    q = np.zeros(9, np.float32)
    for rank, a in enumerate(order):
        q[a] = 10.0 - rank
    return q


def test_greedy_action_and_q_values_are_published():
    d = Decider(FixedQ(prefer(NORTH)))
    a = d.decide(make_frame(usv=2, seq=7))
    assert (a.usv, a.seq, a.action, a.flags, a.bundle) == (2, 7, NORTH, 0, "fixed@1")
    assert a.q_values.shape == (9,) and a.q_values[NORTH] == 10.0 and a.latency_ms > 0


def test_shield_vetoes_a_constructed_collision_course_and_takes_the_best_safe_action():
    # obstacle 20 m dead ahead to the east, static: going east hits it within 10 s
    frame = make_frame(contacts=[(20.0, 0.0, 0.0, 0.0, 3.0, OBST)])
    d = Decider(FixedQ(prefer(EAST, ACTION_NAMES.index("NE"), NORTH)))
    a = d.decide(frame)
    assert a.flags & ActionFlag.SHIELD_VETO and d.counters["shield_vetoes"] == 1
    # NE passes the obstacle at 20·sin45° = 14 m centre, 9 m surface: safe
    assert a.action == ACTION_NAMES.index("NE")
    off = Decider(FixedQ(prefer(EAST)), DeciderConfig(shield=ShieldConfig(enabled=False))).decide(frame)
    assert off.action == EAST and not off.flags & ActionFlag.SHIELD_VETO


def test_an_escape_from_inside_the_safety_distance_is_allowed():
    # contact 3 m east (1 m surface gap), static: turning west opens the range, going east closes it
    frame = make_frame(own_v=(0.0, 0.0), contacts=[(6.0, 0.0, 0.0, 0.0, 1.0, OBST)])
    b = frames_to_batch([frame])
    m = shield_margins(b["kinematics"], b["mask"], ShieldConfig())[0]
    assert m[WEST] == float("inf") and m[EAST] < 0


def test_shield_accounts_for_the_time_the_hull_needs_to_turn():
    # sailing east at cruise; obstacle 25 m north-east-ish: NE looks clear at once but not with a 7 s turn
    b = frames_to_batch([make_frame(own_v=(2.5, 0.0), contacts=[(18.0, 6.0, 0.0, 0.0, 3.0, OBST)])])
    slow = shield_margins(b["kinematics"], b["mask"], ShieldConfig(max_accel_m_s2=0.5))[0]
    instant = shield_margins(b["kinematics"], b["mask"], ShieldConfig(max_accel_m_s2=1e6))[0]
    north = ACTION_NAMES.index("N")
    assert instant[north] > slow[north]


def test_shield_margins_match_hand_geometry():
    # contact 30 m north closing south at 1 m/s ground; own radius 2, contact radius 1
    frame = make_frame(contacts=[(0.0, 30.0, 0.0, -1.0, 1.0, OBST)])
    b = frames_to_batch([frame])
    m = shield_margins(b["kinematics"], b["mask"], ShieldConfig(horizon_s=10.0, cruise_speed_m_s=2.5, max_accel_m_s2=0.5))[0]
    assert m[0] == pytest.approx(30 - 10 * 1.0 - 3)  # hold: 20 m centre at the horizon
    # north from standstill at 0.5 m/s²: 0.25 t² for 5 s, then 2.5 m/s; gap 36.25 - 3.5 t → 1.25 m at 10 s
    assert m[NORTH] == pytest.approx(1.25 - 3, abs=1e-3)
    # south: the range shrinks only until the hull outruns the contact (t = 2 s): 30 - 2 + 1 centre
    assert m[SOUTH] == pytest.approx(29 - 3, abs=1e-3)


def test_opening_and_matched_speed_contacts_are_never_vetoed():
    frames = [
        make_frame(own_v=(2.5, 0.0), contacts=[(0.0, 4.0, 2.5, 0.0, 0.5, OBST)]),  # escort alongside (1.5 m gap: not in contact), same velocity
        make_frame(contacts=[(-6.0, 0.0, -2.0, 0.0, 1.0, OBST)]),  # behind, going away
    ]
    d = Decider(FixedQ(prefer(EAST)))
    assert [a.action for a in d.decide_batch(frames)] == [EAST, EAST]
    assert d.counters["shield_vetoes"] == 0


def test_when_nothing_is_safe_the_shield_keeps_the_widest_margin():
    scores = np.array([[0, 5, 4, 3, 2, 1, 0, 0, 0]], np.float32)
    margins = np.array([[1.0, -3.0, 2.0, 0.5, 2.0, 0, 0, 0, 0]], np.float32)
    chosen, vetoed = shield_choose(scores, margins, ShieldConfig(safety_distance_m=4.0))
    assert chosen[0] == 2 and vetoed[0]  # margins 2.0 tie: higher score wins


@pytest.mark.parametrize(
    "flags, spec, reason",
    [
        (StreamFlag.NAV_MISSING, SPEC, "nav_missing"),
        (StreamFlag.CAMERA_MISSING | StreamFlag.SONAR_MISSING | StreamFlag.RADAR_MISSING, SPEC, "sensors_missing"),
        (0, "another-spec", "feature_spec_mismatch"),
    ],
)
def test_failsafe_holds_and_counts(flags, spec, reason):
    policy = FixedQ(prefer(NORTH))
    d = Decider(policy)
    a = d.decide(make_frame(flags=int(flags), spec=spec))
    assert a.action == 0 and a.flags == ActionFlag.FAILSAFE and policy.calls == 0
    assert d.counters["failsafe"] == 1 and d.counters[f"failsafe_{reason}"] == 1
    assert set(d.counters) == set(COUNTERS)  # no counter appears later (status copies them from another thread)


def test_partial_sensor_loss_and_stale_streams_still_decide():
    d = Decider(FixedQ(prefer(NORTH)))
    flags = StreamFlag.CAMERA_MISSING | StreamFlag.SONAR_MISSING | StreamFlag.NAV_STALE | StreamFlag.RADAR_STALE
    assert d.decide(make_frame(flags=int(flags))).action == NORTH and d.counters["failsafe"] == 0


def test_non_finite_features_fail_safe():
    f = make_frame()
    f.features[3] = np.nan
    d = Decider(FixedQ(prefer(NORTH)))
    assert d.decide(f).flags == ActionFlag.FAILSAFE and d.counters["failsafe_non_finite_input"] == 1


def test_shore_hold_resume_and_return_to_start():
    d = Decider(FixedQ(prefer(NORTH)))
    assert d.decide(make_frame(seq=0, xy=(100, 100))).action == NORTH  # first nav fix: start = (100, 100)
    assert d.start_position() == (100.0, 100.0)
    d.command(Command.HOLD)
    a = d.decide(make_frame(seq=1, xy=(100, 110)))
    assert a.action == 0 and a.flags == ActionFlag.HOLD_COMMANDED
    d.command(Command.RESUME)
    assert d.decide(make_frame(seq=2, xy=(100, 120))).action == NORTH
    d.command(Command.RETURN_TO_START)
    a = d.decide(make_frame(seq=3, xy=(150, 150)))  # start lies south-west
    assert a.action == ACTION_NAMES.index("SW") and a.flags == ActionFlag.RETURNING
    a = d.decide(make_frame(seq=4, xy=(100, 160)))
    assert a.action == SOUTH
    a = d.decide(make_frame(seq=5, xy=(102, 101)))  # arrived: hold there
    assert a.action == 0 and a.flags == ActionFlag.RETURNING


def test_return_to_start_goes_around_an_obstacle_on_the_way():
    d = Decider(FixedQ(prefer(NORTH)))
    d.decide(make_frame(seq=0, xy=(0, 0)))
    d.command(Command.RETURN_TO_START)
    a = d.decide(make_frame(seq=1, xy=(100, 0), contacts=[(-15.0, 0.0, 0.0, 0.0, 3.0, OBST)]))
    assert a.action in (ACTION_NAMES.index("NW"), ACTION_NAMES.index("SW"))
    assert a.flags == ActionFlag.RETURNING | ActionFlag.SHIELD_VETO


def test_each_vessel_keeps_its_own_start_and_command():
    d = Decider(FixedQ(prefer(NORTH)))
    d.decide_batch([make_frame(usv=0, xy=(0, 0)), make_frame(usv=1, xy=(50, 50))])
    d.command(Command.RETURN_TO_START, usv=1)
    a0, a1 = d.decide_batch([make_frame(usv=0, seq=1, xy=(0, 40)), make_frame(usv=1, seq=1, xy=(50, 90))])
    assert a0.action == NORTH and a1.action == SOUTH and a1.flags == ActionFlag.RETURNING


def test_staged_swap_takes_effect_on_the_next_decision_and_rolls_back():
    d = Decider(FixedQ(prefer(NORTH), name="a@1"))
    assert d.decide(make_frame(seq=0)).bundle == "a@1"
    d.stage(FixedQ(prefer(EAST), name="b@2"))
    first = d.decide(make_frame(seq=1))
    assert (first.bundle, first.action, first.flags) == ("b@2", EAST, ActionFlag.SWAPPED)
    second = d.decide(make_frame(seq=2))
    assert second.bundle == "b@2" and second.flags == 0
    assert d.rollback() == "a@1"
    back = d.decide(make_frame(seq=3))
    assert (back.bundle, back.flags) == ("a@1", ActionFlag.SWAPPED) and d.counters["swaps"] == 2


def test_rollback_with_nothing_before_is_refused_and_cancels_a_pending_swap():
    d = Decider(FixedQ(prefer(NORTH), name="a@1"))
    with pytest.raises(RuntimeError, match="nothing to roll back"):
        d.rollback()
    d.stage(FixedQ(prefer(EAST), name="b@2"))
    assert d.rollback() == "a@1" and d.pending is None
    assert d.decide(make_frame()).bundle == "a@1"


def test_batch_path_equals_one_frame_at_a_time():
    rng = np.random.default_rng(1)
    frames = []
    for i in range(12):
        contacts = [(*rng.uniform(-25, 25, 2), *rng.uniform(-2, 2, 2), 2.0, OBST) for _ in range(4)]
        flags = int(StreamFlag.NAV_MISSING) if i == 5 else 0
        frames.append(make_frame(usv=i, contacts=contacts, flags=flags))
    q = rng.standard_normal(9)
    batched = Decider(FixedQ(q)).decide_batch(frames)
    single = Decider(FixedQ(q))
    for f, a in zip(frames, batched):
        b = single.decide(f)
        assert (a.action, a.flags) == (b.action, b.flags)


def test_baseline_policy_runs_through_the_same_rules():
    class East:
        def decide(self, frames):
            return np.full(len(frames), EAST)

    d = Decider(BaselinePolicy("east", East()))
    a = d.decide(make_frame(spec="anything"))
    assert a.action == EAST and a.bundle == "baseline:east" and a.q_values.size == 0
    vetoed = d.decide(make_frame(contacts=[(15.0, 0.0, 0.0, 0.0, 3.0, OBST)]))
    assert vetoed.action != EAST and vetoed.flags & ActionFlag.SHIELD_VETO


def test_learned_bundle_drives_the_decider(tmp_path):
    from services.policy.bundle import Registry
    from services.policy.decide import LearnedPolicy
    from services.policy.model import AgentConfig, build_agent
    from tests.policy_frames import DIMS

    torch.manual_seed(0)
    reg = Registry(tmp_path)
    ref = reg.publish(build_agent("ggt", AgentConfig(feature_dims=DIMS, feature_spec=SPEC)), "ggt-qmix-complex")
    d = Decider(LearnedPolicy(reg.load(ref, expect_feature_spec=SPEC)), DeciderConfig(shield=ShieldConfig(enabled=False)))
    a = d.decide(make_frame())
    assert a.bundle == "ggt-qmix-complex@1" and a.action == int(np.argmax(a.q_values))
    assert d.decide(make_frame(width=5)).flags == ActionFlag.FAILSAFE


def test_a_vetoed_baseline_swerves_to_the_nearest_safe_heading():
    class East:
        def decide(self, frames):
            return np.full(len(frames), EAST)

    d = Decider(BaselinePolicy("east", East()))
    a = d.decide(make_frame(contacts=[(20.0, 0.0, 0.0, 0.0, 3.0, OBST)]))
    assert a.action in (ACTION_NAMES.index("NE"), ACTION_NAMES.index("SE")) and a.flags == ActionFlag.SHIELD_VETO


def test_a_policy_that_raises_makes_the_vessel_hold_not_crash():
    class Broken:
        name, feature_spec, feature_width = "broken@1", None, None

        def evaluate(self, frames, batch):
            raise ValueError("shape mismatch")

    d = Decider(Broken())
    a = d.decide(make_frame())
    assert a.action == 0 and a.flags == ActionFlag.FAILSAFE and d.counters["failsafe_policy_error"] == 1
    assert "shape mismatch" in d.last_failsafe
