"""Imagination actor-critic (DreamerV3, paper section III-C.1) on a world model's features.

With ``model.target=grids`` this is MAD-Dreamer, with ``model.target=depth`` the vanilla DreamerV3 baseline: the
agent is the same. Each update starts ``starts`` imagined rollouts from the posterior after ``context`` real
entries of distinct replay windows, rolls the prior ``horizon`` steps with actions from the actor, and trains

- the critic (two-hot over symlog returns) on the lambda-returns of the imagined rewards, regularised towards a
  slow EMA copy of itself;
- the actor by REINFORCE: ``-log pi(a_t) sg((R_t - v_t) / max(1, S)) - eta H(pi)``, where ``S`` is an EMA of the
  5th-95th percentile range of the returns; every step weighted by the imagined probability of still flying.
  With ``actor_gradient="dynamics"`` the actor instead ascends ``R_t / max(1, S) + eta H(pi)`` by backpropagating
  the lambda-returns through the reparameterised actions, the world model's prior dynamics, its reward head and the
  critic (DreamerV1/V2's estimator for continuous actions; what SHAC does through the true simulator), and with
  ``continuation_gradient`` through the predicted continuation as well (DreamerV2: the returns' discounts are not
  detached), and with ``reinforce_mix`` rho the objective mixes in REINFORCE: ``(1 - rho) R_t / S + rho log pi(a_t)
  sg((R_t - v_t) / S)`` (DreamerV2's "both"). The world model's parameters get no gradient either way.

With a :class:`Guidance` (:mod:`mad.algos.imitation`) the actor's loss adds ``w ||mu(s) - a*||^2`` on states of
the replay and a teacher's actions ``a*`` there.

Indexing: ``s_0`` is the start state, ``a_t ~ pi(s_t)``, ``s_{t+1} = prior(s_t, a_t)``; the reward and
continuation heads read ``s_{t+1}`` (the world model predicts each entry's reward of the transition into it).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.distributions import Independent, Normal

from mad.config import ConfigError, check_bool, check_choice, check_range
from mad.models.distributions import TwoHot
from mad.models.networks import MLP
from mad.models.precision import PRECISIONS, autocast
from mad.models.rssm import State, stack
from mad.models.world_model import WorldModel
from mad.utils.distributed import all_concat, optimizer_step

ACTOR_GRADIENTS = ("reinforce", "dynamics")
START_SOURCES = ("replay", "batch")


@dataclass
class ActorCriticConfig:
    units: int = 256  # hidden units of actor and critic
    layers: int = 2
    context: int = 4  # posterior-filtered entries (at least) before each imagined rollout
    horizon: int = 16  # imagined steps
    starts: int = 256  # imagined rollouts per update
    # where they start: the last posterior of a fresh replay window each ("replay"), or posteriors of the world
    # model's own batch (DreamerV3: no second filter pass; at most batch x (length - context + 1) starts)
    starts_from: str = "replay"
    gamma: float = 0.997
    lam: float = 0.95  # lambda of the lambda-returns
    actor_lr: float = 3e-5
    critic_lr: float = 3e-5
    entropy: float = 3e-4  # eta: entropy bonus on the actor
    slow_critic_mix: float = 0.02  # EMA step of the slow critic per update
    slow_regulariser: float = 1.0  # weight of the critic's pull towards the slow critic
    return_decay: float = 0.99  # EMA decay of the return percentiles
    min_std: float = 0.1  # actor standard deviation range (normalised action units)
    max_std: float = 1.0
    init_std: float = 0.25  # untrained actor's std: exploration noise costs jerk reward (0.25 = 5 m/s^2 per axis)
    actor_gradient: str = "reinforce"  # "reinforce" (DreamerV3, the paper) or "dynamics" (backprop through the model)
    # with actor_gradient="dynamics": differentiate the returns through the predicted continuation too (DreamerV2),
    # so a crash costs the actor the discounted future it forgoes, not only the reward head's collision penalty
    continuation_gradient: bool = False
    # with actor_gradient="dynamics": the weight rho of a REINFORCE term mixed into the actor's objective,
    # (1 - rho) R / S + rho log pi(a) sg((R - v) / S) (DreamerV2's "both"): a pathwise gradient cannot see a reward
    # that jumps (the arrival bonus inside the success radius), sampled actions that cross the jump can
    reinforce_mix: float = 0.0
    grad_clip: float = 100.0
    eps: float = 1e-5
    precision: str = "float32"  # the passes: float32, bfloat16 (autocast) or auto; states, returns, losses in float32

    def __post_init__(self) -> None:
        check_range("agent.units", self.units, 1, 1 << 16)
        check_range("agent.layers", self.layers, 0, 16)
        check_range("agent.context", self.context, 1, 1024)
        check_range("agent.horizon", self.horizon, 1, 1024)
        check_range("agent.starts", self.starts, 1, 1 << 20)
        for name in ("gamma", "lam", "slow_critic_mix", "return_decay"):
            check_range(f"agent.{name}", getattr(self, name), 0.0, 1.0)
        for name in ("actor_lr", "critic_lr"):
            check_range(f"agent.{name}", getattr(self, name), 1e-8, 1.0)
        for name in ("entropy", "slow_regulariser"):
            check_range(f"agent.{name}", getattr(self, name), 0.0, 1e3)
        check_range("agent.min_std", self.min_std, 1e-4, 10.0)
        check_range("agent.max_std", self.max_std, self.min_std, 10.0)
        if not self.min_std < self.init_std < self.max_std:
            raise ConfigError(
                f"agent.init_std={self.init_std} must lie strictly between agent.min_std={self.min_std} and "
                f"agent.max_std={self.max_std}"
            )
        check_range("agent.grad_clip", self.grad_clip, 1e-6, 1e9)
        check_range("agent.eps", self.eps, 0.0, 1.0)
        check_choice("agent.actor_gradient", self.actor_gradient, ACTOR_GRADIENTS)
        check_bool("agent.continuation_gradient", self.continuation_gradient)
        if self.continuation_gradient and self.actor_gradient != "dynamics":
            raise ConfigError('agent.continuation_gradient=true needs agent.actor_gradient="dynamics"')
        check_range("agent.reinforce_mix", self.reinforce_mix, 0.0, 1.0)
        if self.reinforce_mix and self.actor_gradient != "dynamics":
            raise ConfigError(
                f'agent.reinforce_mix={self.reinforce_mix} needs agent.actor_gradient="dynamics" (REINFORCE alone: '
                'agent.actor_gradient="reinforce")'
            )
        check_choice("agent.starts_from", self.starts_from, START_SOURCES)
        check_choice("agent.precision", self.precision, PRECISIONS)


@dataclass
class Guidance:
    """Imitation targets of one actor update: features [N, F] and a teacher's normalised actions there [N, A],
    with the weight of the squared distance of the actor's mean action to them."""

    feature: Tensor
    action: Tensor
    weight: float


