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
    return save_figure(fig, out_png, dpi=110)


def _episode_steps(data: dict[str, np.ndarray], env: int) -> np.ndarray:
    """Steps whose recorded state belongs to the env's first episode (row ``env``)."""
    return np.flatnonzero(data["episode_index"][:, env] == env)


def _draw_env(ax, data: dict[str, np.ndarray], env: int, color) -> None:
    draw_scene(ax, data, env)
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
        elif data["terminated"][last, env]:
            outcome = "left arena"
        elif data["truncated"][last, env]:
            outcome = "time out"
    ax.set_title(
        f"env {env}: episode 1 of {n_episodes} ({outcome}, {steps.size} steps), v_max {data['max_speed'][env]:.1f} m/s",
        fontsize=9,
    )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def draw_scene(ax, data: dict[str, np.ndarray], row: int) -> None:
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


# ------------------------------------------------------------------------------------------------- grid maps
# Voxel classes of the grid figures, in drawing priority (a projection shows the highest class along its axis).
_UNKNOWN, _FREE, _GROUND_UNSEEN, _GROUND_SEEN, _UNSEEN, _SEEN = range(6)
_CLASS_COLORS = ("#ffffff", "#8fd68f", "#eee3d0", "#c9a77c", "#c4c4c4", "#6a2c9e")
_CLASS_LABELS = (
    "unknown (not seen, free)",
    "visible, free",
    "ground, not seen",
    "ground, visible",
    "occupied, not seen",
    "occupied, visible",
)
_NO_RETURN_COLOR = "#7fc8f8"
GIF_FRAMES = 60  # default cap on the animation's frames


def _grid_geometry(data: dict[str, np.ndarray]) -> dict:
    """Grid definition of a ``--grids`` rollout; ValueError when the file has no grid maps."""
    if "occupancy" not in data or "visibility" not in data or "grid_shape" not in data:
        raise ValueError(
            "this rollout has no grid maps (occupancy / visibility fields); record one with 'mad rollout --grids'"
        )
    shape = tuple(int(s) for s in data["grid_shape"])
    ranges = [tuple(float(v) for v in data[f"grid_{axis}_range"]) for axis in "xyz"]
    size = float(data["grid_voxel_size"])
    edges = [low + np.arange(count + 1) * size for (low, _), count in zip(ranges, shape, strict=True)]
    return {"shape": shape, "ranges": ranges, "voxel_size": size, "edges": edges}


