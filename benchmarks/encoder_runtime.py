"""CPU time of a vessel's perception per decision step, by encoder runtime, on the same real frames.

One complex world (8 vessels, seed 1003) is stepped with random primitives; every vessel's
sensor messages are kept, then fed to one `PerceptionPipeline` per vessel for each runtime in
turn, interleaved over `--reps` rounds (so a change in machine load hits every row alike).
CPU time (`time.process_time`, one thread) per vessel-step, the first 5 steps left out:

* `before`: the vessel's encoders as they were before the patch-gather convolutions — NumPy
  convolutions through `sliding_window_view`, the sonar PointNet over `np.unique` rows of every
  cloud at every step (both passes are reproduced here as the baseline);
* `numpy` (what a vessel runs): convolutions over `np.take`-gathered patches with bias, residual
  and ReLU in place; the PointNet over one period of the padded cloud, and not again while
  perception holds the last ping's cloud (a ping comes every second step);
* `onnx`: the vision ResNet on ONNX Runtime from the export cached beside the encoder bundle
  (`--encoder-runtime onnx`), the sonar PointNet as `numpy`.

The vision net alone is timed on the same camera images (NumPy convolutions against ONNX Runtime).
The Self features of every row are compared with the `before` row's (max |Δ|). Prints a table
and writes benchmarks/results/encoder_runtime.json.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/encoder_runtime.py [--steps 40] [--reps 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.perception.pipeline import PerceptionPipeline, load_encoder_bundle  # noqa: E402
from services.sim.config import make_config  # noqa: E402
from services.sim.core import BatchedSim  # noqa: E402

WARMUP_STEPS = 5


def unique_rows_sonar(rt):
    """The PointNet pass over `np.unique` rows of each cloud, run at every call (the code before)."""

    def sonar(pts_BN3: np.ndarray) -> np.ndarray:
        pts = np.asarray(pts_BN3, np.float32)
        distinct = [np.unique(p, axis=0) for p in pts]
        starts = np.cumsum([0] + [len(d) for d in distinct[:-1]])
        x = np.concatenate(distinct) / np.float32(rt.cfg.sonar_scale_m)
        for w, b in rt.pointnet:
            x = np.maximum(x @ w + b, np.float32(0))
        w, b = rt.sonar_head
        return np.maximum(np.maximum.reduceat(x, starts, axis=0) @ w + b, np.float32(0))

    return sonar


def sliding_window_vision(rt):
    """The ResNet through `sliding_window_view` patches, ReLU and residual as separate passes (the code before)."""

    def conv(x, kernel, bias, k, stride, pad):
        if pad:
            x = np.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
        win = np.lib.stride_tricks.sliding_window_view(x, (k, k), axis=(1, 2))[:, ::stride, ::stride]
        b, ho, wo = win.shape[:3]
        return (win.transpose(0, 1, 2, 4, 5, 3).reshape(b * ho * wo, -1) @ kernel + bias).reshape(b, ho, wo, -1)

    def relu(x):
        return np.maximum(x, np.float32(0))

    def vision(img_BHW3: np.ndarray) -> np.ndarray:
        x = np.asarray(img_BHW3).astype(np.float32) / np.float32(127.5) - np.float32(1.0)
        x = relu(conv(x, *rt.stem, k=7, stride=2, pad=3))
        x = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-np.inf)
        x = np.lib.stride_tricks.sliding_window_view(x, (3, 3), axis=(1, 2))[:, ::2, ::2].max(axis=(-2, -1))
        for conv1, conv2, down, stride in rt.blocks:
            idn = x if down is None else conv(x, *down, k=1, stride=stride, pad=0)
            y = relu(conv(x, *conv1, k=3, stride=stride, pad=1))
            x = relu(conv(y, *conv2, k=3, stride=1, pad=1) + idn)
        w, b = rt.vision_head
        return relu(x.mean(axis=(1, 2)) @ w + b)

    return vision


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--reps", type=int, default=3)
    args = p.parse_args()
    cfg = make_config("complex")
    sim = BatchedSim(cfg, batch=1, seed=1003, sensors=True)
    sim.reset()
    rng = np.random.default_rng(0)
    msgs = []
    for _ in range(args.steps):
        msgs.append([sim.sensor_messages(0, i) for i in range(cfg.n_usv)])
        sim.step(rng.integers(1, 9, size=(1, cfg.n_usv)))

    bundles = {
        "before": load_encoder_bundle(runtime="numpy"),
        "numpy": load_encoder_bundle(runtime="numpy"),
        "onnx": load_encoder_bundle(runtime="onnx"),
    }
    for b in bundles.values():
        b.warm_up()
    bundles["before"].runtime.sonar = unique_rows_sonar(bundles["before"].runtime)
    bundles["before"].runtime.vision = sliding_window_vision(bundles["before"].runtime)
    if bundles["onnx"].runtime.vision_session is None:
        print(f"warning: {bundles['onnx'].runtime_note}")
    cpu = {k: [] for k in bundles}
    feats = {k: [] for k in bundles}
    for rep in range(args.reps):
        for name, bundle in bundles.items():
            pipes = [PerceptionPipeline(i, cfg.n_usv, cfg, bundle) for i in range(cfg.n_usv)]
            for k, step_msgs in enumerate(msgs):
                t0 = time.process_time()
                frames = [pipes[i].step(k * cfg.dt, m, seq=k) for i, m in enumerate(step_msgs)]
                if k >= WARMUP_STEPS:
                    cpu[name].append(1000.0 * (time.process_time() - t0) / cfg.n_usv)
                if rep == 0:
                    feats[name].append(np.stack([f.features for f in frames]))
    imgs = [m["camera"] for step_msgs in msgs for m in step_msgs if m.get("camera") is not None][:64]
    vision_ms = {}
    for name in ("before", "numpy", "onnx"):
        rt = bundles[name].runtime
        batch = [np.asarray(c.image)[None] for c in imgs]
        t0 = time.process_time()
        for _ in range(args.reps):
            for x in batch:
                rt.vision(x)
        vision_ms[name] = 1000.0 * (time.process_time() - t0) / (args.reps * len(batch))
    rows = {}
    ref = np.stack(feats["before"])
    for name in bundles:
        t = np.array(cpu[name])
        rows[name] = {"cpu_ms_mean": float(t.mean()), "cpu_ms_p50": float(np.median(t)), "cpu_ms_p99": float(np.percentile(t, 99)),
                      "max_abs_feature_diff_vs_before": float(np.abs(np.stack(feats[name]) - ref).max())}  # fmt: skip
    base = rows["before"]["cpu_ms_mean"]
    print(
        f"perception CPU per vessel-step, complex, {cfg.n_usv} vessels x {args.steps - WARMUP_STEPS} steps x {args.reps} reps (one thread)"
    )
    print(f"{'runtime':>8} {'mean ms':>8} {'p50 ms':>8} {'p99 ms':>8} {'vs before':>10} {'max |dF|':>10}")
    for name, r in rows.items():
        print(
            f"{name:>8} {r['cpu_ms_mean']:>8.2f} {r['cpu_ms_p50']:>8.2f} {r['cpu_ms_p99']:>8.2f} {base / r['cpu_ms_mean']:>9.2f}x {r['max_abs_feature_diff_vs_before']:>10.1e}"
        )
    print(
        f"vision net alone, CPU ms per camera image: before {vision_ms['before']:.2f}, NumPy {vision_ms['numpy']:.2f}, "
        f"ONNX Runtime {vision_ms['onnx']:.2f}"
    )
    out = {"vision_cpu_ms_per_image": vision_ms, "scenario": "complex", "n_usv": cfg.n_usv, "steps": args.steps, "warmup_steps": WARMUP_STEPS, "reps": args.reps,
           "threads_env": os.environ.get("OMP_NUM_THREADS"), "load_avg_1m": round(os.getloadavg()[0], 2), "rows": rows,
           "speedup_vs_before": {k: base / r["cpu_ms_mean"] for k, r in rows.items()},
           "onnx_vision": bundles["onnx"].runtime_note}  # fmt: skip
    res = ROOT / "benchmarks" / "results"
    res.mkdir(parents=True, exist_ok=True)
    (res / "encoder_runtime.json").write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {res / 'encoder_runtime.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
