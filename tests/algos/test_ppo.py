"""PPO: GAE and the clipped loss against hand computation, the running normaliser, training, resume, NaN stop."""

from __future__ import annotations

import json

import pytest
import torch

from mad.algos.checkpoints import load_agent
from mad.algos.ppo import GaussianHead, RunningMeanStd, clipped_policy_loss, gae
from mad.algos.ppo_trainer import PPOTrainConfig, PPOTrainer
from mad.algos.run import CHECKPOINT
from mad.cli import main
from mad.config import ConfigError, load_config
from mad.envs.evaluation import evaluate_policy
from mad.envs.navigation import REWARD_TERMS
from mad.utils.checkpoint import load_checkpoint, save_checkpoint


def _config(*overrides):
    return load_config(PPOTrainConfig, "ppo/tiny", list(overrides))


def test_gae_by_hand():
    """Three steps of one env: a truncation after step 0 (bootstrap from its final value, no accumulation across
    it), then a termination at step 2 (no bootstrap)."""
    reward = torch.tensor([[1.0], [2.0], [3.0]])
    value = torch.tensor([[0.5], [1.0], [2.0]])
    next_value = torch.tensor([[4.0], [2.0], [9.0]])  # 4: the truncated episode's final observation
    terminated = torch.tensor([[False], [False], [True]])
    done = torch.tensor([[True], [False], [True]])
    gamma, lam = 0.9, 0.8
    advantage, returns = gae(reward, value, next_value, terminated, done, gamma, lam)
    delta2 = 3.0 - 2.0  # terminated: no bootstrap
    delta1 = 2.0 + 0.9 * 2.0 - 1.0
    delta0 = 1.0 + 0.9 * 4.0 - 0.5
    expected = torch.tensor([[delta0], [delta1 + gamma * lam * delta2], [delta2]])
    assert torch.allclose(advantage, expected)
    assert torch.allclose(returns, expected + value)


def test_clipped_policy_loss_by_hand():
    old = torch.zeros(4)
    log_prob = torch.log(torch.tensor([1.5, 0.5, 1.1, 0.7]))
    advantage = torch.tensor([2.0, 2.0, -1.0, -1.0])
    # ratios 1.5 / 0.5 / 1.1 / 0.7 with clip 0.2: min(r A, clip(r) A) = 2.4, 1.0, -1.1, -0.8
    loss = clipped_policy_loss(log_prob, old, advantage, 0.2)
    assert torch.isclose(loss, -torch.tensor([2.4, 1.0, -1.1, -0.8]).mean())


def test_log_std_floor_bounds_the_noise_and_stops_its_gradient_below():
    head = GaussianHead(4, 3, 8, 1, init_log_std=-1.0, min_log_std=-2.0)
    x = torch.randn(5, 4)
    with torch.no_grad():
        head.log_std.copy_(torch.tensor([-3.0, -2.0, -1.5]))
    dist = head(x)
    assert torch.allclose(dist.base_dist.stddev[0], torch.tensor([-2.0, -2.0, -1.5]).exp())
    dist.entropy().sum().backward()  # d entropy / d log std = 1 per dim where the floor does not bind
    assert head.log_std.grad[0] == 0.0 and head.log_std.grad[2] == 5.0


def test_log_std_floor_is_checked():
    with pytest.raises(ConfigError, match=r"agent\.min_log_std"):
        _config("agent.min_log_std=0.0")  # above init_log_std


def test_running_mean_std_matches_the_whole_data():
    g = torch.Generator().manual_seed(0)
    data = [torch.randn(n, generator=g) * 3 + 2 for n in (5, 50, 7)]
    stats = RunningMeanStd(eps=0.0)
    for chunk in data:
        stats.update(chunk)
    everything = torch.cat(data)
    assert torch.isclose(stats.mean, everything.mean(), atol=1e-5)
    assert torch.isclose(stats.var, everything.var(unbiased=False), atol=1e-4)
    x = torch.randn(9, generator=g)
    assert torch.allclose(stats.denormalise(stats.normalise(x)), x, atol=1e-5)