def _check_index(name: str, value, count: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if not 0 <= value < count:
        raise ValueError(f"{name}={value} is out of range; allowed [0, {count - 1}] (the rollout has {count} {what})")
    return int(value)


def _resolve_env_step(data: dict[str, np.ndarray], env: int, step: int | None) -> tuple[int, int]:
    """Checked (env, step); ``step=None`` picks the last recorded step of the env's first episode."""
    steps, n_envs = data["episode_index"].shape
    env = _check_index("env", env, n_envs, "envs")
    if step is None:
        return env, int(_episode_steps(data, env)[-1])  # step 0 always belongs to the env's first episode
    return env, _check_index("step", step, steps, "steps")


def _quaternion_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _grid_frame(data: dict[str, np.ndarray], geometry: dict, env: int, step: int | None, row: int | None = None):
    """Everything one grid figure frame shows: maps, depth and pose of ``step`` (or, with ``step=None``, the
    first observation of episode ``row``)."""
    if step is None:
        prefix, index = "initial_", (row,)
        time = float(data["episode_start_step"][row]) * float(data["dt"])
    else:
        prefix, index = "", (step, env)
        row = int(data["episode_index"][step, env])
        time = (step + 1) * float(data["dt"])
    occupancy = data[f"{prefix}occupancy"][index].astype(bool)
    visibility = data[f"{prefix}visibility"][index].astype(bool)
    position = data[f"{prefix}position"][index].astype(np.float64)
    local = data[f"{prefix}local_rotation"][index].astype(np.float64)
    body = _quaternion_matrix(data[f"{prefix}quaternion"][index])
    # ground voxels: centre at or below the ground plane (the grid frame is yaw-only, so local z = world z - p_z)
    z_centres = geometry["edges"][2][:-1] + 0.5 * geometry["voxel_size"]
    ground = occupancy & (z_centres + position[2] <= float(data["ground_height"][row]) + 1e-6)
    classes = np.full(occupancy.shape, _UNKNOWN, dtype=np.int8)
    classes[visibility & ~occupancy] = _FREE
    classes[ground & ~visibility] = _GROUND_UNSEEN
    classes[ground & visibility] = _GROUND_SEEN
    classes[occupancy & ~ground & ~visibility] = _UNSEEN
    classes[occupancy & ~ground & visibility] = _SEEN
    camera = body @ data["camera_mount_rotation"][row].astype(np.float64)
    episodes_of_env = np.flatnonzero(data["episode_env"] == env)
    return {
        "step": step,
        "row": row,
        "episode_number": int(np.searchsorted(episodes_of_env, row)) + 1,
        "time": time,
        "episode_time": time - float(data["episode_start_step"][row]) * float(data["dt"]),
        "classes": classes,
        "occupancy": occupancy,
        "visibility": visibility,
        "ground": ground,
        "depth": data[f"{prefix}depth"][index] if f"{prefix}depth" in data else None,
        # camera centre and forward axis in the local (grid) frame
        "camera_origin": local.T @ (body @ data["camera_mount_offset"].astype(np.float64)),
        "camera_forward": local.T @ camera[:, 0],
    }


def _frame_label(frame: dict, env: int) -> str:
    where = "first observation" if frame["step"] is None else f"step {frame['step']}"
    return (
        f"env {env}, {where}, t = {frame['time']:.2f} s (episode row {frame['row']}: episode {frame['episode_number']} "
        f"of env {env}, {frame['episode_time']:.2f} s in)"
    )


def _class_cmap():
    from matplotlib.colors import BoundaryNorm, ListedColormap

    return ListedColormap(_CLASS_COLORS), BoundaryNorm(np.arange(len(_CLASS_COLORS) + 1) - 0.5, len(_CLASS_COLORS))


def _projections(classes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(top-down [X, Y] without the ground levels, side [X, Z]) class images: the highest class along the axis."""
    above = np.where(np.isin(classes, (_GROUND_SEEN, _GROUND_UNSEEN)), _UNKNOWN, classes)
    top = above.max(2)
    # a column whose only occupancy is ground shows what was seen above it (free or unknown)
    return top, classes.max(1)


def _fov_lines(frame: dict, data: dict[str, np.ndarray], plane: str) -> list[np.ndarray]:
    """Two segments [2, 2] of the camera's field-of-view edges (to max range) projected on ``plane``."""
    forward = frame["camera_forward"]
    origin = frame["camera_origin"]
    reach = float(data["max_range"])
    if plane == "xy":
        half = np.arctan(0.5 * float(data["width"]) / float(data["fx"]))
        angle = np.arctan2(forward[1], forward[0])
        start = origin[:2]
    else:
        half = np.arctan(0.5 * float(data["height"]) / float(data["fy"]))
        angle = np.arctan2(forward[2], np.hypot(forward[0], forward[1]))
        start = origin[[0, 2]]
    return [np.stack([start, start + reach * np.array([np.cos(a), np.sin(a)])]) for a in (angle - half, angle + half)]


def _setup_projection(ax, geometry: dict, axes: tuple[int, int], title: str) -> dict:
    """A class image on the (axes[0], axes[1]) plane of the grid with metre axes, voxel grid lines, the drone and
    its field of view; returns the artists that change per frame (``dynamic``, in drawing order)."""
    from matplotlib.collections import LineCollection

    cmap, norm = _class_cmap()
    (a0, a1), (b0, b1) = geometry["ranges"][axes[0]], geometry["ranges"][axes[1]]
    empty = np.zeros((geometry["shape"][axes[1]], geometry["shape"][axes[0]]), dtype=np.int8)
    image = ax.imshow(
        empty, cmap=cmap, norm=norm, origin="lower", extent=(a0, a1, b0, b1), interpolation="nearest", zorder=1
    )
    names = ("x forward (m)", "y left (m)", "z up (m)")
    ax.set_xlabel(names[axes[0]], fontsize=8)
    ax.set_ylabel(names[axes[1]], fontsize=8)
    ax.set_title(title, fontsize=9)
    ax.set_xlim(a0, a1)
    ax.set_ylim(b0, b1)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    # grid lines as artists drawn over the image: voxel faces light, whole metres darker
    segments, colors = [], []
    for along, (low, high) in ((0, (b0, b1)), (1, (a0, a1))):  # along: the axis the lines cross
        for value in geometry["edges"][axes[along]]:
            whole = abs(value - round(value)) < 1e-6
            segments.append([(value, low), (value, high)] if along == 0 else [(low, value), (high, value)])
            colors.append((0.45, 0.45, 0.45, 0.55) if whole else (0.6, 0.6, 0.6, 0.25))
    lines = LineCollection(segments, colors=colors, linewidths=0.4, zorder=2)
    ax.add_collection(lines)
    fov = [ax.plot([], [], "--", color="0.2", linewidth=0.9, zorder=5)[0] for _ in range(2)]
    length = max(2 * geometry["voxel_size"], 0.6)
    arrow = ax.annotate(
        "",
        xy=(length, 0.0),
        xytext=(0.0, 0.0),
        arrowprops={"arrowstyle": "-|>", "color": "k", "linewidth": 1.4, "shrinkA": 0, "shrinkB": 0},
        zorder=6,
    )
    (drone,) = ax.plot(0.0, 0.0, "o", markersize=7, markerfacecolor="#ffb000", markeredgecolor="k", zorder=7)
    return {"image": image, "fov": fov, "dynamic": [image, lines, *fov, arrow, drone]}


def _update_projection(panel: dict, frame: dict, data: dict[str, np.ndarray], projection: np.ndarray, plane: str):
    panel["image"].set_data(projection.T)
    for line, segment in zip(panel["fov"], _fov_lines(frame, data, plane), strict=True):
        line.set_data(segment[:, 0], segment[:, 1])


def _setup_depth(fig, ax, data: dict[str, np.ndarray], orientation: str = "vertical") -> dict:
    max_range = float(data["max_range"])
    cmap = plt.get_cmap("magma").with_extremes(over=_NO_RETURN_COLOR)
    empty = np.zeros((int(data["height"]), int(data["width"])))
    image = ax.imshow(empty, cmap=cmap, vmin=0.0, vmax=max_range, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])
    bar = fig.colorbar(image, ax=ax, extend="max", orientation=orientation, shrink=0.9, pad=0.02, aspect=30)
    bar.set_label(f"depth (m); light blue (arrow) = no return within {max_range:g} m", fontsize=8)
    bar.ax.tick_params(labelsize=7)
    ax.set_title(" ", fontsize=9)
    return {"image": image, "axes": ax, "dynamic": [image, ax.title]}


def _update_depth(panel: dict, frame: dict, data: dict[str, np.ndarray], prefix: str = "") -> None:
    depth = frame["depth"]
    max_range = float(data["max_range"])
    no_return = depth >= max_range
    panel["image"].set_data(np.where(no_return, 2.0 * max_range, depth))  # above vmax: drawn in the "over" colour
    panel["axes"].set_title(f"{prefix}depth frame ({no_return.mean():.0%} of pixels no return)", fontsize=9)


def _class_legend(fig, classes: Sequence[int], **kwargs):
    from matplotlib.patches import Patch

    handles = [
        Patch(facecolor=_CLASS_COLORS[c], edgecolor="0.4", linewidth=0.5, label=_CLASS_LABELS[c]) for c in classes
    ]
    from matplotlib.lines import Line2D

    handles.append(
        Line2D([], [], marker="o", linestyle="", markerfacecolor="#ffb000", markeredgecolor="k", label="drone (origin)")
    )
    handles.append(Line2D([], [], linestyle="--", color="0.25", label="camera field of view"))
    return fig.legend(handles=handles, fontsize=8, frameon=False, **kwargs)


def _map_counts(frame: dict) -> str:
    occupancy, visibility, ground = frame["occupancy"], frame["visibility"], frame["ground"]
    obstacle = occupancy & ~ground
    return (
        f"{int(visibility.sum())} of {visibility.size} voxels visible; obstacles {int(obstacle.sum())} "
        f"({int((obstacle & visibility).sum())} visible); ground {int(ground.sum())}"
    )


_FACE_SHADE = {(0, -1): 0.72, (0, 1): 0.86, (1, -1): 0.8, (1, 1): 0.66, (2, -1): 0.5, (2, 1): 1.0}


def _exposed_faces(members: np.ndarray, blockers: np.ndarray, geometry: dict):
    """Outer faces of the voxels ``members`` [X, Y, Z] whose neighbour is not in ``blockers``: (quads [F, 4, 3] in
    metres, voxel indices [F, 3], shade factors [F])."""
    size = geometry["voxel_size"]
    low = np.array([edges[0] for edges in geometry["edges"]])
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64) * size
    quads, indices, shades = [], [], []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        for sign in (-1, 1):
            neighbour = np.zeros_like(blockers)
            here, there = [slice(None)] * 3, [slice(None)] * 3
            here[axis], there[axis] = (slice(0, -1), slice(1, None)) if sign > 0 else (slice(1, None), slice(0, -1))
            neighbour[tuple(here)] = blockers[tuple(there)]
            index = np.argwhere(members & ~neighbour)
            corner = low + index * size
            corner[:, axis] += size * (sign > 0)
            quad = np.repeat(corner[:, None], 4, axis=1)
            quad[..., u] += square[:, 0]
            quad[..., v] += square[:, 1]
            quads.append(quad)
            indices.append(index)
            shades.append(np.full(len(index), _FACE_SHADE[axis, sign]))
    return np.concatenate(quads), np.concatenate(indices), np.concatenate(shades)


