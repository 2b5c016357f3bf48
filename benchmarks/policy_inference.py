"""Per-decision latency of the policy (entity frame → Action) on one CPU thread, every variant.

Measures, with `torch.set_num_threads(1)`:
1. every agent variant through the real `Decider` (TRG, network, argmax, safety shield on):
   batch 1 and batch 8, p50 / p99, and parameter counts; the `mlp` (QMIX) agent is the
   in-run baseline the paper compares against (QMIX 0.8 ms, GGT 4.5 ms on an RTX 4090);
2. the full learned stack: perception's frozen encoders (camera 64×64, sonar 1024 points,
   state) + Decider, if `services.perception.encoders` is importable;
3. runtimes for GGT: eager fp32, torch dynamic INT8, ONNX Runtime fp32 and INT8, with argmax
   agreement and max |ΔQ| against eager fp32.

    .venv/bin/python benchmarks/policy_inference.py [--reps 300] [--quick]
    .venv/bin/python benchmarks/policy_inference.py --shield-only --shield-steps 200   # 4. below

5. INT8 recipes on the trained `ggt-qmix-complex` bundle (`services/policy/int8.py`): calibration
   frames from real complex episodes (sim + perception, ε-greedy), agreement on held-out
   episodes of other seeds (thousands of frames, each run at batch 1 as deployed; ties =
   frames whose top-2 fp32 Q-values lie within 1e-3), and latency per decision (batch 1, one
   thread) beside fp32 torch and fp32 ONNX Runtime measured in the same run. `--int8-only`
   runs just this section and keeps the other sections of the JSON from the last run.

4. (opt-in, `--shield-steps N`) the safety shield's effect on collisions in the real sim with
   real perception: the same seeded worlds driven by a baseline through the Decider with the
   shield off and on (paired), collisions and coverage per episode; written to
   benchmarks/results/policy_inference_shield.json.

Prints a table and writes benchmarks/results/policy_inference.json. Weights: the latest
trained `ggt` bundle in models/ if one fits the encoders' feature spec, else untrained
(latency does not depend on the weights; agreement does, and the JSON says which was used).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol.messages import GLOBAL_CHANNELS, GLOBAL_SIZE, N_KIN, N_TOKENS, NAV_COLUMNS, EntityFrame, TokenType  # noqa: E402
from services.policy.bundle import BundleError, LoadedBundle, Registry  # noqa: E402
from services.policy.decide import Decider, LearnedPolicy  # noqa: E402
from services.policy.model import VARIANTS, AgentConfig, build_agent, count_parameters, frames_to_batch  # noqa: E402

PAPER_MS = {"mlp": 0.8, "ggt": 4.5}
"""Per-agent decision time in the paper (RTX 4090): QMIX ≈0.6 M params, TransQMIX/GGT ≈13.5 M incl. ResNet-18."""
TARGET_MS = 4.5
AGREEMENT_MIN = 0.99
"""A faster runtime only counts if its greedy action matches eager fp32 this often."""
OUT = ROOT / "benchmarks" / "results" / "policy_inference.json"
OUT_SHIELD = ROOT / "benchmarks" / "results" / "policy_inference_shield.json"


def shield_effect(policies: list[str], scenario: str, worlds: int, steps: int, seed: int) -> dict:
    """Collisions and coverage per episode with the shield off vs on, same seeded worlds (paired)."""
    from services.perception.encoders import random_bundle
    from services.perception.pipeline import BatchedPerception
    from services.policy.baselines import make_policy
    from services.policy.decide import BaselinePolicy, DeciderConfig
    from services.policy.shield import ShieldConfig
    from services.sim.config import make_config
    from services.sim.core import BatchedSim

    cfg = make_config(scenario)
    enc = random_bundle()  # features are not read by the baselines; tracks (kinematics) are
    out: dict = {"scenario": scenario, "worlds": worlds, "steps": steps, "seed": seed, "policies": {}}
    print(f"\nsafety shield in the sim ({scenario}, {worlds} worlds x {steps} steps, seed {seed}, real perception tracks)")
    print(f"{'policy':<14} {'shield':<6} {'collisions/ep':>14} {'coverage':>9} {'vetoes/ep':>10} {'failsafe/ep':>12}")
    for name in policies:
        rows = {}
        for on in (False, True):
            sim = BatchedSim(cfg, batch=worlds, seed=seed, sensors=True)
            per = BatchedPerception(n_usv=sim.n_usv, batch=worlds, cfg=cfg, encoders=enc)
            shield = ShieldConfig.from_scenario(cfg, enabled=on)
            deciders = [Decider(BaselinePolicy(name, make_policy(name, cfg, 1, seed + b)), DeciderConfig(shield=shield)) for b in range(worlds)]
            n = sim.n_usv
            for _ in range(steps):
                msgs = [m for b in range(worlds) for m in sim.sensor_messages_batch(b)]
                frames = per.step(sim.time_s, msgs)
                acts = np.array([[a.action for a in deciders[b].decide_batch(frames[b * n : (b + 1) * n])] for b in range(worlds)], np.int64)
                sim.step(acts)
            m = [sim.episode_metrics(b) for b in range(worlds)]
            rows["on" if on else "off"] = {
                "collisions_per_episode": [x["collisions"] for x in m],
                "coverage_rate": [x["coverage_rate"] for x in m],
                "vetoes_per_episode": [d.counters["shield_vetoes"] for d in deciders],
                "failsafe_per_episode": [d.counters["failsafe"] for d in deciders],
            }
            r = rows["on" if on else "off"]
            print(f"{name:<14} {'on' if on else 'off':<6} {np.mean(r['collisions_per_episode']):>14.2f} {np.mean(r['coverage_rate']):>9.3f} "
                  f"{np.mean(r['vetoes_per_episode']):>10.1f} {np.mean(r['failsafe_per_episode']):>12.1f}   per world: {r['collisions_per_episode']}")
        rows["shield_config"] = dataclasses.asdict(ShieldConfig.from_scenario(cfg))
        rows["measured_unix_s"] = time.time()
        out["policies"][name] = rows
    return out


def synthetic_frames(n: int, dims: dict[str, int], spec: str, seed: int = 0) -> list[EntityFrame]:
    """Worst-case frames: all 16 tokens valid (5 teammates, 10 obstacles within 30 m), moving, mixed crop."""
    rng = np.random.default_rng(seed)
    frames = []
    width = sum(dims.values())
    for i in range(n):
        kin = np.zeros((N_TOKENS, N_KIN), np.float32)
        own_v = rng.uniform(-2.5, 2.5, 2)
        kin[0] = (0, 0, *own_v, 2.0, TokenType.SELF, 1)
        types = np.array([TokenType.SELF] + [TokenType.TEAMMATE] * 5 + [TokenType.OBSTACLE_SURFACE] * 6 + [TokenType.OBSTACLE_SUBMERGED] * 4, np.uint8)
        r = rng.uniform(4, 30, N_TOKENS - 1)
        a = rng.uniform(-np.pi, np.pi, N_TOKENS - 1)
        kin[1:, 0], kin[1:, 1] = r * np.cos(a), r * np.sin(a)
        kin[1:, 2:4] = rng.uniform(-3, 3, (N_TOKENS - 1, 2))
        kin[1:, 4] = np.where(types[1:] == TokenType.TEAMMATE, 2.0, rng.uniform(3, 8, N_TOKENS - 1))
        kin[1:, 5] = types[1:]
        kin[1:, 6] = rng.uniform(0.5, 1, N_TOKENS - 1)
        nav = np.zeros(len(NAV_COLUMNS), np.float32)
        nav[:2], nav[4:6], nav[6] = rng.uniform(20, 280, 2), own_v, 0.8
        frames.append(
            EntityFrame(
                usv=i % 8,
                seq=i,
                stamp_s=2.0 * i,
                feature_spec=spec,
                flags=0,
                features=rng.standard_normal(width).astype(np.float32),
                kinematics=kin,
                mask=np.ones(N_TOKENS, bool),
                types=types,
                nav=nav,
                coverage_crop=rng.choice([0.0, 1.0, -1.0], p=[0.5, 0.4, 0.1], size=(16, 16)).astype(np.float32),
                stream_stamps_s=np.full(4, 2.0 * i),
                coverage_global=rng.random((GLOBAL_CHANNELS, GLOBAL_SIZE, GLOBAL_SIZE)).astype(np.float32),
            )
        )
    return frames


class Timing(np.ndarray):
    """Wall-clock ms per call (the array) with the thread's CPU ms per call in `.cpu`."""

    cpu: np.ndarray


