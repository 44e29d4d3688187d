"""Validation flights during training, and the best checkpoint they select.

Agents trained for a short budget swing from one checkpoint to the next (the tiny Dreamers circle the target at
one evaluation and arrive at the next, docs/agents.md), so the last checkpoint is a lottery. Every
``validation.every`` env steps the trainer flies ``validation.episodes`` episodes with mean actions on validation
scenes (seed ``env.seed + VALIDATION_SEED_OFFSET``: neither the training scenes nor ``mad eval``'s held-out seed
999 for the seeds in use) and keeps the best agent so far in ``best.pt``, ranked by success rate, then reward per
step. ``mad eval RUN/best.pt`` scores it like any checkpoint; selecting on validation scenes and scoring on
held-out ones keeps the test honest. ``validation.side_walls`` flies the validation scenes with or without the
visible side walls (default: as in training), so that a run trained between walls can select its agent on the
open arena it is evaluated in. ``validation.scenes`` flies ``episodes`` flights in each listed scene kind (the
training scene's settings otherwise) and ranks the pooled flights, so that the pick serves every scene it will be
scored on, not only the training kind.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from mad.config import ConfigError, check_bool, check_choice, check_range
from mad.envs.evaluation import episode_scores, fly_episodes
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.envs.policies import Policy
from mad.sim.scene import SCENE_KINDS
from mad.utils.checkpoint import load_checkpoint, save_checkpoint

BEST = "best.pt"
VALIDATION_SEED_OFFSET = 10_007


@dataclass
class ValidationConfig:
    every: int = 0  # env steps between validation flights (0: none, and no best.pt)
    episodes: int = 16  # one per env
    side_walls: bool | None = None  # the validation scenes' side walls; null: as in training
    scenes: tuple[str, ...] = ()  # scene kinds flown, ``episodes`` flights each, ranked pooled; empty: training's

    def __post_init__(self) -> None:
        check_range("validation.every", self.every, 0, 1e12)
        check_range("validation.episodes", self.episodes, 1, 1 << 16)
        check_bool("validation.side_walls", self.side_walls, optional=True)
        for kind in self.scenes:
            check_choice("validation.scenes", kind, SCENE_KINDS)
        if len(set(self.scenes)) != len(self.scenes):
            raise ConfigError(f"validation.scenes={list(self.scenes)} lists a scene kind twice")


def rank(scores: dict[str, float]) -> tuple[float, float]:
    """What "better" means for validation scores: more successes, then more reward per step."""
    return scores["success_rate"], scores["reward_per_step"]


class Validator:
    """Schedules the validation flights of one run and writes ``best.pt`` (atomically) when an agent beats the
    best so far. Its state (the best rank, the last validation) travels in the run's checkpoint."""

    def __init__(self, cfg: ValidationConfig, env_cfg: NavigationConfig, run_dir: str | Path):
        self.cfg, self.run_dir = cfg, Path(run_dir)
        scene = env_cfg.scene
        if cfg.side_walls is not None:
            scene = scene.with_side_walls(cfg.side_walls)
        validation_env = dataclasses.replace(
            env_cfg, scene=scene, seed=env_cfg.seed + VALIDATION_SEED_OFFSET, grid_maps=False, differentiable=False
        )
        self.env_cfgs = {kind: _with_kind(validation_env, kind) for kind in cfg.scenes or (scene.kind,)}
        self.best: tuple[float, float] | None = None
        self.last_at = 0  # env steps of the last validation

    @property
    def enabled(self) -> bool:
        return self.cfg.every > 0

    def due(self, env_steps: int) -> bool:
        return self.enabled and env_steps - self.last_at >= self.cfg.every

    def validate(
        self, env_steps: int, policy: Callable[[NavigationEnv], Policy], payload: Callable[[], dict]
    ) -> dict[str, float]:
        """Fly the validation episodes with ``policy`` (a factory ``env -> policy``, as ``mad eval`` takes); if
        they rank above the best so far, ``payload()`` is written to ``best.pt``. Returns the metrics to log. The
        caller's RNG streams are untouched (:func:`fly_episodes` seeds its own)."""
        records = {kind: fly_episodes(env, policy, self.cfg.episodes).records for kind, env in self.env_cfgs.items()}
        fields = next(iter(records.values()))  # every kind's flights carry the same record fields
        scores = episode_scores({key: torch.cat([r[key] for r in records.values()]) for key in fields})
        self.last_at = env_steps
        improved = self.best is None or rank(scores) > self.best
        if improved:
            self.best = rank(scores)
            save_checkpoint(self.run_dir / BEST, {**payload(), "validation_scores": scores})
        keys = ("success_rate", "collision_rate", "reward_per_step", "final_distance")
        logged = {**{f"validation/{k}": scores[k] for k in keys}, "validation/improved": float(improved)}
        if len(records) > 1:
            for kind, flights in records.items():
                logged[f"validation/{kind}/success_rate"] = episode_scores(flights)["success_rate"]
        return logged

    def state_dict(self) -> dict:
        return {"best": self.best, "last_at": self.last_at}

    def load_state_dict(self, state: dict) -> None:
        """Restore a checkpoint's state. A ``best.pt`` written after that checkpoint (by a call killed before its
        next one) keeps its place: its rank is the bar a later agent must beat, so resuming never overwrites it
        with a worse one."""
        self.best = None if state["best"] is None else tuple(state["best"])
        self.last_at = int(state["last_at"])
        path = self.run_dir / BEST
        if path.is_file():
            on_disk = rank(load_checkpoint(path)["validation_scores"])
            self.best = on_disk if self.best is None else max(self.best, on_disk)


def _with_kind(env_cfg: NavigationConfig, kind: str) -> NavigationConfig:
    """``env_cfg`` flying scene ``kind`` with the rest of its scene settings (the corridor brings its own walls)."""
    scene = dataclasses.replace(env_cfg.scene, kind=kind)
    if kind == "corridor":
        scene = scene.with_side_walls(False)
    return dataclasses.replace(env_cfg, scene=scene)
