"""The loop shared by the replay-free learners (PPO, SHAC): iterate, log, checkpoint, stop on time or steps.

A subclass builds its networks and optimisers, names them in :meth:`OnPolicyTrainer.modules` /
:meth:`OnPolicyTrainer.optimizers` (so checkpoints and resume cover them) and implements
:meth:`OnPolicyTrainer.iteration` (collect some env steps, update, return metrics). Checkpoints are written
atomically every ``checkpoint_minutes`` and at the end, with the envs' running episodes; ``--resume`` goes on as
the uninterrupted run would. Under ``torchrun`` each rank steps its share of ``env.n_envs``
(:mod:`mad.utils.distributed`); rank 0 logs and saves.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn
from tqdm import tqdm

from mad.algos.run import (
    EpisodeStats,
    RunClock,
    prepare_run_dir,
    progress_postfix,
    rank_state,
    run_logger,
    save_run_checkpoint,
)
from mad.config import check_range, to_dict
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.utils.checkpoint import load_checkpoint, rng_state, set_rng_state
from mad.utils.distributed import broadcast_modules, init_world


@dataclass
class OnPolicyTrainConfig:
    env: NavigationConfig = field(default_factory=lambda: NavigationConfig(n_envs=64))
    seed: int = 0
    env_steps: int = 1_000_000
    checkpoint_minutes: float = 10.0
    time_limit_minutes: float = 0.0  # stop (checkpoint) once the run, resumed calls included, trained this long
    log_every: int = 1  # iterations between metric records
    tensorboard: bool = True

    def __post_init__(self) -> None:
        check_range("seed", self.seed, 0, 2**62)
        check_range("env_steps", self.env_steps, 1, 1e12)
        check_range("checkpoint_minutes", self.checkpoint_minutes, 0.0, 1e6)
        check_range("time_limit_minutes", self.time_limit_minutes, 0.0, 1e6)
        check_range("log_every", self.log_every, 1, 1e9)
        self.env.curriculum.check_gate(validates=False)


def check_finite(metrics: dict[str, Tensor], updates: int, run_dir: Path) -> None:
    """Stop with a clear message at the first non-finite metric (the last checkpoint stays as it was)."""
    for name, value in metrics.items():
        if not torch.isfinite(value).all():
            raise FloatingPointError(
                f"non-finite {name} at update {updates}; stopped, the last checkpoint in {str(run_dir)!r} is intact"
            )


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


class OnPolicyTrainer:
    kind = "on_policy"  # checkpoint kind

    def __init__(self, cfg: OnPolicyTrainConfig, run_dir: str | Path, resume: bool = False):
        self.cfg, self.run_dir = cfg, Path(run_dir)
        self.world = init_world(cfg.env.device)
        checkpoint_path = prepare_run_dir(run_dir, cfg, resume, self.world)
        torch.manual_seed(cfg.seed)  # the same networks on every rank
        self.env = NavigationEnv(self.world.local_env(cfg.env))
        self.build()
        broadcast_modules(*self.modules().values())
        self.world.diverge_rng(cfg.seed)  # (the ranks sample their own noise)
        self.env_steps, self.updates, self.train_seconds = 0, 0, 0.0
        self.obs = self.env.reset()
        self.after_reset(self.obs)
        self.stats = EpisodeStats()
        if resume:  # (after the reset: a checkpoint with the env's state puts back its running episodes)
            self._load(load_checkpoint(checkpoint_path, self.env.device, resumable=True), checkpoint_path)
        self.logger = run_logger(self.run_dir, cfg.tensorboard, self.world, self.env_steps if resume else None)

    # ------------------------------------------------------------------------------------ subclass hooks
    def build(self) -> None:
        """Create the networks and optimisers (runs before a checkpoint is resumed)."""
        raise NotImplementedError

    def modules(self) -> dict[str, nn.Module]:
        raise NotImplementedError

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        raise NotImplementedError

    def iteration(self) -> dict[str, Tensor]:
        """Collect env steps (counting all ranks' together in ``env_steps``), update once, return the metrics."""
        raise NotImplementedError

    def parameter_counts(self) -> dict[str, int]:
        return {name: parameter_count(module) for name, module in self.modules().items() if parameter_count(module)}

    # Perception hooks (MAD-PPO / MAD-SHAC add the world model's features here; the defaults pass obs through).
    def after_reset(self, obs: dict[str, Tensor]) -> None:
        """Called with the first observation after ``env.reset``."""

    def observe(self, obs: dict[str, Tensor]) -> dict[str, Tensor]:
        """What the actor reads: the observation, plus whatever the perception adds."""
        return obs

    def after_step(
        self, action: Tensor, obs: dict[str, Tensor], reward: Tensor, terminated: Tensor, info: dict
    ) -> None:
        """Called after every ``env.step(action)`` (m/s^2) with what it returned."""

    def acting_state(self) -> dict:
        """What the perception carries from step to step (saved with the env's state for an exact resume)."""
        return {}

    def load_acting_state(self, state: dict) -> None:
        """Restore :meth:`acting_state`."""

    # ------------------------------------------------------------------------------------------ checkpoints
    def local_state(self) -> dict:
        """What differs between the ranks of a distributed run: the RNG stream, the env (its running episodes and
        curriculum), the episode statistics and the perception's acting state: a resumed run goes on as the
        uninterrupted one would."""
        return {
            "rng": rng_state(),
            "env_state": self.env.state_dict(),
            "episode_stats": self.stats.state_dict(),
            "acting_state": self.acting_state(),
        }

    def load_local_state(self, state: dict) -> None:
        if "env_state" in state:
            self.env.load_state_dict(state["env_state"])
            self.obs = self.env.obs
            self.stats.load_state_dict(state["episode_stats"])
            self.load_acting_state(state["acting_state"])
        elif "curriculum" in state:  # (older runs resume with fresh episodes at their difficulty)
            self.env.load_curriculum(state["curriculum"])
        set_rng_state(state["rng"])

    def payload(self) -> dict:
        return {
            "kind": self.kind,
            "config": to_dict(self.cfg),
            **{name: module.state_dict() for name, module in self.modules().items()},
            "optimizers": {name: optimizer.state_dict() for name, optimizer in self.optimizers().items()},
            "env_steps": self.env_steps,
            "updates": self.updates,
            "train_seconds": self.train_seconds,
            "world_size": self.world.size,
            **self.local_state(),
        }

    def save(self) -> Path | None:
        """Write the checkpoint (rank 0, with every rank's :meth:`local_state`); every rank calls this."""
        return save_run_checkpoint(self.run_dir, self.world, self.payload, self.local_state())

    def _load(self, payload: dict, path: Path) -> None:
        """Restore the run from its checkpoint ``payload`` (read once from ``path``, named in errors)."""
        for name, module in self.modules().items():
            module.load_state_dict(payload[name])
        for name, optimizer in self.optimizers().items():
            optimizer.load_state_dict(payload["optimizers"][name])
        self.env_steps, self.updates = int(payload["env_steps"]), int(payload["updates"])
        self.train_seconds = float(payload["train_seconds"])
        self.load_local_state(rank_state(payload, self.world, path))

    # --------------------------------------------------------------------------------------------- training
    def train(self, progress: bool | None = None) -> dict[str, float]:
        """Run until ``env_steps`` (or the time limit); returns the last logged record."""
        cfg = self.cfg
        bar = tqdm(
            total=cfg.env_steps, initial=self.env_steps, unit="step", disable=progress is False or not self.world.main
        )
        clock = RunClock(
            cfg.time_limit_minutes, cfg.checkpoint_minutes, self.env_steps, self.updates, self.train_seconds
        )
        logged: dict[str, float] = {}
        try:
            with clock.stop_on_signal():
                while self.env_steps < cfg.env_steps and self.world.agree(clock.running()):
                    before = self.env_steps
                    metrics = self.iteration()
                    self.updates += 1
                    check_finite(metrics, self.updates, self.run_dir)
                    bar.update(self.env_steps - before)
                    if self.updates % cfg.log_every == 0:
                        metrics.update(self.stats.pop())
                        metrics.update(clock.throughput(self.env_steps, self.updates))
                        logged = self.logger.log(self.env_steps, metrics)
                        bar.set_postfix(progress_postfix(logged, self.updates))
                    if self.world.agree(clock.checkpoint_due()):
                        self.train_seconds = clock.train_seconds()
                        self.save()
                self.train_seconds = clock.train_seconds()
                self.save()
                if clock.stop_requested and self.world.main:
                    bar.write(f"stopped on request at {self.env_steps} env steps; resume with --resume", sys.stderr)
        finally:
            bar.close()
            self.logger.close()
        return logged
