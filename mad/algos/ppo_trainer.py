"""PPO training (``mad train --algo ppo``): rollouts of ``agent.rollout_steps`` vector steps, then
``agent.epochs`` passes of ``agent.minibatches`` minibatches (:mod:`mad.algos.ppo`), in the loop of
:class:`~mad.algos.on_policy.OnPolicyTrainer` (logging, atomic checkpoints, resume, NaN stop).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from mad.algos.collect import denormalise_action, hover_action
from mad.algos.on_policy import OnPolicyTrainConfig, OnPolicyTrainer, check_finite
from mad.algos.ppo import DepthActor, PPOConfig, PrivilegedCritic, RunningMeanStd, clipped_policy_loss, gae
from mad.config import ConfigError
from mad.envs.navigation import NavigationEnv
from mad.utils.distributed import optimizer_step, standardise


@dataclass
class PPOTrainConfig(OnPolicyTrainConfig):
    agent: PPOConfig = field(default_factory=PPOConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.env.render_depth:
            raise ConfigError("env.render_depth must be true: the PPO actor sees the depth image")
        if self.env.differentiable:
            raise ConfigError("env.differentiable must be false for PPO (no gradients through the simulator)")
        batch = self.agent.rollout_steps * self.env.n_envs
        if batch < self.agent.minibatches:
            raise ConfigError(f"agent.minibatches={self.agent.minibatches} exceeds the rollout size {batch}")


ROLLOUT_KEYS = ("depth", "proprioception", "privileged", "features")  # observation keys the networks may read


class PPOPolicy:
    """The actor acting in ``env``: obs -> action (m/s^2); ``deterministic`` takes the mean (evaluation)."""

    def __init__(self, actor: DepthActor, env: NavigationEnv, deterministic: bool = False):
        self.actor, self.env, self.deterministic = actor, env, deterministic

    @torch.no_grad()
    def __call__(self, obs: dict[str, Tensor]) -> Tensor:
        policy = self.actor(obs)
        action = policy.mean if self.deterministic else policy.sample()
        return denormalise_action(self.env, action.clamp(-1.0, 1.0))


def build_depth_actor(cfg, env: NavigationEnv) -> DepthActor:
    """The depth actor of ``cfg.agent`` (PPO or SHAC) for ``env``, starting at hover."""
    camera = env.cfg.camera
    sensory = env.observation_shapes["proprioception"][0]
    actor = DepthActor(
        cfg.agent, camera.height, camera.width, float(camera.max_range), sensory, env.action_dim, hover_action(env)
    )
    return actor.to(env.device)


def build_critic(cfg, env: NavigationEnv) -> PrivilegedCritic:
    return PrivilegedCritic(cfg.agent, env.privileged_dim).to(env.device)


class PPOTrainer(OnPolicyTrainer):
    cfg: PPOTrainConfig
    kind = "ppo"

    def build(self) -> None:
        self.actor, self.critic = self.build_actor(), build_critic(self.cfg, self.env)
        self.value_norm = RunningMeanStd().to(self.env.device)
        parameters = [*self.actor.parameters(), *self.critic.parameters()]
        self.optimizer = torch.optim.Adam(parameters, lr=self.cfg.agent.lr, eps=1e-5)

    def build_actor(self) -> nn.Module:
        return build_depth_actor(self.cfg, self.env)

    def modules(self) -> dict[str, nn.Module]:
        return {"actor": self.actor, "critic": self.critic, "value_norm": self.value_norm}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"adam": self.optimizer}

    def iteration(self) -> dict[str, Tensor]:
        return self.update(self.collect())

    @torch.no_grad()
    def collect(self) -> dict[str, Tensor]:
        """One rollout [T, N, ...]: what the actor and critic read, normalised actions and their
        log-probabilities, rewards, flags, and the critic's (denormalised) values of each state and of the state
        each step led to."""
        env, steps = self.env, self.cfg.agent.rollout_steps
        out: dict[str, list[Tensor]] = defaultdict(list)
        for _ in range(steps):
            observed = self.observe(self.obs)
            policy = self.actor(observed)
            action = policy.sample()
            for key in ROLLOUT_KEYS:
                if key in observed:
                    out[key].append(observed[key])
            out["action"].append(action)
            out["log_prob"].append(policy.log_prob(action))
            out["value"].append(self.value_norm.denormalise(self.critic(observed)))
            command = denormalise_action(env, action.clamp(-1.0, 1.0))
            obs, reward, terminated, truncated, info = env.step(command)
            self.after_step(command, obs, reward, terminated, info)
            out["next_value"].append(self.value_norm.denormalise(self.critic(info["final_observation"])))
            out["reward"].append(reward)
            out["terminated"].append(terminated)
            out["done"].append(terminated | truncated)
            self.stats.add(info)
            self.obs = obs
        rollout = {key: torch.stack(value) for key, value in out.items()}
        self.env_steps += steps * self.cfg.env.n_envs  # (all ranks)
        return rollout

    def update(self, rollout: dict[str, Tensor]) -> dict[str, Tensor]:
        agent = self.cfg.agent
        advantage, returns = gae(
            rollout["reward"],
            rollout["value"],
            rollout["next_value"],
            rollout["terminated"],
            rollout["done"],
            agent.gamma,
            agent.lam,
        )
        self.value_norm.update(returns)
        flat = {key: value.flatten(0, 1) for key, value in rollout.items() if key not in ("reward", "done")}
        flat["advantage"], flat["target"] = advantage.flatten(), self.value_norm.normalise(returns).flatten()
        total = flat["advantage"].numel()
        size = total // agent.minibatches
        records: list[dict[str, Tensor]] = []
        for _ in range(agent.epochs):
            order = torch.randperm(total, device=self.env.device)
            for start in range(0, size * agent.minibatches, size):
                batch = {key: value[order[start : start + size]] for key, value in flat.items()}
                records.append(self._minibatch_step(batch))
        metrics = {key: torch.stack([r[key] for r in records]).mean() for key in records[0]}
        metrics["agent/value_mean"] = rollout["value"].mean()
        metrics["agent/advantage_std"] = advantage.std()
        return metrics

    def _minibatch_step(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        agent = self.cfg.agent
        policy = self.actor(batch)
        log_prob = policy.log_prob(batch["action"])
        advantage = standardise(batch["advantage"])  # (over the minibatch's rows on all ranks)
        policy_loss = clipped_policy_loss(log_prob, batch["log_prob"], advantage, agent.clip)
        value_loss = 0.5 * (self.critic(batch) - batch["target"]).square().mean()
        entropy = policy.entropy().mean()
        loss = policy_loss + agent.value_weight * value_loss - agent.entropy * entropy
        check_finite({"loss/total": loss.detach()}, self.updates, self.run_dir)  # before the step spoils the actor
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        norm = optimizer_step(self.optimizer, [*self.actor.parameters(), *self.critic.parameters()], agent.grad_clip)
        with torch.no_grad():
            kl = (batch["log_prob"] - log_prob).mean()
            clipped = ((log_prob - batch["log_prob"]).exp() - 1.0).abs().gt(agent.clip).float().mean()
        return {
            "loss/total": loss.detach(),
            "loss/policy": policy_loss.detach(),
            "loss/value": value_loss.detach(),
            "agent/entropy": entropy.detach(),
            "agent/approx_kl": kl,
            "agent/clip_fraction": clipped,
            "agent/grad_norm": norm.detach(),
        }
