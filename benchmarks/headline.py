"""Refresh the README's headline table from `benchmarks/results/*.json`.

    python benchmarks/headline.py            # rewrite the block between the headline markers
    python benchmarks/headline.py --check    # exit 1 if the README is stale (used by a test)

Every number comes from a results file a benchmark (or `./fleet eval --out`) wrote; a missing
file shows as "not measured" rather than a number.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
README = ROOT / "README.md"
BEGIN, END = "<!-- headline:begin -->", "<!-- headline:end -->"
EVAL_ORDER = (
    "ggt-qmix-complex", "ggt-qmix-complex-deployed", "ggt-qmix-complex-v5-deployed", "transformer-qmix-complex", "mlp-qmix-complex",
    "baseline-frontier", "baseline-frontier-deployed", "baseline-frontier-deployed-truth", "baseline-frontier-deployed-error",
    "baseline-boustrophedon", "ggt-qmix-complex-n6-deployed", "ggt-qmix-complex-v5-n6-deployed", "baseline-frontier-n6-deployed",
    "ggt-qmix-simple-deployed", "ggt-qmix-simple-v3-deployed", "baseline-frontier-simple-deployed",
)


def _default_bundle_run(name: str) -> dict | None:
    """The provenance of the registry's latest `name` (env steps, wall time of its training run), read from the
    safetensors header (8-byte length, then JSON) without loading the weights."""
    try:
        manifest = json.loads((ROOT / "models" / "manifest.json").read_text())
        entry = max((b for b in manifest["bundles"] if b.get("name") == name), key=lambda b: b["version"])
        with open(ROOT / "models" / entry["file"], "rb") as f:
            header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
        prov = json.loads(header["__metadata__"]["usv_fleet_policy"])["provenance"]
        return {"ref": f"{name}@{entry['version']}", "file": entry["file"], "env_steps": int(prov["env_steps"]), "wall_s": float(prov["wall_s"])}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _load(name: str) -> dict | None:
    p = RESULTS / name
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def _get(d: dict | None, *path, default=None):
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return default
        d = d[k]
    return d


def _f(x, fmt: str = ".1f", unit: str = "") -> str:
    if x is None or (isinstance(x, float) and x != x):
        return "not measured"
    return f"{x:{fmt}}{unit}"


def _met(ok: bool, partly: str | None = None) -> str:
    """The verdict column: met, partly (and why), or not met."""
    return "met" if ok else f"partly: {partly}" if partly else "**not met**"


def rows() -> list[tuple[str, str, str, str, str]]:
    """(what, measured, target, met?, source); rows without a target have an empty verdict."""
    out: list[tuple[str, str, str, str, str]] = []
    sim = _load("sim_throughput.json")
    for sensors, target in ((True, 5000), (False, 100000)):
        row = next((r for r in _get(sim, "rows", default=[]) if r["batch"] == 64 and r["sensors"] is sensors), None)
        rate = _get(row, "agent_steps_per_cpu_s") or _get(row, "agent_steps_per_s")
        wall = _get(row, "agent_steps_per_wall_s")
        out.append((
            f"sim, complex, B=64, sensors {'on' if sensors else 'off'}",
            f"{_f(rate, ',.0f')} agent-steps per CPU-second ({_f(wall, ',.0f')} per wall-second on the shared machine)",
            f"≥ {target:,}", _met(rate is not None and rate >= target), "sim_throughput.json",
        ))

    per = _load("perception.json")
    full = _get(per, "scenarios", "complex", "detection", "full")
    if full:
        sub = full.get("submerged", {})
        rec, prec, srec = full.get("recall"), full.get("precision"), sub.get("recall")
        out.append((
            "perception, complex: obstacle recall / submerged recall / precision ≤ 30 m",
            f"{_f(rec, '.3f')} / {_f(srec, '.3f')} / {_f(prec, '.3f')}", "≥ 0.93 / ≥ 0.85 / ≥ 0.95",
            _met(rec is not None and srec is not None and prec is not None and rec >= 0.93 and srec >= 0.85 and prec >= 0.95), "perception.json",
        ))
        rmse, rad = full.get("pos_rmse_m"), full.get("radius_err_mean_m")
        out.append((
            "perception, complex: position / velocity RMSE, mean radius error",
            f"{_f(rmse, '.2f')} m / {_f(full.get('vel_rmse_ms'), '.2f')} m/s, {_f(rad, '+.2f')} m", "≤ 1.5 m, radius within ±0.5 m",
            _met(rmse is not None and rad is not None and rmse <= 1.5 and abs(rad) <= 0.5), "perception.json",
        ))
    lat = _get(per, "scenarios", "complex", "latency_same_run", "full")
    if lat:
        wall, cpu = _get(lat, "wall_ms", "p99"), _get(lat, "cpu_ms", "p99")
        load = _get(per, "load_average_at_start")
        out.append((
            "perception latency per vessel per decision, p99 (CPU time / wall time)",
            f"{_f(cpu, '.1f')} / {_f(wall, '.1f')} ms (load average {_f(load[0] if isinstance(load, list) else load, '.1f')} at start)",
            "p99 ≤ 20 ms", _met(wall is not None and wall <= 20.0, "CPU time only" if cpu is not None and cpu <= 20.0 else None), "perception.json",
        ))

    pol = _load("policy_inference.json")
    ggt = _get(pol, "variants", "ggt", "decide_b1")
    mlp = _get(pol, "variants", "mlp", "decide_b1")
    if ggt:
        out.append(("decision (entity frame → action), GGT / QMIX-MLP, p50", f"{_f(ggt['p50_ms'], '.2f')} / {_f(_get(mlp, 'p50_ms'), '.2f')} ms", "paper: 4.5 / 0.8 ms (RTX 4090)", "", "policy_inference.json"))
    best = _get(pol, "summary", "full_ggt_stack_best")
    q8 = _get(pol, "int8") if pol else None
    if q8:
        row, fp = q8["rows"][q8["summary"]["default_recipe"]], q8["rows"].get("fp32 ORT", {})
        out.append((f"INT8 policy ({q8['summary']['default_recipe']}), {row['frames']:,} held-out real frames of {q8.get('bundle', 'the bundle')}: argmax agreement with fp32, p50 per decision",
                    f"{row['argmax_agreement']:.2%}, {row['forward_b1']['p50_ms']:.2f} ms (fp32 ORT {_get(fp, 'forward_b1', 'p50_ms') or float('nan'):.2f} ms)", "≥ 99 %",
                    _met(row["argmax_agreement"] >= 0.99), "policy_inference.json"))  # fmt: skip
    if best:
        out.append(("full GGT stack (encoders + policy), best runtime, p50", f"{_f(best['p50_ms'], '.2f')} ms ({best['runtime']})", "≤ 4.5 ms", _met(best["p50_ms"] <= 4.5), "policy_inference.json"))

    for name in EVAL_ORDER:
        ev = _load(f"eval/{name}.json")
        if ev is None:
            continue
        s = ev["summary"]
        cov, col = s["coverage_rate"], s["collisions"]
        mode = " (deployed: shield + failsafe)" if ev.get("mode", "").startswith("deployed") else ""
        if ev.get("perception") == "truth":
            mode += ", ground-truth entity frames"
        if ev.get("perception") == "error":
            mode += ", the training fast lane's error-model frames"
        if "perception" not in ev:  # written before `./fleet eval` recorded its perception: the world before #12
            mode += ", measured in the world before the #12 change (debris riding the current, moored hazards, quay-aware shield)"
        if "sensor_phases" not in ev and ev.get("perception", "sensors") == "sensors":  # written before `stagger_sensors`
            mode += ", the fleet's sensors in phase (measured before `stagger_sensors`; `--set stagger_sensors=false` repeats it)"
        if ev.get("overrides"):
            mode += f", {' '.join(ev['overrides'])}"
        target, verdict = "", ""
        if name.startswith("ggt-qmix-complex") and name.endswith("n6-deployed"):
            ref = _load("eval/baseline-frontier-n6-deployed.json")
            target = "coverage within 5 points of the frontier planner deployed on the same seeds and fleet, collisions no higher"
            if ref is not None:
                r = ref["summary"]
                verdict = _met(cov["mean"] >= r["coverage_rate"]["mean"] - 0.05 and col["mean"] <= r["collisions"]["mean"])
        elif name.startswith("ggt-qmix-simple"):
            target = "coverage ≥ 98 %, ≤ 0.5 collisions"
            verdict = _met(cov["mean"] >= 0.98 and col["mean"] <= 0.5)
        elif name == "ggt-qmix-complex":  # the default bundle greedy, no shield: held to its own deployed coverage
            dep = _get(_load("eval/ggt-qmix-complex-deployed.json"), "summary", "coverage_rate", "mean")
            target = "greedy without the shield within 3 points of the same bundle's deployed coverage"
            if dep is not None:
                target += f" ({dep:.1%})"
                verdict = _met(cov["mean"] >= dep - 0.03)
        elif name.startswith("ggt"):
            target = "coverage ≥ 95 %, ≤ 1.0 collisions, ahead of frontier (paper 95.3 %, 0.4)"
            ahead = True
            if name.endswith("-deployed"):  # ahead of the planner deployed on the same seeds: coverage no lower, collisions at most half
                ref = _get(_load("eval/baseline-frontier-deployed.json"), "summary")
                target = "coverage ≥ 95 %, ≤ 1.0 collisions; ahead of frontier deployed on the same seeds: coverage no lower, collisions at most half (paper 95.3 %, 0.4)"
                ahead = ref is not None and cov["mean"] >= ref["coverage_rate"]["mean"] and col["mean"] <= ref["collisions"]["mean"] / 2
            verdict = _met(cov["mean"] >= 0.95 and col["mean"] <= 1.0 and ahead)
        elif name.startswith("mlp"):
            target = "QMIX paper: 60.3 %, 20.7"
        elif name == "baseline-frontier-deployed":
            target, verdict = "coverage ≥ 93 %, ≤ 1.5 collisions", _met(cov["mean"] >= 0.93 and col["mean"] <= 1.5)
        elif name == "baseline-frontier-deployed-truth":
            target = "the bound perfect perception gives (same seeds)"
        elif name == "baseline-frontier-deployed-error":
            target = "the fast lane's gap to the real pipeline (same seeds; the lane is harsher where it counts, docs/training.md)"
        measured = f"coverage {cov['mean']:.1%} ± {cov['std']:.1%}, collisions {col['mean']:.2f} ± {col['std']:.2f}"
        if "reached_90" in s:  # milestone metrics (docs/metrics.md): over the episodes that reached 90 % coverage
            n90, n = round(s["reached_90"]["mean"] * len(ev["episodes"])), len(ev["episodes"])
            measured += f"; 90 % in {n90} of {n}"
            if "time_to_90_s" in s:
                measured += f", after {s['time_to_90_s']['mean']:.0f} s (κ {s['synergy_to_90']['mean']:.2f}, path efficiency {s['path_efficiency_to_90']['mean']:.2f} up to then)"
        out.append((
            f"{ev['policy']}{mode}, {len(ev['episodes'])} held-out {ev.get('scenario', 'complex')} episodes",
            measured,
            target, verdict, f"eval/{name}.json",
        ))

    def compared(res: dict) -> tuple[str, dict, bool]:
        """Each agent's seed mean ± std, the verdicts against the reference, whether every agent has enough seeds."""
        def spread(r: dict, key: str, fmt: str) -> str:  # no std from one seed
            return f" ± {r[key]['seed_std']:{fmt}}" if len(r["seeds"]) > 1 else ""

        each = "; ".join(
            f"{a} {r['coverage_rate']['seed_mean']:.1%}{spread(r, 'coverage_rate', '.1%')} / {r['collisions']['seed_mean']:.2f}{spread(r, 'collisions', '.2f')}"
            f" ({len(r['seeds'])} seed{'s' if len(r['seeds']) > 1 else ''})"
            for a, r in res["agents"].items()
        )
        return each, res["versus"], all(v["enough_seeds"] for v in res["versus"].values())

    agents = _load("agents.json")
    if agents:
        ref = agents["reference"]
        each, vs, enough = compared(agents)
        out.append((f"agents compared, one recipe and budget, {len(agents['held_out_seeds'])} held-out {agents['scenario']} episodes deployed: "
                    "coverage / collisions, mean ± std over training seeds",
                    each, f"{ref} ahead of {' and '.join(vs)} by more than the seed std on both, ≥ {agents['min_seeds']} seeds each",
                    _met(all(v["beats"] for v in vs.values())) if enough else f"**not met**: fewer than {agents['min_seeds']} seeds each",
                    "agents.json"))  # fmt: skip
    ablations = (
        ("map-encoder.json", "map encoder: GGT-QMIX with convolutions over the crop and global view (ggt_cnn) against the linear one (ggt)"),
        ("last-action.json", "last action: GGT-QMIX reading each vessel's last applied action (ggt_last) against the one without (ggt)"),
        ("advice.json", "planner's advice: GGT-QMIX reading the frontier planner's action on each frame (ggt_advice) against the one without (ggt)"),
    )
    for file, what in ablations:
        enc = _load(file)
        if not enc:
            continue
        each, vs, enough = compared(enc)
        ahead = "; ".join(
            f"{enc['reference']} − {o}: {100 * v['coverage_rate']['difference']:+.1f} points (seed std {100 * v['coverage_rate']['larger_seed_std']:.1f}), "
            f"{v['collisions']['difference']:+.2f} collisions (seed std {v['collisions']['larger_seed_std']:.2f})"
            for o, v in vs.items()
        )
        out.append((f"{what}, recipe L1, {len(enc['held_out_seeds'])} held-out {enc['scenario']} episodes deployed, mean ± std over training seeds",
                    f"{each}. {ahead}", "", "", file))  # fmt: skip

    shore = _load("shore.json")
    if shore:
        out.append(("shore uplink per vessel: frames over the emulated radio (IPv4/UDP)", f"{_f(_get(shore, 'bytes', 'radio_bps_ipv4_udp'), ',.0f')} bit/s", "< 5,000 bit/s", _met((_get(shore, 'bytes', 'radio_bps_ipv4_udp') or 1e9) < 5000), "shore.json"))
        out.append(("shore uplink per vessel: over Zenoh/TCP incl. headers, 1 s lease", f"{_f(_get(shore, 'bytes', 'zenoh', '1000', 'tcp_ip_bps'), ',.0f')} bit/s", "< 5,000 bit/s", _met((_get(shore, 'bytes', 'zenoh', '1000', 'tcp_ip_bps') or 1e9) < 5000), "shore.json"))
        out.append(("beacon → shore picture latency, p50 / p99", f"{_f(_get(shore, 'latency', 'picture_p50_ms'), '.0f')} / {_f(_get(shore, 'latency', 'picture_p99_ms'), '.0f')} ms", "", "", "shore.json"))

    for file in ("fleet.json", "fleet_v6.json"):  # the issue-16 table, and the default bundle since @6 (it runs a planner per vessel)
        fleet = _load(file)
        if fleet is None:
            continue
        on = f", {fleet['bundle']}" if fleet.get("bundle") else ""
        scale = _get(fleet, "scale", default=[])
        for r in scale:
            measured = f"{r['lockstep_steps_per_s']:.1f} steps/s, tick p99 {r['tick_p99_ms']:.0f} ms"
            if r["n_usv"] >= 32:  # the target at 32 vessels is lockstep throughput only
                out.append((f"whole fleet, {r['n_usv']} vessels ({r['processes']} processes){on}, lockstep", measured, "lockstep ≥ 2 steps/s", _met(r["lockstep_steps_per_s"] >= 2), file))
            else:
                out.append((f"whole fleet, {r['n_usv']} vessels ({r['processes']} processes){on}, lockstep", measured, "lockstep proxy of real time: ≥ 5 steps/s, tick p99 ≤ 200 ms", _met(r['lockstep_steps_per_s'] >= 5 and r['tick_p99_ms'] <= 200), file))
        kinds = [r["peak_rss_by_kind"] for r in scale if r.get("peak_rss_by_kind")]
        if kinds:
            perc = max(k["perception"]["peak_rss_mb"] for k in kinds if "perception" in k)
            policy_mb = max(k["policy"]["peak_rss_mb"] for k in kinds if "policy" in k)
            sizes = "/".join(str(r["n_usv"]) for r in scale if r.get("peak_rss_by_kind"))
            out.append((f"peak RSS per vessel process (largest over fleets of {sizes}{on}): perception / policy", f"{perc:.0f} / {policy_mb:.0f} MB", "≤ 200 / ≤ 150 MB", _met(perc <= 200 and policy_mb <= 150), file))
        realtime = _get(fleet, "realtime", default=[])
        for n in sorted({r["n_usv"] for r in realtime}):
            runs = [r for r in realtime if r["n_usv"] == n]  # every repeat of this size (`--realtime-repeats`)

            def each(key: str, fmt: str, runs=runs) -> str:
                return " / ".join(format(r[key], fmt) for r in runs if r.get(key) is not None)

            label = f"{len(runs)} runs of {runs[0]['seconds']:.0f} s" if len(runs) > 1 else f"{runs[0]['seconds']:.0f} s"
            probe = each("probe_perception_ms", ".1f")
            out.append((f"whole fleet, {n} vessels{on}, real time (5 ticks/s, {label}): sensors out → last on-time action",
                        f"p50 {each('tick_p50_ms', '.0f')}, p99 {each('tick_p99_ms', '.0f')} ms; {each('on_time_share', '.1%')} of decisions on time"
                        + (f" (machine speed probe {probe} ms)" if probe else ""),
                        "tick p99 ≤ 200 ms, ≥ 99 % on time, every run", _met(all(bool(r["holds_realtime"]) for r in runs)), file))  # fmt: skip
    hosts = _load("fleet_hosts.json")
    if hosts:
        by = {r["label"]: r for r in hosts["rows"]}
        one, d20 = by.get("one host"), next((r for r in hosts["rows"] if r["hosts"] > 1 and r["delay_ms_each_way"] == 20), None)
        if one and d20:
            out.append((f"fleet across hosts (network namespaces, {hosts['n_usv']} vessels, shore on a third host): tick p99, one host / 20 ms between hosts",
                        f"{one['tick_p99_ms']:.0f} / {d20['tick_p99_ms']:.0f} ms", "reported beside one host", "", "fleet_hosts.json"))  # fmt: skip
    soak = _get(_load("fleet_soak.json"), "soak")
    if soak:
        growth = soak.get("rss_growth_pct", 100.0 * (soak["rss_second_half_mean_mb"] / soak["rss_first_half_mean_mb"] - 1))
        one_each = soak.get("ticks_with_several_applied_records", 1) == 0 and soak.get("clock_ticks_without_applied_record", 10**9) <= soak.get("episodes", 0) + 1
        fired = soak.get("faults_fired", soak["faults_planned"])
        met = (soak["minutes"] >= 30 and soak["n_usv"] >= 8 and fired >= 150 and growth <= 2.0 and one_each
               and soak["longest_blind_run_ticks"] <= 10)  # fmt: skip
        out.append((
            f"soak: {soak['n_usv']} vessels, real time, {soak['minutes']:g} min, "
            + (f"{soak['faults_fired']} random faults fired ({soak['faults_planned']} planned)" if "faults_fired" in soak else f"{soak['faults_planned']} random faults"),
            f"RSS {soak['rss_first_half_mean_mb']:,.0f} → {soak['rss_second_half_mean_mb']:,.0f} MB ({growth:+.1f} %, first → second half), "
            f"{soak['steps_recorded']:,} applied-command records for {soak['clock_ticks_recorded']:,} clock ticks, "
            f"{soak['fault_events_recorded']} fault events recorded, longest blind run {soak['longest_blind_run_ticks']} ticks"
            + (f" ({soak['longest_blind_run_cause']})" if "other_vessels_blind_at_start" in str(soak.get("worst_blind_runs")) else ""),
            "30 min, 8 vessels, ≥ 150 faults: RSS growth ≤ 2 %, one applied record per tick, longest blind run ≤ 10 ticks", _met(met), "fleet_soak.json",
        ))
    comp = _load("compose.json")
    if comp:
        ot = comp["on_time"]
        out.append((f"docker compose on this machine's engine, {comp['config']['n_usv']} vessels (`./fleet compose`)",
                    f"all live {comp['time_to_all_live_s']:.0f} s after up; decisions on time per vessel ≥ {ot['min_share']:.1%} over {ot['window_s']:.0f} s; "
                    f"image {comp['image']['image_size_mb']:,} MB, peak {comp['memory']['peak_total_mb']:,} MB",
                    "all live and ≥ 95 % on time within 120 s; stop/recover, train, clean teardown", _met(bool(comp["pass"])), "compose.json"))  # fmt: skip
    ls = _load("learner_speed.json")
    if ls and ls.get("learner"):
        r = ls["learner"][0]
        out.append((f"learner, {r['agent'].upper()} at batch {r['batch_size']}, against the code before (same run)",
                    f"{r['median']['new']['updates_per_s']:.2f} vs {r['median']['today']['updates_per_s']:.2f} updates/s: {r['speedup_wall']:.2f}× wall, {r['speedup_cpu']:.2f}× CPU",
                    "≥ 3×", _met(r["speedup_wall"] >= 3), "learner_speed.json"))  # fmt: skip
    lanes = _get(_load("training.json"), "lanes")
    if lanes and lanes.get("fast_lane"):
        best = max((r for r in lanes["fast_lane"] if not r["shards"]), key=lambda r: r["env_steps_per_cpu_s"])
        out.append((f"training fast lane, complex, GGT acting, E = {best['n_envs']} (sensors off, calibrated error model)",
                    f"{best['env_steps_per_cpu_s']:,.0f} env-steps per CPU-second ({lanes['speedup_cpu']:.0f}× the real lane in the same run, load {lanes['load_average_1_5_15'][0]})",
                    "≥ 1,000 env-steps per CPU-second", _met(best["env_steps_per_cpu_s"] >= 1000), "training.json"))  # fmt: skip
    run = _default_bundle_run("ggt-qmix-complex")
    if run:
        per_2h = run["env_steps"] / run["wall_s"] * 7200
        out.append((f"the shipped recipe's run ({run['ref']}: shield, the planner's labels, label fleets, validation)",
                    f"{run['env_steps']:,} env steps in {run['wall_s'] / 60:.0f} min: {per_2h / 1e6:.2f} M env steps in 2 h",
                    "a complex run of ≥ 1 M env steps in 2 h (or, the issue's alternative, the compute-optimal budget: next row)", _met(per_2h >= 1_000_000), f"models/{run['file']} provenance"))  # fmt: skip
    budget = _load("budget.json")
    if budget:
        snaps = {(t["budget"], t["steps"]): t for t in budget["snapshots"]}
        opt = snaps[(budget["compute_optimal_budget"], budget["compute_optimal_steps"])]
        most = max(budget["snapshots"], key=lambda t: t["steps"])
        g = budget["most_vs_optimal_coverage"]
        at = budget.get("compute_optimal_wall_s")
        took = f"; {opt['steps'] / 1e3:.1f} k reached after {at / 60:.0f} min of its run" if at else ""
        shown = not budget["more_steps_pay"] and budget["measured_to_multiple"] >= 2 and at is not None and at <= 7200
        out.append((f"the recipe's compute-optimal budget, complex (GGT-QMIX, recipe L1, training seed 0; {len(budget['held_out_seeds'])} held-out episodes deployed per snapshot)",
                    f"{opt['steps'] / 1e3:.1f} k env steps: {opt['coverage_mean']:.1%} / {opt['collisions_mean']:.2f}; "
                    f"{most['steps'] / 1e3:.0f} k ({budget['measured_to_multiple']:.1f}×): {most['coverage_mean']:.1%} / {most['collisions_mean']:.2f}, "
                    f"{100 * g['mean']:+.1f} ± {100 * g['se']:.1f} points (paired, se): more steps {'pay' if budget['more_steps_pay'] else 'do not pay'}{took}",
                    "or else (the issue's alternative to 1 M env steps in 2 h): the compute-optimal budget measured, to ≥ 2× it, within 2 h",
                    _met(shown), "budget.json"))  # fmt: skip
    loop = _get(ls, "loop", "runs")
    if loop:
        best = max(loop.values(), key=lambda r: r["two_hour_env_steps"])
        out.append(("fast-lane training loop alone, complex, E = 32, 2 updates per collection step (no shield, labels or validation)",
                    f"{best['env_steps_per_s']:.0f} env-steps/s, {best['updates_per_s']:.2f} updates/s in steady state: {best['two_hour_env_steps'] / 1e6:.2f} M env steps in 2 h",
                    "what the loop alone would give in 2 h: ≥ 1 M env steps",
                    _met(best["two_hour_env_steps"] >= 1_000_000), "learner_speed.json"))  # fmt: skip
    rt = _load("realtime_load.json")
    if rt:
        out.append((
            f"real time under CPU load: {rt['runs']} runs × {rt['episodes_per_run']} episodes, 4 vessels, {rt['burners']} CPU burners beside",
            f"worst vessel-episode missed {rt['worst_missed']:.1%} of its decisions (mean {rt['mean_missed']:.2%}; no load: {rt['baseline_worst_missed']:.1%}), "
            f"{rt['vessel_episodes']} of {rt['vessel_episodes_expected']} vessel-episodes recorded",
            "no vessel-episode misses > 5 %", _met(bool(rt["met"])), "realtime_load.json",
        ))
    return out


def table() -> str:
    lines = ["| what | measured | target | met? | source (benchmarks/results/) |", "|---|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {v} | `{d}` |" for a, b, c, v, d in rows()]
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", action="store_true")
    args = p.parse_args()
    text = README.read_text()
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    new = f"{head}{BEGIN}\n{table()}\n{END}{tail}"
    if args.check:
        if new != text:
            print("README headline table is stale: run python benchmarks/headline.py", file=sys.stderr)
            return 1
        return 0
    README.write_text(new)
    print(table())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
