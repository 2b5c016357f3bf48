"""Onboard reporter -> link emulator -> fleet picture: rates, staleness, recovery, coverage, truth error."""

from __future__ import annotations

import math

import numpy as np

from protocol.beacon import Alarm, Mode, decode_beacon, decode_status
from protocol.faults import parse_faults
from protocol.messages import StreamFlag, Truth
from services.policy.onboard import OnboardReporter
from services.shore_station.fake import entity_frame as make_frame
from services.shore_station.link import LinkBank, LinkParams, link_events
from services.shore_station.picture import FleetPicture, PictureConfig


def test_reporter_sends_1_hz_beacons_and_0_1_hz_status_from_a_2_s_decision_step():
    rep = OnboardReporter(2)
    out = []
    for k in range(50):
        t = 2.0 * k
        out += rep.step(make_frame(2, t, 10 + 2 * t, 50, energy=0.75), mode=Mode.COVERAGE, coverage=0.1, bundle="ggt-v3", vetoes=k % 7 == 0)
    beacons = [o for o in out if o.kind == "beacon"]
    status = [o for o in out if o.kind == "status"]
    assert [o.stamp_s for o in beacons] == [float(s) for s in range(0, 99)]
    assert len(status) == 10
    for o in beacons:
        b = decode_beacon(o.frame)
        assert abs(b.x - (10 + 2 * o.stamp_s)) <= 0.25 + 1e-6  # the odd seconds are dead-reckoned onboard
        assert b.seq == int(o.stamp_s) % 256
    s = decode_status(status[-1].frame)
    assert (s.usv, s.mode, s.bundle, s.time_s) == (2, Mode.COVERAGE, "ggt-v3", 90)
    assert s.vetoes_total == 7 and abs(s.energy_frac - 0.75) < 1e-3


def test_status_energy_is_the_sim_nav_fraction_and_low_energy_only_when_it_is_low():
    from services.perception.encoders import EncoderConfig, random_bundle
    from services.perception.pipeline import PerceptionPipeline
    from services.sim.config import make_config
    from services.sim.core import BatchedSim

    cfg = make_config("simple", n_usv=2, n_obstacles=0)
    sim = BatchedSim(cfg, batch=1, seed=0, sensors=True)
    for _ in range(60):  # full speed east for 2 minutes: some battery used, far from empty
        sim.step(np.ones((1, cfg.n_usv), np.int64))
    msgs = sim.sensor_messages(0, 0)
    nav = msgs["nav"]
    assert 0.5 < nav.energy < 0.99  # the sim sends the remaining fraction, not energy units
    small = EncoderConfig(resnet_width=8, vision_dim=16, sonar_dim=8, state_dim=8, pointnet_widths=(16, 32), state_hidden=16)
    frame = PerceptionPipeline(0, cfg.n_usv, cfg, random_bundle(0, small)).step(sim.time_s, msgs, seq=sim.step_index)
    out = OnboardReporter(0).step(frame, mode=Mode.COVERAGE, coverage=None, bundle="b")
    status = decode_status(next(o.frame for o in out if o.kind == "status"))
    assert abs(status.energy_frac - nav.energy) < 0.01
    assert not status.alarms & Alarm.LOW_ENERGY
    low = OnboardReporter(0).step(make_frame(0, 0.0, 10, 10, energy=0.1), mode=Mode.COVERAGE, coverage=None, bundle="b")
    assert decode_status(next(o.frame for o in low if o.kind == "status")).alarms & Alarm.LOW_ENERGY


def test_reporter_flags_missing_nav_and_never_exceeds_the_catch_up_after_a_gap():
    rep = OnboardReporter(0)
    rep.step(make_frame(0, 0.0, 10, 10), mode=Mode.COVERAGE, coverage=None, bundle="b")
    out = rep.step(make_frame(0, 60.0, 10, 10, flags=StreamFlag.NAV_MISSING), mode=Mode.FAILSAFE, coverage=None, bundle="b")
    beacons = [decode_beacon(o.frame) for o in out if o.kind == "beacon"]
    assert [b.seq for b in beacons] == [58, 59, 60]
    assert all("NAV_OK" not in b.flags.name for b in beacons[-1:])


def _drive(bank: LinkBank, picture: FleetPicture, n_usv: int, t_end: float, probe=None):
    reporters = [OnboardReporter(i) for i in range(n_usv)]
    for k in range(int(t_end / 2) + 1):
        t = 2.0 * k
        for i, rep in enumerate(reporters):
            x = 20 + 1.0 * t + 30 * i
            for o in rep.step(make_frame(i, t, x % 280, 40 + 30 * i, vx=1.0), mode=Mode.COVERAGE, coverage=0.2, bundle="ggt-v3"):
                bank.link(i).up.send(o.stamp_s, o.frame)
        for sub in np.arange(t, t + 2.0, 0.25):
            for i in range(n_usv):
                for d in bank.link(i).up.poll(sub):
                    picture.on_frame(i, d.arrive_s, d.frame)
            if probe:
                probe(sub)