def timed(fn, reps: int, warmup: int = 20) -> Timing:
    """Wall and thread-CPU time of each call in ms (CPU time excludes time the core was lent to others)."""
    for _ in range(warmup):
        fn()
    wall, cpu = np.empty(reps), np.empty(reps)
    for k in range(reps):
        c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
        fn()
        wall[k], cpu[k] = (time.perf_counter_ns() - t0) / 1e6, (time.thread_time_ns() - c0) / 1e6
    out = wall.view(Timing)
    out.cpu = cpu
    return out


def pcts(ms: Timing, per: int = 1) -> dict[str, float]:
    return {
        "p50_ms": float(np.percentile(np.asarray(ms), 50) / per),
        "p99_ms": float(np.percentile(np.asarray(ms), 99) / per),
        "cpu_p50_ms": float(np.percentile(ms.cpu, 50) / per),
        "cpu_p99_ms": float(np.percentile(ms.cpu, 99) / per),
    }


def cell(p: dict[str, float]) -> str:
    """`p50/p99 (cpu p50)` in ms, 22 characters."""
    return f"{p['p50_ms']:6.2f}/{p['p99_ms']:6.2f} ({p['cpu_p50_ms']:5.2f})"


def load_encoders():
    """Perception's shipped encoder bundle, else untrained encoders of the same architecture; None without perception."""
    try:
        from services.perception.encoders import EncoderBundleError, load_encoder_bundle, random_bundle
    except ImportError:
        return None, "services.perception.encoders not importable"
    try:
        return load_encoder_bundle(), "shipped encoder bundle"
    except (EncoderBundleError, FileNotFoundError, OSError):
        return random_bundle(), "untrained encoders (no shipped bundle yet; same architecture and cost)"


