"""Recording size per vessel-minute, with and without the Foxglove-native channels (docs/recording.md).

    .venv/bin/python benchmarks/recording_size.py [--n-usv 8] [--steps 30]
    .venv/bin/python benchmarks/recording_size.py --from run.mcap        # re-measure a recording you have
    .venv/bin/python benchmarks/recording_size.py --figure-only run.mcap # just the README picture

Records one short real complex-scenario run (`./fleet up --mode lockstep --record`, classical
frontier planner so no policy bundle is needed), then writes the very same bus samples and sim
records again through the recorder once per variant, so every row holds the same run and differs
only in the recorder's options: the recorder as it was before the Foxglove channels (loaded from
git at `BEFORE_COMMIT`), our channels only, the Foxglove views without camera images, and the full
views with each camera encoding. Prints a table, writes benchmarks/results/recording_size.json
and the README picture benchmarks/results/recording_foxglove.png (drawn from the recording's
Foxglove channels, decoded with the published schema classes).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import uuid
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mcap.records import Channel, Message, Schema  # noqa: E402
from mcap.stream_reader import StreamReader  # noqa: E402

from protocol.codec import REGISTRY, encode, from_json  # noqa: E402
from protocol.messages import Truth  # noqa: E402
from services.sim.config import make_config  # noqa: E402
from services.sim.foxglove import PUBLISHED, FoxgloveConfig, local_to_geodetic, vessel_topics  # noqa: E402
from services.sim.recording import (  # noqa: E402
    APPLIED_SCHEMA,
    APPLIED_TOPIC,
    COVERAGE_TOPIC,
    GRID_SCHEMA,
    SCENE_TOPIC,
    SCENE_UPDATE_SCHEMA,
    SOURCE_KEY,
    STATE_SCHEMA,
    STATE_TOPIC,
    ZID_KEY,
    McapRecorder,
)
from tests.net import free_tcp_port  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
BEFORE_COMMIT = "642fe93"
"""The last commit before the Foxglove-native channels: its recorder is the 'before' row."""
BY_NAME = {cls.SPEC.name: cls for cls in REGISTRY.values()}


# ----------------------------------------------------------------------------- the run


def record_fleet(out: Path, n_usv: int, steps: int, seed: int) -> float:
    """One real complex-scenario fleet run recorded to `out`; returns its wall seconds."""
    run = "recsize" + uuid.uuid4().hex[:6]
    cmd = [sys.executable, "-m", "services.fleet", "up", "--mode", "lockstep", "--episodes", "1", "--scenario", "complex",
           "--n-usv", str(n_usv), "--set", f"episode_steps={steps}", "--seed", str(seed), "--bundle", "baseline:frontier",
           "--no-shore", "--record", str(out), "--run", run, "--router-port", str(free_tcp_port()),
           "--api-port", str(free_tcp_port()), "--map-port", "-1"]  # fmt: skip
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=1800)
    if proc.returncode != 0:
        raise SystemExit(f"recording_size: fleet up failed ({proc.returncode}):\n{proc.stdout[-3000:]}{proc.stderr[-3000:]}")
    return time.monotonic() - t0


def read_inputs(path: Path) -> tuple[list[tuple], dict]:
    """What the recorder was given, in file order: ("sample", topic, payload, t, source, zid) for every bus sample,
    ("json", topic, obj, t) / ("world", topic, proto bytes, t) for what the sim wrote itself; views it made are left out."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    inputs, info = [], {"n_usv": 0, "steps": 0, "truths": []}
    with open(path, "rb") as f:
        for rec in StreamReader(f).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels[rec.channel_id]
                t = rec.log_time / 1e9
                meta = ch.metadata or {}
                if ch.topic.startswith("fleet/"):
                    if ch.message_encoding == "json" and ch.schema_id:
                        obj = json.loads(rec.data)
                        msg = from_json(BY_NAME[obj["_type"]], obj)
                        payload = encode(msg)
                        if isinstance(msg, Truth) and meta.get(SOURCE_KEY) == "sim":
                            info["truths"].append(msg)
                    else:
                        payload = bytes(rec.data)
                    inputs.append(("sample", ch.topic, payload, t, meta.get(SOURCE_KEY, "none"), meta.get(ZID_KEY)))
                elif ch.topic in (APPLIED_TOPIC, STATE_TOPIC):
                    obj = json.loads(rec.data)
                    inputs.append(("json", ch.topic, obj, t))
                    if ch.topic == APPLIED_TOPIC:
                        info["steps"] += 1
                        info["n_usv"] = len(obj["actions"])
                elif ch.topic in (SCENE_TOPIC, COVERAGE_TOPIC):
                    inputs.append(("world", ch.topic, bytes(rec.data), t))
    return inputs, info


