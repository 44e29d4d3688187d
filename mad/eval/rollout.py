"""Rollout dump: run a scripted policy in :class:`~mad.envs.navigation.NavigationEnv` and save every step to ``.npz``.

The file format (field names, shapes, units, frames, time alignment) is documented in ``docs/rollout_format.md``;
:data:`FORMAT_VERSION` is stored in every file. In short:

- per step ``[steps, n_envs, ...]``: the state *after* action ``t`` (pre-reset for envs whose episode ended at
  ``t``, taken from ``info["final_state"]``) and the observation rendered from it (``info["final_observation"]``),
  the action, the clipped command, the reward and its terms, and the episode flags;
- per episode ``[n_episodes, ...]``: everything an auto-reset re-samples (scene, dynamics parameters, camera mount,
  desired max speed) and the episode's first observation (``initial_*``). Rows ``0 .. n_envs - 1`` are the
  episodes running at the start of the rollout (row ``i`` is env ``i``), so ``data["target"][i]`` is env ``i``'s
  first target; every auto-reset appends a row, and ``episode_index[t, i]`` names the row of step ``t``;
- scalars: ``dt``, camera intrinsics and mount offset, scene kind, seed, policy and the resolved config as JSON;
- with ``NavigationConfig.grid_maps`` (``mad rollout --grids``): the robocentric occupancy / visibility maps per
  step (``occupancy``, ``visibility`` bool ``[steps, n_envs, X, Y, Z]``, same alignment as ``depth``) and per
  episode (``initial_occupancy``, ``initial_visibility``), plus the grid definition (``grid_*`` scalars).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from mad.config import to_dict
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.envs.policies import POLICIES, Policy, make_policy
from mad.sim import dynamics
from mad.sim.camera import Camera
from mad.sim.dynamics import QuadState
from mad.sim.frames import body_rotation, heading_yaw, matrix_to_quaternion, yaw_rotation
from mad.sim.scene import Scene
from mad.utils.io import atomic_write

FORMAT_VERSION = 1
GRID_MAPS = ("occupancy", "visibility")  # observation keys of NavigationConfig.grid_maps, stored as [..., X, Y, Z]
GRID_INDEX_ORDER = (
    "C order over [X, Y, Z]: flat = (ix * Y + iy) * Z + iz; ix local x forward, iy local y left, iz up; "
    "voxel (0,0,0) corner at (x_range[0], y_range[0], z_range[0]) of the drone-centred local frame"
)


def _np(x: Tensor) -> np.ndarray:
    """A detached CPU copy (``Tensor.numpy`` shares memory, and the env writes resets in place)."""
    return x.detach().cpu().numpy().copy()


def _state_fields(state: QuadState) -> dict[str, np.ndarray]:
    rotation = body_rotation(state.thrust, state.heading)
    return {
        "position": _np(state.position),
        "velocity": _np(state.velocity),
        "thrust": _np(state.thrust),
        "heading": _np(state.heading),
        "quaternion": _np(matrix_to_quaternion(rotation)),
        "yaw": _np(heading_yaw(state.heading)),
        "local_rotation": _np(yaw_rotation(state.heading)),
    }


def _grid_maps(env: NavigationEnv, obs: dict[str, Tensor], ids: Tensor | None = None) -> dict[str, np.ndarray]:
    """The observation's grid maps as bool ``[n, X, Y, Z]`` (a reshape of the flat ``[n, V]`` maps, C order)."""
    if env.grid is None:
        return {}
    out = {}
    for key in GRID_MAPS:
        value = obs[key] if ids is None else obs[key][ids]
        out[key] = _np(value).reshape(value.shape[0], *env.grid.shape)
    return out


def scene_fields(scene: Scene) -> dict[str, np.ndarray]:
    """The arrays of a scene (row per env) under the names of the rollout format (what the top-down plots draw)."""
    return {
        "sphere_center": _np(scene.spheres.center),
        "sphere_radius": _np(scene.spheres.radius),
        "sphere_mask": _np(scene.spheres.mask),
        "box_center": _np(scene.boxes.center),
        "box_half_extent": _np(scene.boxes.half_extent),
        "box_rotation": _np(scene.boxes.rotation),
        "box_mask": _np(scene.boxes.mask),
        "cylinder_center": _np(scene.cylinders.center),
        "cylinder_radius": _np(scene.cylinders.radius),
        "cylinder_z_range": _np(scene.cylinders.z_range),
        "cylinder_mask": _np(scene.cylinders.mask),
        "ground_height": _np(scene.ground_height),
        "start": _np(scene.start),
        "target": _np(scene.target),
        "arena_low": _np(scene.arena_low),
        "arena_high": _np(scene.arena_high),
    }