def lambda_returns(reward: Tensor, continuation: Tensor, value: Tensor, gamma: float, lam: float) -> Tensor:
    """Lambda-returns [B, H] of states 0..H-1 from ``reward`` / ``continuation`` [B, H] of the transitions into
    states 1..H and ``value`` [B, H + 1] of states 0..H::

        R_t = r_{t+1} + gamma c_{t+1} ((1 - lam) v_{t+1} + lam R_{t+1}),   R_H = v_H
    """
    returns, following = [], value[:, -1]
    for t in reversed(range(reward.shape[1])):
        following = reward[:, t] + gamma * continuation[:, t] * ((1 - lam) * value[:, t + 1] + lam * following)
        returns.append(following)
    return torch.stack(returns[::-1], 1)


def _survival_weight(continuation: Tensor, gamma: float) -> Tensor:
    """Loss weights [B, H] of states 0..H-1: the discounted imagined probability of still flying (w_0 = 1) from
    the continuation probabilities [B, H] of the transitions into states 1..H."""
    alive = torch.cat([torch.ones_like(continuation[:, :1]), continuation[:, :-1]], 1)
    return torch.cumprod(gamma * alive, 1) / gamma


def _reinforce_objective(policy: Independent, actions: Tensor, returns: Tensor, value: Tensor, scale: Tensor) -> Tensor:
    """REINFORCE's per-step objective [B, H]: ``log pi(a_t) sg((R_t - v_t) / S)`` of the ``actions`` [B, H, A]
    under ``policy``, with the lambda-returns [B, H] and values [B, H + 1] of states 0..H."""
    advantage = ((returns - value[:, :-1]) / scale).detach()
    return policy.log_prob(actions.detach()) * advantage


def _check_finite(name: str, loss: Tensor) -> None:
    """Refuse a non-finite loss before it reaches the optimiser (the networks stay as they were)."""
    if not torch.isfinite(loss):
        raise FloatingPointError(f"non-finite {name}")


