"""MAD as the perception of PPO and SHAC (MAD-PPO / MAD-SHAC, paper section III-C): the actor reads the
posterior state ``(h, z)`` of a task-agnostic world model, carried step to step, with gradients stopped, plus
the target-directed velocity (which the world model never sees, per the paper's recipe).

The world model either trains online alongside the policy, from a replay the rollouts fill (``checkpoint`` empty;
updates at ``replay_ratio`` after ``prefill`` env steps), or is loaded frozen from a ``mad train-wm`` checkpoint
(the transfer setting).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn
from torch.distributions import Independent

from mad.algos.collect import ReplayWriter, normalise_action
from mad.algos.ppo import ActorNetworkConfig, GaussianHead
from mad.algos.replay import ReplayConfig
from mad.algos.world_model_trainer import (
    build_replay,
    env_spaces,
    initialise_world_model,
    updates_due,
    world_model_checkpoint,
    world_model_step,
)
from mad.config import ConfigError, check_range, from_dict, to_dict
from mad.envs.navigation import NavigationEnv
from mad.models.distributions import symlog
from mad.models.world_model import TARGET_VELOCITY, Spaces, WorldModel, WorldModelConfig
from mad.sim import tensors
from mad.utils.distributed import SINGLE, World, broadcast_modules


@dataclass
class MADFeaturesConfig:
    checkpoint: str = ""  # a world-model checkpoint to use frozen (transfer); empty: train MAD online alongside
    init_from: str = ""  # train MAD online from this checkpoint's weights (fine-tuning; the same architecture)
    model: WorldModelConfig = field(default_factory=lambda: WorldModelConfig(task_agnostic=True))
    replay: ReplayConfig = field(default_factory=lambda: ReplayConfig(capacity=100_000))
    prefill: int = 5_000  # env steps collected before the first world-model update
    batch_size: int = 16
    sequence_length: int = 32
    replay_ratio: float = 2.0  # replayed entries trained per env step collected

    def __post_init__(self) -> None:
        check_range("mad.prefill", self.prefill, 0, 1e12)
        check_range("mad.batch_size", self.batch_size, 1, 1 << 16)
        check_range("mad.sequence_length", self.sequence_length, 2, 1 << 16)
        check_range("mad.replay_ratio", self.replay_ratio, 0.0, 1e6)
        if self.checkpoint and self.init_from:
            raise ConfigError(
                "mad.checkpoint (frozen) and mad.init_from (fine-tuned) exclude each other; set one of them"
            )
        if not self.checkpoint and not self.model.task_agnostic:
            raise ConfigError("mad.model.task_agnostic must be true: MAD-PPO / MAD-SHAC train MAD without rewards")


def load_frozen_world_model(path: str, spaces: Spaces, device: torch.device) -> WorldModel:
    """The world model of a checkpoint, frozen; it must be built for the env's camera and grid."""
    payload = world_model_checkpoint(path, spaces, device, "mad.checkpoint")
    model = WorldModel(from_dict(WorldModelConfig, payload["config"]["model"]), spaces).to(device)
    model.load_state_dict(payload["model"])
    return model.eval().requires_grad_(False)


