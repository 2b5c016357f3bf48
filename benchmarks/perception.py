"""Perception benchmark: detection against truth, filter-stage ablations, latency, encoders.

Held-out seeds (never used by pretraining), both scenarios, vessels driven by the sim's
boustrophedon baseline (`services.policy.baselines`). Per scenario:
1. obstacle detection within 30 m against truth (recall, precision, position and velocity
   RMSE, type accuracy, surface/submerged recall, radius error (mean signed and mean
   absolute) per type, the median range at which a submerged obstacle first becomes a
   token, teammate recall/precision) for the full pipeline and the ablations: no hazard map,
   no depth split, no arc fit (the algebraic circle fit), no current estimate, the old
   own-ship filter, all five off (the pipeline before issue #12), no SOR, no DBSCAN, no
   tracker (and no hazard map: this decision's contacts only);
2. ghost (false-positive) sonar clusters per sweep after each filter stage;
3. latency per vessel per decision on one thread (sync + preprocessing + tracking +
   encoders), p50 / p99 wall and thread CPU time, against references measured in the same
   run: the pipeline before issue #12, the other sonar backend and the classic-width
   ResNet-18 without BatchNorm folding;
4. the shipped encoder bundle's held-out scores and parameter counts;
5. latency of the full pipeline and the pre-#12 one interleaved on the same messages
   (`latency_same_run`): their ratio holds on a loaded machine.

    .venv/bin/python benchmarks/perception.py [--episodes 2] [--steps 60] [--quick]
        [--scenarios simple complex] [--variants full "no hazard map" ...]

Prints a table and writes benchmarks/results/perception.json.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # Open3D and torch on one thread, as on a vessel

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.perception.config import PerceptionConfig  # noqa: E402
from services.perception.encoders import (  # noqa: E402
    EncoderBundleError,
    EncoderConfig,
    load_encoder_bundle,
    parameter_counts,
    random_bundle,
)
from services.perception.evaluate import DetectionScore, ghost_clusters, score_frame  # noqa: E402
from services.perception.pipeline import PerceptionPipeline  # noqa: E402
from services.perception.sonar import process_sweep  # noqa: E402
from services.policy.baselines import make_policy  # noqa: E402
from services.sim.config import make_config  # noqa: E402
from services.sim.core import BatchedSim  # noqa: E402

HELDOUT_SEED = 50_000
"""Default first held-out seed (`--seed`); pretraining never uses seeds from here on."""
WARMUP_STEPS = 3
TARGETS = {"recall": 0.93, "recall_submerged": 0.85, "precision": 0.95, "pos_rmse_m": 1.5, "radius_err_mean_abs_max_m": 0.5, "p99_ms": 20.0}
"""Complex scenario (issue #12): radius_err_mean_abs_max_m bounds |mean signed radius error| per type."""


BEFORE_12 = "before #12 (all five off)"
TIMED = ("full", BEFORE_12)
"""Variants whose latency is measured: the same-run reference for the cost of the new stages."""


def variants(base: PerceptionConfig) -> dict[str, PerceptionConfig]:
    old_ownship = {"ownship_motion_noise_m2_per_s": 0.2, "ownship_trapezoid": False}
    return {
        "full": base,
        "no hazard map": replace(base, use_hazard_map=False),
        "no depth split": replace(base, sonar=replace(base.sonar, use_depth_split=False)),
        "no arc fit": replace(base, sonar=replace(base.sonar, use_arc_fit=False)),
        "no current estimate": replace(base, tracker=replace(base.tracker, use_current=False)),
        "old own-ship filter": replace(base, **old_ownship),
        BEFORE_12: replace(
            base,
            use_hazard_map=False,
            sonar=replace(base.sonar, use_arc_fit=False, use_depth_split=False),
            tracker=replace(base.tracker, use_current=False),
            **old_ownship,
        ),
        "no SOR": replace(base, sonar=replace(base.sonar, use_sor=False)),
        "no DBSCAN": replace(base, sonar=replace(base.sonar, use_dbscan=False)),
        "no tracker": replace(base, use_tracker=False, use_hazard_map=False),  # this decision's contacts only
    }


def run_detection(scenario: str, settings: PerceptionConfig, enc, episodes: int, steps: int, timing: bool, seed: int = HELDOUT_SEED) -> dict:
    """Score every vessel's frames against truth; optionally time each vessel's step."""
    cfg = make_config(scenario)
    score = DetectionScore()
    first_seen_m: list[float] = []  # per (episode, vessel, submerged obstacle): distance when first a token
    lat_ms: list[float] = []
    prep_ms: list[float] = []
    cpu_ms: list[float] = []  # CPU time of this thread: what the step costs without other processes' contention
    forgotten: dict[str, int] = {}
    rejected = 0
    for ep in range(episodes):
        sim = BatchedSim(cfg, batch=1, seed=seed + ep)
        driver = make_policy("boustrophedon", cfg)
        pipes = [PerceptionPipeline(i, cfg.n_usv, cfg, enc, settings) for i in range(cfg.n_usv)]
        seen: set[tuple[int, int]] = set()
        for k in range(steps):
            truth = sim.truth(0)
            msgs = sim.sensor_messages_batch(0)
            for i, p in enumerate(pipes):
                c0, t0 = time.thread_time(), time.perf_counter()
                q = p.prepare(sim.time_s, msgs[i])
                t1 = time.perf_counter()
                feats = enc.encode(q.image_HW3[None], q.cloud_N3[None], q.state_S[None])[0]
                frame = p.finish(q, feats)
                t2, c2 = time.perf_counter(), time.thread_time()
                if timing:
                    lat_ms.append((t2 - t0) * 1e3)
                    prep_ms.append((t1 - t0) * 1e3)
                    cpu_ms.append((c2 - c0) * 1e3)
                if k < WARMUP_STEPS:
                    continue
                s = score_frame(frame, truth)
                score.add(s)
                for j, dist in s.matched:
                    if truth.obstacles[j, 5] > 0.5 and (i, j) not in seen:
                        seen.add((i, j))
                        first_seen_m.append(dist)
            sim.step(driver.act_sim(sim))
        for p in pipes:
            rejected += p.hazards.rejected_nonfinite
            for reason, n in p.hazards.forgotten.items():
                forgotten[reason] = forgotten.get(reason, 0) + n
    out = score.summary()
    out["recall_surface"] = out["surface"]["recall"]
    out["recall_submerged"] = out["submerged"]["recall"]
    out["submerged_first_seen_m"] = {
        "median": float(np.median(first_seen_m)) if first_seen_m else float("nan"),
        "p25": float(np.percentile(first_seen_m, 25)) if first_seen_m else float("nan"),
        "n": len(first_seen_m),
    }
    out["hazard_map"] = {"forgotten": forgotten, "rejected_nonfinite": rejected}
    if timing:
        out["latency_ms"] = {"p50": float(np.percentile(lat_ms, 50)), "p99": float(np.percentile(lat_ms, 99)), "n": len(lat_ms)}
        out["prepare_ms"] = {"p50": float(np.percentile(prep_ms, 50)), "p99": float(np.percentile(prep_ms, 99))}
        out["cpu_ms"] = {"p50": float(np.percentile(cpu_ms, 50)), "p99": float(np.percentile(cpu_ms, 99))}
    return out


def run_latency_pair(scenario: str, settings: dict[str, PerceptionConfig], enc, episodes: int, steps: int, seed: int = HELDOUT_SEED) -> dict:
    """Per-vessel decision latency of several variants on the same messages, interleaved vessel by
    vessel (the order rotating each step), so each sees the same machine load: ratios hold even on
    a busy shared machine where absolute times do not."""
    cfg = make_config(scenario)
    names = list(settings)
    wall: dict[str, list[float]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    for ep in range(episodes):
        sim = BatchedSim(cfg, batch=1, seed=seed + ep)
        driver = make_policy("boustrophedon", cfg)
        pipes = {n: [PerceptionPipeline(i, cfg.n_usv, cfg, enc, st) for i in range(cfg.n_usv)] for n, st in settings.items()}
        for k in range(steps):
            msgs = sim.sensor_messages_batch(0)
            for i in range(cfg.n_usv):
                for r in range(len(names)):
                    n = names[(r + k) % len(names)]
                    c0, t0 = time.thread_time(), time.perf_counter()
                    pipes[n][i].step(sim.time_s, msgs[i])
                    wall[n].append((time.perf_counter() - t0) * 1e3)
                    cpu[n].append((time.thread_time() - c0) * 1e3)
            sim.step(driver.act_sim(sim))

    def pct(xs: list[float]) -> dict:
        return {"p50": float(np.percentile(xs, 50)), "p99": float(np.percentile(xs, 99)), "n": len(xs)}

    return {n: {"wall_ms": pct(wall[n]), "cpu_ms": pct(cpu[n])} for n in names}


def run_ghosts(scenario: str, settings: PerceptionConfig, episodes: int, steps: int) -> dict:
    """Sonar clusters lying on no object, per sweep, after each stage of the chain."""
    cfg = make_config(scenario)
    stages = {
        "grid clusters, no filter": replace(settings.sonar, use_sor=False, use_dbscan=False),
        "SOR only": replace(settings.sonar, use_sor=True, use_dbscan=False),
        "DBSCAN only": replace(settings.sonar, use_sor=False, use_dbscan=True),
        "SOR + DBSCAN": settings.sonar,
    }
    ghosts = dict.fromkeys(stages, 0)
    clusters = dict.fromkeys(stages, 0)
    sweeps = 0
    for ep in range(episodes):
        sim = BatchedSim(cfg, batch=1, seed=HELDOUT_SEED + ep)
        driver = make_policy("boustrophedon", cfg)
        for _ in range(steps):
            truth = sim.truth(0)
            for i in range(cfg.n_usv):
                sonar = sim.sensor_messages(0, i)["sonar"]
                if sonar is None:
                    continue
                sweeps += 1
                me = truth.usv[i]
                for name, sc in stages.items():
                    res = process_sweep(sonar.points, (float(me[0]), float(me[1]), float(me[2])), sc)
                    ghosts[name] += ghost_clusters(res.clusters_world_K3, truth)
                    clusters[name] += len(res.clusters_world_K3)
            sim.step(driver.act_sim(sim))
    return {name: {"ghosts_per_sweep": ghosts[name] / max(sweeps, 1), "clusters_per_sweep": clusters[name] / max(sweeps, 1)} for name in stages} | {"sweeps": sweeps}


def run_sonar_backends(scenario: str, settings: PerceptionConfig, n: int = 60) -> dict:
    """Latency of the sonar chain per backend on the same real sweeps."""
    cfg = make_config(scenario)
    sim = BatchedSim(cfg, batch=1, seed=HELDOUT_SEED)
    driver = make_policy("boustrophedon", cfg)
    sweeps = []
    while len(sweeps) < n:
        truth = sim.truth(0)
        for i in range(cfg.n_usv):
            s = sim.sensor_messages(0, i)["sonar"]
            if s is not None:
                sweeps.append((s.points, tuple(float(v) for v in truth.usv[i, :3])))
        sim.step(driver.act_sim(sim))
    out = {}
    for backend in ("open3d", "numpy"):
        sc = replace(settings.sonar, backend=backend)
        ts = []
        for pts, pose in sweeps[:n]:
            t0 = time.perf_counter()
            process_sweep(pts, pose, sc)
            ts.append((time.perf_counter() - t0) * 1e3)
        out[backend] = {"p50_ms": float(np.percentile(ts, 50)), "p99_ms": float(np.percentile(ts, 99)), "points_p50": float(np.median([len(p) for p, _ in sweeps[:n]]))}
    return out


def run_encoder_latency(enc, reps: int) -> dict:
    """Encoders at batch 1 (one vessel) and batch 8 (a collector's world), one thread; naive references."""
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (8, 64, 64, 3), dtype=np.uint8)
    pts = rng.normal(0, 20, (8, 1024, 3)).astype(np.float32)
    st = rng.normal(0, 1, (8, 12)).astype(np.float32)

    def timeit(fn) -> dict:
        for _ in range(5):
            fn()
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            ts.append((time.perf_counter() - t0) * 1e3)
        return {"p50_ms": float(np.percentile(ts, 50)), "p99_ms": float(np.percentile(ts, 99))}

    out = {
        "shipped, batch 1": timeit(lambda: enc.encode(img[:1], pts[:1], st[:1])),
        "shipped, batch 8 (per vessel = /8)": timeit(lambda: enc.encode(img, pts, st)),
    }
    other = replace(enc, runtime_name="torch" if enc.runtime_name == "numpy" else "numpy", runtime=None)
    out[f"same weights, {other.runtime_name} runtime, batch 1"] = timeit(lambda: other.encode(img[:1], pts[:1], st[:1]))
    plain = enc.model  # BatchNorm not folded, NCHW: the straightforward way

    def plain_call(model, b):
        with torch.inference_mode():
            model(torch.from_numpy(img[:b]), torch.from_numpy(pts[:b]), torch.from_numpy(st[:b]))

    out["naive: same weights, BN not folded"] = timeit(lambda: plain_call(plain, 1))
    wide = random_bundle(0, EncoderConfig(resnet_width=64))
    out["naive: classic ResNet-18 width 64, BN not folded"] = timeit(lambda: plain_call(wide.model, 1))
    out["classic ResNet-18 width 64, BN folded"] = timeit(lambda: wide.encode(img[:1], pts[:1], st[:1]))
    out["params_classic_width64"] = parameter_counts(wide.model)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=2, help="held-out episodes per scenario")
    ap.add_argument("--steps", type=int, default=60, help="decision steps per episode")
    ap.add_argument("--reps", type=int, default=200, help="encoder latency repetitions")
    ap.add_argument("--quick", action="store_true", help="1 episode of 20 steps, few repetitions (smoke run)")
    ap.add_argument("--seed", type=int, default=HELDOUT_SEED, help="first held-out seed of the detection runs (episode e uses seed + e)")
    ap.add_argument("--scenarios", nargs="+", default=["simple", "complex"], choices=["simple", "complex"], help="scenarios to run")
    ap.add_argument("--variants", nargs="+", default=None, help="detection variants to run (default: all); 'full' is always run")
    ap.add_argument("--no-extras", action="store_true", help="skip ghosts, sonar backends, encoder latency and the other-backend row")
    ap.add_argument("--encoder-runtime", default="numpy", choices=("numpy", "torch"),
                    help="encoder runtime of the measured pipeline: numpy is what a vessel's perception process runs (no torch)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "perception.json")
    args = ap.parse_args(argv)
    if args.quick:
        args.episodes, args.steps, args.reps = 1, 20, 30
    torch.set_num_threads(1)
    try:
        enc = load_encoder_bundle(runtime=args.encoder_runtime)
        bundle_note = f"shipped bundle, {args.encoder_runtime} runtime"
    except EncoderBundleError as exc:
        enc, bundle_note = random_bundle(), f"untrained encoders ({exc})"
    result: dict = {
        "machine": {"python": platform.python_version(), "torch": torch.__version__, "cpu": platform.processor() or platform.machine(), "threads": 1},
        "encoders": {"feature_spec": enc.spec.id, "dims": enc.spec.dims, "note": bundle_note, "parameters": parameter_counts(enc.model), "heldout": enc.card.get("heldout"), "recipe": enc.card.get("recipe")},
        "load_average_at_start": os.getloadavg(),
        "setup": {"episodes": args.episodes, "steps": args.steps, "heldout_seed": args.seed, "driver": "boustrophedon baseline", "warmup_steps": WARMUP_STEPS, "scenarios": args.scenarios},
        "targets_complex": TARGETS,
        "scenarios": {},
    }
    t_start = time.time()
    for scenario in args.scenarios:
        cfg = make_config(scenario)
        base = PerceptionConfig.from_scenario(cfg)
        all_variants = variants(base)
        unknown = set(args.variants or ()) - set(all_variants)
        if unknown:
            ap.error(f"unknown variants {sorted(unknown)}; choose from {list(all_variants)}")
        rows = {}
        for name, settings in all_variants.items():
            if name == "full" or args.variants is None or name in args.variants:
                rows[name] = run_detection(scenario, settings, enc, args.episodes, args.steps, timing=name in TIMED, seed=args.seed)
        result["scenarios"][scenario] = {"detection": rows}
        if not args.no_extras:
            naive = replace(base, sonar=replace(base.sonar, backend="numpy" if base.sonar.backend == "open3d" else "open3d"))
            rows["full, other sonar backend (" + naive.sonar.backend + ")"] = run_detection(scenario, naive, enc, args.episodes, args.steps, timing=True, seed=args.seed)
            result["scenarios"][scenario]["ghosts"] = run_ghosts(scenario, base, args.episodes, args.steps)
            result["scenarios"][scenario]["sonar_backends"] = run_sonar_backends(scenario, base)
            pair = {name: all_variants[name] for name in TIMED}
            result["scenarios"][scenario]["latency_same_run"] = run_latency_pair(scenario, pair, enc, 1, args.steps, seed=args.seed)
    if not args.no_extras:
        result["encoder_latency"] = run_encoder_latency(enc, args.reps)
    result["load_average_at_end"] = os.getloadavg()
    result["wall_s"] = round(time.time() - t_start, 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print_table(result)
    print(f"\nwrote {args.out}")
    return 0


def print_table(r: dict) -> None:
    print(f"encoders {r['encoders']['feature_spec']} ({r['encoders']['note']}), params {r['encoders']['parameters']}")
    nan = float("nan")
    for scen, s in r["scenarios"].items():
        print(f"\n== {scen}: obstacles within 30 m vs truth ({r['setup']['episodes']} held-out episodes x {r['setup']['steps']} steps)")
        print(f"{'variant':34s} {'recall':>6s} {'prec':>6s} {'posRMSE':>7s} {'velRMSE':>7s} {'surf':>6s} {'subm':>6s} {'rErrS':>6s} {'|rErrS|':>7s} {'rErrU':>6s} {'|rErrU|':>7s} {'1stU':>5s} {'type':>6s} {'mateR':>6s} {'mateP':>6s} {'p50ms':>6s} {'p99ms':>6s} {'cpu50':>6s} {'cpu99':>6s}")
        for name, d in s["detection"].items():
            lat, cpu = d.get("latency_ms", {}), d.get("cpu_ms", {})
            su, sb = d["surface"], d["submerged"]
            print(
                f"{name:34s} {d['recall']:6.3f} {d['precision']:6.3f} {d['pos_rmse_m']:7.2f} {d['vel_rmse_ms']:7.2f} {d['recall_surface']:6.3f} {d['recall_submerged']:6.3f}"
                f" {su['radius_err_mean_m']:6.2f} {su['radius_err_abs_m']:7.2f} {sb['radius_err_mean_m']:6.2f} {sb['radius_err_abs_m']:7.2f} {d['submerged_first_seen_m']['median']:5.1f}"
                f" {d['type_accuracy']:6.3f} {d['teammate_recall']:6.3f} {d['teammate_precision']:6.3f} {lat.get('p50', nan):6.2f} {lat.get('p99', nan):6.2f} {cpu.get('p50', nan):6.2f} {cpu.get('p99', nan):6.2f}"
            )
        print("(rErrS/rErrU: mean signed radius error of surface/submerged tokens, m; |…|: mean absolute; 1stU: median range (m) at which a submerged")
        print(" obstacle first becomes a token; p50ms/p99ms: wall time per vessel per decision, one thread; cpu50/cpu99: that thread's CPU time)")
        if "ghosts" in s:
            print(f"ghost sonar clusters per sweep ({s['ghosts']['sweeps']} sweeps):")
            for name, g in s["ghosts"].items():
                if name != "sweeps":
                    print(f"  {name:28s} ghosts {g['ghosts_per_sweep']:.3f}   clusters {g['clusters_per_sweep']:.2f}")
        if "sonar_backends" in s:
            print("sonar chain latency: " + ", ".join(f"{b} p50 {v['p50_ms']:.2f} / p99 {v['p99_ms']:.2f} ms" for b, v in s["sonar_backends"].items()))
        if "latency_same_run" in s:
            print("latency per vessel per decision, variants interleaved on the same messages (1 episode):")
            for name, v in s["latency_same_run"].items():
                w, c = v["wall_ms"], v["cpu_ms"]
                print(f"  {name:34s} wall p50 {w['p50']:6.2f} p99 {w['p99']:6.2f}   cpu p50 {c['p50']:6.2f} p99 {c['p99']:6.2f} ms")
    if "encoder_latency" in r:
        print("\n== encoders, one thread")
        for name, v in r["encoder_latency"].items():
            if isinstance(v, dict) and "p50_ms" in v:
                print(f"  {name:50s} p50 {v['p50_ms']:6.2f}  p99 {v['p99_ms']:6.2f} ms")
    h = r["encoders"].get("heldout")
    if h:
        print("held-out pretraining scores: " + ", ".join(f"{k}={v:.3f}" for k, v in h.items()))
    print(f"load average: start {tuple(round(x, 1) for x in r['load_average_at_start'])}, end {tuple(round(x, 1) for x in r.get('load_average_at_end', ()))}")


if __name__ == "__main__":
    sys.exit(main())
