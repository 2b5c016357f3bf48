"""Lean vessel processes: perception and policy run without torch (or Open3D), and decide as before.

The vessel's perception runs the encoders in NumPy and the policy runs its bundle's verified ONNX
export; each is checked in a fresh interpreter (`python -c`) that imports the service module,
does real work and reports `sys.modules`. The outputs are held to the torch definitions here.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from protocol import decode
from protocol.messages import EntityFrame
from services.perception import encoders as enc
from services.perception.config import PerceptionConfig
from services.perception.sonar import process_sweep
from services.policy.bundle import DEFAULT_ROOT, Registry
from services.policy.decide import Decider, LearnedPolicy
from services.sim.config import make_config
from services.sim.core import BatchedSim

ROOT = Path(__file__).resolve().parents[1]
BUNDLE = "ggt-qmix-complex@2"
HEAVY = ("torch", "open3d", "viser")

PERCEPTION_CHILD = """
import json, sys
from dataclasses import replace
from protocol import encode
from services.perception.config import PerceptionConfig
from services.perception.encoders import load_encoder_bundle
from services.perception.pipeline import PerceptionPipeline
import services.perception.service  # the process's wiring module: it must not pull torch in either
from services.sim.config import make_config
from services.sim.core import BatchedSim
from services.policy.baselines import make_policy
backend, steps, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
cfg = make_config("complex")
settings = replace(PerceptionConfig(), sonar=replace(PerceptionConfig().sonar, backend=backend))
pipe = PerceptionPipeline(0, cfg.n_usv, cfg, load_encoder_bundle(runtime="numpy"), settings)
sim, driver = BatchedSim(cfg, batch=1, seed=1000), make_policy("boustrophedon", cfg)
frames = []
for k in range(steps):
    frames.append(encode(pipe.step(sim.time_s, sim.sensor_messages(0, 0), seq=k)).hex())
    sim.step(driver.act_sim(sim))
json.dump({"frames": frames, "modules": sorted(m for m in sys.modules if m.split(".")[0] in sys.argv[4].split(","))}, open(out, "w"))
"""

POLICY_CHILD = """
import json, sys
from protocol import decode
from protocol.messages import EntityFrame
from services.policy.service import PolicyService, PolicyServiceConfig
from services.policy.shield import ShieldConfig
from services.policy.decide import DeciderConfig
from services.sim.config import make_config
from services.transport import client_settings
models, frames_path, out, bundle = sys.argv[1:5]
shield = ShieldConfig.from_scenario(make_config("complex"))
cfg = PolicyServiceConfig(usv=0, bundle=bundle, models=models, runtime="onnx", decider=DeciderConfig(shield=shield))
svc = PolicyService(cfg, client_settings("tcp/127.0.0.1:1"))  # no session is opened: decisions only
acts = [svc.decider.decide(decode(bytes.fromhex(f), expect=EntityFrame)) for f in json.load(open(frames_path))["frames"]]
json.dump({"actions": [a.action for a in acts], "flags": [a.flags for a in acts], "q": [a.q_values.tolist() for a in acts],
           "modules": sorted(m for m in sys.modules if m.split(".")[0] in sys.argv[5].split(","))}, open(out, "w"))
