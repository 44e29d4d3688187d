"""Shared test settings and fixtures.

- The suite uses small batches, where intra-op threading only adds overhead on a shared 2-core machine.
- Hypothesis runs derandomized, so a failure reproduces on every run.
- ``trivial_task``: the task every learner's learning test solves, and a before / after evaluation of a trainer.
- ``device``: the tests that hold on any device take it; they run on the CPU and, where CUDA is present, again on
  the GPU (marker ``cuda``: ``pytest -m cuda`` runs only those), comparing against CPU oracles.
- Learning tests (marker ``learning``) take a ``learning_seed``: seed 0 by default, a sweep with
  ``--learning-seeds 0-7``; ``--learning-log=F.jsonl`` appends each run's figures to a file, and
  ``--frozen-learners`` turns every optimiser step into a no-op, the control under which each of them must fail.
  The sweep the recipes were verified with: ``pytest -n 2 -m learning --learning-seeds 0-7 --learning-log=s.jsonl``.
"""

import dataclasses
import json
import os
from typing import ClassVar

import pytest
import torch
from hypothesis import settings

torch.set_num_threads(1)
settings.register_profile("mad", derandomize=True, deadline=None)
settings.load_profile("mad")


def pytest_addoption(parser):
    group = parser.getgroup("learning tests")
    group.addoption("--learning-seeds", default="0", help="seeds of every learning test: '0-7', '0,3' or '5'")
    group.addoption("--learning-log", default=None, help="append each learning run's figures to this JSONL file")
    group.addoption("--frozen-learners", action="store_true", help="control: every optimiser step does nothing")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "learning(minutes=1): trains an agent or a model and asserts that it improved (~minutes on a core)"
    )
    config.addinivalue_line("markers", "heavy: takes tens of seconds; scheduled right after the learning tests")
    config.addinivalue_line("markers", "cuda: the CUDA run of a device-independent test (skipped without a GPU)")


def _seeds(text: str) -> list[int]:
    seeds = []
    for part in text.split(","):
        low, _, high = part.strip().partition("-")
        if not low.isdigit() or (high and not high.isdigit()):
            raise pytest.UsageError(f"--learning-seeds={text!r}: expected seeds like '0-7', '0,3' or '5'")
        seeds.extend(range(int(low), int(high or low) + 1))
    return seeds


def pytest_generate_tests(metafunc):
    if "learning_seed" in metafunc.fixturenames:
        seeds = _seeds(metafunc.config.getoption("learning_seeds"))
        metafunc.parametrize("learning_seed", seeds, ids=[f"seed{s}" for s in seeds])


def pytest_collection_modifyitems(config, items):
    """Longest first: learning tests (by their ``minutes`` hint, default 1), then heavy ones, then the rest. Under
    ``--dist load --maxschedchunk 1`` each worker takes the next test when it is free, so the long tests start
    early on different workers and the short ones fill in around them (``worksteal`` hands each worker a
    contiguous half of the list up front: every learning test landed on one worker)."""

    def key(item):
        learning, heavy = item.get_closest_marker("learning"), item.get_closest_marker("heavy")
        return (learning is None, -(learning.kwargs.get("minutes", 1) if learning else 0), heavy is None)

    items.sort(key=key)


@pytest.fixture(
    params=[
        pytest.param("cpu"),
        pytest.param(
            "cuda",
            marks=[pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")],
        ),
    ]
)
def device(request) -> torch.device:
    """The device a device-independent test runs on: the CPU, and CUDA when present."""
    return torch.device(request.param)


@pytest.fixture(autouse=True)
def _frozen_learners(request, monkeypatch):
    if request.config.getoption("frozen_learners"):
        monkeypatch.setattr(torch.optim.Adam, "step", lambda self, closure=None: None)


@pytest.fixture
def learning_record(request):
    """``record(**figures)``: appends the figures a learning test asserts on to ``--learning-log``, if given."""
    path = request.config.getoption("learning_log")

    def record(**figures) -> None:
        if path:
            line = json.dumps({"test": request.node.nodeid, **figures}, default=float)
            with open(path, "a") as f:  # one short append per run: safe across pytest-xdist workers
                f.write(line + "\n")
                f.flush()
                os.fsync(f.fileno())

    return record


TRIVIAL_TASK = [  # the paper's reward; no obstacles, the target 4 m ahead, 2 m/s desired speed, 5 s episodes
    "env.scene.n_obstacles=0",
    "env.scene.length=4",
    "env.max_speed=[2.0,2.0]",
    "env.episode_time=5",
]


class TrivialTask:
    overrides = TRIVIAL_TASK
    # PPO's updates for the task (PPO and MAD-PPO): four epochs of four minibatches per rollout (the tiny preset's
    # 2 x 2 arrived too late for some seeds) and the cpu preset's log-std floor.
    ppo: ClassVar[list[str]] = ["agent.epochs=4", "agent.minibatches=4", "agent.min_log_std=-2.0"]

    @staticmethod
    def seeded(seed: int) -> list[str]:
        """Overrides that seed a trainer and its training scenes (the held-out scenes keep seed 999)."""
        return [f"seed={seed}", f"env.seed={seed}"]

    @staticmethod
    def before_and_after(trainer, episodes: int = 16, checkpoint: str = "checkpoint.pt") -> tuple[dict, dict]:
        """Scores of the trainer's agent on held-out episodes (scene seed 999, mean actions, loaded from its
        checkpoint as ``mad eval`` does) before and after ``trainer.train()``; after training the agent of
        ``checkpoint`` (e.g. ``best.pt``, selected on validation flights) is scored."""
        from mad.algos.checkpoints import load_agent
        from mad.algos.run import CHECKPOINT
        from mad.envs.evaluation import evaluate_policy

        def score(name: str) -> dict:
            policy, cfg = load_agent(trainer.run_dir / name)
            env = dataclasses.replace(cfg.env, seed=999, grid_maps=False, differentiable=False)
            return evaluate_policy(env, policy, episodes=episodes)

        trainer.save()
        before = score(CHECKPOINT)
        trainer.train(progress=False)
        return before, score(checkpoint)


@pytest.fixture
def trivial_task() -> TrivialTask:
    return TrivialTask()
