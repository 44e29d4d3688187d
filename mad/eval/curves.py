"""Learning curves over seeds (``mad plot``), like the paper's Fig. 8: mean and standard-deviation band per group.

Runs are grouped by name: a run directory ``NAME-seed3`` / ``NAME-s3`` / ``NAME_3`` joins group ``NAME``; any other
name is a group of its own. Each run's curve is its metric records (from ``metrics.jsonl``) smoothed by a moving
mean and resampled onto a common x grid (env steps, or training minutes), inside the range all its runs cover.
"""

from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mad.eval.plots import save_figure
from mad.utils.metrics import read_metrics

X_AXES = {"steps": ("step", "env steps"), "minutes": ("train_minutes", "training wall time (min)")}
_SEED_SUFFIX = re.compile(r"(-seed\d+|-s\d+|_\d+)$")


def group_name(run_dir: str | Path) -> str:
    return _SEED_SUFFIX.sub("", Path(run_dir).name)


def run_curve(run_dir: str | Path, metric: str, x: str = "steps", smooth: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) of ``metric`` in a run's ``metrics.jsonl``, y smoothed by a trailing mean over ``smooth`` records."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"no metrics.jsonl in {str(run_dir)!r}")
    key = X_AXES[x][0]
    rows = [(r[key], r[metric]) for r in read_metrics(path) if metric in r and key in r]
    if not rows:
        raise ValueError(f"{str(path)!r} has no records of {metric!r} with {key!r}")
    xs, ys = (np.asarray(v, dtype=np.float64) for v in zip(*rows, strict=True))
    return xs, trailing_mean(ys, smooth)


def trailing_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of each value and up to ``window - 1`` values before it: every record keeps its point (the first
    ones average over what there is), so a curve starts where the run's records start."""
    sums = np.concatenate([[0.0], np.cumsum(values)])
    index = np.arange(1, len(values) + 1)
    start = np.maximum(index - max(window, 1), 0)
    return (sums[index] - sums[start]) / (index - start)


def learning_curves_figure(
    run_dirs: Sequence[str | Path],
    out_png: str | Path,
    metrics: Sequence[str] = ("episode/success", "episode/return"),
    x: str = "steps",
    smooth: int = 5,
    points: int = 200,
) -> Path:
    """One panel per metric, one line (mean over the group's runs) and band (+/- one std) per group."""
    if x not in X_AXES:
        raise ValueError(f"x={x!r} is not allowed; choose one of {', '.join(X_AXES)}")
    if not run_dirs:
        raise ValueError("name at least one run directory")
    groups: dict[str, list[Path]] = defaultdict(list)
    for run in run_dirs:
        groups[group_name(run)].append(Path(run))
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.5 * len(metrics), 3.8), layout="constrained", squeeze=False)
    for ax, metric in zip(axes[0], metrics, strict=True):
        for name, runs in groups.items():
            curves = [run_curve(run, metric, x, smooth) for run in runs]
            low, high = max(c[0][0] for c in curves), min(c[0][-1] for c in curves)
            grid = np.linspace(low, high, points) if high > low else np.array([low])
            ys = np.stack([np.interp(grid, cx, cy) for cx, cy in curves])
            mean, std = ys.mean(0), ys.std(0)
            (line,) = ax.plot(grid, mean, label=f"{name} ({len(runs)} seed{'s' * (len(runs) > 1)})")
            ax.fill_between(grid, mean - std, mean + std, color=line.get_color(), alpha=0.2, linewidth=0)
        ax.set_xlabel(X_AXES[x][1])
        ax.set_title(metric)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return save_figure(fig, out_png, dpi=110)