def test_train_checkpoint_resume_and_eval(tmp_path):
    run = tmp_path / "run"
    first = PPOTrainer(_config(), run)
    first.train(progress=False)
    assert first.updates == 8 and first.env_steps == 1024
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert {"loss/policy", "loss/value", "agent/entropy", "agent/approx_kl", "env_steps_per_s"} <= set(records[-1])
    assert {f"reward/{name}" for name in REWARD_TERMS} <= set(records[-1])
    saved = load_checkpoint(run / CHECKPOINT)
    resumed = PPOTrainer(_config("env_steps=1536"), run, resume=True)
    assert (resumed.env_steps, resumed.updates) == (1024, 8)
    state = resumed.optimizer.state_dict()["state"]
    assert all(torch.equal(state[k]["exp_avg"], saved["optimizers"]["adam"]["state"][k]["exp_avg"]) for k in state)
    resumed.train(progress=False)
    assert (resumed.env_steps, resumed.updates) == (1536, 12)
    policy, cfg = load_agent(run / CHECKPOINT)
    scores = evaluate_policy(cfg.env, policy, episodes=3)
    assert scores["episodes"] == 3
    with pytest.raises(ConfigError, match=r"latent='sample'.*no latent state"):
        load_agent(run / CHECKPOINT, latent="sample")


def test_nan_stops_with_intact_checkpoint(tmp_path):
    run = tmp_path / "run"
    trainer = PPOTrainer(_config(), run)
    trainer.train(progress=False)
    with torch.no_grad():
        trainer.critic.net[-1].weight.fill_(float("nan"))
    trainer.cfg.env_steps = trainer.env_steps + 256
    with pytest.raises(FloatingPointError, match="non-finite"):
        trainer.train(progress=False)
    assert load_checkpoint(run / CHECKPOINT)["updates"] == 8


def test_cli_train_ppo(tmp_path, capsys):
    run = str(tmp_path / "run")
    assert main(["train", "--algo", "ppo", "--preset", "tiny", "--run-dir", run, "env_steps=256"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert lines[0]["parameters"]["actor"] > 0 and lines[-1]["env_steps"] == 256
    # mad eval at another obstacle count of the cluttered scene (e.g. a curriculum's easier stages)
    out = tmp_path / "eval.json"
    args = ["eval", f"{run}/checkpoint.pt", "--scene", "cluttered", "--episodes", "2", "--out", str(out)]
    assert main([*args, "--obstacles", "0"]) == 0
    assert json.loads(out.read_text())["obstacles"] == 0
    assert json.loads(out.read_text())["side_walls"] is False  # the run's
    assert main([*args, "--side-walls", "on"]) == 0
    assert json.loads(out.read_text())["side_walls"] is True
    capsys.readouterr()
    assert main([*args, "--obstacles", "-1"]) == 2
    assert "scene.n_obstacles=-1" in capsys.readouterr().err
    # a run trained on a GPU evaluates on the CPU (the default --device), whatever its config says
    payload = load_checkpoint(f"{run}/checkpoint.pt")
    payload["config"]["env"]["device"] = "cuda"
    save_checkpoint(tmp_path / "gpu-run.pt", payload)
    assert main(["eval", str(tmp_path / "gpu-run.pt"), "--episodes", "2", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["episodes"] == 2
    # mad bench forest on the checkpoint: one cell, its JSON and the figures
    bench = ["bench", "forest", f"{run}/checkpoint.pt", "--out", str(tmp_path / "bench"), "--sparsity", "30"]
    assert main([*bench, "--speed", "5", "--scenes", "2"]) == 0
    cell = json.loads((tmp_path / "bench" / "forest" / "checkpoint" / "sparsity30_speed5.json").read_text())
    assert cell["scenes"] == 2 and cell["checkpoint"].endswith("checkpoint.pt")
    assert (tmp_path / "bench" / "forest_success.png").is_file()


@pytest.mark.learning
def test_ppo_learns_to_reach_a_near_target(tmp_path, trivial_task, learning_seed, learning_record):
    """A trivial task in about a minute: the untrained policy hovers until the time-out; after 98 k env steps
    (192 updates of four epochs x four minibatches) the mean-action policy reaches the target in most held-out
    episodes and earns more reward per step. Sweep (seeds 0-7): 14-16 of 16 arrived (asserted >= 8); reward per
    step 0.347 -> 0.470-0.553 (asserted > 0.447). The same at 197 k env steps: 16 of 16 for every seed. With two
    epochs of two minibatches (the tiny preset) seed 0 ended 1.16 m short on one machine and arrived on another."""
    overrides = ["env.n_envs=32", "env_steps=98304", "agent.lr=0.001", "agent.entropy=0.01", *trivial_task.ppo]
    cfg = _config(*trivial_task.overrides, *trivial_task.seeded(learning_seed), *overrides)
    before, after = trivial_task.before_and_after(PPOTrainer(cfg, tmp_path / "run"))
    learning_record(before=before, after=after)
    assert before["success_rate"] == 0.0
    assert after["success_rate"] >= 0.5, after
    assert after["reward_per_step"] > before["reward_per_step"] + 0.1, (before, after)
