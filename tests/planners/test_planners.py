"""The planner baselines: the depth map against brute force, goals reached in empty and sparse scenes, goals
refused cleanly."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from mad.config import ConfigError
from mad.envs.evaluation import evaluate_policy
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.eval.benchmarks import dynamic_cell_config
from mad.planners.depth_map import DepthClearanceMap
from mad.planners.policies import make_planner
from mad.planners.primitives import UNREACHABLE, PlannerConfig
from mad.sim.camera import Camera, CameraConfig
from mad.sim.scene import SceneConfig

PLANNERS = ("privileged", "depth")


def _env_cfg(scene: SceneConfig, n: int, seed: int, speed: float = 5.0, time: float = 12.0) -> NavigationConfig:
    return NavigationConfig(n_envs=n, seed=seed, scene=scene, max_speed=(speed, speed), episode_time=time)


@pytest.mark.parametrize("name", PLANNERS)
def test_planner_reaches_the_goal_in_an_empty_scene(name):
    cfg = _env_cfg(SceneConfig(kind="cluttered", n_obstacles=0), n=4, seed=3)
    scores = evaluate_policy(cfg, make_planner(name), 4, progress=False)
    assert scores["success_rate"] == 1.0
    assert scores["peak_speed_mean"] > 0.8 * 5.0  # it flies at the desired speed, not a crawl


@pytest.mark.parametrize("name", PLANNERS)
def test_planner_reaches_the_goal_through_a_sparse_forest(name):
    cfg = _env_cfg(SceneConfig(kind="forest", sparsity=30.0, side_margin=0.0), n=6, seed=11)
    scores = evaluate_policy(cfg, make_planner(name), 6, progress=False)
    assert scores["collision_rate"] == 0.0
    assert scores["success_rate"] >= 5 / 6


@pytest.mark.parametrize("name", PLANNERS)
def test_planner_refuses_a_goal_outside_the_geofence_and_holds(name):
    env = NavigationEnv(_env_cfg(SceneConfig(kind="cluttered", n_obstacles=0), n=1, seed=5, time=3.0))
    env.reset()
    env.scene.target[:, 2] = env.scene.arena_high[:, 2] + 2.0  # above the ceiling
    policy = make_planner(name)(env)
    start = env.state.position.clone()
    obs = env.obs
    for _ in range(60):
        obs, _, terminated, *_ = env.step(policy(obs))
        assert not terminated.any()
    assert policy.status.tolist() == [UNREACHABLE]
    assert (env.state.position - start).norm() < 0.3


def test_privileged_planner_refuses_a_goal_inside_an_obstacle():
    env = NavigationEnv(_env_cfg(SceneConfig(kind="cluttered", n_obstacles=3), n=1, seed=5, time=3.0))
    env.reset()
    spheres = env.scene.spheres
    spheres.center[0, 0] = env.scene.target[0]
    spheres.radius[0, 0] = 1.0
    spheres.mask[0, 0] = True
    policy = make_planner("privileged")(env)
    record, positions = _fly_edited_episode(env, policy)
    assert bool(record["time_out"][0]) and not bool(record["collision"][0])
    assert policy.status.tolist() == [UNREACHABLE]
    assert (positions[-1] - positions[0]).norm() < 0.3


def test_depth_planner_stops_before_a_wall_it_cannot_pass():
    """A wall across the whole arena in front of the goal: the depth planner sees it, never collides and holds
    in front of it until the time limit."""
    scene = SceneConfig(kind="cluttered", n_obstacles=3, side_margin=0.0)
    env = NavigationEnv(_env_cfg(scene, n=1, seed=5, speed=4.0, time=8.0))
    env.reset()
    boxes = env.scene.boxes
    boxes.mask[:] = False
    boxes.center[0, 0] = torch.tensor([10.0, 0.0, 4.0])
    boxes.half_extent[0, 0] = torch.tensor([0.3, 20.0, 10.0])
    boxes.rotation[0, 0] = torch.eye(3)
    boxes.mask[0, 0] = True
    env.scene.spheres.mask[:] = False
    env.scene.cylinders.mask[:] = False
    policy = make_planner("depth")(env)
    record, positions = _fly_edited_episode(env, policy)
    assert bool(record["time_out"][0]) and not bool(record["collision"][0])
    assert float(torch.stack(positions)[:, 0, 0].max()) < 10.0 - 0.3 - 0.2


def _fly_edited_episode(env: NavigationEnv, policy):
    """Step the env's current (edited) episode until env 0's ends: its record and the positions flown."""
    obs = env._observe(env.state, env.scene, env.mount, env.max_speed)  # render the edited scene
    is_first = torch.ones(env.n_envs, dtype=torch.bool)
    positions = [env.state.position.clone()]
    for _ in range(env.max_episode_steps + 1):
        obs, *_, info = env.step(policy({**obs, "is_first": is_first}))
        is_first = torch.zeros_like(is_first)
        if "episode" in info:
            return info["episode"], positions
        positions.append(env.state.position.clone())
    raise AssertionError("the episode did not end")


def test_depth_map_clearance_against_brute_force():
    """Random hit points seen from random poses: the map's clearance at random queries lies within its stated
    bounds of the true distance to the nearest hit (clipped at the reach)."""
    gen = torch.Generator().manual_seed(0)
    camera = Camera(CameraConfig(jitter_deg=(0.0, 0.0, 0.0)))
    n, voxel, reach = 3, 0.2, 1.2
    low, high = torch.zeros(n, 3), torch.tensor([[12.0, 8.0, 6.0]]).expand(n, 3)
    grid = DepthClearanceMap(low.clone(), high.clone(), voxel, reach)
    hits = []
    for _ in range(4):
        origin = torch.rand(n, 3, generator=gen) * torch.tensor([4.0, 8.0, 4.0]) + torch.tensor([0.0, 0.0, 1.0])
        yaw = (torch.rand(n, generator=gen) - 0.5) * math.pi
        rotation = torch.zeros(n, 3, 3)
        rotation[:, 0, 0], rotation[:, 0, 1] = torch.cos(yaw), -torch.sin(yaw)
        rotation[:, 1, 0], rotation[:, 1, 1] = torch.sin(yaw), torch.cos(yaw)
        rotation[:, 2, 2] = 1.0
        depth = 0.5 + 6.0 * torch.rand(n, 18, 32, generator=gen)
        depth = torch.where(depth > 5.0, 5.0, depth)  # some pixels without a return
        grid.insert(depth, camera, origin, rotation)
        d = depth.reshape(n, -1)
        points = origin[:, None] + d[..., None] * torch.einsum("nij,pj->npi", rotation, camera.pixel_directions)
        hits.append(torch.where((d < 5.0)[..., None], points, math.inf))
    hits = torch.cat(hits, 1)  # [n, P, 3], inf where no return
    queries = torch.rand(n, 500, 3, generator=gen) * torch.tensor([8.0, 8.0, 6.0])
    true = torch.cdist(queries, hits.nan_to_num(posinf=1e6)).amin(-1).clamp_max(reach)
    value = grid.query(queries)
    half_diagonal = 0.5 * math.sqrt(3.0) * voxel
    assert (value <= torch.clamp(true + half_diagonal, max=reach) + 1e-5).all()
    assert (value >= true - 3 * half_diagonal - 1e-5).all()
    assert ((true >= reach) <= (value >= reach - 3 * half_diagonal)).all()


def test_planner_config_errors_name_the_field():
    with pytest.raises(ConfigError, match=r"planner\.horizon"):
        PlannerConfig(horizon=0.0)
    with pytest.raises(ConfigError, match=r"planner.speed_fractions\[1\]"):
        PlannerConfig(speed_fractions=(1.0, -0.5))
    with pytest.raises(ValueError, match="privileged, depth"):
        make_planner("ego")


def test_depth_planner_needs_the_camera():
    env = NavigationEnv(dataclasses.replace(_env_cfg(SceneConfig(), 1, 0), render_depth=False))
    with pytest.raises(ValueError, match="render_depth"):
        make_planner("depth")(env)


def test_privileged_planner_foresees_walkers():
    """Among walkers the privileged planner checks each primitive sample against where the walkers will be then:
    every episode arrives, and none comes within the drone radius of a walker."""
    cfg = dynamic_cell_config(NavigationConfig(), 8.0, 4)
    scores = evaluate_policy(cfg, make_planner("privileged"), 4, progress=False)
    assert scores["success_rate"] == 1.0 and scores["min_clearance"] > 0.0
