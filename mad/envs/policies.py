"""Scripted policies ``obs -> action [n_envs, 3]`` (local-frame thrust accelerations, m/s^2) for rollouts and as
behaviour policies that collect world-model data.

- ``hover``: gravity compensation only.
- ``straight``: track the target-directed velocity, ``g e_z + k (v_tar - v)``.
- ``wander``: ``straight`` plus smooth random accelerations (an Ornstein-Uhlenbeck process per env, time constant
  0.5 s, 6 m/s^2 standard deviation), so the data covers turns, speed changes and near misses.
- ``random``: uniform over the action box, independently each step.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from mad.envs.navigation import NavigationEnv

POLICIES = ("random", "hover", "straight", "wander")
STRAIGHT_GAIN = 2.0  # 1/s: velocity-tracking gain of "straight" and "wander"
WANDER_TIME = 0.5  # s: correlation time of the wander noise
WANDER_STD = 6.0  # m/s^2: stationary standard deviation of the wander noise

Policy = Callable[[dict[str, Tensor]], Tensor]


def make_policy(name: str, env: NavigationEnv, seed: int | None = None) -> Policy:
    """The scripted policy ``name`` for ``env``; ``seed`` (default: the env seed + 1) drives its randomness."""
    if name not in POLICIES:
        raise ValueError(f"policy={name!r} is not allowed; choose one of {', '.join(POLICIES)}")
    up = torch.tensor([0.0, 0.0, env.cfg.dynamics.gravity], device=env.device)
    generator = torch.Generator(device=env.device).manual_seed(env.cfg.seed + 1 if seed is None else seed)
    if name == "hover":
        return lambda obs: up.expand(env.n_envs, 3).clone()

    def straight(obs: dict[str, Tensor]) -> Tensor:
        p = obs["proprioception"]  # local frame: [v_tar, v, body z]
        return up + STRAIGHT_GAIN * (p[:, 0:3] - p[:, 3:6])

    if name == "straight":
        return straight
    if name == "random":

        def random(obs: dict[str, Tensor]) -> Tensor:
            low, high = env.action_low, env.action_high
            return low + (high - low) * torch.rand(env.n_envs, 3, generator=generator, device=env.device)

        return random
    decay = math.exp(-env.dt / WANDER_TIME)
    noise = torch.zeros(env.n_envs, 3, device=env.device)

    def wander(obs: dict[str, Tensor]) -> Tensor:
        fresh = torch.randn(env.n_envs, 3, generator=generator, device=env.device)
        noise.mul_(decay).add_(fresh, alpha=WANDER_STD * math.sqrt(1.0 - decay**2))
        return straight(obs) + noise

    return wander
