"""Shared test settings and fixtures.

- The suite uses small batches, where intra-op threading only adds overhead on a shared 2-core machine.
- Hypothesis runs derandomized, so a failure reproduces on every run.
- ``trivial_task``: the task every learner's learning test solves, and a before / after evaluation of a trainer.
"""

import dataclasses

import pytest
import torch
from hypothesis import settings

torch.set_num_threads(1)
settings.register_profile("mad", derandomize=True, deadline=None)
settings.load_profile("mad")


TRIVIAL_TASK = [  # the paper's reward; no obstacles, the target 4 m ahead, 2 m/s desired speed, 5 s episodes
    "env.scene.n_obstacles=0",
    "env.scene.length=4",
    "env.max_speed=[2.0,2.0]",
    "env.episode_time=5",
]


class TrivialTask:
    overrides = TRIVIAL_TASK

    @staticmethod
    def before_and_after(trainer, episodes: int = 16) -> tuple[dict, dict]:
        """Scores of the trainer's agent on held-out episodes (scene seed 999, mean actions, loaded from its
        checkpoint as ``mad eval`` does) before and after ``trainer.train()``."""
        from mad.algos.checkpoints import load_agent
        from mad.algos.run import CHECKPOINT
        from mad.eval.agent_eval import evaluate_policy

        def score() -> dict:
            policy, cfg = load_agent(trainer.run_dir / CHECKPOINT)
            env = dataclasses.replace(cfg.env, seed=999, grid_maps=False, differentiable=False)
            return evaluate_policy(env, policy, episodes=episodes)

        trainer.save()
        before = score()
        trainer.train(progress=False)
        return before, score()


@pytest.fixture
def trivial_task() -> TrivialTask:
    return TrivialTask()
