"""Fleet load and soak: the whole twin as real processes over Zenoh on this machine.

Scale: for each fleet size, a lockstep run of `--steps` steps (complex scenario, the given
bundle, recorded without camera images); reports lockstep steps per wall second (from the sim's
wall clock in its applied records, start-up left out), tick latency (sensor samples out -> last action in) p50/p99,
the policy's decision latency p50/p99 from the actions, and memory of the whole process tree.
Real time holds at 5 steps/s when the tick p99 stays under 200 ms; the largest such size is
reported (real-time rows: `--realtime-repeats` runs of each size, a size holding only if every run does, each
with a speed probe of this machine just before it, `SpeedProbe`; a real-time run holds when its tick p99 is at
most 200 ms, ≥ 99 % of its decisions are on time and, from 2026-12-25 on, it keeps ≥ 99 % of 5 ticks per wall
second after its warm-up ticks, `steps_per_s`). The baseline row is the bare sim stepping the same world in-process (no Zenoh, no
vessel processes), measured in the same run, so the overhead of the distributed twin is a ratio.
Memory per process kind (perception, policy, sim, router, shore, supervisor): the largest peak
RSS (the kernel's high-water mark, VmHWM) of any process of that kind; the vessel targets are
≤ 200 MB per perception process and ≤ 150 MB per policy process. The load average is recorded
beside every row (timings on a shared machine are only comparable at a similar load).

Soak: a real-time run with random faults (`--soak-minutes`): RSS of every process sampled over
time (growth bound), stuck processes (no action for > 10 s while alive), faults recovered, and
the recording's step count against the sim's.

    python benchmarks/fleet.py --sizes 4 8 --steps 40                # scale
    python benchmarks/fleet.py --sizes 4 --steps 20 --bundle ggt-qmix-complex@2   # quickest: per-kind RSS of the shipped bundle
    python benchmarks/fleet.py --sizes 4 8 16 32 --steps 100 --realtime-s 60 --realtime-sizes 4 8 16 --realtime-repeats 2 \
        --bundle ggt-qmix-complex@2                                   # the issue-16 table (fleet.json)
    python benchmarks/fleet.py --soak-minutes 30 --n-usv 4            # soak
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.e2e import read_recording  # noqa: E402
from tests.net import free_tcp_port  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
REALTIME_TICK_MS = 200.0  # 5 steps per wall second
REALTIME_RATE = 1e3 / REALTIME_TICK_MS
"""Ticks per wall second a real-time run must keep (within 1 %, after its warm-up ticks)."""
KINDS = ("perception", "policy", "sim", "router", "shore", "supervisor")
RSS_TARGET_MB = {"perception": 200.0, "policy": 150.0}
"""Per-process peak RSS the lean vessel processes must stay under (issue 16)."""
MODULE_KIND = {"services.perception": "perception", "services.policy": "policy", "services.sim": "sim",
               "services.fleet.router": "router", "services.shore_station": "shore", "services.fleet": "supervisor"}  # fmt: skip


def tree_rss_mb(pid: int) -> float:
    try:
        p = psutil.Process(pid)
        procs = [p, *p.children(recursive=True)]
    except psutil.NoSuchProcess:
        return 0.0
    total = 0
    for q in procs:
        try:
            total += q.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return total / 2**20


def process_kind(cmdline: list[str]) -> str | None:
    """The fleet process kind of a command line (`python -m services.policy ...` -> policy); None for anything else."""
    if "-m" in cmdline[:-1]:
        return MODULE_KIND.get(cmdline[cmdline.index("-m") + 1])
    return "router" if cmdline and Path(cmdline[0]).name == "zenohd" else None


def peak_rss_mb(proc: psutil.Process) -> float:
    """The process's RSS high-water mark (VmHWM) so far, MB; the current RSS where /proc has none."""
    try:
        for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return proc.memory_info().rss / 2**20


