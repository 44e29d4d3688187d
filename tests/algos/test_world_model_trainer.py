"""World-model training loop: checkpoint round trip, kill-and-resume, NaN stop, collection, learning."""

from __future__ import annotations

import json

import pytest
import torch

from mad.algos.checkpoints import load_world_model
from mad.algos.run import CHECKPOINT
from mad.algos.world_model_trainer import WorldModelTrainConfig, WorldModelTrainer
from mad.cli import main
from mad.config import ConfigError, load_config
from mad.models.reconstruction import score_world_model
from mad.utils.checkpoint import load_checkpoint
from mad.utils.metrics import read_metrics

SHORT = ["env_steps=320", "eval_every=1000", "replay_ratio=4"]


def _config(*overrides):
    return load_config(WorldModelTrainConfig, "wm/tiny", [*SHORT, *overrides])


def test_collected_replay_follows_the_entry_convention(tmp_path):
    trainer = WorldModelTrainer(_config(), tmp_path / "run")
    for _ in range(60):
        trainer.collector.step()
    replay = trainer.replay
    filled = replay.count.clamp(max=replay.length)
    first = replay.data["is_first"]
    assert first[:, 0].all()  # the first entry of every env starts an episode
    assert (replay.data["action"][first] == 0).all() and (replay.data["reward"][first] == 0).all()
    assert int(filled.sum()) >= 4 * 61
    # a termination (continuation 0) is always followed by an episode start
    cont = replay.data["continuation"]
    for env in range(replay.n_envs):
        ends = (~cont[env, : int(filled[env]) - 1]).nonzero()[:, 0]
        assert first[env, ends + 1].all()


def test_checkpoint_round_trip_restores_identical_outputs(tmp_path):
    trainer = WorldModelTrainer(_config(), tmp_path / "run")
    trainer.train(progress=False)
    model, cfg = load_world_model(tmp_path / "run" / CHECKPOINT)
    assert cfg == trainer.cfg
    batch = trainer.eval_batch
    trainer.model.eval()
    with torch.no_grad():
        a, _ = trainer.model.observe(batch, sample=False)
        b, _ = model.observe(batch, sample=False)
        out_a, out_b = trainer.model.decode(a.feature), model.decode(b.feature)
    assert all(torch.equal(out_a[k], out_b[k]) for k in out_a)
    records = read_metrics(tmp_path / "run" / "metrics.jsonl")
    assert any("loss/occupancy" in r for r in records) and any("eval/posterior/occupancy_f1" in r for r in records)
    assert (tmp_path / "run" / "config.yaml").is_file()


def test_kill_and_resume_continues_counters_and_optimiser(tmp_path):
    run = tmp_path / "run"
    first = WorldModelTrainer(_config(), run)
    first.train(progress=False)
    saved = load_checkpoint(run / CHECKPOINT)
    assert saved["env_steps"] == first.env_steps == 320 and saved["updates"] == first.updates > 0
    with pytest.raises(ValueError, match="already holds a run"):
        WorldModelTrainer(_config(), run)
    with (run / "metrics.jsonl").open("a") as f:
        f.write('{"step": 400, "loss/total": 123.0}\n')  # logged by a killed call after its last checkpoint
    resumed = WorldModelTrainer(_config("env_steps=480"), run, resume=True)
    assert resumed.env_steps == 320 and resumed.updates == first.updates
    assert resumed.replay.size == first.replay.size  # restored: the envs go on with their running episodes
    state_a, state_b = first.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    assert state_a.keys() == state_b.keys()
    assert all(torch.equal(state_a[k]["exp_avg"], state_b[k]["exp_avg"]) for k in state_a)
    resumed.train(progress=False)
    assert resumed.env_steps == 480 and resumed.updates > first.updates
    assert load_checkpoint(run / CHECKPOINT)["updates"] == resumed.updates
    steps = [record["step"] for record in read_metrics(run / "metrics.jsonl")]
    assert steps == sorted(steps) and steps[-1] == 480  # in order: the killed call's record went
    assert all(record.get("loss/total") != 123.0 for record in read_metrics(run / "metrics.jsonl"))