def _draw_voxels(ax, frame: dict, geometry: dict) -> None:
    """3-D voxel view: occupied-visible purple, occupied-unseen light grey, ground tan, visible free translucent
    green. All faces go into one ``Poly3DCollection`` (depth-sorted together): the outer faces of the solid voxels
    (obstacles and ground), and the faces of the visible free region that border unknown space or the grid edge."""
    from matplotlib.colors import to_rgba
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    classes = frame["classes"]
    solid = classes >= _GROUND_UNSEEN
    free = classes == _FREE
    alpha = {_FREE: 0.15, _GROUND_UNSEEN: 0.3, _GROUND_SEEN: 0.9, _UNSEEN: 0.28, _SEEN: 0.97}
    edge_alpha = {_FREE: 0.06, _GROUND_UNSEEN: 0.1, _GROUND_SEEN: 0.25, _UNSEEN: 0.12, _SEEN: 0.35}
    rgba = np.array([to_rgba(color) for color in _CLASS_COLORS])
    all_quads, all_faces, all_edges = [], [], []
    for members, blockers in ((solid, solid), (free, free | solid)):
        quads, index, shade = _exposed_faces(members, blockers, geometry)
        cls = classes[tuple(index.T)]
        faces = rgba[cls].copy()
        faces[:, :3] *= shade[:, None]
        faces[:, 3] = [alpha[c] for c in cls]
        edges = np.zeros_like(faces)
        edges[:, :3] = 0.15
        edges[:, 3] = [edge_alpha[c] for c in cls]
        all_quads.append(quads)
        all_faces.append(faces)
        all_edges.append(edges)
    quads = np.concatenate(all_quads)
    if len(quads):
        collection = Poly3DCollection(
            quads, facecolors=np.concatenate(all_faces), edgecolors=np.concatenate(all_edges), linewidths=0.3, zorder=1
        )
        ax.add_collection3d(collection)
    origin, forward = frame["camera_origin"], frame["camera_forward"]
    # the axes draw in zorder (computed_zorder=False), so the drone marks stay on top of the voxels
    ax.quiver(*origin, *(1.2 * forward), color="k", linewidth=1.6, arrow_length_ratio=0.3, zorder=5)
    ax.scatter([0.0], [0.0], [0.0], s=70, c="#ffb000", edgecolors="k", depthshade=False, zorder=6)
    (x0, x1), (y0, y1), (z0, z1) = geometry["ranges"]
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_zlim(z0, z1)
    ax.set_box_aspect((x1 - x0, y1 - y0, z1 - z0), zoom=1.15)
    ax.view_init(elev=28, azim=-128)
    ax.set_xlabel("x forward (m)", fontsize=8, labelpad=2)
    ax.set_ylabel("y left (m)", fontsize=8, labelpad=2)
    ax.set_zlabel("z up (m)", fontsize=8, labelpad=0)
    ax.tick_params(labelsize=7, pad=0)


