"""Learning-rate decay by env step: the piecewise-linear factor, its config errors, and the trainer applying it to
every optimiser (world model, actor, critic) on a run and its resume."""

from __future__ import annotations

import itertools
import random

import pytest

from mad.algos.dreamer_trainer import DreamerTrainConfig, DreamerTrainer
from mad.algos.schedule import LearningRateDecay
from mad.config import ConfigError, load_config
from mad.utils.metrics import read_metrics


@pytest.mark.parametrize("seed", range(20))
def test_factor_is_one_then_linear_then_final(seed):
    rng = random.Random(seed)
    start = rng.randrange(0, 10_000)
    end = start + rng.randrange(1, 10_000)
    final = rng.uniform(0.01, 0.99)
    decay = LearningRateDecay(start=start, end=end, final=final)
    assert decay.factor(0) == 1.0 and decay.factor(start) == 1.0
    assert decay.factor(end) == pytest.approx(final) and decay.factor(end + rng.randrange(1, 10**6)) == final
    middle = (start + end) / 2
    assert decay.factor(middle) == pytest.approx((1.0 + final) / 2)
    steps = sorted(rng.randrange(0, 2 * end) for _ in range(50))
    factors = [decay.factor(s) for s in steps]
    assert all(a >= b for a, b in itertools.pairwise(factors))
    assert all(final <= f <= 1.0 for f in factors)


def test_default_is_no_decay():
    assert all(LearningRateDecay().factor(s) == 1.0 for s in (0, 1, 10**9))


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"final": 0.0}, "lr_decay.final"),
        ({"final": 1.5}, "lr_decay.final"),
        ({"start": -1}, "lr_decay.start"),
        ({"start": 100, "end": 50, "final": 0.5}, "lr_decay.end=50 must be >= lr_decay.start=100"),
    ],
)
def test_bad_decay_names_the_field(fields, message):
    with pytest.raises(ConfigError, match=message):
        LearningRateDecay(**fields)


def _rates(trainer: DreamerTrainer) -> list[float]:
    return [group["lr"] for optimizer, _ in trainer.optimizers() for group in optimizer.param_groups]


def test_trainer_decays_every_optimiser_and_resumes_on_schedule(tmp_path):
    overrides = ["env_steps=320", "eval_every=100000", "lr_decay.start=128", "lr_decay.end=256", "lr_decay.final=0.25"]
    cfg = load_config(DreamerTrainConfig, "mad-dreamer/tiny", overrides)
    configured = [cfg.model.lr, cfg.agent.actor_lr, cfg.agent.critic_lr]
    trainer = DreamerTrainer(cfg, tmp_path / "run")
    assert len(trainer.optimizers()) == 3
    assert _rates(trainer) == pytest.approx(configured)
    trainer.train(progress=False)
    assert _rates(trainer) == pytest.approx([0.25 * rate for rate in configured])
    factors = [r["lr_factor"] for r in read_metrics(tmp_path / "run" / "metrics.jsonl") if "lr_factor" in r]
    assert factors[0] > 0.25 and factors[-1] == pytest.approx(0.25)

    # a resume with a later schedule: the checkpoint's optimiser rates give way to the schedule at its env step
    later = [*overrides[:2], "env_steps=480", "lr_decay.start=320", "lr_decay.end=1000", "lr_decay.final=0.5"]
    resumed = DreamerTrainer(load_config(DreamerTrainConfig, "mad-dreamer/tiny", later), tmp_path / "run", True)
    resumed.train(progress=False)
    factor = resumed.cfg.lr_decay.factor(resumed.env_steps)
    assert 0.5 < factor < 1.0
    # (set at the last vector step that updated, a few env steps before the end)
    worst = max(abs(rate - factor * c) / c for rate, c in zip(_rates(resumed), configured, strict=True))
    assert worst < 0.05


def test_no_decay_keeps_the_configured_rates(tmp_path):
    cfg = load_config(DreamerTrainConfig, "mad-dreamer/tiny", ["env_steps=192", "eval_every=100000"])
    trainer = DreamerTrainer(cfg, tmp_path / "run")
    trainer.train(progress=False)
    assert _rates(trainer) == [cfg.model.lr, cfg.agent.actor_lr, cfg.agent.critic_lr]
