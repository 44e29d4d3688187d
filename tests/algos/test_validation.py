"""Validation flights: the schedule, best.pt only on an improvement, the validation scenes, resume, and the
Dreamer trainer's best checkpoint flying through ``mad eval``'s loader."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from mad.algos.checkpoints import load_agent
from mad.algos.dreamer_trainer import DreamerTrainConfig, DreamerTrainer
from mad.algos.run import CHECKPOINT
from mad.algos.validation import BEST, VALIDATION_SEED_OFFSET, ValidationConfig, Validator, rank
from mad.config import ConfigError, load_config
from mad.envs.evaluation import evaluate_policy
from mad.envs.navigation import NavigationConfig
from mad.envs.policies import make_policy
from mad.sim.scene import SceneConfig
from mad.utils.checkpoint import load_checkpoint, save_checkpoint

ENV = NavigationConfig(n_envs=4, seed=3, episode_time=2.0, render_depth=False, scene=SceneConfig(n_obstacles=0))


def _toward_target(env):
    """Accelerates toward the target velocity: in a scene without obstacles it earns more than hovering."""

    def act(obs):
        proprioception = obs["proprioception"]
        action = 2.0 * (proprioception[:, 0:3] - proprioception[:, 3:6])
        action[:, 2] += 9.81
        return action

    return act


def test_schedule_and_best_only_on_improvement(tmp_path):
    validator = Validator(ValidationConfig(every=100, episodes=4), ENV, tmp_path)
    assert not ValidationConfig().every and not Validator(ValidationConfig(), ENV, tmp_path).due(10**9)
    assert list(validator.env_cfgs) == ["cluttered"]
    (validation_env,) = validator.env_cfgs.values()
    assert validation_env.seed == ENV.seed + VALIDATION_SEED_OFFSET and not validation_env.grid_maps
    assert not validator.due(99) and validator.due(100)
    hover = validator.validate(100, lambda env: make_policy("hover", env), lambda: {"kind": "test", "agent": 1})
    assert hover["validation/improved"] == 1.0 and not validator.due(150) and validator.due(200)
    assert load_checkpoint(tmp_path / BEST)["agent"] == 1
    again = validator.validate(200, lambda env: make_policy("hover", env), lambda: {"kind": "test", "agent": 2})
    assert again["validation/improved"] == 0.0 and load_checkpoint(tmp_path / BEST)["agent"] == 1  # a tie: kept
    better = validator.validate(300, _toward_target, lambda: {"kind": "test", "agent": 3})
    expected = evaluate_policy(validation_env, _toward_target, 4)
    assert rank(expected) > rank(evaluate_policy(validation_env, lambda env: make_policy("hover", env), 4))
    assert better["validation/improved"] == 1.0 and better["validation/reward_per_step"] == expected["reward_per_step"]
    saved = load_checkpoint(tmp_path / BEST)
    assert saved["agent"] == 3
    assert {k: v for k, v in saved["validation_scores"].items() if v == v} == {
        k: v for k, v in expected.items() if v == v
    }
    restored = Validator(ValidationConfig(every=100, episodes=4), ENV, tmp_path)
    restored.load_state_dict(validator.state_dict())
    assert restored.best == rank(expected) and restored.last_at == 300


def test_validation_leaves_the_callers_random_streams_alone(tmp_path):
    validator = Validator(ValidationConfig(every=1, episodes=2), ENV, tmp_path)
    torch.manual_seed(0)
    validator.validate(1, lambda env: make_policy("random", env, seed=None), lambda: {"kind": "test"})
    after = torch.rand(3)
    torch.manual_seed(0)
    assert torch.equal(after, torch.rand(3))


def test_validation_scenes_take_the_side_walls_asked_for(tmp_path):
    """Null keeps the training scene's walls (and their probability); true / false put them in every validation
    scene or in none, and change nothing else."""
    scene = SceneConfig(n_obstacles=0, side_walls=True, side_walls_probability=0.5, side_margin=0.0)
    walled = dataclasses.replace(ENV, scene=scene)
    for side_walls, expected in ((None, (True, 0.5)), (False, (False, 1.0)), (True, (True, 1.0))):
        validator = Validator(ValidationConfig(every=1, side_walls=side_walls), walled, tmp_path)
        walls, probability = expected
        assert validator.env_cfgs["cluttered"].scene == dataclasses.replace(
            scene, side_walls=walls, side_walls_probability=probability
        )


def test_validation_on_several_scene_kinds_ranks_the_pooled_flights(tmp_path):
    """``validation.scenes``: each listed kind is flown ``episodes`` times with the training scene's other settings
    (the corridor without side walls); the rank is that of all flights pooled, so the success rate is the mean of
    the kinds' own evaluations, each of which is logged."""
    walled = dataclasses.replace(ENV, scene=SceneConfig(n_obstacles=0, side_walls=True, side_margin=0.0))
    cfg = ValidationConfig(every=1, episodes=4, side_walls=False, scenes=("cluttered", "forest", "corridor"))
    validator = Validator(cfg, walled, tmp_path)
    assert list(validator.env_cfgs) == ["cluttered", "forest", "corridor"]
    for kind, env in validator.env_cfgs.items():
        assert env.scene == dataclasses.replace(walled.scene, kind=kind, side_walls=False)
        assert env.seed == ENV.seed + VALIDATION_SEED_OFFSET
    logged = validator.validate(1, _toward_target, lambda: {"kind": "test"})
    alone = {kind: evaluate_policy(env, _toward_target, 4) for kind, env in validator.env_cfgs.items()}
    for kind, scores in alone.items():
        assert logged[f"validation/{kind}/success_rate"] == scores["success_rate"]
    mean = sum(scores["success_rate"] for scores in alone.values()) / 3
    assert logged["validation/success_rate"] == pytest.approx(mean)
    per_step = sum(scores["reward_per_step"] for scores in alone.values()) / 3
    assert validator.best == pytest.approx((mean, per_step))
    assert load_checkpoint(tmp_path / BEST)["validation_scores"]["episodes"] == 12