def _episode_fields(env: NavigationEnv, ids: Tensor, obs: dict[str, Tensor]) -> dict[str, np.ndarray]:
    """What a reset samples for envs ``ids``, and their first state and observation (``initial_*``)."""
    out = {"episode_env": _np(ids).astype(np.int32), **scene_fields(env.scene.take(ids))}
    out.update({
        "max_speed": _np(env.max_speed[ids]),
        "drag": _np(env.params.drag[ids]),
        "lag": _np(env.params.lag[ids]),
        "acc_low": _np(env.params.acc_low[ids]),
        "acc_high": _np(env.params.acc_high[ids]),
        "camera_mount_rotation": _np(env.mount[ids]),
    })  # fmt: skip
    for key, value in _state_fields(env.state.take(ids)).items():
        out[f"initial_{key}"] = value
    out["initial_proprioception"] = _np(obs["proprioception"][ids])
    if "depth" in obs:
        out["initial_depth"] = _np(obs["depth"][ids])
    for key, value in _grid_maps(env, obs, ids).items():
        out[f"initial_{key}"] = value
    return out


def collect_rollout(
    env_cfg: NavigationConfig,
    steps: int,
    policy: str | Callable[[NavigationEnv], Policy],
    progress: bool | None = None,
    label: str | None = None,
) -> dict:
    """Run ``policy`` for ``steps`` control periods in a fresh env and return the rollout arrays (see module doc).

    ``policy``: a scripted policy name, or a function of the env that builds a policy (a trained agent; it sees
    the observation plus ``is_first``, like in :class:`~mad.algos.collect.Collector`); ``label`` names it in the
    metadata (default: the name). ``progress``: show a tqdm bar (None: only on a terminal).
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if isinstance(policy, str) and policy not in POLICIES:
        raise ValueError(f"policy={policy!r} is not allowed; choose one of {', '.join(POLICIES)}")
    env = NavigationEnv(env_cfg)
    act = make_policy(policy, env) if isinstance(policy, str) else policy(env)
    label = label or (policy if isinstance(policy, str) else "agent")
    n = env.n_envs
    obs = env.reset()
    is_first = torch.ones(n, dtype=torch.bool, device=env.device)
    every = torch.arange(n, device=env.device)
    episodes = [_episode_fields(env, every, obs)]
    current = np.arange(n, dtype=np.int32)  # episode row of each env
    n_episodes = n
    per_step: dict[str, list[np.ndarray]] = {}
    previous_done = np.ones(n, dtype=bool)  # step 0 starts every episode

    def record(key: str, value: np.ndarray) -> None:
        per_step.setdefault(key, []).append(value)

    with torch.no_grad():
        for _ in tqdm(range(steps), desc="rollout", unit="step", disable=(None if progress is None else not progress)):
            action = act({**obs, "is_first": is_first}).to(env.device, torch.float32)
            command = dynamics.clip_command(action, env.params)  # before step: a reset re-samples env.params
            obs, reward, terminated, truncated, info = env.step(action)
            is_first = terminated | truncated
            final = info["final_observation"]
            for key, value in _state_fields(info["final_state"]).items():
                record(key, value)
            record("action", _np(action))
            record("command", _np(command))
            record("proprioception", _np(final["proprioception"]))
            if "depth" in final:
                record("depth", _np(final["depth"]))
            for key, value in _grid_maps(env, final).items():
                record(key, value)
            record("reward", _np(reward))
            for name, term in info["reward_terms"].items():
                record(f"reward_{name}", _np(term))
            done = _np(terminated | truncated)
            record("terminated", _np(terminated))
            record("truncated", _np(truncated))
            record("success", _np(info["success"]))
            record("collision", _np(info["collision"]))
            record("episode_index", current.copy())
            record("episode_start", previous_done)
            previous_done = done
            if done.any():
                ids = np.flatnonzero(done)
                episodes.append(_episode_fields(env, torch.as_tensor(ids, device=env.device), obs))
                current[ids] = np.arange(n_episodes, n_episodes + ids.size, dtype=np.int32)
                n_episodes += ids.size

    data: dict[str, np.ndarray] = {key: np.stack(values) for key, values in per_step.items()}
    for key in episodes[0]:
        data[key] = np.concatenate([chunk[key] for chunk in episodes])
    data["episode_start_step"] = _episode_start_steps(data, n, steps)
    data.update(_metadata(env, env_cfg, steps, label))
    return data


def _episode_start_steps(data: dict[str, np.ndarray], n: int, steps: int) -> np.ndarray:
    """Index of each episode's first action: 0 for rows < n_envs, ``t + 1`` for a reset at step ``t``."""
    start = np.zeros(data["episode_env"].shape[0], dtype=np.int32)
    done = data["terminated"] | data["truncated"]
    row = n
    for t in range(steps):
        count = int(done[t].sum())
        start[row : row + count] = t + 1
        row += count
    return start


