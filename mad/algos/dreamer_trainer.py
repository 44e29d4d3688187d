"""Online MAD-Dreamer / DreamerV3 training (``mad train --algo mad-dreamer|dreamer``).

The world-model loop of :class:`~mad.algos.world_model_trainer.WorldModelTrainer` (collect, replay ratio,
held-out reconstruction scores, atomic checkpoints, resume) with the actor as the behaviour policy and, after
every world-model update past the first ``pretrain_updates``, one actor-critic update on rollouts imagined from
``agent.starts`` distinct replay windows of ``agent.context`` entries (:mod:`mad.algos.dreamer`). With
``imitation.weight > 0`` the privileged planner labels the collected states and the actor also imitates it
(:mod:`mad.algos.imitation`), alone during the pretraining updates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import torch
from torch import Tensor

from mad.algos.collect import hover_action, normalise_action
from mad.algos.dreamer import ActorCritic, ActorCriticConfig
from mad.algos.imitation import ImitationConfig, PlannerLabels, guidance
from mad.algos.latent_policy import LatentPolicy
from mad.algos.validation import ValidationConfig, Validator
from mad.algos.world_model_trainer import WorldModelTrainConfig, WorldModelTrainer
from mad.config import ConfigError, check_choice, check_range
from mad.envs.navigation import NavigationEnv
from mad.envs.policies import POLICIES, Policy, make_policy
from mad.models.reconstruction import steps_into_episode
from mad.models.rssm import State, index
from mad.models.world_model import OBSERVE_KEYS, WorldModel


def batch_starts(posterior: State, is_first: Tensor, context: int, starts: int, generator: torch.Generator) -> State:
    """Up to ``starts`` distinct posteriors of a world-model batch (``posterior`` and ``is_first`` [B, T]) at least
    ``context - 1`` entries into their episode (a row's first entry counts as an episode start): the imagination
    starts of ``agent.starts_from=batch``."""
    rows, steps = (steps_into_episode(is_first) >= context - 1).nonzero(as_tuple=True)
    pick = torch.randperm(rows.numel(), generator=generator)[:starts].to(rows.device)
    return index(posterior, (rows[pick], steps[pick]))


@dataclass
class DreamerTrainConfig(WorldModelTrainConfig):
    agent: ActorCriticConfig = field(default_factory=ActorCriticConfig)
    behaviour: str = "actor"  # "actor" (on-policy Dreamer) or a scripted policy of mad.envs.policies
    prefill_behaviour: str = "actor"  # collects the first ``prefill`` env steps ("random": DreamerV3's uniform fill)
    pretrain_updates: int = 0  # world-model-only updates at the end of the prefill, before the actor-critic learns
    validation: ValidationConfig = field(default_factory=ValidationConfig)  # flights that select best.pt
    imitation: ImitationConfig = field(default_factory=ImitationConfig)  # guidance by the privileged planner

    BEHAVIOURS: ClassVar[tuple[str, ...]] = ("actor", *POLICIES)

    @property
    def validates(self) -> bool:
        return self.validation.every > 0

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choice("prefill_behaviour", self.prefill_behaviour, self.BEHAVIOURS)
        check_range("pretrain_updates", self.pretrain_updates, 0, 1e9)
        if self.model.task_agnostic:
            raise ConfigError("model.task_agnostic must be false for Dreamer (imagination needs the reward head)")


def dreamer_policy(model: WorldModel, agent: ActorCritic, env: NavigationEnv, deterministic: bool = False):
    """The Dreamer actor acting in ``env`` on the posterior state (:class:`~mad.algos.latent_policy.LatentPolicy`)."""
    return LatentPolicy(model, lambda features, obs: agent.actor(features), env, deterministic)


class PrefillThenActor:
    """The prefill policy until the trainer has ``prefill`` env steps stored, then the actor; the actor filters its
    posterior all along, fed the actions actually taken, so it starts mid-episode on a current state."""

    def __init__(self, prefill: Policy, actor: LatentPolicy, trainer: WorldModelTrainer):
        self.prefill, self.actor, self.trainer = prefill, actor, trainer

    def __call__(self, obs: dict[str, Tensor]) -> Tensor:
        action = self.actor(obs)
        if self.trainer.env_steps < self.trainer.cfg.prefill:
            action = self.prefill(obs)
            self.actor.action = normalise_action(self.trainer.env, action)
        return action

    def state_dict(self) -> dict:
        return {"prefill": self.prefill.state_dict(), "actor": self.actor.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.prefill.load_state_dict(state["prefill"])
        self.actor.load_state_dict(state["actor"])


class DreamerTrainer(WorldModelTrainer):
    cfg: DreamerTrainConfig
    kind = "dreamer"

    def build_agent(self) -> None:
        features, actions = self.model.rssm.feature_size, self.spaces.actions
        self.agent = ActorCritic(self.cfg.agent, features, actions, hover_action(self.env)).to(self.env.device)
        self.starts = self.world.share("agent.starts", self.cfg.agent.starts)  # this rank's imagined rollouts
        self.validator = Validator(self.cfg.validation, self.cfg.env, self.run_dir)
        if self.cfg.env.curriculum.gated and self.world.parallel:
            raise ConfigError(
                "env.curriculum.best_headroom needs a single rank (validation flies on rank 0 only); "
                f"this launch has {self.world.size}"
            )

    def modules(self) -> dict[str, torch.nn.Module]:
        return {**super().modules(), "agent": self.agent}

    def validate(self, final: bool) -> dict[str, float]:
        """Validation flights of the mean-action policy on the posterior (what ``mad eval`` flies) once the prefill
        is stored, every ``validation.every`` env steps and at the end; the best agent goes to ``best.pt``."""
        validator = self.validator
        due = validator.due(self.env_steps) or (final and validator.enabled and validator.last_at < self.env_steps)
        if not due or self.env_steps < self.cfg.prefill:
            return {}

        def policy(env: NavigationEnv) -> Policy:
            return dreamer_policy(self.model, self.agent, env, deterministic=True)

        self.model.eval()
        self.agent.eval()
        try:
            logged = validator.validate(self.env_steps, policy, self.payload)
        finally:
            self.model.train()
            self.agent.train()
        self.env.gate_curriculum(bool(logged["validation/improved"]))
        return logged

    def optimizers(self) -> list[tuple[torch.optim.Optimizer, float]]:
        agent = self.cfg.agent
        own = [(self.agent.actor_optimizer, agent.actor_lr), (self.agent.critic_optimizer, agent.critic_lr)]
        return super().optimizers() + own

    def parameter_counts(self) -> dict[str, int]:
        counts = {f"world_model/{k}": v for k, v in super().parameter_counts().items()}
        for name in ("actor", "critic"):
            counts[name] = sum(p.numel() for p in getattr(self.agent, name).parameters())
        return counts

    def teacher(self) -> Policy | None:
        imitation = self.cfg.imitation
        return PlannerLabels(self.env, imitation, lambda: self.env_steps) if imitation.enabled else None

    def behaviour_policy(self, seed: int) -> Policy:
        cfg = self.cfg
        if cfg.behaviour != "actor":
            return super().behaviour_policy(seed)
        actor = dreamer_policy(self.model, self.agent, self.env)
        if cfg.prefill_behaviour == "actor":
            return actor
        return PrefillThenActor(make_policy(cfg.prefill_behaviour, self.env, seed=seed + 1), actor, self)

    def imagination_starts(self, posterior: State, batch: dict[str, Tensor]) -> State:
        """The start states [S] of this update's imagined rollouts (``agent.starts_from``): the last posterior of
        ``agent.starts`` fresh replay windows of ``agent.context`` entries, or up to ``agent.starts`` distinct
        posteriors of the world-model batch (``posterior`` [B, T]) at least ``agent.context - 1`` entries into
        their episode (a row's first entry counts as an episode start: the filter starts there); each rank
        imagines its share of ``agent.starts``."""
        agent = self.cfg.agent
        if agent.starts_from == "batch":
            return batch_starts(posterior, batch["is_first"], agent.context, self.starts, self.generator)
        windows = self.replay.sample(self.starts, agent.context, self.generator, keys=OBSERVE_KEYS)
        with torch.no_grad():
            filtered, _ = self.model.observe(windows)
        return index(filtered, (slice(None), -1))

    def payload(self) -> dict:
        return {
            **super().payload(),
            "agent": self.agent.state_dict(),
            "agent_optimizer": self.agent.optimizer_state(),
            "validation": self.validator.state_dict(),
        }

    def _load(self, payload: dict, path: Path) -> None:
        super()._load(payload, path)
        self.agent.load_state_dict(payload["agent"])
        self.agent.load_optimizer_state(payload["agent_optimizer"])
        if "validation" in payload:  # checkpoints from before validation flights have none
            self.validator.load_state_dict(payload["validation"])

    def updates_due(self) -> int:
        """The replay-ratio schedule, plus ``pretrain_updates`` in one burst once the prefill is stored (DreamerV1's
        pretraining: imagination starts from a model that has seen the prefill, not from an untrained one)."""
        burst = self.cfg.pretrain_updates if self.env_steps >= self.cfg.prefill else 0
        return super().updates_due() + burst

    def update(self) -> dict[str, Tensor]:
        metrics, posterior, batch = self.model_update()
        imitation = self.cfg.imitation
        guide = guidance(posterior, batch, imitation.weight) if imitation.active(self.env_steps) else None
        pretraining = self.updates <= self.cfg.pretrain_updates
        if pretraining and guide is None:
            return metrics
        try:
            if pretraining:
                metrics.update(self.agent.imitate(guide))
            else:
                metrics.update(self.agent.update(self.model, self.imagination_starts(posterior, batch), guide))
        except FloatingPointError as error:
            raise FloatingPointError(
                f"{error} at update {self.updates}; stopped, the last checkpoint in {str(self.run_dir)!r} is intact"
            ) from error
        return metrics
