"""Encoder pretraining on labelled simulator frames (auxiliary targets), CleanRL-style: top to bottom.

Frames come from the real simulator through the real preprocessing (`PerceptionPipeline.prepare`),
so the encoders see exactly what they will see in deployment. Targets, from the truth:
- vision: per camera sector (8 over the 90° view), is a surface object there, and how far
  (nearest edge / 60 m);
- sonar: per sonar sector (8 over 130°), is any object there, how far, and is a submerged one;
- state: distances to the four quay walls (/50 m, clipped) and speed (/3 m/s).
Held-out scores come from episodes with seeds never used for training.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

N_SECTORS = 8
TARGET_RANGE_M = 60.0


@dataclass(frozen=True)
class PretrainConfig:
    """The recipe (recorded in the bundle's card)."""

    minutes: float = 8.0
    """Wall-clock budget for the optimisation loop (data generation comes on top)."""
    train_episodes: int = 6
    """Simulated episodes per scenario for training data (8 + 4 vessels a step)."""
    steps_per_episode: int = 120
    """Decision steps kept per episode."""
    heldout_episodes: int = 1
    """Episodes per scenario on held-out seeds for the card's scores."""
    scenarios: tuple[str, ...] = ("simple", "complex")
    seed: int = 0
    heldout_seed: int = 10_000
    batch_size: int = 32
    train_points: int = 128
    """Sonar points per training cloud (a random subset of the 1024): 8× cheaper, max-pooling barely cares."""
    lr: float = 2e-3
    threads: int = 2
    resnet_width: int = 32
    sonar_state_share: float = 0.3
    """Share of the training budget for the PointNet and state MLP (the rest trains the ResNet)."""


# ----------------------------------------------------------------------------- labels


def _sector_hits(bearing_O: np.ndarray, half_O: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(O, S) True where an object's angular extent overlaps sector s of [lo, hi]."""
    edges = np.linspace(lo, hi, N_SECTORS + 1)
    return (bearing_O[:, None] + half_O[:, None] >= edges[None, :-1]) & (bearing_O[:, None] - half_O[:, None] <= edges[None, 1:])


def aux_targets(truth, usv: int, cfg) -> dict[str, np.ndarray]:
    """Auxiliary targets of one vessel from the truth (see module docstring)."""
    me = truth.usv[usv].astype(float)
    obs = truth.obstacles.astype(float)
    others = np.delete(truth.usv.astype(float), usv, axis=0)
    pos = np.concatenate([obs[:, :2], others[:, :2]])
    rad = np.concatenate([obs[:, 2], np.full(len(others), cfg.usv_radius)])
    sub = np.concatenate([obs[:, 5] > 0.5, np.zeros(len(others), bool)])
    rel = pos - me[:2]
    d = np.linalg.norm(rel, axis=1)
    b = np.angle(np.exp(1j * (np.arctan2(rel[:, 1], rel[:, 0]) - me[2])))
    half = np.arcsin(np.clip(rad / np.maximum(d, 1e-6), 0, 1))
    edge = np.maximum(d - rad, 0.0)
    near = edge < TARGET_RANGE_M

    def occ_range(sel: np.ndarray, fov: float) -> tuple[np.ndarray, np.ndarray]:
        hits = _sector_hits(b[sel], half[sel], -fov / 2, fov / 2)
        occ = hits.any(axis=0).astype(np.float32)
        rng = np.where(hits, edge[sel][:, None], TARGET_RANGE_M).min(axis=0, initial=TARGET_RANGE_M) / TARGET_RANGE_M
        return occ, rng.astype(np.float32)

    v_occ, v_rng = occ_range(near & ~sub, cfg.camera_fov)
    s_occ, s_rng = occ_range(near, cfg.sonar_fov)
    s_sub, _ = occ_range(near & sub, cfg.sonar_fov)
    x, y = me[0], me[1]
    walls = np.clip(np.array([x, cfg.map_w - x, y, cfg.map_h - y]) / 50.0, 0, 1)
    state = np.concatenate([walls, [me[3] / cfg.max_speed]]).astype(np.float32)
    return {"v_occ": v_occ[::-1].copy(), "v_rng": v_rng[::-1].copy(), "s_occ": s_occ, "s_rng": s_rng, "s_sub": s_sub, "state": state}


# ----------------------------------------------------------------------------- data


def generate(scenario: str, episodes: int, steps: int, seed: int, progress=None) -> dict[str, np.ndarray]:
    """Run the simulator with persistent random headings; one sample per vessel per step."""
    from services.perception.encoders import random_bundle
    from services.perception.pipeline import PerceptionPipeline
    from services.sim.config import make_config
    from services.sim.core import BatchedSim

    cfg = make_config(scenario)
    enc = random_bundle()  # encoders are not run here; the pipeline only needs a spec
    rng = np.random.default_rng(seed)
    out: dict[str, list] = {k: [] for k in ("img", "pts", "state_in", "v_occ", "v_rng", "s_occ", "s_rng", "s_sub", "state")}
    for ep in range(episodes):
        sim = BatchedSim(cfg, batch=1, seed=seed + ep)
        pipes = [PerceptionPipeline(i, cfg.n_usv, cfg, enc) for i in range(cfg.n_usv)]
        act = rng.integers(1, 9, (1, cfg.n_usv))
        for k in range(steps):
            truth = sim.truth(0)
            msgs = sim.sensor_messages_batch(0)
            for i, p in enumerate(pipes):
                q = p.prepare(sim.time_s, msgs[i])
                if k < 2:
                    continue
                t = aux_targets(truth, i, cfg)
                out["img"].append(q.image_HW3)
                out["pts"].append(q.cloud_N3.astype(np.float16))
                out["state_in"].append(q.state_S)
                for key in ("v_occ", "v_rng", "s_occ", "s_rng", "s_sub", "state"):
                    out[key].append(t[key])
            change = rng.random((1, cfg.n_usv)) < 0.15
            act = np.where(change, rng.integers(0, 9, (1, cfg.n_usv)), act)
            sim.step(act)
            if progress is not None:
                progress.update(1)
    return {k: np.stack(v) for k, v in out.items()}


def _concat(parts: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


# ----------------------------------------------------------------------------- training


def _heads(enc_cfg):
    from torch import nn

    return nn.ModuleDict(
        {
            "vision": nn.Linear(enc_cfg.vision_dim, 2 * N_SECTORS),
            "sonar": nn.Linear(enc_cfg.sonar_dim, 3 * N_SECTORS),
            "state": nn.Linear(enc_cfg.state_dim, 5),
        }
    )


def _losses(enc, heads, batch, parts: tuple[str, ...] = ("vision", "sonar", "state")):
    """Auxiliary losses and predictions of the requested encoders only (each trains on its own)."""
    import torch
    import torch.nn.functional as F

    S = N_SECTORS
    out, preds = {}, {}
    if "vision" in parts:
        img = (batch["img"].permute(0, 3, 1, 2).float() / 127.5 - 1.0).contiguous(memory_format=torch.channels_last)
        hv = heads["vision"](enc.vision(img))
        out["vision_occ"] = F.binary_cross_entropy_with_logits(hv[:, :S], batch["v_occ"])
        out["vision_rng"] = (torch.abs(torch.sigmoid(hv[:, S:]) - batch["v_rng"]) * batch["v_occ"]).sum() / batch["v_occ"].sum().clamp(min=1)
        preds |= {"v_occ": hv[:, :S] > 0, "v_rng": torch.sigmoid(hv[:, S:])}
    if "sonar" in parts:
        hs = heads["sonar"](enc.sonar(batch["pts"].float() / enc.cfg.sonar_scale_m))
        out["sonar_occ"] = F.binary_cross_entropy_with_logits(hs[:, :S], batch["s_occ"])
        out["sonar_rng"] = (torch.abs(torch.sigmoid(hs[:, S : 2 * S]) - batch["s_rng"]) * batch["s_occ"]).sum() / batch["s_occ"].sum().clamp(min=1)
        out["sonar_sub"] = F.binary_cross_entropy_with_logits(hs[:, 2 * S :], batch["s_sub"])
        preds |= {"s_occ": hs[:, :S] > 0, "s_rng": torch.sigmoid(hs[:, S : 2 * S]), "s_sub": hs[:, 2 * S :] > 0}
    if "state" in parts:
        hst = heads["state"](enc.state(batch["state_in"].float()))
        out["state"] = F.mse_loss(hst, batch["state"])
        preds["state"] = hst
    return out, preds


def _to_torch(data: dict, idx: np.ndarray) -> dict:
    import torch

    return {k: torch.from_numpy(np.ascontiguousarray(v[idx])).float() if k != "img" else torch.from_numpy(np.ascontiguousarray(v[idx])) for k, v in data.items()}


def evaluate(enc, heads, data: dict, batch_size: int = 256) -> dict[str, float]:
    """Held-out scores: occupancy accuracy and F1 per head, range MAE (m) on occupied sectors,
    state RMSE; each with the score of a constant (training-prior) predictor alongside."""
    import torch

    enc.eval()
    agg: dict[str, list] = {k: [] for k in ("v_occ", "v_rng", "s_occ", "s_rng", "s_sub", "state")}
    with torch.inference_mode():
        for s in range(0, len(data["img"]), batch_size):
            b = _to_torch(data, np.arange(s, min(s + batch_size, len(data["img"]))))
            _, p = _losses(enc, heads, b)
            for k in agg:
                agg[k].append(p[k].float().numpy())
    enc.train()
    P = {k: np.concatenate(v) for k, v in agg.items()}
    res: dict[str, float] = {}
    for name, key in (("vision_occupancy", "v_occ"), ("sonar_occupancy", "s_occ"), ("sonar_submerged", "s_sub")):
        y, p = data[key] > 0.5, P[key] > 0.5
        tp, fp, fn = (y & p).sum(), (~y & p).sum(), (y & ~p).sum()
        res[f"{name}_acc"] = float((y == p).mean())
        res[f"{name}_f1"] = float(2 * tp / max(2 * tp + fp + fn, 1))
        res[f"{name}_acc_constant"] = float(max(y.mean(), 1 - y.mean()))
    for name, occ, key in (("vision_range_mae_m", "v_occ", "v_rng"), ("sonar_range_mae_m", "s_occ", "s_rng")):
        m = data[occ] > 0.5
        res[name] = float(np.abs(P[key] - data[key])[m].mean() * TARGET_RANGE_M) if m.any() else float("nan")
        res[name + "_constant"] = float(np.abs(data[key][m] - np.median(data[key][m])).mean() * TARGET_RANGE_M) if m.any() else float("nan")
    res["state_rmse"] = float(np.sqrt(np.mean((P["state"] - data["state"]) ** 2)))
    res["state_rmse_constant"] = float(np.sqrt(np.mean((data["state"] - data["state"].mean(axis=0)) ** 2)))
    return res


def pretrain(cfg: PretrainConfig, out_path: Path, plot_path: Path | None = None, log=print) -> dict:
    """Generate data, train, evaluate on held-out seeds, write the bundle (+ card + plot)."""
    import torch
    from tqdm import tqdm

    from services.perception.encoders import EncoderConfig, Encoders, make_bundle, parameter_counts, save_encoder_bundle

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    t0 = time.time()
    n_gen = len(cfg.scenarios) * (cfg.train_episodes + cfg.heldout_episodes) * cfg.steps_per_episode
    with tqdm(total=n_gen, desc="simulate + preprocess", unit="step") as bar:
        train = _concat([generate(s, cfg.train_episodes, cfg.steps_per_episode, cfg.seed + 100 * j, bar) for j, s in enumerate(cfg.scenarios)])
        held = _concat([generate(s, cfg.heldout_episodes, cfg.steps_per_episode, cfg.heldout_seed + 100 * j, bar) for j, s in enumerate(cfg.scenarios)])
    gen_s = time.time() - t0
    log(f"data: {len(train['img'])} training and {len(held['img'])} held-out frames in {gen_s:.0f} s")

    enc_cfg = EncoderConfig(resnet_width=cfg.resnet_width)
    enc, heads = Encoders(enc_cfg), _heads(enc_cfg)
    rng = np.random.default_rng(cfg.seed)
    history: list[dict] = []
    iterations: dict[str, int] = {}
    t1 = time.time()
    # The ResNet costs ~50x the PointNet and MLP per sample: each phase trains one group, so the
    # cheap encoders get thousands of steps in a fraction of the budget.
    phases = (("vision", ("vision",), 1.0 - cfg.sonar_state_share), ("sonar+state", ("sonar", "state"), cfg.sonar_state_share))
    for phase, parts, share in phases:
        params = [p for name in parts for p in [*getattr(enc, name).parameters(), *heads[name].parameters()]]
        opt = torch.optim.Adam(params, lr=cfg.lr)
        budget, t_phase, it = cfg.minutes * 60 * share, time.time(), 0
        with tqdm(total=int(budget), desc=f"train {phase}", unit="s") as bar:
            while (elapsed := time.time() - t_phase) < budget:
                for g in opt.param_groups:
                    g["lr"] = cfg.lr * 0.5 * (1 + np.cos(np.pi * elapsed / budget))  # cosine decay over the phase
                batch = _to_torch(train, rng.integers(0, len(train["img"]), cfg.batch_size))
                batch["pts"] = batch["pts"][:, rng.choice(batch["pts"].shape[1], cfg.train_points, replace=False)]
                losses, _ = _losses(enc, heads, batch, parts)
                total = sum(losses.values())
                opt.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(params, 5.0)
                opt.step()
                it += 1
                if it % 10 == 0:
                    history.append({"phase": phase, "it": it, "t_s": elapsed, **{k: v.item() for k, v in losses.items()}})
                    bar.set_postfix(loss=f"{total.item():.3f}", it=it)
                bar.n = int(min(elapsed, budget))
                bar.refresh()
        iterations[phase] = it
    scores = evaluate(enc, heads, held)
    log("held-out: " + ", ".join(f"{k}={v:.3f}" for k, v in scores.items()))
    card = {
        "trained": True,
        "recipe": asdict(cfg),
        "iterations": iterations,
        "train_frames": int(len(train["img"])),
        "heldout_frames": int(len(held["img"])),
        "data_seconds": round(gen_s, 1),
        "train_seconds": round(time.time() - t1, 1),
        "heldout": scores,
        "parameters": parameter_counts(enc),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    enc.eval()
    bundle = make_bundle(enc, card)
    bundle.card["feature_spec"] = bundle.spec.id
    save_encoder_bundle(bundle, out_path)
    out_path.with_suffix(".card.json").write_text(json.dumps(bundle.card, indent=2, sort_keys=True) + "\n")
    if plot_path is not None:
        _plot(history, scores, plot_path)
    log(f"wrote {out_path} ({out_path.stat().st_size / 1e6:.1f} MB), feature spec {bundle.spec.id}")
    return bundle.card


def _plot(history: list[dict], scores: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for phase in dict.fromkeys(h["phase"] for h in history):
        rows = [h for h in history if h["phase"] == phase]
        for k in rows[0]:
            if k not in ("phase", "it", "t_s"):
                a.plot([h["it"] for h in rows], [h[k] for h in rows], label=f"{k} ({phase})")
    a.set_xlabel("iteration of its phase")
    a.set_ylabel("training loss")
    a.set_yscale("log")
    a.legend(fontsize=7)
    a.set_title("encoder pretraining losses")
    names = ["vision_occupancy", "sonar_occupancy", "sonar_submerged"]
    x = np.arange(len(names))
    b.bar(x - 0.2, [scores[f"{n}_acc"] for n in names], 0.4, label="encoder")
    b.bar(x + 0.2, [scores[f"{n}_acc_constant"] for n in names], 0.4, label="constant predictor")
    b.set_xticks(x, [n.replace("_", "\n") for n in names], fontsize=8)
    b.set_ylim(0.5, 1.0)
    b.set_ylabel("held-out sector accuracy")
    b.legend(fontsize=8)
    b.set_title("held-out seeds")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