def encoders_onnx_session(enc):
    """Perception's inference encoders exported to ONNX Runtime (1 thread); (session, max |Δfeature| vs eager)."""
    import io
    import warnings

    from services.policy import onnx_runtime

    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (4, 64, 64, 3), dtype=np.uint8)
    pts = rng.normal(0, 15, (4, 1024, 3)).astype(np.float32)
    state = rng.normal(0, 1, (4, 12)).astype(np.float32)
    ref = enc.encode(img, pts, state)  # builds enc.runtime (BatchNorm folded)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            enc.runtime, (torch.from_numpy(img), torch.from_numpy(pts), torch.from_numpy(state)), buf, dynamo=False,
            input_names=["img", "pts", "state"], output_names=["f"], dynamic_axes={k: {0: "B"} for k in ("img", "pts", "state", "f")}, opset_version=17,
        )
    sess = onnx_runtime.session(buf.getvalue())
    out = sess.run(["f"], {"img": img, "pts": pts, "state": state})[0]
    return sess, float(np.abs(out - ref).max())


def trained_ggt(spec: str, dims: dict[str, int]) -> tuple[torch.nn.Module, str]:
    reg = Registry()
    try:
        rows = [r for r in reg.list() if r["variant"] == "ggt" and r["feature_spec"] == spec]
        if rows:
            b = reg.load(f"{rows[-1]['name']}@{rows[-1]['version']}", expect_feature_spec=spec)
            return b.agent, b.ref
    except BundleError:
        pass
    torch.manual_seed(0)
    return build_agent("ggt", AgentConfig(feature_dims=dims, feature_spec=spec)).eval(), "untrained (seed 0)"


