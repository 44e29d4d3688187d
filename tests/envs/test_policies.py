"""Scripted policies: shapes, determinism per seed, wander noise statistics, CLI choice list in sync."""

from __future__ import annotations

import math

import pytest
import torch

from mad import cli
from mad.envs.navigation import PRIVILEGED_HEIGHT, NavigationConfig, NavigationEnv
from mad.envs.policies import POLICIES, STRAIGHT_GAIN, WANDER_STD, make_policy
from mad.sim.scene import SceneConfig


def _env(n=64):
    return NavigationEnv(NavigationConfig(n_envs=n, render_depth=False))


def test_cli_lists_the_same_policies():
    assert cli.POLICIES == POLICIES


def test_unknown_policy():
    with pytest.raises(ValueError, match="policy='teleport'"):
        make_policy("teleport", _env(2))


@pytest.mark.parametrize("name", POLICIES)
def test_shapes_and_determinism(name):
    env = _env(4)
    obs = env.reset()
    a = torch.stack([make_policy(name, env, seed=3)(obs) for _ in range(1)])
    b = torch.stack([make_policy(name, env, seed=3)(obs) for _ in range(1)])
    assert a.shape == (1, 4, 3) and torch.equal(a, b)


def test_straight_tracks_the_target_velocity():
    env = _env(4)
    obs = env.reset()
    p = obs["proprioception"]
    expected = STRAIGHT_GAIN * (p[:, 0:3] - p[:, 3:6])
    expected[:, 2] += env.cfg.dynamics.gravity
    assert torch.allclose(make_policy("straight", env)(obs), expected)


def test_wander_noise_is_smooth_with_the_documented_spread():
    env = _env(2000)
    obs = env.reset()
    straight, wander = make_policy("straight", env), make_policy("wander", env, seed=1)
    noise = []
    for _ in range(60):  # stationary from the start: the OU process starts at 0 and mixes within ~0.5 s
        noise.append(wander(obs) - straight(obs))
    noise = torch.stack(noise)  # [T, n, 3]
    late = noise[30:]
    assert abs(late.std().item() - WANDER_STD) < 0.15 * WANDER_STD
    step_change = (noise[1:] - noise[:-1]).std().item()
    assert step_change < 0.5 * WANDER_STD  # correlated in time, not white
    assert math.isfinite(noise.abs().max().item())


def test_explore_covers_speeds_heights_and_turns():
    """Commands held 1-2 s: speeds across 1-8 m/s, cruise heights between 0.8 and 5 m, headings off the target
    direction (the flights turn), in an open scene so that no collision cuts them short."""
    env = NavigationEnv(NavigationConfig(n_envs=128, render_depth=False, scene=SceneConfig(n_obstacles=0)))
    obs = env.reset()
    policy = make_policy("explore", env, seed=0)
    speeds, heights, angles = [], [], []
    for _ in range(240):
        obs, *_ = env.step(policy(obs))
        p = obs["proprioception"]
        speeds.append(p[:, 3:5].norm(dim=-1))
        heights.append(obs["privileged"][:, PRIVILEGED_HEIGHT])
        cos = (p[:, 0:2] * p[:, 3:5]).sum(-1) / (p[:, 0:2].norm(dim=-1) * p[:, 3:5].norm(dim=-1)).clamp_min(1e-6)
        angles.append(torch.rad2deg(torch.acos(cos.clamp(-1, 1))))
    speed, height, angle = (torch.stack(x[60:]) for x in (speeds, heights, angles))
    assert speed.quantile(0.1) < 2.5 and speed.quantile(0.9) > 6.0 and speed.max() < 10.0
    assert height.quantile(0.05) > 0.4 and height.quantile(0.95) < 5.5 and height.std() > 0.8
    assert angle.quantile(0.75) > 25.0  # flying off the target direction, not straight at it
