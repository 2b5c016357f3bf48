"""The fast learner computes what the learner of commit 642fe93 computed: losses, |δ|, gradients, weights.

`tests/data/learner_reference.npz` was written by `write_reference` running on the code at commit
642fe93 (the learner before it was made fast), from the batches `reference_batch` builds:

    git -C . archive 642fe93 services protocol | tar -x -C /tmp/old
    PYTHONPATH=/tmp/old .venv/bin/python tests/test_learner_speed_equivalence.py --write tests/data/learner_reference.npz

It holds, per case, the initial weights, the reported figures and |δ| of each of two updates, every
online parameter's gradient of the first, and the online and target weights after the second. The test loads the
initial weights into today's `Learner`, makes the same two updates and compares within float tolerance
(the trimmed and fused passes sum in another order).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

REFERENCE = Path(__file__).parent / "data" / "learner_reference.npz"
N, S, B = 3, 6, 12
CASES: dict[str, dict] = {
    "ggt-qmix-demo": {"agent": "ggt", "mixer": "qmix", "demo_loss": "margin"},
    "ggt-qmix-ce": {"agent": "ggt", "mixer": "qmix", "demo_loss": "ce"},
    "transformer-vdn": {"agent": "transformer", "mixer": "vdn", "demo_loss": "margin"},
    "mlp-iql": {"agent": "mlp", "mixer": "iql", "demo_loss": "margin"},
}
"""Agent × mixer × imitation-loss cases; each its own seed."""
AGENT_FIELDS = {
    "feature_dims": {"vision": 4, "sonar": 2, "state": 2}, "crop_size": 8, "d_model": 8, "n_layers": 2, "n_heads": 2,
    "ff_dim": 16, "kin_hidden": 8, "q_hidden": 8, "mlp_hidden": 8, "use_global": False,  # the reference predates the global view
}
"""A small network keeps the reference file small (< 200 kB); the code paths are the full-size ones."""


def reference_batch(seed: int) -> dict[str, np.ndarray]:
    """B replay rows of N agents in the perception layout: Self, contiguous valid tokens (≤ 11), padding after; one hole."""
    rng = np.random.default_rng(seed)
    cols: dict[str, np.ndarray] = {}
    for side in ("", "next_"):
        n_valid = rng.integers(0, 11, (B, N))
        mask = np.arange(16)[None, None] <= n_valid[..., None]
        mask[0, 0, 1] = n_valid[0, 0] < 2  # a hole before the last valid token
        kin = np.zeros((B, N, 16, 7), np.float32)
        kin[..., :2] = rng.uniform(-15, 15, (B, N, 16, 2))
        kin[..., 2:4] = rng.normal(0, 1.5, (B, N, 16, 2))
        kin[..., 4] = rng.uniform(1, 4, (B, N, 16))
        kin[..., 5] = rng.integers(1, 4, (B, N, 16))
        kin[..., 6] = rng.uniform(0.5, 1, (B, N, 16))
        kin[..., 0, :2], kin[..., 0, 5] = 0.0, 0
        kin[~mask] = 0.0
        cols[side + "features"] = rng.normal(size=(B, N, 8)).astype(np.float32)
        cols[side + "kinematics"] = kin
        cols[side + "mask"] = mask
        cols[side + "crop"] = rng.choice([-1.0, 0.0, 1.0], (B, N, 8, 8), p=[0.2, 0.5, 0.3]).astype(np.float16)
        cols[side + "state"] = rng.normal(size=(B, S)).astype(np.float32)
    cols["actions"] = rng.integers(0, 9, (B, N)).astype(np.uint8)
    cols["reward"] = rng.normal(size=B).astype(np.float32)
    cols["discount"] = np.where(rng.random(B) < 0.2, 0.0, 0.99**3).astype(np.float32)
    cols["demo"] = rng.random(B) < 0.5
    cols["weights"] = rng.uniform(0.3, 1.0, B).astype(np.float32)
    return cols


def make_learner(case: str):
    from services.mixer_trainer.config import AlgorithmConfig
    from services.mixer_trainer.learner import Learner
    from services.policy.model import AgentConfig

    c = CASES[case]
    alg = AlgorithmConfig(mixer=c["mixer"], demo_loss=c["demo_loss"], lr=3e-3, tau=0.2, mixing_embed_dim=4, hypernet_embed=8)
    torch.manual_seed(sorted(CASES).index(case))
    return Learner(alg, c["agent"], AgentConfig(**AGENT_FIELDS), N, S)


def _online(learner) -> list[tuple[str, torch.nn.Parameter]]:
    mixer = list(learner.mixer.named_parameters()) if learner.mixer is not None else []
    return [(f"agent.{k}", p) for k, p in learner.agent.named_parameters()] + [(f"mixer.{k}", p) for k, p in mixer]


def _weights(learner) -> dict[str, np.ndarray]:
    out = {f"online.{k}": p.detach().numpy().copy() for k, p in _online(learner)}
    out.update({f"target_agent.{k}": v.numpy().copy() for k, v in learner.target_agent.state_dict().items()})
    if learner.target_mixer is not None:
        out.update({f"target_mixer.{k}": v.numpy().copy() for k, v in learner.target_mixer.state_dict().items()})
    return out


def run_case(case: str, initial: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Two updates of `case` on its batch; `initial`: weights to start from (the reference's)."""
    learner = make_learner(case)
    if initial is not None:
        agent = {k.removeprefix("agent."): torch.from_numpy(v) for k, v in initial.items() if k.startswith("agent.")}
        learner.agent.load_state_dict(agent)
        learner.target_agent.load_state_dict(agent)
        if learner.mixer is not None:
            mixer = {k.removeprefix("mixer."): torch.from_numpy(v) for k, v in initial.items() if k.startswith("mixer.")}
            learner.mixer.load_state_dict(mixer)
            learner.target_mixer.load_state_dict(mixer)
    out = {f"init.agent.{k}": v.numpy().copy() for k, v in learner.agent.state_dict().items()}
    if learner.mixer is not None:
        out.update({f"init.mixer.{k}": v.numpy().copy() for k, v in learner.mixer.state_dict().items()})
    with torch.no_grad():  # the target nets differ from the online ones, as after training
        g = torch.Generator().manual_seed(7)
        for p in learner.target_agent.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.1)
    cols = reference_batch(sorted(CASES).index(case))
    weights = cols.pop("weights")
    for u in range(2):
        rep = learner.update(cols, weights)
        for k in ("td_loss", "q_mean", "grad_norm", "margin_loss", "demo_agreement"):
            out[f"u{u}.{k}"] = np.float64(rep[k])
        out[f"u{u}.td_abs"] = np.asarray(rep["td_abs"], np.float64)
        if u == 0:  # the first update's gradients; the second's show in the weights it leaves
            out.update({f"u0.grad.{k}": p.grad.numpy().copy() for k, p in _online(learner) if p.grad is not None})
    out.update({f"u1.{k}": v for k, v in _weights(learner).items()})
    return out


