"""A training curriculum over obstacle density and speed, ramped by the success rate of finished episodes.

Difficulty ``d`` in [0, 1] interpolates the episodes an env samples between an easy task (``d = 0``: a fraction
``obstacles[0]`` of the scene's obstacles kept, the desired max-speed range scaled by ``speed[0]``) and the
configured one (``d = 1``). Every ``window`` finished episodes the success rate moves ``d`` by ``step``: up when it
is at least ``raise_above``, down when it is below ``lower_below``. Ramped, not one switch: a jump from the easy
task to the full one (a 30 + 30-minute schedule) crashed the agents for 16 minutes. Not in the paper (its
``paper`` presets keep it off); evaluation always flies the configured task.
"""

from __future__ import annotations

from dataclasses import dataclass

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


class Curriculum:
    """The difficulty of an env's next episodes (1 when disabled) and the success counts of the current window."""

    def __init__(self, cfg: CurriculumConfig):
        self.cfg = cfg
        self.difficulty = cfg.start if cfg.enabled else 1.0
        self.episodes, self.successes = 0, 0

    def _interpolate(self, pair: tuple[float, float]) -> float:
        return pair[0] + (pair[1] - pair[0]) * self.difficulty

    @property
    def obstacle_fraction(self) -> float:
        return self._interpolate(self.cfg.obstacles) if self.cfg.enabled else 1.0

    @property
    def speed_scale(self) -> float:
        return self._interpolate(self.cfg.speed) if self.cfg.enabled else 1.0

    def record(self, success: Tensor) -> bool:
        """Count finished episodes (``success`` [k] bool); True when the difficulty changed."""
        if not self.cfg.enabled or success.numel() == 0:
            return False
        self.episodes += success.numel()
        self.successes += int(success.sum())
        if self.episodes < self.cfg.window:
            return False
        rate = self.successes / self.episodes
        self.episodes, self.successes = 0, 0
        before = self.difficulty
        if rate >= self.cfg.raise_above:
            self.difficulty = min(1.0, self.difficulty + self.cfg.step)
        elif rate < self.cfg.lower_below:
            self.difficulty = max(0.0, self.difficulty - self.cfg.step)
        return self.difficulty != before

    def state_dict(self) -> dict:
        return {"difficulty": self.difficulty, "episodes": self.episodes, "successes": self.successes}

    def load_state_dict(self, state: dict) -> None:
        self.difficulty = float(state["difficulty"])
        self.episodes, self.successes = int(state["episodes"]), int(state["successes"])
