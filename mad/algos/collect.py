"""Stepping an environment with a policy and turning its transitions into replay entries.

Entry convention (see :mod:`mad.algos.replay`): an observation with the normalised action that led to it, the
reward of that transition, ``continuation = not terminated`` and ``is_first``. An episode that ends contributes
its final observation; the next episode's first observation follows as its own entry (``is_first``, zero action).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from mad.algos.replay import Replay
from mad.envs.navigation import NavigationEnv

ENTRY_KEYS = ("depth", "proprioception", "occupancy", "visibility")


def normalise_action(env: NavigationEnv, action: Tensor) -> Tensor:
    """Actions (m/s^2, local frame) -> [-1, 1] per axis over the env's action box (clipped)."""
    low, high = env.action_low, env.action_high
    return (2.0 * (action - low) / (high - low) - 1.0).clamp(-1.0, 1.0)


def denormalise_action(env: NavigationEnv, action: Tensor) -> Tensor:
    low, high = env.action_low, env.action_high
    return low + (action.clamp(-1.0, 1.0) + 1.0) * 0.5 * (high - low)


class Collector:
    """Runs ``policy`` (obs -> action in m/s^2) in ``env`` and appends every transition to ``replay``.

    ``stats`` accumulates the finished episodes' records (success, collision, return, speeds) until read with
    :meth:`pop_stats`."""

    def __init__(self, env: NavigationEnv, replay: Replay, policy: Callable[[dict[str, Tensor]], Tensor]):
        self.env, self.replay, self.policy = env, replay, policy
        self.obs = env.reset()
        self._episodes: list[dict[str, Tensor]] = []
        self._add_first(torch.arange(env.n_envs, device=env.device), self.obs)

    def _observation(self, obs: dict[str, Tensor], ids: Tensor | None = None) -> dict[str, Tensor]:
        return {key: (obs[key] if ids is None else obs[key][ids]) for key in ENTRY_KEYS if key in obs}

    def _add_first(self, ids: Tensor, obs: dict[str, Tensor]) -> None:
        k = ids.numel()
        device = self.env.device
        self.replay.add(
            {
                **self._observation(obs, ids),
                "action": torch.zeros(k, 3, device=device),
                "reward": torch.zeros(k, device=device),
                "continuation": torch.ones(k, dtype=torch.bool, device=device),
                "is_first": torch.ones(k, dtype=torch.bool, device=device),
            },
            ids,
        )

    @torch.no_grad()
    def step(self) -> None:
        """One vector step of the env (``n_envs`` env steps)."""
        env = self.env
        action = self.policy(self.obs)
        obs, reward, terminated, _truncated, info = env.step(action)
        n = env.n_envs
        self.replay.add(
            {
                **self._observation(info["final_observation"]),
                "action": normalise_action(env, action),
                "reward": reward,
                "continuation": ~terminated,
                "is_first": torch.zeros(n, dtype=torch.bool, device=env.device),
            }
        )
        if "episode" in info:
            self._episodes.append(info["episode"])
            self._add_first(info["episode"]["env_ids"], obs)
        self.obs = obs

    def pop_stats(self) -> dict[str, float]:
        """Means over the episodes finished since the last call (empty if none)."""
        if not self._episodes:
            return {}
        keys = ("return", "success", "collision", "time_out", "out_of_arena", "mean_speed", "peak_speed", "length")
        merged = {key: torch.cat([e[key].float() for e in self._episodes]) for key in keys}
        self._episodes = []
        out = {f"episode/{key}": float(value.mean()) for key, value in merged.items()}
        out["episode/count"] = float(merged["return"].numel())
        return out