def write_reference(path: Path) -> None:
    """One flat float64 vector with the names and shapes beside it (one npz entry per array costs ~0.3 kB)."""
    arrays = {f"{case}/{k}": np.asarray(v) for case in CASES for k, v in run_case(case).items()}
    shapes = np.array([len(v.shape) for v in arrays.values()] + [d for v in arrays.values() for d in v.shape], np.int64)
    values = np.concatenate([v.astype(np.float64).ravel() for v in arrays.values()])
    np.savez_compressed(path, names=np.array(list(arrays)), shapes=shapes, values=values.astype(np.float32))


def load_reference(case: str) -> dict[str, np.ndarray]:
    with np.load(REFERENCE) as z:
        names, shapes, values = list(z["names"]), z["shapes"], z["values"]
    ndims, dims = shapes[: len(names)], iter(shapes[len(names) :].tolist())
    out, at = {}, 0
    for name, nd in zip(names, ndims):
        shape = tuple(next(dims) for _ in range(nd))
        size = int(np.prod(shape, dtype=np.int64))
        if name.startswith(case + "/"):
            out[name.split("/", 1)[1]] = values[at : at + size].reshape(shape)
        at += size
    return out


def _check(case: str) -> None:
    ref = load_reference(case)
    assert ref, f"{REFERENCE} has no case {case}"
    initial = {k.removeprefix("init."): v.copy() for k, v in ref.items() if k.startswith("init.")}
    got = run_case(case, initial)
    assert set(got) == set(ref), sorted(set(got) ^ set(ref))
    for k, want in ref.items():
        if k.endswith("demo_agreement") and np.isnan(want):
            assert np.isnan(got[k]), k
            continue
        np.testing.assert_allclose(np.asarray(got[k], np.float32), want, rtol=2e-4, atol=2e-5, err_msg=f"{case}: {k}")


def test_ggt_qmix_update_with_margin_demo_rows_equals_the_reference():
    _check("ggt-qmix-demo")


def test_ggt_qmix_update_with_cross_entropy_demo_rows_equals_the_reference():
    _check("ggt-qmix-ce")


def test_transformer_vdn_update_equals_the_reference():
    _check("transformer-vdn")


def test_mlp_iql_update_equals_the_reference():
    _check("mlp-iql")


def test_the_reference_batches_exercise_trimming_and_the_gated_mask():
    """The comparison means something: padded tails to cut, TRG edges that gate, a hole kept."""
    from services.mixer_trainer.learner import agent_batch
    from services.policy.model import AgentConfig, build_agent

    cols = reference_batch(0)
    mask = cols["mask"].reshape(-1, 16)
    assert 1 < (mask * np.arange(1, 17)).max(1).max() < 16 and (mask.sum(1) == 1).any()
    agent = build_agent("ggt", AgentConfig(**AGENT_FIELDS))
    batch = agent_batch(cols)
    gated = torch.isfinite(agent.mask(batch))
    dense = batch["mask"].unsqueeze(1) & batch["mask"].unsqueeze(2)
    assert (gated & dense).sum() < dense.sum()  # some valid pairs are not edges


if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] != "--write":
        sys.exit("usage: PYTHONPATH=OLD_CODE python tests/test_learner_speed_equivalence.py --write PATH")
    import services

    print(f"writing the reference from {Path(services.__file__).parent}")
    write_reference(Path(sys.argv[2]))