class MADFeatures:
    """Posterior features [n_envs, F] of the env's observations, and (when training) the world model's replay
    and updates. Use: :meth:`start` after ``env.reset``, :meth:`observe` before choosing actions, :meth:`record`
    after every ``env.step``, :meth:`train` when the caller wants due updates run."""

    def __init__(self, cfg: MADFeaturesConfig, env: NavigationEnv, seed: int, run_dir: Path, world: World = SINGLE):
        self.cfg, self.env, self.run_dir = cfg, env, run_dir
        spaces = env_spaces(env.cfg)
        self.trainable = not cfg.checkpoint
        self.world_size = world.size
        if self.trainable:
            self.batch_size = world.share("mad.batch_size", cfg.batch_size)  # this rank's rows of each update
            self.model = WorldModel(cfg.model, spaces).to(env.device)
            if cfg.init_from:  # (a resumed run then loads its own weights over these)
                initialise_world_model(self.model, cfg.init_from, spaces, env.device, "mad.init_from")
            broadcast_modules(self.model)
            self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.model.lr, eps=cfg.model.eps)
            self.replay = build_replay(cfg.replay.capacity // world.size, env, spaces)
            self.writer = ReplayWriter(env, self.replay)
        else:
            self.model = load_frozen_world_model(cfg.checkpoint, spaces, env.device)
        self.generator = torch.Generator().manual_seed(world.seed(seed + 11))
        self.collected = 0  # env steps recorded
        self.updates = 0
        self.state = self.model.rssm.initial(env.n_envs, env.device)
        self.action = torch.zeros(env.n_envs, env.action_dim, device=env.device)  # previous, normalised
        self.is_first = torch.ones(env.n_envs, dtype=torch.bool, device=env.device)

    @property
    def size(self) -> int:
        return self.model.rssm.feature_size

    def start(self, obs: dict[str, Tensor]) -> None:
        self.is_first = torch.ones_like(self.is_first)
        if self.trainable:
            self.writer.start(obs)

    @torch.no_grad()
    def observe(self, obs: dict[str, Tensor]) -> Tensor:
        """Advance the posterior with ``obs`` (resetting where an episode starts): features [n_envs, F]."""
        embed = self.model.encode(obs["depth"].detach(), obs["proprioception"].detach())
        self.state = self.model.rssm.posterior_step(self.state, self.action, embed, self.is_first)
        return self.state.feature

    def record(self, action: Tensor, obs: dict[str, Tensor], reward: Tensor, terminated: Tensor, info: dict) -> None:
        """One ``env.step(action)`` (m/s^2) that returned ``obs, reward, terminated, truncated, info``."""
        with torch.no_grad():
            self.action = normalise_action(self.env, action.detach())
        self.is_first = info["episode"]["done"].clone() if "episode" in info else torch.zeros_like(self.is_first)
        if self.trainable:
            self.writer.record(action, obs, reward, terminated, info)
        self.collected += self.env.n_envs * self.world_size  # (all ranks')

    def train(self) -> list[dict[str, Tensor]]:
        """Run the world-model updates due at the replay ratio (none when frozen); their metrics."""
        if not self.trainable:
            return []
        cfg = self.cfg
        entries = cfg.batch_size * cfg.sequence_length  # (all ranks')
        due = updates_due(cfg.replay_ratio, self.collected, cfg.prefill, entries, self.updates)
        metrics = []
        for _ in range(max(0, due)):
            batch = self.replay.sample(
                self.batch_size, cfg.sequence_length, self.generator, cfg.replay.terminal_fraction
            )
            where = f"world-model update {self.updates}"
            metrics.append(world_model_step(self.model, self.optimizer, batch, where, self.run_dir)[0])
            self.updates += 1
        return metrics

    # ------------------------------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        out = {
            "model": self.model.state_dict(),
            "model_config": to_dict(self.model.cfg),
            "collected": self.collected,
            "updates": self.updates,
        }
        if self.trainable:
            out["optimizer"] = self.optimizer.state_dict()
        return out

    def acting_state(self) -> dict:
        """The posterior, the previous action and the episode starts (and the replay writer's) of the running
        episodes."""
        out = {"state": tensors.state(self.state), "action": self.action.clone(), "is_first": self.is_first.clone()}
        if self.trainable:
            out["writer_is_first"] = self.writer.is_first.clone()
        return out

    def load_acting_state(self, state: dict) -> None:
        self.state = tensors.from_state(self.state, state["state"])
        self.action, self.is_first = state["action"].clone(), state["is_first"].clone()
        if self.trainable:
            self.writer.is_first = state["writer_is_first"].clone()

    def load_state_dict(self, state: dict) -> None:
        """Load :meth:`state_dict` (the sampling generator is per rank: the trainer's local state holds it)."""
        self.model.load_state_dict(state["model"])
        self.collected, self.updates = int(state["collected"]), int(state["updates"])
        if self.trainable:
            self.optimizer.load_state_dict(state["optimizer"])
            if "generator" in state:  # (runs saved before distributed training kept it here)
                self.generator.set_state(state["generator"])


class FeatureActor(nn.Module):
    """MAD features [..., F] (gradient stopped) and the target-directed velocity of the proprioception ->
    Gaussian over normalised actions (:class:`~mad.algos.ppo.GaussianHead`); reads ``obs["features"]`` and
    ``obs["proprioception"]``, so it drops in for the depth actor."""

    def __init__(self, cfg: ActorNetworkConfig, features: int, actions: int, initial_mean: Sequence[float] | None):
        super().__init__()
        self.head = GaussianHead(
            features + 3, actions, cfg.units, cfg.layers, cfg.init_log_std, cfg.min_log_std, initial_mean
        )

    def forward(self, obs: dict[str, Tensor]) -> Independent:
        return self.head(self._inputs(obs))

    def mean_action(self, obs: dict[str, Tensor]) -> Tensor:
        return self.head.mean_action(self._inputs(obs))

    @staticmethod
    def _inputs(obs: dict[str, Tensor]) -> Tensor:
        target_velocity = symlog(obs["proprioception"][..., TARGET_VELOCITY])
        return torch.cat([obs["features"].detach(), target_velocity], -1)
