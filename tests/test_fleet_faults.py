"""Fault scenario files: parsed strictly, errors name the entry and the field."""

from __future__ import annotations

from pathlib import Path

import pytest

from protocol.faults import FaultFileError, load_faults, parse_faults

GOOD = {
    "faults": [
        {"at_s": 120, "kind": "vessel_cut", "usv": 1, "duration_s": 30},
        {"at_s": 60, "kind": "link_cut", "usv": 2, "duration_s": 30},
        {"at_s": 80, "kind": "kill", "process": "policy-3"},
        {"at_s": 100, "kind": "sensor_drop", "usv": 4, "stream": "sonar", "duration_s": 40},
        {"at_s": 90, "kind": "link_degrade", "usv": 0, "duration_s": 20, "loss": 0.3, "bandwidth_bps": 1200},
    ]
}


def test_good_file_parses_sorted_by_time():
    faults = parse_faults(GOOD, n_usv=8)
    assert [f.at_s for f in faults] == [60, 80, 90, 100, 120]
    assert faults[0].end_s == 90
    assert faults[2].link == {"loss": 0.3, "bandwidth_bps": 1200.0}
    assert "sensor_drop usv 4 sonar for 40 s at t=100 s" in [f.describe() for f in faults]


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"at_s": 1, "kind": "meteor"}, "unknown kind 'meteor'"),
        ({"at_s": 1, "kind": "link_cut", "usv": 2}, "lacks duration_s"),
        ({"kind": "kill", "process": "policy-1"}, "lacks at_s"),
        ({"at_s": 1, "kind": "link_cut", "usv": 9, "duration_s": 3}, r"usv must be an index in \[0, 8\)"),
        ({"at_s": -1, "kind": "kill", "process": "policy-1"}, "at_s must be >= 0"),
        ({"at_s": 1, "kind": "kill", "process": "policy"}, "process must be"),
        ({"at_s": 1, "kind": "sensor_drop", "usv": 1, "stream": "lidar", "duration_s": 3}, "stream must be one of"),
        ({"at_s": 1, "kind": "link_degrade", "usv": 1, "duration_s": 3}, "sets none of"),
        ({"at_s": 1, "kind": "kill", "process": "policy-1", "colour": "red"}, "unknown field"),
        ({"at_s": "soon", "kind": "kill", "process": "policy-1"}, "at_s must be a number"),
    ],
)
def test_bad_entries_are_refused_with_the_reason(entry, message):
    with pytest.raises(FaultFileError, match=message):
        parse_faults({"faults": [entry]}, n_usv=8)


def test_missing_and_malformed_files_are_refused(tmp_path):
    with pytest.raises(FaultFileError, match="does not exist"):
        load_faults(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("faults: [ {at_s: 1, kind: kill")
    with pytest.raises(FaultFileError, match="not valid YAML"):
        load_faults(bad)
    bad.write_text("- just a list")
    with pytest.raises(FaultFileError, match="'faults' list"):
        load_faults(bad)


def test_fault_times_run_on_across_episodes():
    from protocol.messages import Clock
    from services.fleet.fault_player import FaultPlayer

    player = FaultPlayer.__new__(FaultPlayer)  # only the clock arithmetic, no session
    player._episode, player._offset_s, player._last_stamp_s = 0, 0.0, 0.0
    times = [player.mission_time(Clock(step=k, stamp_s=2.0 * k, episode=e, done=False)) for e, k in ((0, 0), (0, 399), (1, 0), (1, 10), (2, 1))]
    assert times == [0.0, 798.0, 798.0, 818.0, 820.0]


def test_the_soak_benchmark_clocks_ticks_as_the_fault_player_does():
    """The soak's blind runs are matched to fault windows: both must put a tick at the same sim time."""
    import importlib.util

    from protocol.messages import Clock
    from services.fleet.fault_player import FaultPlayer

    spec = importlib.util.spec_from_file_location("bench_fleet", Path(__file__).resolve().parents[1] / "benchmarks" / "fleet.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    player = FaultPlayer.__new__(FaultPlayer)
    player._episode, player._offset_s, player._last_stamp_s = 0, 0.0, 0.0
    steps = 5
    applied, clock_t = [], {}
    for e in range(3):  # the sim publishes clock k before tick k, and a final clock (done) after the last step
        for k in range(steps + 1):
            clock_t[(e, k)] = player.mission_time(Clock(step=k, stamp_s=2.0 * k, episode=e, done=k == steps))
            if k < steps:
                applied.append({"episode": e, "step": k})
    assert bench.sim_times(applied, dt=2.0) == [clock_t[(a["episode"], a["step"])] for a in applied]
