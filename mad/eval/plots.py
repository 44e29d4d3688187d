"""Figures of saved rollouts (``docs/rollout_format.md``), drawn with matplotlib's Agg backend (no display needed)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import PatchCollection
from matplotlib.patches import Circle, Polygon, Rectangle

MAX_PANELS = 4  # default number of top-down panels (envs 0 .. 3)
_OBSTACLE = {"facecolor": "0.55", "edgecolor": "0.25", "linewidth": 0.5}
_FLOATING = {"facecolor": "0.8", "edgecolor": "0.35", "linewidth": 0.5}  # spheres (not standing on the ground)


def plot_rollout(
    data: dict[str, np.ndarray], out_png: str | os.PathLike, env_ids: Sequence[int] | None = None, n_frames: int = 8
) -> Path:
    """Top-down view per env plus a strip of env ``env_ids[0]``'s depth frames; writes ``out_png``.

    Each panel shows the scene of the env's *first* episode of the rollout (obstacles, start o, target *, the
    arena as a dashed box) and the trajectory of that episode in the env's colour; later episodes run in new
    scenes and are not drawn (the title says how many episodes the env ran). Obstacles entirely above the arena
    (the corridor ceiling) are left out. Depth frames are evenly spaced over the rollout, with one colour bar in
    metres; a frame after the env's first reset shows a new scene and is marked "new ep.".
    """
    n_envs = int(data["n_envs"])
    if env_ids is None:
        env_ids = list(range(min(n_envs, MAX_PANELS)))
    env_ids = [int(i) for i in env_ids]
    if not env_ids:
        raise ValueError("env_ids must name at least one env")
    bad = [i for i in env_ids if not 0 <= i < n_envs]
    if bad:
        raise ValueError(f"env_ids {bad} out of range; the rollout has {n_envs} envs")
    if n_frames < 0:
        raise ValueError(f"n_frames must be >= 0, got {n_frames}")
    has_depth = "depth" in data and n_frames > 0
    steps = data["position"].shape[0]
    frames = np.unique(np.linspace(0, steps - 1, n_frames).round().astype(int)) if has_depth else np.array([], int)

    low, high = data["arena_low"][env_ids], data["arena_high"][env_ids]
    span_x = float((high[:, 0] - low[:, 0]).max())
    span_y = float((high[:, 1] - low[:, 1]).max())
    n_cols = 1 if span_x > 4.0 * span_y else 2
    n_cols = min(n_cols, len(env_ids))
    n_rows = -(-len(env_ids) // n_cols)
    width = 13.0
    panel_h = max(1.2, (width / n_cols) * span_y / span_x + 0.6)
    depth_h = 2.2 if has_depth else 0.0
    fig = plt.figure(figsize=(width, n_rows * panel_h + depth_h + 0.4), layout="constrained")
    ratios = [panel_h] * n_rows + ([depth_h] if has_depth else [])
    grid = fig.add_gridspec(len(ratios), 1, height_ratios=ratios)
    top = grid[:n_rows].subgridspec(n_rows, n_cols)
    colors = plt.get_cmap("tab10")
    for k, env in enumerate(env_ids):
        ax = fig.add_subplot(top[k // n_cols, k % n_cols])
        _draw_env(ax, data, env, colors(env % 10))
    if has_depth:
        _draw_depth_strip(fig, grid[n_rows].subgridspec(1, len(frames)), data, env_ids[0], frames)
    fig.suptitle(
        f"{data['scene_kind']} rollout, policy {data['policy']}, {n_envs} envs x {steps} steps "
        f"(dt {float(data['dt']):.3g} s, seed {int(data['seed'])})"
    )
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out, dpi=110)
    finally:
        plt.close(fig)
    return out


def _episode_steps(data: dict[str, np.ndarray], env: int) -> np.ndarray:
    """Steps whose recorded state belongs to the env's first episode (row ``env``)."""
    return np.flatnonzero(data["episode_index"][:, env] == env)