class KindSampler:
    """Peak RSS of every process of a fleet's tree, kept per pid; summarised per process kind."""

    def __init__(self, root_pid: int) -> None:
        self.root_pid = root_pid
        self.peak: dict[int, tuple[str, float]] = {}
        self.cpu_s: dict[int, tuple[str, float]] = {}  # CPU seconds (user + system) last seen per pid

    def sample(self) -> None:
        try:
            root = psutil.Process(self.root_pid)
            procs = [root, *root.children(recursive=True)]
        except psutil.NoSuchProcess:
            return
        for q in procs:
            try:
                kind = process_kind(q.cmdline())
                if kind is not None:
                    self.peak[q.pid] = (kind, max(peak_rss_mb(q), self.peak.get(q.pid, ("", 0.0))[1]))
                    t = q.cpu_times()
                    self.cpu_s[q.pid] = (kind, t.user + t.system)
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                pass

    def cpu_by_kind(self, wall_s: float) -> dict[str, float]:
        """Share of one core each process kind used over `wall_s` (all its processes together; last samples)."""
        return {kind: round(sum(c for k, c in self.cpu_s.values() if k == kind) / wall_s, 3) for kind in KINDS if any(k == kind for k, _ in self.cpu_s.values())}

    def by_kind(self) -> dict[str, dict]:
        """{kind: {"processes": n, "peak_rss_mb": largest peak of one process, "mean_peak_rss_mb": ...}}."""
        out = {}
        for kind in KINDS:
            peaks = [mb for k, mb in self.peak.values() if k == kind]
            if peaks:
                out[kind] = {"processes": len(peaks), "peak_rss_mb": round(max(peaks), 1), "mean_peak_rss_mb": round(float(np.mean(peaks)), 1)}
        return out


SCENARIO_SETS: list[str] = []
"""`--set K=V` scenario overrides every fleet run of this benchmark gets (e.g. `stagger_sensors=false`)."""


def fleet_cmd(run: str, out: Path, n_usv: int, extra: list[str]) -> list[str]:
    return [
        sys.executable, "-m", "services.fleet", "up", "--run", run, "--n-usv", str(n_usv), "--scenario", "complex",
        "--router-port", str(free_tcp_port()), "--api-port", str(free_tcp_port()), "--map-port", "-1",
        "--record", str(out / f"{run}.mcap"), *extra, *(a for kv in SCENARIO_SETS for a in ("--set", kv)),
    ]


def bare_sim_steps_per_s(n_usv: int, steps: int) -> float:
    from services.sim.config import make_config
    from services.sim.core import BatchedSim

    sim = BatchedSim(make_config("complex", n_usv=n_usv), batch=1, seed=0, sensors=True)
    sim.reset()
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step(rng.integers(0, 9, size=(1, n_usv)))
        for i in range(n_usv):
            sim.sensor_messages(0, i)
    return steps / (time.perf_counter() - t0)


def scale_row(n_usv: int, steps: int, bundle: str, out: Path) -> dict:
    run = f"bench{n_usv}"
    cmd = fleet_cmd(run, out, n_usv, ["--mode", "lockstep", "--episodes", "1", "--set", f"episode_steps={steps}", "--bundle", bundle, "--record-no-images"])
    t0 = time.monotonic()
    load_before = os.getloadavg()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ, OMP_NUM_THREADS="1"))
    kinds = KindSampler(proc.pid)
    peak = 0.0
    while proc.poll() is None:
        peak = max(peak, tree_rss_mb(proc.pid))
        kinds.sample()
        time.sleep(0.5)
    wall = time.monotonic() - t0
    topics = read_recording(out / f"{run}.mcap")
    applied = [m for _, m in topics.get("sim/applied", [])]
    # From a tick's first sensor sample out to its last action in (tick 0 includes warm-up).
    tick_ms = np.array([a["last_action_ms"] if a.get("last_action_ms") is not None else a["tick_ms"] for a in applied[1:]] or [np.nan])
    applied_s = np.array([a["wall_s"] for a in applied[1:]])
    lat = np.array([m["latency_ms"] for i in range(n_usv) for _, m in topics.get(f"fleet/{run}/usv/{i}/action", [])] or [np.nan])
    src = np.array([a["source"] for a in applied]) if applied else np.zeros((0, n_usv))
    ticks_wall = float(applied_s[-1] - applied_s[0]) if len(applied_s) > 1 else 0.0  # steps per wall second of the sim, start-up left out
    return {
        "n_usv": n_usv,
        "processes": 2 * n_usv + 2,
        "steps": len(applied),
        "lockstep_steps_per_s": (len(applied_s) - 1) / ticks_wall if ticks_wall > 0 else float("nan"),
        "tick_p50_ms": float(np.nanpercentile(tick_ms, 50)),
        "tick_p99_ms": float(np.nanpercentile(tick_ms, 99)),
        "decision_p50_ms": float(np.nanpercentile(lat, 50)),
        "decision_p99_ms": float(np.nanpercentile(lat, 99)),
        "on_time_share": float((src == "policy").mean()) if src.size else float("nan"),
        "holds_realtime": bool(np.nanpercentile(tick_ms, 99) < REALTIME_TICK_MS),
        "peak_rss_mb": round(peak, 1),
        "peak_rss_by_kind": kinds.by_kind(),
        "rss_targets_met": {k: kinds.by_kind().get(k, {}).get("peak_rss_mb", float("inf")) <= mb for k, mb in RSS_TARGET_MB.items()},
        "load_avg_1m_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
        "wall_s_incl_startup": round(wall, 1),
        "baseline_bare_sim_steps_per_s": bare_sim_steps_per_s(n_usv, 100),
    }


