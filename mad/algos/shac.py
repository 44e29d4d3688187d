"""SHAC (short-horizon actor-critic, Xu et al. 2022) through the differentiable simulator.

Each iteration rolls the actor ``horizon`` steps in a differentiable env (depth is rendered without gradient, the
dynamics, reward and privileged state carry it) with reparameterised action samples, and descends

    L_actor = -1 / (H N) sum_envs sum_segments [ sum_t gamma^t r_t + gamma^(t_end + 1) V'(s_end) ]

where a segment ends at an episode end or the horizon, ``V'`` is the target critic on the privileged state the
last step led to (zero after a termination). The critic then fits TD(lambda) targets of the detached rollout
over ``critic_iterations`` minibatch passes; the target critic follows it by an EMA.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from mad.algos.ppo import ActorNetworkConfig
from mad.config import check_range


@dataclass
class SHACConfig(ActorNetworkConfig):
    horizon: int = 32  # differentiable steps per actor update
    gamma: float = 0.99
    lam: float = 0.95  # TD(lambda) of the critic targets
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    critic_iterations: int = 8
    critic_minibatches: int = 4
    target_mix: float = 0.2  # EMA step of the target critic towards the critic per iteration
    grad_clip: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("horizon", "critic_iterations", "critic_minibatches"):
            check_range(f"agent.{name}", getattr(self, name), 1, 1 << 16)
        for name in ("gamma", "lam", "target_mix"):
            check_range(f"agent.{name}", getattr(self, name), 0.0, 1.0)
        for name in ("actor_lr", "critic_lr"):
            check_range(f"agent.{name}", getattr(self, name), 1e-8, 1.0)
        check_range("agent.grad_clip", self.grad_clip, 1e-6, 1e9)


def shac_actor_loss(reward: Tensor, next_value: Tensor, done: Tensor, gamma: float) -> Tensor:
    """The SHAC actor loss of a rollout: ``reward`` [H, N] (differentiable), ``next_value`` [H, N] the target
    critic's value of the state each step led to (zeroed where it terminated), ``done`` [H, N] episode ends.
    Every segment (up to an episode end, or the horizon) contributes its discounted reward sum plus the
    discounted bootstrap value; the total is averaged over H x N."""
    steps, n = reward.shape
    discount = torch.ones(n, dtype=reward.dtype, device=reward.device)
    accumulated = torch.zeros(n, dtype=reward.dtype, device=reward.device)
    total = reward.new_zeros(())
    for t in range(steps):
        accumulated = accumulated + discount * reward[t]
        ends = done[t] if t < steps - 1 else torch.ones_like(done[t])
        segment = accumulated + gamma * discount * next_value[t]
        total = total - torch.where(ends, segment, torch.zeros_like(segment)).sum()
        discount = torch.where(done[t], torch.ones_like(discount), discount * gamma)
        accumulated = torch.where(done[t], torch.zeros_like(accumulated), accumulated)
    return total / (steps * n)


def td_lambda_targets(reward: Tensor, next_value: Tensor, done: Tensor, gamma: float, lam: float) -> Tensor:
    """TD(lambda) critic targets [H, N] (no gradient needed) from rewards, bootstrap values of the state each step
    led to (zero after a termination) and episode ends::

        G_t = r_t + gamma ((1 - lam) V'_t + lam G_{t+1}),  with G_{t+1} := V'_t at an episode end or the horizon
    """
    targets = torch.zeros_like(reward)
    following = next_value[-1]
    for t in reversed(range(reward.shape[0])):
        following = torch.where(done[t], next_value[t], following) if t < reward.shape[0] - 1 else next_value[t]
        targets[t] = reward[t] + gamma * ((1 - lam) * next_value[t] + lam * following)
        following = targets[t]
    return targets
