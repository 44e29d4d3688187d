"""Training the world model alone (``mad train-wm``): collect with a behaviour policy, train from replay.

Loop: every vector step of the env appends ``n_envs`` entries to the replay; once ``prefill`` env steps are
stored, model updates (one batch of ``batch_size x sequence_length`` entries each) are run so that the entries
trained per env step collected stay at ``replay_ratio``. Every ``eval_every`` env steps the model is scored on a
held-out set (:func:`mad.models.reconstruction.score_world_model`, collected once with another seed); every
``checkpoint_minutes`` and at the end the model, optimiser, counters, RNG streams, the envs' running episodes,
the behaviour policy's state and the replay are written atomically, so a killed run resumed from its last
checkpoint trains on as the uninterrupted run would.
Under ``torchrun`` each rank collects with its share of ``env.n_envs`` into its own replay and trains on its share
of ``batch_size`` (:mod:`mad.utils.distributed`); rank 0 evaluates, logs and writes the checkpoint.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import torch
from tqdm import tqdm

from mad.algos.action_response import action_response
from mad.algos.collect import Collector
from mad.algos.replay import Replay, ReplayConfig
from mad.algos.run import (
    RunClock,
    load_replay,
    prepare_run_dir,
    progress_postfix,
    rank_state,
    run_logger,
    save_replay,
    save_run_checkpoint,
)
from mad.algos.schedule import LearningRateDecay, set_learning_rates
from mad.config import ConfigError, check_choice, check_range, to_dict
from mad.envs.curriculum import CurriculumConfig
from mad.envs.navigation import PROPRIOCEPTION_DIM, NavigationConfig, NavigationEnv
from mad.envs.policies import POLICIES, Policy, make_policy
from mad.models.reconstruction import score_world_model
from mad.models.rssm import State
from mad.models.world_model import Spaces, WorldModel, WorldModelConfig
from mad.sim.fusion import REFERENCE_MAPS
from mad.utils.checkpoint import load_checkpoint, rng_state, set_rng_state
from mad.utils.distributed import broadcast_modules, init_world, optimizer_step


@dataclass
class WorldModelTrainConfig:
    env: NavigationConfig = field(default_factory=lambda: NavigationConfig(n_envs=16, grid_maps=True))
    model: WorldModelConfig = field(default_factory=WorldModelConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    behaviour: str = "wander"  # behaviour policy: a scripted policy of mad.envs.policies
    seed: int = 0
    env_steps: int = 200_000  # total env steps to collect (all envs together)
    prefill: int = 5_000  # env steps collected before the first update
    batch_size: int = 16
    sequence_length: int = 64
    replay_ratio: float = 4.0  # replayed entries trained per env step collected
    eval_every: int = 20_000  # env steps between held-out evaluations
    eval_envs: int = 8
    eval_steps: int = 150  # steps per held-out env
    context: int = 4  # evaluation: posterior steps before the open-loop prior rollout
    horizon: int = 16  # evaluation: prior rollout length
    checkpoint_minutes: float = 10.0
    time_limit_minutes: float = 0.0  # stop (evaluate, checkpoint) once the whole run trained this long
    log_every: int = 50  # updates between metric records
    save_replay: bool = True  # write the replay beside checkpoints (resume without losing data)
    tensorboard: bool = True
    init_from: str = ""  # a checkpoint whose world-model weights start this run (counters, optimiser start fresh)
    lr_decay: LearningRateDecay = field(default_factory=LearningRateDecay)  # every optimiser's rate by env step

    BEHAVIOURS: ClassVar[tuple[str, ...]] = POLICIES

    @property
    def validates(self) -> bool:
        """Whether the run flies validation flights (agents' configs say)."""
        return False

    def __post_init__(self) -> None:
        check_choice("behaviour", self.behaviour, self.BEHAVIOURS)
        check_range("seed", self.seed, 0, 2**62)
        check_range("env_steps", self.env_steps, 1, 1e12)
        check_range("prefill", self.prefill, 0, 1e12)
        check_range("batch_size", self.batch_size, 1, 1 << 16)
        check_range("sequence_length", self.sequence_length, 2, 1 << 16)
        check_range("replay_ratio", self.replay_ratio, 1e-6, 1e6)
        check_range("eval_every", self.eval_every, 1, 1e12)
        check_range("eval_envs", self.eval_envs, 1, 1 << 16)
        check_range("context", self.context, 1, 1024)
        check_range("horizon", self.horizon, 1, 1024)
        check_range("eval_steps", self.eval_steps, self.context + self.horizon, 1e7)
        check_range("checkpoint_minutes", self.checkpoint_minutes, 0.0, 1e6)
        check_range("time_limit_minutes", self.time_limit_minutes, 0.0, 1e6)
        check_range("log_every", self.log_every, 1, 1e9)
        self.env.curriculum.check_gate(self.validates)
        if self.model.target == "grids" and not self.env.grid_maps:
            raise ConfigError("model.target=grids needs env.grid_maps=true (the maps are the reconstruction target)")
        if self.replay.capacity // self.env.n_envs < self.sequence_length:
            raise ConfigError(
                f"replay.capacity={self.replay.capacity} holds {self.replay.capacity // self.env.n_envs} entries per "
                f"env for env.n_envs={self.env.n_envs}; sequence_length={self.sequence_length} needs at least that"
            )


def env_spaces(cfg: NavigationConfig) -> Spaces:
    """The observation and action sizes a world model for envs of ``cfg`` is built for."""
    camera = cfg.camera
    return Spaces(
        height=camera.height,
        width=camera.width,
        max_range=float(camera.max_range),
        sensory=PROPRIOCEPTION_DIM,
        actions=3,
        grid_shape=cfg.grid.shape,
        hfov_deg=float(camera.hfov_deg),
        vfov_deg=float(camera.vfov_deg),
        mount_offset=camera.mount_offset,
        mount_pitch_deg=float(camera.mount_pitch_deg),
        grid_low=(cfg.grid.x_range[0], cfg.grid.y_range[0], cfg.grid.z_range[0]),
        voxel_size=float(cfg.grid.voxel_size),
    )


def build_replay(capacity: int, env: NavigationEnv, spaces: Spaces, expert_actions: bool = False) -> Replay:
    """A replay for ``env``'s entries (with its reference maps, when it makes them, and a teacher's actions if
    ``expert_actions``)."""
    image = (spaces.height, spaces.width)
    extra = REFERENCE_MAPS if env.cfg.reference_maps else ()
    return Replay(
        capacity, env.n_envs, image, spaces.sensory, spaces.actions, spaces.n_voxels, env.device, extra, expert_actions
    )


def evaluation_set(cfg: WorldModelTrainConfig) -> dict[str, torch.Tensor]:
    """Held-out sequences [eval_envs, L] (see :func:`~mad.models.reconstruction.score_world_model`):
    ``eval_envs`` envs (seed ``seed + 1000``) flown by the behaviour policy (``wander`` when the behaviour is a
    learning agent, so that scores stay comparable as it changes) for ``eval_steps`` steps from their reset."""
    env_cfg = dataclasses.replace(cfg.env, n_envs=cfg.eval_envs, seed=cfg.seed + 1000, curriculum=CurriculumConfig())
    env = NavigationEnv(env_cfg)
    spaces = env_spaces(env.cfg)
    replay = build_replay(cfg.eval_envs * (2 * cfg.eval_steps + 2), env, spaces)
    behaviour = cfg.behaviour if cfg.behaviour in POLICIES else "wander"
    collector = Collector(env, replay, make_policy(behaviour, env, seed=cfg.seed + 1001))
    for _ in range(cfg.eval_steps):
        collector.step()
    return replay.sequences()


def held_out_set(
    cfg: WorldModelTrainConfig, envs: int, steps: int, scene: str | None = None, references: bool = True
) -> dict[str, torch.Tensor]:
    """Sequences for scoring a trained model after the fact: like :func:`evaluation_set` but from episodes the run
    never saw during training (seed ``seed + 2000``), ``envs`` x ``steps``, optionally in another scene kind, with
    the classical reference maps of :mod:`mad.sim.fusion` (``references``, grid-map runs only)."""
    env = (
        cfg.env if scene is None else dataclasses.replace(cfg.env, scene=dataclasses.replace(cfg.env.scene, kind=scene))
    )
    env = dataclasses.replace(env, reference_maps=references and env.grid_maps)
    return evaluation_set(dataclasses.replace(cfg, env=env, eval_envs=envs, eval_steps=steps, seed=cfg.seed + 1000))


def world_model_checkpoint(path: str, spaces: Spaces, device: torch.device, field: str) -> dict:
    """The payload of the checkpoint ``path`` (a ``mad train-wm`` run or an agent's), which must hold a world model
    built for ``spaces``; errors name the config ``field`` that gave the path."""
    if not Path(path).is_file():
        raise ConfigError(f"{field}={path!r}: no such checkpoint file")
    payload = load_checkpoint(path, device)
    if "model" not in payload or "spaces" not in payload:
        raise ConfigError(f"{field}={path!r} holds a {payload.get('kind')!r} checkpoint without a world model")
    saved = Spaces(**payload["spaces"])
    if saved != spaces:
        raise ConfigError(f"{field}={path!r}: its world model was built for {saved}, this run's env has {spaces}")
    return payload


def initialise_world_model(
    model: WorldModel, path: str, spaces: Spaces, device: torch.device, field: str = "init_from"
) -> None:
    """Load the world-model weights of the checkpoint ``path`` into ``model``: the same spaces and architecture
    (loss weights and learning rates may differ; a detached picture-only depth decoder that ``model`` does without
    is left behind); a clear error naming the config ``field`` otherwise."""
    payload = world_model_checkpoint(path, spaces, device, field)
    mine = model.state_dict()
    theirs = payload["model"]
    if model.depth_head is None and payload["config"]["model"].get("depth_decoder") == "detached":
        theirs = {k: v for k, v in theirs.items() if not k.startswith("depth_head.")}
    different = sorted(
        set(mine) ^ set(theirs) | {k for k in set(mine) & set(theirs) if mine[k].shape != theirs[k].shape}
    )
    if different:
        saved_cfg = payload["config"]["model"]
        fields = [
            f"{k}={saved_cfg[k]!r} (here {getattr(model.cfg, k)!r})"
            for k in saved_cfg
            if saved_cfg[k] != getattr(model.cfg, k, None)
        ]
        raise ConfigError(
            f"{field}={path!r}: the architectures differ ({len(different)} tensors, e.g. {different[0]}); its "
            f"model config: {', '.join(fields) or 'equal'}"
        )
    model.load_state_dict(theirs)


def updates_due(replay_ratio: float, collected: int, prefill: int, batch_entries: int, done: int) -> int:
    """World-model updates owed so that the replayed entries per env step collected after the prefill stay at
    ``replay_ratio`` (``batch_entries`` = batch size x sequence length per update; ``done`` already run)."""
    return math.floor(replay_ratio * max(0, collected - prefill) / batch_entries) - done


def world_model_step(
    model: WorldModel, optimizer: torch.optim.Optimizer, batch: dict[str, torch.Tensor], where: str, run_dir: Path
) -> tuple[dict[str, torch.Tensor], State]:
    """One gradient step of the world-model loss on ``batch``: its metrics and the batch's posteriors [B, T]
    (detached; where imagination may start). A non-finite loss stops with a clear message (before the step, so
    the model and the last checkpoint in ``run_dir`` stay as they were)."""
    loss, metrics, posterior = model.loss(batch)
    if not torch.isfinite(loss):
        terms = ", ".join(f"{k}={float(v):.4g}" for k, v in metrics.items())
        raise FloatingPointError(
            f"non-finite world-model loss at {where} ({terms}); stopped, the last checkpoint in {str(run_dir)!r} "
            "is intact"
        )
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    metrics["grad_norm"] = optimizer_step(optimizer, model.parameters(), model.cfg.grad_clip)
    return metrics, posterior.detach()


class WorldModelTrainer:
    kind = "world_model"  # checkpoint kind

    def __init__(self, cfg: WorldModelTrainConfig, run_dir: str | Path, resume: bool = False):
        self.cfg, self.run_dir = cfg, Path(run_dir)
        self.world = world = init_world(cfg.env.device)
        checkpoint_path = prepare_run_dir(run_dir, cfg, resume, world)
        self.batch_size = world.share("batch_size", cfg.batch_size)  # this rank's rows of each update
        torch.manual_seed(cfg.seed)  # the same networks on every rank
        self.env = NavigationEnv(world.local_env(cfg.env))
        self.spaces = env_spaces(self.env.cfg)
        self.model = WorldModel(cfg.model, self.spaces).to(self.env.device)
        if cfg.init_from and not resume:
            initialise_world_model(self.model, cfg.init_from, self.spaces, self.env.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.model.lr, eps=cfg.model.eps)
        self.build_agent()
        broadcast_modules(*self.modules().values())
        world.diverge_rng(cfg.seed)  # (the ranks sample their own noise)
        teacher = self.teacher()
        self.replay = build_replay(cfg.replay.capacity // world.size, self.env, self.spaces, teacher is not None)
        self.generator = torch.Generator().manual_seed(world.seed(cfg.seed + 7))
        self.env_steps = 0  # all ranks'
        self.updates = 0
        self.last_eval_at = 0  # env steps at the last held-out evaluation
        self.pending: list[dict[str, torch.Tensor]] = []  # the metrics of the updates not yet logged
        self.train_seconds = 0.0  # wall time spent in train() over this run and the runs it resumed
        payload = load_checkpoint(checkpoint_path, self.env.device, resumable=True) if resume else None
        policy_seed = cfg.seed + 1
        if payload is not None:  # (the behaviour policy depends on how far the run got)
            self.env_steps, self.updates = int(payload["env_steps"]), int(payload["updates"])
            if "env_state" not in payload:  # saved without the acting state: fresh episodes, so fresh policy noise too
                policy_seed += self.updates
        self.collector = Collector(self.env, self.replay, self.behaviour_policy(world.seed(policy_seed)), teacher)
        self.eval_batch = evaluation_set(cfg) if world.main else None
        if payload is not None:  # (last: the RNG streams continue from the checkpoint)
            self._load(payload, checkpoint_path)
        self.logger = run_logger(self.run_dir, cfg.tensorboard, world, self.env_steps if resume else None)

    def parameter_counts(self) -> dict[str, int]:
        return self.model.parameter_counts()

    def build_agent(self) -> None:
        """Hook for trainers that learn a policy beside the model (runs before a checkpoint is resumed)."""

    def modules(self) -> dict[str, torch.nn.Module]:
        """The trained modules by checkpoint entry (their parameters start equal on every rank)."""
        return {"model": self.model}

    def optimizers(self) -> list[tuple[torch.optim.Optimizer, float]]:
        """Every optimiser of the run with its configured learning rate (what ``lr_decay`` scales)."""
        return [(self.optimizer, self.cfg.model.lr)]

    def behaviour_policy(self, seed: int) -> Policy:
        """The policy that collects the training data (a scripted one here; agents override this)."""
        return make_policy(self.cfg.behaviour, self.env, seed=seed)

    def teacher(self) -> Policy | None:
        """A policy asked for its action in every collected state, stored as labels (agents that imitate)."""
        return None

    # ------------------------------------------------------------------------------------------ checkpoints
    def local_state(self) -> dict:
        """What differs between the ranks of a distributed run: the RNG streams, the env (its episodes and
        curriculum) and the collector (the behaviour policy's state): a resumed run collects as the uninterrupted
        one would."""
        return {
            "rng": rng_state(),
            "generator": self.generator.get_state(),
            "env_state": self.env.state_dict(),
            "collector_state": self.collector.state_dict(),
            "replay_cursor": self.replay.cursor(),  # (the replay is written first: see load_replay)
        }

    def load_local_state(self, state: dict) -> None:
        if "env_state" in state:
            self.env.load_state_dict(state["env_state"])
            self.collector.load_state_dict(state["collector_state"])
        elif "curriculum" in state:  # (older runs resume with fresh episodes at their difficulty)
            self.env.load_curriculum(state["curriculum"])
        self.generator.set_state(state["generator"])
        set_rng_state(state["rng"])

    def payload(self) -> dict:
        return {
            "kind": self.kind,
            "config": to_dict(self.cfg),
            "spaces": vars(self.spaces),
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "env_steps": self.env_steps,
            "updates": self.updates,
            "last_eval_at": self.last_eval_at,
            "pending_metrics": self.pending,
            "train_seconds": self.train_seconds,
            "world_size": self.world.size,
            **self.local_state(),
        }

    def save(self) -> Path | None:
        """Every rank writes its replay, rank 0 the checkpoint (with every rank's :meth:`local_state`)."""
        if self.cfg.save_replay:
            save_replay(self.run_dir, self.world, self.replay)
        return save_run_checkpoint(self.run_dir, self.world, self.payload, self.local_state())

    def _load(self, payload: dict, path: Path) -> None:
        """Restore the run from its checkpoint ``payload`` (read once from ``path``, named in errors)."""
        self.model.load_state_dict(payload["model"])
        self.optimizer.load_state_dict(payload["optimizer"])
        self.env_steps, self.updates = int(payload["env_steps"]), int(payload["updates"])
        self.train_seconds = float(payload["train_seconds"])
        self.last_eval_at = int(payload.get("last_eval_at", self.env_steps))
        self.pending = list(payload.get("pending_metrics", []))
        state = rank_state(payload, self.world, path)
        load_replay(self.run_dir, self.world, self.replay, self.env.device, state.get("replay_cursor"))
        self.load_local_state(state)

    # --------------------------------------------------------------------------------------------- training
    def update(self) -> dict[str, torch.Tensor]:
        return self.model_update()[0]

    def model_update(self) -> tuple[dict[str, torch.Tensor], State, dict[str, torch.Tensor]]:
        """One world-model step on a fresh replay batch: (metrics, the batch's posteriors [B, T], the batch)."""
        cfg = self.cfg
        batch = self.replay.sample(self.batch_size, cfg.sequence_length, self.generator, cfg.replay.terminal_fraction)
        metrics, posterior = world_model_step(self.model, self.optimizer, batch, f"update {self.updates}", self.run_dir)
        self.updates += 1
        return metrics, posterior, batch

    def updates_due(self) -> int:
        cfg = self.cfg
        entries = cfg.batch_size * cfg.sequence_length
        return updates_due(cfg.replay_ratio, self.env_steps, cfg.prefill, entries, self.updates)

    def evaluate(self) -> dict[str, float]:
        scores = score_world_model(self.model, self.eval_batch, self.cfg.context, self.cfg.horizon)
        flat = {f"eval/posterior/{k}": v for k, v in scores["posterior"].items()}
        for row in scores["prior"]:
            if row["k"] in (1, 4, 8, 16):
                flat.update({f"eval/prior_k{row['k']}/{k}": v for k, v in row.items() if k != "k"})
        for row in scores["termination"]["prior"]:  # how far ahead imagination sees the held-out crashes
            if row["k"] in (1, 8, 16):
                flat.update({f"eval/termination_k{row['k']}/{k}": v for k, v in row.items() if k != "k"})
        if self.model.sensory_head is not None:
            response = action_response(self.model, dataclasses.replace(self.cfg.env, seed=self.cfg.seed + 3000))
            flat.update({f"eval/action_response/gain_{axis}": row["gain"] for axis, row in response.items()})
        return flat

    def validate(self, final: bool) -> dict[str, float]:
        """Hook for agents: validation flights when due, or at the end of ``train()`` (``final``); the metrics
        to log, or {} (:mod:`mad.algos.validation`)."""
        return {}

    def train(self, progress: bool | None = None) -> dict[str, float]:
        """Run until ``env_steps`` (or the time limit); returns the last evaluation."""
        cfg = self.cfg
        main = self.world.main
        bar = tqdm(total=cfg.env_steps, initial=self.env_steps, unit="step", disable=progress is False or not main)
        clock = RunClock(
            cfg.time_limit_minutes, cfg.checkpoint_minutes, self.env_steps, self.updates, self.train_seconds
        )
        evaluation: dict[str, float] = {}
        try:
            with clock.stop_on_signal():
                while self.env_steps < cfg.env_steps and self.world.agree(clock.running()):
                    self.collector.step()
                    self.env_steps += cfg.env.n_envs  # (all ranks)
                    bar.update(cfg.env.n_envs)
                    updates_due = self.updates_due()
                    lr_factor = cfg.lr_decay.factor(self.env_steps)
                    if updates_due > 0:
                        set_learning_rates(self.optimizers(), lr_factor)
                    for _ in range(updates_due):
                        self.pending.append(self.update())
                        if self.updates % cfg.log_every == 0:
                            pending = self.pending
                            keys = dict.fromkeys(k for m in pending for k in m)  # (pretraining logs fewer)
                            record = {k: torch.stack([m[k] for m in pending if k in m]).mean() for k in keys}
                            record.update(self.collector.pop_stats())
                            record.update(clock.throughput(self.env_steps, self.updates))
                            record["lr_factor"] = lr_factor
                            logged = self.logger.log(self.env_steps, record)
                            bar.set_postfix(progress_postfix(logged, self.updates))
                            self.pending = []
                    if self.env_steps - self.last_eval_at >= cfg.eval_every and self.updates:
                        self.last_eval_at = self.env_steps
                        if main:
                            evaluation = self.logger.log(self.env_steps, self.evaluate())
                            bar.write(_summary(self.env_steps, evaluation))
                    validation = self.validate(final=False) if main else {}
                    if validation:
                        self.logger.log(self.env_steps, validation)
                    if self.world.agree(clock.checkpoint_due()):
                        self.train_seconds = clock.train_seconds()
                        self.save()
                stopped = self.world.agree(clock.stop_requested)
                if not stopped and main:  # (a requested stop only checkpoints)
                    evaluation = self.logger.log(self.env_steps, self.evaluate())
                    validation = self.validate(final=True)
                    if validation:
                        self.logger.log(self.env_steps, validation)
                self.train_seconds = clock.train_seconds()
                self.save()
                if stopped and main:
                    bar.write(f"stopped on request at {self.env_steps} env steps; resume with --resume", sys.stderr)
        finally:
            bar.close()
            self.logger.close()
        return evaluation


def _summary(step: int, evaluation: dict[str, float]) -> str:
    keys = ("occupancy_f1", "visibility_iou", "velocity_error")
    parts = [f"{k}={evaluation[f'eval/posterior/{k}']:.3f}" for k in keys if f"eval/posterior/{k}" in evaluation]
    return f"[eval @ {step} env steps] posterior " + " ".join(parts)
