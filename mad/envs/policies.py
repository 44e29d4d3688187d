"""Scripted policies ``obs -> action [n_envs, 3]`` (local-frame thrust accelerations, m/s^2) for rollouts and as
behaviour policies that collect world-model data.

- ``hover``: gravity compensation only.
- ``straight``: track the target-directed velocity, ``g e_z + k (v_tar - v)``.
- ``wander``: ``straight`` plus smooth random accelerations (an Ornstein-Uhlenbeck process per env, time constant
  0.5 s, 6 m/s^2 standard deviation), so the data covers turns, speed changes and near misses.
- ``random``: uniform over the action box, independently each step.
- ``explore``: velocity commands resampled per env every 1-2 s: speed 1-8 m/s, heading within 75 deg of the target
  direction, a cruise height of 0.8-5 m above the ground (climbs and descents at up to 2 m/s), tracked like
  ``straight``, plus wander noise at a third of its strength; world-model data with turns, speed changes, climbs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from mad.envs.navigation import PRIVILEGED_HEIGHT, NavigationEnv

POLICIES = ("random", "hover", "straight", "wander", "explore")
STRAIGHT_GAIN = 2.0  # 1/s: velocity-tracking gain of "straight" and "wander"
WANDER_TIME = 0.5  # s: correlation time of the wander noise
WANDER_STD = 6.0  # m/s^2: stationary standard deviation of the wander noise
EXPLORE_SPEED = (1.0, 8.0)  # m/s: range of the explore policy's commanded speeds
EXPLORE_TURN = 75.0  # deg: largest angle between a commanded heading and the target direction
EXPLORE_HEIGHT = (0.8, 5.0)  # m above the ground: range of the cruise heights
EXPLORE_HOLD = (1.0, 2.0)  # s: how long a command holds

Policy = Callable[[dict[str, Tensor]], Tensor]


class ScriptedPolicy:
    """A scripted policy: ``act`` with the generator and the per-env tensors it updates in place (``buffers``),
    which :meth:`state_dict` saves so that a resumed run draws what the uninterrupted one would."""

    def __init__(self, act: Policy, generator: torch.Generator, buffers: dict[str, Tensor] | None = None):
        self.act, self.generator, self.buffers = act, generator, buffers or {}

    def __call__(self, obs: dict[str, Tensor]) -> Tensor:
        return self.act(obs)

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state(), **{k: v.clone() for k, v in self.buffers.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
        for key, buffer in self.buffers.items():
            buffer.copy_(state[key])


def make_policy(name: str, env: NavigationEnv, seed: int | None = None) -> ScriptedPolicy:
    """The scripted policy ``name`` for ``env``; ``seed`` (default: the env seed + 1) drives its randomness."""
    if name not in POLICIES:
        raise ValueError(f"policy={name!r} is not allowed; choose one of {', '.join(POLICIES)}")
    up = torch.tensor([0.0, 0.0, env.cfg.dynamics.gravity], device=env.device)
    generator = torch.Generator(device=env.device).manual_seed(env.cfg.seed + 1 if seed is None else seed)
    if name == "hover":
        return ScriptedPolicy(lambda obs: up.expand(env.n_envs, 3).clone(), generator)

    def straight(obs: dict[str, Tensor]) -> Tensor:
        p = obs["proprioception"]  # local frame: [v_tar, v, body z]
        return up + STRAIGHT_GAIN * (p[:, 0:3] - p[:, 3:6])

    if name == "straight":
        return ScriptedPolicy(straight, generator)
    if name == "random":

        def random(obs: dict[str, Tensor]) -> Tensor:
            low, high = env.action_low, env.action_high
            return low + (high - low) * torch.rand(env.n_envs, 3, generator=generator, device=env.device)

        return ScriptedPolicy(random, generator)
    decay = math.exp(-env.dt / WANDER_TIME)
    noise = torch.zeros(env.n_envs, 3, device=env.device)

    def wander_noise(strength: float) -> Tensor:
        fresh = torch.randn(env.n_envs, 3, generator=generator, device=env.device)
        return noise.mul_(decay).add_(fresh, alpha=strength * WANDER_STD * math.sqrt(1.0 - decay**2))

    if name == "wander":
        return ScriptedPolicy(lambda obs: straight(obs) + wander_noise(1.0), generator, {"noise": noise})
    return _explore(env, generator, up, wander_noise, noise)


def _explore(env: NavigationEnv, generator: torch.Generator, up: Tensor, wander_noise, noise: Tensor) -> ScriptedPolicy:
    """The ``explore`` policy (module docstring); its commands live in a per-env state drawn from ``generator``."""
    n, device = env.n_envs, env.device

    def uniform(bounds: tuple[float, float], size: int) -> Tensor:
        return bounds[0] + (bounds[1] - bounds[0]) * torch.rand(size, generator=generator, device=device)

    speed, turn, height = torch.zeros(n, device=device), torch.zeros(n, device=device), torch.zeros(n, device=device)
    steps_left = torch.zeros(n, dtype=torch.long, device=device)

    def explore(obs: dict[str, Tensor]) -> Tensor:
        due = steps_left <= 0
        if due.any():
            m = int(due.sum())
            speed[due] = uniform(EXPLORE_SPEED, m)
            turn[due] = uniform((-EXPLORE_TURN, EXPLORE_TURN), m) * (math.pi / 180.0)
            height[due] = uniform(EXPLORE_HEIGHT, m)
            steps_left[due] = (uniform(EXPLORE_HOLD, m) / env.dt).long()
        steps_left.sub_(1)
        p = obs["proprioception"]  # local frame: [v_tar, v, body z]
        to_target = p[:, 0:2] / p[:, 0:2].norm(dim=-1, keepdim=True).clamp_min(1e-6)
        cos, sin = torch.cos(turn), torch.sin(turn)
        heading = torch.stack(
            [cos * to_target[:, 0] - sin * to_target[:, 1], sin * to_target[:, 0] + cos * to_target[:, 1]], -1
        )
        climb = (height - obs["privileged"][:, PRIVILEGED_HEIGHT]).clamp(-2.0, 2.0)
        command = torch.cat([speed[:, None] * heading, climb[:, None]], -1)
        return up + STRAIGHT_GAIN * (command - p[:, 3:6]) + wander_noise(1.0 / 3.0)

    commands = {"speed": speed, "turn": turn, "height": height, "steps_left": steps_left}
    return ScriptedPolicy(explore, generator, {"noise": noise, **commands})