def plot_grid(data: dict[str, np.ndarray], out_png: str | os.PathLike, env: int = 0, step: int | None = None) -> Path:
    """Grid maps of env ``env`` at step ``step`` of a ``mad rollout --grids`` file; writes ``out_png``.

    Panels: (a) 3-D voxel view in the drone-centred local frame (drone at the origin, the arrow is the camera's
    optical axis): occupied & visible voxels purple, occupied but never seen light grey, ground levels tan,
    visible free space translucent green; (b) the depth frame of that step (colour scale 0 .. max_range, pixels
    without a return in light blue); (c) top-down (highest class over z, ground levels left out) and (d) side
    (over y) projections, with the camera's field of view dashed. ``step=None``: the last recorded step of the
    env's first episode.
    """
    geometry = _grid_geometry(data)
    env, step = _resolve_env_step(data, env, step)
    frame = _grid_frame(data, geometry, env, step)
    (x0, x1), (y0, y1), (z0, z1) = geometry["ranges"]

    fig = plt.figure(figsize=(15.5, 7.6), layout="constrained")
    outer = fig.add_gridspec(1, 3, width_ratios=[1.45, 1.0, 1.0])
    ax3d = fig.add_subplot(outer[0], projection="3d", computed_zorder=False)
    _draw_voxels(ax3d, frame, geometry)
    ax3d.set_title("(a) occupancy and visibility in the local frame (arrow: camera axis)", fontsize=10)
    middle = outer[1].subgridspec(2, 1, height_ratios=[1.0, 1.0])
    ax_depth = fig.add_subplot(middle[0])
    if frame["depth"] is not None:
        _update_depth(_setup_depth(fig, ax_depth, data, "horizontal"), frame, data, "(b) ")
    else:
        ax_depth.axis("off")
    ax_text = fig.add_subplot(middle[1])
    ax_text.axis("off")
    right = outer[2].subgridspec(2, 1, height_ratios=[y1 - y0, z1 - z0])
    top, side = _projections(frame["classes"])
    ax_top = fig.add_subplot(right[0])
    panel = _setup_projection(ax_top, geometry, (0, 1), "(c) top-down: highest class over z (ground left out)")
    _update_projection(panel, frame, data, top, "xy")
    ax_side = fig.add_subplot(right[1], sharex=ax_top)
    panel = _setup_projection(ax_side, geometry, (0, 2), "(d) side: highest class over y")
    _update_projection(panel, frame, data, side, "xz")
    legend = _class_legend(fig, (_SEEN, _UNSEEN, _FREE, _GROUND_SEEN, _GROUND_UNSEEN, _UNKNOWN), loc="upper left")
    legend.set_bbox_to_anchor((0.0, 1.0), transform=ax_text.transAxes)
    shape = "x".join(map(str, geometry["shape"]))
    ax_text.text(
        0.0,
        0.45,
        f"{_map_counts(frame)}\ngrid {shape} voxels of {geometry['voxel_size']:g} m: x [{x0:g}, {x1:g}], "
        f"y [{y0:g}, {y1:g}], z [{z0:g}, {z1:g}] m\nfree on no return: {bool(data['grid_free_on_no_return'])}",
        fontsize=8,
        va="top",
        linespacing=1.5,
        transform=ax_text.transAxes,
    )
    fig.suptitle(f"{data['scene_kind']} rollout: {_frame_label(frame, env)}", fontsize=11)
    return save_figure(fig, out_png, dpi=100)


