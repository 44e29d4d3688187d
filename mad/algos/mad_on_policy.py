"""MAD-PPO and MAD-SHAC (``mad train --algo mad-ppo|mad-shac``): PPO and SHAC whose actor reads MAD's posterior
features and the target-directed velocity instead of the depth image (:mod:`mad.algos.features`). The critic
keeps the privileged state. MAD trains online from the rollouts (``mad.checkpoint`` empty) or is loaded frozen.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

from mad.algos.collect import hover_action
from mad.algos.features import FeatureActor, MADFeatures, MADFeaturesConfig
from mad.algos.ppo_trainer import PPOTrainConfig, PPOTrainer
from mad.algos.run import load_replay, rank_state, save_replay
from mad.algos.shac_trainer import SHACTrainConfig, SHACTrainer
from mad.config import ConfigError
from mad.envs.navigation import NavigationConfig


def _check_mad(cfg) -> None:
    if not cfg.mad.checkpoint and not cfg.env.grid_maps:
        raise ConfigError("env.grid_maps must be true to train MAD online (the maps are its reconstruction target)")


@dataclass
class MADPPOTrainConfig(PPOTrainConfig):
    env: NavigationConfig = field(default_factory=lambda: NavigationConfig(n_envs=64, grid_maps=True))
    mad: MADFeaturesConfig = field(default_factory=MADFeaturesConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_mad(self)


@dataclass
class MADSHACTrainConfig(SHACTrainConfig):
    env: NavigationConfig = field(
        default_factory=lambda: NavigationConfig(n_envs=64, grid_maps=True, differentiable=True)
    )
    mad: MADFeaturesConfig = field(default_factory=MADFeaturesConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_mad(self)


class MADPerception:
    """Mixin for an :class:`~mad.algos.on_policy.OnPolicyTrainer` subclass: MAD's features as the actor's input,
    MAD's updates after each iteration, its state (and replay) in the checkpoints."""

    mad: MADFeatures

    def build(self) -> None:
        self.mad = MADFeatures(self.cfg.mad, self.env, self.cfg.seed, self.run_dir, self.world)
        super().build()

    def build_actor(self) -> nn.Module:
        actor = FeatureActor(self.cfg.agent, self.mad.size, self.env.action_dim, hover_action(self.env))
        return actor.to(self.env.device)

    def after_reset(self, obs: dict[str, Tensor]) -> None:
        self.mad.start(obs)

    def observe(self, obs: dict[str, Tensor]) -> dict[str, Tensor]:
        return {**obs, "features": self.mad.observe(obs)}

    def after_step(self, action: Tensor, obs: dict[str, Tensor], reward: Tensor, terminated: Tensor, info) -> None:
        self.mad.record(action, obs, reward, terminated, info)

    def iteration(self) -> dict[str, Tensor]:
        metrics = super().iteration()
        updates = self.mad.train()
        if updates:
            metrics.update({f"mad/{k}": torch.stack([u[k] for u in updates]).mean() for k in updates[0]})
        return metrics

    def parameter_counts(self) -> dict[str, int]:
        counts = super().parameter_counts()
        counts["world_model"] = sum(p.numel() for p in self.mad.model.parameters())
        return counts

    def acting_state(self) -> dict:
        return self.mad.acting_state()

    def load_acting_state(self, state: dict) -> None:
        self.mad.load_acting_state(state)

    def local_state(self) -> dict:
        state = {**super().local_state(), "mad_generator": self.mad.generator.get_state()}
        if self.mad.trainable:
            state["mad_replay_cursor"] = self.mad.replay.cursor()
        return state

    def load_local_state(self, state: dict) -> None:
        super().load_local_state(state)
        if "mad_generator" in state:  # (older runs kept it in the "mad" entry)
            self.mad.generator.set_state(state["mad_generator"])

    def payload(self) -> dict:
        return {**super().payload(), "mad": self.mad.state_dict()}

    def save(self) -> Path | None:
        if self.mad.trainable:
            save_replay(self.run_dir, self.world, self.mad.replay)
        return super().save()

    def _load(self, payload: dict, path: Path) -> None:
        self.mad.load_state_dict(payload["mad"])  # (before the local state: it may hold an older run's generator)
        super()._load(payload, path)
        if self.mad.trainable:
            cursor = rank_state(payload, self.world, path).get("mad_replay_cursor")
            load_replay(self.run_dir, self.world, self.mad.replay, self.env.device, cursor)


class MADPPOTrainer(MADPerception, PPOTrainer):
    cfg: MADPPOTrainConfig
    kind = "mad-ppo"


class MADSHACTrainer(MADPerception, SHACTrainer):
    cfg: MADSHACTrainConfig
    kind = "mad-shac"
