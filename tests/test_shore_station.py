"""The station's sim clock between ticks, and episode resets."""

from __future__ import annotations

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


def test_sim_time_going_back_starts_a_new_episode_with_a_fresh_picture():
    st = Station(StationConfig(n_usv=2))
    st.on_clock(300.0, 1.0)
    st.picture.grid[:] = True
    st.on_clock(0.0, 2.0)
    assert st.episode == 1 and not st.picture.grid.any()
