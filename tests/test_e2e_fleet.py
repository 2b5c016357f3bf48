"""A running fleet, end to end: live swap of every vessel, isolation proven from the router's own
tables, and hostile input on every key — nothing missed, nothing crashes, decisions stay on time.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import numpy as np

from protocol import encode
from protocol.codec import HEADER
from protocol.keys import SENSOR_STREAMS, Keys
from protocol.messages import Action, Nav
from services.fleet.isolation import isolation_violations, router_declarations
from services.transport import open_session
from tests.e2e import ROOT, FleetRun, read_recording, wait_for

N_USV, STEPS = 2, 150  # real time at 5 steps/s: 30 s of wall time
FROM, TO = "baseline:boustrophedon", "baseline:frontier"


def _hostile_payloads() -> list[bytes]:
    nav = encode(Nav(usv=0, seq=1, stamp_s=0.0, x=1, y=1, heading=0, speed=0, vx=0, vy=0, energy=1, gps_valid=True))
    wrong_version = bytearray(nav)
    wrong_version[3] = 9
    return [
        b"", b"\x00", b"garbage" * 10, nav[:-3], bytes(wrong_version), HEADER.pack(b"UF", 250, 1, 0, 0),
        b"UF" + os.urandom(200), os.urandom(64 * 1024), nav,  # a valid nav on someone else's key is "foreign"
    ]


def _attack(fleet: FleetRun, keys: Keys, stop: threading.Event, sent: list[int]) -> None:
    """Garbage on every key, then a flood on one, until `stop`: each key from its own publisher's
    credentials (a compromised process; anyone else is refused by the router, docs/security.md)."""
    targets = [("sim", keys.sensor(u, s)) for u in range(N_USV) for s in SENSOR_STREAMS]
    targets += [(f"perception{u}", keys.entities(u)) for u in range(N_USV)] + [(f"policy{u}", keys.action(u)) for u in range(N_USV)]
    targets += [(f"policy{u}", keys.beacon(u)) for u in range(N_USV)] + [(f"policy{u}", keys.status(u)) for u in range(N_USV)]
    targets += [("shore", keys.shore_command(u)) for u in range(N_USV)]
    targets += [("sim", keys.sim_clock()), ("operator", keys.sim_control()), ("operator", keys.fault_events())]
    sessions = {who: open_session(fleet.login(who)) for who in {w for w, _ in targets}}
    try:
        spoof = encode(Action(usv=7, seq=0, stamp_s=0.0, action=3, flags=0, latency_ms=0.0, bundle="x", q_values=np.zeros(9, np.float32)))
        while not stop.is_set():
            for who, key in targets:
                for payload in _hostile_payloads():
                    sessions[who].put(key, payload)
                    sent[0] += 1
            for _ in range(200):  # a flood on one key
                sessions["perception1"].put(keys.entities(1), b"flood")
                sessions["policy0"].put(keys.action(0), spoof)
                sent[0] += 2
            stop.wait(0.5)
    finally:
        for s in sessions.values():
            s.close()


def test_live_swap_isolation_and_hostile_input_on_a_running_fleet(tmp_path, run_name):
    keys = Keys(run_name)
    rec = tmp_path / "run.mcap"
    fleet = FleetRun(
        args=["--mode", "realtime", "--rate", "5", "--episodes", "1", "--scenario", "simple", "--n-usv", str(N_USV),
              "--set", f"episode_steps={STEPS}", "--bundle", FROM, "--record", str(rec)],  # fmt: skip
        tmp=tmp_path, run=run_name,
    )
    fleet.start()
    endpoint = f"tcp/127.0.0.1:{fleet.router_port}"
    stop, sent = threading.Event(), [0]
    try:
        assert wait_for(lambda: any(s["vessels"][0]["state"] == "live" for s in fleet.samples), 120), fleet.logs("sim")[-2000:]
        # --- isolation, from the router's own subscriber and queryable tables, mid-run
        with open_session(fleet.login("operator")) as probe:  # the operator may read the router's admin space
            decls = router_declarations(probe)
        declared = {d.process for d in decls}
        assert {f"{k}-{u}" for k in ("perception", "policy") for u in range(N_USV)} <= declared, declared
        assert isolation_violations(decls, run_name) == []

        attacker = threading.Thread(target=_attack, args=(fleet, keys, stop, sent), daemon=True)
        if not os.environ.get("E2E_NO_ATTACK"):
            attacker.start()
        time.sleep(2.0)
        # --- live swap of every vessel, mid-run
        swap = subprocess.run(
            [sys.executable, "-m", "services.fleet", "policy", "swap", "--all", "--n-usv", str(N_USV), "--to", TO,
             "--router", endpoint, "--run", run_name],  # fmt: skip
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )
        assert swap.returncode == 0, swap.stdout + swap.stderr
    finally:
        code = fleet.wait(300)
        stop.set()
    assert code == 0, fleet.output[-3000:]
    assert sent[0] > 1000

    topics = read_recording(rec)
    applied = [m for _, m in topics["sim/applied"]]
    assert [a["step"] for a in applied] == list(range(STEPS))
    sources = np.array([a["source"] for a in applied])
    # decisions stayed on time (within the 200 ms tick) through the swap and the attack
    assert (sources[1:] == "policy").mean() >= 0.9, np.argwhere(sources != "policy")
    for u in range(N_USV):
        acts = sorted((m["seq"], m["bundle"], m["flags"]) for _, m in topics[f"fleet/{run_name}/usv/{u}/action"]
                      if m.get("_type") == "action" and m["usv"] == u)  # not the attacker's junk
        seqs = [a[0] for a in acts]
        assert len(seqs) == len(set(seqs)), "exactly one decision per step"
        bundles = [a[1] for a in acts]
        switch = bundles.index(TO)
        assert set(bundles[:switch]) == {FROM} and set(bundles[switch:]) == {TO}, "the swap happens once, between two decisions"
        assert acts[switch][2] & 16, "the first decision after the swap is flagged SWAPPED"
        frames = {m["seq"] for _, m in topics[f"fleet/{run_name}/usv/{u}/entities"] if m.get("_type") == "entity_frame" and m["usv"] == u}
        # every frame the sim waited on (seq < STEPS) got exactly one decision; the decision on the frame after
        # the last step is not needed, and the recording may close before it arrives on a loaded machine
        needed = {f for f in frames if f < STEPS}
        assert needed == {s for s in seqs if s < STEPS} and set(seqs) <= frames, (
            f"usv {u}: every entity frame got exactly one decision, swap or not ({sorted(needed ^ {s for s in seqs if s < STEPS})})"
        )
        around = set(range(acts[switch][0] - 5, acts[switch][0] + 5))
        assert around <= set(seqs), "no missed decision around the swap"
    # the new version is visible on the shore: status frames carry the bundle
    shown = [v["status"]["bundle"] for s in fleet.samples[-20:] for v in s["vessels"] if v.get("status")]
    assert TO.split(":")[1] in " ".join(shown) or TO in shown, shown[-5:]
    # the services counted and dropped the garbage instead of crashing
    assert "Traceback" not in fleet.logs("sim") + fleet.logs("perception-0") + fleet.logs("policy-0") + fleet.logs("shore")
    procs = fleet.samples[-1]["vessels"][0]["processes"]
    assert set(procs) == {"perception", "policy"} and all(p["up"] and p["restarts"] == 0 for p in procs.values()), procs
