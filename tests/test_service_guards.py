"""Defence in depth inside the services: the clock rule every consumer shares, and perception at
episode boundaries, under forged clocks and stragglers (over a real Zenoh router)."""

from __future__ import annotations

import time

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from protocol import decode, encode
from protocol.clock import ClockGuard, ClockRules, Tick
from protocol.keys import Keys
from protocol.messages import Clock, EntityFrame, StreamFlag
from services.perception.encoders import EncoderConfig, random_bundle
from services.perception.pipeline import PerceptionPipeline
from services.perception.service import PerceptionService, PerceptionServiceConfig
from services.transport import client_settings
from tests.test_perception_service import samples, wait_for

SMALL = EncoderConfig(resnet_width=8, vision_dim=16, sonar_dim=8, state_dim=8, pointnet_widths=(16, 32), state_hidden=16)


# ----------------------------------------------------------------------------- the rule


def _tick(g: ClockGuard, episode: int, step: int, done: bool = False) -> Tick:
    return g.check(episode, step, 2.0 * step, done)


def test_a_legitimate_clock_is_accepted_across_episodes():
    g = ClockGuard()
    assert _tick(g, 0, 0) == Tick.FIRST
    assert [_tick(g, 0, k, done=k == 5) for k in range(1, 6)] == [Tick.NEXT] * 5
    assert _tick(g, 1, 0) == Tick.NEW_EPISODE  # announced by the done tick
    assert _tick(g, 1, 0) == Tick.REPEAT and _tick(g, 1, 1) == Tick.NEXT
    assert (g.episode, g.step) == (1, 1)


def test_forged_ticks_are_refused_and_the_real_clock_goes_on():
    g = ClockGuard(ClockRules(max_episode_steps=400))
    for k in range(11):
        _tick(g, 0, k)
    assert _tick(g, 0, 10**9) == Tick.ABSURD  # past any episode
    assert _tick(g, 0, 300) == Tick.JUMP  # far ahead: not believed on its own
    assert g.check(0, 11, 0.0) == Tick.ABSURD  # stamp 0 is not step 11's time
    assert g.check(0, 11, float("nan")) == Tick.ABSURD
    assert _tick(g, 0, 3) == Tick.BACKWARDS
    assert _tick(g, 1, 0) == Tick.JUMP  # a new episode without the done tick: wait for the next tick
    assert _tick(g, 0, 11) == Tick.NEXT and (g.episode, g.step) == (0, 11)  # nothing forged moved it


def test_a_consumer_fooled_by_two_forged_ticks_comes_back_to_the_real_clock():
    g = ClockGuard()
    for k in range(5):
        _tick(g, 0, k)
    assert _tick(g, 0, 300) == Tick.JUMP and _tick(g, 0, 301) == Tick.NEXT  # a forger who sends a pair is believed...
    assert _tick(g, 0, 5) == Tick.BACKWARDS and _tick(g, 0, 6) == Tick.RESYNC  # ...until the real clock says otherwise twice
    assert (g.episode, g.step) == (0, 6) and _tick(g, 0, 7) == Tick.NEXT


def test_a_consumer_back_from_a_cut_resynchronises_one_tick_later():
    g = ClockGuard()
    for k in range(5):
        _tick(g, 0, k)
    assert _tick(g, 0, 40) == Tick.JUMP and _tick(g, 0, 41) == Tick.NEXT  # missed 35 ticks; the next one confirms
    assert _tick(g, 3, 7) == Tick.JUMP and _tick(g, 3, 8) == Tick.NEW_EPISODE  # missed two episode changes
    late = ClockGuard()
    assert _tick(late, 2, 250) == Tick.FIRST  # a restarted process joins mid-episode


def test_truth_must_fit_the_current_tick():
    g = ClockGuard()
    assert not g.truth_ok(0, 0.0)  # no clock yet
    for k in range(8):
        _tick(g, 0, k)
    assert g.truth_ok(7, 14.0) and g.truth_ok(8, 16.0)  # truth and clock travel on different keys
    assert not g.truth_ok(7, 14.0 + 49.0) and not g.truth_ok(30, 60.0) and not g.truth_ok(0, 0.0)
    _tick(g, 0, 8, done=True)
    assert g.truth_ok(0, 0.0)  # the announced new episode's first snapshot


