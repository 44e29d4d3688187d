"""Moving obstacles (``scene.walkers``): their kinematics, and that the camera, the grid maps, the collision test,
the reward's obstacle terms and the clearance record all see them where they are at each step."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
import torch

from mad.config import ConfigError
from mad.envs.navigation import NavigationConfig, NavigationEnv, approach_avoid
from mad.sim.camera import CameraConfig
from mad.sim.frames import body_rotation, yaw_rotation
from mad.sim.gridmap import occupancy
from mad.sim.scene import SceneConfig, Walkers, generate_scene


def _walkers(anchor, direction, speed, offset, half_length) -> Walkers:
    t = lambda values: torch.tensor(values, dtype=torch.float32)  # noqa: E731
    m = len(speed)
    return Walkers(t(anchor)[None], t(direction)[None], t(speed)[None], t(offset)[None], t(half_length)[None],
                   torch.zeros(1, m, 2))  # fmt: skip


def test_walker_paths_are_straight_or_back_and_forth():
    walkers = _walkers([[1.0, 2.0], [0.0, 0.0]], [[0.6, 0.8], [1.0, 0.0]], [1.2, 0.8], [-2.4, 0.0], [0.0, 3.0])
    times = torch.linspace(0.0, 40.0, 4001)
    centres, velocity = zip(*(walkers.at(t[None]) for t in times), strict=True)
    centres, velocity = torch.cat(centres), torch.cat(velocity)  # [T, 2, 2]
    # straight: anchor + (speed t + offset) direction, crossing the anchor at t = 2 s
    expected = torch.tensor([1.0, 2.0]) + (1.2 * times - 2.4)[:, None] * torch.tensor([0.6, 0.8])
    assert torch.allclose(centres[:, 0], expected, atol=1e-5)
    assert torch.allclose(velocity[:, 0], torch.tensor([0.72, 0.96]).expand(len(times), 2), atol=1e-6)
    # back and forth: within +-3 m of the anchor on its line, at constant speed, period 4 L / speed = 15 s
    along = centres[:, 1, 0]
    assert along.abs().max() <= 3.0 + 1e-5 and along.max() > 2.99 and along.min() < -2.99
    assert torch.allclose(centres[:, 1, 1], torch.zeros(len(times)))
    assert torch.allclose(velocity[:, 1].norm(dim=-1), torch.full((len(times),), 0.8))
    period = round(15.0 / 0.01)
    assert torch.allclose(centres[period:, 1], centres[:-period, 1], atol=1e-4)
    # the velocity is the derivative of the position (away from the turns)
    finite = (centres[1:, 1, 0] - centres[:-1, 1, 0]) / 0.01
    smooth = (along[1:].abs() < 2.9) & (along[:-1].abs() < 2.9)
    assert torch.allclose(finite[smooth], velocity[:-1, 1, 0][smooth], atol=1e-3)


def test_generated_walkers_are_extra_cylinders_that_are_never_thinned():
    cfg = SceneConfig(kind="forest", sparsity=30.0, walkers=3)
    gen = torch.Generator().manual_seed(0)
    static = generate_scene(dataclasses.replace(cfg, walkers=0), 4, torch.Generator().manual_seed(0), "cpu")
    scene = generate_scene(cfg, 4, gen, "cpu", obstacle_fraction=0.0)
    assert scene.cylinders.count == static.cylinders.count + 3
    assert scene.cylinders.mask[:, -3:].all() and not scene.cylinders.mask[:, :-3].any()
    speed = scene.walkers.speed
    assert ((speed >= 0.5) & (speed <= 1.5)).all()
    assert torch.allclose(scene.cylinders.center[:, -3:], scene.walkers.at(torch.zeros(4))[0])
    with pytest.raises(ConfigError, match=r"scene\.walkers"):
        SceneConfig(walkers=-1)


def _approaching_walker_env() -> NavigationEnv:
    """One hovering drone, no static obstacle, one walker 3 m ahead at its height walking at it at 1 m/s."""
    cfg = NavigationConfig(
        n_envs=1, seed=2, scene=SceneConfig(kind="cluttered", n_obstacles=0, walkers=1), grid_maps=True,
        camera=CameraConfig(jitter_deg=(0.0, 0.0, 0.0)), episode_time=10.0,
    )  # fmt: skip
    env = NavigationEnv(cfg)
    env.reset()
    heading = env.state.heading[0]
    start = env.state.position[0, :2]
    env.scene.walkers = _walkers([(start + 3.0 * heading).tolist()], [(-heading).tolist()], [1.0], [0.0], [0.0])
    env.scene.cylinders.radius[:, -1] = 0.3
    env.scene = env.scene.at_time(torch.zeros(1))
    env.obs = env._observe(env.state, env.scene, env.mount, env.max_speed)
    return env


def test_the_camera_maps_collision_and_reward_see_a_walker_where_it_is():
    env = _approaching_walker_env()
    hover = torch.tensor([[0.0, 0.0, env.cfg.dynamics.gravity]])
    start = env.scene.walkers.anchor[0, 0].clone()
    direction = env.scene.walkers.direction[0, 0]
    gaps = []
    for step in range(1, 200):
        obs, _, terminated, _, info = env.step(hover)
        if terminated.any():
            break
        centre = env.scene.cylinders.center[0, -1]
        assert torch.allclose(centre, start + step * env.dt * direction, atol=1e-4)  # 1 m/s toward the drone
        # a static scene with the cylinder where the walker is now renders and maps identically
        frozen = dataclasses.replace(env.scene, walkers=None)
        body = body_rotation(env.state.thrust, env.state.heading)
        origin, rotation = env.camera.pose(env.state.position, body, env.mount)
        assert torch.equal(obs["depth"], env.camera.render(frozen, origin, rotation))
        local = yaw_rotation(env.state.heading)
        assert torch.equal(obs["occupancy"], occupancy(env.grid, frozen, env.state.position, local))
        gaps.append(float((centre - env.state.position[0, :2]).norm()) - 0.3 - env.cfg.drone_radius)
        if step == 30:
            assert float(obs["depth"][0, 9, 16]) < 2.9  # the walker fills the image centre, 2 m ahead
            approach, _ = approach_avoid(env.state.position, env.state.velocity, env.scene)
            assert float(approach[0]) < 0.0  # the drone hovers, but the walker approaches: r_app < 0
    else:
        raise AssertionError("the walker never reached the drone")
    assert bool(info["collision"][0])  # it walked into the hovering drone
    expected_step = (3.0 - 0.3 - env.cfg.drone_radius) / env.dt
    assert abs(step - expected_step) <= 3
    record = info["episode"]
    assert all(b < a for a, b in itertools.pairwise(gaps))  # closing in at every step
    assert float(record["min_clearance"][0]) <= 0.0 < gaps[-1]  # the record keeps the smallest gap: the hit


def test_static_scenes_have_no_obstacle_velocity():
    scene = generate_scene(SceneConfig(), 2, torch.Generator().manual_seed(0), "cpu")
    assert scene.walkers is None and scene.obstacle_velocity() is None
    assert scene.at_time(torch.ones(2)) is scene
    assert not math.isnan(float(scene.cylinders.center.sum()))
