"""Scheduling priority of the fleet's processes: the real-time path can be raised above other load."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from services.fleet.supervisor import Supervisor
from services.fleet.topology import ProcessSpec

SLEEPER = ("-n", "1", "import time; time.sleep(5)")


def _nice_of(pid: int) -> int:
    return os.getpriority(os.PRIO_PROCESS, pid)


def test_supervisor_sets_each_kinds_nice_and_leaves_others_inherited(tmp_path):
    specs = [ProcessSpec("lazy", "timeit", SLEEPER, kind="shore"), ProcessSpec("plain", "timeit", SLEEPER, kind="sim")]
    sup = Supervisor(specs, python=sys.executable, log_dir=tmp_path, on_event=lambda _m: None, nice={"shore": 7})
    sup.start_all()
    try:
        time.sleep(0.5)
        assert _nice_of(sup.children["lazy"].proc.pid) == 7
        assert _nice_of(sup.children["plain"].proc.pid) == os.getpriority(os.PRIO_PROCESS, 0)
    finally:
        sup.stop_all()


@pytest.mark.skipif(os.geteuid() != 0, reason="raising priority needs root or CAP_SYS_NICE")
def test_realtime_run_raises_the_real_time_path_and_not_the_shore():
    code = (
        "import os; from services.fleet.up import realtime_priority, REALTIME_NICE; base = os.getpriority(os.PRIO_PROCESS, 0);"
        "assert realtime_priority('lockstep', 'auto') is None and os.getpriority(os.PRIO_PROCESS, 0) == base;"
        "assert realtime_priority('realtime', 'off') is None and os.getpriority(os.PRIO_PROCESS, 0) == base;"
        "kinds = realtime_priority('realtime', 'auto');"
        "assert os.getpriority(os.PRIO_PROCESS, 0) == REALTIME_NICE, os.getpriority(os.PRIO_PROCESS, 0);"
        "assert kinds == {'shore': 0}, kinds; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr
