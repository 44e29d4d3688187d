"""Rollout dump: shapes, save/load, the time alignment of states, observations and episode tables, and the grid
maps of ``grid_maps=true`` rollouts."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mad.config import apply_overrides, from_dict
from mad.envs.navigation import REWARD_TERMS, NavigationConfig, proprioception
from mad.eval.rollout import GRID_INDEX_ORDER, collect_rollout, load_rollout, save_rollout
from mad.sim.camera import Camera
from mad.sim.dynamics import QuadState
from mad.sim.frames import body_rotation, quaternion_to_matrix
from mad.sim.geometry import Boxes, Cylinders, Spheres
from mad.sim.gridmap import Grid, current_visibility, occupancy, update_visibility
from mad.sim.scene import Scene
from mad.sim.visibility_history import make_history

GRID_FIELDS = ("occupancy", "visibility", "initial_occupancy", "initial_visibility", "grid_shape", "grid_voxel_size")


def config(*overrides: str) -> NavigationConfig:
    return apply_overrides(NavigationConfig(), ["n_envs=2", "camera.height=6", "camera.width=8", *overrides])


@pytest.fixture(scope="module")
def resetting():
    """Random policy with a 0.2 s time limit: every env truncates at steps 5, 11, ... (plus any collision)."""
    cfg = config("n_envs=3", "episode_time=0.2", "seed=3")
    return cfg, collect_rollout(cfg, 14, "random")


def t(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x))


def scene_row(data: dict, rows: np.ndarray) -> Scene:
    def get(name: str) -> torch.Tensor:
        return t(data[name][rows])

    return Scene(
        Spheres(get("sphere_center"), get("sphere_radius"), get("sphere_mask")),
        Boxes(get("box_center"), get("box_half_extent"), get("box_rotation"), get("box_mask")),
        Cylinders(get("cylinder_center"), get("cylinder_radius"), get("cylinder_z_range"), get("cylinder_mask")),
        get("ground_height"),
        get("start"),
        get("target"),
        get("arena_low"),
        get("arena_high"),
    )


@pytest.mark.parametrize("kind", ["cluttered", "forest", "corridor"])
@pytest.mark.parametrize("policy", ["random", "hover", "straight"])
def test_fields_and_shapes(kind, policy):
    cfg = config(f"scene.kind={kind}", "scene.n_obstacles=9")
    steps, n = 4, 2
    data = collect_rollout(cfg, steps, policy)
    e = data["episode_env"].shape[0]
    assert e >= n
    for key in ("position", "velocity", "thrust", "action", "command"):
        assert data[key].shape == (steps, n, 3) and data[key].dtype == np.float32, key
    assert data["quaternion"].shape == (steps, n, 4)
    assert data["yaw"].shape == (steps, n)
    assert data["local_rotation"].shape == (steps, n, 3, 3)
    assert data["depth"].shape == (steps, n, 6, 8)
    assert data["proprioception"].shape == (steps, n, 9)
    for key in ("reward", *(f"reward_{name}" for name in REWARD_TERMS)):
        assert data[key].shape == (steps, n), key
    for key in ("terminated", "truncated", "success", "collision", "episode_start"):
        assert data[key].shape == (steps, n) and data[key].dtype == bool, key
    assert data["episode_index"].shape == (steps, n)
    assert data["initial_position"].shape == (e, 3) and data["initial_depth"].shape == (e, 6, 8)
    assert data["target"].shape == (e, 3) and data["camera_mount_rotation"].shape == (e, 3, 3)
    assert data["acc_low"].shape == (e, 3) and data["drag"].shape == (e,)
    assert data["cylinder_z_range"].shape[-1] == 2 and data["box_rotation"].shape[-2:] == (3, 3)
    assert data["K"].shape == (3, 3) and data["camera_mount_offset"].shape == (3,)
    assert str(data["scene_kind"]) == kind and str(data["policy"]) == policy and int(data["seed"]) == cfg.seed
    assert from_dict(NavigationConfig, json.loads(str(data["config"]))) == cfg
    for key, value in data.items():
        if value.dtype.kind == "f":
            assert np.isfinite(value).all(), key
    assert (data["depth"] > 0).all() and (data["depth"] <= cfg.camera.max_range).all()
    np.testing.assert_array_equal(data["episode_env"][:n], np.arange(n))
    assert data["episode_start"][0].all()


def test_save_load_round_trip(tmp_path, resetting):
    _, data = resetting
    path = save_rollout(tmp_path / "sub" / "run.data", data)  # the name is kept as given
    assert path == tmp_path / "sub" / "run.data" and sorted(p.name for p in path.parent.iterdir()) == ["run.data"]
    assert path.stat().st_mode & 0o044  # readable by others (not mkstemp's private 0600)
    loaded = load_rollout(path)
    assert loaded.keys() == data.keys()
    for key, value in data.items():
        assert loaded[key].dtype == value.dtype, key
        np.testing.assert_array_equal(loaded[key], value, err_msg=key)
    with pytest.raises(FileNotFoundError, match="not found"):
        load_rollout(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a rollout"):
        load_rollout(tmp_path / "other.npz")


def test_alignment_at_resets(resetting):
    cfg, data = resetting
    done = data["terminated"] | data["truncated"]
    steps, n = done.shape
    assert done[5].all() and done[11].all()  # the time limit
    assert data["episode_env"].shape[0] == n + done.sum()
    camera = Camera(cfg.camera)
    for step in range(steps):
        rows = data["episode_index"][step]
        state = QuadState(*(t(data[key][step]) for key in ("position", "velocity", "thrust", "heading")))
        # the recorded observation is rendered from the recorded (pre-reset) state and its episode's scene
        expected = proprioception(state, t(data["target"][rows]), t(data["max_speed"][rows]))
        np.testing.assert_allclose(data["proprioception"][step], expected.numpy(), atol=1e-5)
        scene = scene_row(data, rows)
        origin, rotation = camera.pose(
            state.position, body_rotation(state.thrust, state.heading), t(data["camera_mount_rotation"][rows])
        )
        np.testing.assert_allclose(data["depth"][step], camera.render(scene, origin, rotation).numpy(), atol=1e-4)
        # reward terms are the unweighted terms of the total
        weights = cfg.reward
        total = data["reward_survival"][step] + sum(
            getattr(weights, name) * data[f"reward_{name}"][step] for name in REWARD_TERMS[1:]
        )
        np.testing.assert_allclose(data["reward"][step], total, rtol=1e-5, atol=1e-5)
        if step + 1 < steps:  # a reset starts a new episode row at the next step
            nxt = data["episode_index"][step + 1]
            np.testing.assert_array_equal(nxt != rows, done[step])
            np.testing.assert_array_equal(data["episode_start"][step + 1], done[step])
    # the new rows hold the reset state: start position, at rest, hovering, with their first observation
    new = np.arange(n, data["episode_env"].shape[0])
    np.testing.assert_array_equal(data["initial_position"][new], data["start"][new])
    np.testing.assert_array_equal(data["initial_velocity"][new], 0.0)
    np.testing.assert_allclose(data["initial_thrust"][new][:, 2], cfg.dynamics.gravity)
    first = QuadState(*(t(data[f"initial_{key}"]) for key in ("position", "velocity", "thrust", "heading")))
    expected = proprioception(first, t(data["target"]), t(data["max_speed"]))
    np.testing.assert_allclose(data["initial_proprioception"], expected.numpy(), atol=1e-5)
    assert set(data["episode_start_step"][new]) == {6, 12}
    for row in new:  # the row's first action follows the reset of its env
        env, start = data["episode_env"][row], data["episode_start_step"][row]
        assert done[start - 1, env] and data["episode_index"][start, env] == row
    # per-episode scenes differ across a reset, and the reset step still shows the old episode's state
    assert not np.allclose(data["target"][new[:n]], data["target"][:n])
    assert not np.allclose(data["position"][5], data["initial_position"][new[:n]])


def test_attitude_and_command_fields(resetting):
    _, data = resetting
    rotation = quaternion_to_matrix(t(data["quaternion"])).numpy()
    up = data["thrust"] / np.linalg.norm(data["thrust"], axis=-1, keepdims=True)
    np.testing.assert_allclose(rotation[..., :, 2], up, atol=1e-5)  # body z along the thrust
    assert (data["quaternion"][..., 0] >= 0).all()
    np.testing.assert_allclose(data["yaw"], np.arctan2(data["heading"][..., 1], data["heading"][..., 0]), atol=1e-6)
    np.testing.assert_allclose(data["local_rotation"][..., :2, 0], data["heading"], atol=1e-6)
    rows = data["episode_index"]
    np.testing.assert_array_equal(
        data["command"], np.clip(data["action"], data["acc_low"][rows], data["acc_high"][rows])
    )
    assert ((data["action"] >= data["acc_low"][rows]) & (data["action"] <= data["acc_high"][rows])).all()


def test_hover_keeps_position():
    data = collect_rollout(config("scene.kind=forest"), 30, "hover")
    assert not (data["terminated"] | data["truncated"]).any()
    drift = np.abs(data["position"] - data["initial_position"][:2][None]).max()
    assert drift < 1e-3
    np.testing.assert_allclose(data["command"], np.broadcast_to([0.0, 0.0, 9.81], data["command"].shape), atol=1e-6)


def test_straight_approaches_target():
    data = collect_rollout(config("scene.kind=corridor", "render_depth=false"), 30, "straight")
    assert not (data["terminated"] | data["truncated"]).any()
    distance = np.linalg.norm(data["position"] - data["target"][:2][None], axis=-1)
    initial = np.linalg.norm(data["initial_position"] - data["target"], axis=-1)
    assert (distance[-1] < initial - 0.5).all()
    assert (np.diff(distance, axis=0) < 0).all()
    assert "depth" not in data and "initial_depth" not in data and not bool(data["render_depth"])


def test_random_policy_is_seeded():
    a = collect_rollout(config("render_depth=false"), 3, "random")
    b = collect_rollout(config("render_depth=false"), 3, "random")
    c = collect_rollout(config("render_depth=false", "seed=1"), 3, "random")
    np.testing.assert_array_equal(a["action"], b["action"])
    assert not np.allclose(a["action"], c["action"])


def test_bad_arguments():
    with pytest.raises(ValueError, match="policy='fly'"):
        collect_rollout(config(), 2, "fly")
    with pytest.raises(ValueError, match="steps"):
        collect_rollout(config(), 0, "hover")


# ------------------------------------------------------------------------------------------------- grid maps
@pytest.fixture(scope="module", params=["exact", "anchors"])
def grids(request):
    """Grid maps on (either visibility history), random policy, 0.2 s episodes: resets after steps 5, 11, 17 (plus
    any collision)."""
    history = f"grid.history={request.param}"
    cfg = config("grid_maps=true", "episode_time=0.2", "seed=5", "scene.n_obstacles=40", history)
    return cfg, collect_rollout(cfg, 20, "random")


def test_grid_fields_and_shapes(grids, resetting):
    cfg, data = grids
    steps, n = data["reward"].shape
    e = data["episode_env"].shape[0]
    shape = Grid(cfg.grid).shape
    assert shape == (20, 20, 10)
    for key in ("occupancy", "visibility"):
        assert data[key].shape == (steps, n, *shape) and data[key].dtype == bool, key
        assert data[f"initial_{key}"].shape == (e, *shape) and data[f"initial_{key}"].dtype == bool, key
    assert bool(data["grid_maps"]) and bool(data["render_depth"])
    np.testing.assert_array_equal(data["grid_shape"], shape)
    assert data["grid_shape"].dtype == np.int32
    for axis in "xyz":
        extent = data[f"grid_{axis}_range"]
        assert extent.shape == (2,) and extent.dtype == np.float64
        np.testing.assert_array_equal(extent, getattr(cfg.grid, f"{axis}_range"))
    assert float(data["grid_voxel_size"]) == cfg.grid.voxel_size
    assert bool(data["grid_free_on_no_return"]) is cfg.grid.free_on_no_return
    assert str(data["grid_index_order"]) == GRID_INDEX_ORDER and "(ix * Y + iy) * Z + iz" in GRID_INDEX_ORDER
    assert data["occupancy"].any() and data["visibility"].any() and not data["visibility"].all()
    assert (data["episode_index"] >= n).any()  # the rollout crosses resets
    _, plain = resetting  # a rollout without grid maps has none of the fields
    assert not bool(plain["grid_maps"]) and not any(key in plain for key in GRID_FIELDS)


def test_grid_maps_match_recompute(grids):
    """The recorded maps follow from the recorded states, depth images and scenes (docs/rollout_format.md): the
    occupancy of step t from position[t] / local_rotation[t] in the scene of episode_index[t]; the visibility
    (``grid.history=exact``) from the episode's depth images and poses so far (its first frame, then every step's),
    or (``anchors``) from depth[t] and the visibility of the previous step (or the episode's initial_visibility),
    carried over."""
    cfg, data = grids
    steps, n = data["reward"].shape
    grid, camera = Grid(cfg.grid), Camera(cfg.camera)
    flat = grid.n_voxels

    def camera_pose(position, thrust, heading, rows):
        return camera.pose(position, body_rotation(thrust, heading), t(data["camera_mount_rotation"][rows]))

    # first observation of every episode: only what its depth image sees
    rows = np.arange(data["episode_env"].shape[0])
    state = [t(data[f"initial_{key}"]) for key in ("position", "thrust", "heading", "local_rotation")]
    origin, rotation = camera_pose(*state[:3], rows)
    if cfg.grid.history == "anchors":  # (the exact history's first views are checked by its replay below)
        expected = current_visibility(grid, t(data["initial_depth"]), camera, origin, rotation, state[0], state[3])
        np.testing.assert_array_equal(data["initial_visibility"].reshape(-1, flat), expected.numpy())
    expected = occupancy(grid, scene_row(data, rows), state[0], state[3])
    np.testing.assert_array_equal(data["initial_occupancy"].reshape(-1, flat), expected.numpy())

    for step in range(steps):
        rows = data["episode_index"][step]
        position, thrust, heading, local = (
            t(data[key][step]) for key in ("position", "thrust", "heading", "local_rotation")
        )
        expected = occupancy(grid, scene_row(data, rows), position, local)
        np.testing.assert_array_equal(data["occupancy"][step].reshape(n, flat), expected.numpy(), err_msg=f"{step}")
        fresh = data["episode_start"][step]  # carried from the episode's first observation, else from step - 1
        source = {"": step - 1, "initial_": rows}

        def previous(key, fresh=fresh, source=source):
            new = data[f"initial_{key}"][source["initial_"]]
            return t(np.where(fresh.reshape(-1, *[1] * (new.ndim - 1)), new, data[key][max(source[""], 0)]))

        origin, rotation = camera_pose(position, thrust, heading, rows)
        if cfg.grid.history == "anchors":  # the paper's rule: the previous map carried over, OR the current frame
            expected = update_visibility(
                grid,
                previous("visibility").reshape(n, flat),
                previous("position"),
                previous("local_rotation"),
                t(data["depth"][step]),
                camera,
                origin,
                rotation,
                position,
                local,
            )
        else:  # the exact history replayed: restarted with each episode's first frame, then every step's frame
            if step == 0:
                history = make_history(grid, n)
            starting = torch.from_numpy(np.flatnonzero(fresh))
            if starting.numel():
                first = rows[fresh]
                keys = ("position", "thrust", "heading", "local_rotation")
                state = [t(data[f"initial_{key}"][first]) for key in keys]
                history.reset(starting)
                view = history.update(t(data["initial_depth"][first]), camera, *camera_pose(*state[:3], first),
                                      state[0], state[3], starting)  # fmt: skip
                np.testing.assert_array_equal(data["initial_visibility"][first].reshape(-1, flat), view.numpy())
            expected = history.update(t(data["depth"][step]), camera, origin, rotation, position, local)
        np.testing.assert_array_equal(data["visibility"][step].reshape(n, flat), expected.numpy(), err_msg=f"{step}")


def test_grid_layout_axes(grids):
    """z is the last axis and runs upward: the levels whose centres lie at or below the ground are fully occupied,
    in the documented local frame (voxel centres at range low + (i + 0.5) * voxel_size)."""
    _, data = grids
    size = float(data["grid_voxel_size"])
    centres_z = data["grid_z_range"][0] + (np.arange(data["grid_shape"][2]) + 0.5) * size
    checked = 0
    for step in range(data["reward"].shape[0]):
        for env in range(data["reward"].shape[1]):
            ground = data["ground_height"][data["episode_index"][step, env]]
            below = centres_z + data["position"][step, env, 2] <= ground - 1e-4
            assert data["occupancy"][step, env][..., below].all()
            checked += below.sum()
    assert checked > 0  # the grid reaches the ground in this rollout


def test_grid_maps_equal_env_observation(grids):
    """Replaying the recorded actions in a fresh env gives the recorded maps as the pre-reset final observation."""
    from mad.envs.navigation import NavigationEnv

    cfg, data = grids
    env = NavigationEnv(cfg)
    env.reset()
    for step in range(6):  # through the first reset (after step 5)
        _, _, _, _, info = env.step(t(data["action"][step]))
        for key in ("occupancy", "visibility"):
            recorded = data[key][step].reshape(env.n_envs, -1)
            np.testing.assert_array_equal(recorded, info["final_observation"][key].numpy(), err_msg=f"{key} {step}")


def test_hover_visibility_is_monotone():
    data = collect_rollout(config("grid_maps=true", "scene.kind=forest"), 20, "hover")
    assert not (data["terminated"] | data["truncated"]).any()
    vis = np.concatenate([data["initial_visibility"][None, :2], data["visibility"]])
    assert vis[0].any()
    assert (vis[1:] >= vis[:-1]).all()  # every visible voxel stays visible
    np.testing.assert_array_equal(data["occupancy"], np.broadcast_to(data["initial_occupancy"][:2], vis[1:].shape))