def decider_for(agent: torch.nn.Module, name: str) -> Decider:
    header = {"feature_spec": agent.cfg.feature_spec}
    return Decider(LearnedPolicy(LoadedBundle(ref=name, agent=agent, header=header, path=Path("-"))))


INT8_BUNDLE = "ggt-qmix-complex@latest"
CALIBRATION_SEED = 100
HELD_OUT_SEED = 3000
"""Held-out episodes for the INT8 table; the recipes were chosen on seed 2000, so these are unseen."""


def int8_recipes(reps: int, held_worlds: int, held_steps: int, cal_worlds: int, cal_steps: int, recipes: list[str]) -> dict:
    """Agreement (held-out real frames, batch 1) and per-decision latency of every INT8 recipe vs fp32."""
    from services.policy import int8, onnx_runtime

    bundle = Registry().load(INT8_BUNDLE)
    t0 = time.time()
    cal = int8.collect_frames(bundle.agent, int8.FrameSource(seed=CALIBRATION_SEED, worlds=cal_worlds, steps=cal_steps))
    held = int8.collect_frames(bundle.agent, int8.FrameSource(seed=HELD_OUT_SEED, worlds=held_worlds, steps=held_steps))
    frames_s = time.time() - t0
    with torch.inference_mode():
        q_ref = bundle.agent(held.batch()).numpy()
    n_lat = min(len(held), max(reps, 100))
    singles = [held.feed(slice(i, i + 1)) for i in range(n_lat)]
    batches = [held.batch(slice(i, i + 1)) for i in range(n_lat)]

    def latency(fn) -> dict[str, float]:
        k = iter(range(10**9))
        return pcts(timed(lambda: fn(next(k) % n_lat), n_lat))

    out: dict = {
        "bundle": bundle.ref,
        "calibration": {"frames": len(cal), **cal.source},
        "held_out": {"frames": len(held), **held.source},
        "frames_wall_s": frames_s,
        "tie_eps": int8.TIE_EPS,
        "rows": {},
    }
    print(f"\nINT8 on {bundle.ref}: calibration {len(cal)} real frames (complex, seed {CALIBRATION_SEED}), "
          f"held-out {len(held)} frames (seeds {HELD_OUT_SEED}..{HELD_OUT_SEED + held_worlds - 1}), run at batch 1; "
          f"latency per decision, batch 1, one thread, over {n_lat} different frames")
    print(f"{'recipe':<34} {'forward b1 (ms)':<22}  {'argmax agree':>12} {'disagree':>8} {'of which ties':>13} {'max |dQ|':>9}  quantise s")

    def report(name: str, lat: dict, q: np.ndarray, doc: str, quantise_s: float | None = None) -> None:
        row = {"forward_b1": lat, **int8.agreement(q_ref, q), "doc": doc}
        if quantise_s is not None:
            row["quantise_s"] = quantise_s
        out["rows"][name] = row
        qs = f"{quantise_s:9.1f}" if quantise_s is not None else f"{'-':>9}"
        print(f"{name:<34} {cell(lat)}  {row['argmax_agreement'] * 100:>11.2f}% {row['disagreements']:>8} "
              f"{row['tie_disagreements']:>4} of {row['ties']:<5} {row['max_abs_dq']:>9.2e}  {qs}")

    def torch_fwd(i):
        with torch.inference_mode():
            return bundle.agent(batches[i])

    report("fp32 torch", latency(torch_fwd), q_ref, "eager PyTorch, the reference")
    fp32 = onnx_runtime.export_onnx(bundle.agent)
    sess = onnx_runtime.session(fp32)
    report("fp32 ORT", latency(lambda i, s=sess: s.run(["q"], singles[i])), int8.q_values(sess, held), "ONNX Runtime fp32")
    for name in recipes:
        t1 = time.time()
        try:
            model = int8.quantize(fp32, name, cal)
        except Exception as exc:  # noqa: BLE001 - a recipe ORT cannot build is a result to report
            out["rows"][name] = {"error": f"{type(exc).__name__}: {exc}"}
            print(f"{name:<34} failed: {type(exc).__name__}: {exc}")
            continue
        quantise_s = time.time() - t1
        sess = onnx_runtime.session(model)
        report(name, latency(lambda i, s=sess: s.run(["q"], singles[i])), int8.q_values(sess, held), int8.RECIPES[name].doc, quantise_s)
    ok = {k: r for k, r in out["rows"].items() if "error" not in r and k not in ("fp32 torch", "fp32 ORT") and r["argmax_agreement"] >= AGREEMENT_MIN}
    best = min(ok, key=lambda k: ok[k]["forward_b1"]["p50_ms"]) if ok else None
    out["summary"] = {
        "agreement_min": AGREEMENT_MIN,
        "default_recipe": int8.DEFAULT_RECIPE,
        "default_meets": out["rows"].get(int8.DEFAULT_RECIPE, {}).get("argmax_agreement", 0.0) >= AGREEMENT_MIN,
        "fastest_agreeing": best,
        "fp32_ort_p50_ms": out["rows"]["fp32 ORT"]["forward_b1"]["p50_ms"],
    }
    d = out["rows"].get(int8.DEFAULT_RECIPE)
    if d and "error" not in d:
        print(f"default recipe {int8.DEFAULT_RECIPE}: {d['argmax_agreement'] * 100:.2f} % agreement "
              f"({'meets' if out['summary']['default_meets'] else 'MISSES'} {AGREEMENT_MIN:.0%}), "
              f"{d['forward_b1']['p50_ms']:.3f} ms p50 vs fp32 ORT {out['summary']['fp32_ort_p50_ms']:.3f} ms")
    out["measured_unix_s"] = time.time()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=300, help="timed calls per measurement (batch 8 uses a third)")
    ap.add_argument("--quick", action="store_true", help="few reps, for a smoke run")
    ap.add_argument("--agree-frames", type=int, default=2000, help="frames for the argmax-agreement check")
    ap.add_argument("--shield-steps", type=int, default=0, help="also measure the shield in the sim for this many steps per episode (0 = skip)")
    ap.add_argument("--shield-worlds", type=int, default=2, help="seeded worlds (episodes) per shield condition")
    ap.add_argument("--shield-policies", default="random,boustrophedon", help="baselines driven through the Decider for the shield measurement")
    ap.add_argument("--shield-only", action="store_true", help="only the shield measurement")
    ap.add_argument("--int8-only", action="store_true", help="only the INT8 recipes (section 5); other sections kept from the last JSON")
    ap.add_argument("--int8-held-worlds", type=int, default=3, help="held-out episodes for INT8 agreement")
    ap.add_argument("--int8-held-steps", type=int, default=150, help="steps per held-out episode (frames = worlds x steps x 8 vessels)")
    ap.add_argument("--int8-cal-worlds", type=int, default=2, help="calibration episodes")
    ap.add_argument("--int8-cal-steps", type=int, default=64, help="steps per calibration episode")
    ap.add_argument("--int8-recipes", default="", help="comma-separated recipe names (default: all of services.policy.int8.RECIPES)")
    args = ap.parse_args(argv)
    if args.int8_only:
        from services.policy.int8 import RECIPES

        torch.set_num_threads(1)
        res = int8_recipes(30 if args.quick else args.reps, args.int8_held_worlds, args.int8_held_steps, args.int8_cal_worlds, args.int8_cal_steps,
                           args.int8_recipes.split(",") if args.int8_recipes else list(RECIPES))
        old = json.loads(OUT.read_text()) if OUT.exists() else {}
        old["int8"] = res
        OUT.parent.mkdir(parents=True, exist_ok=True)
        OUT.write_text(json.dumps(old, indent=2) + "\n")
        print(f"wrote {OUT.relative_to(ROOT)} (int8 section)")
        return 0
    if args.shield_steps or args.shield_only:
        torch.set_num_threads(1)
        res = shield_effect(args.shield_policies.split(","), "complex", args.shield_worlds, args.shield_steps or 200, seed=11)
        if OUT_SHIELD.exists():  # keep other policies measured on the same worlds by an earlier run
            old = json.loads(OUT_SHIELD.read_text())
            if all(old.get(k) == res[k] for k in ("scenario", "worlds", "steps", "seed")):
                res["policies"] = {**old.get("policies", {}), **res["policies"]}
        OUT_SHIELD.parent.mkdir(parents=True, exist_ok=True)
        OUT_SHIELD.write_text(json.dumps(res, indent=2) + "\n")
        print(f"wrote {OUT_SHIELD.relative_to(ROOT)}")
        if args.shield_only:
            return 0
    reps = 30 if args.quick else args.reps
    torch.set_num_threads(1)
    torch.manual_seed(0)

    enc, enc_note = load_encoders()
    dims = dict(enc.spec.dims) if enc is not None else AgentConfig().feature_dims
    spec = enc.spec.id if enc is not None else "bench-spec"
    frames = synthetic_frames(64, dims, spec)
    b1 = frames[:1]
    b8 = frames[:8]
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (8, 64, 64, 3), dtype=np.uint8)
    pts = rng.normal(0, 15, (8, 1024, 3)).astype(np.float32)
    state = rng.normal(0, 1, (8, 12)).astype(np.float32)

    result: dict = {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "loadavg_start": os.getloadavg(),
            "cores": os.cpu_count(),
        },
        "feature_dims": dims,
        "encoders": enc_note,
        "paper_ms": PAPER_MS,
        "target_ms": TARGET_MS,
        "variants": {},
        "full_stack": {},
        "runtimes": {},
    }

    # ---- 1. every variant through the Decider (shield on) ----------------------------
    print(f"one CPU thread; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; feature dims {dims}")
    print("times in ms: wall p50/p99 (thread CPU p50); b8/dec = one batch-8 call divided by 8")
    print(f"\n{'variant':<12} {'params':>9}  {'forward b1':<22}  {'decide b1':<22}  {'decide b8/dec':<22}  {'b8 call':<22}")
    for v in VARIANTS:
        torch.manual_seed(0)
        agent = build_agent(v, AgentConfig(feature_dims=dims, feature_spec=spec)).eval()
        d = decider_for(agent, f"{v}@bench")
        batch1 = frames_to_batch(b1)
        with torch.inference_mode():
            fwd = timed(lambda a=agent, b=batch1: a(b), reps)
        one = timed(lambda d=d: d.decide(b1[0]), reps)
        eight = timed(lambda d=d: d.decide_batch(b8), max(10, reps // 3))
        row = {
            "params": count_parameters(agent),
            "forward_b1": pcts(fwd),
            "decide_b1": pcts(one),
            "decide_b8_per_decision": pcts(eight, per=8),
            "decide_b8_call": pcts(eight),
        }
        result["variants"][v] = row
        print(f"{v:<12} {row['params']:>9,}  {cell(row['forward_b1'])}  {cell(row['decide_b1'])}  {cell(row['decide_b8_per_decision'])}  {cell(row['decide_b8_call'])}")

    # ---- 2. full stack: encoders + Decider --------------------------------------------
    if enc is not None:
        enc_params = sum(p.numel() for p in enc.model.parameters())
        result["full_stack"]["encoder_params"] = enc_params
        enc1 = timed(lambda: enc.encode(img[:1], pts[:1], state[:1]), reps)
        enc8 = timed(lambda: enc.encode(img, pts, state), max(10, reps // 3))
        result["full_stack"]["encoders_b1"] = pcts(enc1)
        result["full_stack"]["encoders_b8_per_decision"] = pcts(enc8, per=8)
        print(f"\nfull stack = perception encoders ({enc_note}; {enc_params:,} params) + Decider")
        print(f"{'stack':<20} {'params':>10}  {'b1':<22}  {'b8/dec':<22}")
        print(f"{'encoders alone':<20} {enc_params:>10,}  {cell(pcts(enc1))}  {cell(pcts(enc8, per=8))}")
        for v in ("mlp", "ggt"):
            torch.manual_seed(0)
            agent = build_agent(v, AgentConfig(feature_dims=dims, feature_spec=spec)).eval()
            d = decider_for(agent, f"{v}@bench")

            def stack(n, d=d):
                feats = enc.encode(img[:n], pts[:n], state[:n])
                fr = b8[:n]
                for k in range(n):
                    fr[k].features = feats[k]
                return d.decide_batch(fr)

            s1 = timed(lambda s=stack: s(1), reps)
            s8 = timed(lambda s=stack: s(8), max(10, reps // 3))
            row = {"params": enc_params + count_parameters(agent), "b1": pcts(s1), "b8_per_decision": pcts(s8, per=8)}
            result["full_stack"][v] = row
            print(f"{'encoders + ' + v:<20} {row['params']:>10,}  {cell(row['b1'])}  {cell(row['b8_per_decision'])}")
    else:
        print(f"\nfull stack not measured: {enc_note}; the numbers above are the policy alone")

    # ---- 3. runtimes for GGT ------------------------------------------------------------
    agent, source = trained_ggt(spec, dims)
    result["runtimes"]["weights"] = source
    agree_frames = synthetic_frames(args.agree_frames if not args.quick else 200, dims, spec, seed=7)
    agree_batch = frames_to_batch(agree_frames)
    with torch.inference_mode():
        q_ref = agent(agree_batch).numpy()
    runtimes: dict[str, object] = {"eager fp32": agent}
    try:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch.ao.quantization is deprecated in favour of torchao (not installed)
            from torch.ao.quantization import quantize_dynamic

            runtimes["torch dynamic int8"] = quantize_dynamic(agent, {torch.nn.Linear}, dtype=torch.qint8)
    except (ImportError, RuntimeError, AssertionError) as exc:
        result["runtimes"]["torch dynamic int8"] = {"error": str(exc)}
    try:
        from services.policy import onnx_runtime

        fp32 = onnx_runtime.export_onnx(agent)
        runtimes["onnxruntime fp32"] = onnx_runtime.session(fp32)
        runtimes["onnxruntime int8"] = onnx_runtime.session(onnx_runtime.quantize_int8(fp32))
    except Exception as exc:  # noqa: BLE001 - any export/runtime failure is a result to report, not a crash
        result["runtimes"]["onnxruntime"] = {"error": f"{type(exc).__name__}: {exc}"}

    enc_sess = None
    if enc is not None:
        try:
            enc_sess, enc_dq = encoders_onnx_session(enc)
            result["runtimes"]["encoders_onnx_max_abs_dfeature"] = enc_dq
        except Exception as exc:  # noqa: BLE001 - reported, not fatal
            result["runtimes"]["encoders_onnx"] = {"error": f"{type(exc).__name__}: {exc}"}

    print(f"\nGGT runtimes (weights: {source}); agreement against eager fp32 on {len(agree_frames)} frames; "
          "full stack = eager encoders, or ONNX Runtime encoders where the row says so")
    print(f"{'runtime':<34} {'forward b1':<22}  {'decide b1':<22}  {'full stack b1':<22}  {'argmax agree':>12} {'max |dQ|':>9}")
    for name, rt in runtimes.items():
        if isinstance(rt, torch.nn.Module):
            def q_of(batch, rt=rt):
                with torch.inference_mode():
                    return rt(batch).numpy()

            d = decider_for(rt, "ggt@" + name.replace(" ", "-"))
        else:
            def q_of(batch, rt=rt):
                return onnx_runtime.run(rt, batch)

            d = Decider(onnx_runtime.OnnxPolicy("ggt@" + name.replace(" ", "-"), spec, sum(dims.values()), rt))
        batch1 = frames_to_batch(b1)
        fwd = timed(lambda q=q_of, b=batch1: q(b), reps)
        dec = timed(lambda d=d: d.decide(b1[0]), reps)
        row = {"forward_b1": pcts(fwd), "decide_b1": pcts(dec)}
        q = q_of(agree_batch)
        row["argmax_agreement"] = float((q.argmax(-1) == q_ref.argmax(-1)).mean())
        row["max_abs_dq"] = float(np.abs(q - q_ref).max())
        encoders = [("", None)] if enc is None else [("", "eager")] + ([(" + ORT encoders", "ort")] if enc_sess is not None and not isinstance(rt, torch.nn.Module) else [])
        for suffix, how in encoders:
            out = dict(row)
            if how is not None:
                def full(d=d, how=how):
                    if how == "eager":
                        b1[0].features = enc.encode(img[:1], pts[:1], state[:1])[0]
                    else:
                        b1[0].features = enc_sess.run(["f"], {"img": img[:1], "pts": pts[:1], "state": state[:1]})[0][0]
                    return d.decide(b1[0])

                out["full_stack_b1"] = pcts(timed(full, reps))
            result["runtimes"][name + suffix] = out
            full_s = cell(out["full_stack_b1"]) if "full_stack_b1" in out else f"{'-':<22}"
            print(f"{name + suffix:<34} {cell(out['forward_b1'])}  {cell(out['decide_b1'])}  {full_s}  {out['argmax_agreement'] * 100:>11.2f}% {out['max_abs_dq']:>9.2e}")

    # ---- 4. against the paper and the target -------------------------------------------
    v = result["variants"]
    ratio_here = v["ggt"]["decide_b1"]["p50_ms"] / v["mlp"]["decide_b1"]["p50_ms"]
    best_full = None
    if enc is not None:
        cands = {
            k: r["full_stack_b1"]
            for k, r in result["runtimes"].items()
            if isinstance(r, dict) and "full_stack_b1" in r and r["argmax_agreement"] >= AGREEMENT_MIN
        }
        name = min(cands, key=lambda k: cands[k]["p50_ms"])
        best_full = (name, cands[name]["p50_ms"], cands[name]["cpu_p50_ms"], result["runtimes"][name]["argmax_agreement"])
    result["summary"] = {
        "ggt_over_qmix_here": ratio_here,
        "ggt_over_qmix_paper": PAPER_MS["ggt"] / PAPER_MS["mlp"],
        "full_ggt_stack_best": (
            {"runtime": best_full[0], "p50_ms": best_full[1], "cpu_p50_ms": best_full[2], "argmax_agreement": best_full[3], "meets_target_wall": best_full[1] <= TARGET_MS}
            if best_full
            else None
        ),
        "loadavg_end": os.getloadavg(),
    }
    print(f"(fastest = lowest wall p50 among runtimes whose argmax agreement is at least {AGREEMENT_MIN:.0%})")
    print(f"\nGGT / QMIX decision time: {ratio_here:.1f}x here (policy only, CPU) vs {PAPER_MS['ggt'] / PAPER_MS['mlp']:.1f}x in the paper (RTX 4090, incl. encoders)")
    if best_full:
        verdict = "meets" if best_full[1] <= TARGET_MS else "MISSES"
        print(f"full GGT stack, fastest runtime ({best_full[0]}, argmax agreement {best_full[3] * 100:.1f} %): {best_full[1]:.3f} ms wall p50 "
              f"({best_full[2]:.3f} ms thread CPU) per decision, batch 1 — {verdict} the {TARGET_MS} ms target")
    # ---- 5. INT8 recipes on the trained bundle ------------------------------------------
    from services.policy.int8 import RECIPES

    try:
        result["int8"] = int8_recipes(reps, args.int8_held_worlds, args.int8_held_steps, args.int8_cal_worlds, args.int8_cal_steps,
                                      args.int8_recipes.split(",") if args.int8_recipes else list(RECIPES))
    except BundleError as exc:
        result["int8"] = {"error": str(exc)}
        print(f"\nINT8 recipes not measured: {exc}")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
