"""The agent shipped in ``pretrained/``: a slim checkpoint that the safe loader reads and that flies."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from mad.algos.checkpoints import load_agent, load_world_model
from mad.config import ConfigError
from mad.envs.curriculum import CurriculumConfig
from mad.envs.evaluation import evaluate_policy

PRETRAINED = Path(__file__).resolve().parents[1] / "pretrained" / "mad-dreamer-cpu.pt"


def test_shipped_agent_loads_with_weights_only_and_reaches_forest_targets():
    """``pretrained/mad-dreamer-cpu.pt``: a slim MAD-Dreamer (grid-reconstructing world model) that the safe loader
    reads and that, on sampled latents, reaches the target through held-out forest-20 scenes at 5 m/s in some of 4
    episodes (91 % of 64), with the evaluation's settings (no side margin, no walls, no curriculum)."""
    payload = torch.load(PRETRAINED, map_location="cpu", weights_only=True)
    assert payload["kind"] == "dreamer" and payload["slim"]
    assert PRETRAINED.stat().st_size < 10 * 2**20
    model, cfg = load_world_model(PRETRAINED)
    assert model.cfg.target == "grids"
    policy, cfg = load_agent(PRETRAINED, latent="sample")
    scene = dataclasses.replace(cfg.env.scene, kind="forest", sparsity=20.0, side_margin=0.0, side_walls=False)
    env = dataclasses.replace(
        cfg.env, scene=scene, max_speed=(5.0, 5.0), seed=12345, grid_maps=False, curriculum=CurriculumConfig()
    )
    scores = evaluate_policy(env, policy, episodes=4)
    assert scores["episodes"] == 4 and scores["success_rate"] >= 0.5


def test_shipped_agent_evaluates_on_sampled_latents_reproducibly():
    """``latent="sample"`` acts on posterior samples (the trained behaviour), seeded by the evaluation: the same
    seed flies the same episodes, and they differ from the latent mode's."""
    policy, cfg = load_agent(PRETRAINED, latent="sample")
    env = dataclasses.replace(cfg.env, seed=7, grid_maps=False)
    first, second = (evaluate_policy(env, policy, episodes=3) for _ in range(2))
    assert json.dumps(first) == json.dumps(second)  # (NaN completion times compare unequal as floats)
    mode_policy, _ = load_agent(PRETRAINED, latent="mode")
    assert json.dumps(evaluate_policy(env, mode_policy, episodes=3)) != json.dumps(first)
    with pytest.raises(ConfigError, match="latent"):
        load_agent(PRETRAINED, latent="median")


WORLD_MODEL = PRETRAINED.with_name("mad-wm-cpu.pt")
TARGET_WORLD_MODEL = PRETRAINED.with_name("mad-wm-cpu-target.pt")


def test_shipped_world_models_load_where_the_learners_take_them():
    """``mad-wm-cpu.pt`` (task-agnostic) loads frozen as MAD-PPO's ``mad.checkpoint``; ``mad-wm-cpu-target.pt``
    (the target velocity in its input, a reward head) starts a MAD-Dreamer ``cpu`` run through ``init_from``."""
    from mad.algos.dreamer_trainer import DreamerTrainConfig
    from mad.algos.features import load_frozen_world_model
    from mad.algos.mad_on_policy import MADPPOTrainConfig
    from mad.algos.world_model_trainer import env_spaces, initialise_world_model
    from mad.config import load_config
    from mad.models.world_model import WorldModel

    for path in (WORLD_MODEL, TARGET_WORLD_MODEL):
        payload = torch.load(path, map_location="cpu", weights_only=True)
        assert payload["kind"] == "world_model" and payload["slim"] and path.stat().st_size < 10 * 2**20
    ppo = load_config(MADPPOTrainConfig, "mad-ppo/cpu", [f"mad.checkpoint={WORLD_MODEL}"])
    frozen = load_frozen_world_model(ppo.mad.checkpoint, env_spaces(ppo.env), torch.device("cpu"))
    assert frozen.cfg.task_agnostic and frozen.reward_head is None
    assert not any(p.requires_grad for p in frozen.parameters())
    dreamer = load_config(DreamerTrainConfig, "mad-dreamer/cpu", [f"init_from={TARGET_WORLD_MODEL}"])
    model = WorldModel(dreamer.model, env_spaces(dreamer.env))
    initialise_world_model(model, dreamer.init_from, env_spaces(dreamer.env), torch.device("cpu"))
    assert not model.cfg.task_agnostic and model.reward_head is not None
    saved = torch.load(TARGET_WORLD_MODEL, map_location="cpu", weights_only=True)["model"]
    assert all(torch.equal(v, saved[k].float()) for k, v in model.state_dict().items())


def test_shipped_ppo_agent_loads_with_weights_only_and_reaches_targets():
    """``pretrained/ppo-cpu.pt`` (the README's main command): a slim PPO checkpoint that the safe loader reads and
    that reaches the target through the margin-free cluttered scene in some of 4 held-out episodes (72 % of 64)."""
    path = PRETRAINED.with_name("ppo-cpu.pt")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    assert payload["slim"] and path.stat().st_size < 2 * 2**20
    policy, cfg = load_agent(path)
    scene = dataclasses.replace(cfg.env.scene, kind="cluttered", side_margin=0.0)
    scores = evaluate_policy(dataclasses.replace(cfg.env, scene=scene, seed=12345), policy, episodes=4)
    assert scores["success_rate"] >= 0.5


def test_shipped_mad_ppo_agent_carries_its_frozen_world_model_and_reaches_targets():
    """``pretrained/mad-ppo-cpu.pt``: PPO on the frozen ``mad-wm-cpu.pt``; the slim checkpoint holds that world
    model's weights (it does not depend on the file it was trained from) and, on sampled latents, reaches the target
    through the margin-free cluttered scene in some of 4 held-out episodes (58 % of 64)."""
    path = PRETRAINED.with_name("mad-ppo-cpu.pt")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    assert payload["kind"] == "mad-ppo" and payload["slim"] and path.stat().st_size < 12 * 2**20
    shipped = torch.load(WORLD_MODEL, map_location="cpu", weights_only=True)["model"]
    assert all(torch.equal(v.float(), shipped[k].float()) for k, v in payload["mad"]["model"].items())
    policy, cfg = load_agent(path, latent="sample")
    scene = dataclasses.replace(cfg.env.scene, kind="cluttered", side_margin=0.0)
    scores = evaluate_policy(dataclasses.replace(cfg.env, scene=scene, seed=12345), policy, episodes=4)
    assert scores["success_rate"] >= 0.25