def _before_module():
    """The recorder as of `BEFORE_COMMIT`, loaded from git (None when git or the commit is not there)."""
    try:
        src = subprocess.run(["git", "show", f"{BEFORE_COMMIT}:services/sim/recording.py"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.mkdtemp()) / "recording_before.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("recording_before", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def rewrite(inputs: list[tuple], info: dict, out: Path, scenario, foxglove: FoxgloveConfig | None, before=None) -> dict:
    """The same inputs through one recorder variant; returns its file size and bytes per channel group."""
    rec = before.McapRecorder(out) if before is not None else McapRecorder(out, scenario=scenario, foxglove=foxglove)
    truths = iter(info["truths"])
    for item in inputs:
        kind, topic = item[0], item[1]
        if kind == "sample":
            _, _, payload, t, source, zid = item
            rec.write_sample(topic, payload, t, source=source, zid=zid)
        elif kind == "json":
            schema = APPLIED_SCHEMA if topic == APPLIED_TOPIC else STATE_SCHEMA
            rec.write_json(topic, schema["title"], schema, item[2], item[3])
        elif before is not None:  # the old recorder wrote the world views as JSON, from the step's truth
            t = item[3]
            if topic == SCENE_TOPIC:
                truth = next(truths)
                rec.write_json(topic, "foxglove.SceneUpdate", before.SCENE_UPDATE_SCHEMA, before.scene_update(truth, t, scenario.usv_radius), t)
            else:
                rec.write_json(topic, "foxglove.Grid", before.GRID_SCHEMA, before.coverage_grid(truth, t, scenario.cell_m), t)
        else:
            cls = SCENE_UPDATE_SCHEMA if topic == SCENE_TOPIC else GRID_SCHEMA
            rec.write_json(topic, cls.DESCRIPTOR.full_name, cls, cls.FromString(item[2]), item[3])
    rec.close()
    return {"bytes": out.stat().st_size, "groups": channel_groups(out)}


def channel_groups(path: Path) -> dict[str, int]:
    """Uncompressed message bytes per group: our camera / sonar / entity frames / the rest, and each Foxglove view."""
    out: dict[str, int] = defaultdict(int)
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        for rec in StreamReader(f).records:
            if isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                topic = channels[rec.channel_id].topic
                if topic.startswith("/foxglove/usv_") or topic.startswith("/foxglove/shore/"):
                    group = "foxglove " + topic.rsplit("/", 1)[-1].replace("location", "location fix")
                    group = "foxglove shore location fix" if "/shore/" in topic else group
                elif topic.startswith("/foxglove/"):
                    group = "foxglove " + topic.rsplit("/", 1)[-1]
                elif topic.startswith("fleet/") and topic.rsplit("/", 1)[-1] in ("camera", "sonar", "entities", "truth"):
                    group = "ours " + topic.rsplit("/", 1)[-1]
                else:
                    group = "ours other"
                out[group] += len(rec.data)
    return dict(sorted(out.items()))


def camera_frame_sizes(inputs: list[tuple]) -> dict[str, float]:
    """Mean bytes per camera frame in each encoding, over every frame of the run (usv_fleet JSON: base64 in JSON)."""
    from protocol.codec import decode, to_json
    from protocol.messages import Camera
    from services.sim.foxglove import camera_image

    sizes: dict[str, list[int]] = defaultdict(list)
    for item in inputs:
        if item[0] == "sample" and item[1].endswith("/camera") and item[4] == "sim":
            cam = decode(item[2], expect=Camera)
            sizes["ours (usv_fleet.camera JSON)"].append(len(json.dumps(to_json(cam))))
            for fmt in ("raw", "png", "jpeg"):
                sizes[f"foxglove {fmt}"].append(len(camera_image(cam, 0.0, FoxgloveConfig(camera_format=fmt)).SerializeToString()))
    return {k: float(np.mean(v)) for k, v in sizes.items()}


# ----------------------------------------------------------------------------- the picture


def read_views(path: Path) -> dict[str, list[tuple[float, object]]]:
    """Topic -> [(log time s, message)] of a recording's Foxglove channels, parsed with the published classes."""
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    out: dict[str, list] = defaultdict(list)
    with open(path, "rb") as f:
        for rec in StreamReader(f).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels[rec.channel_id]
                if ch.message_encoding == "protobuf":
                    out[ch.topic].append((rec.log_time / 1e9, PUBLISHED[schemas[ch.schema_id].name].FromString(rec.data)))
    return out


def figure(path: Path, out: Path) -> None:
    """Five panels from the Foxglove channels alone, at the decision where one vessel saw the most entities:
    its camera and sonar, everyone on the map (truth fixes and beacon fixes), its tokens over the world, the log."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = read_views(path)
    n_usv = sum(1 for t in views if t.endswith("/tf"))
    t_pick, usv, tokens = max(((t, i, m) for i in range(n_usv) for t, m in views[vessel_topics(i)["entities"]]),
                              key=lambda c: sum(len(e.cylinders) for e in c[2].entities))  # fmt: skip
    topics = vessel_topics(usv)
    scenario = make_config("complex")
    fig = plt.figure(figsize=(15, 9), dpi=110)
    grid = fig.add_gridspec(2, 3, width_ratios=[1, 1.15, 1.15])

    t_img, img = min(views[topics["camera"]], key=lambda m: abs(m[0] - t_pick))
    compressed = img.DESCRIPTOR.full_name == "foxglove.CompressedImage"
    pixels = (cv2.cvtColor(cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) if compressed
              else np.frombuffer(img.data, np.uint8).reshape(img.height, img.width, 3))  # fmt: skip
    ax = fig.add_subplot(grid[0, 0])
    ax.imshow(pixels, interpolation="nearest")
    ax.set_title(f"{topics['camera']}\n{img.DESCRIPTOR.full_name} ({img.format if compressed else img.encoding}), t = {t_img:.1f} s", fontsize=9)
    ax.axis("off")

    t_cloud, cloud = min(views[topics["sonar"]], key=lambda m: abs(m[0] - t_pick))
    pts = np.frombuffer(cloud.data, "<f4").reshape(-1, 3)
    ax = fig.add_subplot(grid[1, 0])
    sc = ax.scatter(pts[:, 1], pts[:, 0], c=pts[:, 2], s=4, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="z (m)")
    ax.invert_xaxis()  # y points left: drawn as seen from above, bow up
    ax.set_xlabel("y, to port (m)")
    ax.set_ylabel("x, forward (m)")
    ax.set_aspect("equal")
    ax.set_title(f"{topics['sonar']}\nfoxglove.PointCloud, frame {cloud.frame_id}, t = {t_cloud:.1f} s", fontsize=9)

    ax = fig.add_subplot(grid[:, 1])
    corners = [local_to_geodetic(x, y, scenario.geo_origin_lat_deg, scenario.geo_origin_lon_deg) for x, y in
               ((0, 0), (scenario.map_w, 0), (scenario.map_w, scenario.map_h), (0, scenario.map_h), (0, 0))]  # fmt: skip
    ax.plot([c[1] for c in corners], [c[0] for c in corners], color="0.5", lw=1, label="harbour, 300 m square")
    for i in range(n_usv):
        fixes = [m for _, m in views[vessel_topics(i)["location"]]]
        colour = (fixes[0].color.r, fixes[0].color.g, fixes[0].color.b)
        ax.plot([m.longitude for m in fixes], [m.latitude for m in fixes], color=colour, lw=1.5, label=f"usv {i}")
        beacons = [m for _, m in views.get(vessel_topics(i)["shore_location"], [])]
        ax.scatter([m.longitude for m in beacons], [m.latitude for m in beacons], color=colour, s=8, marker="x")
    ax.set_xlabel("longitude (deg E)")
    ax.set_ylabel("latitude (deg N)")
    ax.set_aspect(1 / math.cos(math.radians(scenario.geo_origin_lat_deg)))
    ax.ticklabel_format(useOffset=False)
    ax.locator_params(axis="x", nbins=4)
    ax.legend(loc="upper right", fontsize=7, ncol=2)
    ax.set_title("/foxglove/usv_<i>/location (lines: truth) and\n/foxglove/shore/usv_<i>/location (x: the beacon the shore hears)", fontsize=9)

    ax = fig.add_subplot(grid[0, 2])
    _, scene = min(views[SCENE_TOPIC], key=lambda m: abs(m[0] - t_pick))
    for ent in scene.entities:
        for c in ent.cylinders:
            ax.add_patch(plt.Circle((c.pose.position.x, c.pose.position.y), c.size.x / 2, color="0.8" if c.pose.position.z > 0 else "#cfc2f2"))
        for c in ent.cubes:
            ax.plot(c.pose.position.x, c.pose.position.y, "s", color=(c.color.r, c.color.g, c.color.b), ms=4)
    centre = None
    for ent in tokens.entities:
        for ln in ent.lines:
            for a, b in zip(ln.points[::2], ln.points[1::2]):
                ax.plot([a.x, b.x], [a.y, b.y], color=(ln.color.r, ln.color.g, ln.color.b), lw=0.8)
                centre = (a.x, a.y)
        for c, label in zip(ent.cylinders, ent.texts):
            ax.add_patch(plt.Circle((c.pose.position.x, c.pose.position.y), c.size.x / 2, fill=False, lw=1.6, color=(c.color.r, c.color.g, c.color.b)))
            ax.annotate(label.text.split(" ", 1)[1], (c.pose.position.x, c.pose.position.y), fontsize=6, ha="center", va="bottom")
    cx, cy = centre if centre is not None else (scenario.map_w / 2, scenario.map_h / 2)
    ax.set_xlim(cx - 38, cx + 38)
    ax.set_ylim(cy - 38, cy + 38)
    ax.set_aspect("equal")
    ax.set_title(f"{topics['entities']} (rings: tokens where usv {usv} believes they are)\nover {SCENE_TOPIC} (filled: truth), t = {t_pick:.1f} s", fontsize=9)

    ax = fig.add_subplot(grid[1, 2])
    ax.axis("off")
    levels = {1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR"}
    log = [(t, m) for t, m in views["/foxglove/log"] if m.level >= 2]
    up = [m for _, m in log if m.message.endswith(")") and " is on the bus " in m.message]
    lines = [f"{'':6} {'':5} {'':13} ({len(up)} 'is on the bus' lines: one per fleet process)"]
    lines += [f"{t:6.1f} {levels.get(m.level, m.level):5} {m.name:13} {m.message[:58]}" for t, m in log if m not in up]
    ax.text(0, 1, "\n".join(lines[:24]), family="monospace", fontsize=6.5, va="top")
    ax.set_title(f"/foxglove/log (foxglove.Log): {len(log)} lines INFO and up", fontsize=9)
    fig.suptitle(f"Foxglove-native channels of a real complex-scenario recording ({n_usv} vessels), read back with foxglove-schemas-protobuf")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    print(f"wrote {out}")


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-usv", type=int, default=8)
    p.add_argument("--steps", type=int, default=30, help="decision steps of the run (2 s each)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--from", dest="source", default=None, metavar="FILE.mcap", help="measure this recording instead of running a fleet")
    p.add_argument("--figure-only", default=None, metavar="FILE.mcap", help="only draw the README picture from this recording")
    p.add_argument("--out", default=str(RESULTS / "recording_size.json"))
    p.add_argument("--figure", default=str(RESULTS / "recording_foxglove.png"))
    args = p.parse_args(argv)
    if args.figure_only:
        figure(Path(args.figure_only), Path(args.figure))
        return 0

    work = Path(tempfile.mkdtemp(prefix="recording_size-"))
    live = Path(args.source) if args.source else work / "live.mcap"
    wall_s = None if args.source else record_fleet(live, args.n_usv, args.steps, args.seed)
    inputs, info = read_inputs(live)
    n_usv, steps = info["n_usv"], info["steps"]
    scenario = make_config("complex", n_usv=n_usv, episode_steps=max(steps, 1))
    vessel_min = n_usv * steps * scenario.dt / 60.0
    variants = {
        f"before the Foxglove channels ({BEFORE_COMMIT})": dict(before=_before_module()),
        "ours + scene/coverage (Foxglove views off)": dict(foxglove=FoxgloveConfig(enabled=False)),
        "+ Foxglove views, no camera images": dict(foxglove=FoxgloveConfig(camera_images=False)),
        "+ Foxglove views, camera raw (RawImage)": dict(foxglove=FoxgloveConfig(camera_format="raw")),
        "+ Foxglove views, camera png (CompressedImage)": dict(foxglove=FoxgloveConfig(camera_format="png")),
        "+ Foxglove views, camera jpeg (default)": dict(foxglove=FoxgloveConfig()),
    }
    rows = {}
    for name, kw in variants.items():
        if "before" in kw and kw["before"] is None:
            print(f"skipped {name!r}: git or commit {BEFORE_COMMIT} not available")
            continue
        r = rewrite(inputs, info, work / f"v{len(rows)}.mcap", scenario, kw.get("foxglove"), kw.get("before"))
        r["kb_per_vessel_minute"] = r["bytes"] / 1000 / vessel_min
        rows[name] = r
    base = rows.get(f"before the Foxglove channels ({BEFORE_COMMIT})", next(iter(rows.values())))
    print(f"\nrecording size, complex scenario, {n_usv} vessels x {steps} steps ({vessel_min:.1f} vessel-minutes of sim time), "
          f"MCAP zstd chunks; same run re-written through each recorder variant")  # fmt: skip
    print(f"{'variant':52} {'file kB':>9} {'kB / vessel-min':>16} {'vs before':>10}")
    for name, r in rows.items():
        print(f"{name:52} {r['bytes'] / 1000:9.1f} {r['kb_per_vessel_minute']:16.1f} {r['bytes'] / base['bytes']:9.2f}x")
    frames = camera_frame_sizes(inputs)
    print("\nmean bytes per camera frame (64x64 RGB, complex-scenario noise, glare, turbidity):")
    for k, v in frames.items():
        print(f"  {k:32} {v:8.0f}")
    default = rows["+ Foxglove views, camera jpeg (default)"]
    print("\nuncompressed message bytes per vessel-minute by channel group (default variant):")
    for g, b in default["groups"].items():
        print(f"  {g:32} {b / 1000 / vessel_min:8.1f} kB")
    result = {
        "what": "MCAP recording size of one real complex-scenario fleet run (./fleet up --mode lockstep --bundle baseline:frontier "
                "--record), re-written through each recorder variant (same samples, same log times)",
        "command": "benchmarks/recording_size.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "n_usv": n_usv, "steps": steps, "dt_s": scenario.dt, "vessel_minutes": vessel_min, "seed": args.seed,
        "fleet_wall_s": wall_s, "live_recording_bytes": live.stat().st_size,
        "variants": {k: {"bytes": v["bytes"], "kb_per_vessel_minute": round(v["kb_per_vessel_minute"], 2), "vs_before": round(v["bytes"] / base["bytes"], 3),
                         "message_bytes_by_group": v["groups"]} for k, v in rows.items()},
        "camera_bytes_per_frame": {k: round(v, 1) for k, v in frames.items()},
        "compression": "zstd chunks of 1 MiB (mcap Writer default)",
    }  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {args.out}")
    figure(work / f"v{list(rows).index('+ Foxglove views, camera jpeg (default)')}.mcap", Path(args.figure))
    return 0


if __name__ == "__main__":
    sys.exit(main())
