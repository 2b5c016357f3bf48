"""The station's sim clock between ticks, and episode resets."""

from __future__ import annotations

import numpy as np

from protocol.clock import Tick
from protocol.messages import Clock, Truth
from services.shore_station.station import SimClock, Station, StationConfig


def test_frame_driven_clock_never_stalls_at_the_cap_while_frames_flow():
    clock = SimClock(max_extrapolation_s=2.0)
    for k in range(10):  # frames stamped k, arriving 0-0.25 s late, no sim ticks at all
        clock.observe(float(k), 100.0 + k + 0.125 * (k % 3), is_clock=False)
        assert clock.now(100.0 + k + 0.5) >= k + 0.25
    assert clock.now(200.0) <= 9 + 0.25 + 2.0 + 1e-9  # but stops 2 s past the last frame when they stop


def test_clock_ticks_set_the_rate_and_time_never_runs_backwards():
    clock = SimClock(max_extrapolation_s=2.0)
    for k in range(20):  # real-time mode: 2 s of sim per 0.4 s of wall (5x)
        clock.observe(2.0 * k, 10.0 + 0.4 * k, is_clock=True)
    assert abs(clock.rate - 5.0) < 0.1
    assert abs(clock.now(10.0 + 0.4 * 19 + 0.2) - (38.0 + 1.0)) < 0.1
    assert clock.now(1e6) == 38.0 + 2.0


def test_a_new_episode_starts_a_fresh_picture():
    st = Station(StationConfig(n_usv=2))
    st.on_clock(Clock(step=150, stamp_s=300.0, episode=0, done=True), 1.0)
    st.picture.grid[:] = True
    assert st.on_clock(Clock(step=0, stamp_s=0.0, episode=1, done=False), 2.0) is Tick.NEW_EPISODE
    assert st.episode == 1 and not st.picture.grid.any()


def test_forged_ticks_and_truth_neither_reset_nor_stall_the_picture():
    st = Station(StationConfig(n_usv=2))
    for k in range(10):
        st.on_clock(Clock(step=k, stamp_s=2.0 * k, episode=0, done=False), 1.0 + k)
    st.picture.grid[:] = True
    # a stamp-0 clock of the same episode, and a clock from the far future
    assert st.on_clock(Clock(step=0, stamp_s=0.0, episode=0, done=False), 11.0) is Tick.BACKWARDS
    assert st.on_clock(Clock(step=10**9, stamp_s=2.0 * 10**9, episode=0, done=False), 11.5) is Tick.ABSURD
    assert st.episode == 0 and st.picture.grid.all() and st.now(11.5) < 25.0
    assert st.on_clock(Clock(step=10, stamp_s=20.0, episode=0, done=False), 12.0).accepted  # the real clock goes on
    truth = Truth(step=900, stamp_s=1800.0, scenario="t", seed=0, usv=np.zeros((2, 7), np.float32), obstacles=np.zeros((0, 6), np.float32),
                  coverage=np.zeros((2, 2), np.uint8), collisions=np.zeros(2, np.uint32), coverage_rate=0.0)  # fmt: skip
    assert not st.on_truth(truth, 12.0) and st.truth is None
    assert st.refused["clock_backwards"] == 1 and st.refused["clock_absurd"] == 1 and st.refused["truth"] == 1


def test_a_late_beacon_of_the_last_episode_does_not_jam_the_new_episodes_link():
    from protocol.beacon import Mode
    from services.policy.onboard import OnboardReporter
    from services.shore_station.fake import entity_frame

    st = Station(StationConfig(n_usv=1))
    st.on_clock(Clock(step=299, stamp_s=598.0, episode=0, done=True), 1.0)
    st.on_clock(Clock(step=0, stamp_s=0.0, episode=1, done=False), 2.0)
    late = OnboardReporter(0).step(entity_frame(0, 598.0, 50, 50), mode=Mode.COVERAGE, coverage=0.1, bundle="b")[0]
    st.on_uplink(0, late.frame, late.stamp_s, 2.0)  # the old episode's last beacon, arriving now
    assert st.refused["frame_from_last_episode"] == 1
    rep = OnboardReporter(0)
    for k in range(1, 10):
        st.on_clock(Clock(step=k, stamp_s=2.0 * k, episode=1, done=False), 2.0 + k)
        for o in rep.step(entity_frame(0, 2.0 * k, 50 + k, 50), mode=Mode.COVERAGE, coverage=0.1, bundle="b"):
            st.on_uplink(0, o.frame, o.stamp_s, 2.0 + k)
        st.tick(2.0 + k)
    assert st.picture.vessel(0, 2.0 + 9).state == "live"