class ReturnNormaliser(nn.Module):
    """EMA of the 5th and 95th percentiles of the returns; :meth:`update` returns the scale ``max(1, p95 - p5)``.
    The first batch sets the percentiles directly. Buffers, so the state is checkpointed with the module."""

    def __init__(self, decay: float, floor: float = 1.0):
        super().__init__()
        self.decay, self.floor = decay, floor
        self.register_buffer("low", torch.zeros(()))
        self.register_buffer("high", torch.zeros(()))
        self.register_buffer("seen", torch.zeros((), dtype=torch.bool))

    @torch.no_grad()
    def update(self, returns: Tensor) -> Tensor:
        flat = all_concat(returns.detach().flatten().float())  # (every rank's returns: the same percentiles)
        low, high = torch.quantile(flat, 0.05), torch.quantile(flat, 0.95)
        keep = self.decay if bool(self.seen) else 0.0
        self.low.mul_(keep).add_((1 - keep) * low)
        self.high.mul_(keep).add_((1 - keep) * high)
        self.seen.fill_(True)
        return self.scale()

    def scale(self) -> Tensor:
        return (self.high - self.low).clamp_min(self.floor)


def init_mean_bias(layer: nn.Linear, initial_mean: Sequence[float] | None) -> None:
    """Start the ``tanh`` mean of the first ``len(initial_mean)`` output units at ``initial_mean`` whatever the
    input (zero weights, bias ``atanh(mean)``; e.g. the hover action: an untrained actor then hovers instead of
    climbing at 2 g, and explores around it). The weights still get gradients and learn."""
    if initial_mean is not None:
        with torch.no_grad():
            target = torch.tensor(initial_mean, dtype=layer.bias.dtype).clamp(-0.95, 0.95)
            layer.weight[: target.numel()] = 0.0
            layer.bias[: target.numel()] = torch.atanh(target)


class Actor(nn.Module):
    """Features [..., F] -> diagonal Gaussian over normalised actions: mean ``tanh`` (inside [-1, 1]), standard
    deviation squashed into [min_std, max_std] by a sigmoid whose offset puts an untrained actor at ``init_std``.
    Sampled actions are clipped to [-1, 1] by the caller."""

    def __init__(
        self,
        features: int,
        actions: int,
        units: int,
        layers: int,
        min_std: float,
        max_std: float,
        init_std: float,
        initial_mean: Sequence[float] | None = None,
    ):
        super().__init__()
        self.net = MLP(features, 2 * actions, units, layers)
        init_mean_bias(self.net[-1], initial_mean)
        self.min_std, self.max_std = min_std, max_std
        fraction = (init_std - min_std) / (max_std - min_std)
        self.std_offset = math.log(fraction / (1.0 - fraction))  # sigmoid(offset) = fraction

    def _mean_std(self, feature: Tensor) -> tuple[Tensor, Tensor]:
        mean, std = self.net(feature).float().chunk(2, -1)  # (float32 also under a bfloat16 autocast)
        return torch.tanh(mean), self.min_std + (self.max_std - self.min_std) * torch.sigmoid(std + self.std_offset)

    def forward(self, feature: Tensor) -> Independent:
        return Independent(Normal(*self._mean_std(feature), validate_args=False), 1, validate_args=False)

    def mean_action(self, feature: Tensor) -> Tensor:
        """The distribution's mean [..., A] without building it (what an exported policy computes)."""
        return self._mean_std(feature)[0]


class Critic(nn.Module):
    """Features [..., F] -> two-hot logits over symlog returns; :meth:`value` is the expected return."""

    def __init__(self, features: int, units: int, layers: int, bins: int = 255):
        super().__init__()
        self.net = MLP(features, bins, units, layers)
        nn.init.zeros_(self.net[-1].weight)  # DreamerV3: zero-initialised output layer
        nn.init.zeros_(self.net[-1].bias)
        self.two_hot = TwoHot(bins)

    def forward(self, feature: Tensor) -> Tensor:
        return self.net(feature)

    def value(self, feature: Tensor) -> Tensor:
        return self.two_hot.mean(self.net(feature))

    def loss(self, logits: Tensor, target: Tensor) -> Tensor:
        return self.two_hot.loss(logits, target)


