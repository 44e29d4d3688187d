"""Acting on a world model's posterior: the policy form of MAD-Dreamer, DreamerV3, MAD-PPO and MAD-SHAC."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torch.distributions import Distribution

from mad.algos.collect import denormalise_action
from mad.envs.navigation import NavigationEnv
from mad.models.world_model import WorldModel


class LatentPolicy:
    """Carries the posterior state of ``model`` from step to step (resetting where ``obs["is_first"]``) and acts
    with ``act(features [n, F], obs) -> distribution over normalised actions``: obs -> action (m/s^2).
    ``deterministic`` takes the mean action (evaluation), else a sample (exploration)."""

    def __init__(
        self,
        model: WorldModel,
        act: Callable[[Tensor, dict[str, Tensor]], Distribution],
        env: NavigationEnv,
        deterministic: bool = False,
    ):
        self.model, self.act, self.env, self.deterministic = model, act, env, deterministic
        self.state = model.rssm.initial(env.n_envs, env.device)
        self.action = torch.zeros(env.n_envs, env.action_dim, device=env.device)  # previous, normalised

    @torch.no_grad()
    def __call__(self, obs: dict[str, Tensor]) -> Tensor:
        embed = self.model.encode(obs["depth"], obs["proprioception"])
        self.state, _ = self.model.rssm.obs_step(self.state, self.action, embed, obs["is_first"])
        policy = self.act(self.state.feature, obs)
        action = policy.mean if self.deterministic else policy.sample()
        self.action = action.clamp(-1.0, 1.0)
        return denormalise_action(self.env, self.action)