def _metadata(env: NavigationEnv, cfg: NavigationConfig, steps: int, policy: str) -> dict[str, np.ndarray]:
    camera = env.camera if env.camera is not None else Camera(cfg.camera, "cpu")
    return {
        "format_version": np.array(FORMAT_VERSION, dtype=np.int32),
        "dt": np.array(env.dt, dtype=np.float64),
        "n_envs": np.array(env.n_envs, dtype=np.int32),
        "steps": np.array(steps, dtype=np.int32),
        "seed": np.array(cfg.seed, dtype=np.int64),
        "policy": np.array(policy),
        "scene_kind": np.array(cfg.scene.kind),
        "render_depth": np.array(env.camera is not None),
        "gravity": np.array(cfg.dynamics.gravity, dtype=np.float64),
        "fx": np.array(camera.fx, dtype=np.float64),
        "fy": np.array(camera.fy, dtype=np.float64),
        "cx": np.array(camera.cx, dtype=np.float64),
        "cy": np.array(camera.cy, dtype=np.float64),
        "K": _np(camera.intrinsic_matrix).astype(np.float64),
        "width": np.array(cfg.camera.width, dtype=np.int32),
        "height": np.array(cfg.camera.height, dtype=np.int32),
        "max_range": np.array(cfg.camera.max_range, dtype=np.float64),
        "camera_mount_offset": np.array(cfg.camera.mount_offset, dtype=np.float64),
        "config": np.array(json.dumps(to_dict(cfg), sort_keys=True)),
        "grid_maps": np.array(env.grid is not None),
        **_grid_metadata(env),
    }


def _grid_metadata(env: NavigationEnv) -> dict[str, np.ndarray]:
    """Definition of the robocentric grid (only when the env builds grid maps)."""
    if env.grid is None:
        return {}
    grid = env.grid.cfg
    return {
        "grid_x_range": np.array(grid.x_range, dtype=np.float64),
        "grid_y_range": np.array(grid.y_range, dtype=np.float64),
        "grid_z_range": np.array(grid.z_range, dtype=np.float64),
        "grid_voxel_size": np.array(grid.voxel_size, dtype=np.float64),
        "grid_shape": np.array(env.grid.shape, dtype=np.int32),
        "grid_index_order": np.array(GRID_INDEX_ORDER),
        "grid_free_on_no_return": np.array(grid.free_on_no_return),
    }


def save_rollout(path: str | os.PathLike, data: dict[str, np.ndarray]) -> Path:
    """Write ``data`` to ``path`` with ``np.savez_compressed``, atomically (:func:`mad.utils.io.atomic_write`):
    readers never see a partial file. The name is used as given (no ``.npz`` is appended)."""
    return atomic_write(path, lambda f: np.savez_compressed(f, **data))


def load_rollout(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a file written by :func:`save_rollout` into a dict of arrays (no pickles)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"rollout file {str(path)!r} not found")
    try:
        with np.load(path, allow_pickle=False) as archive:
            data = {key: archive[key] for key in archive.files}
    except (OSError, ValueError) as error:
        raise ValueError(f"{str(path)!r} is not a readable .npz rollout: {error}") from error
    if "format_version" not in data or "position" not in data:
        raise ValueError(f"{str(path)!r} is not a rollout file (no format_version / position fields)")
    if int(data["format_version"]) != FORMAT_VERSION:
        raise ValueError(f"{str(path)!r} has rollout format {int(data['format_version'])}; expected {FORMAT_VERSION}")
    return data
