"""Learning-curve PNG from a run's metrics.csv (matplotlib, Agg backend)."""

from __future__ import annotations

import warnings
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


COMPARE_PANELS = (
    ("charts/coverage", "training episodes: coverage"),
    ("charts/collisions", "training episodes: collisions"),
    ("select/coverage", "validation (greedy, real pipeline): coverage"),
    ("charts/demo_agreement", "agreement with the demonstrator's labels"),
)


def _curve(rows: np.ndarray | None, grid: np.ndarray) -> np.ndarray:
    """A run's per-round means (smoothed over ~1/10 of the run) at the env steps of `grid`; NaN outside the run."""
    if rows is None or not len(rows):
        return np.full(len(grid), np.nan)
    means = _per_step_mean(rows)
    k = max(1, len(means) // 10)
    sm = _smooth(means[:, 1], k)
    x = means[k - 1 :, 0] if k > 1 and len(means) >= k else means[:, 0]
    out = np.interp(grid, x, sm)
    out[(grid < x[0]) | (grid > x[-1])] = np.nan
    return out


def compare_curves(groups: dict[str, list[str | Path]], png: str | Path, title: str = "", demo_steps: int = 0) -> Path:
    """One line per group (an agent), the mean over its runs (training seeds), the band their min and max.

    Panels: training-episode coverage and collisions (moving means of each run's per-round means) and the
    greedy validation evaluations (`experiment.select_every`), each run's points and the group's mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = {name: [read_metrics(Path(p) / "metrics.csv" if Path(p).is_dir() else p) for p in paths] for name, paths in groups.items()}
    end = max((rows[-1, 0] for runs in data.values() for m in runs for rows in m.values() if len(rows)), default=1.0)
    grid = np.linspace(0, end, 200)
    fig, axes = plt.subplots(1, len(COMPARE_PANELS), figsize=(5 * len(COMPARE_PANELS), 4.2))
    for ax, (key, label) in zip(axes, COMPARE_PANELS):
        for i, (name, runs) in enumerate(data.items()):
            colour = f"C{i}"
            if key.startswith("select/"):
                pts = [m[key] for m in runs if key in m and len(m[key])]
                for rows in pts:
                    ax.plot(rows[:, 0], rows[:, 1], "o", color=colour, alpha=0.45, ms=4)
                if pts:
                    steps = np.unique(np.concatenate([r[:, 0] for r in pts]))
                    mean = [np.mean([r[r[:, 0] == s, 1].mean() for r in pts if (r[:, 0] == s).any()]) for s in steps]
                    ax.plot(steps, mean, "-", color=colour, lw=1.8, label=f"{name} ({len(pts)} seed{'s' if len(pts) > 1 else ''})")
                continue
            curves = np.array([_curve(m.get(key), grid) for m in runs])
            with warnings.catch_warnings():  # env steps no run reached: NaN, not a warning
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, lo, hi = np.nanmean(curves, 0), np.nanmin(curves, 0), np.nanmax(curves, 0)
            ax.plot(grid, mean, "-", color=colour, lw=1.8, label=f"{name} ({len(runs)} seed{'s' if len(runs) > 1 else ''})")
            if len(runs) > 1:
                ax.fill_between(grid, lo, hi, color=colour, alpha=0.2, lw=0)
        if demo_steps > 0:
            ax.axvspan(0, demo_steps, color="tab:green", alpha=0.1, lw=0)
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(title + (" (green: the demonstrator acts)" if demo_steps > 0 else ""))
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return Path(png)


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m services.mixer_trainer.plots", description="Learning curves of several training runs, seeds shaded.")
    ap.add_argument("--group", action="append", required=True, metavar="NAME=RUN[,RUN...]", help="an agent and its runs (run folders or metrics.csv files)")
    ap.add_argument("--out", required=True, help="PNG to write")
    ap.add_argument("--title", default="")
    ap.add_argument("--demo-steps", type=int, default=0)
    args = ap.parse_args(argv)
    groups = {}
    for g in args.group:
        name, sep, runs = g.partition("=")
        if not sep or not runs:
            ap.error(f"--group {g!r}: want NAME=RUN[,RUN...]")
        groups[name] = [r for r in runs.split(",") if r]
    missing = [r for runs in groups.values() for r in runs if not (Path(r) / "metrics.csv" if Path(r).is_dir() else Path(r)).exists()]
    if missing:
        ap.error(f"no metrics.csv at {missing}")
    print(compare_curves(groups, args.out, args.title, args.demo_steps))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