"""


def _child(code: str, *args: str) -> None:
    """Run `code` in a fresh interpreter; its last argument names the heavy packages it reports."""
    done = subprocess.run([sys.executable, "-c", code, *args, ",".join(HEAVY)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]


@pytest.fixture(scope="module")
def registry(tmp_path_factory) -> Registry:
    """A registry holding a copy of the shipped bundle (its manifest row and file), export cached by a torch process."""
    root = tmp_path_factory.mktemp("models")
    row = next(r for r in Registry(DEFAULT_ROOT).list() if f"{r['name']}@{r['version']}" == BUNDLE)
    shutil.copy(DEFAULT_ROOT / row["file"], root / row["file"])
    (root / "manifest.json").write_text(json.dumps({"format": "usv-fleet-policy-manifest", "bundles": [row]}))
    reg = Registry(root)
    assert not reg.onnx(BUNDLE).cached  # made here, where torch is: the vessel then only reads it
    return reg


@pytest.fixture(scope="module")
def frames_file(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("perception") / "frames.json"
    _child(PERCEPTION_CHILD, "numpy", "5", str(out))
    return out


def test_perception_process_makes_frames_without_torch_or_open3d(frames_file):
    got = json.loads(frames_file.read_text())
    assert got["modules"] == [], got["modules"]
    frames = [decode(bytes.fromhex(f), expect=EntityFrame) for f in got["frames"]]
    assert len(frames) == 5 and all(np.isfinite(f.features).all() and f.features.any() for f in frames)


def test_policy_process_decides_without_torch_as_eager_torch_does(registry, frames_file, tmp_path):
    out = tmp_path / "decisions.json"
    _child(POLICY_CHILD, str(registry.root), str(frames_file), str(out), BUNDLE)
    got = json.loads(out.read_text())
    assert got["modules"] == [], got["modules"]
    assert registry.onnx(BUNDLE).cached
    frames = [decode(bytes.fromhex(f), expect=EntityFrame) for f in json.loads(frames_file.read_text())["frames"]]
    from services.policy.decide import DeciderConfig
    from services.policy.shield import ShieldConfig

    eager = Decider(LearnedPolicy(registry.load(BUNDLE)), DeciderConfig(shield=ShieldConfig.from_scenario(make_config("complex"))))
    ref = [eager.decide(f) for f in frames]
    assert got["actions"] == [a.action for a in ref] and got["flags"] == [a.flags for a in ref]
    np.testing.assert_allclose(np.array(got["q"]), np.stack([a.q_values for a in ref]), atol=1e-4)


def test_numpy_encoders_match_the_torch_encoders():
    bundle, eager = enc.load_encoder_bundle(runtime="numpy"), enc.load_encoder_bundle(runtime="torch")
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    pts = rng.normal(0, 20, (2, 1024, 3)).astype(np.float32)
    state = rng.normal(0, 1, (2, enc.STATE_DIM)).astype(np.float32)
    want, got = eager.encode(img, pts, state), bundle.encode(img, pts, state)
    assert got.shape == want.shape == (2, bundle.spec.total) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_numpy_sonar_encoder_skips_repeats_without_changing_a_feature():
    """Padded sweeps (few echoes repeated up to n_points, or none at all) encode as the full 1024-point pass does."""
    from services.perception.sonar import fixed_count

    bundle = enc.load_encoder_bundle(runtime="numpy")
    bundle.warm_up()
    rt, n = bundle.runtime, bundle.cfg.n_points
    rng = np.random.default_rng(3)
    clouds = np.stack([fixed_count(rng.normal(0, 20, (m, 3)).astype(np.float32), n) for m in (0, 1, 37, 700, 3000)])
    dup = rng.normal(0, 20, (40, 3)).astype(np.float32)
    dup[0] = dup.min(axis=0) - 1.0
    dup[5:9] = dup[0]  # repeated echoes, the smallest point among them: the cloud's period is not its first repeat
    clouds = np.concatenate([clouds, fixed_count(dup, n)[None]])

    def every_point(pts):  # the plain pass over all rows, repeats included
        x = pts.reshape(-1, 3) / np.float32(bundle.cfg.sonar_scale_m)
        for w, b in rt.pointnet:
            x = np.maximum(x @ w + b, 0)
        w, b = rt.sonar_head
        return np.maximum(x.reshape(len(pts), -1, x.shape[-1]).max(axis=1) @ w + b, 0)

    np.testing.assert_allclose(rt.sonar(clouds), every_point(clouds), rtol=1e-5, atol=1e-6)
    # The same clouds again (the held cloud between pings) give the same features; a new one its own.
    np.testing.assert_array_equal(rt.sonar(clouds), rt.sonar(clouds.copy()))
    moved = clouds.copy()
    moved[2, :, 0] += 1.0
    np.testing.assert_allclose(rt.sonar(moved), every_point(moved), rtol=1e-5, atol=1e-6)
    assert not np.allclose(rt.sonar(moved)[2], rt.sonar(clouds)[2])


def test_numpy_sonar_backend_gives_open3d_clouds_on_real_sweeps():
    cfg = make_config("complex")
    sim = BatchedSim(cfg, batch=1, seed=1000)
    sonar = PerceptionConfig().sonar
    sweeps = 0
    while sweeps < 12:
        truth = sim.truth(0)
        for i in range(cfg.n_usv):
            s = sim.sensor_messages(0, i)["sonar"]
            if s is None:
                continue
            pose = tuple(float(v) for v in truth.usv[i, :3])
            a, b = (process_sweep(s.points, pose, replace(sonar, backend=k)) for k in ("numpy", "open3d"))
            assert np.array_equal(a.cloud_body_N3, b.cloud_body_N3)
            np.testing.assert_allclose(a.clusters_world_K3, b.clusters_world_K3, atol=1e-9)
            assert np.array_equal(a.cluster_layer_K, b.cluster_layer_K) and (a.n_after_sor, a.n_after_dbscan) == (b.n_after_sor, b.n_after_dbscan)
            sweeps += 1
        sim.step(np.zeros((1, cfg.n_usv), np.int64))


def test_onnx_export_cache_is_verified_or_made_again(registry):
    path = registry.root / f"{BUNDLE}.onnx"
    record = path.with_suffix(".onnx.json")
    good = path.read_bytes()
    assert registry.onnx(BUNDLE).cached
    path.write_bytes(good[:-10] + b"tampered!!")  # same size, other bytes
    again = registry.onnx(BUNDLE)
    assert not again.cached and again.model == good and path.read_bytes() == good
    rec = json.loads(record.read_text())
    record.write_text(json.dumps({**rec, "bundle_sha256": hashlib.sha256(b"another bundle").hexdigest()}))
    assert not registry.onnx(BUNDLE).cached and json.loads(record.read_text())["bundle_sha256"] == rec["bundle_sha256"]


def test_onnx_vision_matches_numpy_and_a_stale_export_falls_back(tmp_path):
    """The vessel's encoder runtime: vision on ONNX Runtime from the cached export, the same features as NumPy;
    an export recorded for another feature spec (or edited) is not used."""
    onnx_rt, numpy_rt = enc.load_encoder_bundle(runtime="onnx"), enc.load_encoder_bundle(runtime="numpy")
    onnx_rt.warm_up()
    assert onnx_rt.runtime.vision_session is not None, onnx_rt.runtime_note  # the shipped export is current
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
    pts = rng.normal(0, 20, (3, 1024, 3)).astype(np.float32)
    state = rng.normal(0, 1, (3, enc.STATE_DIM)).astype(np.float32)
    np.testing.assert_allclose(onnx_rt.encode(img, pts, state), numpy_rt.encode(img, pts, state), rtol=1e-4, atol=1e-4)

    copy = tmp_path / "encoders.safetensors"
    shutil.copy(onnx_rt.path, copy)
    cache, record = (onnx_rt.path.with_name(onnx_rt.path.stem + enc.VISION_SUFFIX + s) for s in ("", ".json"))
    shutil.copy(cache, tmp_path / cache.name)
    rec = json.loads(record.read_text())
    (tmp_path / record.name).write_text(json.dumps(rec | {"feature_spec": "enc-0000000000000000"}))
    stale = enc.load_encoder_bundle(copy, runtime="onnx")
    stale.warm_up()
    assert stale.runtime.vision_session is None and "NumPy" in stale.runtime_note
    (tmp_path / record.name).write_text(json.dumps(rec))
    (tmp_path / cache.name).write_bytes(cache.read_bytes()[:-10])  # truncated: its hash no longer matches
    cut = enc.load_encoder_bundle(copy, runtime="onnx")
    cut.warm_up()
    assert cut.runtime.vision_session is None


def test_vision_graph_is_optimised_once_per_machine_and_a_bad_cache_is_rebuilt(tmp_path, monkeypatch):
    """The optimised vision graph is built by a child process into the cache, then loaded from it; features as
    NumPy's. A cache file ONNX Runtime cannot load is removed and the graph optimised in process; an unwritable
    cache folder does the same."""
    from services.perception import vision_cache

    monkeypatch.setenv(vision_cache.CACHE_ENV, str(tmp_path / "cache"))
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    pts = rng.normal(0, 20, (2, 1024, 3)).astype(np.float32)
    state = rng.normal(0, 1, (2, enc.STATE_DIM)).astype(np.float32)
    want = enc.load_encoder_bundle(runtime="numpy").encode(img, pts, state)

    def onnx_bundle():
        b = enc.load_encoder_bundle(runtime="onnx")
        b.warm_up()
        assert b.runtime.vision_session is not None, b.runtime_note
        np.testing.assert_allclose(b.encode(img, pts, state), want, rtol=1e-4, atol=1e-4)
        return b.runtime_note

    assert "built and cached" in onnx_bundle()
    cached = list((tmp_path / "cache" / "vision").glob("vision-*.onnx"))
    assert len(cached) == 1 and cached[0].stat().st_size > 1_000_000
    assert "optimised graph cached at" in onnx_bundle()
    cached[0].write_bytes(b"not an onnx graph")
    assert "unusable" in onnx_bundle() and not cached[0].exists()
    (tmp_path / "cache").rename(tmp_path / "moved")
    (tmp_path / "cache").write_text("a file where the cache folder should be")
    note = onnx_bundle()
    assert "no optimised-graph cache" in note and "optimised in process" in note