@pytest.mark.parametrize("scenes", [["desert"], ["forest", "forest"]])
def test_bad_validation_scenes_name_the_field(scenes):
    with pytest.raises(ConfigError, match=r"validation\.scenes"):
        load_config(ValidationConfig, None, [f"scenes={scenes}"])


@pytest.mark.parametrize("field, value", [("every", -1), ("episodes", 0), ("side_walls", "off")])
def test_bad_validation_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=f"validation.{field}"):
        ValidationConfig(**{field: value})


def test_dreamer_writes_a_best_checkpoint_that_flies_and_resumes_the_schedule(tmp_path):
    """Validation every 160 env steps of a tiny run: ``best.pt`` holds the best validated agent with its scores,
    loads through ``mad eval``'s loader and flies; the metrics log the flights; a resumed run keeps the best rank
    and the schedule."""
    overrides = [
        "env_steps=320",
        "eval_every=100000",
        "replay_ratio=4",
        "validation.every=160",
        "validation.episodes=2",
    ]
    cfg = load_config(DreamerTrainConfig, "dreamer/tiny", overrides)
    run = tmp_path / "run"
    trainer = DreamerTrainer(cfg, run)
    trainer.train(progress=False)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    flights = [r for r in records if "validation/success_rate" in r]
    assert len(flights) >= 2  # at 160 (the prefill is 200 in the tiny preset: so at 200 or later) and at the end
    best = load_checkpoint(run / BEST)
    assert best["kind"] == "dreamer" and rank(best["validation_scores"]) == trainer.validator.best
    policy, loaded = load_agent(run / BEST)
    env = dataclasses.replace(loaded.env, seed=999, grid_maps=False, differentiable=False)
    assert evaluate_policy(env, policy, episodes=2)["episodes"] == 2
    resumed = DreamerTrainer(dataclasses.replace(cfg, env_steps=480), run, resume=True)
    assert resumed.validator.state_dict() == trainer.validator.state_dict()
    assert load_checkpoint(run / CHECKPOINT)["validation"] == trainer.validator.state_dict()


def test_resume_keeps_a_best_checkpoint_written_after_the_last_checkpoint(tmp_path):
    """A call killed after a validation wrote ``best.pt`` but before its next checkpoint: the resumed validator's
    bar is the better of the checkpoint's best and ``best.pt``'s, so a worse agent cannot overwrite it."""
    validator = Validator(ValidationConfig(every=100), NavigationConfig(), tmp_path)
    validator.load_state_dict({"best": [0.25, 0.1], "last_at": 100})  # no best.pt yet: the checkpoint's state
    assert validator.best == (0.25, 0.1)
    scores = {"success_rate": 0.5, "reward_per_step": -0.3}
    save_checkpoint(tmp_path / BEST, {"kind": "dreamer", "validation_scores": scores})
    validator.load_state_dict({"best": [0.25, 0.1], "last_at": 100})
    assert validator.best == (0.5, -0.3) and validator.last_at == 100
    validator.load_state_dict({"best": [0.75, 0.0], "last_at": 300})  # the checkpoint's bar is the higher one
    assert validator.best == (0.75, 0.0)
    validator.load_state_dict({"best": None, "last_at": 0})
    assert validator.best == (0.5, -0.3)


def test_dreamer_validations_gate_its_curriculum(tmp_path, monkeypatch):
    """With ``env.curriculum.best_headroom`` the trainer hands each validation's verdict to the env's curriculum:
    an improvement lifts the ceiling to the current level plus the headroom, a non-improving validation leaves a
    level above the ceiling at the ceiling."""
    overrides = ["validation.every=160", "validation.episodes=2", "env.curriculum.enabled=true"]
    overrides += ["env.curriculum.start=0.6", "env.curriculum.best_headroom=0.1"]
    trainer = DreamerTrainer(load_config(DreamerTrainConfig, "dreamer/tiny", overrides), tmp_path / "run")
    curriculum = trainer.env.curriculum
    assert float(curriculum.ceiling) == pytest.approx(0.7)
    verdicts = iter([1.0, 0.0])
    monkeypatch.setattr(
        trainer.validator, "validate", lambda *args: {"validation/improved": next(verdicts)}, raising=True
    )
    curriculum.level.fill_(0.65)
    trainer.env_steps = trainer.cfg.prefill + 160
    trainer.validate(final=True)  # improved at 0.65: the ceiling 0.75
    assert float(curriculum.ceiling) == pytest.approx(0.75) and curriculum.difficulty == pytest.approx(0.65)
    curriculum.level.fill_(0.9)  # risen past it (as a restored older ceiling would leave it)
    trainer.env_steps += 160
    trainer.validate(final=True)
    assert curriculum.difficulty == pytest.approx(0.75) and float(curriculum.ceiling) == pytest.approx(0.75)