def test_nan_loss_stops_with_a_clear_message_and_keeps_the_checkpoint(tmp_path):
    run = tmp_path / "run"
    trainer = WorldModelTrainer(_config(), run)
    trainer.train(progress=False)
    before = load_checkpoint(run / CHECKPOINT)
    resumed = WorldModelTrainer(_config("env_steps=640"), run, resume=True)
    original = resumed.model.loss

    def poisoned(batch):
        loss, metrics, posterior = original(batch)
        return loss * float("nan"), metrics, posterior

    resumed.model.loss = poisoned
    with pytest.raises(FloatingPointError, match="non-finite world-model loss"):
        resumed.train(progress=False)
    after = load_checkpoint(run / CHECKPOINT)
    assert after["updates"] == before["updates"]
    assert all(torch.equal(after["model"][k], before["model"][k]) for k in before["model"])


def test_config_errors():
    with pytest.raises(ConfigError, match="grid_maps"):
        load_config(WorldModelTrainConfig, "wm/tiny", ["env.grid_maps=false"])
    with pytest.raises(ConfigError, match="behaviour"):
        load_config(WorldModelTrainConfig, "wm/tiny", ["behaviour=teleport"])
    with pytest.raises(ConfigError, match="sequence_length"):
        load_config(WorldModelTrainConfig, "wm/tiny", ["sequence_length=5000"])


