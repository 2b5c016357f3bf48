"""Sync buffer edge cases: drop, late, duplicate, out of order, carry-over, flags."""

import math

import numpy as np

from protocol.messages import Nav, Radar, StreamFlag
from services.perception.config import SyncConfig
from services.perception.sync import SyncBuffer


def nav(seq: int, t: float) -> Nav:
    return Nav(usv=0, seq=seq, stamp_s=t, x=float(seq), y=0.0, heading=0.0, speed=0.0, vx=0.0, vy=0.0, energy=1.0, gps_valid=True)


def radar(seq: int, t: float) -> Radar:
    return Radar(usv=0, seq=seq, stamp_s=t, contacts=np.zeros((0, 3), np.float32))


def test_nearest_sample_within_window_is_chosen():
    sb = SyncBuffer(SyncConfig(period_s=2.0))
    for seq, t in ((1, 3.4), (2, 4.1), (3, 4.6)):
        sb.push("nav", nav(seq, t))
    sel = sb.select(4.0)
    assert sel.messages["nav"].seq == 2 and sel.fresh["nav"]
    assert sel.stamps_s[0] == 4.1


def test_sample_outside_window_is_not_used():
    sb = SyncBuffer(SyncConfig(period_s=2.0))
    sb.push("nav", nav(1, 4.6))  # 0.6 s off, window is ±0.5 s
    sel = sb.select(4.0)
    assert sel.messages["nav"] is None
    assert sel.flags & StreamFlag.NAV_MISSING


def test_dropped_sample_is_carried_over_one_cycle_then_missing():
    sb = SyncBuffer(SyncConfig(period_s=2.0, carry_cycles=1))
    sb.push("nav", nav(1, 0.0))
    assert sb.select(0.0).flags & (StreamFlag.NAV_MISSING | StreamFlag.NAV_STALE) == 0
    sel = sb.select(2.0)
    assert sel.messages["nav"].seq == 1 and not sel.fresh["nav"]
    assert sel.flags & StreamFlag.NAV_STALE and not sel.flags & StreamFlag.NAV_MISSING
    sel = sb.select(4.0)
    assert sel.messages["nav"] is None and sel.flags & StreamFlag.NAV_MISSING
    assert math.isnan(sel.stamps_s[0])


def test_duplicates_are_dropped_and_counted():
    sb = SyncBuffer()
    assert sb.push("nav", nav(1, 0.0))
    assert not sb.push("nav", nav(1, 0.0))
    assert not sb.push("nav", nav(7, 0.0))  # same stamp, other seq: still the same sample
    sb.select(0.0)
    assert not sb.push("nav", nav(1, 0.0))  # already used
    assert sb.counts["duplicate"] == 3


def test_out_of_order_samples_are_sorted_and_counted():
    sb = SyncBuffer(SyncConfig(period_s=2.0))
    sb.push("nav", nav(2, 2.1))
    sb.push("nav", nav(1, 0.05))
    assert sb.counts["out_of_order"] == 1
    assert sb.select(0.0).messages["nav"].seq == 1
    assert sb.select(2.0).messages["nav"].seq == 2


def test_late_samples_are_dropped_and_counted():
    sb = SyncBuffer(SyncConfig(period_s=2.0))
    sb.select(4.0)
    assert not sb.push("nav", nav(1, 2.0))
    assert sb.counts["late"] == 1


def test_non_finite_stamp_and_unknown_stream_are_refused():
    sb = SyncBuffer()
    assert not sb.push("nav", nav(1, float("nan")))
    assert not sb.push("lidar", nav(2, 0.0))
    assert sb.counts["bad_stamp"] == 1 and sb.counts["unknown_stream"] == 1


def test_every_stream_gets_its_own_flags():
    sb = SyncBuffer(SyncConfig(period_s=2.0))
    sb.push("radar", radar(1, 0.0))
    f = sb.select(0.0).flags
    assert f & StreamFlag.RADAR_MISSING == 0
    assert f & StreamFlag.NAV_MISSING and f & StreamFlag.CAMERA_MISSING and f & StreamFlag.SONAR_MISSING


def test_old_samples_leave_the_buffer():
    sb = SyncBuffer(SyncConfig(period_s=2.0, buffer_periods=2.0))
    sb.push("nav", nav(1, 10.0))
    sb.select(0.0)
    assert len(sb.streams["nav"].samples) == 1  # a future sample waits
    sb.select(20.0)
    assert len(sb.streams["nav"].samples) == 0
