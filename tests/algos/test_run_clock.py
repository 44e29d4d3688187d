"""RunClock: the time limit, checkpoint cadence and throughput of a training loop, on a fake clock."""

import math

import pytest

from mad.algos import run
from mad.algos.run import RunClock


@pytest.fixture
def clock_time(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(run.time, "monotonic", lambda: now[0])
    return now


def test_limit_cadence_and_throughput(clock_time):
    clock = RunClock(time_limit_minutes=3.0, checkpoint_minutes=0.5, env_steps=1000, updates=10, seconds_before=120.0)
    clock_time[0] += 20.0
    assert clock.running() and not clock.checkpoint_due()
    assert clock.throughput(3000, 30) == {
        "env_steps_per_s": 100.0,
        "updates_per_s": 1.0,
        "updates": 30,
        "train_minutes": 140.0 / 60.0,
    }
    clock_time[0] += 10.0  # 30 s: a checkpoint is due once, then the cadence restarts
    assert clock.checkpoint_due() and not clock.checkpoint_due()
    clock_time[0] += 29.0
    assert not clock.checkpoint_due() and clock.running()
    clock_time[0] += 1.0  # 60 s in this call, 180 s in the run: the limit
    assert not clock.running() and clock.checkpoint_due()
    assert clock.train_seconds() == 180.0  # the resumed runs' 120 s plus this call's 60 s


def test_no_time_limit(clock_time):
    clock = RunClock(time_limit_minutes=0.0, checkpoint_minutes=10.0, env_steps=0, updates=0, seconds_before=0.0)
    assert clock.deadline == math.inf
    clock_time[0] += 1e9
    assert clock.running()


def test_a_resumed_run_keeps_its_budget(clock_time):
    """The limit counts the resumed calls' seconds: a run resumed past its budget stops at once."""
    spent = RunClock(time_limit_minutes=1.0, checkpoint_minutes=10.0, env_steps=0, updates=0, seconds_before=75.0)
    assert not spent.running()
    half = RunClock(time_limit_minutes=1.0, checkpoint_minutes=10.0, env_steps=0, updates=0, seconds_before=30.0)
    clock_time[0] += 29.0
    assert half.running()
    clock_time[0] += 1.0
    assert not half.running() and half.train_seconds() == 60.0
