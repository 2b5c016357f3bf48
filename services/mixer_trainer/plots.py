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


def learning_curve(metrics_csv: str | Path, png: str | Path, title: str = "") -> Path:
    """Four panels against environment steps: raw points and a moving mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = read_metrics(metrics_csv) if Path(metrics_csv).exists() else {}
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5))
    for ax, (key, label) in zip(axes.flat, PANELS):
        rows = data.get(key)
        if rows is not None and len(rows):
            ax.plot(rows[:, 0], rows[:, 1], ".", alpha=0.3, ms=3)
            k = max(1, len(rows) // 20)
            sm = _smooth(rows[:, 1], k)
            ax.plot(rows[k - 1 :, 0] if k > 1 and len(rows) >= k else rows[:, 0], sm, "-", lw=1.5)
        ax.set_title(label)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return Path(png)
