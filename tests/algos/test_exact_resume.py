"""Exact resume: a run killed (SIGTERM) half way and resumed trains bit for bit as the run that was not.

Every learner (and ``mad train-wm``) is trained for N env steps straight, and again with a SIGTERM sent once it has
collected about N/2, then resumed from the checkpoint the stop wrote. The oracle is the uninterrupted run: the same
parameters, optimiser moments, counters, replay, validation rank and logged metrics (all but the wall-clock
figures). What has to survive the stop: the envs' running episodes, counters, visibility history and episodes
drawn ahead, the behaviour policy's state (posterior, previous action, scripted noise) and a teacher's, the RNG
streams, the updates not yet logged, the episode statistics and the evaluation schedule; and, where the run was
killed between writing its replay and its checkpoint (emulated: the replay on disk a few entries ahead), the replay
as the checkpoint saw it.
"""

from __future__ import annotations

import signal

import pytest
import torch

from mad.algos.registry import ALGORITHMS
from mad.algos.run import CHECKPOINT, REPLAY, save_replay
from mad.algos.world_model_trainer import WorldModelTrainConfig, WorldModelTrainer
from mad.config import load_config
from mad.utils.checkpoint import load_checkpoint
from mad.utils.metrics import read_metrics

WALL_CLOCK = ("env_steps_per_s", "updates_per_s", "train_minutes")

SHORT_WM = ["env_steps=480", "prefill=120", "replay_ratio=8", "eval_every=160", "eval_envs=2", "eval_steps=30"]
VALIDATION = ["validation.every=160", "validation.episodes=2"]
OVERRIDES = {  # learner: a run of a few updates that crosses evaluations, validations and episode ends
    "world-model": [*SHORT_WM, "behaviour=explore"],
    "mad-dreamer": [*SHORT_WM, "prefill_behaviour=wander", *VALIDATION],
    "mad-dreamer+imitation": [*SHORT_WM, "prefill_behaviour=wander", "imitation.weight=1", "imitation.every=3"],
    "dreamer": ["env_steps=480", "prefill=120", "eval_every=1000", "replay_ratio=8"],
    "ppo": ["env_steps=512"],
    "shac": ["env_steps=384"],
    "mad-ppo": ["env_steps=512", "mad.prefill=128"],
    "mad-shac": ["env_steps=384", "mad.prefill=128"],
}


def _config_and_trainer(learner: str):
    overrides = [*OVERRIDES[learner], "env.episode_time=2"]  # (episodes end within each half)
    if learner == "world-model":
        return load_config(WorldModelTrainConfig, "wm/tiny", overrides), WorldModelTrainer
    spec = ALGORITHMS[learner.split("+")[0]]  # ("+": a variant of the learner)
    return load_config(spec.config, f"{spec.presets}/tiny", overrides), spec.trainer


def _stop_at(trainer, env_steps: int) -> None:
    """Send this process a SIGTERM once ``trainer`` has collected ``env_steps``: the loop's stop handler finishes
    the step, checkpoints and returns (the path a ``kill`` takes)."""
    name = "step" if hasattr(trainer, "collector") else "iteration"
    owner = trainer.collector if name == "step" else trainer
    original = getattr(owner, name)

    def step_then_stop(*args, **kwargs):
        out = original(*args, **kwargs)
        if trainer.env_steps >= env_steps:
            signal.raise_signal(signal.SIGTERM)
        return out

    setattr(owner, name, step_then_stop)


def _tear_the_last_save(cfg, trainer_class, run_dir) -> None:
    """Leave the run's replay a few entries ahead of its checkpoint, as a run killed after writing its replay and
    before its checkpoint does (the resume must take them back)."""
    trainer = trainer_class(cfg, run_dir, resume=True)
    replay = trainer.mad.replay if hasattr(trainer, "mad") else getattr(trainer, "replay", None)
    if replay is None or not (run_dir / REPLAY).is_file():
        return
    entry = {key: torch.ones_like(value[:, 0]) for key, value in replay.data.items()}
    entry.update({key: torch.ones(replay.n_envs, replay.n_voxels, dtype=torch.bool) for key in replay.map_keys})
    for _ in range(3):
        replay.add(entry)
    save_replay(run_dir, trainer.world, replay)


def _records(run_dir) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in WALL_CLOCK} for r in read_metrics(run_dir / "metrics.jsonl")]


def _state(trainer) -> dict[str, torch.Tensor]:
    """Every trained tensor: module parameters and buffers, and the optimisers' moments."""
    payload = trainer.payload()
    out = {f"{name}.{k}": v for name, module in trainer.modules().items() for k, v in module.state_dict().items()}
    for key in ("optimizer", "optimizers", "agent_optimizer", "mad"):
        if key in payload:
            out.update(_flatten(payload[key], key))
    return out


def _flatten(tree, prefix: str) -> dict[str, torch.Tensor]:
    if isinstance(tree, torch.Tensor):
        return {prefix: tree}
    if isinstance(tree, dict):
        return {k: v for key, item in tree.items() for k, v in _flatten(item, f"{prefix}.{key}").items()}
    if isinstance(tree, (list, tuple)):
        return {k: v for i, item in enumerate(tree) for k, v in _flatten(item, f"{prefix}.{i}").items()}
    return {prefix: torch.tensor(float(tree))} if isinstance(tree, (int, float)) else {}


@pytest.mark.heavy
@pytest.mark.parametrize("learner", list(OVERRIDES))
def test_a_killed_and_resumed_run_trains_as_the_uninterrupted_one(tmp_path, learner):
    cfg, trainer_class = _config_and_trainer(learner)
    straight = trainer_class(cfg, tmp_path / "straight")
    straight.train(progress=False)

    killed = trainer_class(cfg, tmp_path / "split")
    _stop_at(killed, cfg.env_steps // 2)
    killed.train(progress=False)
    stopped_at = load_checkpoint(tmp_path / "split" / CHECKPOINT)["env_steps"]
    assert cfg.env_steps // 2 <= stopped_at < cfg.env_steps  # (stopped half way, not at the end)
    _tear_the_last_save(cfg, trainer_class, tmp_path / "split")
    resumed = trainer_class(cfg, tmp_path / "split", resume=True)
    resumed.train(progress=False)

    assert (resumed.env_steps, resumed.updates) == (straight.env_steps, straight.updates)
    expected, got = _state(straight), _state(resumed)
    assert expected.keys() == got.keys()
    different = [k for k in expected if not torch.equal(expected[k], got[k])]
    assert not different, f"{len(different)} tensors differ after the resume, e.g. {different[:3]}"
    if hasattr(straight, "replay"):
        saved, restored = straight.replay.state_dict(), resumed.replay.state_dict()
        for key in saved:  # (bit for bit; a teacher's labels hold NaN where none was asked for)
            torch.testing.assert_close(restored[key], saved[key], rtol=0, atol=0, equal_nan=True)
    if hasattr(straight, "validator"):
        assert resumed.validator.state_dict() == straight.validator.state_dict()
    assert _records(tmp_path / "split") == _records(tmp_path / "straight")