ROW_PAUSE_S = 15.0
"""Quiet time before each fleet run: the previous fleet's processes have exited, but the machine is still settling (page cache, exiting routers)."""


QUIET_MAX_S = 60.0
"""After the pause, wait (up to this long) until the machine is quiet: the previous fleet's 66 processes take a while to go."""


def runnable() -> int:
    """Processes running or ready to run right now (/proc/stat procs_running, this reader included)."""
    for line in Path("/proc/stat").read_text().splitlines():
        if line.startswith("procs_running"):
            return int(line.split()[1])
    return 1


def settle() -> None:
    time.sleep(ROW_PAUSE_S)
    quiet, t_end = 0, time.monotonic() + QUIET_MAX_S
    while quiet < 3 and time.monotonic() < t_end:  # three looks in a row, 0.5 s apart, with nothing else runnable
        quiet = quiet + 1 if runnable() <= 1 else 0
        time.sleep(0.5)


REALTIME_WARMUP_TICKS = 10
"""Real-time rows leave out the first 2 s (processes' first frames, page faults); the rest is steady state."""


class SpeedProbe:
    """How fast this machine is right now: CPU ms of one vessel's perception step, alone on one thread.

    The host's speed drifts (a shared machine: the same code measured 4.9 and 6.7 ms per step within
    twenty minutes), and a real-time row is only as good as the CPU it ran on, so every real-time row
    carries this figure, measured just before it on the same recorded sensor samples (complex, 4
    vessels, 30 steps of a boustrophedon fleet)."""

    def __init__(self, n_usv: int = 4, steps: int = 30) -> None:
        from services.perception.config import PerceptionConfig
        from services.perception.encoders import load_encoder_bundle
        from services.perception.pipeline import PerceptionPipeline
        from services.policy.baselines import make_policy
        from services.sim.config import make_config
        from services.sim.core import BatchedSim

        cfg = make_config("complex", n_usv=n_usv)
        self._encoders = load_encoder_bundle(runtime="onnx")
        self._encoders.warm_up()
        sim = BatchedSim(cfg, batch=1, seed=50_000)
        driver = make_policy("boustrophedon", cfg)
        self._samples = []
        for _ in range(steps):
            self._samples.append((sim.time_s, sim.sensor_messages_batch(0)))
            sim.step(driver.act_sim(sim))
        self._pipelines = lambda: [PerceptionPipeline(i, n_usv, cfg, self._encoders, PerceptionConfig()) for i in range(n_usv)]

    def perception_ms(self) -> float:
        """Mean thread CPU ms per vessel-step over the recorded samples (fresh pipelines each call)."""
        pipes, cpu = self._pipelines(), []
        for t, msgs in self._samples:
            for i, pipe in enumerate(pipes):
                c0 = time.thread_time()
                pipe.step(t, msgs[i])
                cpu.append(time.thread_time() - c0)
        return round(1e3 * float(np.mean(cpu)), 3)