def animate_grid(
    data: dict[str, np.ndarray],
    out_gif: str | os.PathLike,
    env: int = 0,
    step: int | None = None,
    max_frames: int = GIF_FRAMES,
) -> Path:
    """GIF of the episode of env ``env`` that contains ``step`` (``None``: the env's first episode): per frame the
    depth image and the top-down / side projections of :func:`plot_grid` (no 3-D view), from the episode's first
    observation to its last recorded step, strided to at most ``max_frames`` frames (first and last included),
    played at about real time (2 to 12 frames per second). The static parts are drawn once and the changing
    artists blitted over them per frame."""
    from PIL import Image

    geometry = _grid_geometry(data)
    steps_total, n_envs = data["episode_index"].shape
    env = _check_index("env", env, n_envs, "envs")
    if isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer)) or max_frames < 2:
        raise ValueError(f"max_frames must be an integer >= 2, got {max_frames!r}")
    row = env if step is None else int(data["episode_index"][_check_index("step", step, steps_total, "steps"), env])
    steps = np.flatnonzero(data["episode_index"][:, env] == row)
    sequence: list[int | None] = [None, *steps.tolist()]  # None: the episode's first observation
    pick = np.unique(np.linspace(0, len(sequence) - 1, min(len(sequence), max_frames)).round().astype(int))
    sequence = [sequence[k] for k in pick]
    stride = len(steps) / max(1, len(sequence) - 1)
    fps = float(np.clip(1.0 / (stride * float(data["dt"])), 2.0, 12.0))
    _, _, (z0, z1) = geometry["ranges"]

    fig = plt.figure(figsize=(12.0, 4.6), dpi=80, layout="constrained")
    try:
        outer = fig.add_gridspec(1, 3, width_ratios=[1.15, 1.0, 1.0])
        ax_depth = fig.add_subplot(outer[0])
        panels = {"depth": _setup_depth(fig, ax_depth, data) if "depth" in data else None}
        if panels["depth"] is None:
            ax_depth.axis("off")
        ax_top = fig.add_subplot(outer[1])
        panels["top"] = _setup_projection(ax_top, geometry, (0, 1), "top-down (highest over z, no ground)")
        right = outer[2].subgridspec(2, 1, height_ratios=[z1 - z0, 0.9 * (z1 - z0)])
        panels["side"] = _setup_projection(fig.add_subplot(right[0]), geometry, (0, 2), "side (highest over y)")
        ax_legend = fig.add_subplot(right[1])
        ax_legend.axis("off")
        legend = _class_legend(fig, (_SEEN, _UNSEEN, _FREE, _GROUND_SEEN, _GROUND_UNSEEN, _UNKNOWN), loc="upper left")
        legend.set_bbox_to_anchor((0.0, 1.0), transform=ax_legend.transAxes)
        panels["title"] = fig.suptitle(" ", fontsize=10)
        panels["counts"] = ax_depth.text(0.0, -0.04, " ", fontsize=8, va="top", transform=ax_depth.transAxes)
        dynamic = [artist for key in ("depth", "top", "side") if panels[key] for artist in panels[key]["dynamic"]]
        dynamic += [panels["title"], panels["counts"]]

        _update_gif_frame(panels, _grid_frame(data, geometry, env, sequence[-1], row), data, env)
        fig.canvas.draw()  # lay out once, on the last (fullest) frame, then freeze the layout
        fig.set_layout_engine("none")
        for artist in dynamic:
            artist.set_animated(True)
        fig.canvas.draw()  # the static parts only
        background = fig.canvas.copy_from_bbox(fig.bbox)
        rgb = []
        for frame_step in sequence:
            _update_gif_frame(panels, _grid_frame(data, geometry, env, frame_step, row), data, env)
            fig.canvas.restore_region(background)
            for artist in dynamic:
                fig.draw_artist(artist)
            rgb.append(Image.fromarray(np.ascontiguousarray(np.asarray(fig.canvas.buffer_rgba())[..., :3])))
    finally:
        plt.close(fig)
    # one palette for all frames (from the first and last frame side by side): no flicker, smaller frame deltas
    sample = Image.new("RGB", (rgb[0].width * 2, rgb[0].height))
    sample.paste(rgb[0], (0, 0))
    sample.paste(rgb[-1], (rgb[0].width, 0))
    palette = sample.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    images = [frame.quantize(palette=palette, dither=Image.Dither.NONE) for frame in rgb]
    out = Path(out_gif)
    out.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(out, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    return out


def _update_gif_frame(panels: dict, frame: dict, data: dict[str, np.ndarray], env: int) -> None:
    if panels["depth"] is not None:
        _update_depth(panels["depth"], frame, data)
    top, side = _projections(frame["classes"])
    _update_projection(panels["top"], frame, data, top, "xy")
    _update_projection(panels["side"], frame, data, side, "xz")
    panels["title"].set_text(f"{data['scene_kind']} rollout: {_frame_label(frame, env)}")
    panels["counts"].set_text(_map_counts(frame).replace("; o", "\no"))


def save_figure(fig, out_png, dpi: int) -> Path:
    """Write ``fig`` as PNG (creating the folder) and close it."""
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out, dpi=dpi)
    finally:
        plt.close(fig)
    return out
