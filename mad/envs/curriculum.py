"""A training curriculum over obstacle density and speed, ramped by the success rate of finished episodes.

Difficulty ``d`` in [0, 1] interpolates the episodes an env samples between an easy task (``d = 0``: a fraction
``obstacles[0]`` of the scene's obstacles kept, the desired max-speed range scaled by ``speed[0]``) and the
configured one (``d = 1``). Every ``window`` finished episodes the success rate moves ``d`` by ``step``: up when it
is at least ``raise_above``, down when it is below ``lower_below``. Ramped, not one switch: a jump from the easy
task to the full one (a 30 + 30-minute schedule) crashed the agents for 16 minutes. Not in the paper (its
``paper`` presets keep it off); evaluation always flies the configured task.

``best_headroom`` gates the rise on validation flights (a learner with ``validation.every`` > 0): the difficulty
stays at most that far above the level at which the best validated agent so far was trained, and falls back there
when it has risen further. Why: the ``cpu`` MAD-Dreamer runs peak on validation and then collapse as training
success keeps raising the density past what the agent survives (docs/agents.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from mad.config import ConfigError, check_interval, check_range


@dataclass
class CurriculumConfig:
    enabled: bool = False
    start: float = 0.0  # difficulty of the first episodes
    step: float = 0.05  # change of the difficulty per window
    window: int = 64  # finished episodes per decision
    raise_above: float = 0.5  # a window's success rate at or above this raises the difficulty ...
    lower_below: float = 0.1  # ... below this lowers it
    obstacles: tuple[float, float] = (0.1, 1.0)  # fraction of the scene's obstacles kept at difficulty 0 and 1
    speed: tuple[float, float] = (0.5, 1.0)  # scale of the desired max-speed range at difficulty 0 and 1
    best_headroom: float | None = None  # validation-gated ceiling above the best agent's level (null: no gate)

    def __post_init__(self) -> None:
        check_range("curriculum.start", self.start, 0.0, 1.0)
        check_range("curriculum.step", self.step, 1e-6, 1.0)
        check_range("curriculum.window", self.window, 1, 1 << 20)
        check_range("curriculum.raise_above", self.raise_above, 0.0, 1.0)
        check_range("curriculum.lower_below", self.lower_below, 0.0, 1.0)
        if self.lower_below > self.raise_above:
            raise ConfigError(
                f"curriculum.lower_below={self.lower_below} must not exceed curriculum.raise_above={self.raise_above}"
            )
        check_interval("curriculum.obstacles", self.obstacles, 0.0, 1.0)
        check_interval("curriculum.speed", self.speed, 0.01, 1.0)
        if self.best_headroom is not None:
            check_range("curriculum.best_headroom", self.best_headroom, 0.0, 1.0)

    @property
    def gated(self) -> bool:
        """Whether validation flights gate the difficulty (``best_headroom``)."""
        return self.enabled and self.best_headroom is not None

    def check_gate(self, validates: bool) -> None:
        """Refuse a gate for a learner that flies no validation flights (``validates`` false)."""
        if self.gated and not validates:
            raise ConfigError(
                "env.curriculum.best_headroom gates the curriculum on validation flights, which only the Dreamer "
                "learners fly: it needs a Dreamer learner with validation.every > 0 (or set it to null)"
            )


class Curriculum:
    """The difficulty of an env's next episodes (1 when disabled) and the success counts of the current window,
    kept as 0-d tensors on the env's device so that recording finished episodes reads nothing on the host."""

    def __init__(self, cfg: CurriculumConfig, device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.level = torch.tensor(cfg.start if cfg.enabled else 1.0, dtype=torch.float64, device=device)
        self.episodes = torch.zeros((), dtype=torch.long, device=device)
        self.successes = torch.zeros((), dtype=torch.long, device=device)
        # the highest difficulty allowed: the best validated level plus the headroom (1 without the gate)
        headroom = cfg.best_headroom if cfg.gated else 1.0
        self.ceiling = torch.tensor(min(1.0, float(self.level) + headroom), dtype=torch.float64, device=device)

    @property
    def difficulty(self) -> float:
        """The current difficulty (a host read of :attr:`level`)."""
        return float(self.level)

    def _interpolate(self, pair: tuple[float, float]) -> Tensor:
        return pair[0] + (pair[1] - pair[0]) * self.level

    @property
    def obstacle_fraction(self) -> Tensor | float:
        return self._interpolate(self.cfg.obstacles) if self.cfg.enabled else 1.0

    @property
    def speed_scale(self) -> Tensor | float:
        return self._interpolate(self.cfg.speed) if self.cfg.enabled else 1.0

    def record(self, success: Tensor, finished: Tensor | None = None) -> Tensor:
        """Count finished episodes: ``success`` [k] bool of k finished ones, or [n] with ``finished`` [n] marking
        which envs' episodes ended. Returns whether the difficulty changed (0-d bool tensor)."""
        if not self.cfg.enabled:
            return torch.zeros((), dtype=torch.bool, device=self.level.device)
        if finished is None:
            finished = torch.ones_like(success)
        episodes = self.episodes + finished.sum()
        successes = self.successes + (success & finished).sum()
        decide = episodes >= self.cfg.window
        rate = successes / episodes.clamp_min(1)
        step = torch.where(
            rate >= self.cfg.raise_above, self.cfg.step, torch.where(rate < self.cfg.lower_below, -self.cfg.step, 0.0)
        )
        level = torch.where(decide, torch.minimum((self.level + step).clamp(0.0, 1.0), self.ceiling), self.level)
        changed = level != self.level
        self.level = level
        self.episodes, self.successes = (torch.where(decide, 0, count) for count in (episodes, successes))
        return changed

    def validated(self, improved: bool) -> bool:
        """Gate on one validation: if the agent ``improved`` on the best so far, the ceiling moves to the current
        level plus ``best_headroom``; a level above the ceiling falls back to it. Returns whether the difficulty
        changed (the caller then redraws the episodes not yet started)."""
        if not self.cfg.gated:
            return False
        if improved:
            self.ceiling.fill_(min(1.0, self.difficulty + self.cfg.best_headroom))
        lowered = bool(self.level > self.ceiling)
        if lowered:
            self.level.copy_(self.ceiling)
            self.episodes.zero_()
            self.successes.zero_()
        return lowered

    def state_dict(self) -> dict:
        return {
            "difficulty": self.difficulty,
            "episodes": int(self.episodes),
            "successes": int(self.successes),
            "ceiling": float(self.ceiling),
        }

    def load_state_dict(self, state: dict) -> None:
        self.level.fill_(float(state["difficulty"]))
        self.episodes.fill_(int(state["episodes"]))
        self.successes.fill_(int(state["successes"]))
        self.ceiling.fill_(float(state.get("ceiling", 1.0)))  # (runs from before the gate have none)
