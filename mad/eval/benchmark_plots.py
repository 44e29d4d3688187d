"""Figures of the navigation benchmarks (:mod:`mad.eval.benchmarks`) from their cell records alone."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from mad.eval.plots import draw_scene, save_figure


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


def _showcases(records: list[dict], cell: dict[str, float]) -> list[tuple[str, dict]]:
    """(method, showcase) of every method's record at ``cell`` that has one, by method name."""
    picked = [(r["method"], r["showcase"]) for r in records
              if r.get("showcase") and all(r.get(axis) == value for axis, value in cell.items())]  # fmt: skip
    if not picked:
        raise ValueError(f"no benchmark cell at {cell} holds a showcase episode")
    return sorted(picked)


def _scene_arrays(showcase: dict) -> dict[str, np.ndarray]:
    """The showcase's scene as the rollout format's arrays (JSON lists back to arrays; masks bool even if empty)."""
    return {key: np.asarray(value, dtype=bool if key.endswith("_mask") else float)
            for key, value in showcase.items() if key not in SHOWCASE_EXTRAS}  # fmt: skip


SHOWCASE_EXTRAS = ("path", "outcome", "walker_paths", "dt", "drone_radius")  # the showcase's non-scene keys
_END_MARKERS = {"success": "*", "collision": "X", "out_of_arena": "s", "time_out": "o"}


def plot_trajectories(records: list[dict], out_png: str | os.PathLike, cell: dict[str, float], title: str) -> Path:
    """Top-down paths of every method in the same episode (the first scene of ``cell``; the same for every method
    by construction), the end of each marked by its outcome, walkers drawn as their paths over the longest
    flight: paper Fig. 11 a and Fig. 12."""
    picked = _showcases(records, cell)
    scene = _scene_arrays(picked[0][1])
    walker_paths = max((np.asarray(s.get("walker_paths", [])) for _, s in picked), key=len)
    low, high = scene["arena_low"][0], scene["arena_high"][0]
    width, depth = float(high[0] - low[0]), float(high[1] - low[1])
    rows = (len(picked) + 1) // 2  # legend rows below the axes
    height = 0.32 * depth + 1.2 + 0.3 * rows
    fig = plt.figure(figsize=(min(16.0, 0.36 * width + 1.5), height))
    bottom = (0.55 + 0.3 * rows) / height
    ax = fig.add_axes((0.07, bottom, 0.9, 1.0 - bottom - 0.45 / height))
    if walker_paths.size:
        count = walker_paths.shape[1]
        scene["cylinder_mask"][0, -count:] = False  # drawn as paths instead of at t = 0
        for m in range(count):
            ax.plot(walker_paths[:, m, 0], walker_paths[:, m, 1], color="0.5", lw=2.5, alpha=0.6, zorder=3)
    draw_scene(ax, scene, 0)
    for index, (method, showcase) in enumerate(picked):
        path = np.asarray(showcase["path"])
        color = plt.cm.tab10(index % 10)
        label = f"{method} ({showcase['outcome'].replace('_', ' ')}, {(len(path) - 1) * showcase['dt']:.1f} s)"
        ax.plot(path[:, 0], path[:, 1], color=color, lw=1.6, label=label, zorder=4)
        ax.plot(*path[-1, :2], _END_MARKERS[showcase["outcome"]], color=color, markeredgecolor="k", ms=9, zorder=5)
    ax.plot(*scene["start"][0, :2], "o", color="w", markeredgecolor="k", ms=7, zorder=5)
    ax.plot(*scene["target"][0, :2], "*", color="gold", markeredgecolor="k", ms=14, zorder=5)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=10)
    fig.legend(*ax.get_legend_handles_labels(), fontsize=8, loc="lower left", ncol=2, frameon=False)
    return save_figure(fig, out_png, dpi=130)


def plot_avoidance(records: list[dict], out_png: str | os.PathLike, cell: dict[str, float], method: str) -> Path:
    """One method's episode among walkers (paper Fig. 13): top-down, the drone's path coloured by time and the
    walkers' paths over the same time; beside it the drone's speed and its clearance to the nearest walker (the
    horizontal gap between the drone sphere and the walker's cylinder) against time."""
    showcase = dict(_showcases([r for r in records if r["method"] == method], cell))[method]
    scene = _scene_arrays(showcase)
    path, walkers = np.asarray(showcase["path"]), np.asarray(showcase["walker_paths"])  # [T, 3], [T, M, 2]
    dt = showcase["dt"]
    time = np.arange(len(path)) * dt
    radius = scene["cylinder_radius"][0, -walkers.shape[1] :]
    gap = np.linalg.norm(path[:, None, :2] - walkers, axis=-1) - radius - showcase["drone_radius"]
    fig, (top, side) = plt.subplots(1, 2, figsize=(12.0, 4.2), gridspec_kw={"width_ratios": [1.6, 1.0]})
    static = {**scene, "cylinder_mask": scene["cylinder_mask"].copy()}
    static["cylinder_mask"][0, -walkers.shape[1] :] = False  # the walkers are drawn as paths, not at t = 0
    draw_scene(top, static, 0)
    for m in range(walkers.shape[1]):
        top.plot(walkers[:, m, 0], walkers[:, m, 1], color="0.45", lw=1.0, zorder=3)
        top.add_patch(plt.Circle(walkers[-1, m], radius[m], color="0.45", zorder=3))
    points = top.scatter(path[:, 0], path[:, 1], c=time, cmap="viridis", s=4, zorder=4)
    top.plot(*scene["target"][0, :2], "*", color="gold", markeredgecolor="k", ms=14, zorder=5)
    fig.colorbar(points, ax=top, label="time (s)", shrink=0.8)
    top.set_title(f"{method}: {showcase['outcome'].replace('_', ' ')} among {walkers.shape[1]} walkers", fontsize=9)
    speed = np.linalg.norm(np.diff(path, axis=0), axis=-1) / dt
    side.plot(time[1:], speed, label="drone speed (m/s)")
    side.plot(time, gap.min(-1), label="clearance to the nearest walker (m)")
    side.axhline(0.0, color="0.5", lw=0.8, ls="--")
    side.set_xlabel("time (s)")
    side.legend(fontsize=8)
    side.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, out_png, dpi=130)
