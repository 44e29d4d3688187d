"""The gymnasium and rsl_rl adapters of the navigation env (small CPU envs)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode

from mad.envs.adapters import GymVectorEnv, RslRlVecEnv
from mad.envs.navigation import NavigationConfig, NavigationEnv

requires_rsl_rl = pytest.mark.skipif(importlib.util.find_spec("rsl_rl") is None, reason="needs the rsl extra")


def forward_push(n: int) -> torch.Tensor:
    """A command that accelerates forward while holding altitude (so the drone moves off its start)."""
    return torch.tensor([[5.0, 0.0, 9.81]]).expand(n, 3).clone()


# ------------------------------------------------------------------------------------------------- gymnasium
@pytest.fixture
def gym_env():
    env = GymVectorEnv(NavigationEnv(NavigationConfig(n_envs=3, episode_time=1.0)))
    yield env
    env.close()


def test_gym_spaces(gym_env: GymVectorEnv):
    nav = gym_env.env
    h, w = nav.cfg.camera.height, nav.cfg.camera.width
    assert gym_env.num_envs == 3
    assert gym_env.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    single = gym_env.single_observation_space
    assert isinstance(single, spaces.Dict)
    assert set(single.spaces) == {"proprioception", "privileged", "depth"}
    assert single["proprioception"].shape == (9,)
    assert single["privileged"].shape == (nav.privileged_dim,)
    assert single["depth"].shape == (h, w)
    assert single["depth"].low.min() == 0.0 and single["depth"].high.max() == nav.cfg.camera.max_range
    assert all(box.dtype == np.float32 for box in single.spaces.values())
    assert gym_env.observation_space["depth"].shape == (3, h, w)
    assert gym_env.observation_space["privileged"].shape == (3, nav.privileged_dim)
    assert gym_env.single_action_space.shape == (3,)
    np.testing.assert_array_equal(gym_env.single_action_space.low, nav.action_low[0].numpy())
    np.testing.assert_array_equal(gym_env.single_action_space.high, nav.action_high[0].numpy())
    assert gym_env.action_space.shape == (3, 3)


def test_gym_no_depth_space():
    env = GymVectorEnv(NavigationEnv(NavigationConfig(n_envs=2, render_depth=False)))
    assert set(env.single_observation_space.spaces) == {"proprioception", "privileged"}


def test_gym_reset_and_step_types(gym_env: GymVectorEnv):
    obs, info = gym_env.reset(seed=3)
    assert info == {}
    assert gym_env.observation_space.contains({key: value.numpy() for key, value in obs.items()})
    obs, reward, terminated, truncated, infos = gym_env.step(forward_push(3))
    assert all(isinstance(value, torch.Tensor) for value in obs.values())
    assert gym_env.observation_space.contains({key: value.numpy() for key, value in obs.items()})
    assert reward.shape == (3,) and reward.dtype == torch.float32
    assert terminated.shape == truncated.shape == (3,)
    assert terminated.dtype == truncated.dtype == torch.bool
    assert set(infos["reward_terms"]) >= {"survival", "collision"}


def test_gym_seed_reproduces_reset(gym_env: GymVectorEnv):
    first, _ = gym_env.reset(seed=7)
    gym_env.reset(seed=8)
    again, _ = gym_env.reset(seed=7)
    for key in first:
        torch.testing.assert_close(first[key], again[key])
    with pytest.raises(ValueError, match="no options"):
        gym_env.reset(options={"reset_mask": None})


def test_gym_same_step_autoreset(gym_env: GymVectorEnv):
    obs, _ = gym_env.reset(seed=0)
    nav = gym_env.env
    nav.episode_step[:2] = nav.max_episode_steps - 1  # envs 0 and 1 hit the time limit on the next step
    obs, _, terminated, truncated, infos = gym_env.step(forward_push(3))
    done = terminated | truncated
    assert done.tolist() == [True, True, False]
    torch.testing.assert_close(infos["_final_obs"], done)
    torch.testing.assert_close(infos["_final_info"], done)
    final = infos["final_obs"]
    assert set(final) == set(obs)
    # The returned obs of a finished env is its fresh episode's (at rest); final_obs is where the step got it (moving).
    assert (obs["privileged"][:2, 3:6] == 0).all()
    assert (final["privileged"][:2, 3:6].norm(dim=-1) > 0).all()
    assert nav.episode_step.tolist() == [0, 0, 1]
    for key in obs:  # envs that go on: final_obs is the returned obs
        torch.testing.assert_close(final[key][2], obs[key][2])
    episode = infos["final_info"]["episode"]
    torch.testing.assert_close(infos["final_info"]["_episode"], done)
    assert episode["length"].tolist() == [nav.max_episode_steps, nav.max_episode_steps, 0]
    assert episode["time_out"].tolist() == [True, True, False]
    assert episode["return"][2] == 0
    # a step where nothing ends carries no final_* entries
    _, _, terminated, truncated, infos = gym_env.step(forward_push(3))
    assert not (terminated | truncated).any()
    assert "final_obs" not in infos and "final_info" not in infos


def test_gym_sampled_actions_step(gym_env: GymVectorEnv):
    gym_env.reset(seed=1)
    gym_env.single_action_space.seed(0)
    gym_env.action_space.seed(0)
    single = torch.as_tensor(gym_env.single_action_space.sample())
    assert single.shape == (3,)
    gym_env.step(single.expand(3, 3))
    gym_env.step(torch.as_tensor(gym_env.action_space.sample()))
    with pytest.raises(TypeError, match=r"torch\.Tensor"):
        gym_env.step(gym_env.action_space.sample())  # numpy actions are not converted


# --------------------------------------------------------------------------------------------------- rsl_rl
@requires_rsl_rl
def test_rsl_observation_groups():
    env = RslRlVecEnv(NavigationEnv(NavigationConfig(n_envs=2)))
    nav = env.env
    h, w = nav.cfg.camera.height, nav.cfg.camera.width
    obs = env.get_observations()
    assert obs.batch_size == torch.Size([2])
    assert obs["policy"].shape == (2, 9 + h * w)
    assert obs["critic"].shape == (2, nav.privileged_dim)
    depth = obs["policy"][:, 9:]
    assert depth.min() >= 0 and depth.max() <= 1
    torch.testing.assert_close(depth * nav.cfg.camera.max_range, nav.obs["depth"].flatten(1))
    assert RslRlVecEnv(NavigationEnv(NavigationConfig(n_envs=2)), policy_depth=False).get_observations()[
        "policy"
    ].shape == (2, 9)
    with pytest.raises(ValueError, match="render_depth"):
        RslRlVecEnv(NavigationEnv(NavigationConfig(n_envs=2, render_depth=False)), policy_depth=True)


@requires_rsl_rl
def test_rsl_action_scaling_and_step():
    env = RslRlVecEnv(NavigationEnv(NavigationConfig(n_envs=4, render_depth=False, episode_time=1.0)))
    nav = env.env
    ones = torch.ones(4, 3)
    torch.testing.assert_close(env.scale_actions(-ones), nav.action_low)
    torch.testing.assert_close(env.scale_actions(ones), nav.action_high)
    torch.testing.assert_close(env.scale_actions(0 * ones), (nav.action_low + nav.action_high) / 2)
    assert env.num_actions == 3 and env.max_episode_length == nav.max_episode_steps
    env.episode_length_buf = torch.full((4,), nav.max_episode_steps - 1)
    assert env.episode_length_buf is nav.episode_step  # the setter writes through
    obs, reward, dones, extras = env.step(torch.zeros(4, 3))
    assert obs["policy"].shape == (4, 9) and reward.shape == (4,)
    assert dones.dtype == torch.long and dones.tolist() == [1, 1, 1, 1]
    assert extras["time_outs"].dtype == torch.bool and extras["time_outs"].all()
    log = extras["log"]
    assert all(key.startswith("/episode/") for key in log)
    assert log["/episode/length"].tolist() == [float(nav.max_episode_steps)] * 4
    assert log["/episode/time_out_rate"].mean() == 1.0
    _, _, dones, extras = env.step(torch.zeros(4, 3))
    assert not dones.any() and "log" not in extras


def train_cfg() -> dict:
    """A minimal rsl-rl-lib 5.5 OnPolicyRunner config (PPO with small MLP actor and critic)."""
    return {
        "num_steps_per_env": 8,
        "save_interval": 1000,
        "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
        "algorithm": {"class_name": "PPO", "num_learning_epochs": 2, "num_mini_batches": 2, "learning_rate": 1e-3},
        "actor": {
            "class_name": "MLPModel",
            "hidden_dims": [32, 32],
            "activation": "elu",
            "obs_normalization": True,
            "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 0.5},
        },
        "critic": {"class_name": "MLPModel", "hidden_dims": [32, 32], "activation": "elu", "obs_normalization": True},
    }


@requires_rsl_rl
def test_rsl_on_policy_runner_learns(tmp_path):
    from rsl_rl.runners import OnPolicyRunner

    torch.manual_seed(0)
    env = RslRlVecEnv(NavigationEnv(NavigationConfig(n_envs=8, render_depth=False, episode_time=1.0)))
    runner = OnPolicyRunner(env, train_cfg(), log_dir=str(tmp_path), device="cpu")
    before = {key: value.clone() for key, value in runner.alg.get_policy().state_dict().items()}
    # random initial episode lengths make some episodes end within the 16 steps, exercising extras["log"]
    runner.learn(num_learning_iterations=2, init_at_random_ep_len=True)
    after = runner.alg.get_policy().state_dict()
    assert any(not torch.equal(before[key], after[key]) for key in before)
    assert runner.current_learning_iteration == 1
    assert list(tmp_path.glob("model_*.pt"))
