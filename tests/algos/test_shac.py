"""SHAC: the actor loss and critic targets by hand, the actor gradient through the simulator against finite
differences, training and resume."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from mad.algos.checkpoints import load_agent
from mad.algos.run import CHECKPOINT
from mad.algos.shac import shac_actor_loss, td_lambda_targets
from mad.algos.shac_trainer import SHACTrainConfig, SHACTrainer
from mad.config import ConfigError, load_config
from mad.envs.evaluation import evaluate_policy
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.sim.scene import SceneConfig
from mad.utils.checkpoint import load_checkpoint


def test_actor_loss_and_targets_by_hand():
    reward = torch.tensor([[1.0], [2.0]])
    next_value = torch.tensor([[5.0], [7.0]])
    done = torch.tensor([[True], [False]])
    # segment 1: 1 + 0.5 * 5 = 3.5 (ends at the episode end); segment 2: 2 + 0.5 * 7 = 5.5 (the horizon)
    assert torch.isclose(shac_actor_loss(reward, next_value, done, 0.5), torch.tensor(-(3.5 + 5.5) / 2))
    targets = td_lambda_targets(reward, next_value, done, 0.5, 0.5)
    assert torch.allclose(targets, torch.tensor([[3.5], [5.5]]))
    # without the episode end: G_0 = 1 + 0.5 (0.5 * 5 + 0.5 * 5.5)
    targets = td_lambda_targets(reward, next_value, torch.zeros_like(done), 0.5, 0.5)
    assert torch.allclose(targets, torch.tensor([[3.625], [5.5]]))
    loss = shac_actor_loss(reward, next_value, torch.zeros_like(done), 0.5)  # one segment: 1 + 0.5 * 2 + 0.25 * 7
    assert torch.isclose(loss, torch.tensor(-3.75 / 2))


def _rollout_loss(theta: torch.Tensor, critic: torch.nn.Module, steps: int = 6) -> torch.Tensor:
    """SHAC loss of a linear proprioception policy through a fresh differentiable env (same seed every call)."""
    cfg = NavigationConfig(
        n_envs=3, seed=4, differentiable=True, render_depth=False, scene=SceneConfig(n_obstacles=0, length=6.0)
    )
    env = NavigationEnv(cfg)
    obs = env.reset()
    hover = torch.tensor([0.0, 0.0, cfg.dynamics.gravity])
    rewards, values, dones = [], [], []
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(hover + obs["proprioception"] @ theta)
        value = critic(info["final_observation"]["privileged"])[:, 0]
        values.append(torch.where(terminated, torch.zeros_like(value), value))
        rewards.append(reward)
        dones.append(terminated | truncated)
    return shac_actor_loss(torch.stack(rewards), torch.stack(values), torch.stack(dones), 0.99)


def test_actor_gradient_matches_finite_differences():
    torch.manual_seed(0)
    critic = torch.nn.Sequential(torch.nn.Linear(46, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    theta = (0.3 * torch.randn(9, 3)).requires_grad_(True)
    loss = _rollout_loss(theta, critic)
    (gradient,) = torch.autograd.grad(loss, theta)
    assert gradient.abs().sum() > 0
    eps = 1e-2
    for k in range(3):
        direction = torch.randn(9, 3, generator=torch.Generator().manual_seed(k))
        with torch.no_grad():
            numeric = _rollout_loss(theta + eps * direction, critic) - _rollout_loss(theta - eps * direction, critic)
            numeric = numeric / (2 * eps)
        analytic = (gradient * direction).sum()
        assert torch.isclose(analytic, numeric, rtol=2e-2, atol=1e-4), (analytic, numeric)


def _config(*overrides):
    return load_config(SHACTrainConfig, "shac/tiny", list(overrides))


def test_config_needs_a_differentiable_env():
    with pytest.raises(ConfigError, match="differentiable"):
        _config("env.differentiable=false")


def test_train_resume_and_eval(tmp_path):
    run = tmp_path / "run"
    first = SHACTrainer(_config(), run)
    first.train(progress=False)
    assert (first.env_steps, first.updates) == (512, 8)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert {"loss/actor", "loss/critic", "agent/actor_grad_norm"} <= set(records[-1])
    saved = load_checkpoint(run / CHECKPOINT)
    resumed = SHACTrainer(_config("env_steps=768"), run, resume=True)
    assert (resumed.env_steps, resumed.updates) == (512, 8)
    state = resumed.actor_optimizer.state_dict()["state"]
    assert all(torch.equal(state[k]["exp_avg"], saved["optimizers"]["actor"]["state"][k]["exp_avg"]) for k in state)
    resumed.train(progress=False)
    assert (resumed.env_steps, resumed.updates) == (768, 12)
    policy, cfg = load_agent(run / CHECKPOINT)
    env_cfg = dataclasses.replace(cfg.env, differentiable=False)
    assert evaluate_policy(env_cfg, policy, episodes=2)["episodes"] == 2


@pytest.mark.learning
def test_shac_learns_to_reach_a_near_target(tmp_path, trivial_task, learning_seed, learning_record):
    """The trivial task through the simulator's gradients: from hovering until the time-out to reaching the target
    in most held-out episodes after 65 k env steps, about 20 s on one core. Sweep (seeds 0-7): 16 of 16 arrived for
    seeds 0-6, 15 of 16 for seed 7 (asserted >= 8); reward per step 0.347 -> 0.468-0.498 (asserted > 0.397)."""
    overrides = ["env.n_envs=32", "env_steps=65536", "agent.horizon=32", "agent.actor_lr=3e-4"]
    before, after = trivial_task.before_and_after(
        SHACTrainer(_config(*trivial_task.overrides, *trivial_task.seeded(learning_seed), *overrides), tmp_path / "run")
    )
    learning_record(before=before, after=after)
    assert before["success_rate"] == 0.0
    assert after["success_rate"] >= 0.5, after
    assert after["reward_per_step"] > before["reward_per_step"] + 0.05, (before, after)