def test_cli_train_eval_and_picture(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train-wm", "--preset", "tiny", "--run-dir", str(run), *SHORT]) == 0
    assert main(["eval-wm", str(run / CHECKPOINT), "--envs", "2", "--steps", "40"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    scores = lines[-1]
    assert {"posterior", "prior"} <= set(scores) and len(scores["prior"]) == 16
    assert scores["updates"] > 0 and scores["env_steps"] > 0  # where in its training the model was scored
    assert "baseline/all_free_occupancy_f1" in scores["posterior"]
    references = scores["reference_occupancy_f1_by_level"]  # the classical references, per level (mad.sim.fusion)
    assert set(references) == {"fusion", "fusion_no_ground", "last_frame"}
    assert all(len(levels) == len(scores["posterior_occupancy_f1_by_level"]) for levels in references.values())
    assert scores["posterior"]["reference/fusion_f1"] >= scores["posterior"]["reference/fusion_no_ground_f1"] > 0
    assert (
        main(
            ["viz", "wm", str(run / CHECKPOINT), "--out", str(tmp_path / "wm.png"), "--curves", str(tmp_path / "c.png")]
        )
        == 0
    )
    assert (tmp_path / "c.png").stat().st_size > 10_000
    assert (tmp_path / "wm.png").stat().st_size > 10_000
    assert main(["eval-wm", str(tmp_path / "missing.pt")]) == 2


@pytest.mark.learning
def test_tiny_model_learns_the_maps(tmp_path, learning_seed, learning_record):
    """A short training on collected data: occupancy inside visible voxels and visibility beat the trivial
    baselines and the untrained model. Occupancy is asserted on its average precision (threshold-free: the tiny
    model's logits sit near the threshold, and its F1 swung 0.20-0.32 between evaluations 400 env steps apart) and
    on F1. Occupied voxels weigh x3 in the loss: at x1 the tiny model fell back to all-free for 5 of 7 seeds (F1
    0.00-0.10). Sweep (seeds 0-7): average precision 0.07-0.15 -> 0.15-0.48, 2.1-4.6 x the occupied fraction of
    the visible voxels (what an uninformative ranking gets; asserted > 1.5 x) and +0.08 to +0.34 (asserted >
    +0.05); F1 0.13-0.23 -> 0.20-0.44, +0.07 to +0.27 (asserted above the untrained model's and > all-free + 0.15,
    all-free scoring 0); visibility IoU 0.35-0.37 -> 0.77-0.83 against the best constant map's 0.58-0.61
    (asserted > constant + 0.1 and > before + 0.1); velocity error 2.6-3.0 -> 1.1-1.7 m/s. Training 3,000 env
    steps instead of 2,000 did not make it steadier: seed 2's occupancy fell to F1 0.08 (average precision 0.15)."""
    # The sweep above ran on the paper's anchor-rule maps, and this test stays on them. On the exact history's maps
    # (the default since issue 22; 8-seed sweep with this budget) the tiny model learns visibility (IoU 0.29-0.32 ->
    # 0.64-0.68, but only +0.05 to +0.11 over the constant map's 0.55-0.63) and ranks occupancy above chance
    # (average precision 1.50-3.19 x the occupied fraction) while its F1 fell for 4 of 8 seeds: the seen-only target
    # is harder, so a test on it needs a longer budget, not looser bounds.
    overrides = [f"seed={learning_seed}", f"env.seed={learning_seed}", "model.occupancy_positive_weight=3"]
    overrides.append("env.grid.history=anchors")
    cfg = load_config(WorldModelTrainConfig, "wm/tiny", overrides)
    trainer = WorldModelTrainer(cfg, tmp_path / "run")
    before = score_world_model(trainer.model, trainer.eval_batch)["posterior"]
    trainer.train(progress=False)
    after = score_world_model(trainer.model, trainer.eval_batch)["posterior"]
    learning_record(before=before, after=after)
    precision = after["occupancy_average_precision"]
    assert precision > 1.5 * after["baseline/occupied_fraction"], after
    assert precision > before["occupancy_average_precision"] + 0.05, (before, after)
    assert after["occupancy_f1"] > max(before["occupancy_f1"], after["baseline/all_free_occupancy_f1"] + 0.15)
    assert after["visibility_iou"] > after["baseline/constant_visibility_iou"] + 0.1
    assert after["visibility_iou"] > before["visibility_iou"] + 0.1
    assert after["velocity_error"] < before["velocity_error"]


def test_init_from_starts_a_run_from_a_trained_world_model(tmp_path):
    """``init_from``: a world-model run (here the target-velocity variant) starts a MAD-Dreamer run, whose model
    then holds its weights (loss weights may differ); the counters and optimiser start fresh; another architecture
    or a checkpoint without a world model is refused with the field named."""
    from mad.algos.dreamer_trainer import DreamerTrainConfig, DreamerTrainer

    source = WorldModelTrainer(_config(), tmp_path / "wm")
    source.train(progress=False)
    path = tmp_path / "wm" / CHECKPOINT
    cfg = load_config(DreamerTrainConfig, "mad-dreamer/tiny", [f"init_from={path}", "model.grid_scale=0.5", *SHORT])
    trainer = DreamerTrainer(cfg, tmp_path / "dreamer")
    expected = source.model.state_dict()
    assert all(torch.equal(value, expected[key]) for key, value in trainer.model.state_dict().items())
    assert trainer.updates == 0 and trainer.env_steps == 0
    trainer.train(progress=False)  # the reward and continuation heads go on learning from the agent's flights
    reward = [key for key in expected if key.startswith("reward_head.")]
    assert reward and any(not torch.equal(trainer.model.state_dict()[key], expected[key]) for key in reward)
    with pytest.raises(ConfigError, match=r"init_from=.*architectures differ.*deter=64 \(here 32\)"):
        WorldModelTrainer(_config(f"init_from={path}", "model.deter=32"), tmp_path / "bad")
    pictures = WorldModelTrainer(_config("model.depth_decoder=detached"), tmp_path / "pictures")
    pictures.save()  # a model with a picture-only depth decoder starts one without it (the rest loaded)
    lean = WorldModelTrainer(_config(f"init_from={tmp_path / 'pictures' / CHECKPOINT}"), tmp_path / "lean")
    assert lean.model.depth_head is None
    expected = pictures.model.state_dict()
    assert all(torch.equal(value, expected[key]) for key, value in lean.model.state_dict().items())
    with pytest.raises(ConfigError, match="init_from"):
        WorldModelTrainer(_config(f"init_from={tmp_path / 'missing.pt'}"), tmp_path / "bad2")
