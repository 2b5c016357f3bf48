"""The decision tick of a fleet across hosts, beside the same fleet on one host, measured in the same run.

Hosts are network namespaces on this machine (root only; services/fleet/hosts.py `NamespaceLab`).
The one-host row runs the whole fleet in one namespace. The multi-host rows run the sim and
vessels 0..k-1 on host a, vessels k.. on host b, the shore on host c, each other host joined to
a's router through a user-space relay that delays every chunk by D ms each way (so one
sensor-to-action round trip of a vessel on b crosses the link twice: 2·D). Every row is a
lockstep run of `--steps` steps with the same scenario, seed and policy, and the layouts take
turns for `--rounds` rounds (the machine's other load drifts; each layout sees the same drift).
From the sim's recording: tick p50/p99 (the sim's own `tick_ms`: after it published a tick's
samples until the last action came in), the share of actions that came from the policy in time;
from an observer outside every host (the operator, on the hub's address, no relay): the wall
period between steps (lockstep steps/s); from the relays: the bytes each inter-host link carried.
Percentiles pool the ticks of every round; the per-round p99s show the spread.

    sudo .venv/bin/python benchmarks/fleet_hosts.py --n-usv 4 --steps 60 --delays 0 20 100
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol import ProtocolError, decode  # noqa: E402
from protocol.keys import Keys  # noqa: E402
from protocol.messages import Clock  # noqa: E402
from services.fleet.hosts import LabFleet, NamespaceLab, lab_unavailable  # noqa: E402
from services.transport import ZenohSettings, open_session, read_credentials  # noqa: E402
from tests.e2e import read_recording, wait_for  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
REALTIME_TICK_MS = 200.0  # 5 steps per wall second
RUN_TIMEOUT_S = 600.0


class StepClock:
    """Wall arrival time of each sim step's clock at an observer outside the hosts."""

    def __init__(self) -> None:
        self.at: dict[int, float] = {}

    def __call__(self, sample) -> None:
        try:
            self.at.setdefault(decode(sample.payload.to_bytes(), expect=Clock).step, time.monotonic())
        except ProtocolError:
            pass


def one_run(remote: dict[str, str], delay_ms: float, args: argparse.Namespace, out: Path) -> dict:
    """One lockstep run in a fresh lab: the sim's ticks and sources, the observed step times, the link bytes."""
    run = f"bh{uuid.uuid4().hex[:6]}"
    work = out / run
    work.mkdir(parents=True)
    rec = work / "run.mcap"
    fleet_args = [
        "--mode", "lockstep", "--episodes", "1", "--scenario", args.scenario, "--n-usv", str(args.n_usv),
        "--set", f"episode_steps={args.steps}", "--seed", str(args.seed), "--bundle", args.bundle, "--record", str(rec),
    ]  # fmt: skip
    names = ("a", "b", "c") if remote else ("a",)
    clock = StepClock()
    load = os.getloadavg()[0]
    with NamespaceLab(names) as lab:
        fleet = LabFleet(lab, run, fleet_args, remote, delay_ms, work)
        session = None
        try:
            fleet.start()
            cred = fleet.hub_secrets() / "operator.cred"
            if wait_for(cred.exists, 60):
                session = open_session(ZenohSettings(connect=(fleet.hub_endpoint,), auth=read_credentials(cred)))
                session.declare_subscriber(Keys(run).sim_clock(), clock)
            code = fleet.wait_hub(RUN_TIMEOUT_S)
        finally:
            if session is not None:
                session.close()
            fleet.stop()
        links = {h: (r.stats.bytes_forward, r.stats.bytes_back) for h, r in fleet.relays.items()}
    if code != 0:
        raise RuntimeError(f"the sim host exited {code} (see {fleet.log('a')})")
    applied = [m for _, m in read_recording(rec).get("sim/applied", [])]
    steps = sorted(k for k in clock.at if k >= 1)
    return {
        "ticks_ms": [m["tick_ms"] for m in applied[1:]],  # tick 0 includes the start-up
        "sources": [m["source"] for m in applied],
        "periods_ms": [1000.0 * (clock.at[b] - clock.at[a]) for a, b in zip(steps, steps[1:])],
        "link_bytes_per_step": {h: round((f + b) / max(1, len(applied))) for h, (f, b) in links.items()},
        "loadavg_1min": round(load, 2),
    }


