"""Episode scoring: the aggregate scores on hand-made episode records, and the env's per-episode metrics (path
length, peak and mean speed, completion time, outcome) against a recomputation from the flown states."""

from __future__ import annotations

import math

import pytest
import torch

from mad.envs.evaluation import episode_scores
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.sim.scene import SceneConfig


def test_scores_of_hand_made_episodes():
    """Three episodes: a success after 4 s (path 12 m, peak 5 m/s), a collision, a time-out."""
    records = {
        "success": torch.tensor([1.0, 0.0, 0.0]),
        "collision": torch.tensor([0.0, 1.0, 0.0]),
        "time_out": torch.tensor([0.0, 0.0, 1.0]),
        "out_of_arena": torch.tensor([0.0, 0.0, 0.0]),
        "return": torch.tensor([30.0, -5.0, 60.0]),
        "length": torch.tensor([120.0, 10.0, 600.0]),
        "mean_speed": torch.tensor([3.0, 1.0, 0.5]),
        "peak_speed": torch.tensor([5.0, 2.0, 1.0]),
        "path_length": torch.tensor([12.0, 0.3, 10.0]),
        "final_distance": torch.tensor([0.4, 20.0, 9.0]),
        "time": torch.tensor([4.0, 1 / 3, 20.0]),
        "arrival_time": torch.tensor([4.0, math.nan, math.nan]),
    }
    scores = episode_scores(records)
    assert scores["episodes"] == 3.0
    assert [scores[f"{k}_rate"] for k in ("success", "collision", "time_out", "out_of_arena")] == pytest.approx(
        [1 / 3, 1 / 3, 1 / 3, 0.0]
    )
    assert scores["peak_speed"] == 5.0 and scores["peak_speed_mean"] == pytest.approx(8 / 3)
    assert scores["path_length"] == pytest.approx(22.3 / 3) and scores["mean_speed"] == pytest.approx(1.5)
    assert scores["reward_per_step"] == pytest.approx((30 / 120 - 5 / 10 + 60 / 600) / 3)
    assert scores["completion_time"] == 4.0  # the successful episodes only
    records["success"] = torch.zeros(3)
    assert math.isnan(episode_scores(records)["completion_time"])


def test_env_metrics_match_the_flown_states():
    """A drone pushed toward a target 6 m ahead in an empty arena: at every step the env's running path length,
    peak speed and speed sum equal those recomputed from the states it flew through, and the episode's record
    (the step that arrives is the last) continues them by one step, with the arrival time at that step."""
    cfg = NavigationConfig(n_envs=1, render_depth=False, seed=1, scene=SceneConfig(n_obstacles=0), episode_time=8.0)
    env = NavigationEnv(cfg)
    env.reset()
    env.scene.target[0] = env.state.position[0] + torch.tensor([6.0, 0.0, 0.0])
    command = torch.tensor([[4.0, 0.0, 9.81]])
    path, peak, speed_sum, steps = 0.0, 0.0, 0.0, 0
    for _ in range(round(cfg.episode_time / cfg.dynamics.dt)):
        before = env.state.position[0].clone()
        _, _, terminated, truncated, info = env.step(command)
        steps += 1
        if terminated.any() or truncated.any():
            break
        speed = float(env.state.velocity[0].norm())
        path += float((env.state.position[0] - before).norm())
        peak, speed_sum = max(peak, speed), speed_sum + speed
        assert float(env.path_length[0]) == pytest.approx(path, rel=1e-5)
        assert float(env.peak_speed[0]) == pytest.approx(peak, rel=1e-6)
        assert float(env.speed_sum[0]) == pytest.approx(speed_sum, rel=1e-5)
    episode = info["episode"]
    assert bool(episode["success"][0]) and int(episode["length"][0]) == steps
    assert float(episode["arrival_time"][0]) == pytest.approx(steps * env.dt)
    last_step = float(episode["path_length"][0]) - path  # the arriving step's length, at most its speed x dt
    last_speed = float(episode["mean_speed"][0]) * steps - speed_sum
    assert 0.0 < last_step <= 1.1 * max(last_speed, peak) * env.dt
    assert float(episode["peak_speed"][0]) == pytest.approx(max(peak, last_speed), rel=1e-5)
