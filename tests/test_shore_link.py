"""Link emulator statistics against theory, the bandwidth cap, faults and seeded replay."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from protocol.faults import FaultFileError, load_faults, parse_faults
from services.shore_station.link import FaultEvent, Link, LinkBank, LinkParams, link_events

ROOT = Path(__file__).resolve().parents[1]
FAST = dict(bandwidth_bps=1e6, overhead_bytes=0, queue_bytes=10_000, latency_s=0.0, jitter_s=0.0)


def _run(link: Link, n: int, period_s: float = 1.0, size: int = 10) -> list:
    out = []
    for k in range(n):
        link.send(k * period_s, k.to_bytes(4, "big") + bytes(size - 4))
        out += link.poll(k * period_s)
    return out + link.poll(n * period_s + 100)


def test_independent_loss_rate_matches_setting():
    link = Link(LinkParams(**FAST, loss=0.2), seed=1)
    got = _run(link, 20000)
    rate = 1 - len(got) / 20000
    assert abs(rate - 0.2) < 0.015  # ~5 sigma of a binomial(20000, 0.2) proportion
    assert link.stats.lost_random == 20000 - len(got)


def test_gilbert_elliott_loss_and_burst_length_match_theory():
    p_gb, p_bg = 0.05, 0.25
    link = Link(LinkParams(**FAST, ge_p_good_bad=p_gb, ge_p_bad_good=p_bg, ge_loss_bad=1.0), seed=2)
    n = 40000
    got = {int.from_bytes(d.frame[:4], "big") for d in _run(link, n)}
    lost = np.array([k not in got for k in range(n)])
    assert abs(lost.mean() - p_gb / (p_gb + p_bg)) < 0.02  # stationary share of the bad state: 1/6
    edges = np.flatnonzero(np.diff(np.r_[0, lost.astype(int), 0]))
    bursts = edges[1::2] - edges[::2]
    assert abs(bursts.mean() - 1 / p_bg) < 0.3  # geometric sojourn: mean 4 frames
    assert bursts.max() > 10  # bursty, unlike independent loss at the same rate


def test_bandwidth_cap_is_respected_over_any_window():
    params = LinkParams(bandwidth_bps=5000, overhead_bytes=28, queue_bytes=1250, latency_s=0.0, jitter_s=0.0)
    link = Link(params, seed=3)
    deliveries = []
    for k in range(2000):  # offer 100 B every 0.1 s = 8 kbit/s payload, 10.2 kbit/s on air
        link.send(k * 0.1, bytes(100))
        deliveries += link.poll(k * 0.1)
    deliveries += link.poll(1e6)
    t = np.array([d.arrive_s for d in deliveries])
    for w0 in np.arange(0, 190, 7.3):
        in_window = ((t >= w0) & (t < w0 + 10)).sum()
        assert in_window * 128 * 8 <= 5000 * 10 + 128 * 8  # at most one frame beyond the cap
    assert link.stats.dropped_queue > 0
    # queue bounded: the delay never exceeds queue + one frame at the cap
    delays = np.array([d.arrive_s - d.sent_s for d in deliveries])
    assert delays.max() <= (1250 + 2 * 128) * 8 / 5000 + 1e-9


def test_queue_drops_the_oldest_frame_when_full():
    link = Link(LinkParams(bandwidth_bps=80, overhead_bytes=0, queue_bytes=30, latency_s=0, jitter_s=0), seed=0)
    for k in range(6):
        link.send(0.0, bytes([k]) * 10)  # 1 s on air each; queue holds 3 behind the one on air
    got = [d.frame[0] for d in link.poll(100)]
    assert got == [0, 3, 4, 5]
    assert link.stats.dropped_queue == 2


def test_seeded_replay_is_identical_and_seeds_differ():
    params = LinkParams(loss=0.1, ge_p_good_bad=0.02, corrupt=0.05, duplicate=0.05, reorder=0.05, jitter_s=0.2)

    def trace(seed):
        bank = LinkBank(n_usv=2, params=params, seed=seed)
        scenario = {"faults": [
            {"at_s": 50, "kind": "link_cut", "usv": 1, "duration_s": 30},
            *({"at_s": 100, "kind": "link_degrade", "usv": u, "duration_s": 200, "loss": 0.3} for u in (0, 1)),
        ]}  # fmt: skip
        for ev in link_events(parse_faults(scenario)):
            bank.apply(ev)
        out = []
        for k in range(300):
            for u in (0, 1):
                bank.link(u).up.send(float(k), bytes([u, k % 256]) * 5)
                out += [(u, d.arrive_s, d.frame) for d in bank.link(u).up.poll(float(k))]
        return out

    a, b, c = trace(7), trace(7), trace(8)
    assert a == b
    assert a != c


def test_duplicates_and_reordering_happen_at_their_rates():
    link = Link(LinkParams(**FAST, duplicate=0.1, reorder=0.1, reorder_delay_s=1.5), seed=4)
    got = [int.from_bytes(d.frame[:4], "big") for d in _run(link, 5000)]
    dup_rate = (len(got) - len(set(got))) / 5000
    assert abs(dup_rate - 0.1) < 0.02
    out_of_order = sum(1 for a, b in zip(got, got[1:]) if b < a)
    assert out_of_order > 300


def test_cut_for_30_s_loses_exactly_that_window_then_restores():
    link = Link(LinkParams(**FAST), seed=5)
    link.cut(100.0, 30.0)
    got = {int.from_bytes(d.frame[:4], "big") for d in _run(link, 200)}
    assert set(range(200)) - got == set(range(100, 130))
    assert link.stats.lost_outage == 30


def test_scheduled_change_and_restore_apply_at_their_sim_time():
    link = Link(LinkParams(**FAST), seed=6)
    link.schedule(10.0, loss=1.0)
    link.schedule(20.0, restore=True)
    got = {int.from_bytes(d.frame[:4], "big") for d in _run(link, 30)}
    assert set(range(30)) - got == set(range(10, 20))


def test_bad_fault_files_say_what_is_wrong():
    def degrade(**link):
        return link_events(parse_faults({"faults": [{"at_s": 1, "kind": "link_degrade", "usv": 0, "duration_s": 5, **link}]}))

    with pytest.raises(FaultFileError, match="unknown field"):
        degrade(lossy=0.1)
    with pytest.raises(FaultFileError, match="link_degrade usv 0 for 5 s at t=1 s: .*probability"):
        degrade(loss=1.5)
    with pytest.raises(FaultFileError, match="lacks at_s"):
        link_events(parse_faults({"faults": [{"kind": "link_cut", "usv": 0, "duration_s": 3}]}))
    with pytest.raises(FaultFileError, match="sets none of"):
        degrade()
    with pytest.raises(ValueError, match="direction"):
        LinkBank(1).apply(FaultEvent(at_s=0, usv=0, direction="sideways", cut_s=1))


def test_the_shore_reads_the_fleets_fault_files():
    faults = link_events(load_faults(ROOT / "examples" / "faults.yaml"))
    assert [(ev.at_s, ev.usv, ev.cut_s, ev.set, ev.restore) for ev in faults] == [
        (60.0, 2, 30.0, {}, False),
        (90.0, 1, None, {"loss": 0.3, "bandwidth_bps": 1200.0}, False),
        (150.0, 1, None, {}, True),
    ]
