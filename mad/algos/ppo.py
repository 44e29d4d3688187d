"""PPO with an asymmetric critic (the paper's PPO baseline, section IV-A.2): the actor sees depth and the 9-d
proprioception, the critic the privileged simulator state.

- Advantages by GAE over rollouts of ``rollout_steps``; a truncated episode (success, time-out) bootstraps from
  the critic's value of its *final* observation, a terminated one (collision, leaving the arena) does not.
- Clipped surrogate objective, entropy bonus, value loss on returns normalised by a running mean / std
  (the critic predicts normalised values), global gradient clipping.
- Actions are a diagonal Gaussian over normalised actions ([-1, 1] per axis after clipping) with a learnt,
  state-independent log standard deviation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.distributions import Independent, Normal

from mad.algos.dreamer import init_mean_bias
from mad.config import check_range
from mad.models.distributions import symlog
from mad.models.networks import MLP, DepthEncoder
from mad.utils.distributed import all_moments


@dataclass
class ActorNetworkConfig:
    """Sizes of the actor and privileged critic networks shared by PPO and SHAC (and their MAD variants)."""

    init_log_std: float = -1.5  # std 0.22 of the action range: wider noise costs more jerk reward than survival pays
    min_log_std: float = -20.0  # floor of the learnt log std (the jerk term otherwise drives PPO's noise to ~0)
    units: int = 256
    layers: int = 2
    cnn_channels: int = 16
    cnn_stages: int = 3
    embed: int = 128  # depth feature size

    def __post_init__(self) -> None:
        for name in ("units", "cnn_channels", "embed"):
            check_range(f"agent.{name}", getattr(self, name), 1, 1 << 16)
        check_range("agent.layers", self.layers, 0, 16)
        check_range("agent.cnn_stages", self.cnn_stages, 1, 6)
        check_range("agent.init_log_std", self.init_log_std, -10.0, 2.0)
        check_range("agent.min_log_std", self.min_log_std, -20.0, self.init_log_std)


@dataclass
class PPOConfig(ActorNetworkConfig):
    rollout_steps: int = 32  # vector steps per update
    epochs: int = 4
    minibatches: int = 4
    gamma: float = 0.99
    lam: float = 0.95  # GAE lambda
    clip: float = 0.2
    entropy: float = 0.001
    value_weight: float = 0.5
    lr: float = 3e-4
    grad_clip: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("rollout_steps", "epochs", "minibatches"):
            check_range(f"agent.{name}", getattr(self, name), 1, 1 << 16)
        for name in ("gamma", "lam"):
            check_range(f"agent.{name}", getattr(self, name), 0.0, 1.0)
        check_range("agent.clip", self.clip, 1e-4, 10.0)
        for name in ("entropy", "value_weight"):
            check_range(f"agent.{name}", getattr(self, name), 0.0, 1e3)
        check_range("agent.lr", self.lr, 1e-8, 1.0)
        check_range("agent.grad_clip", self.grad_clip, 1e-6, 1e9)


def gae(
    reward: Tensor, value: Tensor, next_value: Tensor, terminated: Tensor, done: Tensor, gamma: float, lam: float
) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimates and returns [T, N] of a rollout.

    ``value`` [T, N] is V(s_t); ``next_value`` [T, N] is V of the state each step led to: the next observation, or
    the final observation where the episode ended (a truncation bootstraps from it); ``terminated`` zeroes the
    bootstrap, ``done`` (terminated or truncated) stops the accumulation at the episode's end::

        delta_t = r_t + gamma (1 - term_t) V'_t - V_t,    A_t = delta_t + gamma lam (1 - done_t) A_{t+1}
    """
    advantage = torch.zeros_like(reward)
    following = torch.zeros_like(reward[0])
    for t in reversed(range(reward.shape[0])):
        delta = reward[t] + gamma * (~terminated[t]).float() * next_value[t] - value[t]
        following = delta + gamma * lam * (~done[t]).float() * following
        advantage[t] = following
    return advantage, advantage + value


def clipped_policy_loss(log_prob: Tensor, old_log_prob: Tensor, advantage: Tensor, clip: float) -> Tensor:
    """``-mean(min(rho A, clip(rho, 1 - eps, 1 + eps) A))`` with ``rho = exp(log_prob - old_log_prob)``."""
    ratio = torch.exp(log_prob - old_log_prob)
    return -torch.minimum(ratio * advantage, ratio.clamp(1 - clip, 1 + clip) * advantage).mean()


class RunningMeanStd(nn.Module):
    """Mean and variance of everything seen so far (parallel-batch update); buffers, so they are checkpointed."""

    def __init__(self, eps: float = 1e-4):
        super().__init__()
        self.register_buffer("mean", torch.zeros(()))
        self.register_buffer("var", torch.ones(()))
        self.register_buffer("count", torch.tensor(eps))

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        batch_mean, batch_var, n = all_moments(x)  # (of every rank's batch)
        total = self.count + n
        delta = batch_mean - self.mean
        self.var.copy_((self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total)
        self.mean.add_(delta * n / total)
        self.count.copy_(total)

    def normalise(self, x: Tensor) -> Tensor:
        return (x - self.mean) / (self.var.sqrt() + 1e-8)

    def denormalise(self, x: Tensor) -> Tensor:
        return x * (self.var.sqrt() + 1e-8) + self.mean


class GaussianHead(nn.Module):
    """Input [..., I] -> diagonal Gaussian over normalised actions: mean ``tanh`` of an MLP (starting near
    ``initial_mean``), a learnt state-independent log standard deviation, used at or above ``min_log_std``."""

    def __init__(
        self,
        inputs: int,
        actions: int,
        units: int,
        layers: int,
        init_log_std: float,
        min_log_std: float,
        initial_mean=None,
    ):
        super().__init__()
        self.net = MLP(inputs, actions, units, layers)
        init_mean_bias(self.net[-1], initial_mean)
        self.log_std = nn.Parameter(torch.full((actions,), init_log_std))
        self.min_log_std = min_log_std

    def forward(self, x: Tensor) -> Independent:
        mean = self.mean_action(x)
        std = self.log_std.clamp(min=self.min_log_std).exp().expand_as(mean)
        return Independent(Normal(mean, std, validate_args=False), 1, validate_args=False)  # (checks read on the host)

    def mean_action(self, x: Tensor) -> Tensor:
        return torch.tanh(self.net(x))


class DepthActor(nn.Module):
    """Depth [..., H, W] and proprioception [..., 9] -> Gaussian over normalised actions (:class:`GaussianHead`)."""

    def __init__(
        self,
        cfg: ActorNetworkConfig,
        height: int,
        width: int,
        max_range: float,
        sensory: int,
        actions: int,
        initial_mean: Sequence[float] | None = None,
    ):
        super().__init__()
        self.image = DepthEncoder(height, width, max_range, cfg.cnn_channels, cfg.cnn_stages, cfg.embed)
        self.head = GaussianHead(
            cfg.embed + sensory, actions, cfg.units, cfg.layers, cfg.init_log_std, cfg.min_log_std, initial_mean
        )

    def forward(self, obs: dict[str, Tensor]) -> Independent:
        return self.head(torch.cat([self.image(obs["depth"]), symlog(obs["proprioception"])], -1))


class PrivilegedCritic(nn.Module):
    """Privileged state [..., P] -> normalised value [...]."""

    def __init__(self, cfg: ActorNetworkConfig, privileged: int):
        super().__init__()
        self.net = MLP(privileged, 1, cfg.units, cfg.layers)

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        return self.net(symlog(obs["privileged"]))[..., 0]