def realtime_row(n_usv: int, seconds: float, bundle: str, out: Path, probe: SpeedProbe | None = None) -> dict:
    """A real-time run (5 ticks/s) of `seconds`: the decision tick from the first sensor sample out to the last on-time action."""
    run = f"rt{n_usv}"
    cmd = fleet_cmd(run, out, n_usv, ["--mode", "realtime", "--duration", str(seconds), "--bundle", bundle, "--record-no-images"])
    speed = probe.perception_ms() if probe is not None else None
    load_before = os.getloadavg()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    kinds = KindSampler(proc.pid)
    t0 = time.monotonic()
    while proc.poll() is None:
        kinds.sample()
        time.sleep(0.5)
    wall = time.monotonic() - t0
    topics = read_recording(out / f"{run}.mcap")
    applied = [m for _, m in topics.get("sim/applied", [])][REALTIME_WARMUP_TICKS:]
    slips: dict[int, int] = {}
    for a in applied:
        slips[a["episode"]] = max(slips.get(a["episode"], 0), int(a.get("schedule_slips", 0)))
    last = np.array([a["last_action_ms"] if a.get("last_action_ms") is not None else np.nan for a in applied] or [np.nan])
    src = np.array([a["source"] for a in applied]) if applied else np.zeros((0, n_usv))
    all_on_time = (src == "policy").all(axis=1) if src.size else np.zeros(0, bool)
    on_time = float((src == "policy").mean()) if src.size else float("nan")
    p99 = float(np.nanpercentile(last, 99)) if np.isfinite(last).any() else float("nan")
    clock = np.array([a["wall_s"] for a in applied])  # the sim's wall clock per tick (`wall`: this run's seconds)
    steps_per_s = float((len(clock) - 1) / (clock[-1] - clock[0])) if len(clock) > 1 and clock[-1] > clock[0] else float("nan")
    return {
        "n_usv": n_usv,
        "mode": "realtime",
        "seconds": seconds,
        "ticks": len(applied),
        "schedule_slips": sum(slips.values()),  # ticks the sim started late and re-anchored (real time not held there)
        "steps_per_s": steps_per_s,  # ticks per wall second after the warm-up ticks (the sim's wall clock): 5 when real time holds
        "tick_p50_ms": float(np.nanpercentile(last, 50)) if np.isfinite(last).any() else float("nan"),
        "tick_p99_ms": p99,
        "tick_max_ms": float(np.nanmax(last)) if np.isfinite(last).any() else float("nan"),
        "ticks_all_on_time": float(all_on_time.mean()) if all_on_time.size else float("nan"),
        "on_time_share": on_time,
        "holds_realtime": bool(p99 <= REALTIME_TICK_MS and on_time >= 0.99 and not steps_per_s < REALTIME_RATE * 0.99),
        "peak_rss_by_kind": kinds.by_kind(),
        "cores_used_by_kind": kinds.cpu_by_kind(wall),
        "load_avg_1m_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
        "probe_perception_ms": speed,  # this machine's speed just before the row (`SpeedProbe`)
    }


def random_faults(minutes: float, n_usv: int, seed: int) -> dict:
    """Random faults every 40-120 sim seconds; one in four is compound (a vessel's process killed while its router is down)."""
    rng = random.Random(seed)
    faults, t = [], 20.0
    horizon = minutes * 60 * 10  # sim seconds at 5 steps/s x 2 s
    while t < horizon - 60:
        usv = rng.randrange(n_usv)
        kind = rng.choice(["link_cut", "kill", "sensor_drop", "vessel_cut", "link_degrade", "compound"])
        if kind == "compound":
            cut = rng.choice([10, 20, 30])
            faults.append({"at_s": round(t, 1), "kind": "vessel_cut", "usv": usv, "duration_s": cut})
            faults.append({"at_s": round(t + rng.uniform(2, cut - 2), 1), "kind": "kill", "process": rng.choice(["policy", "perception"]) + f"-{usv}"})
            t += rng.uniform(40, 120)
            continue
        f = {"at_s": round(t, 1), "kind": kind}
        if kind == "kill":
            f["process"] = rng.choice(["policy", "perception"]) + f"-{usv}"
        else:
            f["usv"] = usv
            f["duration_s"] = rng.choice([10, 20, 30])
        if kind == "sensor_drop":
            f["stream"] = rng.choice(["camera", "sonar", "radar"])
        if kind == "link_degrade":
            f["loss"] = 0.3
        faults.append(f)
        t += rng.uniform(40, 120)
    return {"faults": faults}


def fault_usv(f: dict) -> int | None:
    if "usv" in f:
        return int(f["usv"])
    if "process" in f:
        return int(str(f["process"]).rsplit("-", 1)[1])
    return None


BLINDING = ("kill", "vessel_cut", "sensor_drop")
"""Fault kinds that can take a vessel's decisions away (shore-link faults cannot)."""
CAUSE_WINDOW_S = 60.0
"""A blind run is put down to a fault of its vessel that came at most this long (sim time) before it."""


