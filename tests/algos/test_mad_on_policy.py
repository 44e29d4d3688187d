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
from mad.envs.evaluation import evaluate_policy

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
    assert resumed.mad.replay.size == trainer.mad.replay.size  # the envs go on with their running episodes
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
    for change in ("env.camera.width=16", "env.camera.mount_pitch_deg=10", "env.grid.x_range=[-4.0,4.0]"):
        # an image of another size, another camera mount, the same grid shape placed elsewhere around the drone
        other = load_config(MADPPOTrainConfig, "mad-ppo/tiny", [f"mad.checkpoint={checkpoint}", change])
        with pytest.raises(ValueError, match="was built for"):
            MADPPOTrainer(other, tmp_path / "other")


def test_online_mad_needs_grid_maps():
    with pytest.raises(ConfigError, match="grid_maps"):
        load_config(MADPPOTrainConfig, "mad-ppo/tiny", ["env.grid_maps=false"])


# MAD trains alongside at a low replay ratio (one model update per 640 env steps after 4,096 prefilled): the model
# updates dominate the cost of a learning run, and the actor's input keeps changing while MAD learns.
MAD_ALONGSIDE = ["env.n_envs=32", "mad.replay_ratio=0.1", "mad.prefill=4096"]


@pytest.mark.learning(minutes=3)
def test_mad_shac_learns_to_approach_a_near_target(tmp_path, trivial_task, learning_seed, learning_record):
    """SHAC's trivial-task test with the actor on MAD's features trained online: from hovering until the time-out
    (4.48 m from the target) to approaching it, ~2 min on one core. Sweep (seeds 0-7, 197 k env steps): final
    distance 0.47 / 0.44 / 0.60 / 0.69 / 0.47 / 0.93 / 1.46 / 0.52 m (asserted < 1.79), collisions 0-6 %
    (asserted <= 12.5 %), arrivals 7-16 of 16 (not asserted). At 131 k env steps seed 2 still hovered (2.76 m) and
    seed 3 crashed in 6 of 16 episodes."""
    overrides = [
        *trivial_task.overrides,
        *trivial_task.seeded(learning_seed),
        *MAD_ALONGSIDE,
        "env_steps=196608",
        "agent.horizon=32",
        "agent.actor_lr=3e-4",
    ]
    trainer = MADSHACTrainer(load_config(MADSHACTrainConfig, "mad-shac/tiny", overrides), tmp_path / "run")
    before, after = trivial_task.before_and_after(trainer)
    learning_record(before=before, after=after)
    assert trainer.mad.updates > 0
    assert before["success_rate"] == 0.0
    assert after["final_distance"] < 0.4 * before["final_distance"], (before, after)
    assert after["collision_rate"] + after["out_of_arena_rate"] <= 0.125, after


@pytest.mark.learning(minutes=2)
def test_mad_ppo_learns_to_approach_a_near_target_on_a_frozen_mad(
    tmp_path, trivial_task, learning_seed, learning_record
):
    """The paper's transfer setting: a tiny task-agnostic MAD trained on ``wander`` flights of the trivial task
    (2,000 env steps), then PPO's trivial-task recipe (131 k env steps) with the actor on that MAD's frozen
    features: from hovering until the time-out to approaching the target. Sweep (seeds 0-7): final distance 0.74 /
    0.50 / 0.49 / 0.54 / 0.76 / 1.35 / 0.82 / 0.56 m (asserted < 1.79), reward per step 0.347 -> 0.454-0.551
    (asserted > 0.377), no crash, arrivals 0-16 of 16 (at 197 k env steps: 0.49-1.31 m). (With MAD trained
    alongside, the actor's input drifts as MAD learns and PPO's outcome varied from seed to seed: 12 / 0 / 6 of 16
    after 262 k env steps; online MAD's learning is asserted with SHAC above.)"""
    seeded = trivial_task.seeded(learning_seed)
    wm_overrides = [*trivial_task.overrides, *seeded, "model.task_agnostic=true"]
    world_model = WorldModelTrainer(load_config(WorldModelTrainConfig, "wm/tiny", wm_overrides), tmp_path / "wm")
    world_model.train(progress=False)
    overrides = [
        *trivial_task.overrides,
        *seeded,
        f"mad.checkpoint={tmp_path / 'wm' / CHECKPOINT}",
        "env.grid_maps=false",  # frozen: no reconstruction targets needed
        "env.n_envs=32",
        "env_steps=131072",
        *trivial_task.ppo,
        "agent.lr=1e-3",
        "agent.entropy=0.01",
    ]
    trainer = MADPPOTrainer(load_config(MADPPOTrainConfig, "mad-ppo/tiny", overrides), tmp_path / "run")
    before, after = trivial_task.before_and_after(trainer)
    learning_record(before=before, after=after)
    assert not trainer.mad.trainable
    assert before["success_rate"] == 0.0
    assert after["final_distance"] < 0.4 * before["final_distance"], (before, after)
    assert after["reward_per_step"] > before["reward_per_step"] + 0.03, (before, after)
    assert after["collision_rate"] + after["out_of_arena_rate"] <= 0.125, after


def test_fine_tuning_starts_from_a_world_model_checkpoint(tmp_path):
    """``mad.init_from``: MAD starts from the checkpoint's weights and trains on (the maps are needed again);
    with ``mad.checkpoint`` too, or another architecture, the run is refused naming the field."""
    wm = WorldModelTrainer(
        load_config(WorldModelTrainConfig, "wm/tiny", ["env_steps=240", "model.task_agnostic=true"]), tmp_path / "wm"
    )
    wm.train(progress=False)
    checkpoint = str(tmp_path / "wm" / CHECKPOINT)
    saved = {k: v.clone() for k, v in wm.model.state_dict().items()}
    cfg = load_config(MADPPOTrainConfig, "mad-ppo/tiny", ["env_steps=512", f"mad.init_from={checkpoint}"])
    trainer = MADPPOTrainer(cfg, tmp_path / "run")
    assert trainer.mad.trainable
    assert all(torch.equal(v, saved[k]) for k, v in trainer.mad.model.state_dict().items())
    trainer.train(progress=False)
    assert trainer.mad.updates > 0
    assert any(not torch.equal(v, saved[k]) for k, v in trainer.mad.model.state_dict().items())
    with pytest.raises(ConfigError, match="exclude each other"):
        load_config(MADPPOTrainConfig, "mad-ppo/tiny", [f"mad.init_from={checkpoint}", f"mad.checkpoint={checkpoint}"])
    other = load_config(MADPPOTrainConfig, "mad-ppo/tiny", [f"mad.init_from={checkpoint}", "mad.model.deter=32"])
    with pytest.raises(ConfigError, match=r"mad\.init_from=.*architectures differ"):
        MADPPOTrainer(other, tmp_path / "other")
