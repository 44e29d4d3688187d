"""The agent shipped in ``pretrained/``: a slim checkpoint that the safe loader reads and that flies."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from mad.algos.checkpoints import load_agent, load_world_model
from mad.config import ConfigError
from mad.envs.evaluation import evaluate_policy

PRETRAINED = Path(__file__).resolve().parents[1] / "pretrained" / "mad-dreamer-cpu.pt"


def test_shipped_agent_loads_with_weights_only_and_flies():
    payload = torch.load(PRETRAINED, map_location="cpu", weights_only=True)
    assert payload["kind"] == "dreamer" and payload["slim"]
    assert PRETRAINED.stat().st_size < 10 * 2**20
    model, cfg = load_world_model(PRETRAINED)
    assert model.cfg.target == "grids"
    policy, cfg = load_agent(PRETRAINED)
    scores = evaluate_policy(dataclasses.replace(cfg.env, seed=5), policy, episodes=2)
    assert scores["episodes"] == 2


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
