"""Figures of the navigation benchmarks (:mod:`mad.eval.benchmarks`) from their cell records alone."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from mad.eval.plots import save_figure


def _grid(records: list[dict], method: str, key: str) -> tuple[list[float], list[float], np.ndarray]:
    """``key`` of ``method``'s cells as [sparsity, speed] over every method's axes, so that a grid still being
    filled shows its missing cells blank (NaN where a cell is missing or has no value)."""
    sparsities = sorted({r["sparsity"] for r in records})
    speeds = sorted({r["speed"] for r in records})
    values = np.full((len(sparsities), len(speeds)), np.nan)
    for r in records:
        if r["method"] == method and r.get(key) is not None:
            values[sparsities.index(r["sparsity"]), speeds.index(r["speed"])] = r[key]
    return sparsities, speeds, values


def _methods(records: list[dict]) -> list[str]:
    methods = sorted({r["method"] for r in records})
    if not methods:
        raise ValueError("no benchmark cells to plot")
    return methods


def plot_forest_success(records: list[dict], out_png: str | os.PathLike) -> Path:
    """Success-rate heat maps, one per method side by side (rows: m^2 per tree, columns: desired speed), each
    cell annotated in %: paper Fig. 11 b."""
    methods = _methods(records)
    fig, axes = plt.subplots(
        1, len(methods), figsize=(3.2 * len(methods) + 0.8, 3.6), squeeze=False, layout="constrained"
    )
    image = None
    for ax, method in zip(axes[0], methods, strict=True):
        sparsities, speeds, success = _grid(records, method, "success_rate")
        image = ax.imshow(100 * success, vmin=0, vmax=100, cmap="viridis", origin="lower", aspect="auto")
        for i in range(len(sparsities)):
            for j in range(len(speeds)):
                if not np.isnan(success[i, j]):
                    value = 100 * success[i, j]
                    ax.text(j, i, f"{value:.0f}", ha="center", va="center", fontsize=8,
                            color="black" if value > 60 else "white")  # fmt: skip
        ax.set_xticks(range(len(speeds)), [f"{v:g}" for v in speeds])
        ax.set_yticks(range(len(sparsities)), [f"{s:g}" for s in sparsities])
        ax.set_xlabel("desired max speed (m/s)")
        ax.set_title(method, fontsize=9)
    axes[0][0].set_ylabel("sparsity (m$^2$ per tree)")
    fig.colorbar(image, ax=axes[0].tolist(), label="success (%)", shrink=0.9)
    fig.suptitle("forest: success rate per cell", fontsize=10)
    return save_figure(fig, out_png, dpi=130)


def plot_forest_speed(records: list[dict], out_png: str | os.PathLike) -> Path:
    """Mean per-episode peak speed against the desired max speed, one panel per sparsity, one line per method,
    with the identity for reference: paper Fig. 11 c."""
    methods = _methods(records)
    sparsities = sorted({r["sparsity"] for r in records})
    fig, axes = plt.subplots(1, len(sparsities), figsize=(2.8 * len(sparsities), 3.0), squeeze=False, sharey=True)
    for ax, sparsity in zip(axes[0], sparsities, strict=True):
        for method in methods:
            cells = sorted((r for r in records if r["method"] == method and r["sparsity"] == sparsity),
                           key=lambda r: r["speed"])  # fmt: skip
            ax.plot([r["speed"] for r in cells], [r["peak_speed_mean"] for r in cells], "o-", ms=3, label=method)
        speeds = sorted({r["speed"] for r in records})
        ax.plot(speeds, speeds, color="0.6", lw=0.8, ls="--")
        ax.set_title(f"{sparsity:g} m$^2$ per tree", fontsize=9)
        ax.set_xlabel("desired max speed (m/s)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("peak speed (m/s), mean over episodes")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, out_png, dpi=130)
