"""The torch.compile path (NavigationConfig.compile) computes the same rollout as the eager reference."""

from dataclasses import replace

import pytest
import torch

from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.sim.scene import SceneConfig


def _steer(obs):
    proprio = obs["proprioception"]
    action = 2.0 * (proprio[:, 0:3] - proprio[:, 3:6])
    action[:, 2] += 9.81
    return action


@pytest.mark.heavy  # compiles the camera kernels from scratch: ~100 s on one core
def test_compiled_env_matches_eager():
    cfg = NavigationConfig(n_envs=6, seed=3, episode_time=1.5, scene=SceneConfig(kind="cluttered"))
    eager, compiled = NavigationEnv(cfg), NavigationEnv(replace(cfg, compile=True))
    obs_e, obs_c = eager.reset(), compiled.reset()
    ended = 0
    for _ in range(60):
        action = _steer(obs_e)
        obs_e, reward_e, term_e, trunc_e, _ = eager.step(action)
        obs_c, reward_c, term_c, trunc_c, _ = compiled.step(action)
        assert torch.equal(term_e, term_c) and torch.equal(trunc_e, trunc_c)
        torch.testing.assert_close(reward_c, reward_e, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(obs_c["proprioception"], obs_e["proprioception"], atol=1e-4, rtol=1e-4)
        # Depth: float32 rounding of fused kernels, magnified at grazing incidence (see test_camera).
        torch.testing.assert_close(obs_c["depth"], obs_e["depth"], atol=2e-3, rtol=0)
        ended += int((term_e | trunc_e).sum())
    assert ended > 0  # the comparison covered auto-resets
