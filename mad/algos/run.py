"""Run-directory plumbing shared by every trainer: the folder checks, the saved config, the file names, the
wall-clock bookkeeping of a training loop, episode and reward-term statistics and the progress-bar summary."""

from __future__ import annotations

import math
import signal
import threading
import time
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import Tensor

from mad.config import ConfigError, save_config
from mad.utils.checkpoint import load_checkpoint, save_checkpoint
from mad.utils.distributed import SINGLE, World
from mad.utils.metrics import MetricLogger

CHECKPOINT = "checkpoint.pt"
REPLAY = "replay.pt"
CONFIG = "config.yaml"
EPISODE_KEYS = (
    "return",
    "success",
    "collision",
    "time_out",
    "out_of_arena",
    "mean_speed",
    "peak_speed",
    "length",
    "final_distance",
    "difficulty",  # of the training curriculum (1: the configured task)
)


def prepare_run_dir(run_dir: str | Path, cfg, resume: bool, world: World = SINGLE) -> Path:
    """Create ``run_dir`` and write the resolved config beside the run (rank 0); returns the checkpoint path. A
    new run refuses a folder that holds one; ``resume`` needs its checkpoint."""
    run_dir = Path(run_dir)
    checkpoint = run_dir / CHECKPOINT
    if resume and not checkpoint.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {str(checkpoint)!r}")
    if not resume and checkpoint.is_file():
        raise ValueError(f"{str(run_dir)!r} already holds a run; pass --resume or choose another --run-dir")
    world.barrier()  # (every rank checked the folder before rank 0 writes into it)
    if world.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, run_dir / CONFIG)
    world.barrier()
    return checkpoint


def run_logger(run_dir: Path, tensorboard: bool, world: World, resumed_at: int | None) -> MetricLogger:
    """The run's metrics logger (rank 0 writes). A run resumed from a checkpoint at ``resumed_at`` env steps
    drops the records a killed call logged after it; a new run (None) starts new metrics files."""
    keep_through = -1 if resumed_at is None else resumed_at
    return MetricLogger(run_dir, tensorboard=tensorboard, enabled=world.main, keep_through=keep_through)


def replay_path(run_dir: Path, world: World) -> Path:
    """Where this rank's replay is saved: ``replay.pt`` (rank 0), ``replay-rank<r>.pt`` (the others)."""
    return run_dir / (REPLAY if world.main else f"replay-rank{world.rank}.pt")


def save_run_checkpoint(run_dir: Path, world: World, payload: Callable[[], dict], local_state: dict) -> Path | None:
    """Write a run's checkpoint on rank 0 with every rank's ``local_state`` gathered into ``ranks`` (rank 0's is
    in ``payload()`` already); every rank calls this. Returns the checkpoint path (None on the other ranks)."""
    ranks = world.gather(local_state)
    if not world.main:
        return None
    return save_checkpoint(run_dir / CHECKPOINT, {**payload(), "ranks": ranks[1:]})


def save_replay(run_dir: Path, world: World, replay) -> None:
    """Write this rank's replay beside the checkpoint (:func:`replay_path`)."""
    save_checkpoint(replay_path(run_dir, world), {"kind": "replay", "replay": replay.state_dict()})


def load_replay(run_dir: Path, world: World, replay, device: torch.device, cursor: Tensor | None = None) -> None:
    """Fill ``replay`` from this rank's saved replay, if the run wrote one, and rewind it to ``cursor`` (the
    replay's :meth:`~mad.algos.replay.Replay.cursor` the checkpoint recorded; None in checkpoints written before
    it was kept): the replay is written first, so a run killed between the two writes left it ahead of the
    checkpoint. Warns where the entries written since cannot be taken back exactly."""
    path = replay_path(run_dir, world)
    if not path.is_file():
        return
    replay.load_state_dict(load_checkpoint(path, device)["replay"])
    if cursor is not None and not replay.rewind(cursor):
        warnings.warn(
            f"{str(path)!r} does not match its checkpoint (the run was stopped between writing the two, or the files "
            "come from different saves): resuming with the replay as it is, so the run no longer repeats the "
            "uninterrupted one exactly",
            stacklevel=2,
        )


def rank_state(payload: dict, world: World, path: Path) -> dict:
    """The per-rank training state (RNG streams, curriculum) of this rank in a checkpoint written by a run of the
    same world size: rank 0's at the top level, the others' in ``payload["ranks"]``. A run resumes at the world
    size it was saved with (each rank's replay and RNG streams belong to its own slice of the envs)."""
    saved = int(payload.get("world_size", 1))
    if saved != world.size:
        raise ConfigError(
            f"--resume: {str(path)!r} was saved by a run of {saved} rank(s); relaunch it with "
            f"torchrun --nproc_per_node={saved} (this launch has {world.size})"
        )
    return payload if world.main else payload["ranks"][world.rank - 1]