def summarise(label: str, hosts: int, delay_ms: float, runs: list[dict], n_usv: int) -> dict:
    ticks = np.concatenate([r["ticks_ms"] for r in runs])
    periods = np.concatenate([r["periods_ms"] for r in runs]) if any(r["periods_ms"] for r in runs) else np.array([np.nan])
    src = np.concatenate([np.array(r["sources"]) for r in runs])
    split = n_usv // 2
    return {
        "label": label, "hosts": hosts, "delay_ms_each_way": delay_ms, "rounds": len(runs), "ticks": int(ticks.size),
        "tick_p50_ms": float(np.percentile(ticks, 50)), "tick_p99_ms": float(np.percentile(ticks, 99)),
        "tick_p99_per_round_ms": [round(float(np.percentile(r["ticks_ms"], 99)), 1) for r in runs],
        "step_period_p50_ms": float(np.nanpercentile(periods, 50)), "step_period_p99_ms": float(np.nanpercentile(periods, 99)),
        "lockstep_steps_per_s": float(1000.0 / np.nanmean(periods)),
        "on_time_share": float((src == "policy").mean()),
        "on_time_share_remote_vessels": float((src[:, split:] == "policy").mean()) if hosts > 1 else None,
        "holds_realtime": bool(np.percentile(ticks, 99) < REALTIME_TICK_MS),
        "link_bytes_per_step": {h: int(np.mean([r["link_bytes_per_step"][h] for r in runs])) for h in runs[0]["link_bytes_per_step"]},
        "loadavg_1min_per_round": [r["loadavg_1min"] for r in runs],
    }  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n-usv", type=int, default=4)
    p.add_argument("--steps", type=int, default=80)
    p.add_argument("--rounds", type=int, default=2, help="each layout runs this many times, the layouts taking turns")
    p.add_argument("--delays", type=float, nargs="+", default=[0.0, 20.0, 100.0], help="one-way delay between hosts, ms")
    p.add_argument("--scenario", default="complex")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bundle", default="baseline:boustrophedon", help="policy for every vessel (a bundle, or baseline:NAME)")
    p.add_argument("--out", default="runs/bench-fleet-hosts")
    args = p.parse_args()
    why = lab_unavailable()
    if why:
        print(f"fleet_hosts: cannot make test hosts here: {why}", file=sys.stderr)
        return 2
    out = ROOT / args.out
    out.mkdir(parents=True, exist_ok=True)
    split = args.n_usv // 2
    remote = {"b": f"vessels:{split}-{args.n_usv - 1}", "c": "shore"}
    layouts = [("one host", 1, 0.0, {})] + [(f"3 hosts, {d:g} ms", 3, d, remote) for d in args.delays]
    runs: dict[str, list[dict]] = {label: [] for label, *_ in layouts}
    for k in range(args.rounds):
        for label, _, delay, rem in layouts:
            print(f"round {k + 1}/{args.rounds}: {label} ...", flush=True)
            runs[label].append(one_run(rem, delay, args, out))
    rows = [summarise(label, hosts, delay, runs[label], args.n_usv) for label, hosts, delay, _ in layouts]
    one = rows[0]
    for r in rows:
        r["tick_p99_vs_one_host"] = r["tick_p99_ms"] / one["tick_p99_ms"]
    load = os.getloadavg()
    result = {
        "machine": {"cpus": os.cpu_count(), "loadavg_1_5_15_at_end": [round(x, 2) for x in load]},
        "scenario": args.scenario, "n_usv": args.n_usv, "bundle": args.bundle, "steps": args.steps, "seed": args.seed, "rounds": args.rounds,
        "layout": {"a": f"sim + vessels 0-{split - 1}", "b": f"vessels {split}-{args.n_usv - 1}", "c": "shore"},
        "rows": rows,
    }  # fmt: skip
    print(f"{args.n_usv} vessels, {args.scenario}, {args.steps} lockstep steps, {args.bundle}; host a: sim + vessels 0-{split - 1}, "
          f"b: vessels {split}-{args.n_usv - 1}, c: shore; load average {load[0]:.1f} on {os.cpu_count()} CPUs")  # fmt: skip
    print(f"{'layout':<16} {'tick p50':>9} {'tick p99':>9} {'x 1 host':>9} {'p99/round':>14} {'step p50':>9} {'steps/s':>8} "
          f"{'on time':>8} {'b on time':>9} {'a-b B/step':>11} {'a-c B/step':>11}")  # fmt: skip
    for r in rows:
        lb = r["link_bytes_per_step"]
        remote_share = f"{r['on_time_share_remote_vessels']:.1%}" if r["on_time_share_remote_vessels"] is not None else "-"
        per_round = "/".join(f"{x:.0f}" for x in r["tick_p99_per_round_ms"])
        print(f"{r['label']:<16} {r['tick_p50_ms']:>9.1f} {r['tick_p99_ms']:>9.1f} {r['tick_p99_vs_one_host']:>9.2f} {per_round:>14} "
              f"{r['step_period_p50_ms']:>9.1f} {r['lockstep_steps_per_s']:>8.2f} {r['on_time_share']:>8.1%} {remote_share:>9} "
              f"{lb.get('b', '-'):>11} {lb.get('c', '-'):>11}")  # fmt: skip
    print(f"real time (5 steps/s) needs tick p99 < {REALTIME_TICK_MS:.0f} ms: "
          + ", ".join(f"{r['label']} {'yes' if r['holds_realtime'] else 'no'}" for r in rows))  # fmt: skip
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "fleet_hosts.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {RESULTS / 'fleet_hosts.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
