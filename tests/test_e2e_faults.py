"""The whole fleet under faults, end to end: real processes, real Zenoh, loopback only.

`fleet up` in lockstep with a fault scenario: a shore link cut for 30 s, a policy process
killed, a sonar stream dropped, and the Zenoh transport between the sim and one vessel cut
(its router stopped, then started again). The run must complete; every fault must be visible
in the shore picture and in the recording; the blind vessel must hold station; and the
recording must account for every step of every vessel.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import yaml

from tests.e2e import FleetRun, read_recording

STEPS = 120  # 240 s of sim time; lockstep runs it in well under a minute of wall time
CUT_S = (150.0, 166.0)  # sim <-> usv 0 transport cut (late enough for the killed policy to be back)
FAULTS = {
    "faults": [
        {"at_s": 6, "kind": "link_cut", "usv": 1, "duration_s": 30},
        {"at_s": 8, "kind": "sensor_drop", "usv": 1, "stream": "sonar", "duration_s": 20},
        {"at_s": 14, "kind": "kill", "process": "policy-0"},
        {"at_s": CUT_S[0], "kind": "vessel_cut", "usv": 0, "duration_s": CUT_S[1] - CUT_S[0]},
    ]
}


def _run_faulted_fleet(tmp_path, run: str, extra: list[str], n_usv: int, steps: int, timeout_s: float) -> tuple[FleetRun, dict]:
    faults = tmp_path / "faults.yaml"
    faults.write_text(yaml.safe_dump(FAULTS))
    rec = tmp_path / "run.mcap"
    fleet = FleetRun(
        args=[
            "--mode", "lockstep", "--episodes", "1", "--n-usv", str(n_usv), "--set", f"episode_steps={steps}",
            "--record", str(rec), "--faults", str(faults), *extra,
        ],
        tmp=tmp_path, run=run,
    )
    fleet.start()
    code = fleet.wait(timeout_s)
    assert code == 0, f"fleet up exited {code}:\n{fleet.output[-3000:]}\n--- sim log ---\n{fleet.logs('sim')[-2000:]}"
    return fleet, read_recording(rec)


def _check_faulted_run(fleet: FleetRun, topics: dict, run: str, n_usv: int, steps: int) -> None:
    # --- the run completed and reported its metrics
    m = re.search(r"coverage_rate=([0-9.]+), collisions=(\d+)", fleet.logs("sim"))
    assert m, fleet.logs("sim")[-2000:]
    assert 0.0 < float(m.group(1)) <= 1.0

    # --- every step of every vessel is accounted for in the recording
    applied = [msg for _, msg in topics["sim/applied"]]
    assert [a["step"] for a in applied] == list(range(steps)), "one applied-commands record per step, none lost"
    sources = np.array([a["source"] for a in applied])  # (steps, n_usv)
    assert sources.shape == (steps, n_usv)
    from_policy = {(msg["usv"], msg["seq"]) for u in range(n_usv) for _, msg in topics[f"fleet/{run}/usv/{u}/action"]}
    for step in range(steps):
        for usv in range(n_usv):
            if sources[step, usv] == "policy":
                assert (usv, step) in from_policy, f"usv {usv} step {step}: applied a policy action the recording lacks"

    # --- the blind vessel held station while its Zenoh link was cut
    cut = [a for a in applied if CUT_S[0] + 2 <= 2.0 * a["step"] < CUT_S[1]]
    assert cut and all(a["source"][0] != "policy" for a in cut), "no action can cross a cut transport"
    assert sum(a["source"][0] == "hold" for a in cut) >= len(cut) - 1, "after one kept tick the vessel holds"
    truth = {msg["step"]: msg for _, msg in topics[f"fleet/{run}/sim/truth"]}
    speeds = [_usv_rows(truth[s])[0, 3] for s in truth if CUT_S[0] + 8 <= 2.0 * s < CUT_S[1]]
    assert speeds and max(speeds) < 0.6, f"usv 0 should be holding station while blind, speeds {speeds}"
    assert any(a["source"][0] == "policy" for a in applied if 2.0 * a["step"] >= CUT_S[1]), "usv 0 acts again once its link is back"

    # --- the killed policy process: the vessel held, then decided again
    after_kill = [a["source"][0] for a in applied if 14 <= 2.0 * a["step"] < CUT_S[0]]
    first_blind = next((k for k, src in enumerate(after_kill) if src != "policy"), None)
    assert first_blind is not None, "a killed policy process cannot have decided"
    assert "policy" in after_kill[first_blind:], "the restarted policy process decides again"

    # --- the dropped sonar stream: no sonar sample of usv 1 between t = 8 s and 28 s. The drop
    # travels from the fault player to the sim over the bus while lockstep runs ahead, so it takes
    # effect within one sonar period (2 steps) of its time: at most that one ping slips through.
    sonar1 = [msg["stamp_s"] for _, msg in topics[f"fleet/{run}/sim/usv/1/sonar"]]
    assert sonar1 and len([t for t in sonar1 if 9 <= t < 27]) <= 1
    assert not [t for t in sonar1 if 13 <= t < 27], "the sonar of usv 1 is dropped"
    assert [t for t in sonar1 if t >= 30], "sonar of usv 1 comes back"

    # --- every fault is in the recording
    events = [msg for _, msg in topics[f"fleet/{run}/faults"]]
    started = {(e["kind"], e.get("usv"), e.get("process")) for e in events if e["phase"] == "start"}
    assert started == {("link_cut", 1, None), ("sensor_drop", 1, None), ("kill", None, "policy-0"), ("vessel_cut", 0, None)}

    # --- and in the shore picture: usv 1 went stale/lost during its link cut and came back
    # (from the shore's outage record: a lockstep run crosses the 30 s cut in about a second of wall time, too
    # briefly for a poller to be sure to catch the stale state in passing)
    outages1 = [o for o in fleet.samples[-1]["outages"] if o["usv"] == 1]
    assert any(o["from_s"] <= 38 and o["to_s"] >= 9 and o["worst"] in ("stale", "lost") for o in outages1), outages1
    seen1 = [(s["t_s"], s["vessels"][1]["state"]) for s in fleet.samples]
    assert any(st == "live" for t, st in seen1 if 40 <= t <= CUT_S[0]), "usv 1 is live again once its link is back"
    restarts = max((s["vessels"][0]["processes"].get("policy", {}).get("restarts", 0) for s in fleet.samples), default=0)
    assert restarts >= 1, "the policy restart is visible to the shore station"
    shown = {e["kind"] for s in fleet.samples for e in s["fault_events"]}
    assert {"link_cut", "kill", "sensor_drop", "vessel_cut"} <= shown


    # --- the recording is a training input: one transition per step where every vessel saw
    from services.mixer_trainer.shards import ShardReport, read_shards

    report = ShardReport()
    records = list(read_shards([fleet.tmp / "run.mcap"], report))
    assert report.records + report.incomplete == steps and report.incomplete >= 1
    rewards = {a["step"]: a["reward"] for a in applied}
    assert all(abs(r.reward - rewards[r.step]) < 1e-4 and r.actions.shape == (n_usv,) for r in records)


def _usv_rows(truth_json: dict) -> np.ndarray:
    import base64

    u = truth_json["usv"]
    return np.frombuffer(base64.b64decode(u["data"]), dtype=np.float32).reshape(u["shape"])


def test_faulted_lockstep_run_completes_and_accounts_for_everything(tmp_path, run_name):
    """Two vessels of the simple scenario, classical planner in the policy processes."""
    fleet, topics = _run_faulted_fleet(
        tmp_path, run_name, ["--scenario", "simple", "--bundle", "baseline:boustrophedon"], n_usv=2, steps=STEPS, timeout_s=240,
    )
    _check_faulted_run(fleet, topics, run_name, n_usv=2, steps=STEPS)


@pytest.mark.slow
def test_faulted_complex_run_with_the_shipped_bundle(tmp_path, run_name):
    """The issue's scenario: complex, 8 vessels, the shipped GGT-QMIX bundle."""
    fleet, topics = _run_faulted_fleet(tmp_path, run_name, ["--scenario", "complex"], n_usv=8, steps=STEPS, timeout_s=900)
    _check_faulted_run(fleet, topics, run_name, n_usv=8, steps=STEPS)