@given(st.lists(st.tuples(st.integers(1, 40), st.floats(0.0, 0.9)), min_size=1, max_size=6), st.integers(0, 2**16))
def test_a_real_clock_seen_with_losses_is_never_refused_where_it_continues(episode_lengths, seed):
    """A real clock (one step per tick, done on the last, the next episode from step 0) seen with random losses:
    a tick is refused only as a jump, and never when it continues the previous tick seen (within 3 steps)."""
    rng = np.random.default_rng(seed)
    g = ClockGuard()
    prev: tuple[int, int] | None = None
    for episode, (length, loss) in enumerate(episode_lengths):
        for step in range(length + 1):
            if rng.random() < loss:
                continue
            verdict = g.check(episode, step, 2.0 * step, step == length)
            continues = prev is not None and prev[0] == episode and 0 < step - prev[1] <= 3
            assert verdict.accepted or (verdict == Tick.JUMP and not continues), (episode, step, prev, verdict)
            if verdict.accepted:
                assert (g.episode, g.step) == (episode, step)
            prev = (episode, step)


# ----------------------------------------------------------------------------- perception


class _Perception:
    """perception-0 on a real router, with a publisher per sensor stream and the clock, like the sim's."""

    def __init__(self, zenoh_router, zenoh_client, run_name):
        self.keys = Keys(run_name)
        pipe = PerceptionPipeline(0, 2, None, random_bundle(0, SMALL))
        self.svc = PerceptionService(PerceptionServiceConfig(usv=0, run=run_name, episode_steps=400), pipe, client_settings(zenoh_router))
        self.frames: list[EntityFrame] = []
        self._sub = zenoh_client.declare_subscriber(self.keys.entities(0), lambda s: self.frames.append(decode(s.payload.to_bytes(), expect=EntityFrame)))
        self.svc.start()
        self.pubs = {s: zenoh_client.declare_publisher(self.keys.sensor(0, s)) for s in ("nav", "camera", "sonar", "radar")}
        self.clock = zenoh_client.declare_publisher(self.keys.sim_clock())
        time.sleep(0.4)

    def tick(self, episode: int, step: int, done: bool = False, samples_first: bool = True) -> None:
        """One sim tick: that step's samples, then its clock (or the clock first)."""
        if not samples_first:
            self.clock.put(encode(Clock(step=step, stamp_s=2.0 * step, episode=episode, done=done)))
        for stream, msg in samples(0, step, 10.0 * episode).items():
            self.pubs[stream].put(encode(msg))
        if samples_first:
            self.clock.put(encode(Clock(step=step, stamp_s=2.0 * step, episode=episode, done=done)))
        time.sleep(0.08)

    def close(self) -> None:
        self.svc.stop()
        self._sub.undeclare()


def test_a_straggler_of_the_last_step_after_the_new_episodes_clock_does_not_lock_out_the_episode(zenoh_router, zenoh_client, run_name):
    """BUG (1): Zenoh keeps order per publisher, not across the sim's publishers, so the last step's radar
    sample can arrive after the next episode's first clock. It used to be decided as step 12 of the new
    episode, after which every sample (`late`) and every tick up to step 12 was ignored until the next episode."""
    p = _Perception(zenoh_router, zenoh_client, run_name)
    try:
        for k in range(13):
            p.tick(0, k, done=k == 12)
        assert wait_for(lambda: any(f.seq == 12 for f in p.frames))
        p.clock.put(encode(Clock(step=0, stamp_s=0.0, episode=1, done=False)))
        time.sleep(0.1)
        p.pubs["radar"].put(encode(samples(0, 12, 0.0)["radar"]))  # the straggler of episode 0's step 12
        time.sleep(0.1)
        for k in range(1, 6):
            p.tick(1, k)
        assert wait_for(lambda: sum(f.seq in range(1, 6) for f in p.frames[13:]) >= 5)
        new = [f for f in p.frames[13:] if f.seq in range(1, 6)]
        assert [f.seq for f in new] == [1, 2, 3, 4, 5]
        assert all(not f.flags & (StreamFlag.NAV_MISSING | StreamFlag.NAV_STALE) for f in new)  # every step decided on its own samples
        assert p.svc.counters["ahead_of_clock"] == 1 and p.svc.counters["late"] == 0
    finally:
        p.close()


