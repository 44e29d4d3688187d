"""Loading the checkpoints the trainers write, by their ``kind``: the run config, the world model, the agent."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch

from mad.algos.dreamer import ActorCritic
from mad.algos.dreamer_trainer import DreamerTrainConfig
from mad.algos.features import FeatureActor
from mad.algos.latent_policy import LATENTS, LatentActor
from mad.algos.mad_on_policy import MADPPOTrainConfig, MADSHACTrainConfig
from mad.algos.ppo_trainer import PPOPolicy, PPOTrainConfig, build_depth_actor
from mad.algos.shac_trainer import SHACTrainConfig
from mad.algos.world_model_trainer import WorldModelTrainConfig, env_spaces
from mad.config import ConfigError, check_choice, from_dict
from mad.envs.navigation import NavigationEnv
from mad.envs.policies import Policy
from mad.models.world_model import Spaces, WorldModel, WorldModelConfig
from mad.utils.checkpoint import load_checkpoint

CONFIGS = {
    "world_model": WorldModelTrainConfig,
    "dreamer": DreamerTrainConfig,
    "ppo": PPOTrainConfig,
    "shac": SHACTrainConfig,
    "mad-ppo": MADPPOTrainConfig,
    "mad-shac": MADSHACTrainConfig,
}
DEPTH_AGENTS = ("ppo", "shac")  # kinds whose actor reads the depth image (no latent state)


def load_run(path: str | Path, device: torch.device | str = "cpu") -> tuple[dict, WorldModelTrainConfig]:
    """The payload and the parsed run config of a trainer checkpoint (any kind of :data:`CONFIGS`)."""
    payload = load_checkpoint(path, device)
    kind = payload.get("kind")
    if kind not in CONFIGS:
        raise ValueError(f"{str(path)!r} holds a {kind!r} checkpoint; expected one of {', '.join(CONFIGS)}")
    return payload, from_dict(CONFIGS[kind], payload["config"])


def _world_model(payload: dict, cfg, path: str | Path, device: torch.device | str) -> WorldModel:
    """The world model (eval mode) of a loaded trainer payload."""
    if "model" not in payload:
        raise ValueError(f"{str(path)!r} holds a {payload['kind']!r} checkpoint without a world model")
    model = WorldModel(cfg.model, Spaces(**payload["spaces"])).to(device)
    model.load_state_dict(payload["model"])
    return model.eval()


def _dreamer(payload: dict, cfg, path: str | Path, device: torch.device | str) -> tuple[WorldModel, ActorCritic]:
    if payload["kind"] != "dreamer":
        raise ValueError(f"{str(path)!r} holds a {payload['kind']!r} checkpoint, not a Dreamer agent")
    model = _world_model(payload, cfg, path, device)
    agent = ActorCritic(cfg.agent, model.rssm.feature_size, model.spaces.actions).to(device)
    agent.load_state_dict(payload["agent"])
    return model, agent.eval()


def load_world_model(path: str | Path, device: torch.device | str = "cpu") -> tuple[WorldModel, WorldModelTrainConfig]:
    """The world model (eval mode) and run config of a ``world_model`` or agent checkpoint."""
    payload, cfg = load_run(path, device)
    return _world_model(payload, cfg, path, device), cfg


def load_dreamer(
    path: str | Path, device: torch.device | str = "cpu"
) -> tuple[WorldModel, ActorCritic, DreamerTrainConfig]:
    """World model and actor-critic (eval mode) and run config of a ``dreamer`` checkpoint."""
    payload, cfg = load_run(path, device)
    return (*_dreamer(payload, cfg, path, device), cfg)


def load_agent(
    path: str | Path, device: torch.device | str = "cpu", deterministic: bool = True, latent: str | None = None
) -> tuple[Callable[[NavigationEnv], Policy], object]:
    """A policy factory ``env -> policy`` for the agent of a checkpoint (mean actions unless not
    ``deterministic``; ``latent``: the posterior's latent ``mode`` or a ``sample`` for agents on a world model,
    see :class:`~mad.algos.latent_policy.LatentPolicy`) and the run config."""
    if latent is not None:
        check_choice("latent", latent, LATENTS)
    payload, cfg = load_run(path, device)
    if payload["kind"] in DEPTH_AGENTS:  # the same depth actor
        if latent is not None:
            raise ConfigError(f"latent={latent!r}: the {payload['kind']} agent of {str(path)!r} has no latent state")

        def depth_policy(env: NavigationEnv) -> Policy:
            actor = build_depth_actor(cfg, env)
            actor.load_state_dict(payload["actor"])
            return PPOPolicy(actor.eval(), env, deterministic=deterministic)

        return depth_policy, cfg
    model, actor = _latent_agent(payload, cfg, path, device)
    return (lambda env: actor.policy(model, env, deterministic, latent)), cfg


def load_latent_agent(path: str | Path, device: torch.device | str = "cpu") -> tuple[WorldModel, LatentActor, object]:
    """World model and actor (eval mode) and run config of an agent acting on a world model's posterior
    (``dreamer``, ``mad-ppo`` or ``mad-shac`` checkpoint): what ``mad export`` exports."""
    payload, cfg = load_run(path, device)
    return (*_latent_agent(payload, cfg, path, device), cfg)


def _latent_agent(payload: dict, cfg, path: str | Path, device: torch.device | str) -> tuple[WorldModel, LatentActor]:
    kind = payload["kind"]
    if kind == "dreamer":
        model, agent = _dreamer(payload, cfg, path, device)
        return model, LatentActor(agent.actor, reads_proprioception=False)
    if kind in ("mad-ppo", "mad-shac"):  # MAD features + the target velocity
        model = mad_world_model(payload, env_spaces(cfg.env), device)
        actor = FeatureActor(cfg.agent, model.rssm.feature_size, model.spaces.actions, None)
        actor.load_state_dict(payload["actor"])
        return model, LatentActor(actor.to(device).eval(), reads_proprioception=True)
    raise ValueError(f"{str(path)!r} holds a {kind!r} checkpoint, not an agent acting on a world model's state")


def mad_world_model(payload: dict, spaces: Spaces, device: torch.device | str) -> WorldModel:
    """The MAD (trained online or frozen) of a MAD-PPO / MAD-SHAC checkpoint, in eval mode."""
    state = payload["mad"]
    model = WorldModel(from_dict(WorldModelConfig, state["model_config"]), spaces).to(device)
    model.load_state_dict(state["model"])
    return model.eval()
