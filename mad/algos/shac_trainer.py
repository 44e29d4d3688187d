"""SHAC training (``mad train --algo shac``): differentiable short-horizon rollouts for the actor, TD(lambda)
regression for the privileged critic (:mod:`mad.algos.shac`), in the loop of
:class:`~mad.algos.on_policy.OnPolicyTrainer`. The actor is the depth CNN actor of PPO.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from mad.algos.collect import denormalise_action
from mad.algos.on_policy import OnPolicyTrainConfig, OnPolicyTrainer, check_finite
from mad.algos.ppo_trainer import build_critic, build_depth_actor
from mad.algos.shac import SHACConfig, shac_actor_loss, td_lambda_targets
from mad.config import ConfigError
from mad.envs.navigation import NavigationConfig
from mad.utils.distributed import optimizer_step


@dataclass
class SHACTrainConfig(OnPolicyTrainConfig):
    env: NavigationConfig = field(default_factory=lambda: NavigationConfig(n_envs=64, differentiable=True))
    agent: SHACConfig = field(default_factory=SHACConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.env.differentiable:
            raise ConfigError("env.differentiable must be true for SHAC (its actor gradient runs through the physics)")
        if not self.env.render_depth:
            raise ConfigError("env.render_depth must be true: the SHAC actor sees the depth image")


class SHACTrainer(OnPolicyTrainer):
    cfg: SHACTrainConfig
    kind = "shac"

    def build(self) -> None:
        agent = self.cfg.agent
        self.actor, self.critic = self.build_actor(), build_critic(self.cfg, self.env)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=agent.actor_lr, betas=(0.7, 0.95))
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=agent.critic_lr, betas=(0.7, 0.95))

    def build_actor(self) -> nn.Module:
        return build_depth_actor(self.cfg, self.env)

    def modules(self) -> dict[str, nn.Module]:
        return {"actor": self.actor, "critic": self.critic, "target_critic": self.target_critic}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_optimizer, "critic": self.critic_optimizer}

    def iteration(self) -> dict[str, Tensor]:
        agent, env = self.cfg.agent, self.env
        env.detach()
        self.obs = env.obs
        rewards, next_values, dones, privileged = [], [], [], []
        for _ in range(agent.horizon):
            privileged.append(self.obs["privileged"].detach())
            action = self.actor(self.observe(self.obs)).rsample().clamp(-1.0, 1.0)
            command = denormalise_action(env, action)
            obs, reward, terminated, truncated, info = env.step(command)
            self.after_step(command, obs, reward, terminated, info)
            value = self.target_critic(info["final_observation"])
            next_values.append(torch.where(terminated, torch.zeros_like(value), value))
            rewards.append(reward)
            dones.append(terminated | truncated)
            self.stats.add(info)
            self.obs = obs
        self.env_steps += agent.horizon * self.cfg.env.n_envs  # (all ranks)
        reward, next_value, done = torch.stack(rewards), torch.stack(next_values), torch.stack(dones)
        actor_loss = shac_actor_loss(reward, next_value, done, agent.gamma)
        check_finite({"loss/actor": actor_loss.detach()}, self.updates, self.run_dir)
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        actor_norm = optimizer_step(self.actor_optimizer, self.actor.parameters(), agent.grad_clip)
        critic_loss = self._fit_critic(
            torch.stack(privileged),
            td_lambda_targets(reward.detach(), next_value.detach(), done, agent.gamma, agent.lam),
        )
        return {
            "loss/actor": actor_loss.detach(),
            "loss/critic": critic_loss,
            "agent/actor_grad_norm": actor_norm.detach(),
            "agent/reward": reward.detach().mean(),
            "agent/value_mean": next_value.detach().mean(),
        }

    def _fit_critic(self, privileged: Tensor, targets: Tensor) -> Tensor:
        agent = self.cfg.agent
        states, targets = privileged.flatten(0, 1), targets.flatten()
        size = max(1, targets.numel() // agent.critic_minibatches)
        losses = []
        for _ in range(agent.critic_iterations):
            order = torch.randperm(targets.numel(), device=targets.device)
            for start in range(0, size * agent.critic_minibatches, size):
                pick = order[start : start + size]
                loss = (self.critic({"privileged": states[pick]}) - targets[pick]).square().mean()
                self.critic_optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer_step(self.critic_optimizer, self.critic.parameters(), agent.grad_clip)
                losses.append(loss.detach())
        with torch.no_grad():
            for target, source in zip(self.target_critic.parameters(), self.critic.parameters(), strict=True):
                target.lerp_(source, agent.target_mix)
        return torch.stack(losses).mean()
