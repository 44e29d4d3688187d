"""Run by ``torchrun --nproc_per_node=W`` from tests/algos/test_distributed.py as ``distributed_worker.py OUT ALGO``:
the updates of ALGO (``ppo`` or ``mad-dreamer``) on W ranks. Rank 0 writes ``OUT/ws<W>.pt`` with

- ``<algo>/gradients``: the averaged, clipped gradients of each optimiser's first step on a fixed batch that every
  rank builds alike and splits by rows (rank r takes its 1/W share), so a 1-rank and a 2-rank launch can be
  compared on the same batch;
- ``<algo>/equal_ranks``: whether all ranks hold bit-identical parameters after a short ``train()`` in which each
  rank collects from its own envs;
- ``<algo>/repeatable``: whether a second run of the same seed and world size trains the same parameters, bit for
  bit;
- ``<algo>/resumed``: the updates before and after resuming the first run (same world size) for more env steps,
  and whether the ranks still hold identical parameters then.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import torch

from mad.algos.dreamer_trainer import DreamerTrainConfig, DreamerTrainer
from mad.algos.ppo_trainer import PPOTrainConfig, PPOTrainer
from mad.algos.world_model_trainer import evaluation_set, world_model_step
from mad.config import load_config
from mad.envs.navigation import NavigationEnv
from mad.utils.distributed import World, init_world, shutdown

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the shared test helpers
from latents import deterministic_latents

PPO = ["agent.epochs=1", "agent.minibatches=1", "env_steps=256", "checkpoint_minutes=0"]
DREAMER = ["env_steps=96", "prefill=80", "replay_ratio=32", "agent.starts=8", "eval_envs=2", "eval_steps=20"]


def flat_parameters(*modules: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for m in modules for p in m.parameters()])


def capture_steps(optimizer: torch.optim.Optimizer, into: list[torch.Tensor]) -> None:
    """Record the gradients each ``optimizer.step()`` applies (after averaging and clipping)."""

    def hook(opt, args, kwargs):
        grads = [p.grad.reshape(-1) for group in opt.param_groups for p in group["params"] if p.grad is not None]
        into.append(torch.cat(grads).clone())

    optimizer.register_step_pre_hook(hook)


def rows(batch: dict[str, torch.Tensor], world: World, dim: int) -> dict[str, torch.Tensor]:
    """This rank's share of every tensor of ``batch`` along ``dim``."""
    share = next(iter(batch.values())).shape[dim] // world.size
    return {k: v.narrow(dim, world.rank * share, share) for k, v in batch.items()}


def same_on_all_ranks(world: World, params: torch.Tensor) -> bool:
    gathered = world.gather(params)
    return all(torch.equal(gathered[0], other) for other in gathered) if world.main else True


def training_checks(trainer_class, cfg, prefix: Path, world: World) -> dict:
    """Train two runs of ``cfg`` (each rank on its own envs), then resume the first for as many env steps again."""
    params, updates = [], []
    for repeat in range(2):
        trainer = trainer_class(cfg, f"{prefix}-train-ws{world.size}-{repeat}")
        trainer.train(progress=False)
        params.append(flat_parameters(*trainer.modules().values()))
        updates.append(trainer.updates)
    longer = dataclasses.replace(cfg, env_steps=2 * cfg.env_steps)
    resumed = trainer_class(longer, f"{prefix}-train-ws{world.size}-0", resume=True)
    resumed.train(progress=False)
    return {
        "equal_ranks": same_on_all_ranks(world, params[0]),
        "repeatable": torch.equal(params[0], params[1]),
        "updates": updates[0],
        "resumed": (
            updates[0],
            resumed.updates,
            same_on_all_ranks(world, flat_parameters(*resumed.modules().values())),
        ),
    }


def ppo_checks(out: Path, world: World) -> dict:
    cfg = load_config(PPOTrainConfig, "ppo/tiny", PPO)
    trainer = PPOTrainer(cfg, out / f"ppo-fixed-ws{world.size}")
    gradients: list[torch.Tensor] = []
    capture_steps(trainer.optimizer, gradients)
    # The fixed batch: a rollout of the full n_envs (seed 321) that every rank collects alike.
    env = NavigationEnv(dataclasses.replace(cfg.env, seed=321))
    trainer.env, trainer.obs = env, env.reset()
    torch.manual_seed(99)  # (the actor's sampling noise too)
    rollout = trainer.collect()
    trainer.update(rows(rollout, world, dim=1))
    return {"gradients": gradients, **training_checks(PPOTrainer, cfg, out / "ppo", world)}


def dreamer_checks(out: Path, world: World) -> dict:
    cfg = load_config(DreamerTrainConfig, "mad-dreamer/tiny", DREAMER)
    trainer = DreamerTrainer(cfg, out / f"dreamer-fixed-ws{world.size}")
    model_grads: list[torch.Tensor] = []
    actor_grads: list[torch.Tensor] = []
    critic_grads: list[torch.Tensor] = []
    capture_steps(trainer.optimizer, model_grads)
    capture_steps(trainer.agent.actor_optimizer, actor_grads)
    capture_steps(trainer.agent.critic_optimizer, critic_grads)
    # The fixed batches: 4 held-out sequences (identical on every rank) for the world model; for the actor-critic,
    # trajectories through random features (seeded alike on every rank).
    batch = evaluation_set(dataclasses.replace(cfg, eval_envs=4, eval_steps=24))
    with deterministic_latents():
        world_model_step(trainer.model, trainer.optimizer, rows(batch, world, dim=0), "test", trainer.run_dir)
    generator = torch.Generator().manual_seed(5)
    starts, horizon, features = 8, cfg.agent.horizon, trainer.model.rssm.feature_size
    trajectories = {
        "feature": torch.randn(starts, horizon + 1, features, generator=generator),
        "actions": torch.rand(starts, horizon, 3, generator=generator) * 2 - 1,
        "reward": torch.randn(starts, horizon, generator=generator),
        "continuation": (torch.rand(starts, horizon, generator=generator) > 0.1).float(),
    }
    trainer.agent.learn(**rows(trajectories, world, dim=0))
    gradients = model_grads + actor_grads + critic_grads
    return {"gradients": gradients, **training_checks(DreamerTrainer, cfg, out / "dreamer", world)}


CHECKS = {"ppo": ppo_checks, "mad-dreamer": dreamer_checks}


def main(out: Path, algo: str) -> None:
    torch.set_num_threads(1)
    world = init_world("cpu")
    results = {"world_size": world.size, algo: CHECKS[algo](out, world)}
    if world.main:
        torch.save(results, out / f"ws{world.size}.pt")
    shutdown()


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2])