def test_a_new_episodes_first_samples_before_its_clock_are_kept_for_it(zenoh_router, zenoh_client, run_name):
    """The sim publishes a tick's samples before its clock: the new episode's step 0 used to be decided blind."""
    p = _Perception(zenoh_router, zenoh_client, run_name)
    try:
        for k in range(7):
            p.tick(0, k, done=k == 6)
        p.tick(1, 0)  # samples first, then the clock of episode 1
        p.tick(1, 1)
        assert wait_for(lambda: any(f.seq == 1 and f.stamp_s == 2.0 for f in p.frames[7:]))
        first = next(f for f in p.frames[7:] if f.seq == 0)
        assert not first.flags & (StreamFlag.NAV_MISSING | StreamFlag.NAV_STALE | StreamFlag.CAMERA_MISSING)
        assert p.svc.counters["after_decision"] == 0
    finally:
        p.close()


def test_a_restarted_perception_that_saw_only_the_last_steps_samples_follows_the_new_episode(zenoh_router, zenoh_client, run_name):
    """A process started during an episode's last tick decides it from its samples before any clock; the
    next clock is the new episode's first: it must start that episode, not sit above its steps."""
    p = _Perception(zenoh_router, zenoh_client, run_name)
    try:
        for stream, msg in samples(0, 399, 0.0).items():  # no clock reaches us for this tick
            p.pubs[stream].put(encode(msg))
        assert wait_for(lambda: any(f.seq == 399 for f in p.frames))
        for k in range(4):
            p.tick(1, k)
        assert wait_for(lambda: [f.seq for f in p.frames[1:]][:4] == [0, 1, 2, 3])
    finally:
        p.close()


def test_a_forged_clock_does_not_stall_perception(zenoh_router, zenoh_client, run_name):
    p = _Perception(zenoh_router, zenoh_client, run_name)
    try:
        for k in range(4):
            p.tick(0, k)
        for forged in (Clock(step=10**9, stamp_s=2e9, episode=0, done=False), Clock(step=200, stamp_s=400.0, episode=0, done=False),
                       Clock(step=2, stamp_s=0.0, episode=0, done=False)):  # fmt: skip
            p.clock.put(encode(forged))
        time.sleep(0.3)  # well past the grace a forged step would be decided after
        for k in range(4, 7):
            p.tick(0, k)
        p.clock.put(encode(Clock(step=0, stamp_s=0.0, episode=7, done=False)))  # an episode change nobody announced
        for k in range(7, 9):
            p.tick(0, k)
        assert wait_for(lambda: any(f.seq == 8 for f in p.frames))
        assert [f.seq for f in p.frames] == list(range(9))  # every real step decided once, nothing forged
        c = p.svc.counters
        assert c["clock_absurd"] == 2 and c["clock_jump"] == 2 and c["late"] == 0
    finally:
        p.close()


def test_perception_fooled_by_a_forged_pair_of_ticks_recovers_two_ticks_later(zenoh_router, zenoh_client, run_name):
    p = _Perception(zenoh_router, zenoh_client, run_name)
    try:
        for k in range(4):
            p.tick(0, k)
        for step in (300, 301):  # two forged ticks in a row look like a consumer coming back from a cut
            p.clock.put(encode(Clock(step=step, stamp_s=2.0 * step, episode=0, done=False)))
        time.sleep(0.3)
        for k in range(4, 10):
            p.tick(0, k)
        assert wait_for(lambda: any(f.seq == 9 for f in p.frames))
        after = [f for f in p.frames if 4 <= f.seq < 300]
        assert [f.seq for f in after] == [5, 6, 7, 8, 9]  # step 4 lost, step 5 decided on what was left
        assert all(not f.flags & (StreamFlag.NAV_MISSING | StreamFlag.NAV_STALE) for f in after[1:])
        assert p.svc.counters["clock_resync"] == 1
    finally:
        p.close()