def test_link_cut_for_30_s_turns_a_vessel_stale_then_lost_then_live_again():
    bank = LinkBank(n_usv=2, params=LinkParams(), seed=0)
    for ev in link_events(parse_faults({"faults": [{"at_s": 40, "kind": "link_cut", "usv": 1, "duration_s": 30}]})):
        bank.apply(ev)
    picture = FleetPicture(PictureConfig(), n_usv=2)
    states = {}
    _drive(bank, picture, 2, 100, probe=lambda t: states.setdefault(round(t, 2), (picture.vessel(0, t).state, picture.vessel(1, t).state)))
    assert states[39.0] == ("live", "live")
    assert states[44.0] == ("live", "stale")  # 3+ beacons missed
    assert states[65.0] == ("live", "lost")  # 20+ missed
    assert states[72.0] == ("live", "live")  # first beacon after the restore is back
    v = picture.vessel(1, 100.0)
    assert v.counters.lost == 30  # exactly the 30 beacons of the outage, counted from sequence gaps
    # the outage is on record once it ended, whoever looked at the picture meanwhile: from turning stale to the first beacon back
    (out,) = picture.outages
    assert out["usv"] == 1 and out["worst"] == "lost" and out["missed"] >= 30
    assert 42.0 <= out["from_s"] <= 44.0 and 70.0 <= out["to_s"] <= 72.0
    assert v.counters.corrupt == 0
    assert picture.vessel(0, 100.0).counters.lost == 0


def test_uncertainty_circle_grows_while_stale_and_contains_the_truth():
    bank = LinkBank(n_usv=1, params=LinkParams(), seed=1)
    bank.apply(link_events(parse_faults({"faults": [{"at_s": 20, "kind": "link_cut", "usv": 0, "duration_s": 30}]}))[0])
    picture = FleetPicture(PictureConfig(), n_usv=1)
    radii = []

    def probe(t):
        if 21 <= t <= 49:
            v = picture.vessel(0, t)
            radii.append(v.radius_m)
            true_x = 20 + 1.0 * t
            assert math.hypot(v.x - true_x, v.y - 40) <= v.radius_m

    _drive(bank, picture, 1, 60, probe)
    assert all(b >= a for a, b in zip(radii, radii[1:])) and radii[-1] > radii[0] + 20


def test_picture_counts_corrupt_duplicate_and_reordered_frames():
    params = LinkParams(corrupt=0.05, duplicate=0.05, reorder=0.05)
    bank = LinkBank(n_usv=1, params=params, seed=2)
    picture = FleetPicture(PictureConfig(), n_usv=1)
    _drive(bank, picture, 1, 400)
    c = picture.vessel(0, 402.0).counters
    s = bank.link(0).up.stats
    assert c.corrupt == s.corrupted  # the CRCs catch every flipped frame
    assert c.duplicates >= s.duplicated - s.corrupted  # a corrupted duplicate counts as corrupt
    assert c.reordered > 0
    assert c.received + c.lost == 401  # every second of the run is accounted for


def test_bytes_per_second_stay_far_under_the_cap():
    bank = LinkBank(n_usv=1, seed=3)
    picture = FleetPicture(PictureConfig(), n_usv=1)
    _drive(bank, picture, 1, 100)
    v = picture.vessel(0, 100.0)
    assert 200 < v.rx_bps < 0.2 * v.cap_bps  # (10+28) B at 1 Hz + (42+28) B at 0.1 Hz = 360 bit/s


def test_shore_coverage_tracks_truth_and_reports_its_error():
    cfg = PictureConfig(harbour_w_m=100, harbour_h_m=100)
    picture = FleetPicture(cfg, n_usv=1)
    rep = OnboardReporter(0)
    truth_grid = np.zeros((20, 20), np.uint8)
    for k in range(40):
        t = 2.0 * k
        x = 5 + 2.0 * t
        for o in rep.step(make_frame(0, t, x, 51, vx=2.0), mode=Mode.COVERAGE, coverage=None, bundle="b"):
            picture.on_frame(0, o.stamp_s + 0.1, o.frame)
    cols = ((np.arange(20) + 0.5) * 5)
    rows = cols
    for xs in np.arange(5, 5 + 2.0 * 78 + 1, 0.5):
        if xs > 100:
            break
        d2 = (cols[None, :] - xs) ** 2 + (rows[:, None] - 51) ** 2
        truth_grid[d2 <= 7.5**2] = 1
    picture.on_truth(Truth(step=39, stamp_s=78.0, scenario="t", seed=0, usv=np.array([[161.0, 51, 0, 2, 2, 0, 0]], np.float32),
                           obstacles=np.zeros((0, 6), np.float32), coverage=truth_grid, collisions=np.zeros(1, np.uint32),
                           coverage_rate=float(truth_grid.mean())))  # fmt: skip
    cov = picture.coverage()
    assert cov.rate > 0.1
    assert abs(cov.rate_error) < 0.01 and cov.iou > 0.95
    v = picture.vessel(0, 78.1)
    assert v.truth_error_m is not None and v.truth_error_m < 1.0 and v.truth_inside