class ActorCritic(nn.Module):
    """Actor, critic, slow critic and return normaliser with their optimisers and the imagination update."""

    def __init__(
        self, cfg: ActorCriticConfig, features: int, actions: int, initial_mean: Sequence[float] | None = None
    ):
        super().__init__()
        self.cfg = cfg
        self.actor = Actor(
            features, actions, cfg.units, cfg.layers, cfg.min_std, cfg.max_std, cfg.init_std, initial_mean
        )
        self.critic = Critic(features, cfg.units, cfg.layers)
        self.slow_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.normaliser = ReturnNormaliser(cfg.return_decay)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, eps=cfg.eps)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, eps=cfg.eps)

    def imagine(self, model: WorldModel, start: State, differentiable: bool = False) -> tuple[State, Tensor]:
        """Prior rollout of ``horizon`` steps from ``start`` [B] with actions sampled from the actor: states
        [B, H + 1] (``s_0`` first) and the sampled actions [B, H]. The model steps with the samples clipped to
        [-1, 1], as the env does; the samples themselves are returned, so REINFORCE scores them under the actor's
        own density (clipping belongs to the environment). ``differentiable``: reparameterised samples from the
        undetached states, so the states carry gradients to the actor's parameters through the dynamics."""
        state, states, actions = start, [start], []
        with self._autocast(start.deter):  # (agent.precision; the states and actions come back in float32)
            for _ in range(self.cfg.horizon):
                feature = state.feature if differentiable else state.feature.detach()
                policy = self.actor(feature)
                action = policy.rsample() if differentiable else policy.sample()
                state = model.rssm.img_step(state, action.clamp(-1.0, 1.0))
                states.append(state.float())
                actions.append(action.float())
        return stack(states), torch.stack(actions, 1)

    def _autocast(self, like: Tensor):
        """The autocast region of ``agent.precision`` on ``like``'s device (:mod:`mad.models.precision`)."""
        return autocast(self.cfg.precision, like.device.type)

    def update(self, model: WorldModel, start: State, guide: Guidance | None = None) -> dict[str, Tensor]:
        """One actor and one critic step on rollouts imagined from ``start`` [B] (the actor also imitating
        ``guide``); the world model is not trained (its parameters get no gradient from here)."""
        if self.cfg.actor_gradient == "dynamics":
            return self._dynamics_update(model, start.detach(), guide)
        with torch.no_grad():
            states, actions = self.imagine(model, start.detach())
            feature = states.feature  # [B, H + 1, F]
            heads = model.decode(feature[:, 1:], ("reward", "continuation"))
        return self.learn(feature, actions, heads["reward"], heads["continuation"], guide)

    def imitation_loss(self, guide: Guidance) -> Tensor:
        """Mean squared distance [] of the actor's mean action on ``guide.feature`` to ``guide.action``."""
        with self._autocast(guide.feature):
            mean = self.actor.mean_action(guide.feature)
        return (mean - guide.action).square().sum(-1).mean()

    def imitate(self, guide: Guidance) -> dict[str, Tensor]:
        """One actor step on ``guide.weight`` x :meth:`imitation_loss` alone (a behaviour-cloning step)."""
        loss = self.imitation_loss(guide)
        _check_finite("agent/imitation_loss", loss)
        self.actor_optimizer.zero_grad(set_to_none=True)
        (guide.weight * loss).backward()
        norm = self._actor_step()
        return {"agent/imitation_loss": loss.detach(), "agent/actor_grad_norm": norm.detach()}

    def _guided(self, actor_loss: Tensor, guide: Guidance | None) -> tuple[Tensor, dict[str, Tensor]]:
        """``actor_loss`` plus the weighted imitation loss of ``guide`` (if any), and that loss as a metric."""
        if guide is None:
            return actor_loss, {}
        imitation = self.imitation_loss(guide)
        return actor_loss + guide.weight * imitation, {"agent/imitation_loss": imitation.detach()}

    def _dynamics_update(self, model: WorldModel, start: State, guide: Guidance | None) -> dict[str, Tensor]:
        """The ``actor_gradient="dynamics"`` step: the lambda-returns of a differentiable imagined rollout
        (through the continuation head too with ``continuation_gradient``; the loss weights stay detached)
        backpropagated to the actor alone (``torch.autograd.grad`` over its parameters: the world model and the
        critic are only differentiated through), then the critic step of :meth:`learn` on the detached rollout."""
        cfg = self.cfg
        states, actions = self.imagine(model, start, differentiable=True)
        feature = states.feature  # [B, H + 1, F], differentiable in the actor's parameters
        with self._autocast(feature):  # (agent.precision: the heads' passes; their outputs in float32)
            heads = {k: v.float() for k, v in model.decode(feature[:, 1:], ("reward", "continuation")).items()}
            value = self.critic.value(feature).float()
        continuation = heads["continuation"].detach()
        discount = heads["continuation"] if cfg.continuation_gradient else continuation
        returns = lambda_returns(heads["reward"], discount, value, cfg.gamma, cfg.lam)
        weight = _survival_weight(continuation, cfg.gamma)
        scale = self.normaliser.update(returns)
        with self._autocast(feature):
            policy = self.actor(feature[:, :-1].detach())
        entropy = policy.entropy()
        objective = returns / scale
        if cfg.reinforce_mix:
            reinforce = _reinforce_objective(policy, actions, returns, value, scale)
            objective = (1.0 - cfg.reinforce_mix) * objective + cfg.reinforce_mix * reinforce
        actor_loss, imitated = self._guided(-(weight * (objective + cfg.entropy * entropy)).mean(), guide)
        _check_finite("agent/actor_loss", actor_loss)
        parameters = list(self.actor.parameters())
        gradients = torch.autograd.grad(actor_loss, parameters)
        for parameter, gradient in zip(parameters, gradients, strict=True):
            parameter.grad = gradient
        actor_norm = self._actor_step()
        feature, returns, value = feature.detach(), returns.detach(), value.detach()
        metrics = self._critic_step(feature, returns, weight)
        metrics.update(self._metrics(actor_loss, entropy, returns, heads["reward"], scale, value, actor_norm))
        return {**metrics, **imitated}

    def learn(
        self,
        feature: Tensor,
        actions: Tensor,
        reward: Tensor,
        continuation: Tensor,
        guide: Guidance | None = None,
    ) -> dict[str, Tensor]:
        """One actor and one critic step on trajectories from anywhere (imagined, or a simulator's in the tests):
        ``feature`` [B, H + 1, F] of the states s_0..s_H, ``actions`` [B, H] sampled from the actor in s_0..s_{H-1},
        ``reward`` / ``continuation`` [B, H] of the transitions into s_1..s_H; the actor also imitates ``guide``."""
        cfg = self.cfg
        with torch.no_grad():
            value = self.critic.value(feature)
            returns = lambda_returns(reward, continuation, value, cfg.gamma, cfg.lam)  # [B, H]
            weight = _survival_weight(continuation, cfg.gamma)
            scale = self.normaliser.update(returns)

        policy = self.actor(feature[:, :-1])
        entropy = policy.entropy()
        objective = _reinforce_objective(policy, actions, returns, value, scale)
        actor_loss, imitated = self._guided(-(weight * (objective + cfg.entropy * entropy)).mean(), guide)
        _check_finite("agent/actor_loss", actor_loss)
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        actor_norm = self._actor_step()
        metrics = self._critic_step(feature, returns, weight)
        metrics.update(self._metrics(actor_loss, entropy, returns, reward, scale, value, actor_norm))
        return {**metrics, **imitated}

    def _actor_step(self) -> Tensor:
        """Average (over ranks) and clip the actor's gradients, step its optimiser; the norm before clipping."""
        return optimizer_step(self.actor_optimizer, self.actor.parameters(), self.cfg.grad_clip)

    def _critic_step(self, feature: Tensor, returns: Tensor, weight: Tensor) -> dict[str, Tensor]:
        """Two-hot regression of the critic on ``returns`` [B, H] of the states ``feature[:, :-1]``, pulled
        towards the slow critic; then the slow critic's EMA step."""
        cfg = self.cfg
        with self._autocast(feature):  # (agent.precision: the passes; the loss in float32)
            with torch.no_grad():
                slow_value = self.slow_critic.value(feature[:, :-1]).float()
            logits = self.critic(feature[:, :-1]).float()
        critic_loss = self.critic.loss(logits, returns) + cfg.slow_regulariser * self.critic.loss(logits, slow_value)
        critic_loss = (weight * critic_loss).mean()
        _check_finite("agent/critic_loss", critic_loss)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_norm = optimizer_step(self.critic_optimizer, self.critic.parameters(), cfg.grad_clip)
        with torch.no_grad():
            for slow, fast in zip(self.slow_critic.parameters(), self.critic.parameters(), strict=True):
                slow.lerp_(fast, cfg.slow_critic_mix)
        return {"agent/critic_loss": critic_loss.detach(), "agent/critic_grad_norm": critic_norm.detach()}

    @staticmethod
    def _metrics(
        actor_loss: Tensor, entropy: Tensor, returns: Tensor, reward: Tensor, scale: Tensor, value: Tensor, norm: Tensor
    ) -> dict[str, Tensor]:
        return {
            "agent/actor_loss": actor_loss.detach(),
            "agent/entropy": entropy.mean().detach(),
            "agent/return": returns.mean().detach(),
            "agent/imagined_reward": reward.mean().detach(),
            "agent/return_scale": scale.detach(),
            "agent/value": value.mean().detach(),
            "agent/actor_grad_norm": norm.detach(),
        }

    def optimizer_state(self) -> dict:
        return {"actor": self.actor_optimizer.state_dict(), "critic": self.critic_optimizer.state_dict()}

    def load_optimizer_state(self, state: dict) -> None:
        self.actor_optimizer.load_state_dict(state["actor"])
        self.critic_optimizer.load_state_dict(state["critic"])
