"""The agent shipped in ``pretrained/``: a slim checkpoint that the safe loader reads and that flies."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from mad.algos.checkpoints import load_agent, load_world_model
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
