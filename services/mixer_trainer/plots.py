"""Learning-curve PNG from a run's metrics.csv (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.mixer_trainer.trainer import read_metrics

PANELS = (
    ("charts/coverage", "coverage rate"),
    ("charts/episodic_return", "episodic return"),
    ("charts/collisions", "collisions / episode"),
    ("losses/td_loss", "TD loss (Huber)"),
)


def _smooth(v: np.ndarray, k: int) -> np.ndarray:
    if len(v) < k or k <= 1:
        return v
    return np.convolve(v, np.ones(k) / k, mode="valid")


def _per_step_mean(rows: np.ndarray) -> np.ndarray:
    """Rows sharing an env_step (the E worlds of a round end together) averaged into one point."""
    steps, inverse = np.unique(rows[:, 0], return_inverse=True)
    return np.stack([steps, np.bincount(inverse, rows[:, 1]) / np.bincount(inverse)], axis=1)


def learning_curve(metrics_csv: str | Path, png: str | Path, title: str = "", demo_steps: int = 0) -> Path:
    """Four panels against environment steps: raw points and a moving mean of the per-round means.

    `demo_steps` > 0 shades the demonstration phase (episodes acted by the classical planner)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = read_metrics(metrics_csv) if Path(metrics_csv).exists() else {}
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5))
    for ax, (key, label) in zip(axes.flat, PANELS):
        rows = data.get(key)
        if rows is not None and len(rows):
            ax.plot(rows[:, 0], rows[:, 1], ".", alpha=0.3, ms=3)
            means = _per_step_mean(rows)
            k = max(1, len(means) // 20)
            sm = _smooth(means[:, 1], k)
            ax.plot(means[k - 1 :, 0] if k > 1 and len(means) >= k else means[:, 0], sm, "-", lw=1.5)
        if demo_steps > 0:
            ax.axvspan(0, demo_steps, color="tab:green", alpha=0.12, lw=0, label="demonstrator acts")
            ax.legend(loc="best", fontsize=8)
        ax.set_title(label)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return Path(png)
