"""MAD-PPO / MAD-SHAC: MAD trains alongside (or stays frozen), the actor reads its features with gradients
stopped, checkpoints resume every part, the agents fly through the evaluator."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from mad.algos.checkpoints import load_agent
from mad.algos.mad_on_policy import MADPPOTrainConfig, MADPPOTrainer, MADSHACTrainConfig, MADSHACTrainer
from mad.algos.run import CHECKPOINT
from mad.algos.world_model_trainer import WorldModelTrainConfig, WorldModelTrainer
from mad.config import ConfigError, load_config
from mad.eval.agent_eval import evaluate_policy

CASES = {
    "mad-ppo": (MADPPOTrainConfig, MADPPOTrainer),
    "mad-shac": (MADSHACTrainConfig, MADSHACTrainer),
}


@pytest.mark.parametrize("algo", list(CASES))
def test_trains_alongside_resumes_and_flies(tmp_path, algo):
    config_class, trainer_class = CASES[algo]
    cfg = load_config(config_class, f"{algo}/tiny", ["env_steps=512"])
    run = tmp_path / "run"
    trainer = trainer_class(cfg, run)
    trainer.train(progress=False)
    assert trainer.mad.updates > 0 and trainer.mad.collected == 512
    assert "world_model" in trainer.parameter_counts()
    resumed = trainer_class(dataclasses.replace(cfg, env_steps=768), run, resume=True)
    assert (resumed.mad.updates, resumed.mad.collected) == (trainer.mad.updates, 512)
    # the saved replay, plus the first entries of the fresh episodes a resumed run starts
    assert resumed.mad.replay.size == trainer.mad.replay.size + cfg.env.n_envs
    for key, value in resumed.mad.model.state_dict().items():
        assert torch.equal(value, trainer.mad.model.state_dict()[key])
    resumed.train(progress=False)
    assert resumed.mad.updates > trainer.mad.updates
    policy, loaded = load_agent(run / CHECKPOINT)
    env_cfg = dataclasses.replace(loaded.env, differentiable=False, grid_maps=False)
    assert evaluate_policy(env_cfg, policy, episodes=2)["episodes"] == 2


def test_actor_gradient_does_not_reach_mad(tmp_path):
    cfg = load_config(MADPPOTrainConfig, "mad-ppo/tiny", ["env_steps=128"])
    trainer = MADPPOTrainer(cfg, tmp_path / "run")
    observed = trainer.observe(trainer.obs)
    trainer.actor(observed).mean.sum().backward()
    assert all(p.grad is None for p in trainer.mad.model.parameters())
    assert any(p.grad is not None for p in trainer.actor.parameters())


def test_frozen_transfer_from_a_world_model_checkpoint(tmp_path):
    wm = WorldModelTrainer(
        load_config(WorldModelTrainConfig, "wm/tiny", ["env_steps=240", "model.task_agnostic=true"]), tmp_path / "wm"
    )
    wm.train(progress=False)
    checkpoint = str(tmp_path / "wm" / CHECKPOINT)
    overrides = ["env_steps=256", f"mad.checkpoint={checkpoint}", "env.grid_maps=false"]  # frozen: no maps needed
    cfg = load_config(MADPPOTrainConfig, "mad-ppo/tiny", overrides)
    trainer = MADPPOTrainer(cfg, tmp_path / "run")
    before = {k: v.clone() for k, v in trainer.mad.model.state_dict().items()}
    trainer.train(progress=False)
    assert trainer.mad.updates == 0 and not trainer.mad.trainable
    assert all(torch.equal(v, trainer.mad.model.state_dict()[k]) for k, v in before.items())
    other = load_config(MADPPOTrainConfig, "mad-ppo/tiny", [f"mad.checkpoint={checkpoint}", "env.camera.width=16"])
    with pytest.raises(ValueError, match="was built for"):
        MADPPOTrainer(other, tmp_path / "other")


def test_online_mad_needs_grid_maps():
    with pytest.raises(ConfigError, match="grid_maps"):
        load_config(MADPPOTrainConfig, "mad-ppo/tiny", ["env.grid_maps=false"])
