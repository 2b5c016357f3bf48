"""The supervisor restarts a crashed child, ends the run when the sim ends, stops all cleanly."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from services.fleet.supervisor import Supervisor
from services.fleet.topology import ProcessSpec

TESTS = str(Path(__file__).parent)


def _child(name: str, sleep: float, code: int = 0, restart: bool = True) -> ProcessSpec:
    return ProcessSpec(name, "child_process", ("--sleep", str(sleep), "--code", str(code)), "test", restart=restart)


def _sup(specs, tmp_path) -> Supervisor:
    env = dict(os.environ, PYTHONPATH=TESTS)
    return Supervisor(specs, python=sys.executable, log_dir=tmp_path, env=env, on_event=lambda _m: None)


def test_crashed_child_is_restarted(tmp_path):
    sup = _sup([_child("crasher", 0.0, code=3), _child("steady", 30)], tmp_path)
    sup.start_all()
    t0 = time.monotonic()
    sup.run_until(lambda: sup.children["crasher"].restarts >= 2 or time.monotonic() - t0 > 15)
    sup.stop_all()
    assert sup.children["crasher"].restarts >= 2
    assert 3 in sup.children["crasher"].exit_codes
    assert sup.children["steady"].restarts == 0
    assert (tmp_path / "crasher.log").read_text().count("=== start") >= 2


def test_run_ends_when_a_non_restartable_child_exits(tmp_path):
    sup = _sup([_child("sim", 0.5, restart=False), _child("other", 30)], tmp_path)
    sup.start_all()
    why = sup.run_until(lambda: False)
    sup.stop_all()
    assert why == "sim exited"
    assert sup.children["sim"].exit_codes == [0]


def test_stop_all_terminates_every_child_quickly(tmp_path):
    sup = _sup([_child("a", 60), _child("b", 60)], tmp_path)
    sup.start_all()
    t0 = time.monotonic()
    sup.stop_all()
    assert time.monotonic() - t0 < 5
    assert all(c.proc is None for c in sup.children.values())
    assert all(c.exit_codes for c in sup.children.values())


def test_killed_child_comes_back(tmp_path):
    sup = _sup([_child("policy-0", 60)], tmp_path)
    sup.start_all()
    first = sup.children["policy-0"].proc.pid
    sup.kill("policy-0")
    t0 = time.monotonic()
    sup.run_until(lambda: sup.children["policy-0"].restarts >= 1 and sup.children["policy-0"].proc is not None or time.monotonic() - t0 > 10)
    second = sup.children["policy-0"].proc.pid
    sup.stop_all()
    assert second != first


def test_suspended_child_stays_down_until_resumed(tmp_path):
    sup = _sup([_child("router-1", 60)], tmp_path)
    sup.start_all()
    sup.suspend("router-1")
    t0 = time.monotonic()
    while time.monotonic() - t0 < 2.0:
        sup.poll()
        time.sleep(0.1)
    assert sup.children["router-1"].proc is None and sup.children["router-1"].restarts == 0
    sup.resume("router-1")
    sup.poll()
    assert sup.children["router-1"].proc is not None
    sup.stop_all()


def test_a_vessels_processes_restart_promptly_when_its_router_returns(tmp_path):
    router = ProcessSpec("router-0", "child_process", ("--sleep", "60"), "router", usv=0)
    policy = ProcessSpec("policy-0", "child_process", ("--sleep", "0", "--code", "1"), "policy", usv=0)
    other = ProcessSpec("policy-1", "child_process", ("--sleep", "0", "--code", "1"), "policy", usv=1)
    sup = _sup([router, policy, other], tmp_path)
    sup.start_all()
    sup.suspend("router-0")
    t0 = time.monotonic()
    # both crash-loop up the back-off ladder while router-0 is down
    sup.run_until(lambda: sup.children["policy-0"].restarts_in_row >= 4 or time.monotonic() - t0 > 20)
    sup.run_until(lambda: sup.children["policy-0"].proc is None or time.monotonic() - t0 > 25)
    waiting = sup.children["policy-0"]
    assert waiting.proc is None and waiting.next_start_at - time.monotonic() > 1.0  # a 2-8 s back-off ahead
    sup.resume("router-0")
    sup.poll()  # router-0 starts: its vessel's waiting process is woken, the other vessel's is not
    assert sup.children["router-0"].proc is not None
    assert waiting.restarts_in_row == 0 and waiting.next_start_at - time.monotonic() <= 0.5
    assert sup.children["policy-1"].restarts_in_row > 0
    sup.stop_all()


def test_each_child_gets_only_its_own_credentials_file(tmp_path):
    specs = [ProcessSpec("policy-1", "child_process", ("--sleep", "30"), "policy", usv=1), ProcessSpec("sim", "child_process", ("--sleep", "30"), "sim")]
    env = {k: v for k, v in os.environ.items() if not k.startswith("FLEET_ZENOH")} | {"PYTHONPATH": TESTS}
    sup = Supervisor(specs, python=sys.executable, log_dir=tmp_path, env=env, on_event=lambda _m: None,
                     child_env=lambda spec: {"FLEET_ZENOH_CREDENTIALS": f"/secrets/{spec.identity}.cred"})
    sup.start_all()
    try:
        seen = {}
        for name, child in sup.children.items():
            deadline = time.monotonic() + 10.0
            while True:  # a read of /proc/PID/environ on a loaded machine has come back without the child's own variables
                raw = Path(f"/proc/{child.proc.pid}/environ").read_bytes().split(b"\0")
                seen[name] = dict(v.decode().split("=", 1) for v in raw if b"=" in v)
                if ("FLEET_PROCESS" in seen[name] and "FLEET_ZENOH_CREDENTIALS" in seen[name]) or time.monotonic() > deadline:
                    break
                time.sleep(0.02)
    finally:
        sup.stop_all()
    assert seen["policy-1"]["FLEET_ZENOH_CREDENTIALS"] == "/secrets/policy1.cred"
    assert seen["sim"]["FLEET_ZENOH_CREDENTIALS"] == "/secrets/sim.cred"
    assert seen["sim"]["FLEET_PROCESS"] == "sim"


def test_a_flooding_child_cannot_fill_the_disk_its_log_rolls_over(tmp_path):
    from services.fleet.supervisor import RotatingLog

    log = RotatingLog(tmp_path / "shore.log", max_bytes=1000, backups=2)
    for k in range(100):
        log.write(f"line {k:03d} ".encode() * 10)  # 90 B a write, 9 kB in all
    log.close()
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["shore.log", "shore.log.1", "shore.log.2"]
    assert all((tmp_path / f).stat().st_size <= 1000 for f in files)
    assert b"line 099" in (tmp_path / "shore.log").read_bytes()  # the newest output is kept
    assert b"line 000" not in b"".join((tmp_path / f).read_bytes() for f in files)  # the oldest is gone