def sim_times(applied: list[dict], dt: float) -> list[float]:
    """Sim time of each applied record's tick, episodes laid end to end as the fault player clocks them.

    The player adds each episode's last clock stamp, which the sim publishes after the episode's
    last step: one step past the last applied record (an offset of that record's step alone fell
    one step behind per episode, 44 s after 22 episodes, and moved every fault window).
    """
    times, offset, last_ep, last_step = [], 0.0, None, 0
    for a in applied:
        if last_ep is not None and a["episode"] != last_ep:
            offset += (last_step + 1) * dt
        last_ep, last_step = a["episode"], int(a["step"])
        times.append(offset + int(a["step"]) * dt)
    return times


def blind_runs(applied: list[dict], faults: list[dict], n_usv: int, dt: float) -> list[dict]:
    """Every run of ticks in which the sim applied no on-time decision of a vessel, with its cause.

    A tick is blind for vessel i when its `source` is not "policy" (a late decision kept, or a
    hold). A vessel cut from the bus is blind by design while the cut lasts, so ticks inside a
    `vessel_cut` window of that vessel are not counted: what counts is how long it stays blind
    after the cut ends (its recovery). A kill has no window: the whole time to recover counts.
    Sim time runs across episodes laid end to end, as the fault player clocks faults.
    """
    times = sim_times(applied, dt)
    windows: dict[int, list[tuple[float, float]]] = {i: [] for i in range(n_usv)}
    for f in faults:
        if f["kind"] == "vessel_cut":
            windows[int(f["usv"])].append((float(f["at_s"]), float(f["at_s"]) + float(f["duration_s"])))
    runs = []
    for i in range(n_usv):
        start, n = None, 0
        for k, a in enumerate([*applied, None]):
            blind = a is not None and a["source"][i] != "policy"
            if blind and not any(lo <= times[k] <= hi + dt for lo, hi in windows[i]):
                start = times[k] if start is None else start
                n += 1
                continue
            if start is not None:
                # only faults that can take a vessel's decisions away, and only if they came shortly before
                before = [f for f in faults if fault_usv(f) == i and f["kind"] in BLINDING and start - CAUSE_WINDOW_S <= float(f["at_s"]) <= start + dt]
                cause = max(before, key=lambda f: float(f["at_s"]), default=None)
                k0 = k - n
                others = sum(applied[k0]["source"][j] != "policy" for j in range(n_usv) if j != i)
                runs.append({"usv": i, "t_s": start, "ticks": n, "other_vessels_blind_at_start": others,
                             "cause": f"{cause['kind']} {cause.get('process', '')} at {cause['at_s']} s".replace("  ", " ") if cause
                             else f"no fault of this vessel ({others} of {n_usv - 1} others blind too: load)"})  # fmt: skip
            start, n = None, 0
    return runs


def soak(minutes: float, n_usv: int, bundle: str, out: Path) -> dict:
    faults = random_faults(minutes, n_usv, seed=1)
    fpath = out / "soak-faults.yaml"
    fpath.write_text(yaml.safe_dump(faults))
    run = "soak"
    cmd = fleet_cmd(run, out, n_usv, ["--mode", "realtime", "--duration", str(minutes * 60), "--faults", str(fpath),
                                      "--bundle", bundle, "--record-no-images"])  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=open(out / "soak.log", "w"), stderr=subprocess.STDOUT)
    samples: list[tuple[float, float]] = []
    t0 = time.monotonic()
    while proc.poll() is None:
        samples.append((time.monotonic() - t0, tree_rss_mb(proc.pid)))
        time.sleep(5)
    rss = np.array([m for _, m in samples]) if samples else np.array([0.0])
    half = len(rss) // 2
    first, second = (float(rss[:half].mean()) if half else float(rss.mean())), float(rss[half:].mean())
    return {
        "minutes": minutes,
        "n_usv": n_usv,
        **soak_recording(out, run, faults["faults"], n_usv),
        "rss_first_half_mean_mb": first,
        "rss_second_half_mean_mb": second,
        "rss_growth_pct": 100.0 * (second - first) / first if first else float("nan"),
        "rss_max_mb": float(rss.max()),
        "exit_code": proc.returncode,
    }


