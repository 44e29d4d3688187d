"""Data-parallel training (mad.utils.distributed): ``torchrun`` launches of 1 and 2 ranks on gloo, compared
(tests/algos/distributed_worker.py does the training); and the single-process rules of the world helpers."""

import functools
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from filelock import FileLock

from mad.algos.ppo_trainer import PPOTrainConfig, PPOTrainer
from mad.config import ConfigError, load_config
from mad.envs.navigation import NavigationConfig
from mad.utils.distributed import SEED_STRIDE, World, init_world

WORKER = Path(__file__).with_name("distributed_worker.py")


def launch(ranks: int, out: Path, algo: str) -> None:
    """``torchrun`` the worker for ``algo`` on ``ranks`` processes; rank 0 writes ``out/ws<ranks>.pt``."""
    out.mkdir(parents=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}"]
    done = subprocess.run([*command, str(WORKER), str(out), algo], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]


ALGOS = ("ppo", "mad-dreamer")


@pytest.fixture(scope="session")
def launches(tmp_path_factory, worker_id):
    """``launches(algo)``: the results {ranks: {...}} of the 1- and 2-rank launches of ``algo``, once per test
    session. pytest-xdist workers share them through the session's temporary folder, one lock per learner: the
    first worker to need a learner launches it, a worker that needs the other one launches that meanwhile, and
    later ones read the results."""
    shared = worker_id != "master"  # under xdist, each worker's base folder sits in the session's
    base = tmp_path_factory.getbasetemp().parent / "distributed" if shared else tmp_path_factory.mktemp("distributed")

    @functools.cache
    def results(algo: str) -> dict[int, dict]:
        root = base / algo
        with FileLock(f"{root}.lock"):
            if not (root / "done").is_file():
                for ranks in (1, 2):
                    launch(ranks, root / f"ws{ranks}", algo)
                (root / "done").touch()
        return {
            ranks: {**torch.load(root / f"ws{ranks}" / f"ws{ranks}.pt"), "root": root / f"ws{ranks}"}
            for ranks in (1, 2)
        }

    return results


# Only the first test of each learner is marked heavy: it launches (first in the schedule, the two learners on
# the two xdist workers at once); the others read the launches later, when they are done, instead of waiting on a lock.
@pytest.mark.heavy
@pytest.mark.parametrize("algo", ALGOS)
def test_ranks_hold_identical_parameters_after_training_on_their_own_envs(launches, algo):
    two = launches(algo)[2]
    assert two["world_size"] == 2
    assert two[algo]["updates"] >= 2
    assert two[algo]["equal_ranks"]
    before, after, equal = two[algo]["resumed"]
    assert after > before and equal  # resumed at its world size: it trained on, the ranks still agree


@pytest.mark.parametrize("algo", ALGOS)
def test_two_ranks_with_half_the_batch_each_give_the_single_rank_gradient(launches, algo):
    runs = launches(algo)
    one, two = runs[1][algo]["gradients"], runs[2][algo]["gradients"]
    assert len(one) == len(two) >= 1  # PPO: one optimiser step; MAD-Dreamer: world model, actor, critic
    for full, split in zip(one, two, strict=True):
        assert full.abs().max() > 0
        torch.testing.assert_close(split, full, rtol=1e-4, atol=1e-6 * float(full.abs().max()))


@pytest.mark.parametrize("algo", ALGOS)
def test_the_same_seed_and_world_size_train_the_same_parameters_bit_for_bit(launches, algo):
    runs = launches(algo)
    assert runs[1][algo]["repeatable"] and runs[2][algo]["repeatable"]


def test_each_rank_saves_its_replay_and_resume_refuses_another_world_size(launches):
    run = launches("mad-dreamer")[2]["root"] / "dreamer-train-ws2-0"
    assert (run / "replay.pt").is_file() and (run / "replay-rank1.pt").is_file()
    payload = torch.load(run / "checkpoint.pt", weights_only=True)
    assert payload["world_size"] == 2 and len(payload["ranks"]) == 1
    assert not torch.equal(payload["rng"]["torch"], payload["ranks"][0]["rng"]["torch"])  # per-rank streams
    ppo_run = launches("ppo")[2]["root"] / "ppo-train-ws2-0"
    cfg = load_config(PPOTrainConfig, ppo_run / "config.yaml")
    with pytest.raises(ConfigError, match=r"saved by a run of 2 rank\(s\).*nproc_per_node=2.*has 1"):
        PPOTrainer(cfg, ppo_run, resume=True)


def test_one_process_is_a_world_of_one(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    world = init_world("cpu")
    assert (world.rank, world.size, world.main, world.parallel) == (0, 1, True, False)
    env = NavigationConfig(n_envs=6, seed=3)
    assert world.local_env(env) == env
    assert world.agree(True) and not world.agree(False)
    assert world.gather("x") == ["x"]


def test_ranks_get_their_share_of_the_envs_and_their_own_seeds():
    env = NavigationConfig(n_envs=8, seed=3, device="cuda")
    shares = [World(rank, 4, local_rank=rank).local_env(env) for rank in range(4)]
    assert [s.n_envs for s in shares] == [2] * 4
    assert [s.seed for s in shares] == [3 + r * SEED_STRIDE for r in range(4)]
    assert [s.device for s in shares] == [f"cuda:{r}" for r in range(4)]
    with pytest.raises(ConfigError, match=r"env.n_envs=6 must be a multiple of the world size 4"):
        World(0, 4).local_env(NavigationConfig(n_envs=6))


SHORT_MODEL_RUN = ["env_steps=96", "prefill=64", "eval_envs=2", "eval_steps=20"]  # a few updates after the prefill
CLI_RUNS = {  # the other learners and mad train-wm, each a short 2-rank launch of the mad command (tiny presets)
    "shac": (["train", "--algo", "shac"], ["env_steps=128"]),
    "mad-ppo": (["train", "--algo", "mad-ppo"], ["env_steps=256", "mad.prefill=64"]),
    "mad-shac": (["train", "--algo", "mad-shac"], ["env_steps=128", "mad.prefill=64"]),
    "dreamer": (["train", "--algo", "dreamer"], [*SHORT_MODEL_RUN, "agent.starts=8"]),
    "wm": (["train-wm"], SHORT_MODEL_RUN),
}


@pytest.mark.heavy
@pytest.mark.parametrize("name", CLI_RUNS)
def test_every_learner_trains_on_two_ranks_from_the_command_line(tmp_path, name):
    run = tmp_path / name
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "mad.cli"]
    args, overrides = CLI_RUNS[name]
    argv = [*command, *args, "--preset", "tiny", "--run-dir", str(run), *overrides]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert done.stdout.count('"world_size": 2') == 1  # rank 0 alone reports
    payload = torch.load(run / "checkpoint.pt", weights_only=True)
    assert payload["world_size"] == 2 and len(payload["ranks"]) == 1 and payload["updates"] > 0
    assert (run / "replay-rank1.pt").is_file() == (name != "shac")  # every replay-keeping learner, per rank