def _draw_env(ax, data: dict[str, np.ndarray], env: int, color) -> None:
    _draw_scene(ax, data, env)
    start, target = data["start"][env], data["target"][env]
    steps = _episode_steps(data, env)
    path = np.concatenate([data["initial_position"][env][None, :2], data["position"][steps, env, :2]])
    ax.plot(path[:, 0], path[:, 1], color=color, linewidth=1.8, zorder=4)
    ax.plot(*start[:2], "o", color=color, markeredgecolor="k", markersize=7, zorder=5)
    ax.plot(*target[:2], "*", color=color, markeredgecolor="k", markersize=13, zorder=5)
    n_episodes = len(np.unique(data["episode_index"][:, env]))
    outcome = "running"
    if steps.size:
        last = steps[-1]
        if data["success"][last, env]:
            outcome = "success"
        elif data["collision"][last, env]:
            outcome = "collision"
        elif data["truncated"][last, env]:
            outcome = "time out / left arena"
    ax.set_title(
        f"env {env}: episode 1 of {n_episodes} ({outcome}, {steps.size} steps), v_max {data['max_speed'][env]:.1f} m/s",
        fontsize=9,
    )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _draw_scene(ax, data: dict[str, np.ndarray], row: int) -> None:
    """Top-down view of the scene of episode ``row``: obstacle footprints and the arena."""
    low, high = data["arena_low"][row], data["arena_high"][row]
    ceiling = float(high[2]) - 1e-3  # obstacles whose bottom is at or above the arena top are not drawn
    solid, floating = [], []
    mask = data["sphere_mask"][row]
    for center, radius in zip(data["sphere_center"][row][mask], data["sphere_radius"][row][mask], strict=True):
        if center[2] - radius < ceiling:
            floating.append(Circle(center[:2], radius))
    mask = data["box_mask"][row]
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T  # [8, 3]
    for center, half, rotation in zip(
        data["box_center"][row][mask], data["box_half_extent"][row][mask], data["box_rotation"][row][mask], strict=True
    ):
        corners = center + (signs * half) @ rotation.T  # world_from_box columns are the box axes
        if corners[:, 2].min() < ceiling:
            solid.append(Polygon(_convex_hull(corners[:, :2]), closed=True))
    mask = data["cylinder_mask"][row]
    for center, radius, z_range in zip(
        data["cylinder_center"][row][mask],
        data["cylinder_radius"][row][mask],
        data["cylinder_z_range"][row][mask],
        strict=True,
    ):
        if z_range[0] < ceiling:
            solid.append(Circle(center, radius))
    ax.add_collection(PatchCollection(solid, **_OBSTACLE, zorder=2))
    ax.add_collection(PatchCollection(floating, **_FLOATING, zorder=2))
    ax.add_patch(Rectangle(low[:2], *(high[:2] - low[:2]), fill=False, linestyle="--", edgecolor="0.4", zorder=1))
    margin = 0.5
    ax.set_xlim(low[0] - margin, high[0] + margin)
    ax.set_ylim(low[1] - margin, high[1] + margin)
    ax.set_aspect("equal")


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull of 2-d points [P, 2] (Andrew's monotone chain)."""
    pts = sorted(map(tuple, np.round(points, 9)))
    if len(pts) <= 2:
        return np.array(pts)

    def cross(o, a, b) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def chain(sequence):
        out: list = []
        for p in sequence:
            while len(out) >= 2 and cross(out[-2], out[-1], p) <= 0:
                out.pop()
            out.append(p)
        return out[:-1]

    return np.array(chain(pts) + chain(reversed(pts)))


def _draw_depth_strip(fig, grid, data: dict[str, np.ndarray], env: int, frames: np.ndarray) -> None:
    max_range = float(data["max_range"])
    dt = float(data["dt"])
    image = None
    axes = []
    for k, t in enumerate(frames):
        ax = fig.add_subplot(grid[0, k])
        image = ax.imshow(data["depth"][t, env], cmap="magma", vmin=0.0, vmax=max_range, interpolation="nearest")
        label = f"t={(t + 1) * dt:.2f} s"
        if data["episode_index"][t, env] != env:
            label += " (new ep.)"
        ax.set_title(label, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
        axes.append(ax)
    axes[0].set_ylabel(f"env {env} depth", fontsize=8)
    bar = fig.colorbar(image, ax=axes, shrink=0.9, pad=0.01)
    bar.set_label(f"depth (m), {max_range:g} = no return", fontsize=8)