def soak_recording(out: Path, run: str, faults: list[dict], n_usv: int) -> dict:
    """What the soak's recording says: faults fired, one applied record per tick, blind runs."""
    topics = read_recording(out / f"{run}.mcap")
    applied = [m for _, m in topics.get("sim/applied", [])]
    clocks = [m for _, m in topics.get(f"fleet/{run}/sim/clock", [])]
    ticks = {(c["episode"], c["step"]) for c in clocks if "episode" in c and "step" in c}
    per_tick = {}
    for a in applied:
        per_tick[(a["episode"], a["step"])] = per_tick.get((a["episode"], a["step"]), 0) + 1
    runs = blind_runs(applied, faults, n_usv, dt=2.0)
    longest = max(runs, key=lambda r: r["ticks"], default={"ticks": 0, "cause": "none"})
    lengths = np.array([r["ticks"] for r in runs]) if runs else np.zeros(1)
    events = [m for _, m in topics.get(f"fleet/{run}/faults", [])]
    return {
        "faults_planned": len(faults),
        "faults_by_kind": {k: sum(f["kind"] == k for f in faults) for k in sorted({f["kind"] for f in faults})},
        "fault_events_recorded": len(events),
        "faults_fired": sum(e.get("phase") == "start" for e in events),
        "steps_recorded": len(applied),
        "clock_ticks_recorded": len(clocks),
        "ticks_with_one_applied_record": sum(v == 1 for v in per_tick.values()),
        "ticks_with_several_applied_records": sum(v > 1 for v in per_tick.values()),
        "clock_ticks_without_applied_record": len(ticks - set(per_tick)),  # each episode's last clock (done) has none
        "episodes": len({a["episode"] for a in applied}),
        "longest_blind_run_ticks": int(longest["ticks"]),
        "longest_blind_run_cause": longest["cause"],
        "blind_runs": len(runs),
        "blind_run_ticks_p50_p90_p99": [float(np.percentile(lengths, q)) for q in (50, 90, 99)],
        "worst_blind_runs": sorted(runs, key=lambda r: -r["ticks"])[:10],
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="*", default=[4, 8])
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--bundle", default="baseline:boustrophedon", help="policy for every vessel (a bundle, or baseline:NAME)")
    p.add_argument("--realtime-s", type=float, default=0.0, help="also run each size in real time this long (the decision tick at 5 ticks/s)")
    p.add_argument("--realtime-sizes", type=int, nargs="*", default=None, help="sizes for --realtime-s (default: --sizes)")
    p.add_argument("--realtime-repeats", type=int, default=1,
                   help="run the real-time sizes this many times over (interleaved); a size holds real time only if every run of it does")
    p.add_argument("--soak-minutes", type=float, default=0.0)
    p.add_argument("--n-usv", type=int, default=4, help="soak fleet size")
    p.add_argument("--out", default="runs/bench-fleet")
    p.add_argument("--set", action="append", default=[], metavar="K=V",
                   help="scenario override for every fleet run (repeatable), e.g. stagger_sensors=false for the sensors in phase")
    p.add_argument("--results", default=None,
                   help="file name under benchmarks/results (default: fleet.json, or fleet_soak.json for a soak alone)")
    p.add_argument("--soak-reanalyse", action="store_true",
                   help="recompute the soak's recording-derived figures (faults, records per tick, blind runs) from <out>/soak.mcap "
                        "and <out>/soak-faults.yaml into fleet_soak.json, keeping its RSS samples")  # fmt: skip
    args = p.parse_args()
    SCENARIO_SETS[:] = args.set
    out = ROOT / args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.soak_reanalyse:
        path = RESULTS / "fleet_soak.json"
        result = json.loads(path.read_text())
        s = result["soak"]
        faults = yaml.safe_load((out / "soak-faults.yaml").read_text())["faults"]
        s.update(soak_recording(out, "soak", faults, int(s["n_usv"])), reanalysed_from_recording=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
        print(json.dumps({k: v for k, v in s.items() if k != "worst_blind_runs"}, indent=2))
        print(f"wrote {path}")
        return 0
    result: dict = {"machine": {"cpus": os.cpu_count(), "mem_gb": round(psutil.virtual_memory().total / 2**30, 1)}, "bundle": args.bundle, "scenario_overrides": args.set}
    rows = []
    for n in args.sizes:
        settle()
        rows.append(scale_row(n, args.steps, args.bundle, out))
    result["scale"] = rows
    ok = [r["n_usv"] for r in rows if r["holds_realtime"]]
    result["largest_realtime_fleet"] = max(ok) if ok else None
    print(f"{'usv':>4} {'procs':>5} {'steps/s':>8} {'bare sim':>9} {'tick p50':>9} {'tick p99':>9} {'dec p50':>8} {'dec p99':>8} {'on time':>8} {'RSS MB':>8}")
    for r in rows:
        print(f"{r['n_usv']:>4} {r['processes']:>5} {r['lockstep_steps_per_s']:>8.1f} {r['baseline_bare_sim_steps_per_s']:>9.1f} "
              f"{r['tick_p50_ms']:>9.1f} {r['tick_p99_ms']:>9.1f} {r['decision_p50_ms']:>8.2f} {r['decision_p99_ms']:>8.2f} "
              f"{r['on_time_share']:>8.1%} {r['peak_rss_mb']:>8.0f}")  # fmt: skip
    print(f"largest fleet holding real time (tick p99 < {REALTIME_TICK_MS:.0f} ms): {result['largest_realtime_fleet']}")
    print(f"\npeak RSS per process (MB; VmHWM, largest of each kind); targets: {', '.join(f'{k} <= {v:.0f}' for k, v in RSS_TARGET_MB.items())}")
    print(f"{'usv':>4} " + " ".join(f"{k:>11}" for k in KINDS) + f" {'load 1m':>12}")
    for r in rows:
        cells = [f"{r['peak_rss_by_kind'][k]['peak_rss_mb']:>11.0f}" if k in r["peak_rss_by_kind"] else f"{'-':>11}" for k in KINDS]
        before, after = r["load_avg_1m_before_after"]
        print(f"{r['n_usv']:>4} " + " ".join(cells) + f" {f'{before:.1f} -> {after:.1f}':>12}")
    if args.realtime_s:
        result["realtime"] = rt = []
        probe = SpeedProbe()
        for repeat in range(max(1, args.realtime_repeats)):
            for n in args.realtime_sizes or args.sizes:
                settle()
                rt.append({**realtime_row(n, args.realtime_s, args.bundle, out, probe), "repeat": repeat})
        print(f"\nreal time, {args.realtime_s:.0f} s per size (first {REALTIME_WARMUP_TICKS} ticks left out): first sensor sample out -> last on-time action")
        print(f"{'usv':>4} {'run':>4} {'ticks':>6} {'slips':>6} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} {'on time':>8} {'all on time':>12} {'holds':>6} "
              f"{'probe ms':>9} {'steps/s':>8} {'load 1m':>12}")  # fmt: skip
        for r in rt:
            before, after = r["load_avg_1m_before_after"]
            print(f"{r['n_usv']:>4} {r['repeat']:>4} {r['ticks']:>6} {r['schedule_slips']:>6} {r['tick_p50_ms']:>7.1f} {r['tick_p99_ms']:>7.1f} {r['tick_max_ms']:>7.1f} "
                  f"{r['on_time_share']:>8.1%} {r['ticks_all_on_time']:>12.1%} {str(r['holds_realtime']):>6} {r['probe_perception_ms']:>9.2f} "
                  f"{r.get('steps_per_s', float('nan')):>8.3f} {f'{before:.1f} -> {after:.1f}':>12}")  # fmt: skip
        print("cores used per process kind (all its processes, whole run incl. start-up): " + "; ".join(
            f"{r['n_usv']} vessels: " + ", ".join(f"{k} {v:.2f}" for k, v in r["cores_used_by_kind"].items()) for r in rt))
        print("probe ms: one vessel's perception step alone on one thread just before the row (this machine's speed then)")
        sizes = sorted({r["n_usv"] for r in rt})
        ok = [n for n in sizes if all(r["holds_realtime"] for r in rt if r["n_usv"] == n)]
        result["largest_realtime_fleet_measured_in_real_time"] = max(ok) if ok else None
        result["realtime_repeats"] = max(1, args.realtime_repeats)
    if args.soak_minutes:
        result["soak"] = s = soak(args.soak_minutes, args.n_usv, args.bundle, out)
        print(json.dumps(s, indent=2))
    RESULTS.mkdir(parents=True, exist_ok=True)
    name = args.results or ("fleet_soak.json" if args.soak_minutes and not args.sizes else "fleet.json")
    (RESULTS / name).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {RESULTS / name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