class RunClock:
    """Wall time of a run: the time limit, the checkpoint cadence and the throughput figures, with the seconds of the
    calls it resumed carried in ``seconds_before`` (a checkpoint stores :meth:`train_seconds`). The time limit is the
    run's whole budget: a resumed run stops once its training seconds, the earlier calls' included, reach it (so a
    run killed and resumed trains as long as one that was not; extend it with a larger ``time_limit_minutes``)."""

    def __init__(
        self, time_limit_minutes: float, checkpoint_minutes: float, env_steps: int, updates: int, seconds_before: float
    ):
        self.started = self.last_checkpoint = time.monotonic()
        budget_left = 60.0 * time_limit_minutes - seconds_before
        self.deadline = self.started + budget_left if time_limit_minutes else math.inf
        self.checkpoint_seconds = 60.0 * checkpoint_minutes
        self.started_steps, self.started_updates, self.seconds_before = env_steps, updates, seconds_before
        self.stop_requested = False  # set by :meth:`stop_on_signal`'s handler

    def running(self) -> bool:
        """False once the time limit has passed or a stop was requested."""
        return not self.stop_requested and time.monotonic() < self.deadline

    @contextmanager
    def stop_on_signal(self):
        """While inside, SIGTERM and SIGINT (Ctrl-C, ``kill``) only request a stop: the loop finishes its step,
        checkpoints and returns, so nothing since the last checkpoint is lost; a second signal interrupts at once.
        Outside the main thread (where handlers cannot be set) a no-op."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def request(signum, frame):
            if self.stop_requested:
                raise KeyboardInterrupt
            self.stop_requested = True

        previous = {sig: signal.signal(sig, request) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def train_seconds(self) -> float:
        return self.seconds_before + time.monotonic() - self.started

    def checkpoint_due(self) -> bool:
        """True (and the cadence restarts) once ``checkpoint_minutes`` have passed since the last checkpoint."""
        if time.monotonic() - self.last_checkpoint < self.checkpoint_seconds:
            return False
        self.last_checkpoint = time.monotonic()
        return True

    def throughput(self, env_steps: int, updates: int) -> dict[str, float]:
        """The timing fields of a metrics record: env steps and updates per second in this call, the update
        count and the training minutes over the whole run."""
        elapsed = time.monotonic() - self.started
        return {
            "env_steps_per_s": (env_steps - self.started_steps) / elapsed,
            "updates_per_s": (updates - self.started_updates) / elapsed,
            "updates": updates,
            "train_minutes": (self.seconds_before + elapsed) / 60.0,
        }


class EpisodeStats:
    """Accumulates the env's finished-episode records (``info["episode"]``, the rows its ``done`` marks) and its
    per-step unweighted reward terms (``info["reward_terms"]``) until :meth:`pop` averages them. The sums stay
    on the env's device: adding reads nothing on the host."""

    def __init__(self) -> None:
        self._episode_sums: dict[str, Tensor] = {}
        self._episodes: Tensor | int = 0
        self._term_sums: dict[str, Tensor] = {}
        self._term_steps = 0

    def add(self, info: dict) -> None:
        if "episode" in info:
            episode = info["episode"]
            done = episode["done"]
            for key in EPISODE_KEYS:
                value = torch.where(done, episode[key].float(), 0.0).sum(dtype=torch.float64)
                self._episode_sums[key] = self._episode_sums.get(key, 0.0) + value
            self._episodes = self._episodes + done.sum()
        terms = info.get("reward_terms", {})
        for name, term in terms.items():
            self._term_sums[name] = self._term_sums.get(name, 0.0) + term.detach().sum(dtype=torch.float64)
        if terms:
            self._term_steps += next(iter(terms.values())).numel()

    def state_dict(self) -> dict:
        """The sums so far (a run resumed from them logs the means the uninterrupted one would)."""
        return {
            "episode_sums": dict(self._episode_sums),
            "episodes": self._episodes,
            "term_sums": dict(self._term_sums),
            "term_steps": self._term_steps,
        }

    def load_state_dict(self, state: dict) -> None:
        self._episode_sums, self._term_sums = dict(state["episode_sums"]), dict(state["term_sums"])
        self._episodes, self._term_steps = state["episodes"], int(state["term_steps"])

    def pop(self) -> dict[str, float]:
        """Since the last call: ``reward/<term>``, each unweighted reward term's mean per env step, and the means
        of the finished episodes' records as ``episode/<key>`` (absent if none ended)."""
        out = {f"reward/{name}": float(total) / self._term_steps for name, total in self._term_sums.items()}
        self._term_sums, self._term_steps = {}, 0
        count = int(self._episodes)
        if count:
            out.update({f"episode/{key}": float(total) / count for key, total in self._episode_sums.items()})
            out["episode/count"] = float(count)
        self._episode_sums, self._episodes = {}, 0
        return out


def progress_postfix(logged: dict[str, float], updates: int) -> dict[str, str]:
    """The tqdm postfix: loss and updates, plus success rate and return once episodes have ended."""
    postfix = {"updates": str(updates)}
    if "loss/total" in logged:
        postfix["loss"] = f"{logged['loss/total']:.3g}"
    if "episode/success" in logged:
        postfix["success"] = f"{logged['episode/success']:.2f}"
        postfix["return"] = f"{logged['episode/return']:.1f}"
    return postfix
