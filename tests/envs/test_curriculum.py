"""The training curriculum: a ramp driven by success rates, thinner and slower episodes, resumed with the run."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from mad.config import ConfigError, load_config
from mad.envs.curriculum import Curriculum, CurriculumConfig
from mad.envs.evaluation import evaluate_policy
from mad.envs.navigation import NavigationConfig, NavigationEnv


def test_difficulty_ramps_by_one_step_per_window_of_episodes():
    curriculum = Curriculum(CurriculumConfig(enabled=True, start=0.5, step=0.1, window=4))
    assert not curriculum.record(torch.tensor([True, True, True]))  # the window is not full yet
    assert curriculum.record(torch.tensor([True])) and curriculum.difficulty == pytest.approx(0.6)
    curriculum.record(torch.tensor([True, False, False, False]))  # 25 %: between the thresholds, no change
    assert curriculum.difficulty == pytest.approx(0.6)
    curriculum.record(torch.zeros(4, dtype=torch.bool))  # 0 %: down one step, never more
    assert curriculum.difficulty == pytest.approx(0.5)
    for _ in range(20):
        curriculum.record(torch.ones(4, dtype=torch.bool))
    assert curriculum.difficulty == 1.0  # clamped at the configured task
    assert Curriculum(CurriculumConfig()).difficulty == 1.0 and not Curriculum(CurriculumConfig()).record(
        torch.zeros(8, dtype=torch.bool)
    )
    with pytest.raises(ConfigError, match=r"curriculum.lower_below=0.6 must not exceed curriculum.raise_above"):
        CurriculumConfig(lower_below=0.6, raise_above=0.5)
    with pytest.raises(ConfigError, match=r"curriculum.obstacles\[0\]"):
        CurriculumConfig(obstacles=(-0.1, 1.0))


def _env(curriculum: CurriculumConfig, n_envs: int = 256, sync_free: bool = False) -> NavigationEnv:
    cfg = NavigationConfig(n_envs=n_envs, seed=3, render_depth=False, curriculum=curriculum, sync_free=sync_free)
    return NavigationEnv(cfg)


def test_easy_episodes_keep_a_fraction_of_the_obstacles_and_scale_the_speed():
    full = _env(CurriculumConfig())
    easy = _env(CurriculumConfig(enabled=True, start=0.0, obstacles=(0.25, 1.0), speed=(0.5, 1.0)))
    kept = easy.scene.obstacle_mask.float().sum() / full.scene.obstacle_mask.float().sum()
    assert kept == pytest.approx(0.25, abs=0.03)
    low, high = full.cfg.max_speed
    assert easy.max_speed.min() >= 0.5 * low - 1e-6 and easy.max_speed.max() <= 0.5 * high + 1e-6
    # a dropped obstacle is gone for the collision test (its points are free space)
    dropped = full.scene.spheres.mask & ~easy.scene.spheres.mask
    env, k = dropped.nonzero()[0].tolist()
    centre = easy.scene.spheres.center[env, k]
    assert easy.scene.sdf(centre.expand(easy.n_envs, 1, 3))[env, 0] > 0
    assert full.scene.sdf(centre.expand(full.n_envs, 1, 3))[env, 0] <= 0


@pytest.mark.parametrize("sync_free", [False, True])
def test_finished_episodes_raise_the_difficulty_of_the_next_ones(sync_free):
    """raise_above=0 raises every window: after a few windows new episodes hold more obstacles (in the culled
    step and in the sync-free one, whose curriculum decides on the device)."""
    cfg = CurriculumConfig(enabled=True, start=0.0, step=0.5, window=8, raise_above=0.0, lower_below=0.0)
    env = _env(cfg, n_envs=16, sync_free=sync_free)
    env.reset()
    before = env.scene.obstacle_mask.float().mean()
    ended, generator = 0, torch.Generator().manual_seed(0)
    while env.curriculum.difficulty < 1.0:
        _, _, terminated, truncated, _ = env.step(40 * torch.rand(16, 3, generator=generator) - 20)
        ended += int((terminated | truncated).sum())
        assert ended < 10_000
    for _ in range(400):  # let every env start an episode at the full difficulty
        env.step(40 * torch.rand(16, 3, generator=generator) - 20)
    assert env.scene.obstacle_mask.float().mean() > before + 0.3
    state = env.curriculum.state_dict()
    resumed = _env(cfg, n_envs=16)
    resumed.load_curriculum(state)
    assert resumed.curriculum.difficulty == 1.0 and resumed.reset() is not None
    assert resumed.scene.obstacle_mask.float().mean() > before + 0.3


def test_evaluation_flies_the_configured_task():
    cfg = NavigationConfig(n_envs=4, seed=5, render_depth=False, curriculum=CurriculumConfig(enabled=True))
    seen = []

    def policy(env):
        seen.append(env.curriculum.difficulty)
        return lambda obs: torch.zeros(env.n_envs, 3)

    evaluate_policy(dataclasses.replace(cfg, episode_time=0.5), policy, episodes=2)
    assert seen == [1.0]


def test_a_run_resumes_its_curriculum(tmp_path):
    from mad.algos.ppo_trainer import PPOTrainConfig, PPOTrainer

    overrides = ["env_steps=512", "env.episode_time=0.3", "env.curriculum.enabled=true", "env.curriculum.window=1"]
    overrides += ["env.curriculum.raise_above=0.0", "env.curriculum.lower_below=0.0", "env.curriculum.step=0.01"]
    cfg = load_config(PPOTrainConfig, "ppo/tiny", overrides)
    trainer = PPOTrainer(cfg, tmp_path / "run")
    trainer.train(progress=False)
    reached = trainer.env.curriculum.difficulty
    assert reached > 0.0
    resumed = PPOTrainer(dataclasses.replace(cfg, env_steps=512), tmp_path / "run", resume=True)
    assert resumed.env.curriculum.difficulty == reached


def test_a_gated_curriculum_stays_within_the_headroom_of_the_best_validated_level():
    """best_headroom=0.1, step 0.05, every window raising: the level stops at start + 0.1 until a validation
    improves; an improvement at 0.1 lifts the ceiling to 0.2; a later non-improving validation after the level
    has reached it changes nothing, and a ceiling below the level pulls the level down to it (the counts restart)."""
    cfg = CurriculumConfig(
        enabled=True, start=0.0, step=0.05, window=2, raise_above=0.0, lower_below=0.0, best_headroom=0.1
    )
    curriculum = Curriculum(cfg)
    for _ in range(10):
        curriculum.record(torch.ones(2, dtype=torch.bool))
    assert curriculum.difficulty == pytest.approx(0.1)
    assert not curriculum.validated(improved=True)  # ceiling 0.2, nothing lowered
    for _ in range(10):
        curriculum.record(torch.ones(2, dtype=torch.bool))
    assert curriculum.difficulty == pytest.approx(0.2)
    assert not curriculum.validated(improved=False) and curriculum.difficulty == pytest.approx(0.2)
    curriculum.ceiling.fill_(0.15)  # as a checkpoint of an earlier best would restore
    curriculum.record(torch.ones(1, dtype=torch.bool))  # half a window counted ...
    assert curriculum.validated(improved=False) and curriculum.difficulty == pytest.approx(0.15)
    assert int(curriculum.episodes) == 0  # ... and dropped with the lowered level
    state = curriculum.state_dict()
    resumed = Curriculum(cfg)
    resumed.load_state_dict(state)
    assert resumed.state_dict() == state
    ungated = Curriculum(dataclasses.replace(cfg, best_headroom=None))
    assert not ungated.validated(improved=False) and float(ungated.ceiling) == 1.0


def test_a_lowered_gate_redraws_the_episodes_not_yet_started():
    cfg = CurriculumConfig(enabled=True, start=0.8, best_headroom=0.0)
    env = _env(cfg, n_envs=8)
    env.reset()
    env.curriculum.ceiling.fill_(0.0)
    env.gate_curriculum(improved=False)
    assert env.curriculum.difficulty == 0.0 and env._pool is None


@pytest.mark.parametrize(
    "algo, overrides, message",
    [
        ("ppo", [], "only the Dreamer learners fly"),
        ("mad-ppo", [], "only the Dreamer learners fly"),
        ("mad-dreamer", ["validation.every=0"], "needs a Dreamer learner with validation.every > 0"),
        ("mad-dreamer", ["env.curriculum.best_headroom=1.5"], r"curriculum.best_headroom"),
    ],
)
def test_a_gate_without_validation_flights_is_refused(algo, overrides, message):
    from mad.algos.registry import ALGORITHMS

    gate = ["env.curriculum.enabled=true", "env.curriculum.best_headroom=0.1", *overrides]
    with pytest.raises(ConfigError, match=message):
        load_config(ALGORITHMS[algo].config, f"{algo}/tiny", gate)
