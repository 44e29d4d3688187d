"""Learning-rate decay by env step, for the world-model trainers (``lr_decay.*``).

The CPU Dreamers peak within their first hour and then drift while the curriculum raises the density
(docs/agents.md); their learning rates (world model 1e-3, actor and critic 1e-4) are 3-10x DreamerV3's. The decay
scales every optimiser's configured rate by one factor: 1 until ``start`` env steps, then linearly down to
``final`` at ``end``, and ``final`` after. It is a function of the env-step counter alone, so a resumed run
continues on the same schedule; ``final=1`` (the default) leaves the rates as configured.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mad.config import ConfigError, check_range


@dataclass
class LearningRateDecay:
    start: int = 0  # env steps before the decay begins
    end: int = 0  # env steps at which the rates reach ``final`` x their configured values
    final: float = 1.0  # the factor after ``end`` (1: no decay)

    def __post_init__(self) -> None:
        check_range("lr_decay.start", self.start, 0, 1e12)
        check_range("lr_decay.end", self.end, 0, 1e12)
        check_range("lr_decay.final", self.final, 1e-6, 1.0)
        if self.final < 1.0 and self.end < self.start:
            raise ConfigError(f"lr_decay.end={self.end} must be >= lr_decay.start={self.start}")

    def factor(self, env_steps: int) -> float:
        """The learning-rate factor at ``env_steps``."""
        if self.final == 1.0 or env_steps <= self.start:
            return 1.0
        if env_steps >= self.end:
            return self.final
        return 1.0 + (self.final - 1.0) * (env_steps - self.start) / (self.end - self.start)


def set_learning_rates(optimizers: list[tuple[torch.optim.Optimizer, float]], factor: float) -> None:
    """Set every param group of each ``(optimizer, configured rate)`` to ``factor`` x that rate."""
    for optimizer, rate in optimizers:
        for group in optimizer.param_groups:
            group["lr"] = rate * factor
